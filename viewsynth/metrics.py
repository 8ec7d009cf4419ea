"""Image quality metrics (PSNR, SSIM, FLIP) over a whole frame or a masked part of it."""

from __future__ import annotations

import numpy as np


def _check_pair(a: np.ndarray, b: np.ndarray) -> None:
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: {a.shape} vs {b.shape}")


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, data_range: float = 255.0) -> float:
    """Peak signal-to-noise ratio in dB.

    Args:
        a, b: (H, W) or (H, W, C) images of the same shape.
        mask: optional (H, W) bool/uint8; only pixels where it is non-zero count.
        data_range: the images' value range (255 for uint8).

    Returns:
        PSNR in dB (``inf`` for identical images, ``nan`` for an empty mask).
    """
    _check_pair(a, b)
    diff = a.astype(np.float64) - b.astype(np.float64)
    sq = diff**2
    if sq.ndim == 3:
        sq = sq.mean(axis=2)
    if mask is not None:
        m = np.asarray(mask).astype(bool)
        if m.shape != sq.shape:
            raise ValueError(f"mask shape {m.shape} does not match image {sq.shape}")
        if not m.any():
            return float("nan")
        mse = sq[m].mean()
    else:
        mse = sq.mean()
    if mse == 0:
        return float("inf")
    return float(10.0 * np.log10(data_range**2 / mse))


def ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, data_range: float = 255.0) -> float:
    """Structural similarity (scikit-image, Gaussian-weighted as Wang et al. 2004).

    Args:
        a, b: (H, W) or (H, W, 3) images of the same shape.
        mask: optional (H, W); the mean of the SSIM map over it.

    Returns:
        SSIM in [-1, 1].
    """
    from skimage.metrics import structural_similarity

    _check_pair(a, b)
    channel_axis = 2 if a.ndim == 3 else None
    _, smap = structural_similarity(
        a, b, data_range=data_range, channel_axis=channel_axis, gaussian_weights=True, sigma=1.5,
        use_sample_covariance=False, full=True,
    )
    if smap.ndim == 3:
        smap = smap.mean(axis=2)
    if mask is None:
        return float(smap.mean())
    m = np.asarray(mask).astype(bool)
    if not m.any():
        return float("nan")
    return float(smap[m].mean())


def flip_map(img: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """FLIP error map (NVIDIA's ``flip-evaluator``, LDR, its default 67 pixels per degree).

    Args:
        img, ref: (H, W, 3) uint8 RGB (sRGB), the test image and the reference.

    Returns:
        (H, W) float32 in [0, 1], 0 = no perceived difference.
    """
    import flip_evaluator

    _check_pair(img, ref)
    err, _, _ = flip_evaluator.evaluate(ref.astype(np.float32) / 255.0, img.astype(np.float32) / 255.0, "LDR",
                                        applyMagma=False)
    return np.asarray(err, np.float32).reshape(ref.shape[:2])


def region_metrics(img: np.ndarray, ref: np.ndarray, regions: dict[str, np.ndarray | None]) -> dict[str, dict]:
    """PSNR, SSIM and FLIP of ``img`` against ``ref`` over named regions of the frame.

    A region's SSIM (FLIP) is the mean of the whole frame's SSIM (FLIP) map over it, so the
    windows at a region's edge see its neighbourhood, as the eye does.

    Args:
        img, ref: (H, W, 3) uint8 RGB.
        regions: name -> (H, W) bool mask, or None for the whole frame.

    Returns:
        name -> ``{"psnr_db": dB, "ssim": [-1, 1], "flip": [0, 1]}`` as floats; a region without
        pixels has ``None`` figures (PSNR of identical pixels is ``inf``).
    """
    fmap = flip_map(img, ref)
    out = {}
    for name, m in regions.items():
        m = None if m is None else np.asarray(m, bool)
        if m is not None and not m.any():
            out[name] = {"psnr_db": None, "ssim": None, "flip": None}
            continue
        out[name] = {"psnr_db": psnr(img, ref, m), "ssim": ssim(img, ref, m),
                     "flip": float(fmap.mean() if m is None else fmap[m].mean())}
    return out
