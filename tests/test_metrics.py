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


def test_subject_parts_counts_a_double_and_ignores_specks():
    from viewsynth.metrics import subject_parts

    a = np.zeros((100, 100), np.float32)
    a[10:60, 10:30] = 1.0
    one = subject_parts(a)
    assert one == {"area_px": 1000, "parts": 1, "largest_share": 1.0}
    a[70:72, 80:82] = 1.0  # a 4 px speck: under 1 % of the area
    assert subject_parts(a)["parts"] == 1
    a[10:60, 60:80] = 0.8  # the subject drawn a second time beside itself
    two = subject_parts(a)
    assert two["parts"] == 2 and two["largest_share"] == pytest.approx(1000 / 2004, abs=1e-3)
    assert subject_parts((a * 255).astype(np.uint8))["parts"] == 2
    assert subject_parts(np.zeros((5, 5)))["parts"] == 0


def test_expected_subject_area_scales_with_focal_and_distance():
    from viewsynth.metrics import expected_subject_area_px

    # the same subject seen at half the distance covers 4x the pixels; twice the focal too
    assert expected_subject_area_px(1000, 2.0, [100.0], [1000], [4.0], [1.0]) == pytest.approx(400.0)
    assert expected_subject_area_px(2000, 2.0, [100.0], [1000], [2.0], [1.0]) == pytest.approx(400.0)
    assert expected_subject_area_px(1000, 2.0, [100.0, 300.0], [1000, 1000], [2.0, 2.0], [0.75, 0.25]) == pytest.approx(150.0)
