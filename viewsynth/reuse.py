"""Calibration reuse for a fixed rig: has any camera moved since the last shot? If not, cheap evidence.

SIFT on 8 images alone costs more than the warm budget (1 s), so the check compares each
camera's new frame with its previous one at low resolution: ORB matches between the two,
a RANSAC similarity fitted to them. A camera that did not move sees its background where it
was: the fitted transform is the identity within ``max_shift_px`` at the image corners and most
matches agree with it (the subject moves, the background does not). A moved camera (or a
changed scene) gives a transform away from the identity, or too few consistent matches.

The new foreground then comes from ORB triangulated with the known poses at low resolution
(``viewsynth.triangulate.triangulate_known(kind="orb")``), joined to the previous shot's
background points (the background of a fixed rig does not change between shots).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from viewsynth.parallel import thread_map
from viewsynth.triangulate import to_gray

CHECK_SIDE_PX = 320


@dataclass
class MoveCheck:
    """Result of ``camera_moved`` for one camera.

    Attributes:
        moved: True when the camera (or its view) changed and the calibration must not be reused.
        shift_px: largest corner displacement of the fitted transform, in full-resolution pixels.
        inliers: matches agreeing with the fitted transform.
        matches: ORB matches found.
        reason: one line, for the logs.
    """

    moved: bool
    shift_px: float
    inliers: int
    matches: int
    reason: str


def camera_moved(previous: np.ndarray, current: np.ndarray, max_shift_px: float = 2.0, min_inliers: int = 25,
                 side_px: int = CHECK_SIDE_PX, seed: int = 0) -> MoveCheck:
    """Compare a camera's new frame with its previous one (cheap: ORB at ``side_px``).

    Args:
        previous, current: (H, W, 3) RGB or (H, W) grey uint8 of the same camera.
        max_shift_px: largest corner displacement (full resolution) still called "not moved".
        min_inliers: fewer consistent matches than this means "moved" (cannot tell otherwise).
        side_px: the frames are downscaled so their longer side is this.

    Returns:
        MoveCheck.
    """
    a, b = to_gray(previous), to_gray(current)
    if a.shape != b.shape:
        return MoveCheck(True, float("inf"), 0, 0, f"image size changed from {a.shape[::-1]} to {b.shape[::-1]}")
    h, w = a.shape
    s = min(1.0, side_px / max(w, h))
    size = (max(1, round(w * s)), max(1, round(h * s)))
    a_s = cv2.resize(a, size, interpolation=cv2.INTER_AREA)
    b_s = cv2.resize(b, size, interpolation=cv2.INTER_AREA)
    orb = cv2.ORB_create(nfeatures=800, fastThreshold=10, edgeThreshold=15, patchSize=15)
    ka, da = orb.detectAndCompute(a_s, None)
    kb, db = orb.detectAndCompute(b_s, None)
    if da is None or db is None or len(ka) < 8 or len(kb) < 8:
        return MoveCheck(True, float("inf"), 0, 0, "too few ORB features to compare the frames (textureless view?)")
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(da, db)
    if len(matches) < min_inliers:
        return MoveCheck(True, float("inf"), 0, len(matches), f"only {len(matches)} ORB matches with the previous frame")
    pa = np.float32([ka[m.queryIdx].pt for m in matches])
    pb = np.float32([kb[m.trainIdx].pt for m in matches])
    cv2.setRNGSeed(seed)
    M, inl = cv2.estimateAffinePartial2D(pa, pb, method=cv2.RANSAC, ransacReprojThreshold=1.5, maxIters=500)
    if M is None:
        return MoveCheck(True, float("inf"), 0, len(matches), "no consistent transform between the frames")
    n_in = int(inl.sum())
    corners = np.float32([[0, 0], [size[0], 0], [0, size[1]], [size[0], size[1]]])
    moved_c = corners @ M[:, :2].T + M[:, 2]
    shift = float(np.linalg.norm(moved_c - corners, axis=1).max() / s)
    if n_in < min_inliers:
        return MoveCheck(True, shift, n_in, len(matches), f"only {n_in} matches agree on one transform")
    if shift > max_shift_px:
        return MoveCheck(True, shift, n_in, len(matches), f"the view shifted by {shift:.1f} px")
    return MoveCheck(False, shift, n_in, len(matches), f"static: {n_in}/{len(matches)} matches, shift {shift:.2f} px")


def rig_unchanged(previous: dict[str, np.ndarray], current: dict[str, np.ndarray], threads: int | None = None,
                  **kwargs) -> tuple[bool, dict[str, MoveCheck]]:
    """Every camera of ``current`` has a previous frame and did not move.

    Args:
        threads: cameras checked at once (``viewsynth.parallel.thread_map``).
        kwargs: ``camera_moved`` options.

    Returns:
        (unchanged, per-camera MoveCheck); a camera without a previous frame counts as moved.
    """
    def check(cam: str) -> MoveCheck:
        if cam not in previous:
            return MoveCheck(True, float("inf"), 0, 0, "no previous frame")
        return camera_moved(previous[cam], current[cam], **kwargs)

    cams = list(current)
    checks = dict(zip(cams, thread_map(check, cams, threads)))
    return (bool(checks) and not any(c.moved for c in checks.values())), checks


# --- silhouettes ------------------------------------------------------------------------------

def silhouette_evidence(points: np.ndarray, masks: dict[str, np.ndarray], cameras: dict, min_views: int = 2) -> np.ndarray:
    """(N,) float in [0, 1]: the fraction of the cameras seeing each point in which it falls on the
    subject's silhouette (0 for points seen by fewer than ``min_views`` cameras).

    Args:
        points: (N, 3) world points.
        masks: camera id -> (H, W) mask, float 0..1 or uint8 0..255 (subject high), at the camera's resolution.
        cameras: camera id -> CameraModel.
    """
    p = np.asarray(points, float).reshape(-1, 3)
    inside = np.zeros(len(p))
    seen = np.zeros(len(p))
    for name, m in masks.items():
        cam = cameras.get(name)
        if cam is None:
            continue
        m = np.asarray(m)
        thr = 127 if m.dtype == np.uint8 else 0.5
        uv, z = cam.project(p)
        h, w = m.shape[:2]
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        ui = np.round(uv[ok]).astype(int)
        seen[ok] += 1
        inside[np.flatnonzero(ok)] += m[ui[:, 1], ui[:, 0]] > thr
    with np.errstate(invalid="ignore", divide="ignore"):
        ev = np.where(seen >= min_views, inside / np.maximum(seen, 1), 0.0)
    return ev


def visual_hull_points(masks: dict[str, np.ndarray], cameras: dict, center: np.ndarray, half_extent: float,
                       grid: int = 64, tolerance_px: int = 3) -> np.ndarray:
    """Surface voxels of the visual hull of the subject's silhouettes with known poses.

    A voxel of a ``grid``^3 cube of half side ``half_extent`` around ``center`` is inside the hull
    when every camera that sees it (in front, inside the image) sees it on the silhouette
    (dilated by ``tolerance_px`` for calibration error), and at least 2 cameras see it. Cheap
    foreground evidence when features cannot match (cameras 90 degrees apart).

    Returns:
        (N, 3) world centres of the hull voxels that have an outside neighbour.
    """
    ax = np.linspace(-half_extent, half_extent, grid)
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    vox = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1) + np.asarray(center, float)
    inside = np.ones(len(vox), bool)
    seen = np.zeros(len(vox), int)
    k = np.ones((2 * tolerance_px + 1,) * 2, np.uint8)
    for name, m in masks.items():
        cam = cameras.get(name)
        if cam is None:
            continue
        m = np.asarray(m)
        mb = ((m > (127 if m.dtype == np.uint8 else 0.5)).astype(np.uint8))
        if tolerance_px > 0:
            mb = cv2.dilate(mb, k)
        uv, z = cam.project(vox)
        h, w = mb.shape
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        ui = np.round(uv[ok]).astype(int)
        seen[ok] += 1
        on = np.zeros(len(vox), bool)
        on[np.flatnonzero(ok)] = mb[ui[:, 1], ui[:, 0]] > 0
        inside &= on | ~ok
    inside &= seen >= 2
    occ = inside.reshape(grid, grid, grid)
    pad = np.pad(occ, 1, constant_values=False)
    interior = occ.copy()
    for axis in range(3):
        for shift in (-1, 1):
            interior &= np.roll(pad, shift, axis=axis)[1:-1, 1:-1, 1:-1]
    surface = occ & ~interior
    return vox[surface.ravel()]
