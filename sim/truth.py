"""Ground truth of a simulated shot: the ``truth/`` folder of its shot directory.

Layout (all written atomically with ``viewsynth.camera.write_atomic``)::

    truth/cameras.json          true K, dist, R, t (calibration.json format, cam_from_world, metres)
    truth/capture_ns.json       {"version": 1, "capture_true_ns": {cam: ns}, "stopwatch_shown_ms": {cam: ms}}
    truth/masks/<cam>.png       (H, W) uint8 anti-aliased subject coverage, 255 = subject
    truth/background/<cam>.png  RGB view without the subject (stopwatch at the camera's capture time)
    truth/stopwatch.json        {"version": 1, "rect_m": [u0, v0, u1, v1], "corners_world": 4x3,
                                 "quads": {cam: 4x2 pixel corners TL, TR, BR, BL}}
    truth/scene.json            SimScene.to_dict(): the true plane and cylinder (viewsynth.scene dicts) ...

Times are nanoseconds since the epoch on the true (host) clock.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from sim.scene import SceneRenderer, SimScene
from sim.stopwatch import shown_ms
from viewsynth.imageio import write_image
from viewsynth.camera import CameraModel, save_calibration, write_atomic
from viewsynth.importers import load_calibration
from viewsynth.scene import Cylinder, Plane

TRUTH_VERSION = 1


_write_png = write_image


def _write_json(path: Path, obj: dict) -> None:
    write_atomic(path, json.dumps(obj, indent=2).encode())


def write_truth(shot_dir: str | os.PathLike, scene: SimScene, cameras: dict[str, CameraModel],
                capture_true_ns: dict[str, int], renderers: dict[str, SceneRenderer] | None = None) -> None:
    """Write ``shot_dir/truth/`` for a simulated shot.

    Args:
        shot_dir: the shot folder.
        scene: the simulated scene.
        cameras: the true cameras by id.
        capture_true_ns: the true capture instant of each camera (ns since the epoch, true clock);
            every camera of ``cameras`` must have one.
        renderers: already built renderers by camera id (reused; the others are built).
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
        _write_png(truth / "masks" / f"{name}.png", r.subject_mask())
        _write_png(truth / "background" / f"{name}.png", r.background(int(capture_true_ns[name])))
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
        "plane": Plane, "cylinder": Cylinder, "scene": the raw scene.json dict}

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
        m = cv2.imread(str(truth / "masks" / f"{name}.png"), cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(str(truth / "background" / f"{name}.png"), cv2.IMREAD_COLOR)
        if m is None or b is None:
            raise FileNotFoundError(f"{truth}: mask or background of {name} is missing or unreadable")
        masks[name], backgrounds[name] = m, np.ascontiguousarray(b[..., ::-1])
    return {
        "cameras": cameras,
        "capture_ns": {k: int(v) for k, v in capture["capture_true_ns"].items()},
        "masks": masks,
        "backgrounds": backgrounds,
        "stopwatch": {k: np.asarray(v, dtype=np.float64) for k, v in sw["quads"].items()},
        "plane": Plane.from_dict(scene["plane"]),
        "cylinder": Cylinder.from_dict(scene["cylinder"]),
        "scene": scene,
    }
