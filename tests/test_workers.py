"""The workers' shared loop and their per-shot state, with a real Zenoh session on loopback.

The renderer forgets a shot once it is rendered (a late texture does not bring it back); the
texture worker keeps geometries only for live shots; a failing job is counted and reported.
"""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest

from nodes.runtime.procs import free_port
from tests.conftest import wait_until
from tests.test_render import DESIGN_REPORT_KEYS, _cameras, _geometry, _raytrace

pytestmark = pytest.mark.zenoh


@pytest.fixture
def node(tmp_path):
    from nodes.runtime import Node, NodeOptions

    old = {sg: signal.getsignal(sg) for sg in (signal.SIGINT, signal.SIGTERM)}
    options = NodeOptions(rig=f"w{os.getpid()}", mode="peer", listen=(f"tcp/127.0.0.1:{free_port()}",),
                          node_id="worker", data=str(tmp_path / "data"))
    try:
        with Node(options, "renderer") as n:
            yield n
    finally:
        for sg, h in old.items():
            signal.signal(sg, h)


def _messages(cams, geo):
    from protocol.messages import GeometryMsg, TextureMsg
    from viewsynth.textures import encode_textures, make_textures

    pts = np.zeros((4, 3), np.float32)
    geometry = GeometryMsg("s1", "tool", geo.to_dict(), pts, np.zeros((4, 3), np.uint8), np.zeros(4, np.int8))
    textures = []
    for name, cam in cams.items():
        img, mask, bg = _raytrace(cam)
        enc = encode_textures(make_textures(img, mask, mask, bg))
        textures.append(TextureMsg("s1", name, "tool", enc["fg"], enc["bg"], enc["mask"]))
    return geometry, textures


def test_the_renderer_drops_a_shot_once_rendered_and_writes_the_whole_report(node, tmp_path):
    from nodes.renderer import RendererConfig, RendererWorker

    cams = _cameras(3, size=(160, 120))
    geometry, textures = _messages(cams, _geometry(cams))
    worker = RendererWorker(node, RendererConfig(frames=8, fps=8.0))
    worker.on_geometry(geometry, "")
    for t in textures:
        worker.on_texture(t, "")
    assert worker.jobs.jobs.get(timeout=5) == "s1"  # every texture in: queued
    assert set(worker.live["s1"].decoded) == set(cams)
    worker.run("s1")
    assert worker.live == {} and "s1" in worker.done  # nothing of the shot is held after its video
    shot_dir = tmp_path / "data" / "shots" / "s1"
    assert (shot_dir / "bullet_time.mp4").is_file()
    report = json.loads((shot_dir / "report.json").read_text())
    assert set(report) >= DESIGN_REPORT_KEYS and report["render"]["frame_count"] == 8
    worker.on_texture(textures[0], "")  # a late texture of a rendered shot
    worker.on_geometry(geometry, "")
    assert worker.live == {} and worker.jobs.jobs.empty()


def test_the_renderer_gives_up_the_oldest_waiting_shots(node):
    from nodes.renderer import LIVE_SHOTS_KEPT, RendererConfig, RendererWorker
    from protocol.messages import ShotReady

    worker = RendererWorker(node, RendererConfig())
    shots = [f"w{k}" for k in range(LIVE_SHOTS_KEPT + 2)]
    for s in shots:  # announced, but no geometry ever comes
        worker.on_ready(ShotReady(s, ""), "")
    assert list(worker.live) == shots[-LIVE_SHOTS_KEPT:]
    assert set(shots[:2]) <= set(worker.done)


def test_the_texture_worker_keeps_geometries_of_live_shots_only(node):
    from nodes.texture import LIVE_SHOTS_KEPT, TextureConfig, TextureWorker
    from protocol.messages import GeometryMsg, Result

    cams = _cameras(3, size=(160, 120))
    geo = _geometry(cams)
    worker = TextureWorker(node, TextureConfig(segmenter="geometry"), segmenter=None)
    pts = np.zeros((4, 3), np.float32)
    shots = [f"s{k}" for k in range(LIVE_SHOTS_KEPT + 3)]
    for s in shots:
        worker.on_geometry(GeometryMsg(s, "tool", geo.to_dict(), pts, np.zeros((4, 3), np.uint8), np.zeros(4, np.int8)), "")
    assert list(worker.geometries) == shots[-LIVE_SHOTS_KEPT:]  # the oldest went
    worker.on_result(Result(shots[-1], "rend", "v.mp4", 8, {}), "")
    assert shots[-1] not in worker.geometries and len(worker.geometries) == LIVE_SHOTS_KEPT - 1


def test_a_failing_job_is_counted_and_reported_and_the_loop_goes_on(node):
    import threading

    from nodes.runtime.worker import JobLoop
    from protocol.messages import Status

    statuses: list[Status] = []
    node.subscribe(node.keys.status("s9"), lambda m, k: statuses.append(m), Status)
    done = []

    def run(job: str) -> None:
        if job == "bad":
            raise RuntimeError("boom")
        done.append(job)

    loop = JobLoop(node, "texture", run, lambda j: ("s9", j))
    for job in ("bad", "good"):
        loop.put(job)
    thread = threading.Thread(target=loop.loop, daemon=True)
    thread.start()
    try:
        wait_until(lambda: done == ["good"], 10, "the job after the failing one")
        assert node.counters["failed_texture"] == 1
        wait_until(lambda: any(s.error and "RuntimeError: boom" in s.message for s in statuses), 10,
                   "the error status")
    finally:
        node.stopping.set()
        thread.join(5)
