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


def rig_unchanged(previous: dict[str, np.ndarray], current: dict[str, np.ndarray], **kwargs) -> tuple[bool, dict[str, MoveCheck]]:
    """Every camera of ``current`` has a previous frame and did not move.

    Returns:
        (unchanged, per-camera MoveCheck); a camera without a previous frame counts as moved.
    """
    checks: dict[str, MoveCheck] = {}
    for cam, img in current.items():
        if cam not in previous:
            checks[cam] = MoveCheck(True, float("inf"), 0, 0, "no previous frame")
        else:
            checks[cam] = camera_moved(previous[cam], img, **kwargs)
    return (bool(checks) and not any(c.moved for c in checks.values())), checks
