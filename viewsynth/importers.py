"""Reading rig calibrations: ``calibration.json`` and other tools' files (Middlebury ``*_par.txt``,
Qualisys ``.qca.txt``).

The importers return ``dict[str, CameraModel]`` keyed by the camera id (the image file stem for
Middlebury, the camera ``serial`` for Qualisys), in the freezeframe convention:

Convention:
    ``x ~ K [R | t] X`` with ``R``, ``t`` cam_from_world, image origin top-left, y down.

``load_calibration`` dispatches to them by file name. This module builds on ``viewsynth.camera``, never
the other way round.
"""

from __future__ import annotations

import json
import logging
import os
import struct
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from viewsynth.camera import CalibrationError, CameraModel, calibration_from_dict

log = logging.getLogger(__name__)

#: Qualisys stores focal length and principal point in sub-pixel units of 1/64 pixel.
QUALISYS_SUBPIXELS = 64.0


def load_calibration(path: str | os.PathLike, **importer_options) -> dict[str, CameraModel]:
    """Read a rig calibration: ``calibration.json``, Middlebury ``*_par.txt`` or Qualisys ``.qca.txt``.

    Args:
        path: the file; its name picks the format.
        importer_options: passed to ``read_middlebury_par`` / ``read_qualisys_qca``.

    Raises:
        CalibrationError: the file is missing, unreadable or not one of the known formats.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file {path} does not exist")
    name = path.name.lower()
    if name.endswith("_par.txt"):
        return read_middlebury_par(path, **importer_options)
    if name.endswith(".qca.txt") or name.endswith(".qca"):
        return read_qualisys_qca(path, **importer_options)
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"calibration file {path} is not readable JSON: {exc}") from exc
    return calibration_from_dict(d, str(path))


def image_size_of(path: str | os.PathLike) -> tuple[int, int] | None:
    """(width, height) of an image file without decoding it when it is a PNG; None if unreadable."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return int(w), int(h)
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    return int(img.shape[1]), int(img.shape[0])


def read_middlebury_par(path: str | os.PathLike, image_size_wh: tuple[int, int] | None = None,
                        image_dir: str | os.PathLike | None = None) -> dict[str, CameraModel]:
    """Read a Middlebury multi-view ``*_par.txt``.

    The file's first line is the view count, then one line per view:
    ``name k11..k33 r11..r33 t1 t2 t3`` with the projection ``x ~ K [R t] X`` (world to camera,
    image origin top-left): exactly our convention, so the numbers are taken as they are.
    There is no lens distortion in this format (``dist`` = 0).

    Args:
        path: the ``*_par.txt`` file.
        image_size_wh: size of every image; by default read from each image next to the file
            (``image_dir``, default the file's folder), else 640x480 (the Middlebury sets).
        image_dir: where the images are.

    Returns:
        Cameras keyed by image stem (``dinoSR0008``).
    """
    path = Path(path)
    image_dir = Path(image_dir) if image_dir is not None else path.parent
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: cannot read ({exc})") from exc
    if not lines or len(lines[0]) != 1 or not lines[0][0].isdigit():
        raise CalibrationError(f"{path}: first line must be the view count (Middlebury *_par.txt format)")
    count = int(lines[0][0])
    rows = lines[1:]
    if len(rows) != count:
        raise CalibrationError(f"{path}: header says {count} views, found {len(rows)} lines")
    cameras: dict[str, CameraModel] = {}
    for i, row in enumerate(rows, start=2):
        if len(row) != 22:
            raise CalibrationError(f"{path}:{i}: expected 'name' + 21 numbers (K 3x3, R 3x3, t 3), got {len(row)} fields")
        name = Path(row[0]).stem
        try:
            vals = np.array([float(v) for v in row[1:]])
        except ValueError as exc:
            raise CalibrationError(f"{path}:{i}: not a number ({exc})") from exc
        K, R, t = vals[:9].reshape(3, 3), vals[9:18].reshape(3, 3), vals[18:21]
        size = image_size_wh or image_size_of(image_dir / row[0]) or (640, 480)
        cameras[name] = CameraModel(name, size, K, np.zeros(5), R, t)
    return cameras


def read_qualisys_qca(path: str | os.PathLike, image_sizes_wh: dict[str, tuple[int, int]] | None = None,
                      distortion: str = "normalized", width_policy: str = "crop") -> dict[str, CameraModel]:
    """Read a Qualisys calibration export (``.qca.txt`` XML), as in the Pose2Sim demo.

    Per camera (DESIGN.md data notes): ``f = focalLengthU / 64``, ``c = centerPointU / 64 -
    fov_video.left`` (same for V); ``M`` = r11..r33 as rows is camera-to-world with the camera
    looking down its -z axis, ``C = (x, y, z) / 1000`` metres; world to camera
    ``R = diag(1, -1, -1) M^T``... written as the data notes give it: ``R = diag(1,-1,-1) M``,
    ``t = -R C``.

    Image size: the file's ``fov_video`` gives the sensor window (1088x1920 for all four Pose2Sim
    cameras) while the videos of cam01 and cam02 are 1080 wide. Pass the real sizes in
    ``image_sizes_wh`` (for example from ``cv2.VideoCapture``). With ``width_policy="crop"`` (the
    default) a narrower image is taken as the same sensor with the extra columns cut off on the
    right/bottom (H.264 frame cropping keeps the top-left origin), so ``K`` is unchanged and only
    ``image_size_wh`` shrinks; ``"center"`` shifts the principal point by half the difference;
    ``"scale"`` rescales ``K``. Any mismatch is logged as a warning naming the camera.

    Distortion: the file's ``radialDistortion1..3`` and ``tangentalDistortion1..2`` become OpenCV
    ``k1, k2, p1, p2, k3`` on normalised coordinates (``distortion="normalized"``, default);
    ``"div64"`` divides them by 64 as Pose2Sim's own reader does; ``"none"`` drops them.

    Returns:
        Cameras keyed by serial (``cam01``..``cam04``), metres.
    """
    path = Path(path)
    if distortion not in ("normalized", "div64", "none"):
        raise CalibrationError(f"distortion must be 'normalized', 'div64' or 'none', got {distortion!r}")
    if width_policy not in ("crop", "center", "scale"):
        raise CalibrationError(f"width_policy must be 'crop', 'center' or 'scale', got {width_policy!r}")
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise CalibrationError(f"{path}: not a readable Qualisys XML calibration ({exc})") from exc
    cams = root.findall("./cameras/camera")
    if not cams:
        raise CalibrationError(f"{path}: no <cameras><camera> elements (not a Qualisys .qca export?)")
    out: dict[str, CameraModel] = {}
    image_sizes_wh = dict(image_sizes_wh or {})
    for cam in cams:
        name = cam.get("serial") or f"cam{len(out) + 1:02d}"
        try:
            fov = cam.find("fov_video").attrib
            tr = cam.find("transform").attrib
            intr = cam.find("intrinsic").attrib
            left, top = float(fov["left"]), float(fov["top"])
            w = int(round(float(fov["right"]) - left + 1))
            h = int(round(float(fov["bottom"]) - top + 1))
            fx = float(intr["focalLengthU"]) / QUALISYS_SUBPIXELS
            fy = float(intr["focalLengthV"]) / QUALISYS_SUBPIXELS
            cx = float(intr["centerPointU"]) / QUALISYS_SUBPIXELS - left
            cy = float(intr["centerPointV"]) / QUALISYS_SUBPIXELS - top
            M = np.array([[float(tr[f"r{i}{j}"]) for j in (1, 2, 3)] for i in (1, 2, 3)])
            C = np.array([float(tr["x"]), float(tr["y"]), float(tr["z"])]) / 1000.0
            dist = np.array([float(intr["radialDistortion1"]), float(intr["radialDistortion2"]),
                             float(intr["tangentalDistortion1"]), float(intr["tangentalDistortion2"]),
                             float(intr["radialDistortion3"])])
        except (AttributeError, KeyError, ValueError) as exc:
            raise CalibrationError(f"{path}: camera {name}: missing or bad field ({exc})") from exc
        if distortion == "div64":
            dist = dist / QUALISYS_SUBPIXELS
        elif distortion == "none":
            dist = np.zeros(5)
        R = np.diag([1.0, -1.0, -1.0]) @ M
        t = -R @ C
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        size = (w, h)
        real = image_sizes_wh.get(name)
        if real is not None and tuple(int(v) for v in real) != size:
            rw, rh = (int(v) for v in real)
            log.warning(
                "%s: camera %s is declared %dx%d in the calibration but its images are %dx%d; "
                "using width_policy=%r (see docs/geometry.md)", path.name, name, w, h, rw, rh, width_policy)
            if width_policy == "center":
                K[0, 2] -= (w - rw) / 2.0
                K[1, 2] -= (h - rh) / 2.0
            elif width_policy == "scale":
                K[0] *= rw / w
                K[1] *= rh / h
            size = (rw, rh)
        out[name] = CameraModel(name, size, K, dist, R, t)
    return out
