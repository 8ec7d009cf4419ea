"""The shot's geometry: cameras, points, foreground/background labels and the proxies.

This is what the geometry worker produces and the texture worker and renderer consume.
It is stored as ``geometry.json`` + ``points.ply`` in the shot folder.

Convention:
    World coordinates as in ``viewsynth.camera`` (cam_from_world poses). ``up`` is the
    rig's vertical (``viewsynth.proxies.rig_up``; the cameras' mean image-y axis is only a
    fallback: a rig looking down tilts it), pointing against the cameras' image y. The rig frame has x along
    the camera baseline (left to right), y up and z towards the subject:
    ``X_rig = rig_from_world @ (X_world - rig_origin)``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from viewsynth.camera import CameraModel, write_atomic

GEOMETRY_VERSION = 1
FOREGROUND = 1
BACKGROUND = 0


@dataclass
class Plane:
    """A plane through ``point`` (3,) with unit ``normal`` (3,), world coordinates."""

    point: np.ndarray
    normal: np.ndarray

    def __post_init__(self) -> None:
        self.point = np.asarray(self.point, dtype=np.float64).reshape(3)
        n = np.asarray(self.normal, dtype=np.float64).reshape(3)
        norm = np.linalg.norm(n)
        if not np.isfinite(norm) or norm == 0:
            raise ValueError(f"plane normal must be a non-zero vector, got {n}")
        self.normal = n / norm

    def to_dict(self) -> dict:
        return {"point": self.point.tolist(), "normal": self.normal.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Plane":
        return cls(d["point"], d["normal"])


def homography_dst_from_src(cam_dst: CameraModel, cam_src: CameraModel, plane: Plane) -> np.ndarray:
    """The homography a world plane induces from ``cam_src``'s pixels to ``cam_dst``'s.

    Convention:
        ``x_dst ~ H @ x_src`` for homogeneous pixels ``(u, v, 1)`` of points on ``plane``
        (pinhole: lens distortion ignored). With cam_from_world poses the plane ``n . X = c`` is
        ``n_s . X_s = d_s`` in the source camera's frame (``n_s = R_s n``, ``d_s = c + n_s . t_s``),
        and ``X_d = (R_rel + t_rel n_s^T / d_s) X_s`` on it, with ``R_rel = R_d R_s^T``,
        ``t_rel = t_d - R_rel t_s``; so ``H = K_d (R_rel + t_rel n_s^T / d_s) K_s^-1``.
        H is not rescaled: the third coordinate of ``H @ (u, v, 1)`` is the point's depth in
        ``cam_dst`` over its depth in ``cam_src`` (positive when it is in front of both).
        For ``cv2.warpPerspective(src_image, H, dst_size)``; with ``cv2.WARP_INVERSE_MAP`` it
        takes ``dst``'s image into ``src``'s pixels.

    Args:
        cam_dst, cam_src: the cameras (in the order of the name: dst from src).
        plane: the world plane.

    Returns:
        (3, 3) ``H_dst_from_src``.

    Raises:
        ValueError: the plane passes through ``cam_src``'s centre (no homography).
    """
    n_s = cam_src.R @ plane.normal
    d_s = float(plane.normal @ plane.point + n_s @ cam_src.t)
    if abs(d_s) < 1e-12:
        raise ValueError(f"the plane passes through camera {cam_src.name}'s centre")
    R_rel = cam_dst.R @ cam_src.R.T
    t_rel = cam_dst.t - R_rel @ cam_src.t
    return cam_dst.K @ (R_rel + np.outer(t_rel, n_s) / d_s) @ np.linalg.inv(cam_src.K)


@dataclass
class Cylinder:
    """A vertical cylinder proxy for the subject.

    Attributes:
        center: (3,) point on the axis at mid-height, world coordinates.
        axis: (3,) unit axis direction (the rig's up).
        radius: radius, world units.
        half_height: half the height, world units.
    """

    center: np.ndarray
    axis: np.ndarray
    radius: float
    half_height: float

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, dtype=np.float64).reshape(3)
        a = np.asarray(self.axis, dtype=np.float64).reshape(3)
        self.axis = a / np.linalg.norm(a)
        self.radius = float(self.radius)
        self.half_height = float(self.half_height)
        if not (self.radius > 0 and self.half_height > 0):
            raise ValueError(f"cylinder radius and half_height must be positive, got {self.radius}, {self.half_height}")

    def to_dict(self) -> dict:
        return {"center": self.center.tolist(), "axis": self.axis.tolist(), "radius": self.radius, "half_height": self.half_height}

    @classmethod
    def from_dict(cls, d: dict) -> "Cylinder":
        return cls(d["center"], d["axis"], d["radius"], d["half_height"])


@dataclass
class ShotGeometry:
    """Everything the geometry worker knows about one shot.

    Attributes:
        cameras: registered cameras by id.
        order: camera ids left to right (arc) or by azimuth (ring).
        layout: ``"arc"`` or ``"ring"``.
        points: (N, 3) float64 world points.
        colors: (N, 3) uint8 RGB.
        labels: (N,) int8, ``FOREGROUND`` (1) or ``BACKGROUND`` (0).
        cylinder: the foreground proxy.
        plane: the background plane (paper: through mu_B, facing the rig).
        planes: optional per-camera background planes (rings where no single plane faces all).
        up: (3,) world up.
        rig_from_world: (3, 3) orthonormal, rows = the rig's x, y, z axes in world coordinates
            (determinant -1: x right, y up, z forward is left-handed); rig_origin (3,) its origin
            (the mean camera centre).
        source: ``"sfm"``, ``"calibration"`` or ``"reuse"``.
        dropped: camera ids that were expected but not registered.
        reprojection_error_px: mean reprojection error of the points (0 = unknown).
        stages_s: seconds per stage (``features``, ``matching``, ``mapping``, ``proxies``).
        plane_kind: which candidate ``plane`` is: ``"paper"`` (through mu_B, normal rig z),
            ``"ransac"`` (fitted on B) or ``"per_camera"`` (the per-camera ``planes`` render best;
            ``plane`` is then the better single plane).
        plane_candidates: every single-plane candidate by kind (``paper``, ``ransac``).
        plane_scores: kind -> mean absolute grey error (0..255) of warping each camera's image
            onto its neighbour through that background proxy, off the foreground (lower is better).
    """

    cameras: dict[str, CameraModel]
    order: list[str]
    layout: str
    points: np.ndarray
    colors: np.ndarray
    labels: np.ndarray
    cylinder: Cylinder
    plane: Plane
    up: np.ndarray
    rig_from_world: np.ndarray
    rig_origin: np.ndarray
    planes: dict[str, Plane] = field(default_factory=dict)
    source: str = "sfm"
    dropped: list[str] = field(default_factory=list)
    reprojection_error_px: float = 0.0
    stages_s: dict[str, float] = field(default_factory=dict)
    plane_kind: str = "paper"
    plane_candidates: dict[str, Plane] = field(default_factory=dict)
    plane_scores: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-friendly dict without the point arrays (those go to ``points.ply``)."""
        return {
            "version": GEOMETRY_VERSION,
            "cameras": {k: c.to_dict() for k, c in self.cameras.items()},
            "order": list(self.order),
            "layout": self.layout,
            "cylinder": self.cylinder.to_dict(),
            "plane": self.plane.to_dict(),
            "planes": {k: p.to_dict() for k, p in self.planes.items()},
            "up": np.asarray(self.up, dtype=float).tolist(),
            "rig_from_world": np.asarray(self.rig_from_world, dtype=float).tolist(),
            "rig_origin": np.asarray(self.rig_origin, dtype=float).tolist(),
            "source": self.source,
            "dropped": list(self.dropped),
            "reprojection_error_px": float(self.reprojection_error_px),
            "stages_s": {k: float(v) for k, v in self.stages_s.items()},
            "point_count": int(len(self.points)),
            "plane_kind": self.plane_kind,
            "plane_candidates": {k: p.to_dict() for k, p in self.plane_candidates.items()},
            "plane_scores": {k: float(v) for k, v in self.plane_scores.items()},
        }

    @classmethod
    def from_dict(cls, d: dict, points=None, colors=None, labels=None) -> "ShotGeometry":
        if d.get("version") != GEOMETRY_VERSION:
            raise ValueError(f"geometry version {d.get('version')!r} is not {GEOMETRY_VERSION}")
        n = 0 if points is None else len(points)
        return cls(
            cameras={k: CameraModel.from_dict(k, c) for k, c in d["cameras"].items()},
            order=list(d["order"]),
            layout=d["layout"],
            points=np.zeros((0, 3)) if points is None else np.asarray(points, dtype=np.float64),
            colors=np.zeros((n, 3), np.uint8) if colors is None else np.asarray(colors, dtype=np.uint8),
            labels=np.zeros(n, np.int8) if labels is None else np.asarray(labels, dtype=np.int8),
            cylinder=Cylinder.from_dict(d["cylinder"]),
            plane=Plane.from_dict(d["plane"]),
            planes={k: Plane.from_dict(p) for k, p in d.get("planes", {}).items()},
            up=np.asarray(d["up"], dtype=float),
            rig_from_world=np.asarray(d["rig_from_world"], dtype=float),
            rig_origin=np.asarray(d["rig_origin"], dtype=float),
            source=d.get("source", "sfm"),
            dropped=list(d.get("dropped", [])),
            reprojection_error_px=float(d.get("reprojection_error_px", 0.0)),
            stages_s=dict(d.get("stages_s", {})),
            plane_kind=d.get("plane_kind", "paper"),
            plane_candidates={k: Plane.from_dict(p) for k, p in d.get("plane_candidates", {}).items()},
            plane_scores={k: float(v) for k, v in d.get("plane_scores", {}).items()},
        )

    def save(self, shot_dir: str | os.PathLike) -> None:
        """Write ``geometry.json`` and ``points.ply`` (labels in the PLY's ``label`` property)."""
        shot_dir = Path(shot_dir)
        write_ply(shot_dir / "points.ply", self.points, self.colors, self.labels)
        write_atomic(shot_dir / "geometry.json", json.dumps(self.to_dict(), indent=2).encode())

    @classmethod
    def load(cls, shot_dir: str | os.PathLike) -> "ShotGeometry":
        shot_dir = Path(shot_dir)
        d = json.loads((shot_dir / "geometry.json").read_text())
        pts, cols, labels = read_ply(shot_dir / "points.ply")
        return cls.from_dict(d, pts, cols, labels)


def write_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None,
              labels: np.ndarray | None = None) -> None:
    """Write a binary little-endian PLY point cloud.

    Args:
        points: (N, 3) float positions.
        colors: optional (N, 3) uint8 RGB.
        labels: optional (N,) integer label per point (stored as ``uchar label``).
    """
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(pts)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    if labels is not None:
        fields += [("label", "u1")]
        header += ["property uchar label"]
    header.append("end_header")
    rec = np.empty(n, dtype=fields)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    if labels is not None:
        rec["label"] = np.asarray(labels).astype(np.uint8).reshape(-1)
    write_atomic(path, ("\n".join(header) + "\n").encode() + rec.tobytes())


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Read a PLY written by ``write_ply`` (binary little-endian, float xyz, optional rgb and label)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path} is not a PLY file")
    header = data[:end].decode().splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY is supported")
    types = {"float": "<f4", "uchar": "u1", "double": "<f8", "int": "<i4"}
    n, fields = 0, []
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts and parts[0] == "property":
            fields.append((parts[2], types[parts[1]]))
    rec = np.frombuffer(data, dtype=fields, count=n, offset=end + len(b"end_header\n"))
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    names = rec.dtype.names
    cols = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1) if "red" in names else None
    labels = rec["label"].astype(np.int8) if "label" in names else None
    return pts, cols, labels
