"""Truth for shots taken by the live simulated rig (the host writes it from the frames' evidence)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.exposure import apply_settings
from sim.scene import SceneRenderer, SimScene, arc_rig, default_scene
from sim.truth import write_truth
from viewsynth.camera import CameraModel


def sim_world(params: Mapping, image_size_wh: tuple[int, int] | None = None) -> tuple[SimScene, list[CameraModel]]:
    """The simulated world a camera rendered, from its parameters: the scene and the arc, left to right.

    Args:
        params: a frame's ``extra.sim`` (``seed``, ``n_cameras``, ``image_size_wh``, and
            ``subject``, ``motion_speed``: absent = ``"cylinder"``, 1.0) or a ``make_sim_shot``
            ``shot.json``'s ``sim`` (the same keys and ``arc_deg``; absent = 60).
        image_size_wh: (width, height) pixels of the rig; None = ``params["image_size_wh"]``.
            Another size gives the same cameras at that resolution (``arc_rig``'s focal and
            principal point follow the size).

    Returns:
        (scene, cameras): the ``SimScene`` and the arc's cameras in index order (ids ``cam00``..).
    """
    scene = default_scene(int(params["seed"]), subject=str(params.get("subject", "cylinder")),
                          motion_speed=float(params.get("motion_speed", 1.0)))
    size = tuple(int(v) for v in (image_size_wh or params["image_size_wh"]))
    rig = arc_rig(int(params["n_cameras"]), image_size_wh=size, arc_deg=float(params.get("arc_deg", 60.0)), scene=scene)
    return scene, list(rig.values())


@dataclass(frozen=True)
class TrueView:
    """A lossless render of a simulated camera at a true instant (evaluation reference).

    Attributes:
        image: (H, W, 3) uint8 RGB, never JPEG-coded.
        subject_mask: (H, W) uint8 anti-aliased subject coverage, 255 = subject.
        depth_m: (H, W) float32 camera z (metres) of the nearest surface at each pixel centre, inf where none.
        camera: the true camera (named as asked).
    """

    image: np.ndarray
    subject_mask: np.ndarray
    depth_m: np.ndarray
    camera: CameraModel


def render_true_view(params: Mapping, cam_name: str, true_ns: int, image_size_wh: tuple[int, int] | None = None,
                     supersample: int = 3) -> TrueView:
    """Render a camera of the simulated arc at a true instant, with its mask and depth then.

    The same world as the rig's photos and ``write_truth_from_frames`` (one reconstruction,
    ``sim_world``): for ``bench quality``'s held-out camera, pass that camera's frame's
    ``extra.sim`` and its ``true_exposure_ns``.

    Args:
        params: as for ``sim_world``. With an ``index`` (a frame's ``extra.sim``) the camera is
            the arc's camera at that index (whatever its id, ``--id`` renames it); without one
            ``cam_name`` must be an arc id (``cam00``..).
        cam_name: the camera's id (the returned camera's name).
        true_ns: the true instant (ns since the epoch): the figure's pose and the stopwatch.
        image_size_wh: render size (width, height), pixels; None = the rig's.
        supersample: subsamples per pixel side (3 as the photos).

    Raises:
        KeyError: no ``index`` and ``cam_name`` is not an arc id.
    """
    scene, rig = sim_world(params, image_size_wh)
    if "index" in params:
        cam = rig[int(params["index"])]
    else:
        by_id = {c.name: c for c in rig}
        if cam_name not in by_id:
            raise KeyError(f"render_true_view: {cam_name!r} is not a camera of the {len(rig)}-camera arc and params have no index")
        cam = by_id[cam_name]
    cam = CameraModel(cam_name, cam.image_size_wh, cam.K, cam.dist, cam.R, cam.t)
    r = SceneRenderer(scene, cam, supersample=supersample)
    t = int(true_ns)
    # The camera's own exposure and white balance (``sim.exposure``; a frame's extra.sim.exposure):
    # the truth is what that camera would have recorded, offset included.
    image = apply_settings(r.render(t), params.get("exposure"))
    return TrueView(image=image, subject_mask=r.subject_mask(t), depth_m=r.depth(t), camera=cam)


def write_truth_from_frames(shot_dir: str | os.PathLike, evidence: dict[str, dict]) -> list[str]:
    """Write ``truth/`` for the simulated cameras among ``evidence`` (cam -> frames/<cam>.json dict).

    Simulated cameras put ``extra.sim = {index, n_cameras, seed, image_size_wh, true_exposure_ns}``
    (and ``subject``, ``motion_speed``: absent = ``"cylinder"``, 1.0) in their frames; the truth
    uses the same scene and arc, so it matches what they rendered.

    Returns:
        the camera ids the truth covers (empty when no frame is simulated).
    """
    sims = {cam: ev["extra"]["sim"] for cam, ev in evidence.items() if isinstance(ev.get("extra", {}).get("sim"), dict)}
    if not sims:
        return []
    scene, rig = sim_world(next(iter(sims.values())))
    cameras = {cam: rig[int(s["index"])] for cam, s in sims.items()}
    # Renamed cameras (--id) keep their own ids in the truth.
    cameras = {cam: type(c)(cam, c.image_size_wh, c.K, c.dist, c.R, c.t) for cam, c in cameras.items()}
    write_truth(shot_dir, scene, cameras, {cam: int(s["true_exposure_ns"]) for cam, s in sims.items()},
                exposures={cam: s.get("exposure") for cam, s in sims.items()})
    return sorted(cameras)


def main(argv: list[str] | None = None) -> int:
    """``python -m sim.rigtruth [--nice N] SHOT_DIR [CAM ...]``: truth from the stored ``frames/<cam>.json``.

    The host runs this in a separate process at the lowest CPU priority: the truth is material
    for evaluation (``bench quality``, tests), not part of the shot's pipeline, and rendering it
    costs about two CPU-seconds per 8-camera shot of the cylinder (about ten with the person:
    each camera rasterises the figure for its mask and its depth) that must not delay textures
    or the video.
    """
    p = argparse.ArgumentParser(prog="python -m sim.rigtruth", description="write truth/ of a live simulated shot")
    p.add_argument("--nice", type=int, default=0, help="lower this process's CPU priority by this much first")
    p.add_argument("shot_dir", type=Path)
    p.add_argument("cams", nargs="*", help="cameras (default: every frames/*.json)")
    a = p.parse_args(argv)
    if a.nice:
        os.nice(a.nice)
    shot_dir, cams = a.shot_dir, a.cams
    frames = shot_dir / "frames"
    paths = [frames / f"{c}.json" for c in cams] if cams else sorted(frames.glob("*.json"))
    evidence = {p.stem: json.loads(p.read_text()) for p in paths if p.is_file()}
    written = write_truth_from_frames(shot_dir, evidence)
    print(f"truth for {len(written)} simulated camera(s) in {shot_dir / 'truth'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
