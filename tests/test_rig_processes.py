"""Tier 3: a host and three simulated cameras as separate processes over loopback Zenoh.

One rig is shared by the module's tests (started once): a shot lands on disk, malformed payloads
on every key the host listens to are counted and the host serves the next shot, and a camera
killed before a shot is named missing while the others complete.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from nodes.runtime.procs import free_port, freezeframe_cmd, wait_for
from protocol.codec import pack
from protocol.messages import Frame, FrameAck, encode
from tests.conftest import sim_rig

pytestmark = pytest.mark.process

CAMERAS = 3


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    def camera(endpoint: str, i: int) -> list[str]:
        return freezeframe_cmd("camera", "--connect", endpoint, "--source", "sim", "--sim-index", str(i),
                               "--sim-cameras", str(CAMERAS), "--sim-profile", "lan", "--resync-s", "2")

    with sim_rig(tmp_path_factory.mktemp("rig"), CAMERAS, camera, ("--frame-timeout-s", "3", "--sim-truth")) as rig:
        yield rig


def shoot(rig, timeout_s: float = 20.0):
    client = rig["client"]
    rid = client.request()
    shoot = client.wait_shot(rid, 10)
    assert shoot is not None, rig["procs"].log_tail("host")
    ready = client.wait_ready(shoot.shot, timeout_s)
    assert ready is not None, rig["procs"].log_tail("host")
    return shoot, ready


def test_shot_stores_every_frame_with_evidence(rig):
    shoot_msg, ready = shoot(rig)
    assert sorted(ready.delivered) == ["cam00", "cam01", "cam02"] and ready.missing == []
    shot_dir = Path(ready.shot_dir)
    info = json.loads((shot_dir / "shot.json").read_text())
    assert info["status"] == "ready" and info["missing"] == []
    for cam in ready.delivered:
        assert (shot_dir / "frames" / f"{cam}.jpg").stat().st_size > 10_000
        ev = json.loads((shot_dir / "frames" / f"{cam}.json").read_text())
        assert ev["capture_at_ns"] == shoot_msg.capture_at_ns
        # the camera's own estimate of when it exposed, on the host clock, is within 5 ms of the instant
        assert abs(ev["frame_host_ns"] - shoot_msg.capture_at_ns) < 5_000_000
        # and the simulator's truth agrees that the exposures were close to the instant
        assert abs(ev["extra"]["sim"]["true_exposure_ns"] - shoot_msg.capture_at_ns) < 5_000_000
    assert not list(shot_dir.rglob("*.tmp"))


def test_shoot_command_exits_zero_and_prints_folder(rig):
    out = subprocess.run(freezeframe_cmd("shoot", "--connect", rig["endpoint"], "--data", str(rig["data"])),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout + out.stderr
    folder = next(line.split(" ", 1)[1] for line in out.stdout.splitlines() if line.startswith("folder "))
    assert len(list(Path(folder, "frames").glob("*.jpg"))) == CAMERAS


def test_malformed_payloads_counted_and_host_still_serves(rig):
    node = rig["node"]
    keys = node.keys
    acks = []
    node.subscribe(keys.ack_all_for("cam09"), lambda m, k: acks.append(m), FrameAck)
    rng = np.random.default_rng(1)
    garbage = [rng.bytes(n) for n in (0, 1, 7, 300)] + [
        pack({"v": 2, "type": "frame"}),                       # another schema version
        pack({"v": 1, "type": "nonsense"}),
        pack([1, 2, 3]),
        pack({"v": 1, "type": "shoot_request", "requester": "../evil", "request_id": "x"}),
    ]
    listened = [keys.shoot_request, keys.frame("s-unknown", "cam00"), keys.texture("s-unknown", "cam00"),
                keys.sync("cam00"), keys.preview("cam00"), keys.status("s-unknown"), f"{keys.root}/shot/x/frame/a%2Fb"]
    for key in listened:
        for payload in garbage:
            node.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
    for payload in garbage:  # the clock queryable
        list(node.session.get(keys.clock, payload=payload, timeout=0.5))
    # A well-formed frame whose JPEG is corrupt, for a shot that exists: refused with a reason.
    _, ready = shoot(rig)
    bad = Frame(ready.shot, "cam09", b"\xff\xd8 not a jpeg", [800, 600], 0.0, 1, 1, 0, 0, 0)
    node.session.put(keys.frame(ready.shot, "cam09"), encode(bad), congestion_control=zenoh.CongestionControl.BLOCK)
    assert wait_for(lambda: any(not a.stored for a in acks), 5)
    refusal = next(a for a in acks if not a.stored)
    assert "does not decode" in refusal.reason
    assert not refusal.retry  # a malformed frame would be refused again: the camera drops it
    log = (Path(rig["procs"].log_dir) / "host.log").read_text()
    assert log.count("bad message") + log.count("bad frame") + log.count("bad clock query") >= len(listened) * 4
    assert rig["procs"].alive("host")
    assert not (Path(ready.shot_dir) / "frames" / "cam09.jpg").exists()
    _, ready2 = shoot(rig)
    assert ready2.missing == []


def test_camera_killed_before_shot_is_named_missing(rig):
    procs = rig["procs"]
    procs.kill("cam02")
    assert wait_for(lambda: "cam02" not in rig["node"].alive("camera"), 10)
    # the host's own liveliness subscriber may hear of it a moment after the router: wait for its log line
    host_log = Path(procs.log_dir) / "host.log"
    assert wait_for(lambda: "camera cam02 left" in host_log.read_text(), 10), procs.log_tail("host")
    t0 = time.monotonic()
    _, ready = shoot(rig)
    assert ready.missing == ["cam02"]
    assert sorted(ready.delivered) == ["cam00", "cam01"]
    assert time.monotonic() - t0 < 10  # did not wait for a camera known to be offline
    info = json.loads((Path(ready.shot_dir) / "shot.json").read_text())
    assert info["offline_at_trigger"] == ["cam02"]
    out = subprocess.run(freezeframe_cmd("shoot", "--connect", rig["endpoint"]), capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 3 and "missing 1: cam02" in out.stdout


def test_sim_truth_written_for_simulated_frames(rig):
    _, ready = shoot(rig)
    truth = Path(ready.shot_dir) / "truth"
    assert wait_for(lambda: (truth / "scene.json").exists(), 30)
    cams = json.loads((truth / "cameras.json").read_text())["cameras"]
    assert set(cams) == set(ready.delivered)


def test_unknown_source_and_unreachable_router_fail_with_one_line(tmp_path):
    out = subprocess.run(freezeframe_cmd("camera", "--source", "webcam7", "--connect", "tcp/127.0.0.1:1"),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode != 0
    assert "unknown camera source 'webcam7'" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run(freezeframe_cmd("shoot", "--connect", f"tcp/127.0.0.1:{free_port()}"),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "cannot reach the rig's router" in out.stderr and "Traceback" not in out.stderr
