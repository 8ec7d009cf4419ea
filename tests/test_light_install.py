"""A camera-only device needs only the light dependencies (zenoh, msgpack, numpy, OpenCV).

The camera runs in a subprocess whose import system refuses the heavy packages (pycolmap,
onnxruntime, rerun, scipy, skimage, ...) as if they were not installed, and reports any attempt;
at exit it writes the top-level modules it loaded, which must all come from the standard
library, the project or the light distributions of pyproject.toml. One real host (the server,
with the heavy extras) runs beside two light cameras, a simulated one and one reading an MJPEG
stream the way a phone's IP-camera app serves it: both synchronise, deliver a shot and send
aiming previews, which the host logs to Rerun as ``preview/<cam>``. Last, the live-debugging
path: a host and a camera streaming with ``--rerun connect`` to one sink land in one recording.
"""

from __future__ import annotations

import contextlib
import http.server
import importlib.metadata as md
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from nodes.runtime.procs import ProcessGroup, free_port, wait_for
from nodes.shoot import RigClient
from protocol.messages import Preview
from tests.conftest import RrdContents, tool_node

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("pycolmap", "onnxruntime", "onnx", "rerun", "rerun_bindings", "scipy", "skimage", "av", "tflite",
         "torch", "sklearn", "matplotlib", "PIL")
LIGHT_DISTRIBUTIONS = {"eclipse-zenoh", "msgpack", "numpy", "opencv-python-headless"}
PROJECT_PACKAGES = {"protocol", "nodes", "pipeline", "bench", "sim", "viewsynth", "web"}

# Runs `freezeframe ARGS...` with the heavy packages made unimportable; at exit writes the top-level
# modules loaded after interpreter start-up (what the camera itself pulled in).
BOOT = f"""
import sys
STARTUP = {{m.partition(".")[0] for m in sys.modules}}  # the interpreter's and site's own (.pth hooks)
import atexit, json, os, runpy
HEAVY = {set(HEAVY)!r}

class RefuseHeavy:
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in HEAVY:
            print(f"LIGHT-INSTALL VIOLATION: import {{name}}", file=sys.stderr, flush=True)
            raise ImportError(f"No module named {{name!r}} (not installed on a light camera)")
        return None

sys.meta_path.insert(0, RefuseHeavy())

def dump_modules():
    with open(os.environ["FF_MODULES_OUT"], "w") as f:
        json.dump(sorted({{m.partition(".")[0] for m in sys.modules}} - STARTUP), f)

atexit.register(dump_modules)
sys.argv = ["freezeframe", *sys.argv[1:]]
runpy.run_module("nodes", run_name="__main__", alter_sys=True)
"""


def light_cmd(*args: str) -> list[str]:
    return [sys.executable, "-c", BOOT, *args]


def wait_listening(procs: ProcessGroup, name: str, port: int, timeout_s: float = 60.0) -> None:
    """Wait until process ``name`` accepts TCP on loopback ``port`` (clients give up on a router within seconds)."""
    def up() -> bool:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return True
        except OSError:
            return not procs.alive(name)
    assert wait_for(up, timeout_s) and procs.alive(name), procs.log_tail(name)


def _dist_name(requirement: str) -> str:
    return re.match(r"[A-Za-z0-9._-]+", requirement).group(0).lower().replace("_", "-")


def light_closure() -> set[str]:
    """The light distributions and everything they require (installed ones, markers that apply)."""
    from packaging.requirements import Requirement

    todo, seen = list(LIGHT_DISTRIBUTIONS), set()
    while todo:
        dist = todo.pop()
        if dist in seen:
            continue
        seen.add(dist)
        for req in md.requires(dist) or []:
            r = Requirement(req)
            if r.marker is None or r.marker.evaluate({"extra": ""}):
                todo.append(_dist_name(r.name))
    return seen


def allowed_modules() -> set[str]:
    light = light_closure()
    from_light = {mod for mod, dists in md.packages_distributions().items()
                  if any(_dist_name(d) in light for d in dists)}
    return set(sys.stdlib_module_names) | PROJECT_PACKAGES | from_light | {"__main__"}


def unexplained(modules: list[str]) -> list[str]:
    """Top-level modules that neither the standard library, the project nor a light distribution explain."""
    allowed = allowed_modules()
    # Module objects that Cython-compiled extensions (numpy, msgpack) register for themselves.
    return sorted(m for m in modules if m not in allowed and not re.fullmatch(r"_cython_\w+|cython_runtime", m))


@pytest.mark.unit
def test_pyproject_keeps_the_heavy_packages_in_extras():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert {_dist_name(d) for d in meta["dependencies"]} == LIGHT_DISTRIBUTIONS
    server = {_dist_name(d) for d in meta["optional-dependencies"]["server"]}
    assert {"pycolmap", "onnxruntime", "rerun-sdk", "scipy", "scikit-image"} <= server


@pytest.mark.process
def test_camera_help_and_import_chain_stay_light(tmp_path):
    out_file = tmp_path / "modules.json"
    env = {**os.environ, "FF_MODULES_OUT": str(out_file)}
    out = subprocess.run(light_cmd("camera", "--help"), capture_output=True, text=True, timeout=60, env=env)
    assert out.returncode == 0, out.stderr
    assert "--source" in out.stdout and "--preview-s" in out.stdout
    assert "VIOLATION" not in out.stderr, out.stderr
    modules = json.loads(out_file.read_text())
    assert not set(HEAVY) & set(modules)
    assert unexplained(modules) == []
    # The chain a running simulated camera goes through: parser, camera node, source, one frame, JPEG.
    chain = ("import sys, json, types\n"
             "from nodes.cli import build_parser\n"
             "args = build_parser().parse_args(['camera', '--source', 'sim', '--sim-cameras', '2'])\n"
             "import nodes.camera as camera\n"
             "from nodes.commands import config_from_args\n"
             "from nodes.sources import open_source\n"
             "config = config_from_args(camera.CameraConfig, args)\n"
             "clock = camera.make_clock(config)\n"
             "src = open_source(config.source, clock, config.fps, config.sim_index, config.sim_cameras, "
             "config.sim_seed, config.sim_size)\n"
             "cap = src.capture(clock.now_ns(), 'still')\n"
             "jpeg, size, _ = camera.encode_jpeg(cap.image, 90, 800)\n"
             "print(json.dumps({'size': size, 'modules': sorted({m.partition('.')[0] for m in sys.modules} - STARTUP)}))\n")
    boot_then_chain = BOOT.replace('runpy.run_module("nodes", run_name="__main__", alter_sys=True)', chain)
    out = subprocess.run([sys.executable, "-c", boot_then_chain], capture_output=True, text=True, timeout=120,
                         env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert "VIOLATION" not in out.stderr, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["size"] == [800, 600]
    assert not set(HEAVY) & set(result["modules"])
    assert unexplained(result["modules"]) == []


@pytest.mark.unit
def test_label_thumbnail_draws_the_camera_id():
    from nodes.host import label_thumbnail

    grey = np.full((180, 240, 3), 128, np.uint8)
    ok, buf = cv2.imencode(".jpg", grey)
    assert ok
    labelled = label_thumbnail(buf.tobytes(), "cam03")
    assert labelled.shape == (180, 240, 3) and labelled.dtype == np.uint8
    corner = labelled[:20, :60].astype(int)
    assert (corner < 40).mean() > 0.3 and (corner > 215).mean() > 0.05   # black box, white text
    assert abs(labelled[100:, 100:].astype(int) - 128).max() < 8          # the rest untouched
    assert label_thumbnail(b"not a jpeg", "cam03") is None


def rerun_cli() -> str | None:
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.exists() else shutil.which("rerun")


@contextlib.contextmanager
def mjpeg_stream(fps: float = 15.0):
    """An MJPEG-over-HTTP stream on loopback, the way an IP-camera phone app serves one; yields its URL."""
    stop = threading.Event()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.end_headers()
            i = 0
            try:
                while not stop.is_set():
                    img = np.full((480, 640, 3), 40, np.uint8)
                    cv2.putText(img, f"{i:05d}", (60, 260), cv2.FONT_HERSHEY_SIMPLEX, 4, (0, 0, 255), 8)
                    jpeg = cv2.imencode(".jpg", img)[1].tobytes()
                    self.wfile.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpeg)
                                     + jpeg + b"\r\n")
                    i += 1
                    time.sleep(1 / fps)
            except (BrokenPipeError, ConnectionResetError):
                pass

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/video"
    finally:
        stop.set()
        server.shutdown()
        server.server_close()


@pytest.mark.process
def test_light_cameras_shoot_and_previews_reach_rerun(tmp_path):
    """Two light cameras, a simulated one and a phone-app style MJPEG stream, beside a real host."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    data, rrd = tmp_path / "data", tmp_path / "host.rrd"
    light = {"cam00": tmp_path / "cam00-modules.json", "phone1": tmp_path / "phone1-modules.json"}
    with mjpeg_stream() as url, ProcessGroup(tmp_path / "logs") as procs:
        procs.start("host", [sys.executable, "-m", "nodes", "host", "--listen", endpoint, "--data", str(data),
                             "--rerun", "save", str(rrd), "--recording-id", "light-test"])
        wait_listening(procs, "host", port)
        common = ["--connect", endpoint, "--preview-s", "0.5", "--resync-s", "2"]
        procs.start("cam00", light_cmd("camera", *common, "--source", "sim", "--sim-cameras", "2",
                                       "--data", str(tmp_path / "cam")),
                    env={"FF_MODULES_OUT": str(light["cam00"])})
        procs.start("phone1", light_cmd("camera", *common, "--source", f"opencv:{url}", "--capture", "stream",
                                        "--id", "phone1", "--data", str(tmp_path / "cam")),
                    env={"FF_MODULES_OUT": str(light["phone1"])})
        previews: list[Preview] = []
        with tool_node(endpoint, data, "light-test-tool") as node:
            node.subscribe(node.keys.preview_all, lambda m, k: previews.append(m), Preview)
            client = RigClient(node)
            assert client.wait_synced(2, 45), procs.log_tail("host") + procs.log_tail("cam00") + procs.log_tail("phone1")
            shoot = client.wait_shot(client.request(), 10)
            assert shoot is not None, procs.log_tail("host")
            ready = client.wait_ready(shoot.shot, 20)
            assert ready is not None and ready.delivered == ["cam00", "phone1"], procs.log_tail("host")
            # two previews of each (the simulated one renders its scene: slow on a loaded machine)
            assert wait_for(lambda: all(sum(p.cam == cam for p in previews) >= 2 for cam in light), 30), \
                f"{len(previews)} previews"
        shot_dir = Path(ready.shot_dir)
        assert (shot_dir / "frames" / "cam00.jpg").stat().st_size > 10_000
        phone = json.loads((shot_dir / "frames" / "phone1.json").read_text())
        assert phone["image_size_wh"] == [640, 480] and phone["capture_mode"] == "stream"
        assert abs(phone["residual_ns"]) < 100_000_000  # the stream frame nearest the instant (15 fps)
        for cam in light:
            assert procs.stop(cam) == 0, procs.log_tail(cam)
        assert procs.stop("host") == 0
        logs = {cam: (procs.log_dir / f"{cam}.log").read_text() for cam in light}
    for cam, modules_file in light.items():
        assert "VIOLATION" not in logs[cam] and "Traceback" not in logs[cam], logs[cam]
        modules = json.loads(modules_file.read_text())
        assert not set(HEAVY) & set(modules) and unexplained(modules) == [], (cam, unexplained(modules))
    pytest.importorskip("rerun", reason="rerun-sdk (the server extra) reads the host's recording")
    rec = RrdContents(rrd)
    assert rec.recording_ids == {"light-test"}, rec.recording_ids  # the --recording-id
    for cam, size_wh in (("cam00", (800, 600)), ("phone1", (640, 480))):
        assert rec.rows.get(f"/preview/{cam}", 0) >= 2, rec.rows
        assert f"/sync/{cam}/delay_ms" in rec.rows, rec.rows
        assert rec.image_shape(f"/capture/{cam}") == (size_wh[1], size_wh[0], 3)  # the stored frame, as sent
        assert rec.image_shape(f"/preview/{cam}")[1] == 240                       # the aiming thumbnail's width
    sim_offsets_ms = [v[0] for v in rec.values("/sync/cam00/offset_ms", "Scalars:scalars")]
    phone_offsets_ms = [v[0] for v in rec.values("/sync/phone1/offset_ms", "Scalars:scalars")]
    assert sim_offsets_ms and all(abs(o) < 5_100 for o in sim_offsets_ms)  # the simulated clock: within 5 s
    assert phone_offsets_ms and all(abs(o) < 50 for o in phone_offsets_ms)  # this machine's own clock


@pytest.mark.process
def test_nodes_streaming_to_one_viewer_share_one_recording(tmp_path):
    cli = rerun_cli()
    if cli is None:
        pytest.skip("no `rerun` command (rerun-sdk, the server extra) to stand in for the viewer")
    port, viewer_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    url, rrd = f"rerun+http://127.0.0.1:{viewer_port}/proxy", tmp_path / "viewer.rrd"
    sink = ["--rerun", "connect", url, "--recording-id", "one-view"]
    with ProcessGroup(tmp_path / "logs") as procs:
        # `rerun --save` listens where a viewer would and writes what it receives.
        procs.start("viewer", [cli, "--save", str(rrd), "--port", str(viewer_port)])
        wait_listening(procs, "viewer", viewer_port)
        procs.start("host", [sys.executable, "-m", "nodes", "host", "--listen", endpoint,
                             "--data", str(tmp_path / "data"), *sink])
        wait_listening(procs, "host", port)
        procs.start("camera", [sys.executable, "-m", "nodes", "camera", "--connect", endpoint, "--source", "sim",
                               "--sim-cameras", "2", "--preview-s", "0.5", "--data", str(tmp_path / "cam"), *sink])
        with tool_node(endpoint, tmp_path / "data", "one-view-tool") as node:
            previews: list[Preview] = []
            node.subscribe(node.keys.preview_all, lambda m, k: previews.append(m), Preview)
            assert RigClient(node).wait_synced(1, 45), procs.log_tail("host") + procs.log_tail("camera")
            assert wait_for(lambda: len(previews) >= 2, 10)
        time.sleep(0.5)
        assert procs.stop("camera") == 0 and procs.stop("host") == 0
        procs.stop("viewer")
    rec = RrdContents(rrd)
    assert rec.recording_ids == {"one-view"}, rec.recording_ids
    assert rec.rows.get("/__properties", 0) >= 2, rec.rows       # one per node: host and camera
    assert "/sync/cam00/delay_ms" in rec.rows and rec.rows.get("/preview/cam00", 0) >= 1, rec.rows
