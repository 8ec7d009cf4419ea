"""``freezeframe renderer`` (the node) and ``freezeframe render`` (offline); the stage is ``pipeline.render``.

The node subscribes ``shot/*/ready``, ``shot/*/geometry``, ``shot/*/texture/*`` and
``cmd/render-request`` (a re-render, ``nodes.rerender``); it renders
a shot once its geometry and all its textures are in (or ``--wait-s`` after the geometry with
what is in), writes ``bullet_time.mp4`` and ``report.json``, and publishes ``shot/<s>/result``
and status, then ``shot/<s>/depth/<cam>`` for each camera the depth stage gave depth (the host
stores them: docs/depth.md section 5).
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nodes.errors import UserError
from nodes.runtime import Node, open_rerun, viz
from nodes.runtime.options import NodeOptions
from nodes.runtime.worker import JobLoop, geometry_from_msg, worker_shot_dir
from pipeline.options import PathOptions
from pipeline.render import RenderInputError, render_and_report, texture_arrays, warm_render_imports
from pipeline.shotdir import ShotDir, read_json
from nodes.rerender import rerender
from protocol.messages import Depth, GeometryMsg, RenderRequest, Result, ShotReady, TextureMsg
from viewsynth.camera import CameraModel
from viewsynth.path import VirtualPath
from viewsynth.scene import ShotGeometry
from viewsynth.textures import decode_textures

DONE_SHOTS_KEPT = 64  # ids of rendered shots remembered, so a late texture does not start a shot again
LIVE_SHOTS_KEPT = 8  # shots waiting for their geometry or textures; the oldest beyond this are given up


class RerunRenderLog:
    """``pipeline.render.RenderObserver`` to Rerun: the real cameras and proxies the render used,
    the virtual frustums, then each frame on the moving virtual camera.

    The photos themselves are logged by the geometry and texture workers
    (``world/cams/<cam>/image``); logging the foreground textures there too would hide them.
    """

    def __init__(self, rec):
        self.rec = rec
        self.depth = 0.0

    def path(self, geometry: ShotGeometry, path: VirtualPath) -> None:
        viz.log_geometry(self.rec, geometry)
        depth = viz.frustum_depth(geometry)
        # Fewer, smaller virtual frustums than real ones: the real cameras and their photos stand out.
        viz.log_virtual_path(self.rec, path, every=max(1, len(path) // 8), image_plane_distance=0.4 * depth)
        self.depth = 0.8 * depth

    def frame(self, k: int, frame: np.ndarray, cam: CameraModel | None) -> None:
        viz.log_render_frame(self.rec, k, frame, cam, image_plane_distance=self.depth)

    def depth_maps(self, depth, images: dict[str, np.ndarray]) -> None:
        """The depth stage's maps (``world/cams/<cam>/depth``) and their fused cloud (``world/points/subject``)."""
        from pipeline.depth import fused_points, quantised

        for c, d in depth.depths.items():
            viz.log_depth(self.rec, c, quantised(d, depth.unit_m), depth.unit_m)
        viz.log_points(self.rec, "world/points/subject", *fused_points(depth, images))


# --------------------------------------------------------------------------- freezeframe render


@dataclass(frozen=True, kw_only=True)
class RenderConfig(PathOptions):
    """``freezeframe render <shot-dir>``."""

    shot_dir: str
    output: str | None = None  # video path; None = <shot-dir>/bullet_time.mp4
    gif: bool = False
    webp: bool = False
    boomerang: bool = False
    save_frames: str | None = None  # also write the frames as PNG here
    json: bool = False  # print the result as JSON
    rerun: tuple[str, ...] = ("off",)
    recording_id: str | None = None
    at_s: float | None = None  # clip shots: render at this instant, seconds from the trigger (nodes.clip_render)
    at_ns: int | None = None  # or at this host time
    time_slice: tuple[float, float] | None = None  # or with the instant moving T0 -> T1 during the sweep
    slice_keys: int | None = None  # the time slice's key instants (None: one per camera of the path)
    engine: str = "auto"  # what draws the depth proxies' subject: auto | gl | cpu (viewsynth.gldepth)


def render_main(config: RenderConfig) -> int:
    """The offline renderer: ``bullet_time.mp4`` and ``report.json`` of one shot folder."""
    if config.at_s is not None or config.at_ns is not None or config.time_slice is not None:
        from nodes.clip_render import clip_render_main

        return clip_render_main(config)
    shot_dir = Path(config.shot_dir)
    if not shot_dir.is_dir():
        raise UserError(f"{shot_dir} is not a folder")
    rec = open_rerun(config, "render")
    try:
        res = render_and_report(shot_dir, gif=config.gif, webp=config.webp, boomerang=config.boomerang,
                                frames_dir=config.save_frames, output=config.output, engine=config.engine,
                                observer=RerunRenderLog(rec) if rec is not None else None, **config.render_kwargs())
    finally:
        if rec is not None:
            rec.flush()
    if config.json:
        print(json.dumps(res, indent=2))
    else:
        st = res["stages_s"]
        print(f"{res['video']}: {res['frame_count']} frames at {res['fps']:g} fps, {res['size_wh'][0]}x{res['size_wh'][1]}; "
              f"path {st['path']:.2f} s, rendering {st['rendering']:.2f} s ({res['fps_render']} fps), "
              f"encoding {st['encoding']:.2f} s")
        for path in res["variants"].values():
            print(f"  {path}")
    return 0


# --------------------------------------------------------------------------- the node


@dataclass(frozen=True, kw_only=True)
class RendererConfig(NodeOptions, PathOptions):
    """``freezeframe renderer``."""

    gif: bool = False
    webp: bool = False
    boomerang: bool = False
    wait_s: float = 120.0  # after the geometry, wait this long for missing textures


def describe_job(job) -> tuple[str, str]:
    """(shot, label) of a render job: a shot id, or a re-render request."""
    return (job.shot, f"re-render {job.request_id}") if isinstance(job, RenderRequest) else (job, "render")


@dataclass
class LiveShot:
    """What the renderer holds of a shot until it is rendered."""

    shot_dir: ShotDir
    geometry: ShotGeometry | None = None
    geometry_at: float | None = None  # time.monotonic() the geometry came
    decoded: dict[str, dict[str, np.ndarray]] | None = None  # cam -> texture_arrays, decoded as they came
    queued: bool = False


class RendererWorker:
    """Collects each shot's geometry and textures (messages or files) and renders it once.

    A shot is rendered when its geometry and the textures of every camera of the geometry are
    in, or ``wait_s`` after the geometry with whatever is in (at least 2 cameras). Callbacks run
    on Zenoh's threads; rendering runs on the worker thread. A shot's state is dropped once it is
    rendered (or given up: more than LIVE_SHOTS_KEPT newer shots came first); only its id is
    remembered (the last DONE_SHOTS_KEPT).
    """

    def __init__(self, node: Node, config: RendererConfig):
        self.node = node
        self.config = config
        self.lock = threading.Lock()
        self.live: dict[str, LiveShot] = {}
        self.done: dict[str, None] = {}  # insertion-ordered set of rendered shot ids
        self.jobs: JobLoop[str | RenderRequest] = JobLoop(node, "render", self.run, describe_job, idle=self.tick,
                                                          poll_s=0.2)

    def _shot(self, shot: str, given_dir: str | None = None) -> LiveShot | None:
        """The live state of ``shot`` (created on first sight), None once it is rendered; with the lock held."""
        if shot in self.done:
            return None
        s = self.live.get(shot)
        if s is None:
            s = self.live[shot] = LiveShot(worker_shot_dir(self.node, shot, given_dir))
            waiting = [k for k, v in self.live.items() if not v.queued and k != shot]
            for old in waiting[:max(0, len(self.live) - LIVE_SHOTS_KEPT)]:
                self.node.log.warning("shot %s: given up (still no geometry or textures, %d newer shots)",
                                      old, LIVE_SHOTS_KEPT)
                del self.live[old]
                self._remember_done(old)
        elif given_dir and Path(given_dir).is_dir():
            s.shot_dir = ShotDir(given_dir)
        return s

    def on_ready(self, msg: ShotReady, key: str) -> None:
        with self.lock:
            s = self._shot(msg.shot, msg.shot_dir)
            if s is None:
                return
            shot_dir, known = s.shot_dir, s.geometry is not None
        if not known and shot_dir.geometry_json.exists():  # stored before we joined
            try:
                g = ShotGeometry.load(shot_dir.root)
            except (OSError, ValueError, KeyError) as exc:
                self.node.log.warning("geometry.json of shot %s unreadable: %s", msg.shot, exc)
            else:
                with self.lock:
                    if s.geometry is None:
                        s.geometry, s.geometry_at = g, time.monotonic()
        self._check(msg.shot)

    def on_geometry(self, msg: GeometryMsg, key: str) -> None:
        g = geometry_from_msg(self.node, msg)
        if g is None:
            return
        with self.lock:
            s = self._shot(msg.shot)
            if s is None:
                return
            shot_dir = s.shot_dir
        if not shot_dir.geometry_json.exists():
            g.save(shot_dir.root)  # a renderer on another machine keeps its own copy
        with self.lock:
            s.geometry = g
            s.geometry_at = s.geometry_at or time.monotonic()
        self.node.log.info("geometry of shot %s: %d cameras", msg.shot, len(g.cameras))
        self._check(msg.shot)

    def on_texture(self, msg: TextureMsg, key: str) -> None:
        with self.lock:
            s = self._shot(msg.shot)
            if s is None:
                return
            shot_dir = s.shot_dir
        if not shot_dir.texture_paths(msg.cam)["fg"].exists():
            shot_dir.write_textures(msg.cam, {"fg": msg.fg_png, "bg": msg.bg_jpg, "mask": msg.mask_png})
        try:  # decoded now, while the other cameras are still being textured
            arrays = texture_arrays(decode_textures(msg.fg_png, msg.bg_jpg, msg.mask_png))
        except ValueError as exc:
            self.node.log.warning("shot %s: textures of %s do not decode (%s); reading the files instead",
                                  msg.shot, msg.cam, exc)
        else:
            with self.lock:
                if s.decoded is None:
                    s.decoded = {}
                s.decoded[msg.cam] = arrays
        self._check(msg.shot)

    def _check(self, shot: str, timed_out: bool = False) -> None:
        with self.lock:
            s = self.live.get(shot)
            if s is None or s.geometry is None or s.queued:
                return
            g, shot_dir = s.geometry, s.shot_dir
        have = [c for c in g.order if shot_dir.texture_paths(c)["fg"].exists()]
        self.node.status(shot, "render", len(have), len(g.order), f"textures {len(have)}/{len(g.order)}")
        if len(have) == len(g.order) or (timed_out and len(have) >= 2):
            with self.lock:
                s.queued = True
            self.jobs.put(shot)

    def tick(self) -> None:
        """Render shots whose textures are overdue with what is in."""
        now = time.monotonic()
        with self.lock:
            late = [shot for shot, s in self.live.items()
                    if s.geometry_at is not None and now - s.geometry_at > self.config.wait_s and not s.queued]
        for shot in late:
            self._check(shot, timed_out=True)

    def _remember_done(self, shot: str) -> None:
        """Record ``shot`` as finished (with the lock held); only the last DONE_SHOTS_KEPT are kept."""
        self.done[shot] = None
        while len(self.done) > DONE_SHOTS_KEPT:
            self.done.pop(next(iter(self.done)))

    def _finish(self, shot: str) -> LiveShot:
        """Drop the shot's state (it is rendered, or failed for good); returns it."""
        with self.lock:
            s = self.live.pop(shot)
            self._remember_done(shot)
        return s

    def on_render_request(self, msg: RenderRequest, key: str) -> None:
        self.node.log.info("re-render %s of shot %s asked by %s", msg.request_id, msg.shot, msg.requester)
        self.jobs.put(msg)

    def run(self, shot: str | RenderRequest) -> None:
        node, cfg = self.node, self.config
        if isinstance(shot, RenderRequest):  # a re-render: the shot's folder is read again, its video stays
            rerender(node, worker_shot_dir(node, shot.shot), cfg.render_kwargs(), shot)
            return
        s = self._finish(shot)
        total = 0

        def progress(done: int, n: int) -> None:
            nonlocal total
            total = n
            if done == n or done % 30 == 0:
                node.status(shot, "render", done, n, f"frame {done}/{n}")

        info = read_json(s.shot_dir.shot_json, {}) or {}
        triggered_ns = (info.get("trigger") or {}).get("triggered_ns")
        try:
            res = render_and_report(
                s.shot_dir.root, geometry=s.geometry, gif=cfg.gif, webp=cfg.webp, boomerang=cfg.boomerang,
                progress=progress, textures=s.decoded or {},
                observer=RerunRenderLog(node.rr) if node.rr is not None else None,
                total_s=(time.time_ns() - triggered_ns) / 1e9 if triggered_ns else None, **cfg.render_kwargs())
        except (RenderInputError, ValueError, OSError) as exc:
            self.jobs.fail(shot, f"{type(exc).__name__}: {exc}")
            node.publish(node.keys.result(shot), Result(shot, node.id, "", 0, {}, ok=False, error=str(exc)))
            return
        node.publish(node.keys.result(shot), Result(shot, node.id, res["video"], res["frame_count"], res["stages_s"]))
        st = res["stages_s"]
        node.status(shot, "render", res["frame_count"], res["frame_count"],
                    f"{res['video']}: path {st['path']:.2f} s, rendering {st['rendering']:.2f} s, "
                    f"encoding {st['encoding']:.2f} s")
        node.counters["renders"] += 1
        node.log.info("shot %s rendered: %s", shot, res["video"])
        # after the result: the video is what the rig waits for, the depth files follow it
        self.publish_depth(shot, s.shot_dir, res["cameras"])

    def publish_depth(self, shot: str, shot_dir: ShotDir, cams: list[str]) -> None:
        """``shot/<s>/depth/<cam>`` (``Depth``) for each of ``cams`` with depth files (this render's
        depth stage wrote them, or an earlier render's), read back from the shot folder: the host
        stores them, so its store serves them to the machines that are not this one."""
        node = self.node
        for cam in cams:
            if not shot_dir.depth_json(cam).is_file():  # written last: where it is, both images are
                continue
            try:
                meta = read_json(shot_dir.depth_json(cam))
                msg = Depth(shot, cam, node.id, shot_dir.depth(cam).read_bytes(), shot_dir.depth_conf(cam).read_bytes(),
                            float(meta["depth_unit_m"]), meta)
                node.publish(node.keys.depth(shot, cam), msg)
            except (OSError, ValueError, KeyError, TypeError) as exc:  # ProtocolError (too large) is a ValueError
                node.counters["unpublished_depth"] += 1
                node.log.warning("shot %s: depth of %s not published: %s", shot, cam, exc)
            else:
                node.counters["published_depth"] += 1


def main(config: RendererConfig) -> int:
    """Run the renderer node until SIGINT/SIGTERM."""
    threading.Thread(target=warm_render_imports, name="imports", daemon=True).start()  # before the first shot
    with Node(config, "renderer") as node:
        worker = RendererWorker(node, config)
        node.subscribe(node.keys.ready_all, worker.on_ready, ShotReady)
        node.subscribe(node.keys.geometry_all, worker.on_geometry, GeometryMsg)
        node.subscribe(node.keys.texture_all, worker.on_texture, TextureMsg)
        node.subscribe(node.keys.render_request, worker.on_render_request, RenderRequest)
        print(f"freezeframe renderer: {node.id} on rig {config.rig}", flush=True)
        worker.jobs.serve(join_timeout_s=30)
    return 0
