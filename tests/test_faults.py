"""Faults survived and bad input rejected (issue 8), on a rig of real processes over loopback Zenoh.

One rig for the module: a host and three simulated cameras whose uplink is slow (each frame waits
``--sim-upload-delay-s`` in the camera's outbox), so a shot can be interrupted mid-upload. In order:
bad frames and ids are refused with a reason and nothing is written outside the shot folder; frames
of an earlier shot arriving late are stored with their own shot; a camera killed (-9) mid-upload
delivers its frame after a restart; a host killed (-9) mid-shot is restarted, the cameras
reconnect, re-sync and resend by themselves and the shot completes; a camera whose wall clock
jumps notices it and still captures on time; then, with the geometry worker, a texture worker and
the renderer added, each of them killed (-9) mid-shot and restarted: the shot still ends in its
video, with every camera's textures stored once. Disk: retention (``--keep``) and a full disk, on a
host object in-process (a small tmpfs when this machine lets us mount one).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from nodes.runtime.procs import free_port, freezeframe_cmd, wait_for
from pipeline.shotdir import StoreError, safe_relpath, shot_path
from protocol.errors import ProtocolError
from protocol.messages import ClockReport, Frame, FrameAck, Status, decode, encode, message_types
from tests.conftest import sim_rig

CAMERAS = 3
UPLOAD_DELAY_S = 1.5
FRAME_TIMEOUT_S = 10


def camera_cmd(endpoint: str, i: int, cam_data: Path, *extra: str) -> list[str]:
    return freezeframe_cmd("camera", "--connect", endpoint, "--source", "sim", "--sim-index", str(i),
                           "--sim-cameras", str(CAMERAS), "--sim-size", "480", "360", "--sim-profile", "lan",
                           "--resync-s", "30", "--sim-upload-delay-s", str(UPLOAD_DELAY_S),
                           "--data", str(cam_data), *extra)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    cam_data = {f"cam{i:02d}": tmp / f"camdata{i}" for i in range(CAMERAS)}
    with sim_rig(tmp, CAMERAS, lambda endpoint, i: camera_cmd(endpoint, i, cam_data[f"cam{i:02d}"]),
                 ("--frame-timeout-s", str(FRAME_TIMEOUT_S))) as rig:
        yield {**rig, "cam_data": cam_data}


def request(rig, settings_: dict | None = None):
    client = rig["client"]
    rid = client.request(settings_)
    shoot = client.wait_shot(rid, 10)
    assert shoot is not None, rig["procs"].log_tail("host")
    return shoot


def shoot_ready(rig, settings_: dict | None = None, timeout_s: float = 40):
    shoot = request(rig, settings_)
    ready = rig["client"].wait_ready(shoot.shot, timeout_s)
    assert ready is not None, rig["procs"].log_tail("host")
    return shoot, ready


def outbox(rig, cam: str, shot: str) -> Path:
    return rig["cam_data"][cam] / "outbox" / cam / f"{shot}.frame"


def log_from(rig, name: str, offset: int) -> str:
    return (rig["procs"].log_dir / f"{name}.log").read_text(errors="replace")[offset:]


def log_size(rig, name: str) -> int:
    p = rig["procs"].log_dir / f"{name}.log"
    return p.stat().st_size if p.exists() else 0


def jpeg_of(w: int, h: int, seed: int = 0) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def files_under(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


# --- clock watch (in-process, no network) -----------------------------------------------

class _StubNode:
    """What ``Camera.clock_watch_loop`` uses of a node."""

    def __init__(self, tmp: Path):
        import logging
        import threading
        from collections import Counter

        self.id, self.data_dir, self.stopping = "cam00", tmp, threading.Event()
        self.log, self.counters = logging.getLogger("test.camera"), Counter()

    def wait(self, timeout_s=None) -> bool:
        return self.stopping.wait(timeout_s)


@pytest.mark.unit
@pytest.mark.parametrize("step_ms", [-800.0, 2500.0])
def test_clock_watch_moves_the_estimate_by_a_step_at_once(tmp_path, step_ms):
    import threading

    from nodes.camera import Camera, CameraConfig
    from sim.clock import SkewedClock

    clock = SkewedClock(offset_ns=1_234_000_000, drift_ppm=0.0)
    cam = Camera(_StubNode(tmp_path), CameraConfig(), clock, source=None)
    now = time.time_ns()
    for k in range(30):  # exchanges of the past seconds, 1 ms each way, host = true time
        t_true = now - (30 - k) * 100_000_000
        cam.sync.add_exchange(clock.from_true_ns(t_true), t_true + 1_000_000, t_true + 1_050_000,
                              clock.from_true_ns(t_true + 2_050_000))

    def host_error_ms() -> float:
        e = cam.sync.estimate(clock.now_ns())
        return (e.to_host_ns(clock.now_ns()) - time.time_ns()) / 1e6

    assert abs(host_error_ms()) < 1.0
    watcher = threading.Thread(target=cam.clock_watch_loop, daemon=True)
    watcher.start()
    try:
        time.sleep(0.3)
        clock.step(int(step_ms * 1e6))
        assert abs(host_error_ms()) > abs(step_ms) / 2  # the wall clock jumped: the estimate is off
        assert cam.resync.wait(2.0)                     # noticed within a watch period, burst asked for
        assert abs(host_error_ms()) < 1.0               # and the estimate already follows the step
        assert cam.sync.steps() == 1 and cam.node.counters["clock_steps"] == 1
    finally:
        cam.node.stopping.set()
        watcher.join(2)


@pytest.mark.unit
def test_clock_watch_leaves_a_window_the_estimator_restarted_alone(tmp_path):
    import threading

    from nodes.camera import Camera, CameraConfig
    from sim.clock import SkewedClock

    clock = SkewedClock(offset_ns=0, drift_ppm=0.0)
    cam = Camera(_StubNode(tmp_path), CameraConfig(), clock, source=None)

    def exchange_now():
        t_true = time.time_ns()
        return cam.sync.add_exchange(clock.from_true_ns(t_true), t_true + 1_000_000, t_true + 1_050_000,
                                     clock.from_true_ns(t_true + 2_050_000))
    for _ in range(10):
        exchange_now()
    watcher = threading.Thread(target=cam.clock_watch_loop, daemon=True)
    watcher.start()
    try:
        time.sleep(0.3)
        clock.step(3_000_000_000)
        assert exchange_now()  # an exchange right after the step reveals it first: the window restarts
        assert cam.resync.wait(2.0)
        e = cam.sync.estimate(clock.now_ns())
        assert abs(e.to_host_ns(clock.now_ns()) - time.time_ns()) < 1_000_000  # not moved a second time
        assert cam.sync.steps() == 1
    finally:
        cam.node.stopping.set()
        watcher.join(2)


# --- pipeline workers -------------------------------------------------------------------

WORKERS = {
    "geometry": ["geometry", "--id", "geometry"],
    "texture": ["texture", "--id", "texture-1", "--segmenter", "geometry", "--geometry-wait-s", "120"],
    "renderer": ["renderer", "--id", "renderer", "--frames", "60"],
}


def start_pipeline(rig):
    procs = rig["procs"]
    statuses: list[tuple[float, Status]] = []
    rig["node"].subscribe(rig["node"].keys.status_all, lambda m, k: statuses.append((time.monotonic(), m)), Status)

    def start(role: str) -> None:
        procs.start(role, freezeframe_cmd(*WORKERS[role], "--connect", rig["endpoint"], "--data", str(rig["data"])))

    for role in WORKERS:
        start(role)
    ids = {"geometry": "geometry", "texture": "texture-1", "renderer": "renderer"}
    assert wait_for(lambda: all(ids[r] in rig["node"].alive(r) for r in WORKERS), 60), procs.log_tail("texture")
    time.sleep(1.0)
    return {"start": start, "statuses": statuses, "ids": ids}


def wait_status(pipeline, since: float, pred, timeout_s: float) -> Status | None:
    found = []
    wait_for(lambda: found.extend(m for t, m in list(pipeline["statuses"]) if t >= since and pred(m)) or found,
             timeout_s, 0.02)
    return found[0] if found else None


def kill_restart_and_finish(rig, pipeline, role: str, when) -> tuple[object, Path, dict]:
    """Take a shot, kill ``role`` -9 when ``when(status)`` is first seen, restart it, wait for the video."""
    procs, client = rig["procs"], rig["client"]
    t0 = time.monotonic()
    shoot = request(rig)
    hit = wait_status(pipeline, t0, lambda m: m.shot == shoot.shot and when(m), 90)
    assert hit is not None, procs.log_tail(role)
    shot_dir = shot_path(rig["data"], shoot.shot)
    before = {"geometry": (shot_dir / "geometry.json").exists(), "video": (shot_dir / "bullet_time.mp4").exists(),
              "textures": len(list((shot_dir / "textures").glob("*_fg.png")))
              if (shot_dir / "textures").is_dir() else 0}
    procs.kill(role)
    assert wait_for(lambda: pipeline["ids"][role] not in rig["node"].alive(role), 15)
    pipeline["start"](role)
    result = client.wait_result(shoot.shot, 150)
    assert result is not None and result.ok, (result, procs.log_tail(role), procs.log_tail("renderer"))
    assert (shot_dir / "bullet_time.mp4").stat().st_size > 1000
    info = json.loads((shot_dir / "shot.json").read_text())
    assert sorted(info["textures_done"]) == ["cam00", "cam01", "cam02"]
    for cam in ("cam00", "cam01", "cam02"):
        for name in (f"{cam}_fg.png", f"{cam}_bg.jpg", f"{cam}_mask.png"):
            assert (shot_dir / "textures" / name).exists()
    assert no_partial_files_left(shot_dir), partial_files(shot_dir)
    return shoot, shot_dir, before


@pytest.mark.process
def test_pipeline_workers_killed_mid_shot_finish_after_restart(rig):
    """Runs first, while no shot is pending: a worker that joins gets the shots still lacking its work."""
    pipeline = start_pipeline(rig)
    try:
        # texture worker, once the first camera's textures are in: the rest are reassigned when it rejoins
        _, _, before = kill_restart_and_finish(rig, pipeline, "texture",
                                               lambda m: m.node == "texture-1" and m.stage == "texture" and not m.error)
        assert before["textures"] < CAMERAS and not before["video"]
        assert "texture worker texture-1 left: reassigning its jobs" in log_from(rig, "host", 0)
        # geometry worker, as soon as the shot is announced ready (its geometry is under way)
        shoot, _, before = kill_restart_and_finish(rig, pipeline, "geometry",
                                                   lambda m: m.node == "host" and m.stage == "ready")
        assert not before["geometry"]
        assert f"geometry geometry joined: shot {shoot.shot} announced again" in log_from(rig, "host", 0)
        # renderer, mid-render
        shoot, _, before = kill_restart_and_finish(rig, pipeline, "renderer",
                                                   lambda m: m.node == "renderer" and m.stage == "render"
                                                   and 0 < m.done < m.total and m.message.startswith("frame"))
        assert before["geometry"] and not before["video"]
        assert f"renderer renderer joined: shot {shoot.shot} announced again" in log_from(rig, "host", 0)
        # the host, mid-texture: the resumed host hands out the texture jobs left and announces the
        # shot again; the video comes (the result message may pass while this tool reconnects:
        # read the shot folder)
        t0 = time.monotonic()
        shoot = request(rig)
        assert wait_status(pipeline, t0, lambda m: m.shot == shoot.shot and m.node == "texture-1"
                           and m.stage == "texture" and not m.error, 90) is not None
        shot_dir = shot_path(rig["data"], shoot.shot)
        rig["procs"].kill("host")
        assert not (shot_dir / "bullet_time.mp4").exists()
        offset = log_size(rig, "host")
        with rig["client"].cond:
            rig["client"].synced.clear()
        rig["procs"].start("host", rig["host_cmd"])

        def finished():
            info = json.loads((shot_dir / "shot.json").read_text())
            return ((shot_dir / "bullet_time.mp4").exists()
                    and sorted(info["textures_done"]) == ["cam00", "cam01", "cam02"])
        assert wait_for(finished, 120), (log_from(rig, "host", offset), rig["procs"].log_tail("renderer"))
        assert "announced again" in log_from(rig, "host", offset)
        assert no_partial_files_left(shot_dir), partial_files(shot_dir)
        assert wait_for(lambda: "host" in rig["node"].alive("host"), 15)
        assert rig["client"].wait_synced(CAMERAS, 20)
    finally:
        for role in WORKERS:  # the capture tests below run without the pipeline
            rig["procs"].stop(role)


# --- bad input --------------------------------------------------------------------------

@pytest.mark.unit
@pytest.mark.parametrize("cls", sorted(message_types().values(), key=lambda c: c.TYPE), ids=lambda c: c.TYPE)
def test_every_message_type_has_a_size_limit(cls):
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode(b"\x00" * (cls.MAX_BYTES + 1), cls)


@settings(max_examples=400, deadline=None)
@given(st.lists(st.sampled_from(list("ab./\\\x00%*$") + ["..", "/", "frames", "textures", "shot.json"]),
                max_size=12).map("".join))
@pytest.mark.unit
def test_fuzz_store_paths_stay_inside_the_shot_folder(relpath):
    root = Path("/data/shots/s1")
    try:
        rel = safe_relpath(relpath)
    except StoreError:
        return
    resolved = (root / rel).resolve()
    assert resolved.is_relative_to(root) and resolved != root


@pytest.mark.process
def test_bad_frames_and_ids_rejected_nothing_written_outside_the_shot(rig):
    node, keys = rig["node"], rig["node"].keys
    _, ready = shoot_ready(rig)
    shot = ready.shot
    shot_dir = Path(ready.shot_dir)
    before = files_under(rig["tmp"] / "data")
    acks: dict[str, FrameAck] = {}
    node.subscribe(f"{keys.root}/shot/*/ack/*", lambda m, k: acks.__setitem__(m.cam, m), FrameAck)
    time.sleep(0.3)

    def put_frame(cam: str, jpeg: bytes, size_wh, shot_id: str = shot, key: str | None = None):
        body = encode(Frame(shot_id, cam, jpeg or b"x", list(size_wh) if min(size_wh) > 0 else [1, 1],
                            0.0, 1, 1, 0, 0, 0))
        if not jpeg or min(size_wh) <= 0:  # encode() validates nothing, so patch the fields by hand
            from protocol.codec import pack, unpack
            raw = unpack(body, 2**30)
            raw["jpeg"] = jpeg
            raw["image_size_wh"] = list(size_wh)
            body = pack(raw)
        node.session.put(key or keys.frame(shot_id if "/" not in shot_id else shot, cam if "/" not in cam else "x"),
                         body, congestion_control=zenoh.CongestionControl.BLOCK)  # none dropped before the host

    good = jpeg_of(320, 240)
    put_frame("cam10", b"", (320, 240))                                       # zero bytes
    put_frame("cam11", good, (0, 0))                                          # zero-sized image
    put_frame("cam12", b"\xff\xd8\xff\xe0 not really a jpeg" * 10, (320, 240))  # corrupt
    put_frame("cam13", good[: len(good) // 2], (320, 240))                    # truncated
    put_frame("cam14", jpeg_of(8200, 16), (8200, 16))                         # over the side limit
    put_frame("cam15", jpeg_of(8200, 16), (320, 240))                         # lies about its size
    put_frame("cam16", jpeg_of(8, 8), (8, 8))                                 # too small
    node.session.put(keys.frame(shot, "cam17"), b"\x00" * (Frame.MAX_BYTES + 1),   # oversized message
                     congestion_control=zenoh.CongestionControl.BLOCK)
    # ids with a path separator or '..', in the key and in the message
    for shot_id, cam, key in [("..", "cam18", f"{keys.root}/shot/../frame/cam18"),
                              (shot, "..", f"{keys.root}/shot/{shot}/frame/.."),
                              (shot, "../../../escape", f"{keys.root}/shot/{shot}/frame/escape"),
                              ("../../escape", "cam19", f"{keys.root}/shot/escape/frame/cam19"),
                              (shot, "a%2Fb", f"{keys.root}/shot/{shot}/frame/a%2Fb")]:
        try:
            put_frame(cam, good, (320, 240), shot_id=shot_id, key=key)
        except zenoh.ZError:
            pass  # Zenoh itself refused the key
    # store queries outside the shot folder
    for rel in ["../../../etc/passwd", "frames/../../shot.json", "..", "frames/..", "shot.json/../x", "a%2F..%2Fb"]:
        try:
            assert list(r for r in node.session.get(f"{keys.root}/store/{shot}/{rel}", timeout=1.0)
                        if r.ok is not None) == []
        except zenoh.ZError:
            pass
    assert wait_for(lambda: {"cam12", "cam13", "cam15", "cam16"} <= set(acks), 30), \
        (acks, rig["procs"].log_tail("host"))
    reasons = {cam: a.reason for cam, a in acks.items() if not a.stored}
    assert "does not decode" in reasons["cam12"] and "does not decode" in reasons["cam13"]
    assert "but the frame says" in reasons["cam15"]
    assert "outside 16..8192" in reasons["cam16"]
    assert not any(a.stored for a in acks.values() if a.cam.startswith("cam1"))
    expected_log = ["frame.jpeg is empty", "image_size_wh [0, 0]", "image_size_wh [8200, 16]", "exceeds the limit",
                    "invalid frame.cam '../../../escape'", "invalid frame.shot '../../escape'"]
    assert wait_for(lambda: all(x in log_from(rig, "host", 0) for x in expected_log), 20), \
        [x for x in expected_log if x not in log_from(rig, "host", 0)]
    after = files_under(rig["tmp"] / "data")
    new = after - before
    assert all(p.is_relative_to(shot_dir) for p in new), new
    assert {p.name for p in new} <= {"shot.json"}, new  # only the shot's record of the refusals
    info = json.loads((shot_dir / "shot.json").read_text())
    assert {"cam12", "cam13", "cam15", "cam16"} <= set(info["rejected"])
    assert not list(rig["tmp"].glob("escape*")) and not (rig["tmp"] / "data" / "escape").exists()
    assert rig["procs"].alive("host")
    _, ready2 = shoot_ready(rig)
    assert ready2.missing == []


# --- faults -----------------------------------------------------------------------------

@pytest.mark.process
def test_late_frames_are_stored_with_their_own_shot(rig):
    # Shot A with a deadline shorter than the cameras' uplink: all its frames arrive after it was
    # announced ready, while shot B is being taken.
    a = request(rig, {"frame_timeout_s": 0.3})
    ready_a = rig["client"].wait_ready(a.shot, 10)
    assert ready_a is not None and sorted(ready_a.missing) == ["cam00", "cam01", "cam02"]
    b, ready_b = shoot_ready(rig)
    assert ready_b.missing == []
    dir_a, dir_b = Path(ready_a.shot_dir), Path(ready_b.shot_dir)
    assert wait_for(lambda: len(list((dir_a / "frames").glob("*.jpg"))) == CAMERAS, 15)
    for cam in ("cam00", "cam01", "cam02"):
        ev_a = json.loads((dir_a / "frames" / f"{cam}.json").read_text())
        ev_b = json.loads((dir_b / "frames" / f"{cam}.json").read_text())
        assert ev_a["capture_at_ns"] == a.capture_at_ns and ev_a["shot"] == a.shot
        assert ev_b["capture_at_ns"] == b.capture_at_ns and ev_b["shot"] == b.shot
    info_a = json.loads((dir_a / "shot.json").read_text())
    info_b = json.loads((dir_b / "shot.json").read_text())
    assert sorted(info_a["late"]) == ["cam00", "cam01", "cam02"] and info_a["missing"] == []
    assert info_b["late"] == [] and sorted(info_b["delivered"]) == ["cam00", "cam01", "cam02"]


@pytest.mark.process
def test_camera_killed_mid_upload_delivers_after_restart(rig):
    procs = rig["procs"]
    shoot = request(rig)
    spooled = outbox(rig, "cam02", shoot.shot)
    assert wait_for(spooled.exists, 10), procs.log_tail("cam02")
    procs.kill("cam02")  # SIGKILL while the frame waits for its upload
    assert spooled.exists()
    shot_dir = shot_path(rig["data"], shoot.shot)
    assert not (shot_dir / "frames" / "cam02.jpg").exists()
    procs.start("cam02", camera_cmd(rig["endpoint"], 2, rig["cam_data"]["cam02"]))
    ready = rig["client"].wait_ready(shoot.shot, FRAME_TIMEOUT_S + 10)
    assert ready is not None
    # stored once, from the restarted camera's outbox; the outbox is emptied by the ack
    assert wait_for(lambda: (shot_dir / "frames" / "cam02.jpg").exists(), 15), procs.log_tail("host")
    assert wait_for(lambda: not spooled.exists(), 10)
    ev = json.loads((shot_dir / "frames" / "cam02.json").read_text())
    assert ev["capture_at_ns"] == shoot.capture_at_ns
    assert "outbox: 1 frame(s) of an earlier run" in log_from(rig, "cam02", 0)
    rig["tested"] = {"camera_kill_in_time": "cam02" in ready.delivered}
    assert wait_for(lambda: "cam02" in rig["node"].alive("camera"), 15)
    _, ready2 = shoot_ready(rig)
    assert ready2.missing == []


@pytest.mark.process
def test_host_killed_mid_shot_resumes_and_cameras_resync(rig):
    procs, node = rig["procs"], rig["node"]
    shoot = request(rig)
    shot_dir = shot_path(rig["data"], shoot.shot)
    assert wait_for(lambda: all(outbox(rig, c, shoot.shot).exists() for c in ("cam00", "cam01", "cam02")), 10)
    procs.kill("host")  # SIGKILL: frames are captured and waiting in the cameras' outboxes
    info = json.loads((shot_dir / "shot.json").read_text())
    assert info["status"] == "capturing" and info["delivered"] == []
    offset = log_size(rig, "host")
    cam_offsets = {c: log_size(rig, c) for c in ("cam00", "cam01", "cam02")}
    time.sleep(1.0)
    with rig["client"].cond:
        rig["client"].synced.clear()  # from here on, only reports sent to the new host count
    procs.start("host", rig["host_cmd"])

    def done():
        i = json.loads((shot_dir / "shot.json").read_text())
        return i["status"] == "ready" and sorted(i["delivered"]) == ["cam00", "cam01", "cam02"]
    assert wait_for(done, 30), log_from(rig, "host", offset)
    info = json.loads((shot_dir / "shot.json").read_text())
    assert info["missing"] == [] and info["late"] == []
    assert "resumed" in log_from(rig, "host", offset)
    for cam, off in cam_offsets.items():
        assert "is back: re-synchronising and resending" in log_from(rig, cam, off), log_from(rig, cam, off)
        assert not outbox(rig, cam, shoot.shot).exists()
    # the cameras re-synchronised by themselves (their periodic resync is 30 s away): a new shot
    # right now has all of them
    assert wait_for(lambda: "host" in node.alive("host"), 15)
    assert rig["client"].wait_synced(CAMERAS, 10)
    _, ready = shoot_ready(rig)
    assert sorted(ready.delivered) == ["cam00", "cam01", "cam02"] and ready.missing == []


@pytest.mark.process
def test_clock_step_is_noticed_and_resynced(rig):
    procs = rig["procs"]
    procs.stop("cam00")
    offset = log_size(rig, "cam00")
    procs.start("cam00", camera_cmd(rig["endpoint"], 0, rig["cam_data"]["cam00"], "--sim-step-at-s", "6",
                                    "--sim-step-ms", "1500"))
    assert wait_for(lambda: "clock re-synchronised" in log_from(rig, "cam00", offset), 40), \
        log_from(rig, "cam00", offset)
    log = log_from(rig, "cam00", offset)
    assert "wall clock stepped by +1500" in log
    time.sleep(0.5)
    shoot, ready = shoot_ready(rig)
    assert ready.missing == []
    shot_dir = Path(ready.shot_dir)
    ev = json.loads((shot_dir / "frames" / "cam00.json").read_text())
    # the simulator's truth: the camera exposed on time although its clock jumped by 1.5 s
    assert abs(ev["extra"]["sim"]["true_exposure_ns"] - shoot.capture_at_ns) < 5_000_000
    info = json.loads((shot_dir / "shot.json").read_text())
    assert info["sync"]["cam00"]["steps"] >= 1


# --- disk -------------------------------------------------------------------------------

def host_args(data: Path, **kw):
    from nodes.host import HostConfig

    base = dict(rig="disk", mode="router", listen=(f"tcp/127.0.0.1:{free_port()}",), node_id="host", data=str(data),
                allowance_ms=20.0, frame_timeout_s=2.0, min_free_mb=0.0)
    return HostConfig(**{**base, **kw})


class InProcessHost:
    """A Host object on its own router session, with one fake synchronised camera."""

    def __init__(self, args):
        from nodes.host import Host
        from nodes.runtime import Node

        self.node = Node(args, "host", "host").__enter__()
        self.host = Host(self.node, args)
        self.host.on_alive("ff/disk/alive/camera/cam00", True)
        self.host.sync["cam00"] = ClockReport("cam00", 0, 1000, 1000, 1000, 2000, 0.0, 10)
        self.statuses: list[Status] = []
        self.node.subscribe(self.node.keys.status_all, lambda m, k: self.statuses.append(m), Status)

    def shoot_and_store(self, jpeg: bytes):
        s = self.host.shoot(request_id="r1")
        if s is None:
            return None, None
        reason, _ = self.host._store_frame(Frame(s.shot, "cam00", jpeg, [320, 240], 0.0, s.capture_at_ns,
                                                 s.capture_at_ns, 0, 0, 0))
        return s, reason

    def close(self):
        self.host.close()
        self.node.__exit__(None, None, None)


@pytest.mark.zenoh
def test_textures_stored_while_the_host_did_not_listen_count_as_done(tmp_path):
    """A worker finished a camera while the host was restarting, so its texture message was lost.
    When a worker joins, the host finds the complete files and records the camera as done instead
    of waiting for it forever (the rig test saw this race once)."""
    from pipeline.shotdir import ShotDir
    from viewsynth.camera import write_atomic

    h = InProcessHost(host_args(tmp_path / "data"))
    try:
        s, reason = h.shoot_and_store(jpeg_of(320, 240))
        assert reason == "" and wait_for(lambda: s.ready, 5)
        assert "cam00" not in s.textures_done  # no worker yet: the job waits
        paths = ShotDir(s.dir).texture_paths("cam00")
        for k in ("mask", "bg"):
            write_atomic(paths[k], b"stand-in")
        h.host.on_alive("ff/disk/alive/texture/w1", True)  # fg missing: not complete, so handed out
        assert "cam00" not in s.textures_done and s.jobs.get("cam00") == "w1"
        write_atomic(paths["fg"], b"stand-in")  # the worker's last file; its message is lost
        h.host.on_alive("ff/disk/alive/texture/w2", True)
        assert "cam00" in s.textures_done and "cam00" not in s.jobs
        # shot.json follows the state within the recorder's coalescing delay
        assert wait_for(lambda: json.loads((s.dir / "shot.json").read_text())["textures_done"] == ["cam00"], 5)
    finally:
        h.close()


@pytest.mark.zenoh
def test_keep_n_retention_removes_the_oldest_shots(tmp_path):
    h = InProcessHost(host_args(tmp_path / "data", keep=3))
    try:
        made = []
        for _ in range(5):
            s, reason = h.shoot_and_store(jpeg_of(320, 240))
            assert reason == ""
            assert wait_for(lambda: s.ready, 5)
            made.append(s.shot)
        left = sorted(p.name for p in (tmp_path / "data" / "shots").iterdir())
        assert left == made[-3:]
    finally:
        h.close()


@pytest.mark.unit
def test_prune_keeps_the_newest_and_never_the_protected(tmp_path):
    from pipeline.shotdir import prune_shots

    names = [f"20261213-0600{i:02d}-{i:03d}" for i in range(6)]
    for n in names:
        (tmp_path / "shots" / n).mkdir(parents=True)
    assert prune_shots(tmp_path, 10) == []                       # fewer shots than kept: none removed
    assert prune_shots(tmp_path, 3, protect={names[0]}) == names[1:3]
    assert sorted(p.name for p in (tmp_path / "shots").iterdir()) == [names[0]] + names[3:]
    assert prune_shots(tmp_path, 0, protect={names[5]}) == [names[0], names[3], names[4]]


@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    out = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=72m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {out.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def fill(mnt: Path, leave_bytes: int) -> Path:
    filler = mnt / "filler"
    free = os.statvfs(mnt).f_bavail * os.statvfs(mnt).f_frsize
    with open(filler, "wb") as f:
        f.truncate(0)
        chunk = b"\0" * 2**20
        left = free - leave_bytes
        while left > 0:
            try:
                left -= f.write(chunk[: min(len(chunk), left)])
            except OSError:
                break
    return filler


def partial_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.endswith(".tmp")]


def no_partial_files(root: Path) -> bool:
    return not partial_files(root)


def no_partial_files_left(root: Path, settle_s: float = 10.0) -> bool:
    """No temporary file stays behind: one being written right now (report.json just after the
    video, shot.json on every message) is renamed within milliseconds, a left-over one never."""
    return wait_for(lambda: not partial_files(root), settle_s)


@pytest.mark.zenoh
def test_full_disk_refuses_frames_and_shots_and_leaves_no_partial_file(small_disk):
    data = small_disk / "data"
    h = InProcessHost(host_args(data, min_free_mb=1.0))
    try:
        jpeg = jpeg_of(320, 240)
        s, reason = h.shoot_and_store(jpeg)
        assert reason == ""  # room: a shot and its frame
        s2 = h.host.shoot(request_id="r2")
        assert s2 is not None
        filler = fill(small_disk, 200_000)
        frame = Frame(s2.shot, "cam00", jpeg_of(320, 240, 1), [320, 240], 0.0, 1, 1, 0, 0, 0)
        # 1. the reserve check refuses the frame before writing anything
        reason, retry = h.host._store_frame(frame)
        assert "disk nearly full" in reason and retry  # the camera keeps it and sends it again
        # 2. without the reserve the write itself fails (ENOSPC) and cleans up after itself
        h.host.config = dataclasses.replace(h.host.config, min_free_mb=-1000.0)
        big = Frame(s2.shot, "cam00", jpeg_of(1200, 900, 2), [1200, 900], 0.0, 1, 1, 0, 0, 0)
        assert len(big.jpeg) > 300_000
        reason, retry = h.host._store_frame(big)
        assert "not stored" in reason and "No space left" in reason and retry
        assert not (s2.dir / "frames" / "cam00.jpg").exists() and no_partial_files(data)
        h.host.config = dataclasses.replace(h.host.config, min_free_mb=1.0)
        # 3. a new shot is refused with a clear error, published for the asker
        assert h.host.shoot(request_id="r3") is None
        assert wait_for(lambda: any(m.shot == "refused-r3" for m in h.statuses), 5)
        refusal = next(m for m in h.statuses if m.shot == "refused-r3")
        assert refusal.error and "disk nearly full" in refusal.message
        # 4. space freed: the camera's resend is stored
        filler.unlink()
        assert h.host._store_frame(frame) == ("", False)
        assert (s2.dir / "frames" / "cam00.jpg").read_bytes() == frame.jpeg and no_partial_files(data)
    finally:
        h.close()
