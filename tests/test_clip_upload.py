"""Clips over real Zenoh, in-process: a simulated camera's clip reaches the host in chunks and is
acked; the host keeps clips/<cam>/<n>.jpg, clips/<cam>.json and frames/<cam>.jpg (nearest the
trigger). Bad clips (frames out of order, outside the window, for another shot) are repaired or
refused with a reason while the rest of the shot is kept."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from nodes.camera import Camera, CameraConfig, encode_jpeg
from nodes.host import Host, HostConfig
from nodes.host.clips import ClipStore
from nodes.runtime import Node
from nodes.runtime.procs import free_port, wait_for
from nodes.shoot import capture_settings
from nodes.sources import SimSource
from pipeline.clips import read_clips
from protocol.clock import SystemClock
from protocol.constants import NS_PER_MS, NS_PER_S
from protocol.messages import ClipAck, ClipChunk, ClockReport, Shoot
from tests.conftest import node_args

pytestmark = pytest.mark.zenoh

RIG = "clips"
WINDOW_S = 0.3


@contextlib.contextmanager
def host_and_camera(tmp_path):
    """A Host on a router session with its clip store; a simulated camera (cam00, 320x240, cylinder)
    on a client session, both on the system clock (host time == camera time)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = HostConfig(rig=RIG, mode="router", listen=(endpoint,), node_id="host", data=str(tmp_path / "data"),
                     allowance_ms=50.0, frame_timeout_s=10.0, min_free_mb=0.0)
    clock = SystemClock()
    with Node(cfg, "host", "host") as hnode:
        host = Host(hnode, cfg)
        hnode.subscribe(hnode.keys.clip_all, ClipStore(host).on_clip, raw=True)
        with Node(node_args(endpoint, tmp_path / "cam", "cam00", rig=RIG), "camera", "cam00") as cnode:
            source = SimSource(clock, 0, 3, 0, (320, 240), supersample=1)
            cam = Camera(cnode, CameraConfig(rig=RIG), clock, source)
            cnode.subscribe(cnode.keys.clip_ack_all_for("cam00"), cam.clips.on_ack, ClipAck)
            now = clock.now_ns()
            cam.sync.add_exchange(now, now + 500, now + 500, now + 1000)
            for c in ("cam00", "cam01"):
                host.on_alive(f"ff/{RIG}/alive/camera/{c}", True)
                host.sync[c] = ClockReport(c, 0, 1000, 1000, 1000, 2000, 0.0, 10)
            try:
                yield host, cam, cnode
            finally:
                host.close()


def shoot_clip(host: Host):
    s = host.shoot(request_id="r1", settings=capture_settings("clip", WINDOW_S, WINDOW_S))
    return s, Shoot(s.shot, s.capture_at_ns, s.deadline_ns, list(s.expected), s.settings or {})


def fake_chunk(shot: str, capture_at_ns: int, times: list[int], cam: str = "cam01") -> ClipChunk:
    img = np.full((240, 320, 3), 90, np.uint8)
    jpeg = encode_jpeg(img, 80, 800)[0]
    return ClipChunk(shot=shot, cam=cam, capture_at_ns=capture_at_ns,
                     window_start_ns=capture_at_ns - int(WINDOW_S * NS_PER_S),
                     window_end_ns=capture_at_ns + int(WINDOW_S * NS_PER_S), chunk=0, n_chunks=1,
                     n_frames=len(times), first_index=0, jpegs=[jpeg] * len(times), frame_host_ns=times,
                     uncertainty_ns=[200_000] * len(times), image_size_wh=[320, 240],
                     clip_extra={"frame_period_ns": 33_333_333})


def test_a_camera_clip_is_stored_acked_and_gives_the_trigger_frame(tmp_path):
    with host_and_camera(tmp_path) as (host, cam, _):
        s, msg = shoot_clip(host)
        assert s.deadline_ns - s.capture_at_ns == 10 * NS_PER_S + int(WINDOW_S * NS_PER_S)  # + the after-window
        cam.capture_for(msg, cam.clock.now_ns())
        assert wait_for(lambda: "cam00" in s.delivered, 20), s.rejected
        assert wait_for(lambda: not cam.clips.pending, 5), "the camera kept its clip: no complete ack"
        rec = read_clips(s.folder)["cam00"]
        times = np.array([f["frame_host_ns"] for f in rec["frames"]])
        # 0.6 s at ~30 fps (the camera's own rate): 18 or 19 frames, in order, inside the window
        assert 17 <= len(times) <= 19 and np.all(np.diff(times) > 0) and not rec["dropped"]
        assert times[0] >= rec["window_start_ns"] and times[-1] <= rec["window_end_ns"]
        assert all(f["uncertainty_ns"] >= 0 for f in rec["frames"])
        assert all(s.folder.clip_frame("cam00", n).is_file() for n in range(len(times)))
        ev = s.folder.read_frame_evidence("cam00")
        n0 = ev["extra"]["clip"]["n"]
        assert ev["capture_mode"] == "clip" and abs(ev["residual_ns"]) <= 17 * NS_PER_MS
        assert s.folder.frame_jpg("cam00").read_bytes() == s.folder.clip_frame("cam00", n0).read_bytes()
        # each frame rendered at its own true exposure
        true = [f["extra"]["sim"]["true_exposure_ns"] for f in rec["frames"]]
        assert np.allclose(np.diff(true), cam.source.frame_period_ns, atol=2)


def test_bad_clips_are_repaired_or_refused_and_the_rest_kept(tmp_path):
    with host_and_camera(tmp_path) as (host, cam, cnode):
        s, msg = shoot_clip(host)
        acks: list[ClipAck] = []
        cnode.subscribe(cnode.keys.clip_ack(s.shot, "cam01"), lambda m, k: acks.append(m), ClipAck)
        wait_for(lambda: False, 0.3)  # the subscription reaches the router
        # Another shot's clip (its instant is not this shot's): refused, with the reason in shot.json.
        cnode.publish(cnode.keys.clip(s.shot, "cam01"), fake_chunk(s.shot, s.capture_at_ns - 5 * NS_PER_S,
                                                                   [s.capture_at_ns - 5 * NS_PER_S]))
        assert wait_for(lambda: acks and not acks[-1].stored, 5)
        assert "another shot" in acks[-1].reason and "another shot" in s.rejected["cam01"]
        # Frames out of order, one far outside the window, a gap: sorted, dropped, named; stored.
        p, t0 = 33_333_333, s.capture_at_ns
        times = [t0 - 2 * p, t0, t0 - p, t0 + p, t0 + 5 * p, t0 + 3 * NS_PER_S]
        cnode.publish(cnode.keys.clip(s.shot, "cam01"), fake_chunk(s.shot, t0, times))
        assert wait_for(lambda: "cam01" in s.delivered, 5), s.rejected
        assert acks[-1].stored and acks[-1].complete
        rec = read_clips(s.folder)["cam01"]
        assert [f["frame_host_ns"] for f in rec["frames"]] == sorted(times[:5])
        assert len(rec["dropped"]) == 1 and "outside the window" in rec["dropped"][0]["reason"]
        assert any("out of order" in r for r in rec["repairs"]) and rec["gaps"][0]["missing_frames"] == 3
        assert s.folder.read_frame_evidence("cam01")["frame_host_ns"] == t0
        # The good camera's clip is kept too.
        cam.capture_for(msg, cam.clock.now_ns())
        assert wait_for(lambda: "cam00" in s.delivered and s.ready, 20)
        assert sorted(read_clips(s.folder)) == ["cam00", "cam01"]
