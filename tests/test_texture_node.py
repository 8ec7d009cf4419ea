"""The texture worker node with the real host on loopback Zenoh: two workers share a shot, one is
killed mid-shot, and every (shot, camera) still gets its textures stored once."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from nodes.runtime.procs import free_port, stop_process
from tests.conftest import RrdContents, wait_until

pytestmark = pytest.mark.process

ROOT = Path(__file__).resolve().parents[1]



def _worker(port: int, rig: str, name: str, data: Path, throttle_s: float) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "nodes.cli", "texture", "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
           "--rig", rig, "--id", name, "--data", str(data), "--segmenter", "geometry", "--geometry-wait-s", "0",
           "--throttle-s", str(throttle_s)]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)



def test_missing_model_stops_the_worker_with_a_clear_error(tmp_path, monkeypatch, capsys):
    from nodes.cli import main

    monkeypatch.setenv("FREEZEFRAME_MODELS", str(tmp_path / "none"))
    assert main(["texture", "--data", str(tmp_path)]) == 1
    assert "run `freezeframe models install`" in capsys.readouterr().err


@pytest.mark.timeout(120)
def test_two_workers_share_a_shot_and_a_killed_worker_loses_nothing(tmp_path):
    from bench.texture import truth_geometry
    from nodes.host import Host, HostConfig, ShotState
    from nodes.runtime import Node
    from pipeline.shotdir import ShotDir
    from protocol.messages import TextureMsg
    from sim.shot import make_sim_shot
    from sim.truth import load_truth

    data = tmp_path / "data"
    shot = "shot-1"
    shot_dir = data / "shots" / shot
    make_sim_shot(shot_dir, n_cameras=6, image_size_wh=(320, 240), seed=3, supersample=1)
    truth = load_truth(shot_dir)
    truth_geometry(truth, n_fg=800, n_bg=1500).save(shot_dir)
    cams = sorted(truth["cameras"])

    port = free_port()
    rig = f"t{os.getpid()}"
    args = HostConfig(listen=(f"tcp/127.0.0.1:{port}",), data=str(data), node_id="host", rig=rig)
    old_handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    workers = {}
    try:
        with Node(args, "host", "host") as node:
            host = Host(node, args)
            seen: list[tuple[str, str, str]] = []
            node.subscribe(node.keys.texture_all, lambda m, k: seen.append((m.cam, m.node, m.segmenter)), TextureMsg)
            node.subscribe(node.keys.texture_all, host.on_texture, TextureMsg)
            node.watch_liveliness(f"{node.keys.root}/alive/**", host.on_alive)
            workers["w1"] = _worker(port, rig, "w1", data, throttle_s=0.2)
            workers["w2"] = _worker(port, rig, "w2", data, throttle_s=0.6)
            wait_until(lambda: set(host.workers) >= {"w1", "w2"}, 30, "both workers to join")

            s = ShotState(shot, shot_dir, 0, 0, list(cams))
            s.delivered = {c: {} for c in cams}
            with host.lock:
                host.shots[shot] = s
            host.announce_ready(s)
            assert set(s.jobs.values()) == {"w1", "w2"}  # the shot is shared

            wait_until(lambda: any(n == "w2" for _, n, _ in seen), 40, "a texture from w2")
            workers["w2"].kill()  # SIGKILL: no goodbye, only the liveliness token vanishes
            workers["w2"].wait(10)
            wait_until(lambda: set(s.textures_done) == set(cams), 60, "every camera's textures")

            for cam in cams:
                assert ShotDir(shot_dir).has_textures(cam), cam
            computed = Counter(cam for cam, _, seg in seen if seg != "stored")
            assert all(computed[c] == 1 for c in cams), computed  # each computed and stored once
            assert {n for _, n, _ in seen} == {"w1", "w2"}
            assert host.node.counters["reassigned_jobs"] >= 1  # w2 still had work when it died
            assert host.node.counters["duplicate_textures"] == 0
            assert not list((shot_dir / "textures").glob(".*.tmp"))
    finally:
        for p in workers.values():
            stop_process(p, 10)
        for sig, h in old_handlers.items():
            signal.signal(sig, h)


def test_rerun_logging_of_a_texture(tmp_path):
    import numpy as np
    import rerun as rr

    from nodes.runtime import viz
    from viewsynth.textures import make_textures

    rec = rr.RecordingStream("freezeframe", recording_id="test-texture")
    rec.save(str(tmp_path / "t.rrd"))
    img = np.full((30, 40, 3), 90, np.uint8)
    m = np.zeros((30, 40), np.float32)
    m[5:25, 10:30] = 1
    viz.log_texture(rec, "cam00", img, make_textures(img, m, m, img))
    viz.log_texture(None, "cam00", img, make_textures(img, m, m, img))  # off: a no-op
    rec.flush()
    del rec
    got = RrdContents(tmp_path / "t.rrd")
    cam = "/world/cams/cam00"
    assert {f"{cam}/image", f"{cam}/mask", f"{cam}/background"} <= set(got.rows)
    assert got.image_shape(f"{cam}/image") == (30, 40, 3) and got.image_shape(f"{cam}/background") == (30, 40, 3)
    assert got.image_shape(f"{cam}/mask") == (30, 40)
    assert sum(got.values(f"{cam}/mask", "SegmentationImage:buffer")[-1][0]) == 20 * 20  # class 1 = the subject
