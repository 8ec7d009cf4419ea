"""Colour matching across cameras: per-channel gains from the background neighbours both see.

Phones meter each shot differently; blended or switched naively, the video's brightness then
jumps at every change of source camera. For each pair of adjacent cameras (i, j), camera j's
background is mapped into camera i through i's background plane, and the means of the pixels
both see (valid in both, outside both subjects' masks, not clipped) give the ratio of their
exposures per channel. The gains are the least-squares solution of
``log g_i - log g_j = log mean_j - log mean_i`` over all pairs (a loop closes on a ring),
with the geometric mean of the gains fixed to 1.

Convention:
    ``gains[cam]`` (3,) multiplies camera ``cam``'s RGB values (``viewsynth.render.apply_gain``).
"""

from __future__ import annotations

import cv2
import numpy as np

from viewsynth.camera import CameraModel
from viewsynth.scene import Plane, homography_dst_from_src

MIN_OVERLAP_PX = 200
DARK_LEVEL = 24  # background pixels at or below this (0..255) in any channel are not compared
MAX_GAIN = 1.5  # a pair ratio beyond this (or below its inverse) is a mismatch, not an exposure
WORK_WIDTH_PX = 256  # the pairwise means are measured on images about this wide


def _small(cam: CameraModel, img: np.ndarray, width: int) -> tuple[CameraModel, np.ndarray]:
    w, h = cam.image_size_wh
    s = min(1.0, width / float(w))
    if s >= 1.0:
        return cam, img
    sc = cam.scaled(s)
    return sc, cv2.resize(img, sc.image_size_wh, interpolation=cv2.INTER_AREA)


def pair_ratio(cam_i: CameraModel, bg_i: np.ndarray, mask_i: np.ndarray, cam_j: CameraModel, bg_j: np.ndarray,
               mask_j: np.ndarray, plane: Plane, work_width_px: int = WORK_WIDTH_PX) -> tuple[np.ndarray, int]:
    """Per-channel ``mean_j / mean_i`` over the background both cameras see.

    Args:
        cam_i, cam_j: the two cameras (distortion is ignored at this scale).
        bg_i, bg_j: (H, W, 3) uint8 RGB backgrounds (or photos).
        mask_i, mask_j: (H, W) uint8 subject masks (255 = subject), excluded.
        plane: camera i's background plane, used to map j's image into i.

    Returns:
        (3,) ratio and the number of pixels it was measured on (0: no overlap, ratio ones).
    """
    ci, bi = _small(cam_i, bg_i, work_width_px)
    _, mi = _small(cam_i, mask_i, work_width_px)
    cj, bj = _small(cam_j, bg_j, work_width_px)
    _, mj = _small(cam_j, mask_j, work_width_px)
    H = homography_dst_from_src(cj, ci, plane)  # j from i: WARP_INVERSE_MAP brings j's image into i
    wh = ci.image_size_wh
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    bj_in_i = cv2.warpPerspective(bj, H, wh, flags=flags, borderMode=cv2.BORDER_CONSTANT)
    valid = cv2.warpPerspective(np.full(bj.shape[:2], 255, np.uint8), H, wh, flags=flags,
                                borderMode=cv2.BORDER_CONSTANT) == 255
    mj_in_i = cv2.warpPerspective(mj, H, wh, flags=flags, borderMode=cv2.BORDER_CONSTANT)
    k = np.ones((5, 5), np.uint8)
    subject = cv2.dilate(np.maximum(mi, mj_in_i), k, iterations=2) > 0
    a, b = bi.astype(np.float64), bj_in_i.astype(np.float64)
    # dark pixels carry noise, not exposure (a black backdrop would give random casts); clipped ones lie
    ok = valid & ~subject & np.all((a > DARK_LEVEL) & (a < 251) & (b > DARK_LEVEL) & (b < 251), axis=2)
    n = int(ok.sum())
    if n < MIN_OVERLAP_PX:
        return np.ones(3), n
    return b[ok].mean(axis=0) / np.maximum(a[ok].mean(axis=0), 1e-6), n


def solve_gains(n_cams: int, pairs: list[tuple[int, int, np.ndarray, float]]) -> np.ndarray:
    """Least-squares gains from pairwise ratios.

    Args:
        n_cams: number of cameras.
        pairs: (i, j, ratio (3,) = mean_j / mean_i, weight) for each measured pair.

    Returns:
        (n_cams, 3) gains with geometric mean 1 per channel; cameras in no pair get 1.
    """
    G = np.ones((n_cams, 3))
    if not pairs:
        return G
    rows, rhs, wts = [], [], []
    for i, j, ratio, w in pairs:
        r = np.zeros(n_cams)
        r[i], r[j] = 1.0, -1.0  # log g_i - log g_j = log(mean_j / mean_i)
        rows.append(r)
        rhs.append(np.log(np.maximum(np.asarray(ratio, float), 1e-6)))
        wts.append(np.sqrt(max(float(w), 0.0)))
    A = np.array(rows) * np.array(wts)[:, None]
    b = np.array(rhs) * np.array(wts)[:, None]
    A = np.vstack([A, np.ones((1, n_cams))])  # sum of log gains = 0
    b = np.vstack([b, np.zeros((1, 3))])
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    return np.exp(x)


def match_colours(cameras: dict[str, CameraModel], order: list[str], backgrounds: dict[str, np.ndarray],
                  masks: dict[str, np.ndarray], plane_for, closed: bool = False) -> tuple[dict[str, np.ndarray], dict]:
    """Gains that make adjacent cameras agree on the background they share.

    Args:
        cameras: by id.
        order: the cameras in path order; adjacent ones are compared (and last with first if ``closed``).
        backgrounds: (H, W, 3) uint8 RGB backgrounds by id.
        masks: (H, W) uint8 subject masks by id.
        plane_for: callable ``cam_id -> Plane`` (that camera's background plane).

    Returns:
        ``{cam: gain (3,)}`` and a report ``{"pairs": [{"i", "j", "ratio", "pixels"}]}``.
    """
    names = [c for c in order if c in backgrounds]
    idx = {c: k for k, c in enumerate(names)}
    links = list(zip(names[:-1], names[1:]))
    if closed and len(names) > 2:
        links.append((names[-1], names[0]))
    pairs, report = [], []
    for a, b in links:
        ratio, n = pair_ratio(cameras[a], backgrounds[a], masks[a], cameras[b], backgrounds[b], masks[b], plane_for(a))
        plausible = bool(np.all((ratio < MAX_GAIN) & (ratio > 1.0 / MAX_GAIN)))
        report.append({"i": a, "j": b, "ratio": np.round(ratio, 4).tolist(), "pixels": n, "used": plausible and n >= MIN_OVERLAP_PX})
        if n >= MIN_OVERLAP_PX and plausible:
            pairs.append((idx[a], idx[b], ratio, float(n)))
    G = solve_gains(len(names), pairs)
    return {c: G[idx[c]] for c in names}, {"pairs": report}


def mean_luma(rgb: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean Rec. 601 luma of an RGB image (optionally inside ``mask``).

    Luma is linear in R, G, B, so its mean is the luma of the channel means (``cv2.mean``).
    """
    img = np.ascontiguousarray(rgb)
    m = None if mask is None else np.ascontiguousarray(mask).astype(bool).view(np.uint8)
    if m is not None and not m.any():
        return float("nan")
    r, g, b, _ = cv2.mean(img, mask=m)
    return float(r * 0.299 + g * 0.587 + b * 0.114)


def brightness_jumps(frames_luma: np.ndarray, switch_frames: np.ndarray) -> dict:
    """Frame-to-frame brightness change at the switch frames and elsewhere.

    Args:
        frames_luma: (l,) mean luma per frame.
        switch_frames: indices k where the nearest real camera changes between k - 1 and k.

    Returns:
        ``{"switch_mean", "switch_max", "other_median", "overall_max"}`` absolute luma steps (0..255).
    """
    y = np.asarray(frames_luma, float)
    d = np.abs(np.diff(y))
    sw = np.asarray(switch_frames, int)
    sw = sw[(sw >= 1) & (sw < len(y))]
    at = d[sw - 1] if len(sw) else np.zeros(0)
    other = np.delete(d, sw - 1) if len(sw) else d
    return {
        "switch_mean": float(at.mean()) if len(at) else 0.0,
        "switch_max": float(at.max()) if len(at) else 0.0,
        "other_median": float(np.median(other)) if len(other) else 0.0,
        "overall_max": float(d.max()) if len(d) else 0.0,
    }
