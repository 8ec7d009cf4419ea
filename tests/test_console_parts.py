"""The console's parts without a browser: its messages, the simulated exposure, the tiles and the
shot's stages (unit); a camera's lock and previews, the store's listing and the operator's login
over real Zenoh sessions on loopback (zenoh). The whole console in Chromium is tests/test_console.py.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from nodes.runtime.procs import free_port, wait_for
from protocol.errors import ProtocolError
from protocol.messages import (
    CameraSettings,
    CameraSettingsReply,
    ClockReport,
    ConsoleLock,
    ConsoleRender,
    PreviewRequest,
    RenderRequest,
    Shoot,
    Status,
    StoreListing,
    StoreListRequest,
    WebSettingsReply,
    decode,
    decode_json,
    encode,
    encode_json,
)

# -- unit: messages ------------------------------------------------------------------------

@pytest.mark.unit
def test_console_messages_round_trip_and_refuse_bad_fields():
    msg = CameraSettings("op", "lock-1", "lock", ["cam00"], 8000.0, 100.0, 5500.0)
    assert decode(encode(msg), CameraSettings) == msg
    bad = [CameraSettings("op", "lock-1", "freeze"), CameraSettings("op", "a/b", "lock"),
           CameraSettings("op", "r", "lock", ["no/such"]), CameraSettings("op", "r", "lock", [], -5.0),
           PreviewRequest("op", 3_600_000), RenderRequest("op", "r1", "s1", speed=10.0),
           RenderRequest("op", "r1", "s1", easing="bounce"), RenderRequest("op", "r1", "s1", duration_s=0.1),
           StoreListRequest("op", 0), StoreListing("host", [{"shot": "x"}] * 101),
           CameraSettingsReply("cam00", "r1", "lock", True, {"shutter": 1.0})]
    for m in bad:
        with pytest.raises(ProtocolError):
            decode(encode(m), type(m))
    with pytest.raises(ProtocolError, match="reference"):
        decode_json(encode_json(ConsoleLock("lock", "ok")).replace('"ok"', '"../etc"'), ConsoleLock)
    with pytest.raises(ProtocolError, match="speed"):
        encode_json(ConsoleRender("s1", speed=0.0))
    with pytest.raises(ProtocolError, match="unknown fields"):
        decode_json(json.dumps({"v": 1, "type": "web_settings_reply", "request_id": "r", "mode": "lock",
                                "locked": True, "colour": 3}), WebSettingsReply)


# -- unit: the simulated exposure -----------------------------------------------------------

@pytest.mark.unit
def test_sim_exposure_spread_differs_per_camera_and_a_lock_evens_it_out():
    from sim.exposure import REFERENCE, SimExposure, apply_settings, auto_settings

    assert auto_settings(0, 3, 0.0) == REFERENCE
    autos = [auto_settings(0, i, 1.0) for i in range(5)]
    assert len({a["exposure_us"] for a in autos}) == 5 and auto_settings(0, 2, 1.0) == autos[2]  # seeded
    scene = np.full((8, 8, 3), 100, np.uint8)
    means = [apply_settings(scene, a).mean(axis=(0, 1)) for a in autos]
    assert np.ptp([m[1] for m in means]) > 5  # brightness differs ...
    assert np.ptp([m[0] / m[2] for m in means]) > 0.05  # ... and the colour balance too
    cams = [SimExposure(a) for a in autos]
    for c in cams:
        assert c.lock(autos[0]) == autos[0] and c.is_locked()
    locked = [c.apply(scene) for c in cams]
    assert all(np.array_equal(x, locked[0]) for x in locked)
    cams[1].unlock()
    assert cams[1].current() == autos[1]
    assert apply_settings(scene, REFERENCE) is scene


@pytest.mark.unit
def test_the_truth_view_carries_the_cameras_own_exposure():
    from sim.rigtruth import render_true_view

    params = {"index": 1, "n_cameras": 3, "seed": 0, "image_size_wh": [96, 72]}
    plain = render_true_view(params, "cam01", 1_700_000_000_000_000_000, supersample=1).image
    dark = render_true_view({**params, "exposure": {"exposure_us": 4000.0}}, "cam01", 1_700_000_000_000_000_000,
                            supersample=1).image
    assert abs(dark.mean() - plain.mean() / 2) < 2.0


# -- unit: tiles and the shot's stages --------------------------------------------------------

@pytest.mark.unit
def test_tiles_states_sweep_order_and_shot_stages():
    from nodes.web import console_state as cs

    assert cs.sweep_order(["web-1", "cam10", "cam2", "cam01"], []) == ["cam01", "cam2", "cam10", "web-1"]
    assert cs.sweep_order(["cam00", "cam01", "web-1"], ["cam01", "cam00"]) == ["cam01", "cam00", "web-1"]
    report = ClockReport("cam00", 5_000_000, 100_000, 0, 700_000, 900_000, 1.0, 20)
    p = cs.ShotProgress(request_id="console-1", state="requested", started_mono=time.monotonic())
    t = cs.Tile("cam00", alive=True)
    assert cs.tile_state(t, p, 0) == "syncing"
    t.sync = report
    assert cs.tile_state(t, p, 0) == "ready"
    assert not cs.on_shoot(p, Shoot("s1", 1000, 2000, ["cam00", "cam01"], {}, "someone-else"))
    assert cs.on_shoot(p, Shoot("s1", 1000, 2000, ["cam00", "cam01"], {}, "console-1"))
    assert cs.tile_state(t, p, 500) == "capturing" and cs.tile_state(t, p, 1500) == "uploading"
    cs.on_status(p, Status("s1", "host", "capture", 1, 2, "frame cam00 stored"))
    assert cs.tile_state(t, p, 1500) == "ready" and p.frames == (1, 2)
    cs.on_status(p, Status("s1", "host", "ready", 1, 2, "missing: cam01", True))
    cs.on_status(p, Status("s1", "renderer", "render", 1, 1, "textures 1/1"))
    cs.on_status(p, Status("s1", "renderer", "render", 30, 60, "frame 30/60"))
    assert p.state == "processing" and p.textures == (1, 1) and p.rendering == (30, 60) and p.running(time.monotonic())
    assert p.errors == ["host (ready): missing: cam01"]
    t.alive = False
    assert cs.tile_state(t, p, 1500) == "missing"
    d = cs.tile_dict(t, 1, 4, p, 1500, time.monotonic())
    assert d["offset_ms"] == 5.0 and d["uncertainty_ms"] == 0.1 and d["place"] == 1 and d["state"] == "missing"
    refused = cs.ShotProgress(request_id="console-2", state="requested", started_mono=time.monotonic())
    cs.on_status(refused, Status("refused-console-2", "host", "refused", 0, 0, "no synchronised camera is live", True))
    assert refused.state == "failed" and "no synchronised camera" in refused.message


@pytest.mark.unit
def test_variants_and_their_paths(tmp_path):
    from PIL import Image

    from pipeline.shotdir import ShotDir, safe_relpath
    from pipeline.variants import boomerang, write_variants

    assert boomerang([1, 2, 3, 4]) == [1, 2, 3, 4, 3, 2]
    shot = ShotDir(tmp_path / "s1")
    frames = [np.full((48, 64, 3), 20 * i, np.uint8) for i in range(6)]
    out = write_variants(shot.videos("r1"), frames, 15.0, gif=True, webp=True, boomerang_too=True)
    assert sorted(out) == ["boomerang_gif", "boomerang_mp4", "boomerang_webp", "gif", "webp"]
    assert Image.open(out["webp"]).n_frames == 6 and Image.open(out["boomerang_gif"]).n_frames == 10
    assert all(Path(p).parent == shot.render_dir("r1") for p in out.values())
    assert safe_relpath("renders/r1/bullet_time_boomerang.webp") and safe_relpath("bullet_time.webp")
    assert sorted(shot.store_files()) == sorted(f"renders/r1/{Path(p).name}" for p in out.values())


# -- zenoh: a camera's lock and previews, the store's listing, the operator's login ----------------

@pytest.fixture
def pair(tmp_path):
    """A router node and a client node on loopback (as a camera and an operator)."""
    from nodes.runtime import Node, NodeOptions

    old = {sg: signal.getsignal(sg) for sg in (signal.SIGINT, signal.SIGTERM)}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rig = f"c{os.getpid()}"
    try:
        with Node(NodeOptions(rig=rig, mode="router", listen=(endpoint,), node_id="cam00", data=str(tmp_path / "a")),
                  "camera") as a, \
             Node(NodeOptions(rig=rig, mode="client", connect=(endpoint,), node_id="op", data=str(tmp_path / "b")),
                  "tool") as b:
            yield a, b
    finally:
        for sg, h in old.items():
            signal.signal(sg, h)


def _controls(node, source):
    from nodes.camera import encode_jpeg
    from nodes.camera_settings import CameraControls
    from protocol.clock import SystemClock

    controls = CameraControls(node, source, SystemClock(), encode_jpeg)
    node.subscribe(node.keys.camera_settings, controls.on_settings, CameraSettings)
    node.subscribe(node.keys.preview_request, controls.on_preview_request, PreviewRequest)
    return controls


@pytest.mark.zenoh
def test_a_simulated_camera_locks_and_sends_thumbnails_only_while_leased(pair):
    import threading

    from nodes.camera_settings import attach_sim_exposure
    from nodes.sources import SimSource
    from protocol.clock import SystemClock

    cam, op = pair
    source = SimSource(SystemClock(), 1, 3, 0, (96, 72), supersample=1)
    attach_sim_exposure(source, 0, 1, 1.0)
    auto = source.exposure.current()
    controls = _controls(cam, source)
    threading.Thread(target=controls.preview_lease_loop, daemon=True).start()
    replies, previews = [], []
    op.subscribe(op.keys.settings_all, lambda m, k: replies.append((k, m)), CameraSettingsReply)
    op.subscribe(op.keys.preview_all, lambda m, k: previews.append(m.cam))
    time.sleep(0.5)
    before = source.capture(time.time_ns(), "still").image.mean()
    op.publish(op.keys.camera_settings, CameraSettings("op", "lock-1", "lock", [], 16000.0, 100.0, 5500.0))
    assert wait_for(lambda: replies, 5)
    key, reply = replies[0]
    assert key.endswith("/settings/cam00") and reply.locked and not reply.unsupported
    assert reply.applied == {"exposure_us": 16000.0, "iso": 100.0, "wb_kelvin": 5500.0} == reply.current
    after = source.capture(time.time_ns(), "still").image.mean()
    assert after > before * 16000 / auto["exposure_us"] * 0.8  # brighter by about the exposure ratio
    extra = controls.frame_extra({"sim": {"index": 1}})
    assert extra["camera_settings"]["locked"] and extra["sim"]["exposure"]["exposure_us"] == 16000.0
    # a settings message for another (unknown) camera: this camera neither changes nor answers
    op.publish(op.keys.camera_settings, CameraSettings("op", "lock-2", "unlock", ["no-such-cam"]))
    time.sleep(0.5)
    assert len(replies) == 1 and source.exposure.is_locked()
    # thumbnails only while the lease runs
    assert previews == []
    op.publish(op.keys.preview_request, PreviewRequest("op", 1500, 200, 64))
    assert wait_for(lambda: len(previews) >= 3, 5), previews
    time.sleep(2.0)
    n = len(previews)
    time.sleep(1.0)
    assert len(previews) == n  # the lease ran out


@pytest.mark.zenoh
def test_a_camera_that_cannot_lock_says_so_per_field(pair, tmp_path):
    import cv2

    from nodes.camera_settings import FILE_SOURCE_REASON
    from nodes.sources import FolderSource
    from protocol.clock import SystemClock

    cam, op = pair
    (tmp_path / "imgs").mkdir()
    cv2.imwrite(str(tmp_path / "imgs" / "a.jpg"), np.zeros((32, 32, 3), np.uint8))
    _controls(cam, FolderSource(SystemClock(), str(tmp_path / "imgs")))
    replies = []
    op.subscribe(op.keys.settings_all, lambda m, k: replies.append(m), CameraSettingsReply)
    time.sleep(0.5)
    op.publish(op.keys.camera_settings, CameraSettings("op", "lock-1", "lock", ["cam00"], 8000.0, 0.0, 5000.0))
    assert wait_for(lambda: replies, 5)
    r = replies[0]
    assert not r.locked and r.applied == {} and r.unsupported == {"exposure_us": FILE_SOURCE_REASON,
                                                                     "wb_kelvin": FILE_SOURCE_REASON}


class _HostOf:
    """What ``on_store_list`` reads of the host: its node (the real Host needs a whole rig)."""

    def __init__(self, node):
        self.node = node


@pytest.mark.zenoh
def test_the_host_lists_its_store_newest_first(pair):
    from nodes.host.console import on_store_list
    from pipeline.shotdir import ShotDir

    host_node, op = pair
    for shot, video in (("20260101-100000-001", True), ("20260101-110000-002", False)):
        d = ShotDir.of(host_node.data_dir, shot)
        d.write_frame("cam00", b"\xff\xd8\xff", {"frame_host_ns": 1_000_000})
        d.write_frame("cam01", b"\xff\xd8\xff", {"frame_host_ns": 3_500_000})
        d.write_shot({"status": "ready", "delivered": ["cam00", "cam01"], "missing": [], "timing": {
            "cam00": {"frame_host_ns": 1_000_000}, "cam01": {"frame_host_ns": 3_500_000}}})
        if video:
            d.video.write_bytes(b"mp4")
    host_node.queryable(host_node.keys.store_list, lambda q: on_store_list(_HostOf(host_node), q))
    time.sleep(0.3)
    replies = list(op.session.get(op.keys.store_list, payload=encode(StoreListRequest("op", 10)), timeout=5))
    listing = decode(replies[0].ok.payload.to_bytes(), StoreListing)
    assert [s["shot"] for s in listing.shots] == ["20260101-110000-002", "20260101-100000-001"]
    old = listing.shots[1]
    assert old["status"] == "rendered" and "bullet_time.mp4" in old["files"] and "frames/cam00.jpg" in old["files"]
    assert old["report"]["sync_spread_ms"] == 2.5
    # a bad listing request is counted and not answered
    assert [r for r in op.session.get(op.keys.store_list, payload=b"junk", timeout=1) if r.ok is not None] == []
    assert wait_for(lambda: host_node.counters["bad_store_queries"] == 1, 3)


@pytest.mark.zenoh
def test_the_console_login_is_checked_by_the_router(tmp_path):
    import zenoh

    from nodes.security import write_rig_security
    from nodes.web import WebConfig
    from nodes.web.console import Console
    from nodes.web.gateway import Gateway

    port = free_port()
    sec = write_rig_security(tmp_path / "sec", "rig", ["cam00"], port=port)
    conf = zenoh.Config.from_file(str(sec.host_config))
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    old = {sg: signal.getsignal(sg) for sg in (signal.SIGINT, signal.SIGTERM)}
    router = zenoh.open(conf)
    try:
        cfg = WebConfig(zenoh_config=str(sec.role_configs["web"]), data=str(tmp_path / "data"))
        (tmp_path / "data").mkdir()

        async def attempts():
            con = Console(Gateway(cfg, tmp_path / "data", "gw"))
            assert con.auth_needed
            wrong = await con.login("not-the-password")
            assert con.node is None
            right = await con.login(sec.users["operator"])
            ok_node = con.node is not None
            again_wrong = await con.login("guess")
            if con._lease_task is not None:
                con._lease_task.cancel()
            con.node.__exit__(None, None, None)
            return wrong, right, ok_node, again_wrong

        wrong, right, ok_node, again_wrong = asyncio.run(attempts())
        assert wrong[0] is False and "wrong operator password" in wrong[1]
        assert right == (True, "") and ok_node
        assert again_wrong[0] is False and "wrong operator password" in again_wrong[1]
        assert not list((tmp_path / "data").glob(".operator-*"))  # the password file is gone once used
    finally:
        router.close()
        for sg, h in old.items():
            signal.signal(sg, h)


@pytest.mark.unit
def test_the_console_names_a_settings_answer_from_an_unknown_camera(tmp_path, monkeypatch):
    from nodes.web import WebConfig
    from nodes.web import console as console_mod
    from nodes.web.gateway import Gateway

    monkeypatch.setattr(console_mod, "UNKNOWN_GRACE_S", 0.05)
    sent: list[dict] = []

    class Page:  # what the console sends a connected console page
        async def send(self, text: str) -> None:
            sent.append(json.loads(text))

    async def run():
        gw = Gateway(WebConfig(data=str(tmp_path)), tmp_path, "gw")
        gw.server.loop = asyncio.get_running_loop()
        con = console_mod.Console(gw)
        con.pages.add(Page())
        con._on_alive("ff/rig/alive/camera/cam00", True)
        con._on_settings(CameraSettingsReply("cam00", "r1", "lock", True, {"iso": 100.0}), "ff/rig/settings/cam00")
        con._on_settings(CameraSettingsReply("ghost", "r1", "lock", True), "ff/rig/settings/ghost")
        con._on_settings(CameraSettingsReply("cam00", "r1", "lock", True), "ff/rig/settings/other")
        await asyncio.sleep(0.3)
        return con

    con = asyncio.run(run())
    assert con.tiles["cam00"].settings.applied == {"iso": 100.0} and "ghost" not in con.tiles
    texts = [m["message"] for m in sent if m["type"] == "console_notice"]
    assert any("unknown camera 'ghost'" in t for t in texts) and any("on ff/rig/settings/other" in t for t in texts)
    assert len(texts) == 2  # the known camera's answer is no notice
