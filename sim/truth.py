"""Ground truth of a simulated shot: the ``truth/`` folder of its shot directory.

Layout (all written atomically with ``viewsynth.camera.write_atomic``)::

    truth/cameras.json          true K, dist, R, t (calibration.json format, cam_from_world, metres)
    truth/capture_ns.json       {"version": 1, "capture_true_ns": {cam: ns}, "stopwatch_shown_ms": {cam: ms}}
    truth/masks/<cam>.png       (H, W) uint8 anti-aliased subject coverage, 255 = subject (at the
                                camera's capture instant: the person walks)
    truth/background/<cam>.png  RGB view without the subject (stopwatch at the camera's capture time)
    truth/depth/<cam>.npy       (H, W) float32 camera z (metres) of the nearest surface at each pixel
                                centre (subject, else wall), inf where none
    truth/mesh/<cam>.ply        person only: the posed mesh at the camera's capture instant, world
                                frame, metres (binary PLY, float x y z, faces as int vertex_indices)
    truth/stopwatch.json        {"version": 1, "rect_m": [u0, v0, u1, v1], "corners_world": 4x3,
                                 "quads": {cam: 4x2 pixel corners TL, TR, BR, BL}}
    truth/scene.json            SimScene.to_dict(): the true plane and cylinder (viewsynth.scene dicts),
                                "subject", "motion_speed", and "person" (model, scale, path, speed) ...

Times are nanoseconds since the epoch on the true (host) clock.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from sim.exposure import apply_settings
from sim.person import load_person
from sim.scene import SceneRenderer, SimScene
from sim.stopwatch import shown_ms
from viewsynth.imageio import ImageReadError, read_gray, read_rgb, write_image
from viewsynth.camera import CameraModel, save_calibration, write_atomic
from viewsynth.importers import load_calibration
from viewsynth.scene import Cylinder, Plane

TRUTH_VERSION = 1


_write_png = write_image


def _write_npy(path: Path, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array)
    write_atomic(path, buf.getvalue())


def _write_json(path: Path, obj: dict) -> None:
    write_atomic(path, json.dumps(obj, indent=2).encode())


def write_mesh_ply(path: str | os.PathLike, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """A binary little-endian PLY triangle mesh: (V, 3) float vertices, (T, 3) int vertex indices."""
    v = np.ascontiguousarray(np.asarray(vertices, dtype="<f4").reshape(-1, 3))
    f = np.asarray(triangles, dtype="<i4").reshape(-1, 3)
    faces = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"], faces["i"] = 3, f
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    write_atomic(path, header.encode() + v.tobytes() + faces.tobytes())


def read_mesh_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``write_mesh_ply``: (V, 3) float64 vertices, (T, 3) int64 triangles."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path} is not a PLY file")
    counts = {ln.split()[1]: int(ln.split()[2]) for ln in data[:end].decode().splitlines() if ln.startswith("element")}
    body = end + len(b"end_header\n")
    nv, nf = counts["vertex"], counts["face"]
    v = np.frombuffer(data, "<f4", count=3 * nv, offset=body).reshape(nv, 3).astype(np.float64)
    faces = np.frombuffer(data, [("n", "u1"), ("i", "<i4", (3,))], count=nf, offset=body + 12 * nv)
    if np.any(faces["n"] != 3):
        raise ValueError(f"{path}: only triangle faces are supported")
    return v, faces["i"].astype(np.int64)


def write_truth(shot_dir: str | os.PathLike, scene: SimScene, cameras: dict[str, CameraModel],
                capture_true_ns: dict[str, int], renderers: dict[str, SceneRenderer] | None = None,
                exposures: dict[str, dict] | None = None) -> None:
    """Write ``shot_dir/truth/`` for a simulated shot.

    Args:
        shot_dir: the shot folder.
        scene: the simulated scene.
        cameras: the true cameras by id.
        capture_true_ns: the true capture instant of each camera (ns since the epoch, true clock);
            every camera of ``cameras`` must have one.
        renderers: already built renderers by camera id (reused; the others are built).
        exposures: each camera's exposure and white balance (``sim.exposure``; a frame's
            ``extra.sim.exposure``): its background view is what that camera records. None = the scene's own.
    """
    missing = sorted(set(cameras) - set(capture_true_ns))
    if missing:
        raise ValueError(f"write_truth: no capture time for cameras {missing}")
    truth = Path(shot_dir) / "truth"
    renderers = dict(renderers or {})
    save_calibration(truth / "cameras.json", cameras)
    _write_json(truth / "capture_ns.json", {
        "version": TRUTH_VERSION,
        "capture_true_ns": {c: int(capture_true_ns[c]) for c in cameras},
        "stopwatch_shown_ms": {c: shown_ms(capture_true_ns[c]) for c in cameras},
    })
    quads = {}
    for name, cam in cameras.items():
        r = renderers.get(name) or SceneRenderer(scene, cam)
        t = int(capture_true_ns[name])
        _write_png(truth / "masks" / f"{name}.png", r.subject_mask(t))
        _write_png(truth / "background" / f"{name}.png", apply_settings(r.background(t), (exposures or {}).get(name)))
        _write_npy(truth / "depth" / f"{name}.npy", r.depth(t))
        if scene.subject == "person":
            write_mesh_ply(truth / "mesh" / f"{name}.ply", r.subject_vertices(t), load_person().triangles)
        quads[name] = r.stopwatch_quad().tolist()
    _write_json(truth / "stopwatch.json", {
        "version": TRUTH_VERSION,
        "rect_m": list(map(float, scene.stopwatch_rect_m)),
        "corners_world": scene.stopwatch_corners_world().tolist(),
        "quads": quads,
    })
    _write_json(truth / "scene.json", {"version": TRUTH_VERSION, **scene.to_dict()})


def load_truth(shot_dir: str | os.PathLike) -> dict:
    """Read ``shot_dir/truth/``.

    Returns:
        {"cameras": {cam: CameraModel}, "capture_ns": {cam: int}, "masks": {cam: (H, W) uint8},
        "backgrounds": {cam: (H, W, 3) uint8 RGB}, "stopwatch": {cam: (4, 2) float quad},
        "plane": Plane, "cylinder": Cylinder, "scene": the raw scene.json dict,
        "subject": "cylinder" | "person", "depths": {cam: (H, W) float32 metres} (cameras whose
        depth file exists: shots written before depth truth have none),
        "meshes": {cam: ((V, 3) vertices, (T, 3) triangles)} (person shots)}

    Raises:
        FileNotFoundError: a truth file is missing.
    """
    truth = Path(shot_dir) / "truth"
    if not truth.is_dir():
        raise FileNotFoundError(f"{truth} does not exist (not a simulated shot?)")
    cameras = load_calibration(truth / "cameras.json")
    capture = json.loads((truth / "capture_ns.json").read_text())
    sw = json.loads((truth / "stopwatch.json").read_text())
    scene = json.loads((truth / "scene.json").read_text())
    masks, backgrounds = {}, {}
    for name in cameras:
        try:
            masks[name] = read_gray(truth / "masks" / f"{name}.png")
            backgrounds[name] = read_rgb(truth / "background" / f"{name}.png")
        except ImageReadError:
            raise FileNotFoundError(f"{truth}: mask or background of {name} is missing or unreadable") from None
    depths = {n: np.load(truth / "depth" / f"{n}.npy") for n in cameras if (truth / "depth" / f"{n}.npy").is_file()}
    meshes = {n: read_mesh_ply(truth / "mesh" / f"{n}.ply") for n in cameras if (truth / "mesh" / f"{n}.ply").is_file()}
    return {
        "cameras": cameras,
        "capture_ns": {k: int(v) for k, v in capture["capture_true_ns"].items()},
        "masks": masks,
        "backgrounds": backgrounds,
        "stopwatch": {k: np.asarray(v, dtype=np.float64) for k, v in sw["quads"].items()},
        "plane": Plane.from_dict(scene["plane"]),
        "cylinder": Cylinder.from_dict(scene["cylinder"]),
        "scene": scene,
        "subject": scene.get("subject", "cylinder"),
        "depths": depths,
        "meshes": meshes,
    }
