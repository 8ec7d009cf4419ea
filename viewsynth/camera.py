"""Camera models and the rig calibration file (``calibration.json``).

Reading any rig calibration (this format or another tool's) is ``viewsynth.importers.load_calibration``;
this module imports nothing of the project, so every other module can build on it.

Convention:
    World-to-camera poses, OpenCV/COLMAP style: ``x ~ K [R | t] X`` with the
    camera's y axis down and z forward. ``R``, ``t`` are ``cam_from_world``.
    The camera centre in world coordinates is ``C = -R^T t``.

File format (DESIGN.md)::

    {"version": 1, "units": "m",
     "cameras": {"<cam>": {"image_size_wh": [w, h], "K": 3x3,
                           "dist": [k1, k2, p1, p2, k3], "R": 3x3, "t": [3]}}}
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

CALIBRATION_VERSION = 1


class CalibrationError(ValueError):
    """A calibration file or camera model is unreadable or inconsistent."""


@dataclass
class CameraModel:
    """One calibrated camera.

    Attributes:
        name: camera id (``[A-Za-z0-9_-]{1,64}``).
        image_size_wh: (width, height) in pixels.
        K: (3, 3) intrinsics, pixels.
        dist: (5,) OpenCV distortion ``k1, k2, p1, p2, k3``.
        R: (3, 3) rotation, cam_from_world.
        t: (3,) translation, cam_from_world, in the calibration's units.
    """

    name: str
    image_size_wh: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        d = np.asarray(self.dist, dtype=np.float64).ravel()
        if d.size > 5:
            raise CalibrationError(f"camera {self.name}: dist has {d.size} terms, at most 5 are supported")
        self.dist = np.pad(d, (0, 5 - d.size))
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        w, h = (int(v) for v in self.image_size_wh)
        if w <= 0 or h <= 0:
            raise CalibrationError(f"camera {self.name}: image_size_wh must be positive, got {self.image_size_wh}")
        self.image_size_wh = (w, h)

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        """(3, 4) projection matrix ``K [R | t]`` (ignores distortion)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    def world_from_cam(self) -> np.ndarray:
        """(4, 4) camera-to-world transform."""
        T = np.eye(4)
        T[:3, :3] = self.R.T
        T[:3, 3] = self.center
        return T

    def project(self, points_world: np.ndarray, distort: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Project world points into this camera.

        Args:
            points_world: (N, 3) world points.
            distort: apply the lens distortion.

        Returns:
            (N, 2) pixel coordinates and (N,) depths along the optical axis (same units as t).
        """
        X = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        # by components: numpy's (N, 3) @ (3, 3) goes to a threaded BLAS gemm, several times
        # slower in wall time on a loaded machine
        R, t, K = self.R, self.t, self.K
        xc, yc, z = (R[i, 0] * X[:, 0] + R[i, 1] * X[:, 1] + R[i, 2] * X[:, 2] + t[i] for i in range(3))
        dist = np.ravel(self.dist) if distort else np.zeros(0)
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = xc / z, yc / z
            if np.any(dist):
                # OpenCV's model (k1, k2, p1, p2, k3: all ``dist`` holds), vectorised:
                # cv2.projectPoints took ~80 ms for a 64^3 voxel grid (tests/test_camera_model.py
                # pins the two equal)
                k1, k2, p1, p2, k3 = np.pad(dist, (0, 5 - len(dist)))
                r2 = x * x + y * y
                radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                x, y = (x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)
            uv = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 0] * x + K[1, 1] * y + K[1, 2]], axis=1)
        return uv, z

    def same_as(self, other: "CameraModel") -> bool:
        """The same image size, intrinsics, lens and pose (to float rounding): the same pixels."""
        return (tuple(self.image_size_wh) == tuple(other.image_size_wh) and np.allclose(self.K, other.K)
                and np.allclose(self.dist, other.dist) and np.allclose(self.R, other.R) and np.allclose(self.t, other.t))

    def scaled(self, sx: float, sy: float | None = None) -> "CameraModel":
        """The same camera for an image resized by (sx, sy)."""
        sy = sx if sy is None else sy
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        w, h = self.image_size_wh
        return CameraModel(self.name, (round(w * sx), round(h * sy)), K, self.dist.copy(), self.R.copy(), self.t.copy())

    def to_dict(self) -> dict:
        return {
            "image_size_wh": list(self.image_size_wh),
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
        }

    @classmethod
    def from_dict(cls, name: str, d: dict) -> "CameraModel":
        try:
            return cls(name, tuple(d["image_size_wh"]), d["K"], d.get("dist", [0] * 5), d["R"], d["t"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"camera {name!r}: bad entry ({exc}); expected image_size_wh, K, dist, R, t") from exc


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray | float:
    """Angle of the relative rotation ``R_a R_b^T``, in degrees, in [0, 180].

    Taken as ``atan2(sin, cos)`` with ``2 sin = |vee(D - D^T)|`` and ``2 cos = trace(D) - 1``:
    well-conditioned at every angle, unlike ``arccos((trace - 1) / 2)``, whose rounding noise
    near 0 degrees is about 1e-6 degrees (the square root of the float epsilon).

    Args:
        R_a, R_b: (3, 3) or (..., 3, 3) rotation matrices (broadcast against each other).

    Returns:
        float for a single pair, else (...,) array.
    """
    R_a = np.asarray(R_a, dtype=np.float64)
    R_b = np.asarray(R_b, dtype=np.float64)
    if R_a.shape[-2:] != (3, 3) or R_b.shape[-2:] != (3, 3):
        raise ValueError(f"rotation_angle_deg needs (..., 3, 3) matrices, got {R_a.shape} and {R_b.shape}")
    D = R_a @ np.swapaxes(R_b, -1, -2)
    skew = np.stack([D[..., 2, 1] - D[..., 1, 2], D[..., 0, 2] - D[..., 2, 0], D[..., 1, 0] - D[..., 0, 1]], -1)
    cos2 = np.trace(D, axis1=-2, axis2=-1) - 1.0
    angle = np.degrees(np.arctan2(np.linalg.norm(skew, axis=-1), cos2))
    return float(angle) if angle.ndim == 0 else angle


def vector_angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray | float:
    """Angle between vectors, in degrees, in [0, 180]: ``atan2(|a x b|, a . b)``.

    Well-conditioned near 0 and 180 degrees, unlike ``arccos`` of the normalised dot product.

    Args:
        a, b: (3,) or (..., 3) vectors of any non-zero length (broadcast against each other).

    Returns:
        float for a single pair, else (...,) array.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape[-1:] != (3,) or b.shape[-1:] != (3,):
        raise ValueError(f"vector_angle_deg needs (..., 3) vectors, got {a.shape} and {b.shape}")
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))
    return float(angle) if angle.ndim == 0 else angle


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes owner-only files; stored shots are for the rig's users
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def calibration_to_dict(cameras: dict[str, CameraModel], units: str = "m") -> dict:
    return {
        "version": CALIBRATION_VERSION,
        "units": units,
        "cameras": {name: cam.to_dict() for name, cam in cameras.items()},
    }


def save_calibration(path: str | os.PathLike, cameras: dict[str, CameraModel], units: str = "m") -> None:
    """Write ``calibration.json`` atomically."""
    write_atomic(path, json.dumps(calibration_to_dict(cameras, units), indent=2).encode())


def calibration_from_dict(d: dict, source: str = "calibration") -> dict[str, CameraModel]:
    if not isinstance(d, dict) or d.get("version") != CALIBRATION_VERSION or not isinstance(d.get("cameras"), dict):
        raise CalibrationError(
            f"{source}: not a freezeframe calibration (need version {CALIBRATION_VERSION} and a 'cameras' map)"
        )
    return {name: CameraModel.from_dict(name, c) for name, c in d["cameras"].items()}
