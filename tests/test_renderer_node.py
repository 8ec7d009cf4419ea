"""The renderer node as a process on loopback Zenoh: geometry and textures in as messages, the
video, the whole report.json and a ``Result`` out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.test_render import DESIGN_REPORT_KEYS, _cameras, _geometry, _raytrace

pytestmark = pytest.mark.process


@pytest.mark.timeout(120)
def test_renderer_node_renders_a_shot_from_messages_and_publishes_the_result(tmp_path):
    """The renderer as a process on loopback Zenoh: geometry and textures arrive as messages,
    the video and a ``Result`` come out."""
    import os
    import signal
    import socket
    import subprocess
    import sys
    import time

    from nodes.runtime.procs import stop_process
    from nodes.runtime import Node, NodeOptions
    from protocol.messages import Depth, GeometryMsg, Result, Status, TextureMsg
    from viewsynth.textures import encode_textures, make_textures
    from viewsynth.video import probe

    cams = _cameras(3, size=(160, 120))
    data = {n: _raytrace(c) for n, c in cams.items()}
    geo = _geometry(cams)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rig = f"r{os.getpid()}"
    args = NodeOptions(rig=rig, mode="router", listen=(f"tcp/127.0.0.1:{port}",), node_id="tool",
                       data=str(tmp_path / "tool"))
    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "nodes.cli", "renderer", "--connect", f"tcp/127.0.0.1:{port}", "--rig", rig,
           "--id", "rend", "--data", str(tmp_path / "rdata"), "--frames", "12", "--fps", "12"]
    old = {sg: signal.getsignal(sg) for sg in (signal.SIGINT, signal.SIGTERM)}
    proc = None
    try:
        with Node(args, "tool", "tool") as node:
            results, statuses, depths = [], [], []
            node.subscribe(node.keys.result("s1"), lambda m, k: results.append(m), Result)
            node.subscribe(node.keys.depth_all, lambda m, k: depths.append((k, m)), Depth)
            node.subscribe(node.keys.status("s1"), lambda m, k: statuses.append(m), Status)
            proc = subprocess.Popen(cmd, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    start_new_session=True)
            end = time.monotonic() + 30
            while not node.alive("renderer") and time.monotonic() < end:
                time.sleep(0.1)
            assert node.alive("renderer") == ["rend"]
            pts = np.zeros((4, 3), np.float32)
            node.publish(node.keys.geometry("s1"), GeometryMsg("s1", "tool", geo.to_dict(), pts,
                                                               np.zeros((4, 3), np.uint8), np.zeros(4, np.int8)))
            for n, (img, mask, bg) in data.items():
                enc = encode_textures(make_textures(img, mask, mask, bg))
                node.publish(node.keys.texture("s1", n), TextureMsg("s1", n, "tool", enc["fg"], enc["bg"], enc["mask"]))
            end = time.monotonic() + 60
            while not results and time.monotonic() < end:
                time.sleep(0.1)
            assert results, "no result from the renderer"
            res = results[0]
            assert res.ok and res.frame_count == 12 and res.node == "rend"
            assert set(res.stages_s) == {"depth", "path", "rendering", "encoding"}  # depth: the default proxies
            assert Path(res.video_path) == tmp_path / "rdata" / "shots" / "s1" / "bullet_time.mp4"
            depth_dir = tmp_path / "rdata" / "shots" / "s1" / "depth"
            assert sorted(p.name for p in depth_dir.glob("*_conf.png"))
            # each camera's depth files follow the result on shot/<s>/depth/<cam>, as written
            end = time.monotonic() + 10
            while len(depths) < len(data) and time.monotonic() < end:
                time.sleep(0.1)
            assert sorted(k for k, _ in depths) == sorted(node.keys.depth("s1", c) for c in data)
            for _, m in depths:
                assert m.node == "rend" and m.depth_png == (depth_dir / f"{m.cam}.png").read_bytes()
                assert m.conf_png == (depth_dir / f"{m.cam}_conf.png").read_bytes()
                assert m.meta == json.loads((depth_dir / f"{m.cam}.json").read_text())
                assert m.depth_unit_m == m.meta["depth_unit_m"] > 0
            assert probe(res.video_path)["frames"] == 12
            assert any(s.stage == "render" and s.done == s.total == 12 for s in statuses)
            # the renderer alone (no demo, no process) leaves the whole DESIGN.md report
            rep = json.loads((tmp_path / "rdata" / "shots" / "s1" / "report.json").read_text())
            assert set(rep) >= DESIGN_REPORT_KEYS and rep["render"]["frame_count"] == 12
    finally:
        if proc is not None:
            stop_process(proc, 15)
        for sg, h in old.items():
            signal.signal(sg, h)
    assert proc.returncode == 0, proc.stdout.read().decode()[-2000:]
