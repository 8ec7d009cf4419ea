"""Two-view novel view synthesis: disparity, point cloud, rigid motion, z-buffered projection, holes.

The method of the report "Novel View Generation Using Sparse Views": from a rectified stereo
pair, compute disparity, turn it into a point cloud, move the cloud by a rigid transform,
project it into the new view, mark what no point reached as holes (255) and inpaint them
(``viewsynth.inpaint``).

Convention:
    Rectified pair: the right camera is the left one translated by ``+baseline`` along the
    left camera's x axis; a left pixel ``(x, y)`` with disparity ``d > 0`` is seen in the right
    image at ``(x - d, y)``; the right view's own disparity ``d_R`` maps a right pixel
    ``(x, y)`` to the left pixel ``(x + d_R, y)``. Depth ``z = f * baseline / d``.
    Poses are ``cam_from_world`` as in ``viewsynth.camera``: ``x_new = R x_src + t``.
    Images are RGB ``uint8 (H, W, 3)``; disparities ``float32 (H, W)`` in pixels with ``NaN``
    (or ``<= 0``) for unknown; hole masks ``uint8 (H, W)``, 255 = hole.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from viewsynth.imageio import rgb_from_bgr
from viewsynth.inpaint import inpaint_background

#: Left-right consistency tolerance, pixels.
LR_TOLERANCE_PX = 1.0
#: Occlusion test tolerance when sampling the source view, pixels of disparity.
OCCLUSION_TOLERANCE_PX = 1.0
#: Largest cost volume (padded width x height x disparities) for SGBM's full 8-path mode
#: (about 3 bytes a cell: 64 M cells is about 200 MB); larger pairs use the 3-way mode.
SGBM_FULL_MAX_CELLS = 64_000_000


def _check_image(name: str, img: np.ndarray, ndim: tuple[int, ...] = (2, 3)) -> None:
    if not isinstance(img, np.ndarray) or img.ndim not in ndim:
        raise ValueError(f"{name} must be an (H, W) or (H, W, 3) array, got shape {getattr(img, 'shape', None)}")


def _check_same_size(a: np.ndarray, b: np.ndarray, what: str = "images") -> None:
    if a.shape[:2] != b.shape[:2]:
        raise ValueError(f"{what} differ in size: {a.shape[1]}x{a.shape[0]} vs {b.shape[1]}x{b.shape[0]}")


def _gray(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)


# ---------------------------------------------------------------------------------------------
# Disparity range
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DisparityRange:
    """The disparity search range of a pair, pixels: ``min_px <= d < min_px + count_px``.

    ``count_px`` is a positive multiple of 16 (OpenCV's SGBM requirement).
    """

    min_px: int
    count_px: int

    @property
    def max_px(self) -> int:
        return self.min_px + self.count_px - 1


def estimate_disparity_range(left: np.ndarray, right: np.ndarray, max_features: int = 4000,
                             margin: float = 0.15) -> DisparityRange:
    """Estimate a rectified pair's disparity range from sparse SIFT matches.

    Matches that pass Lowe's ratio test and lie on the same row (within 1.5 px) give
    horizontal offsets ``x_left - x_right``. The low end is their 0.5th percentile; the high
    end the largest offset below 1.5 x the 99.5th percentile + 8 px (gross mismatches are
    dropped, thin near objects kept); both are widened by ``margin`` of the span plus 4 px.
    The pair's own content decides, no per-scene constant.

    Args:
        left, right: (H, W) or (H, W, 3) uint8 rectified images of the same size.
        max_features: SIFT features per image.
        margin: extra fraction of the span on each side.

    Returns:
        The range; ``min_px >= 0`` (the right camera is to the right of the left one).

    Raises:
        ValueError: too few row-consistent matches to decide (fewer than 20).
    """
    _check_image("left", left)
    _check_image("right", right)
    _check_same_size(left, right)
    sift = cv2.SIFT_create(max_features)
    kl, dl = sift.detectAndCompute(_gray(left), None)
    kr, dr = sift.detectAndCompute(_gray(right), None)
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        raise ValueError("too few features to estimate the disparity range; give --max-disparity")
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(dl, dr, k=2)
    good = [m[0] for m in matches if len(m) == 2 and m[0].distance < 0.75 * m[1].distance]
    pl = np.array([kl[m.queryIdx].pt for m in good], dtype=np.float64).reshape(-1, 2)
    pr = np.array([kr[m.trainIdx].pt for m in good], dtype=np.float64).reshape(-1, 2)
    dx = pl[:, 0] - pr[:, 0]
    same_row = (np.abs(pl[:, 1] - pr[:, 1]) < 1.5) & (dx > -2)
    if same_row.sum() < 20:
        raise ValueError(
            f"only {int(same_row.sum())} row-consistent matches: the pair may not be rectified; "
            "give --max-disparity or --calib"
        )
    dx = dx[same_row]
    lo, hi = np.percentile(dx, [0.5, 99.5])
    # A few true matches lie beyond the 99.5th percentile (thin near objects); keep the
    # largest offset that is not a gross outlier (more than 1.5x that percentile, + 8 px).
    hi = float(dx[dx <= 1.5 * hi + 8].max())
    span = max(hi - lo, 1.0)
    d_min = max(0, int(np.floor(lo - margin * span - 4)))
    d_max = int(np.ceil(hi + margin * span + 4))
    count = max(16, int(np.ceil((d_max - d_min + 1) / 16.0)) * 16)
    return DisparityRange(d_min, count)


def range_from_max(max_disparity_px: int) -> DisparityRange:
    """The range ``0 .. max_disparity_px`` rounded up to a multiple of 16."""
    if max_disparity_px <= 0:
        raise ValueError(f"max disparity must be positive, got {max_disparity_px}")
    return DisparityRange(0, int(np.ceil((max_disparity_px + 1) / 16.0)) * 16)


# ---------------------------------------------------------------------------------------------
# Disparity
# ---------------------------------------------------------------------------------------------


def sgbm_disparity(left: np.ndarray, right: np.ndarray, drange: DisparityRange, block_size: int = 5,
                   uniqueness_ratio: int = 10, speckle_window: int = 100, speckle_range: int = 2,
                   disp12_max_diff: int = -1, pad_left: bool = True, mode: str = "auto") -> np.ndarray:
    """Left view disparity by OpenCV's semi-global block matching.

    Args:
        left, right: (H, W) or (H, W, 3) uint8 rectified images.
        drange: the disparity search range.
        block_size: odd matching window, pixels.
        pad_left: match the left border too (OpenCV leaves its ``min + count`` leftmost
            columns without disparity) against an edge-replicated margin; ``False`` = OpenCV's
            plain output (the naive baseline).
        mode: ``"full"`` (8 paths, ``MODE_HH``), ``"3way"`` (``MODE_SGBM_3WAY``), or
            ``"auto"``: full when the cost volume has at most ``SGBM_FULL_MAX_CELLS`` cells.

    Returns:
        (H, W) float32 disparity of the left view, pixels; ``NaN`` where SGBM gave none.
    """
    _check_image("left", left)
    _check_image("right", right)
    _check_same_size(left, right)
    channels = 1 if left.ndim == 2 else 3
    pad = drange.min_px + drange.count_px if pad_left else 0
    if mode == "auto":
        cells = (left.shape[1] + pad) * left.shape[0] * drange.count_px
        mode = "full" if cells <= SGBM_FULL_MAX_CELLS else "3way"
    modes = {"full": cv2.STEREO_SGBM_MODE_HH, "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY}
    if mode not in modes:
        raise ValueError(f"SGBM mode must be auto, full or 3way, got {mode!r}")
    matcher = cv2.StereoSGBM_create(
        minDisparity=drange.min_px, numDisparities=drange.count_px, blockSize=block_size,
        P1=8 * channels * block_size**2, P2=32 * channels * block_size**2,
        disp12MaxDiff=disp12_max_diff, uniquenessRatio=uniqueness_ratio,
        speckleWindowSize=speckle_window, speckleRange=speckle_range,
        mode=modes[mode],
    )
    # OpenCV leaves the leftmost min + count columns without disparity; pad both images on the
    # left (edge replicated) so that those columns are matched too, then crop.
    border = cv2.BORDER_REPLICATE
    lp = cv2.copyMakeBorder(np.ascontiguousarray(left), 0, 0, pad, 0, border)
    rp = cv2.copyMakeBorder(np.ascontiguousarray(right), 0, 0, pad, 0, border)
    raw = matcher.compute(lp, rp)[:, pad:].astype(np.float32) / 16.0
    raw[raw < drange.min_px] = np.nan
    return raw


def right_disparity(left: np.ndarray, right: np.ndarray, drange: DisparityRange, **sgbm_options) -> np.ndarray:
    """The right view's own disparity (positive), by matching the mirrored pair.

    Returns:
        (H, W) float32, pixels: right pixel ``(x, y)`` matches left pixel ``(x + d, y)``.
    """
    flipped = sgbm_disparity(right[:, ::-1].copy(), left[:, ::-1].copy(), drange, **sgbm_options)
    return flipped[:, ::-1].copy()


def left_right_check(disp_left: np.ndarray, disp_right: np.ndarray, tolerance_px: float = LR_TOLERANCE_PX,
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Invalidate disparities that the other view does not confirm.

    Args:
        disp_left: (H, W) float32 left disparity, ``NaN`` = unknown.
        disp_right: (H, W) float32 right disparity (positive), ``NaN`` = unknown.
        tolerance_px: largest accepted ``|d_L(x) - d_R(x - d_L(x))|``.

    Returns:
        The two disparities with unconfirmed pixels set to ``NaN``.
    """
    _check_same_size(disp_left, disp_right, "disparities")
    h, w = disp_left.shape

    def check(d_a: np.ndarray, d_b: np.ndarray, sign: float) -> np.ndarray:
        xs = np.arange(w, dtype=np.float32)[None, :]
        with np.errstate(invalid="ignore"):
            xb = np.rint(xs + sign * d_a)
        ok = np.isfinite(xb) & (xb >= 0) & (xb < w)
        xb_i = np.where(ok, xb, 0).astype(np.intp)
        other = np.take_along_axis(d_b, xb_i, axis=1)
        with np.errstate(invalid="ignore"):
            ok &= np.abs(other - d_a) <= tolerance_px
        return np.where(ok, d_a, np.nan).astype(np.float32)

    return check(disp_left, disp_right, -1.0), check(disp_right, disp_left, +1.0)


def fill_background(disp: np.ndarray) -> np.ndarray:
    """Fill unknown disparities along each row from the background (smaller disparity) side.

    An unknown run takes the smaller of the nearest known disparities to its left and right
    (occlusions belong to the farther surface); a run touching the border takes its one
    neighbour; a row with no known value takes the image's median.

    Args:
        disp: (H, W) float32, ``NaN`` = unknown.

    Returns:
        (H, W) float32 with no ``NaN`` (all ``NaN`` in, zeros out).
    """
    d = np.asarray(disp, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got {d.shape}")
    known = np.isfinite(d)
    if not known.any():
        return np.zeros_like(d)
    h, w = d.shape
    idx = np.where(known, np.arange(w)[None, :], -1)
    left_idx = np.maximum.accumulate(idx, axis=1)
    idx_r = np.where(known, np.arange(w)[None, :], w)
    right_idx = np.minimum.accumulate(idx_r[:, ::-1], axis=1)[:, ::-1]
    rows = np.arange(h)[:, None]
    from_left = np.where(left_idx >= 0, d[rows, np.clip(left_idx, 0, w - 1)], np.inf)
    from_right = np.where(right_idx < w, d[rows, np.clip(right_idx, 0, w - 1)], np.inf)
    fill = np.minimum(from_left, from_right)
    fill[~np.isfinite(fill)] = np.nanmedian(d)
    return np.where(known, d, fill).astype(np.float32)


@dataclass
class StereoDisparity:
    """Disparities of a rectified pair, each (H, W) float32, pixels.

    Attributes:
        left: dense left disparity (left-right checked, unknowns filled from the background,
            median filtered): the command's ``disparity.npy``.
        right: the same for the right view (positive; right x + d = left x).
        left_measured: SGBM's own left disparity, ``NaN`` where it found no match (its
            uniqueness and speckle filters): the points the novel view is built from.
    """

    left: np.ndarray
    right: np.ndarray
    left_measured: np.ndarray


def compute_disparity(left: np.ndarray, right: np.ndarray, drange: DisparityRange, block_size: int = 5,
                      median_px: int = 5) -> StereoDisparity:
    """Disparities of a rectified pair: measured, and dense + consistency-checked.

    Steps: SGBM both ways (the right view's by matching the mirrored pair), left-right check,
    row-wise fill from the background side, median filter (edges kept, streaks of the fill
    removed).

    Args:
        left, right: (H, W, 3) uint8 RGB rectified images of the same size.
        drange: disparity search range.
        block_size: SGBM window, pixels.
        median_px: median filter size (3 or 5; 0 = none).

    Returns:
        The disparities.
    """
    dl_raw = sgbm_disparity(left, right, drange, block_size=block_size)
    dr_raw = right_disparity(left, right, drange, block_size=block_size)
    dl, dr = left_right_check(dl_raw, dr_raw)
    dense = []
    for d in (dl, dr):
        filled = fill_background(d)
        if median_px:
            filled = cv2.medianBlur(filled, median_px)
        dense.append(filled)
    return StereoDisparity(dense[0], dense[1], dl_raw)


# ---------------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------------


def disparity_to_depth(disp: np.ndarray, focal_px: float, baseline: float) -> np.ndarray:
    """Depth ``z = f * B / d`` along the optical axis, the baseline's units; ``NaN`` where ``d <= 0``."""
    d = np.asarray(disp, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = focal_px * baseline / d
    z[~(d > 0)] = np.nan
    return z


def depth_to_points(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth map to 3D points in the camera frame.

    Args:
        depth: (H, W) depth along the optical axis, ``NaN`` = none.
        K: (3, 3) intrinsics, pixels.

    Returns:
        (N, 3) float64 points (camera frame, depth units) and (N, 2) int pixel ``(x, y)``.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    h, w = depth.shape
    ys, xs = np.nonzero(np.isfinite(depth) & (depth > 0))
    z = depth[ys, xs]
    x = (xs - K[0, 2]) / K[0, 0] * z
    y = (ys - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1), np.stack([xs, ys], axis=1)


def disparity_to_points(disp: np.ndarray, K: np.ndarray, baseline: float,
                        image: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Point cloud of a rectified left view.

    Args:
        disp: (H, W) float32 left disparity, pixels (``<= 0`` or ``NaN`` = none).
        K: (3, 3) rectified left intrinsics, pixels.
        baseline: distance between the camera centres, output units.
        image: optional (H, W, 3) uint8 colours.

    Returns:
        (N, 3) float64 points in the left camera frame and (N, 3) uint8 colours or ``None``.
    """
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    depth = disparity_to_depth(disp, K[0, 0], baseline)
    pts, px = depth_to_points(depth, K)
    cols = None if image is None else image[px[:, 1], px[:, 0]].reshape(-1, image.shape[2] if image.ndim == 3 else 1)
    return pts, cols


def rigid_transform(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``R @ p + t`` for each row: points from the source frame into the target frame.

    Args:
        points: (N, 3).
        R: (3, 3) rotation ``target_from_source``.
        t: (3,) translation, the points' units.

    Returns:
        (N, 3) float64.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {P.shape}")
    return P @ np.asarray(R, dtype=np.float64).reshape(3, 3).T + np.asarray(t, dtype=np.float64).reshape(3)


def pose_from_vector(rvec_tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) from ``(rx, ry, rz, tx, ty, tz)``: a Rodrigues rotation vector (radians) and a translation."""
    v = np.asarray(rvec_tvec, dtype=np.float64).ravel()
    if v.size != 6:
        raise ValueError(f"a pose needs 6 numbers rx,ry,rz,tx,ty,tz; got {v.size}")
    R, _ = cv2.Rodrigues(v[:3].reshape(3, 1))
    return R, v[3:].copy()


def splat_depth(points_cam: np.ndarray, K: np.ndarray, size_wh: tuple[int, int],
                footprint_px: np.ndarray | float = 1.0, max_splat_px: int = 5,
                values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Z-buffered splat projection of points into a camera.

    A point projected at ``(u, v)`` covers every pixel whose centre lies within
    ``r = footprint / 2 + 0.25`` of it along x and y (a square splat), so that points spaced
    up to 1.5 footprints apart leave no cracks while a point landing exactly on a pixel centre
    of a same-size grid covers that pixel alone. The nearest point (smallest depth) wins.

    Args:
        points_cam: (N, 3) points in the target camera frame.
        K: (3, 3) target intrinsics, pixels.
        size_wh: target image (width, height), pixels.
        footprint_px: () or (N,) size of each point's source pixel seen from the target, pixels
            (``f_target / f_source * z_source / z_target``; see ``splat_footprint``).
        max_splat_px: largest splat side, pixels.
        values: optional (N,) or (N, C) values carried along with the winning point (colours).

    Returns:
        (H, W) float64 depth (``NaN`` = no point) and (H, W, C) values of the winners (zeros
        where none) or ``None``.
    """
    P = np.asarray(points_cam, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {P.shape}")
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    w, h = (int(s) for s in size_wh)
    foot = np.broadcast_to(np.asarray(footprint_px, dtype=np.float64), (len(P),))
    front = P[:, 2] > 1e-12
    P, foot = P[front], foot[front]
    vals = None if values is None else np.asarray(values)[front].reshape(int(front.sum()), -1)
    z = P[:, 2]
    u = K[0, 0] * P[:, 0] / z + K[0, 2]
    v = K[1, 1] * P[:, 1] / z + K[1, 2]
    r = np.minimum(np.nan_to_num(foot, nan=1.0) / 2.0 + 0.25, max_splat_px / 2.0)
    x_lo, x_hi = np.ceil(u - r), np.floor(u + r)
    y_lo, y_hi = np.ceil(v - r), np.floor(v + r)
    keep = (x_hi >= 0) & (x_lo < w) & (y_hi >= 0) & (y_lo < h)
    keep &= np.isfinite(u) & np.isfinite(v)
    P, z, x_lo, x_hi, y_lo, y_hi = P[keep], z[keep], x_lo[keep], x_hi[keep], y_lo[keep], y_hi[keep]
    if vals is not None:
        vals = vals[keep]
    x_lo, x_hi, y_lo, y_hi = (a.astype(np.int64) for a in (x_lo, x_hi, y_lo, y_hi))
    lin_parts, pid_parts = [], []
    for dy in range(max_splat_px):
        for dx in range(max_splat_px):
            xx, yy = x_lo + dx, y_lo + dy
            ok = (xx <= x_hi) & (yy <= y_hi) & (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
            if not ok.any():
                continue
            lin_parts.append(yy[ok] * w + xx[ok])
            pid_parts.append(np.nonzero(ok)[0])
    depth = np.full(h * w, np.inf)
    lin = np.concatenate(lin_parts) if lin_parts else np.zeros(0, np.int64)
    pid = np.concatenate(pid_parts) if pid_parts else np.zeros(0, np.int64)
    np.minimum.at(depth, lin, z[pid])
    out_vals = None
    if vals is not None:
        winner = np.full(h * w, -1, dtype=np.int64)
        hit = z[pid] == depth[lin]
        winner[lin[hit]] = pid[hit]
        out_vals = np.zeros((h * w, vals.shape[1]), dtype=vals.dtype)
        got = winner >= 0
        out_vals[got] = vals[winner[got]]
        out_vals = out_vals.reshape(h, w, vals.shape[1])
    depth[~np.isfinite(depth)] = np.nan
    return depth.reshape(h, w), out_vals


def splat_footprint(z_source: np.ndarray, z_target: np.ndarray, focal_source_px: float,
                    focal_target_px: float) -> np.ndarray:
    """Size in target pixels of a source pixel: ``f_t / f_s * z_s / z_t`` (the splat size)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return (focal_target_px / focal_source_px) * np.asarray(z_source) / np.asarray(z_target)


def sample_source(depth_novel: np.ndarray, K_novel: np.ndarray, R_src_from_novel: np.ndarray,
                  t_src_from_novel: np.ndarray, image_src: np.ndarray, K_src: np.ndarray,
                  disp_src: np.ndarray | None = None, focal_baseline: float | None = None,
                  occlusion_tolerance_px: float = OCCLUSION_TOLERANCE_PX,
                  valid_src: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Backward warp: colour each novel pixel of known depth from the source image.

    The novel pixel is lifted to 3D with its depth, moved into the source camera and
    sampled bilinearly. It is a hole when it has no depth, falls outside the source image,
    or (with ``disp_src``) the source sees a nearer surface there: the source disparity at
    the sample exceeds the point's own ``focal_baseline / z_src`` by more than the tolerance.

    Args:
        depth_novel: (H, W) depth of the novel view, ``NaN`` = none.
        K_novel: (3, 3) novel intrinsics.
        R_src_from_novel, t_src_from_novel: (3, 3), (3,): ``x_src = R x_novel + t``.
        image_src: (Hs, Ws, 3) uint8 source (rectified left) image.
        K_src: (3, 3) source intrinsics.
        disp_src: optional (Hs, Ws) float32 source disparity, pixels, for the occlusion test.
        focal_baseline: ``f_src * baseline`` (pixels x units) that turns depth into disparity.
        valid_src: optional (Hs, Ws) bool, source pixels that hold image content (rectified border).

    Returns:
        (H, W, 3) uint8 colours (zeros in holes) and (H, W) uint8 hole mask (255 = hole).
    """
    h, w = depth_novel.shape
    pts, px = depth_to_points(depth_novel, K_novel)
    ps = rigid_transform(pts, R_src_from_novel, t_src_from_novel)
    Ks = np.asarray(K_src, dtype=np.float64).reshape(3, 3)
    hs, ws = image_src.shape[:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        us = Ks[0, 0] * ps[:, 0] / ps[:, 2] + Ks[0, 2]
        vs = Ks[1, 1] * ps[:, 1] / ps[:, 2] + Ks[1, 2]
    ok = (ps[:, 2] > 0) & (us >= -0.5) & (us <= ws - 0.5) & (vs >= -0.5) & (vs <= hs - 0.5)
    ui = np.clip(np.rint(np.nan_to_num(us)), 0, ws - 1).astype(np.intp)
    vi = np.clip(np.rint(np.nan_to_num(vs)), 0, hs - 1).astype(np.intp)
    if valid_src is not None:
        ok &= np.asarray(valid_src, bool)[vi, ui]
    if disp_src is not None and focal_baseline is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            d_pt = focal_baseline / ps[:, 2]
            seen = disp_src[vi, ui]
            ok &= ~(seen > d_pt + occlusion_tolerance_px)
    map_x = np.full((h, w), -1e4, dtype=np.float32)
    map_y = np.full((h, w), -1e4, dtype=np.float32)
    map_x[px[ok, 1], px[ok, 0]] = us[ok]
    map_y[px[ok, 1], px[ok, 0]] = vs[ok]
    colours = cv2.remap(image_src, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    holes = np.full((h, w), 255, dtype=np.uint8)
    holes[px[ok, 1], px[ok, 0]] = 0
    colours[holes > 0] = 0
    return colours, holes


# ---------------------------------------------------------------------------------------------
# Rectification
# ---------------------------------------------------------------------------------------------


@dataclass
class Rectification:
    """Rectifying maps of a calibrated pair and the rectified geometry.

    Attributes:
        K_rect: (3, 3) intrinsics shared by both rectified views, pixels.
        baseline: distance between the camera centres, the calibration's units.
        R_rect_from_left, R_rect_from_right: (3, 3) rotations into the rectified frames.
        maps_left, maps_right: ``cv2.remap`` maps (x, y), each (H, W) float32.
        size_wh: the images' (width, height).
        valid_left: (H, W) bool, rectified left pixels that come from inside the image.
    """

    K_rect: np.ndarray
    baseline: float
    R_rect_from_left: np.ndarray
    R_rect_from_right: np.ndarray
    maps_left: tuple[np.ndarray, np.ndarray]
    maps_right: tuple[np.ndarray, np.ndarray]
    size_wh: tuple[int, int]
    valid_left: np.ndarray


def stereo_rectification(K_left: np.ndarray, dist_left: np.ndarray, K_right: np.ndarray, dist_right: np.ndarray,
                         R_right_from_left: np.ndarray, t_right_from_left: np.ndarray,
                         size_wh: tuple[int, int]) -> Rectification:
    """Rectify a horizontal stereo pair (``cv2.stereoRectify``, zero disparity at infinity).

    ``alpha = 1``: every source pixel stays in the rectified views (none of the field of view
    is lost for the synthesis); ``valid_left`` tells the black border apart.

    Args:
        K_left, K_right: (3, 3) intrinsics; dist_left, dist_right: (5,) distortion.
        R_right_from_left, t_right_from_left: ``x_right = R x_left + t`` (calibration units).
        size_wh: image (width, height), pixels.

    Raises:
        ValueError: the right camera is not to the right of the left one along x.
    """
    t = np.asarray(t_right_from_left, dtype=np.float64).reshape(3)
    R = np.asarray(R_right_from_left, dtype=np.float64).reshape(3, 3)
    centre_right_in_left = -R.T @ t
    if not (centre_right_in_left[0] > 0 and abs(centre_right_in_left[0]) >= abs(centre_right_in_left[1])):
        raise ValueError(
            f"the right camera's centre in the left frame is {np.round(centre_right_in_left, 4).tolist()}: "
            "expected a horizontal pair with the right camera at +x (are --left and --right swapped?)"
        )
    w, h = (int(v) for v in size_wh)
    R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
        np.asarray(K_left, np.float64), np.asarray(dist_left, np.float64), np.asarray(K_right, np.float64),
        np.asarray(dist_right, np.float64), (w, h), R, t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=1,
    )
    K_rect = P1[:, :3].copy()
    baseline = float(-P2[0, 3] / P2[0, 0])
    ml = cv2.initUndistortRectifyMap(K_left, dist_left, R1, K_rect, (w, h), cv2.CV_32FC1)
    mr = cv2.initUndistortRectifyMap(K_right, dist_right, R2, P2[:, :3], (w, h), cv2.CV_32FC1)
    ones = np.full((h, w), 255, np.uint8)
    valid = cv2.remap(ones, ml[0], ml[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) > 0
    return Rectification(K_rect, baseline, R1, R2, ml, mr, (w, h), valid)


def remap(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Apply ``cv2.remap`` maps (bilinear, black outside)."""
    return cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


# ---------------------------------------------------------------------------------------------
# Novel view
# ---------------------------------------------------------------------------------------------


@dataclass
class NovelView:
    """A synthesized view.

    Attributes:
        image: (H, W, 3) uint8 RGB, holes inpainted.
        warped: (H, W, 3) uint8 RGB before inpainting (zeros in holes).
        holes: (H, W) uint8, 255 = hole (no colour from the source).
        depth: (H, W) float64 depth of the novel view, ``NaN`` where none.
    """

    image: np.ndarray
    warped: np.ndarray
    holes: np.ndarray
    depth: np.ndarray


def invert_pose(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` of ``b_from_a`` -> ``a_from_b``: ``(R^T, -R^T t)``."""
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    return R.T, -R.T @ np.asarray(t, dtype=np.float64).reshape(3)


def render_novel_view(image_src: np.ndarray, disp_src: np.ndarray, K_src: np.ndarray, baseline: float,
                      R_novel_from_src: np.ndarray, t_novel_from_src: np.ndarray, K_novel: np.ndarray,
                      size_wh: tuple[int, int], disp_points: np.ndarray | None = None,
                      inpaint_method: str | None = "telea", valid_src: np.ndarray | None = None) -> NovelView:
    """Synthesize a new view of a rectified left image from its disparity.

    1. Point cloud: ``disp_points`` (default ``disp_src``) back-projected; pixels without
       a disparity give no point.
    2. Rigid transform into the novel camera; z-buffered splats sized by each point's
       footprint (no cracks when the surface comes nearer) -> the novel view's depth.
    3. Backward warp: every novel pixel with a depth takes the source colour (bilinear) where
       it reprojects, unless it falls outside the source or the source sees a nearer surface
       there (``disp_src`` larger than the point's disparity by more than 1 px: occlusion).
    4. Everything else is a hole (255), inpainted (Telea or Navier-Stokes).

    Args:
        image_src: (H, W, 3) uint8 rectified left image (the only source of colours).
        disp_src: (H, W) float32 dense left disparity, pixels (the occlusion test).
        K_src: (3, 3) rectified intrinsics; baseline: the pair's baseline (output units).
        R_novel_from_src, t_novel_from_src: ``x_novel = R x_src + t``.
        K_novel: (3, 3) novel intrinsics; size_wh: novel (width, height), pixels.
        disp_points: optional (H, W) float32 disparity of the pixels that become points
            (``NaN`` = none), e.g. only the measured ones.
        inpaint_method: ``"telea"``, ``"ns"``, or ``None`` (holes left black).
        valid_src: optional (H, W) bool, source pixels with image content (see ``Rectification``).

    Returns:
        The novel view.
    """
    _check_image("image_src", image_src, (3,))
    _check_same_size(image_src, disp_src, "image and disparity")
    K_src = np.asarray(K_src, dtype=np.float64).reshape(3, 3)
    K_novel = np.asarray(K_novel, dtype=np.float64).reshape(3, 3)
    pts_src, _ = disparity_to_points(disp_src if disp_points is None else disp_points, K_src, baseline)
    pts_novel = rigid_transform(pts_src, R_novel_from_src, t_novel_from_src)
    foot = splat_footprint(pts_src[:, 2], pts_novel[:, 2], K_src[0, 0], K_novel[0, 0])
    depth_novel, _ = splat_depth(pts_novel, K_novel, size_wh, foot)
    R_sn, t_sn = invert_pose(R_novel_from_src, t_novel_from_src)
    warped, holes = sample_source(depth_novel, K_novel, R_sn, t_sn, image_src, K_src, disp_src,
                                  K_src[0, 0] * baseline, valid_src=valid_src)
    image = warped.copy() if inpaint_method is None else inpaint_background(warped, holes, inpaint_method)[0]
    return NovelView(image, warped, holes, depth_novel)


def distortion_maps(K: np.ndarray, dist: np.ndarray, size_wh: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Where each pixel of a distorted image lies in the ideal pinhole image of the same ``K``.

    Args:
        K: (3, 3) intrinsics; dist: (5,) OpenCV distortion; size_wh: (width, height).

    Returns:
        ``(map_x, map_y)``, each (H, W) float32 pinhole pixel coordinates, for ``cv2.remap``
        of a pinhole rendering into the camera's own (distorted) image.
    """
    w, h = (int(v) for v in size_wh)
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    ys, xs = np.mgrid[0:h, 0:w]
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-8)
    und = cv2.undistortPoints(grid, K, np.asarray(dist, np.float64), None, None, K, criteria).reshape(h, w, 2)
    return und[..., 0].astype(np.float32), und[..., 1].astype(np.float32)


def pinhole_canvas(K: np.ndarray, maps: tuple[np.ndarray, np.ndarray], max_scale: float = 2.0
                   ) -> tuple[np.ndarray, tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """A pinhole image big enough to cover a distorted camera's view, and the maps into it.

    Returns:
        (3, 3) canvas intrinsics (``K`` with a shifted principal point), the canvas
        (width, height), and the ``maps`` shifted into canvas coordinates.
    """
    mx, my = maps
    h, w = mx.shape
    x0 = float(np.clip(np.floor(np.nanmin(mx)), -(max_scale - 1) * w / 2, 0))
    y0 = float(np.clip(np.floor(np.nanmin(my)), -(max_scale - 1) * h / 2, 0))
    x1 = float(np.clip(np.ceil(np.nanmax(mx)) + 1, w, w + (max_scale - 1) * w / 2))
    y1 = float(np.clip(np.ceil(np.nanmax(my)) + 1, h, h + (max_scale - 1) * h / 2))
    Kc = np.asarray(K, dtype=np.float64).reshape(3, 3).copy()
    Kc[0, 2] -= x0
    Kc[1, 2] -= y0
    return Kc, (int(x1 - x0), int(y1 - y0)), ((mx - x0).astype(np.float32), (my - y0).astype(np.float32))


def distort_view(view: NovelView, maps: tuple[np.ndarray, np.ndarray], inpaint_method: str = "telea") -> NovelView:
    """Resample a pinhole rendering into a distorted camera's image and inpaint its holes.

    Args:
        view: a ``NovelView`` rendered on the canvas of ``pinhole_canvas`` (not inpainted).
        maps: the canvas maps of ``pinhole_canvas``, each (H, W).

    Returns:
        The (H, W) view; a pixel is a hole if any canvas pixel it samples from is one.
    """
    mx, my = maps
    warped = cv2.remap(view.warped, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    holes_f = cv2.remap(view.holes.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                        borderValue=255.0)
    holes = np.where(holes_f > 0.5, 255, 0).astype(np.uint8)
    depth = cv2.remap(np.nan_to_num(view.depth, nan=0.0).astype(np.float32), mx, my, cv2.INTER_NEAREST,
                      borderMode=cv2.BORDER_CONSTANT).astype(np.float64)
    depth[depth <= 0] = np.nan
    warped[holes > 0] = 0
    return NovelView(inpaint_background(warped, holes, inpaint_method)[0], warped, holes, depth)


def forward_warp_baseline(image_src: np.ndarray, disp_raw: np.ndarray, K_src: np.ndarray, baseline: float,
                          R_novel_from_src: np.ndarray, t_novel_from_src: np.ndarray, K_novel: np.ndarray,
                          size_wh: tuple[int, int], inpaint_method: str = "telea") -> NovelView:
    """The naive method: SGBM points, forward splat of their colours, inpaint every hole.

    Args: as ``render_novel_view``; ``disp_raw`` may hold ``NaN`` (no point there). Each point
    paints the one or two pixels nearest to where it lands (``splat_depth`` with footprint 1).
    """
    K_src = np.asarray(K_src, dtype=np.float64).reshape(3, 3)
    pts, cols = disparity_to_points(disp_raw, K_src, baseline, image_src)
    pn = rigid_transform(pts, R_novel_from_src, t_novel_from_src)
    depth, vals = splat_depth(pn, K_novel, size_wh, 1.0, values=cols)
    holes = np.where(np.isfinite(depth), 0, 255).astype(np.uint8)
    warped = vals.astype(np.uint8)
    return NovelView(inpaint_background(warped, holes, inpaint_method)[0], warped, holes, depth)


def bad_pixel_rate(disp: np.ndarray, disp_true: np.ndarray, threshold_px: float) -> float:
    """Percentage of pixels of known ground truth (``> 0``) where ``|d - d_true| > threshold``."""
    _check_same_size(disp, disp_true, "disparity and ground truth")
    known = np.asarray(disp_true) > 0
    if not known.any():
        return float("nan")
    err = np.abs(np.nan_to_num(np.asarray(disp, np.float64), nan=-1e9) - disp_true)
    return float(100.0 * np.mean(err[known] > threshold_px))


def disparity_preview(disp: np.ndarray, drange: DisparityRange | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB false-colour picture of a disparity (near = warm), for looking."""
    d = np.nan_to_num(np.asarray(disp, np.float64), nan=0.0)
    lo = float(drange.min_px) if drange else float(np.nanmin(d))
    hi = float(drange.max_px) if drange else float(np.nanmax(d))
    g = np.clip((d - lo) / max(hi - lo, 1e-6) * 255.0, 0, 255).astype(np.uint8)
    return rgb_from_bgr(cv2.applyColorMap(g, cv2.COLORMAP_TURBO))
