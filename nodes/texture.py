"""``freezeframe texture``: the texture worker process (the stage is ``pipeline.texture``).

Subscribes ``work/texture/<worker>`` (jobs from the host), ``shot/*/geometry`` and
``shot/*/result``; publishes ``shot/<s>/texture/<cam>`` and ``shot/<s>/status``; declares
``alive/texture/<worker>``. The host hands each (shot, camera) to one live worker and to another
when that worker's liveliness goes; a worker that finds the textures already complete on disk
publishes them again instead of recomputing, so each (shot, camera) is stored once.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

from nodes.runtime import Node, viz
from nodes.runtime.options import NodeOptions
from nodes.runtime.worker import JobLoop, ensure_local_frames, geometry_from_msg, worker_shot_dir
from pipeline.options import GEOMETRY_WAIT_S, SegmenterOptions, TextureOptions
from pipeline.shotdir import ShotDir
from pipeline.texture import NeighbourMasks, load_geometry, make_segmenter_from, texture_camera
from protocol.messages import GeometryMsg, Result, TextureJob, TextureMsg
from viewsynth.scene import ShotGeometry
from viewsynth.segment import ModelError

LIVE_SHOTS_KEPT = 4  # geometries held for shots whose result never comes (a renderer that died)


@dataclass(frozen=True, kw_only=True)
class TextureConfig(NodeOptions, SegmenterOptions, TextureOptions):
    """``freezeframe texture``."""

    geometry_wait_s: float = GEOMETRY_WAIT_S  # per shot, before texturing without the geometry
    throttle_s: float = 0.0  # pause before each job (share a busy machine)


class TextureWorker:
    """Jobs in (Zenoh callback threads), processed one at a time on the worker thread.

    Holds per live shot its geometry, the deadline of the wait for it and the neighbours' masks;
    a shot's state goes when its result comes (it is rendered), or when newer shots push it out.
    """

    def __init__(self, node: Node, config: TextureConfig, segmenter):
        self.node = node
        self.config = config
        self.segmenter = segmenter
        self.jobs: JobLoop[TextureJob] = JobLoop(node, "texture", self.run_job, lambda j: (j.shot, j.cam))
        self.geometries: OrderedDict[str, ShotGeometry] = OrderedDict()
        self.geometry_deadline: dict[str, float] = {}
        self.shot_dirs: dict[str, ShotDir] = {}
        self.masks = NeighbourMasks()
        self.lock = threading.Lock()
        self.geometry_arrived = threading.Condition(self.lock)
        self.done = 0

    def on_job(self, job: TextureJob, key: str) -> None:
        if job.worker != self.node.id:
            self.node.counters["jobs_for_others"] += 1
            return
        self.node.log.info("job %s/%s (attempt %d)", job.shot, job.cam, job.attempt)
        self.jobs.put(job)

    def on_geometry(self, msg: GeometryMsg, key: str) -> None:
        g = geometry_from_msg(self.node, msg)
        if g is None:
            return
        with self.lock:
            self._keep(msg.shot, g)
            self.geometry_arrived.notify_all()
        self.node.log.info("geometry of shot %s: %d cameras", msg.shot, len(g.cameras))

    def on_result(self, msg: Result, key: str) -> None:
        """The shot is rendered: it needs no more textures."""
        self.forget(msg.shot)

    def forget(self, shot: str) -> None:
        with self.lock:
            self.geometries.pop(shot, None)
            self.geometry_deadline.pop(shot, None)
            shot_dir = self.shot_dirs.pop(shot, None)
        if shot_dir is not None:
            self.masks.drop(shot_dir.root)

    def _keep(self, shot: str, g: ShotGeometry) -> None:
        """Hold ``g`` for ``shot`` (with the lock held); the oldest shots beyond LIVE_SHOTS_KEPT go."""
        self.geometries[shot] = g
        self.geometries.move_to_end(shot)
        while len(self.geometries) > LIVE_SHOTS_KEPT:
            old, _ = self.geometries.popitem(last=False)
            self.geometry_deadline.pop(old, None)
            old_dir = self.shot_dirs.pop(old, None)
            if old_dir is not None:
                self.masks.drop(old_dir.root)

    def geometry_for(self, shot: str, shot_dir: ShotDir) -> ShotGeometry | None:
        """The shot's geometry, waiting for it at most ``geometry_wait_s`` per shot.

        Woken by the geometry message; the shot folder is looked at every half second too, for
        a geometry published before this worker subscribed.
        """
        with self.lock:
            deadline = self.geometry_deadline.setdefault(shot, time.monotonic() + self.config.geometry_wait_s)
        while True:
            with self.lock:
                g = self.geometries.get(shot)
            if g is None:
                g = load_geometry(shot_dir.root)
                if g is not None:
                    with self.lock:
                        self._keep(shot, g)
            left = deadline - time.monotonic()
            if g is not None or left <= 0 or self.node.stopping.is_set():
                return g
            with self.lock:
                if shot not in self.geometries:
                    self.geometry_arrived.wait(timeout=min(0.5, left))

    def run_job(self, job: TextureJob) -> None:
        node, cfg = self.node, self.config
        shot = worker_shot_dir(node, job.shot, job.shot_dir)
        with self.lock:
            self.shot_dirs[job.shot] = shot
        if not ensure_local_frames(node, shot, [job.cam]):
            self.jobs.fail(job, "frame is not in the store")
            return
        if shot.has_textures(job.cam):
            # Stored already (by a worker that died before publishing): publish, do not redo.
            enc = {k: p.read_bytes() for k, p in shot.texture_paths(job.cam).items()}
            node.counters["already_stored"] += 1
            node.publish(node.keys.texture(job.shot, job.cam),
                         TextureMsg(job.shot, job.cam, node.id, enc["fg"], enc["bg"], enc["mask"], "stored", {}))
            return
        geometry = self.geometry_for(job.shot, shot)
        if geometry is not None and cfg.inpaint == "multiview":
            ensure_local_frames(node, shot, sorted(geometry.cameras))  # the neighbours' frames
        if cfg.throttle_s > 0:
            time.sleep(cfg.throttle_s)
        try:
            res = texture_camera(shot.root, job.cam, geometry, self.segmenter, inpaint=cfg.inpaint,
                                 neighbours=cfg.neighbours, hole_dilate_px=cfg.hole_dilate_px, masks=self.masks)
        except (FileNotFoundError, ValueError, ModelError) as exc:
            self.jobs.fail(job, str(exc))
            return
        enc = res["encoded"]
        node.publish(node.keys.texture(job.shot, job.cam),
                     TextureMsg(job.shot, job.cam, node.id, enc["fg"], enc["bg"], enc["mask"], res["segmenter"],
                                res["stages_s"]))
        self.done += 1
        node.counters["jobs_done"] += 1
        st = res["stages_s"]
        node.log.info("%s/%s done: %s %.0f ms, %s %.0f ms", job.shot, job.cam, res["segmenter"],
                      st["segmentation"] * 1000, res["inpaint"]["method"], st["inpainting"] * 1000)
        node.status(job.shot, "texture", self.done, 0,
                    f"{job.cam}: {res['segmenter']} {st['segmentation'] * 1000:.0f} ms, "
                    f"{res['inpaint']['method']} {st['inpainting'] * 1000:.0f} ms")
        viz.log_texture(node.rr, job.cam, res["image"], res["textures"])


def main(config: TextureConfig) -> int:
    """Run one texture worker until SIGINT/SIGTERM."""
    segmenter = make_segmenter_from(config)  # fail before joining the rig: a missing model is a user error
    with Node(config, "texture") as node:
        worker = TextureWorker(node, config, segmenter)
        node.subscribe(node.keys.texture_work(node.id), worker.on_job, TextureJob)
        node.subscribe(node.keys.geometry_all, worker.on_geometry, GeometryMsg)
        node.subscribe(node.keys.result_all, worker.on_result, Result)
        print(f"freezeframe texture: worker {node.id} on rig {config.rig}, segmenter {segmenter.name}", flush=True)
        worker.jobs.serve(join_timeout_s=10)
    return 0
