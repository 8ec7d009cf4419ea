"""Tier 3: browser cameras. The web gateway, a host, two simulated cameras and headless Chromium.

One rig is shared by the module (started once, in this order so the page's "waiting for the rig"
state is seen): the gateway, one Chromium with four pages (three cameras web-1..3 on a fake camera
that plays a generated video whose frames carry their index as a bit code, and one page that
pretends to be an old version), then the host and two simulated cameras. The tests take a shot
with all five cameras (one page drops its connection mid-upload and sends again after
reconnecting), compare the clock estimates of the browser and node cameras, show the bullet-time
video on the page, and feed bad input: an old page, a browser without camera permission, an
oversized upload. Screenshots of the page in each state go to the test's tmp dir (and to
$FF_WEB_SHOTS when set).
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from nodes.runtime.procs import ProcessGroup, free_port, freezeframe_cmd, wait_for
from nodes.shoot import RigClient
from protocol.messages import Result
from tests.conftest import tool_node

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
SIM_CAMERAS = 2
WEB_CAMERAS = 3
VIDEO_WH = (640, 360)
VIDEO_FRAMES = 45
CODE_BITS = 8             # the frame index, then one parity block and one always-white marker
CHROME_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--ignore-certificate-errors", "--use-fake-device-for-media-stream",
                "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
                "--disable-backgrounding-occluded-windows", "--window-size=720,1280"]


def _skip_reason() -> str | None:
    if not CHROMIUM or not CHROMEDRIVER:
        return "Debian's chromium and chromium-driver are not installed (tests/run.sh installs them when root)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[test]')"
    return None




# -- the fake camera's video ------------------------------------------------------------

def code_blocks():
    """Top-left corners of the code blocks (x, y), 40 px squares along the top of the frame."""
    return [(16 + i * 52, 12) for i in range(CODE_BITS + 2)]


def write_code_video(path: Path) -> None:
    """A Y4M file: a textured scene with a moving bar; the top band carries the frame index in blocks."""
    w, h = VIDEO_WH
    yy, xx = np.mgrid[0:h, 0:w]
    texture = (96 + 60 * np.sin(xx / 23.0) * np.cos(yy / 17.0)).astype(np.uint8)
    with open(path, "wb") as f:
        f.write(f"YUV4MPEG2 W{w} H{h} F30:1 Ip A1:1 C420jpeg\n".encode())
        for i in range(VIDEO_FRAMES):
            y = texture.copy()
            x0 = (i * 13) % (w - 60)
            y[80:, x0:x0 + 60] = 220
            y[:64, :] = 128
            bits = [(i >> b) & 1 for b in range(CODE_BITS)]
            bits += [sum(bits) % 2, 1]
            for (bx, by), bit in zip(code_blocks(), bits):
                y[by:by + 40, bx:bx + 40] = 235 if bit else 16
            u = np.full((h // 2, w // 2), 128, np.uint8)
            v = np.full((h // 2, w // 2), 128, np.uint8)
            u[40:, :] = 100
            f.write(b"FRAME\n" + y.tobytes() + u.tobytes() + v.tobytes())


def read_code(jpeg_path: Path) -> int | None:
    """The frame index in a photo of the code video, or None when the code does not check."""
    img = cv2.imread(str(jpeg_path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        return None
    sx, sy = img.shape[1] / VIDEO_WH[0], img.shape[0] / VIDEO_WH[1]
    bits = []
    for bx, by in code_blocks():
        patch = img[int((by + 12) * sy):int((by + 28) * sy), int((bx + 12) * sx):int((bx + 28) * sx)]
        bits.append(1 if patch.mean() > 128 else 0)
    value = sum(b << i for i, b in enumerate(bits[:CODE_BITS]))
    if bits[-1] != 1 or bits[CODE_BITS] != sum(bits[:CODE_BITS]) % 2 or value >= VIDEO_FRAMES:
        return None
    return value


# -- the browser ------------------------------------------------------------------------

def chrome(extra_flags: list[str]):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in CHROME_FLAGS + extra_flags:
        opts.add_argument(flag)
    opts.add_argument("--user-data-dir=" + tempfile.mkdtemp(prefix="ff-chrome-"))
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


class Pages:
    """The pages of one Chromium, one window each, addressed by name."""

    def __init__(self, driver, shots_dir: Path):
        self.d = driver
        self.handles: dict[str, str] = {}
        self.shots_dir = shots_dir
        self.screens: list[Path] = []

    def open(self, name: str, url: str, before_load: str | None = None) -> None:
        if self.handles:
            self.d.switch_to.new_window("window")
        self.handles[name] = self.d.current_window_handle
        if before_load:
            self.d.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": before_load})
        self.d.get(url)

    def js(self, name: str, script: str):
        self.d.switch_to.window(self.handles[name])
        return self.d.execute_script(script)

    def ff(self, name: str) -> dict:
        return self.js(name, "const f = window.freezeframe; return f ? {state: f.state, cam: f.cam, sync: f.sync, "
                             "uploads: f.uploads, reconnects: f.reconnects, history: f.history.map(h => h.text), "
                             "message: document.getElementById('message').textContent, "
                             "pill: document.getElementById('state').textContent} : {}")

    def wait_state(self, name: str, states, timeout_s: float) -> bool:
        states = (states,) if isinstance(states, str) else tuple(states)
        return wait_for(lambda: self.ff(name).get("state") in states, timeout_s, 0.05)

    def shot(self, name: str, label: str, top: bool = True) -> Path:
        self.d.switch_to.window(self.handles[name])
        if top:
            self.d.execute_script("window.scrollTo(0, 0)")
        path = self.shots_dir / f"{len(self.screens) + 1:02d}-{label}.png"
        self.d.save_screenshot(str(path))
        self.screens.append(path)
        return path


def wait_port(port: int, timeout_s: float) -> bool:
    def up():
        with socket.socket() as s:
            s.settimeout(0.2)
            return s.connect_ex(("127.0.0.1", port)) == 0
    return wait_for(up, timeout_s)


# -- the rig ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    reason = _skip_reason()
    if reason:
        print(f"test_web: browser tests skipped: {reason}")
        pytest.skip(reason)
    tmp = tmp_path_factory.mktemp("web")
    data = tmp / "data"
    shots_dir = tmp / "screens"
    shots_dir.mkdir()
    video = tmp / "code.y4m"
    write_code_video(video)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    web_port = free_port()
    url = f"https://127.0.0.1:{web_port}/"
    procs = ProcessGroup(tmp / "logs")
    # The gateway first: it serves the page before any host is up.
    procs.start("web", freezeframe_cmd("web", "--connect", endpoint, "--data", str(data), "--host", "127.0.0.1",
                                       "--port", str(web_port), "--no-qr", "--resync-s", "2", "--max-upload-mb", "1"))
    driver = None
    try:
        assert wait_port(web_port, 20), procs.log_tail("web")
        driver = chrome(["--use-fake-ui-for-media-stream", f"--use-file-for-fake-video-capture={video}"])
        pages = Pages(driver, shots_dir)
        pages.open("A", url)
        assert pages.wait_state("A", "waiting", 20), pages.ff("A")
        pages.shot("A", "waiting-for-rig")
        pages.open("B", url + "?capture=stream")
        pages.open("C", url)
        # A page of an older version (its app.js says page protocol 0).
        pages.open("old", url, before_load="window.FF_TEST = {pageVersion: 0};")
        for name in "ABC":
            assert wait_for(lambda: pages.ff(name).get("cam"), 15), pages.ff(name)
        cams = {name: pages.ff(name)["cam"] for name in "ABC"}
        assert sorted(cams.values()) == ["web-1", "web-2", "web-3"], cams

        procs.start("host", freezeframe_cmd("host", "--listen", endpoint, "--data", str(data),
                                            "--frame-timeout-s", "4"))
        for i in range(SIM_CAMERAS):
            procs.start(f"cam{i:02d}", freezeframe_cmd("camera", "--connect", endpoint, "--source", "sim",
                                                       "--sim-index", str(i), "--sim-cameras", str(SIM_CAMERAS),
                                                       "--resync-s", "2", "--sim-size", "640", "360"))
        assert wait_port(int(endpoint.rsplit(":", 1)[1]), 20), procs.log_tail("host")
        with tool_node(endpoint, data) as node:
            client = RigClient(node)
            ok = client.wait_synced(SIM_CAMERAS + WEB_CAMERAS, 60)
            assert ok, (sorted(client.synced), procs.log_tail("web", 40), procs.log_tail("host"))
            for name in "ABC":
                assert pages.wait_state(name, "synchronised", 20), pages.ff(name)
            pages.shot("A", "synchronised")
            yield {"endpoint": endpoint, "data": data, "procs": procs, "node": node, "client": client,
                   "pages": pages, "cams": cams, "url": url, "tmp": tmp, "video": video}
    finally:
        if driver is not None:
            driver.quit()
        procs.stop_all()
        target = os.environ.get("FF_WEB_SHOTS")
        if target:
            Path(target).mkdir(parents=True, exist_ok=True)
            for p in shots_dir.glob("*.png"):
                shutil.copy(p, target)
            for p in (tmp / "logs").glob("*.log"):
                shutil.copy(p, Path(target) / p.name)


def web_log(rig) -> str:
    return (Path(rig["procs"].log_dir) / "web.log").read_text(errors="replace")


def request_shot(rig, allowance_ms: float):
    client = rig["client"]
    rid = client.request({"allowance_ms": allowance_ms})
    shoot = client.wait_shot(rid, 10)
    assert shoot is not None, rig["procs"].log_tail("host")
    return shoot


# -- the tests --------------------------------------------------------------------------

@pytest.mark.process
def test_three_browsers_and_two_cameras_take_one_shot(rig):
    pages, cams = rig["pages"], rig["cams"]
    pages.js("A", "freezeframe.debug.delayUploadMs = 2500")     # time to look at "captured"
    pages.js("C", "freezeframe.debug.closeMidUpload = true")    # the connection drops mid-upload
    shoot = request_shot(rig, 3000)
    assert sorted(shoot.expected) == sorted(["cam00", "cam01", *cams.values()])
    assert pages.wait_state("A", "armed", 5), pages.ff("A")
    pages.shot("A", "countdown")
    assert pages.wait_state("A", "captured", 10), pages.ff("A")
    pages.shot("A", "captured")
    ready = rig["client"].wait_ready(shoot.shot, 30)
    assert ready is not None, web_log(rig)[-3000:]
    assert ready.missing == [], (ready, web_log(rig)[-3000:])
    assert sorted(ready.delivered) == sorted(shoot.expected)
    for name in "ABC":
        assert pages.wait_state(name, "uploaded", 10), pages.ff(name)
    pages.shot("B", "uploaded")
    pages.shot("C", "uploaded-after-reconnect")

    shot_dir = Path(ready.shot_dir)
    rig["shot1"] = shot_dir
    for cam in ready.delivered:
        ev = json.loads((shot_dir / "frames" / f"{cam}.json").read_text())
        assert ev["capture_at_ns"] == shoot.capture_at_ns
        assert ev["offset_uncertainty_ns"] > 0
        if cam.startswith("web-"):
            web = ev["extra"]["web"]
            assert web["page"]["wall_minus_perf_us"] is not None
            if ev["capture_mode"] == "still":
                # takePhoto is called when the page wakes for the instant: the residual is that lateness
                # (three pages spinning on two shared cores wake a few ms late) plus the difference of
                # the offset the page applied and the one the gateway estimates for the frame.
                assert ev["wake_late_ns"] < 50_000_000, (cam, ev)
                if cam != cams["C"]:  # page C reconnects mid-upload: its offset is re-estimated by a new burst
                    assert abs(ev["residual_ns"] - ev["wake_late_ns"]) < 3_000_000, (cam, ev)
            else:
                # the video frame nearest the instant: within a frame period (30 fps) and a bit
                assert abs(ev["residual_ns"]) < 40_000_000, (cam, ev)
            assert read_code(shot_dir / "frames" / f"{cam}.jpg") is not None, f"{cam}: not a frame of the fake video"
            assert ev["image_size_wh"] == list(VIDEO_WH)
        else:
            assert abs(ev["frame_host_ns"] - shoot.capture_at_ns) < 5_000_000
    modes = {cam: json.loads((shot_dir / "frames" / f"{cam}.json").read_text())["capture_mode"]
             for cam in cams.values()}
    assert modes[cams["B"]] == "stream" and modes[cams["A"]] == "still", modes
    # The dropped upload: logged by the gateway, told on the page, sent again whole.
    log = web_log(rig)
    assert f"{cams['C']}'s connection closed mid-upload" in log
    c = pages.ff("C")
    assert c["reconnects"] >= 1 and any("Connection lost during the upload" in h for h in c["history"]), c
    ev_c = json.loads((shot_dir / "frames" / f"{cams['C']}.json").read_text())
    assert ev_c["extra"]["web"]["page_attempt"] == 2
    assert cv2.imread(str(shot_dir / "frames" / f"{cams['C']}.jpg")) is not None
    assert not list(shot_dir.rglob("*.tmp"))


@pytest.mark.process
def test_browser_clock_estimate_next_to_node_camera(rig):
    client, cams = rig["client"], rig["cams"]
    shot_dir = rig.get("shot1")
    if shot_dir is None:
        pytest.skip("needs the shot of the first test")
    rows = {}
    for cam in sorted(client.synced):
        r = client.synced[cam]
        ev = json.loads((shot_dir / "frames" / f"{cam}.json").read_text())
        if cam.startswith("web-"):
            # On loopback the host's clock is this machine's wall clock: Date.now() - performance clock
            # at the capture is the browser's true host_from_local (to ~0.1 ms).
            truth_ns = ev["extra"]["web"]["page"]["wall_minus_perf_us"] * 1000
            err_ns = ev["host_from_local_ns"] - truth_ns
        else:
            err_ns = ev["frame_host_ns"] - ev["extra"]["sim"]["true_exposure_ns"]
        rows[cam] = {"kind": "browser" if cam.startswith("web-") else "node (sim clock)",
                     "host_from_local_ms": r.host_from_local_ns / 1e6, "uncertainty_ms": r.uncertainty_ns / 1e6,
                     "delay_ms": r.delay_ns / 1e6, "max_delay_ms": r.max_delay_ns / 1e6, "samples": r.samples,
                     "lost": r.lost, "error_vs_truth_ms": err_ns / 1e6,
                     "capture_mode": ev["capture_mode"], "residual_ms": ev["residual_ns"] / 1e6}
    print("\ncamera  kind             offset_ms      +/-_ms  delay_ms  max_delay_ms  samples  error_ms  residual_ms")
    for cam, r in rows.items():
        print(f"{cam:7s} {r['kind']:15s} {r['host_from_local_ms']:+13.3f} {r['uncertainty_ms']:8.3f} "
              f"{r['delay_ms']:9.3f} {r['max_delay_ms']:12.3f} {r['samples']:8d} {r['error_vs_truth_ms']:+9.3f} "
              f"{r['residual_ms']:+11.3f}")
    (rig["tmp"] / "sync.json").write_text(json.dumps(rows, indent=2))
    target = os.environ.get("FF_WEB_SHOTS")
    if target:
        Path(target).mkdir(parents=True, exist_ok=True)
        (Path(target) / "sync.json").write_text(json.dumps(rows, indent=2))
    for cam in cams.values():
        assert rows[cam]["uncertainty_ms"] < 2.0, rows[cam]
        assert abs(rows[cam]["error_vs_truth_ms"]) < 2.0, rows[cam]
    web_unc = statistics.median(rows[c]["uncertainty_ms"] for c in cams.values())
    assert web_unc < 2.0


@pytest.mark.process
def test_page_shows_the_bullet_time_video(rig):
    import av

    shot_dir = rig.get("shot1")
    if shot_dir is None:
        pytest.skip("needs the shot of the first test")
    # A stand-in for the renderer (not run here): a short H.264 clip of the stored frames, in the
    # shot folder, announced on shot/<s>/result like the renderer does.
    video = shot_dir / "bullet_time.mp4"
    frames = [cv2.resize(cv2.imread(str(p)), VIDEO_WH) for p in sorted((shot_dir / "frames").glob("*.jpg"))]
    with av.open(str(video), "w") as out:
        stream = out.add_stream("libx264", rate=10)
        stream.width, stream.height, stream.pix_fmt = VIDEO_WH[0], VIDEO_WH[1], "yuv420p"
        for img in frames * 4:
            for packet in stream.encode(av.VideoFrame.from_ndarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), "rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    node = rig["node"]
    node.publish(node.keys.result(shot_dir.name), Result(shot_dir.name, "test-renderer", str(video), len(frames) * 4))
    pages = rig["pages"]
    assert wait_for(lambda: pages.js("A", "const v = document.getElementById('resultvideo'); "
                                          "return !document.getElementById('result').hidden && v.readyState >= 2"),
                    15), web_log(rig)[-2000:]
    pages.js("A", "document.getElementById('result').scrollIntoView()")
    time.sleep(0.5)
    pages.shot("A", "result-video", top=False)
    assert (rig["data"] / "web" / "results" / f"{shot_dir.name}.mp4").stat().st_size == video.stat().st_size


@pytest.mark.process
def test_page_recovers_after_a_screen_lock(rig):
    """A screen lock as the page sees it: the camera track ends and the connection drops; then the page
    is visible again. The next shot (the oversized test) expects this camera again.

    (Freezing the page with CDP's Page.setWebLifecycleState as well left headless Chromium's fake
    camera without frames and takePhoto failing after the unfreeze, so the freeze is not simulated.)"""
    pages, cams = rig["pages"], rig["cams"]
    pages.js("A", "const t = freezeframe.stream.getVideoTracks()[0]; t.stop(); t.dispatchEvent(new Event('ended'));"
                  "freezeframe.reconnect();")
    assert wait_for(lambda: cams["A"] not in rig["node"].alive("camera"), 5)
    pages.js("A", "document.dispatchEvent(new Event('visibilitychange'))")
    assert pages.wait_state("A", "synchronised", 15), pages.ff("A")
    info = pages.ff("A")
    assert info["reconnects"] >= 1 and any("the camera stopped" in h for h in info["history"]), info
    assert wait_for(lambda: cams["A"] in rig["node"].alive("camera"), 5)
    assert wait_for(lambda: rig["client"].synced.get(cams["A"]) is not None, 5)
    pages.shot("A", "after-screen-lock")


@pytest.mark.process
def test_old_page_is_refused_with_a_clear_message(rig):
    pages = rig["pages"]
    assert pages.wait_state("old", "refused", 10), pages.ff("old")
    info = pages.ff("old")
    assert "another freezeframe version" in info["message"] and "Reload the page" in info["message"], info
    assert info["cam"] == ""
    pages.shot("old", "old-version-refused")
    assert "refused a page of another version" in web_log(rig)


@pytest.mark.process
def test_browser_without_camera_permission(rig):
    driver = chrome(["--deny-permission-prompts"])   # no fake UI: the permission prompt is denied
    try:
        pages = Pages(driver, rig["pages"].shots_dir)
        pages.screens = rig["pages"].screens
        pages.open("denied", rig["url"])
        assert pages.wait_state("denied", "no-camera", 15), pages.ff("denied")
        info = pages.ff("denied")
        assert "Camera permission denied" in info["message"], info
        pages.shot("denied", "camera-denied")
        cam = info["cam"]
        assert wait_for(lambda: "camera-denied" in web_log(rig), 5)
        log = web_log(rig)
        assert f"{cam}: no camera on the page: NotAllowedError" in log
        # not a camera of the rig: no liveliness, never expected in a shot
        assert cam not in rig["node"].alive("camera")
    finally:
        driver.quit()


@pytest.mark.process
def test_oversized_upload_is_refused_and_nothing_half_written(rig):
    pages, cams = rig["pages"], rig["cams"]
    pages.js("B", "freezeframe.debug.padUploadBytes = 1200000")   # over the gateway's --max-upload-mb 1
    shoot = request_shot(rig, 500)
    ready = rig["client"].wait_ready(shoot.shot, 30)
    assert ready is not None
    assert ready.missing == [cams["B"]], ready          # A is back after its screen lock
    assert pages.wait_state("B", "refused", 10), pages.ff("B")
    info = pages.ff("B")
    assert "over the gateway's limit" in info["message"], info
    pages.shot("B", "oversized-refused")
    assert f"upload from {cams['B']} refused: the photo is 1.2 MiB" in web_log(rig)
    shot_dir = Path(ready.shot_dir)
    assert not (shot_dir / "frames" / f"{cams['B']}.jpg").exists()
    assert not (shot_dir / "frames" / f"{cams['B']}.json").exists()
    assert not list(shot_dir.rglob("*.tmp"))
    for cam in ready.delivered:
        assert cv2.imread(str(shot_dir / "frames" / f"{cam}.jpg")) is not None


def _recv_type(ws, type_name: str, timeout_s: float = 5.0) -> dict:
    until = time.monotonic() + timeout_s
    while True:
        body = json.loads(ws.recv(timeout=max(0.01, until - time.monotonic())))
        if body.get("type") == type_name:
            return body


@pytest.mark.process
def test_raw_websocket_bad_input_is_answered_and_logged(rig):
    import ssl

    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from protocol.messages import WEB_PROTOCOL_VERSION, WebHello, WebUploadBegin, encode_json

    ctx = ssl.create_default_context()
    ctx.check_hostname = False
    ctx.verify_mode = ssl.CERT_NONE
    uri = rig["url"].replace("https://", "wss://") + "ws"
    with connect(uri, ssl=ctx, open_timeout=60) as ws:                      # not the camera page at all
        ws.send("hello?")
        err = _recv_type(ws, "web_error")
        assert err["fatal"] and "expects the camera page" in err["message"]
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=5)
        assert ws.close_code == 4002
    with connect(uri, ssl=ctx, open_timeout=60) as ws:
        ws.send(encode_json(WebHello(WEB_PROTOCOL_VERSION, user_agent="raw test client")))
        cam = _recv_type(ws, "web_welcome")["cam"]
        ws.send('{"v":1,"type":"web_clock_request","seq":1}')          # lacks t0_local_us
        assert "lacks the field 't0_local_us'" in _recv_type(ws, "web_error")["message"]
        ws.send(b"\x00" * 10)                                          # photo bytes with no upload announced

        def begin(size: int) -> str:
            return encode_json(WebUploadBegin("s-raw", size, [64, 64], "still", 1, 1, 1))

        ws.send(begin(100))
        assert _recv_type(ws, "web_upload_state")["state"] == "go"
        ws.send(b"x" * 100)                                            # not a JPEG
        state = _recv_type(ws, "web_upload_state")
        assert state["state"] == "refused" and "not a JPEG" in state["message"], state
        ws.send(begin(10))
        assert _recv_type(ws, "web_upload_state")["state"] == "go"
        ws.send(b"y" * 20)                                             # more than announced
        state = _recv_type(ws, "web_upload_state")
        assert state["state"] == "refused" and "larger than the 10 bytes announced" in state["message"], state
    # The same page connecting again while its old connection still looks alive (a dropped Wi-Fi is
    # noticed only by the ping timeout): it keeps its id, the old connection is closed.
    with connect(uri, ssl=ctx, open_timeout=60) as first:
        first.send(encode_json(WebHello(WEB_PROTOCOL_VERSION, user_agent="raw test client")))
        welcome = _recv_type(first, "web_welcome")
        with connect(uri, ssl=ctx, open_timeout=60) as second:
            second.send(encode_json(WebHello(WEB_PROTOCOL_VERSION, welcome["cam"], welcome["token"])))
            assert _recv_type(second, "web_welcome")["cam"] == welcome["cam"]
            with pytest.raises(ConnectionClosed):
                while True:
                    first.recv(timeout=5)
            assert first.close_code == 4003
        with connect(uri, ssl=ctx, open_timeout=60) as third:                           # a wrong token gets a new id
            third.send(encode_json(WebHello(WEB_PROTOCOL_VERSION, welcome["cam"], "not-the-token")))
            assert _recv_type(third, "web_welcome")["cam"] != welcome["cam"]
    assert wait_for(lambda: f"{cam} disconnected" in web_log(rig), 5)
    log = web_log(rig)
    assert f"{welcome['cam']} connected again from" in log
    assert "did not start with web_hello" in log
    assert f"{cam}: bad message" in log and f"{cam}: binary message of 10 bytes with no upload announced" in log
    assert "upload from %s refused: the upload is not a JPEG" % cam in log
    assert not (rig["data"] / "shots" / "s-raw").exists()
    assert rig["procs"].alive("web")


@pytest.mark.unit
def test_web_messages_validate_like_every_message():
    """Tier 1 (no browser): the JSON web messages go through the protocol's validation."""
    from protocol.errors import ProtocolError
    from protocol.messages import WebClockReply, WebHello, WebUploadBegin, decode_json, encode_json

    reply = WebClockReply(3, 1_765_600_000_000_000, 1_765_600_000_000_100, 1_765_600_000_000_120)
    assert decode_json(encode_json(reply), WebClockReply) == reply
    assert 1_765_600_000_000_120 < 2**53   # microseconds since 1970 stay exact as JavaScript numbers
    bad = {
        '{"v":2,"type":"web_hello","page_version":1}': "schema version 2",
        '{"v":1,"type":"web_hello","page_version":1,"extra":1}': "unknown fields",
        '{"v":1,"type":"web_hello","page_version":1,"resume_cam":"../x"}': "invalid web_hello.resume_cam",
        '{"v":1,"type":"web_hello","page_version":NaN}': "NaN",
        '{"v":1,"type":"web_clock_reply","seq":1}': "expected a web_hello",
        '[1, 2]': "JSON object",
        '{"v":1,': "not JSON",
    }
    for text, why in bad.items():
        with pytest.raises(ProtocolError, match=why.replace("(", r"\(")):
            decode_json(text, WebHello)
    begin = '{"v":1,"type":"web_upload_begin","shot":"s1","size_bytes":0,"image_size_wh":[64,64],' \
            '"capture_mode":"still","capture_at_us":1,"frame_local_us":1,"target_local_us":1}'
    with pytest.raises(ProtocolError, match="size_bytes must be positive"):
        decode_json(begin, WebUploadBegin)
    with pytest.raises(ProtocolError, match="capture_mode"):
        decode_json(begin.replace('"still"', '"video"').replace('"size_bytes":0', '"size_bytes":5'), WebUploadBegin)
