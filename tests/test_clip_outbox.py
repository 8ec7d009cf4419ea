"""A clip survives a camera restart (issue 17), on real processes over loopback Zenoh: a host and
one simulated camera whose uplink is slow (``--sim-upload-delay-s``: the clip waits in the
camera's outbox after it is cut). The camera is killed (-9) after recording and before any
upload, restarted, and delivers the clip from its outbox: stored whole, the outbox emptied by the
host's ack. A chunk of that clip sent again afterwards is acked complete and not stored again."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from nodes.runtime.procs import freezeframe_cmd, wait_for
from nodes.shoot import capture_settings
from pipeline.clips import read_clips
from pipeline.shotdir import ShotDir
from protocol.messages import ClipAck, ClipChunk, decode
from tests.conftest import sim_rig

pytestmark = pytest.mark.process

WINDOW_S = 0.3
UPLOAD_DELAY_S = 4.0


def camera_cmd(endpoint: str, cam_data: Path) -> list[str]:
    return freezeframe_cmd("camera", "--connect", endpoint, "--source", "sim", "--sim-index", "0",
                           "--sim-cameras", "3", "--sim-size", "320", "240", "--sim-profile", "lan",
                           "--sim-subject", "cylinder", "--resync-s", "3", "--sim-upload-delay-s", str(UPLOAD_DELAY_S),
                           "--data", str(cam_data))


def test_a_clip_cut_before_a_camera_restart_is_delivered_from_its_outbox(tmp_path):
    cam_data = tmp_path / "camdata"
    with sim_rig(tmp_path, 1, lambda endpoint, i: camera_cmd(endpoint, cam_data), ("--frame-timeout-s", "40")) as rig:
        procs, client = rig["procs"], rig["client"]
        # The tool node may hear the camera's first clock report before the host does: ask again.
        for _ in range(10):
            shoot = client.wait_shot(client.request(capture_settings("clip", WINDOW_S, WINDOW_S)), 10)
            if shoot is not None:
                break
            time.sleep(0.5)
        assert shoot is not None, procs.log_tail("host")
        outbox = cam_data / "outbox" / "cam00"
        assert wait_for(lambda: list(outbox.glob(f"{shoot.shot}.*.clip")), 30), procs.log_tail("cam00")
        procs.kill("cam00")  # SIGKILL: the clip is cut and waits for its first upload
        spooled = {p.name: p.read_bytes() for p in outbox.glob(f"{shoot.shot}.*.clip")}
        chunks = [decode(b, ClipChunk) for b in spooled.values()]
        assert sorted(c.chunk for c in chunks) == list(range(chunks[0].n_chunks))
        shot = ShotDir(Path(rig["data"]) / "shots" / shoot.shot)
        assert not shot.frame_jpg("cam00").exists() and not read_clips(shot)

        procs.start("cam00", camera_cmd(rig["endpoint"], cam_data))
        ready = client.wait_ready(shoot.shot, 45)
        assert ready is not None and ready.delivered == ["cam00"], procs.log_tail("host") + procs.log_tail("cam00")
        assert wait_for(lambda: not list(outbox.glob("*.clip")), 10), procs.log_tail("cam00")
        log = (procs.log_dir / "cam00.log").read_text(errors="replace")
        assert f"outbox: 1 clip(s) of an earlier run to deliver: {shoot.shot}" in log
        rec = read_clips(shot)["cam00"]
        assert rec["received"] == chunks[0].n_frames and len(rec["frames"]) == chunks[0].n_frames
        assert rec["capture_at_ns"] == shoot.capture_at_ns and not rec["dropped"]
        assert shot.frame_jpg("cam00").exists()

        # The clip once more (a camera that never got the last ack): acked complete, not rewritten.
        record_mtime_ns = shot.clip_json("cam00").stat().st_mtime_ns
        node, acks, got = rig["node"], [], threading.Event()

        def on_ack(msg: ClipAck, key: str) -> None:
            acks.append(msg)
            got.set()

        node.subscribe(node.keys.clip_ack(shoot.shot, "cam00"), on_ack, ClipAck)
        node.publish(node.keys.clip(shoot.shot, "cam00"), chunks[0])
        assert got.wait(10), procs.log_tail("host")
        assert acks[0].stored and acks[0].complete and acks[0].reason == ""
        assert shot.clip_json("cam00").stat().st_mtime_ns == record_mtime_ns
