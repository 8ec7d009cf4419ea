"""``freezeframe geometry``: the geometry worker process (the stage is ``pipeline.geometry``).

Subscribes ``shot/*/ready``; for each shot, reads its folder (the host's on this machine, else
fetched from the store queryable into our data folder), runs ``process_shot`` (reusing the
previous shot's poses when no camera moved), publishes ``shot/<shot>/geometry`` and status.
With ``--once SHOT_DIR`` it processes one folder and exits, without Zenoh.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nodes.runtime import viz
from nodes.runtime import Node
from nodes.runtime.options import NodeOptions
from nodes.runtime.worker import JobLoop, ensure_local_frames, worker_shot_dir
from pipeline.geometry import (
    GeometryError,
    frame_files,
    latest_geometry_shot,
    make_silhouette_segmenter,
    process_shot,
    shot_calibration,
    summary,
)
from protocol.messages import GeometryMsg, ShotReady
from viewsynth.camera import CalibrationError
from viewsynth.imageio import read_rgb
from viewsynth.sfm import SfMError

HANDLED_SHOTS_KEPT = 256  # shot ids remembered, so a shot announced again is not computed again


@dataclass(frozen=True, kw_only=True)
class GeometryConfig(NodeOptions):
    """``freezeframe geometry``."""

    calib: str | None = None  # rig calibration file: skip pose estimation
    ignore_shot_calibration: bool = False  # run SfM even when the shot holds a calibration.json
    previous: str | None = None  # the rig's previous shot folder: reuse its poses when no camera moved
    silhouettes: str = "off"  # off | selfie: visual hull from these masks with known poses
    once: str | None = None  # process this one shot folder and exit (no Zenoh)


class GeometryWorker:
    """Each announced shot once, in order; the last shot with a geometry is the next one's ``previous``."""

    def __init__(self, node: Node, config: GeometryConfig, segmenter):
        self.node, self.config, self.segmenter = node, config, segmenter
        self.previous = Path(config.previous) if config.previous else None
        self.handled: dict[str, None] = {}  # insertion-ordered: the last HANDLED_SHOTS_KEPT shot ids
        self.jobs: JobLoop[ShotReady] = JobLoop(node, "geometry", self.run, lambda r: (r.shot, "geometry"), poll_s=0.2)

    def on_ready(self, ready: ShotReady, key: str) -> None:
        self.jobs.put(ready)

    def run(self, ready: ShotReady) -> None:
        node, shot_id = self.node, ready.shot
        if shot_id in self.handled:  # announced again (a host restart, a retry): already done
            node.log.debug("shot %s: already handled", shot_id)
            return
        self.handled[shot_id] = None
        while len(self.handled) > HANDLED_SHOTS_KEPT:
            self.handled.pop(next(iter(self.handled)))
        shot = worker_shot_dir(node, shot_id, ready.shot_dir)
        present = ensure_local_frames(node, shot, list(ready.delivered))
        node.status(shot_id, "geometry", 0, 1, f"{len(present)} frames")
        calib = shot_calibration(shot, self.config.calib, self.config.ignore_shot_calibration)
        previous = self.previous
        if previous is None and calib is None:
            previous = latest_geometry_shot(shot.root.parent, exclude=shot.root)
        try:
            geo = process_shot(shot.root, calibration=calib, previous=previous, segmenter=self.segmenter)
        except (GeometryError, SfMError, CalibrationError) as exc:
            self.jobs.fail(ready, str(exc))
            return
        msg = GeometryMsg(shot=shot_id, node=node.id, geometry=geo.to_dict(), points=geo.points.astype(np.float32),
                          colors=geo.colors.astype(np.uint8), labels=geo.labels.astype(np.int8))
        node.publish(node.keys.geometry(shot_id), msg)
        total = sum(geo.stages_s.values())
        node.status(shot_id, "geometry", 1, 1,
                    f"{geo.source}: {len(geo.cameras)} cameras, {len(geo.points)} points, {total:.2f} s"
                    + (f", dropped {', '.join(geo.dropped)}" if geo.dropped else ""))
        if node.rr is not None:
            files = frame_files(shot.root)
            viz.log_geometry(node.rr, geo, {c: read_rgb(files[c], error=GeometryError) for c in geo.cameras if c in files})
        self.previous = shot.root


def main(config: GeometryConfig) -> int:
    """Run the geometry worker until SIGINT/SIGTERM (or one folder with ``once``)."""
    segmenter = make_silhouette_segmenter(config.silhouettes)
    if config.once:
        geo = process_shot(config.once, calibration=config.calib, previous=config.previous, segmenter=segmenter)
        print(json.dumps(summary(geo)))
        return 0

    # pycolmap's logging (glog) installs failure-signal handlers that abort on SIGTERM: import
    # it before the node installs its own graceful SIGINT/SIGTERM handlers, so those win.
    import pycolmap  # noqa: F401

    with Node(config, "geometry") as node:
        worker = GeometryWorker(node, config, segmenter)
        node.subscribe(node.keys.ready_all, worker.on_ready, expected=ShotReady)
        node.log.info("waiting for shots on %s", node.keys.ready_all)
        worker.jobs.serve()
    return 0
