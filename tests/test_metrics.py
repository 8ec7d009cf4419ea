"""viewsynth.metrics: PSNR, SSIM and FLIP over the whole frame and masked regions."""

from __future__ import annotations

import numpy as np
import pytest

from viewsynth.metrics import flip_map, psnr, region_metrics, ssim

pytestmark = pytest.mark.unit


def textured(seed=0, shape=(64, 80, 3)):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_flip_map_is_zero_on_identical_images_and_grows_with_the_error():
    ref = textured()
    assert flip_map(ref, ref).shape == ref.shape[:2]
    assert flip_map(ref, ref).dtype == np.float32
    assert float(flip_map(ref, ref).max()) == 0.0
    noisy = np.clip(ref.astype(int) + np.random.default_rng(1).normal(0, 8, ref.shape), 0, 255).astype(np.uint8)
    small, large = flip_map(noisy, ref), flip_map(255 - ref, ref)
    assert 0 < small.mean() < large.mean() <= 1.0
    with pytest.raises(ValueError, match="shape"):
        flip_map(ref[:, :-1], ref)


def test_region_metrics_are_the_maps_over_each_region():
    ref = textured()
    img = ref.copy()
    img[:, 40:] = 255 - img[:, 40:]  # the right half is wrong, the left half exact
    left = np.zeros(ref.shape[:2], bool)
    left[:, :40] = True
    out = region_metrics(img, ref, {"whole": None, "left": left, "right": ~left, "none": np.zeros_like(left)})
    assert out["left"]["psnr_db"] == float("inf")
    assert out["right"]["psnr_db"] == pytest.approx(psnr(img, ref, ~left))
    assert out["whole"]["ssim"] == pytest.approx(ssim(img, ref))
    fmap = flip_map(img, ref)
    assert out["whole"]["flip"] == pytest.approx(float(fmap.mean()))
    assert out["right"]["flip"] == pytest.approx(float(fmap[:, 40:].mean()))
    assert out["left"]["flip"] < out["right"]["flip"]  # the left's FLIP only sees the edge's neighbourhood
    assert out["none"] == {"psnr_db": None, "ssim": None, "flip": None}
