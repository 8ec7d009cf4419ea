"""Clips end to end in processes: a host and 3 simulated cameras (320x240, cylinder) asked for a
0.3 s clip each way by the shot's settings; every clip stored, its trigger frame in frames/, and
the deadline grown by the after-window."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.runtime.procs import freezeframe_cmd
from nodes.shoot import capture_settings
from pipeline.clips import read_clips
from pipeline.shotdir import ShotDir
from protocol.constants import NS_PER_S
from tests.conftest import sim_rig

pytestmark = pytest.mark.process

CAMERAS = 3


def camera(endpoint: str, i: int) -> list[str]:
    return freezeframe_cmd("camera", "--connect", endpoint, "--source", "sim", "--sim-index", str(i),
                           "--sim-cameras", str(CAMERAS), "--sim-size", "320", "240", "--sim-profile", "lan",
                           "--sim-subject", "cylinder", "--resync-s", "3")


def test_a_clip_shot_stores_every_camera_clip_and_trigger_frame(tmp_path):
    with sim_rig(tmp_path, CAMERAS, camera, ("--frame-timeout-s", "20")) as rig:
        client = rig["client"]
        shoot = client.wait_shot(client.request(capture_settings("clip", 0.3, 0.3)), 10)
        assert shoot is not None, rig["procs"].log_tail("host")
        assert shoot.deadline_ns - shoot.capture_at_ns >= 20 * NS_PER_S + int(0.3 * NS_PER_S)
        ready = client.wait_ready(shoot.shot, 60)
        assert ready is not None and not ready.missing, rig["procs"].log_tail("host")
    shot = ShotDir(ready.shot_dir)
    clips = read_clips(shot)
    assert sorted(clips) == sorted(ready.delivered) and len(clips) == CAMERAS
    for cam, rec in clips.items():
        t = np.array([f["frame_host_ns"] for f in rec["frames"]])
        assert 16 <= len(t) <= 20 and np.all(np.diff(t) > 0) and not rec["dropped"], rec["dropped"]
        ev = shot.read_frame_evidence(cam)
        assert ev["capture_mode"] == "clip" and shot.frame_jpg(cam).read_bytes() == \
            shot.clip_frame(cam, ev["extra"]["clip"]["n"]).read_bytes()
        assert abs(ev["residual_ns"]) <= t[1] - t[0]
