"""Truth for shots taken by the live simulated rig (the host writes it from the frames' evidence)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from sim.scene import arc_rig, default_scene
from sim.truth import write_truth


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
    first = next(iter(sims.values()))
    scene = default_scene(int(first["seed"]), subject=str(first.get("subject", "cylinder")),
                          motion_speed=float(first.get("motion_speed", 1.0)))
    rig = list(arc_rig(int(first["n_cameras"]), image_size_wh=tuple(first["image_size_wh"]), scene=scene).values())
    cameras = {cam: rig[int(s["index"])] for cam, s in sims.items()}
    # Renamed cameras (--id) keep their own ids in the truth.
    cameras = {cam: type(c)(cam, c.image_size_wh, c.K, c.dist, c.R, c.t) for cam, c in cameras.items()}
    write_truth(shot_dir, scene, cameras, {cam: int(s["true_exposure_ns"]) for cam, s in sims.items()})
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
