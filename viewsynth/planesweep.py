"""Refining a depth map by photo-consistency with neighbouring cameras (a sweep around it).

A plane sweep whose "planes" follow the given depth map: hypothesis ``i`` puts every pixel at
``depth + offsets_m[i]``, the neighbour images are warped to the camera through it
(``cv2.remap``) and compared with the camera's image by normalised cross-correlation over a
square window (``cv2.boxFilter`` on the products, so every pixel's window costs the same). The
best hypothesis per pixel (with a parabola through its neighbours for a sub-step offset) is
kept where its NCC is high and the window has texture; elsewhere the input depth stays.

For a visual hull the true surface lies behind the hull (the hull contains the subject), so the
default sweep goes further behind than in front.

Convention:
    Depth float32 (H, W) camera z in world units, 0 = none; images RGB uint8 (H, W, 3),
    undistorted (pinhole). Offsets are along the camera's z, world units.
"""

from __future__ import annotations

import cv2
import numpy as np

from viewsynth.camera import CameraModel

MIN_TEXTURE_STD = 2.0  # grey levels: a flatter window says nothing about depth
DEFAULT_SWEEP = np.linspace(-0.005, 0.02, 21)  # offsets per unit of median depth (hull: behind), 0.125 % steps
# further behind, where the rig resolves it: a concavity the hull fills hides the surface deeper
# (dinoSR's neck and tail; docs/depth.md section 2)
DEFAULT_DEEP_SWEEP = np.linspace(0.025, 0.05, 6)


def _grey(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3:
        return img.astype(np.float32).mean(axis=2)
    return img.astype(np.float32)


def _box(a: np.ndarray, window_px: int) -> np.ndarray:
    return cv2.boxFilter(a, cv2.CV_32F, (window_px, window_px), borderType=cv2.BORDER_REFLECT)


def ncc_map(a: np.ndarray, b: np.ndarray, window_px: int, valid: np.ndarray | None = None,
            a_stats: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(H, W) float32 normalised cross-correlation of two (H, W) float32 images over a
    ``window_px`` square window centred on each pixel, in [-1, 1] (0 where either window is flat
    or, with ``valid`` (H, W) bool, where under half of the window is valid in ``b``).
    ``a_stats``: ``window_stats(a, window_px)``, when ``a`` is compared with many images."""
    mu_a, var_a = window_stats(a, window_px) if a_stats is None else a_stats
    mu_b, var_b = window_stats(b, window_px)
    cov = _box(a * b, window_px) - mu_a * mu_b
    den = np.sqrt(np.maximum(var_a, 0) * np.maximum(var_b, 0))
    flat = np.float32(MIN_TEXTURE_STD**2)
    ok = (var_a > flat) & (var_b > flat)
    if valid is not None:
        ok &= _box(valid.astype(np.float32), window_px) > 0.5
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok, cov / np.maximum(den, 1e-6), 0).astype(np.float32)


def window_stats(a: np.ndarray, window_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 mean and variance of ``a`` over a ``window_px`` square around each pixel."""
    mu = _box(a, window_px)
    return mu, _box(a * a, window_px) - mu * mu


def _ray_terms(cam: CameraModel, xs: np.ndarray, ys: np.ndarray, other: CameraModel) -> tuple[list, list]:
    """The neighbour's homogeneous coordinates of the camera's pixels (xs, ys) (h, w) at depth z
    are ``q_i = A_i z + b_i`` (affine in z): (A_0, A_1, A_2) (h, w) arrays and (b_0, b_1, b_2)."""
    Kinv = np.linalg.inv(cam.K)
    # world -> other: R_o (R^T (x_c - t)) + t_o = M x_c + b
    M = other.R @ cam.R.T
    b = other.t - M @ cam.t
    rx = Kinv[0, 0] * xs + Kinv[0, 1] * ys + Kinv[0, 2]
    ry = Kinv[1, 1] * ys + Kinv[1, 2]
    return ([(M[i, 0] * rx + M[i, 1] * ry + M[i, 2]).astype(np.float32) for i in range(3)],
            [np.float32(b[i]) for i in range(3)])


def _warp_to(terms: tuple[list, list], z: np.ndarray, other: CameraModel,
             other_grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The neighbour's grey image at the camera's pixels put at depth z (h, w) (``_ray_terms``
    of those pixels); returns the warped image and where it landed inside the neighbour's frame."""
    A, b = terms
    q = [A[i] * z + b[i] for i in range(3)]
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.float32(1.0) / q[2]
        u = (other.K[0, 0] * q[0] + other.K[0, 1] * q[1]) * iz + np.float32(other.K[0, 2])
        v = other.K[1, 1] * q[1] * iz + np.float32(other.K[1, 2])
    w, h = other.image_size_wh
    inside = (q[2] > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    u = np.where(inside, u, -16).astype(np.float32)
    v = np.where(inside, v, -16).astype(np.float32)
    return cv2.remap(other_grey, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT), inside


def shift_px(cam: CameraModel, other: CameraModel, x: float, y: float, z0: float, z1: float) -> float:
    """Pixels the point of the camera's pixel (x, y) moves in ``other`` between depths z0 and z1."""
    terms = _ray_terms(cam, np.array([[x]], np.float32), np.array([[y]], np.float32), other)
    uv = []
    for z in (z0, z1):
        q = [terms[0][i] * np.float32(z) + terms[1][i] for i in range(3)]
        uv.append(np.array([(other.K[0, 0] * q[0] + other.K[0, 1] * q[1]) / q[2], other.K[1, 1] * q[1] / q[2]]).ravel())
    return float(np.hypot(*(uv[1] - uv[0])))


def refine_depth_photo(depth: np.ndarray, cam: CameraModel, image: np.ndarray,
                       neighbours: list[tuple[CameraModel, np.ndarray]], offsets_m: np.ndarray | None = None,
                       window_px: int = 7, min_ncc: float = 0.4, median_px: int = 5,
                       spread_px: float = 12.0, deep_offsets_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Refine a depth map by a sweep of offsets around it, scored by NCC with neighbour images.

    Args:
        depth: (H, W) float32 camera z, 0 = none (e.g. ``viewsynth.hull.hull_depth``).
        cam: the camera of ``depth`` and ``image``.
        image: (H, W, 3) uint8 RGB (or (H, W) grey).
        neighbours: 1 or more (camera, (H', W', 3) uint8 image) pairs.
        offsets_m: (S,) depth offsets to try, world units, increasing (e.g. ``np.linspace(-0.002,
            0.008, 21)`` around a hull: the surface is behind it). Default ``DEFAULT_SWEEP`` times
            the median depth: from 0.5 % in front to 2 % behind, in 21 steps.
        window_px: NCC window side, odd (5 or 7).
        min_ncc: the best hypothesis is kept where its score is at least this (0.4: with the
            best n-1 of n neighbours and the spread below, 0.6 left more of the hull's own depth
            on dinoSR, docs/depth.md section 2).
        median_px: the chosen offsets are median-filtered over this window (0: not), against
            isolated wrong picks.
        spread_px: the kept offsets are spread to the pixels around them by a normalised
            Gaussian of this sigma (0: not): the surface moves as a whole instead of tearing
            (a depth jump) between kept and unkept pixels.
        deep_offsets_m: (D,) further offsets, increasing, beyond the last of ``offsets_m``, swept
            with them when they move the neighbours' samples (the median over the neighbours, at
            the depth's mean pixel and median depth) by ``window_px`` or more past the end of
            ``offsets_m``: the surface of a concavity a hull fills lies deeper, but hypotheses
            within a window of the near ones only add chances of a wrong pick on flat or striped
            windows (docs/depth.md section 2). Default, with the default ``offsets_m``:
            ``DEFAULT_DEEP_SWEEP`` times the median depth (2.5 to 5 % behind in 6 steps); else none.

    Returns:
        ((H, W) float32 refined depth, 0 where ``depth`` is 0; (H, W) float32 confidence in
        [0, 1]: the best score where kept, 0 where the input depth stayed).
    """
    depth = np.asarray(depth, np.float32)
    if offsets_m is None:
        z_med = float(np.median(depth[depth > 0])) if (depth > 0).any() else 1.0
        offsets_m = DEFAULT_SWEEP * z_med
        deep_offsets_m = DEFAULT_DEEP_SWEEP * z_med if deep_offsets_m is None else deep_offsets_m
    n_near = len(np.ravel(offsets_m))
    offsets = np.r_[np.ravel(offsets_m), np.ravel(deep_offsets_m) if deep_offsets_m is not None else []].astype(np.float32)
    if depth.ndim != 2 or (depth.shape[1], depth.shape[0]) != tuple(cam.image_size_wh):
        raise ValueError(f"depth {depth.shape} does not match camera {cam.name} {cam.image_size_wh}")
    if len(offsets) < 3 or np.any(np.diff(offsets) <= 0):
        raise ValueError(f"offsets_m must be 3 or more increasing values (then deep_offsets_m), got {offsets}")
    if not neighbours:
        raise ValueError("refine_depth_photo needs at least one neighbour")
    if window_px % 2 == 0 or window_px < 3:
        raise ValueError(f"window_px must be odd and >= 3, got {window_px}")
    valid = depth > 0
    conf = np.zeros(depth.shape, np.float32)
    if not valid.any():
        return depth.copy(), conf
    ys, xs = np.nonzero(valid)
    if len(offsets) > n_near:
        # the deep offsets only where they move the neighbours' samples by a window or more past
        # the near sweep's end: within a window the NCC cannot tell them from the near ones
        x_c, y_c, z_c = float(xs.mean()), float(ys.mean()), float(np.median(depth[valid]))
        moves = [shift_px(cam, c, x_c, y_c, z_c + offsets[n_near - 1], z_c + offsets[-1]) for c, _ in neighbours]
        if float(np.median(moves)) < window_px:
            offsets = offsets[:n_near]
    r = window_px
    y0, y1 = max(0, ys.min() - r), min(depth.shape[0], ys.max() + r + 1)
    x0, x1 = max(0, xs.min() - r), min(depth.shape[1], xs.max() + r + 1)
    d = depth[y0:y1, x0:x1]
    v = valid[y0:y1, x0:x1]
    gx, gy = np.meshgrid(np.arange(x0, x1, dtype=np.float32), np.arange(y0, y1, dtype=np.float32))
    ref = _grey(image)[y0:y1, x0:x1]
    greys = [(c, _grey(im), _ray_terms(cam, gx, gy, c)) for c, im in neighbours]
    ref_stats = window_stats(ref, window_px)
    scores = np.empty((len(offsets), *d.shape), np.float32)
    for i, off in enumerate(offsets):
        z = np.where(v, d + off, 0).astype(np.float32)
        total, worst = None, None
        for other, g, terms in greys:
            warped, inside = _warp_to(terms, z, other, g)
            ncc = ncc_map(ref, warped, window_px, inside & v, a_stats=ref_stats)
            total = ncc if total is None else total + ncc
            worst = ncc if worst is None else np.minimum(worst, ncc)
        # the mean of the best n-1 of n neighbours (one may not see the point); of the one, alone
        scores[i] = (total - worst) / np.float32(len(greys) - 1) if len(greys) > 1 else total
    best = np.argmax(scores, axis=0)
    s_best = np.take_along_axis(scores, best[None], 0)[0]
    # sub-step: a parabola through the best score and its two neighbours
    i0, i1 = np.clip(best - 1, 0, len(offsets) - 1), np.clip(best + 1, 0, len(offsets) - 1)
    s0 = np.take_along_axis(scores, i0[None], 0)[0]
    s1 = np.take_along_axis(scores, i1[None], 0)[0]
    den = s0 - 2 * s_best + s1
    inner = (best > 0) & (best < len(offsets) - 1) & (den < 0)
    frac = np.where(inner, 0.5 * (s0 - s1) / np.where(inner, den, -1), 0).astype(np.float32)
    step = np.interp(best + frac, np.arange(len(offsets)), offsets).astype(np.float32)
    keep = v & (s_best >= min_ncc) & (best > 0) & (best < len(offsets) - 1)  # an edge pick is out of range
    off = np.where(keep, step, 0).astype(np.float32)
    if median_px:
        off = np.where(keep, cv2.medianBlur(off, median_px), 0)
    if spread_px > 0:
        kw = keep.astype(np.float32) * np.clip(s_best, 0, 1)
        num = cv2.GaussianBlur(off * kw, (0, 0), spread_px)
        den = cv2.GaussianBlur(kw, (0, 0), spread_px)
        spread = np.where(den > 1e-3, num / np.maximum(den, 1e-6), 0).astype(np.float32)
        # kept pixels keep a share of their own pick, by how much evidence surrounds them
        off = np.where(keep, 0.5 * off + 0.5 * spread, spread)
    out = depth.copy()
    out[y0:y1, x0:x1] = np.where(v, d + off, 0)
    conf[y0:y1, x0:x1] = np.where(keep, np.clip(s_best, 0, 1), 0)
    return out, conf
