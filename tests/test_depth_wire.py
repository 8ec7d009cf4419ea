"""The depth on the wire (``shot/<s>/depth/<cam>``, docs/depth.md section 5), with real Zenoh
sessions on loopback: the renderer node's publish step reads the depth stage's files back and sends
them; a real ``Host`` stores them where absent and its store serves them byte-identical; a
malformed message is counted and dropped with a log line naming its shot and camera, and the next
good one is still stored."""

from __future__ import annotations

import json
import logging
import os
import signal

import numpy as np
import pytest

from nodes.runtime.procs import free_port
from tests.conftest import wait_until
from tests.test_render import _cameras

pytestmark = pytest.mark.zenoh

SHOT = "20261217-200000-001"
CAMS = ["c00", "c01", "c02"]


@pytest.fixture
def wire(tmp_path):
    """A host (router, a real ``Host`` subscribed to ``depth_all`` as ``nodes.host.main`` is) that
    knows ``SHOT``, and a renderer session on its own data folder (a renderer on another machine)."""
    from nodes.host import Host, HostConfig, ShotState
    from nodes.host.work import store_depth
    from nodes.runtime import Node, NodeOptions
    from protocol.messages import Depth, Status

    old = {sg: signal.getsignal(sg) for sg in (signal.SIGINT, signal.SIGTERM)}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rig = f"d{os.getpid()}"
    args = HostConfig(rig=rig, mode="router", listen=(endpoint,), node_id="host", data=str(tmp_path / "host"))
    try:
        with Node(args, "host", "host") as hnode, \
             Node(NodeOptions(rig=rig, mode="client", connect=(endpoint,), node_id="rend",
                              data=str(tmp_path / "rend")), "renderer") as rnode:
            host = Host(hnode, args)
            hnode.subscribe(hnode.keys.depth_all, lambda msg, key: store_depth(host, msg, key), Depth)
            hnode.queryable(hnode.keys.store_all, host.on_store_query)
            shot_dir = tmp_path / "host" / "shots" / SHOT
            shot_dir.mkdir(parents=True)
            with host.lock:
                host.shots[SHOT] = ShotState(SHOT, shot_dir, 0, 0, list(CAMS))
            heard = []  # declared after the depth subscriber: once a status gets through, depth does too
            hnode.subscribe(hnode.keys.status_all, lambda msg, key: heard.append(msg), Status)
            wait_until(lambda: rnode.status(SHOT, "probe") or heard, 5, "the renderer's session to reach the host")
            yield host, rnode
            host.close()
    finally:
        for sg, h in old.items():
            signal.signal(sg, h)


def stage_files(shot_dir, cams):
    """The depth stage's own files (``pipeline.depth.write_depth``) for ``cams``: a disc of depth
    2.5..3.5 m with confidence falling to its edge, 0 outside."""
    from pipeline.depth import ShotDepth, write_depth
    from pipeline.shotdir import ShotDir

    models = {c: m for c, m in _cameras(3, size=(64, 48)).items() if c in cams}
    yy, xx = np.mgrid[0:48, 0:64]
    r = np.hypot(xx - 32, yy - 24) / 20.0
    depths, confs = {}, {}
    for i, c in enumerate(models):
        depths[c] = np.where(r < 1, 2.5 + 0.8 * r + 0.1 * i, 0).astype(np.float32)
        confs[c] = np.clip(1 - r, 0, 1).astype(np.float32)
    write_depth(ShotDir(shot_dir), ShotDepth(models, depths, confs, 0.0001, k=1))
    return ShotDir(shot_dir)


def renderer_worker(rnode):
    from nodes.renderer import RendererConfig, RendererWorker

    return RendererWorker(rnode, RendererConfig())


def test_the_renderers_depth_is_stored_by_the_host_and_served_back_byte_identical(wire, tmp_path):
    host, rnode = wire
    src = stage_files(tmp_path / "rend" / "shots" / SHOT, CAMS[:2])  # c02: no depth (left out)
    renderer_worker(rnode).publish_depth(SHOT, src, CAMS)
    assert rnode.counters["published_depth"] == 2 and rnode.counters["unpublished_depth"] == 0
    wait_until(lambda: host.node.counters["stored_depth"] == 2, 5, "both cameras' depth stored")
    dst = host.shots[SHOT].folder
    for cam in CAMS[:2]:
        for rel, path in ((f"depth/{cam}.png", src.depth(cam)), (f"depth/{cam}_conf.png", src.depth_conf(cam)),
                          (f"depth/{cam}.json", src.depth_json(cam))):
            assert rnode.fetch_store(SHOT, rel, 5) == path.read_bytes(), rel
    assert not dst.depth_json("c02").exists() and not dst.depth("c02").exists()
    assert not list(dst.root.rglob(".*.tmp"))
    meta = json.loads(dst.depth_json("c00").read_text())
    assert meta["depth_unit_m"] == 0.0001 and meta["size_wh"] == [64, 48]

    # sent again (a re-render, a second renderer): counted, the stored files left as they are
    stored = dst.depth("c00").stat().st_mtime_ns
    renderer_worker(rnode).publish_depth(SHOT, src, CAMS)
    wait_until(lambda: host.node.counters["duplicate_depth"] == 2, 5, "the duplicates counted")
    assert dst.depth("c00").stat().st_mtime_ns == stored and host.node.counters["stored_depth"] == 2


def test_a_malformed_depth_message_is_counted_and_dropped_and_nothing_else_is_lost(wire, tmp_path, caplog):
    from protocol.messages import Depth, encode
    from viewsynth import imageio

    host, rnode = wire
    src = stage_files(tmp_path / "rend" / "shots" / SHOT, CAMS)
    keys = rnode.keys
    png, conf = src.depth("c00").read_bytes(), src.depth_conf("c00").read_bytes()
    meta = json.loads(src.depth_json("c00").read_text())
    eight_bit = imageio.encode_image(np.zeros((48, 64), np.uint8), ".png")
    small_conf = imageio.encode_image(np.zeros((24, 32), np.uint8), ".png")
    bad = {
        "not msgpack": b"\x00junk",
        "depth not a 16-bit PNG": encode(Depth(SHOT, "c00", "rend", eight_bit, conf, 0.0001, meta)),
        "confidence of another size": encode(Depth(SHOT, "c00", "rend", png, small_conf, 0.0001, meta)),
        "unit not the JSON's": encode(Depth(SHOT, "c00", "rend", png, conf, 0.001, meta)),
        "not a PNG": encode(Depth(SHOT, "c00", "rend", b"\xff\xd8jpeg", conf, 0.0001, meta)),
    }
    caplog.set_level(logging.WARNING)
    for payload in bad.values():
        rnode.session.put(keys.depth(SHOT, "c00"), payload)
    # a good message of c01 on c00's key: not its key
    rnode.publish(keys.depth(SHOT, "c00"), Depth(SHOT, "c01", "rend", png, conf, 0.0001, meta))
    wait_until(lambda: host.node.counters["bad_messages"] == len(bad) + 1, 5, "every bad message counted")
    dropped = [r.getMessage() for r in caplog.records if r.name == "host.host" and r.levelno == logging.WARNING]
    assert len(dropped) == len(bad) + 1
    assert all(f"shot/{SHOT}/depth/c00" in m or (SHOT in m and "c01" in m) for m in dropped), dropped
    dst = host.shots[SHOT].folder
    assert not (dst.root / "depth").exists()  # nothing of them written

    # the next good messages are stored whole
    renderer_worker(rnode).publish_depth(SHOT, src, CAMS)
    wait_until(lambda: host.node.counters["stored_depth"] == 3, 5, "the good depth stored")
    assert all(dst.depth(c).read_bytes() == src.depth(c).read_bytes() for c in CAMS)
    assert host.node.counters["bad_messages"] == len(bad) + 1 and host.node.counters["handler_errors"] == 0

    # depth of a shot the host does not know: dropped with a line naming it
    other = "20261217-200000-999"
    rnode.publish(keys.depth(other, "c00"), Depth(other, "c00", "rend", png, conf, 0.0001, meta))
    wait_until(lambda: any(other in r.getMessage() and "c00" in r.getMessage() for r in caplog.records), 5,
               "the unknown shot's line")
    assert not (tmp_path / "host" / "shots" / other).exists()
