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


def subject_parts(alpha: np.ndarray, threshold: float = 0.5, min_share: float = 0.01) -> dict:
    """The rendered subject's connected parts (8-connected, ``alpha >= threshold``).

    A subject drawn twice (two sources that disagree) is two large parts; a speck under
    ``min_share`` of the subject's area is not counted as a part.

    Args:
        alpha: (H, W) float 0..1 (or uint8 0..255) subject alpha of a rendered frame.
        threshold: on the subject at or above this (in 0..1).
        min_share: a part smaller than this share of the total area is a speck.

    Returns:
        ``{"area_px", "parts", "largest_share"}``: the area in pixels, the number of parts of at
        least ``min_share``, the largest part's share of the area (1.0 for one region; 0 parts
        and share 0.0 for an empty frame).
    """
    import cv2

    a = np.asarray(alpha)
    on = (a >= (threshold * 255 if a.dtype == np.uint8 else threshold)).astype(np.uint8)
    x, y, w, h = cv2.boundingRect(on)  # the labelling on the subject's box only
    if w == 0 or h == 0:
        return {"area_px": 0, "parts": 0, "largest_share": 0.0}
    n, _, stats, _ = cv2.connectedComponentsWithStats(on[y:y + h, x:x + w], connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA].astype(np.int64)
    total = int(areas.sum())
    if total == 0:
        return {"area_px": 0, "parts": 0, "largest_share": 0.0}
    return {"area_px": total, "parts": int((areas >= min_share * total).sum()),
            "largest_share": round(float(areas.max() / total), 4)}


def expected_subject_area_px(virtual_f_px: float, virtual_dist: float, areas_px: list[float], f_px: list[float],
                             dists: list[float], weights: list[float]) -> float:
    """The subject's area in a virtual view, interpolated from the nearest cameras' masks.

    A silhouette's area scales with (focal / distance)^2, so each camera's mask area is brought
    to the virtual camera's focal length and distance to the subject, then the path's weights
    interpolate them.

    Args:
        virtual_f_px: the virtual camera's focal length (pixels); virtual_dist: its distance to
            the subject's centre (world units).
        areas_px: (N,) the cameras' mask areas (pixels); f_px: (N,) their focal lengths;
            dists: (N,) their distances to the subject's centre; weights: (N,) summing to 1.

    Returns:
        the expected area in virtual pixels.
    """
    s = [a * (virtual_f_px / f) ** 2 * (d / virtual_dist) ** 2 for a, f, d in zip(areas_px, f_px, dists)]
    w = np.asarray(weights, float)
    return float(np.dot(w / w.sum(), s))
