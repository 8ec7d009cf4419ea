"""Chessboard camera calibration: mono and stereo, as pure functions on images and corners.

Convention:
    A board of ``cols x rows`` *inner* corners (OpenCV's ``patternSize``) with squares of
    ``square`` units (metres in ``calibration.json``). Board points lie on z = 0, row-major
    from the first detected corner. Stereo extrinsics are ``right_from_left``:
    ``x_right = R x_left + t``, which is the right camera's ``cam_from_world`` when the world
    is the left camera's frame (``viewsynth.camera``'s convention).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import cv2
import numpy as np

from viewsynth.camera import CameraModel

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)
_CALIB_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-7)


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` -> ``(9, 6)``: inner corners, columns x rows (each at least 2)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise ValueError(f"board must be COLSxROWS inner corners, e.g. 9x6; got {text!r}")
    return int(m.group(1)), int(m.group(2))


def board_points(board_cols_rows: tuple[int, int], square: float) -> np.ndarray:
    """(cols * rows, 3) float32 corner positions on the board plane (z = 0), ``square`` units."""
    cols, rows = board_cols_rows
    if square <= 0:
        raise ValueError(f"square size must be positive, got {square}")
    pts = np.zeros((cols * rows, 3), np.float32)
    pts[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    return pts


def find_corners(image: np.ndarray, board_cols_rows: tuple[int, int]) -> np.ndarray | None:
    """Detect and refine (sub-pixel) the inner corners of a chessboard.

    Args:
        image: (H, W) or (H, W, 3) uint8.
        board_cols_rows: inner corners (columns, rows).

    Returns:
        (cols * rows, 2) float32 pixel positions, or ``None`` when the board is not found.
    """
    if image.ndim not in (2, 3):
        raise ValueError(f"image must be (H, W) or (H, W, 3), got {image.shape}")
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, tuple(board_cols_rows), flags=flags)
    if not found:
        return None
    corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), _SUBPIX_CRITERIA)
    return corners.reshape(-1, 2).astype(np.float32)


@dataclass
class MonoCalibration:
    """Result of a mono calibration.

    Attributes:
        K: (3, 3) intrinsics, pixels. dist: (5,) ``k1, k2, p1, p2, k3``.
        rms_px: OpenCV's overall RMS reprojection error, pixels.
        per_view_rms_px: (V,) RMS reprojection error of each view, pixels.
        rvecs, tvecs: (V, 3) board-to-camera poses (Rodrigues, ``square`` units).
    """

    K: np.ndarray
    dist: np.ndarray
    image_size_wh: tuple[int, int]
    rms_px: float
    per_view_rms_px: np.ndarray
    rvecs: np.ndarray
    tvecs: np.ndarray

    def camera(self, name: str, R: np.ndarray | None = None, t: np.ndarray | None = None) -> CameraModel:
        return CameraModel(name, self.image_size_wh, self.K, self.dist,
                           np.eye(3) if R is None else R, np.zeros(3) if t is None else t)


@dataclass
class StereoCalibration:
    """Result of a stereo calibration (intrinsics of each camera fixed from its mono calibration).

    Attributes:
        left, right: the mono calibrations.
        R: (3, 3), t: (3,): ``right_from_left``.
        rms_px: stereo RMS reprojection error over both views, pixels.
        per_view_rms_px: (P, 2) RMS error per pair (left, right) with the stereo extrinsics, pixels.
    """

    left: MonoCalibration
    right: MonoCalibration
    R: np.ndarray
    t: np.ndarray
    rms_px: float
    per_view_rms_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.t))

    def cameras(self, left_name: str = "left", right_name: str = "right") -> dict[str, CameraModel]:
        """Both cameras, world = the left camera's frame."""
        return {left_name: self.left.camera(left_name), right_name: self.right.camera(right_name, self.R, self.t)}


def _check_views(corner_sets: list[np.ndarray], board_cols_rows: tuple[int, int]) -> None:
    n = board_cols_rows[0] * board_cols_rows[1]
    if len(corner_sets) < 3:
        raise ValueError(f"need at least 3 views with the board found, got {len(corner_sets)}")
    for i, c in enumerate(corner_sets):
        if np.asarray(c).reshape(-1, 2).shape[0] != n:
            raise ValueError(f"view {i}: expected {n} corners, got {np.asarray(c).reshape(-1, 2).shape[0]}")


def _view_rms(obj: np.ndarray, img: np.ndarray, rvec, tvec, K, dist) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img.reshape(-1, 2)) ** 2, axis=1))))


def calibrate_mono(corner_sets: list[np.ndarray], image_size_wh: tuple[int, int],
                   board_cols_rows: tuple[int, int], square: float) -> MonoCalibration:
    """Calibrate one camera (pinhole + 5 distortion terms) from chessboard views.

    Args:
        corner_sets: V arrays (cols * rows, 2) float32 of detected corners, pixels.
        image_size_wh: (width, height) of the images, pixels.
        board_cols_rows: inner corners (columns, rows).
        square: square size (output units, e.g. metres).

    Returns:
        The calibration with per-view RMS errors.
    """
    _check_views(corner_sets, board_cols_rows)
    obj = board_points(board_cols_rows, square)
    objs = [obj] * len(corner_sets)
    imgs = [np.asarray(c, np.float32).reshape(-1, 1, 2) for c in corner_sets]
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(objs, imgs, tuple(image_size_wh), None, None,
                                                    criteria=_CALIB_CRITERIA)
    per_view = np.array([_view_rms(obj, im, r, t, K, dist) for im, r, t in zip(imgs, rvecs, tvecs)])
    return MonoCalibration(K, dist.ravel()[:5], tuple(int(v) for v in image_size_wh), float(rms), per_view,
                           np.array(rvecs).reshape(-1, 3), np.array(tvecs).reshape(-1, 3))


def calibrate_stereo(left_sets: list[np.ndarray], right_sets: list[np.ndarray], image_size_wh: tuple[int, int],
                     board_cols_rows: tuple[int, int], square: float,
                     left_mono: MonoCalibration | None = None,
                     right_mono: MonoCalibration | None = None) -> StereoCalibration:
    """Calibrate a stereo pair from chessboard views seen by both cameras.

    Each camera's intrinsics come from its mono calibration (``left_mono``/``right_mono``,
    computed from the pairs when not given; they may use more views than the pairs), then
    ``cv2.stereoCalibrate`` with fixed intrinsics finds ``right_from_left``.

    Args:
        left_sets, right_sets: P corner arrays (cols * rows, 2) each, the same board in pair i.
        image_size_wh: (width, height), pixels, the same for both cameras.

    Returns:
        The stereo calibration with per-pair RMS errors (P, 2).
    """
    if len(left_sets) != len(right_sets):
        raise ValueError(f"left and right views differ in number: {len(left_sets)} vs {len(right_sets)}")
    _check_views(left_sets, board_cols_rows)
    _check_views(right_sets, board_cols_rows)
    left_mono = left_mono or calibrate_mono(left_sets, image_size_wh, board_cols_rows, square)
    right_mono = right_mono or calibrate_mono(right_sets, image_size_wh, board_cols_rows, square)
    obj = board_points(board_cols_rows, square)
    objs = [obj] * len(left_sets)
    il = [np.asarray(c, np.float32).reshape(-1, 1, 2) for c in left_sets]
    ir = [np.asarray(c, np.float32).reshape(-1, 1, 2) for c in right_sets]
    rms, _, _, _, _, R, T, _, _ = cv2.stereoCalibrate(
        objs, il, ir, left_mono.K, left_mono.dist, right_mono.K, right_mono.dist, tuple(image_size_wh),
        criteria=_CALIB_CRITERIA, flags=cv2.CALIB_FIX_INTRINSIC,
    )
    per_view = []
    for im_l, im_r in zip(il, ir):
        ok, rvec, tvec = cv2.solvePnP(obj, im_l, left_mono.K, left_mono.dist)
        R_board = cv2.Rodrigues(rvec)[0]
        rvec_r = cv2.Rodrigues(R @ R_board)[0]
        tvec_r = R @ tvec + T.reshape(3, 1)
        per_view.append((_view_rms(obj, im_l, rvec, tvec, left_mono.K, left_mono.dist),
                         _view_rms(obj, im_r, rvec_r, tvec_r, right_mono.K, right_mono.dist)))
    return StereoCalibration(left_mono, right_mono, R, T.ravel(), float(rms), np.array(per_view))


def pair_by_number(names: list[str], left_prefix: str = "left", right_prefix: str = "right"
                   ) -> tuple[list[tuple[str, str]], list[str], list[str]]:
    """Pair ``left<N>.*`` with ``right<N>.*`` file names by their number N.

    Returns:
        (pairs sorted by N, left names without a partner, right names without a partner).
    """
    def index(prefix: str) -> dict[int, str]:
        out = {}
        for n in names:
            m = re.fullmatch(rf"{prefix}\D*?(\d+)\.\w+", n, flags=re.IGNORECASE)
            if m:
                out[int(m.group(1))] = n
        return out

    left, right = index(left_prefix), index(right_prefix)
    both = sorted(set(left) & set(right))
    return ([(left[k], right[k]) for k in both], [left[k] for k in sorted(set(left) - set(right))],
            [right[k] for k in sorted(set(right) - set(left))])
