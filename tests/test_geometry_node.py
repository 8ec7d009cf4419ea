"""The geometry worker as a real process on loopback Zenoh: a shot-ready message in, the geometry
message, status, files and a Rerun recording out; the next shot of the same rig reuses the poses."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from nodes.runtime.procs import free_port
from tests.conftest import RrdContents, wait_until

pytest.importorskip("pycolmap")

pytestmark = pytest.mark.process

ROOT = Path(__file__).resolve().parents[1]




@pytest.mark.timeout(180)
def test_geometry_node_processes_shots_and_reuses_the_calibration(tmp_path):
    from nodes.runtime import Node
    from nodes.runtime.options import NodeOptions
    from protocol.messages import GeometryMsg, ShotReady, Status
    from sim.shot import make_sim_shot
    from viewsynth.camera import CameraModel

    data = tmp_path / "data"
    shots = {}
    for i, name in enumerate(("shot-1", "shot-2")):
        d = data / "shots" / name
        make_sim_shot(d, n_cameras=6, image_size_wh=(640, 480), seed=1, supersample=1,
                      time_ns=1_767_268_800_000_000_000 + i * 1_000_000_000)
        shots[name] = d
    cams = sorted(p.stem for p in (shots["shot-1"] / "frames").glob("*.jpg"))
    port = free_port()
    rig = f"g{os.getpid()}"
    rrd = tmp_path / "geo.rrd"
    args = NodeOptions(rig=rig, mode="router", listen=(f"tcp/127.0.0.1:{port}",), node_id="router", data=str(data))
    old_handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    proc = None
    try:
        with Node(args, "tool", "router") as node:
            got: list[GeometryMsg] = []
            status: list[Status] = []
            node.subscribe(node.keys.geometry_all, lambda m, k: got.append(m), GeometryMsg)
            node.subscribe(node.keys.status_all, lambda m, k: status.append(m), Status)
            proc = subprocess.Popen(
                [sys.executable, "-m", "nodes.cli", "geometry", "--mode", "client", "--connect",
                 f"tcp/127.0.0.1:{port}", "--rig", rig, "--id", "geo1", "--data", str(data), "--rerun", "save", str(rrd)],
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
            wait_until(lambda: "geo1" in node.alive("geometry"), 30, "the geometry worker's liveliness")
            # its liveliness token is declared before its subscriber reaches the router: announce
            # until the worker says it started (a repeated announcement must not be processed twice)
            ready1 = ShotReady("shot-1", str(shots["shot-1"]), delivered=cams)
            end = time.monotonic() + 30
            while not any(s.node == "geo1" for s in status) and time.monotonic() < end:
                node.publish(node.keys.ready("shot-1"), ready1)
                time.sleep(0.5)
            wait_until(lambda: len(got) >= 1, 90, "the first geometry message")
            g1 = got[0]
            assert g1.shot == "shot-1" and g1.node == "geo1"
            assert sorted(g1.geometry["cameras"]) == cams and g1.geometry["source"] == "sfm"
            assert g1.points.shape[0] == len(g1.labels) > 100
            assert (shots["shot-1"] / "geometry.json").is_file() and (shots["shot-1"] / "points.ply").is_file()
            node.publish(node.keys.ready("shot-2"), ShotReady("shot-2", str(shots["shot-2"]), delivered=cams))
            wait_until(lambda: len(got) >= 2, 60, "the second geometry message")
            assert got[1].shot == "shot-2" and got[1].geometry["source"] == "reuse"
            assert [m.shot for m in got] == ["shot-1", "shot-2"]  # shot-1 once despite the repeats
            def done_statuses():
                return [s for s in status if s.node == "geo1" and s.done == 1 and s.total == 1]
            # the worker publishes its "done" status just after the geometry message
            wait_until(lambda: len(done_statuses()) >= 2, 10, "the second shot's done status")
            done = done_statuses()
            assert [s.shot for s in done] == ["shot-1", "shot-2"] and not any(s.error for s in status)
            assert "sfm" in done[0].message and "reuse" in done[1].message
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(20) == 0
        # the recording, read back: every camera's frustum and photo, the points and the proxies; the
        # entities are static, so the last pose logged is the second shot's
        rec = RrdContents(rrd)
        assert {f"/world/cams/{c}/image" for c in cams} | {"/world/points", "/world/proxies/cylinder",
                                                           "/world/proxies/plane"} <= set(rec.rows)
        cam = CameraModel.from_dict(cams[0], got[-1].geometry["cameras"][cams[0]])
        R, t = rec.pose(f"/world/cams/{cams[0]}")
        np.testing.assert_allclose(R, cam.R, atol=1e-6)
        np.testing.assert_allclose(t, cam.t, atol=1e-6)
        assert rec.image_shape(f"/world/cams/{cams[0]}/image") == (480, 640, 3)
        assert len(rec.values("/world/points", "Points3D:positions")[-1]) == got[-1].points.shape[0]
    except AssertionError:
        if proc is not None:
            if proc.poll() is None:
                proc.kill()
            print(proc.communicate(timeout=10)[0].decode(errors="replace")[-5000:])
        raise
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
