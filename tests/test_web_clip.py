"""Browser cameras record clips (docs/clips.md "Browser cameras"): a host and the web gateway in this
process (Zenoh over loopback), headless Chromium with two camera pages on the fake camera that plays
test_web's code video (each frame carries its index), one page with requestVideoFrameCallback and
one without (its fallback: performance.now() at the grab). One clip shot, the first send of the
second page's chunks lost on the way (the gateway sends them again); the host stores each page's
clips/<cam>/<n>.jpg + clips/<cam>.json and frames/<cam>.jpg. Tier 1 beside it: the
gateway's pure steps from a page's clip upload to the rig's ClipChunk, and the message's checks.
"""

from __future__ import annotations

import contextlib
import json
import os
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from websockets.asyncio.server import serve

from nodes.host import Host, HostConfig
from nodes.host.clips import ClipStore
from nodes.runtime import Node
from nodes.runtime.procs import free_port, wait_for
from nodes.shoot import capture_settings
from nodes.web import WebConfig, tls_context
from nodes.web.cams import WebCam
from nodes.web.clipupload import check_frames, chunks_from_clip, split_frames
from nodes.web.gateway import Gateway
from nodes.web.https import http_response
from nodes.web.pages import Pages
from pipeline.clips import read_clips
from protocol.clock import ClockEstimate
from protocol.constants import NS_PER_S
from protocol.errors import ProtocolError
from protocol.messages import (
    WEB_UPLOAD_CHUNK_BYTES,
    ClipChunk,
    ClockReport,
    Shoot,
    ShootRequest,
    WebClipBegin,
    decode,
    decode_json,
    encode_json,
)
from tests.test_web import (
    VIDEO_FRAMES,
    VIDEO_WH,
    _skip_reason,
    chrome,
    read_code,
    write_code_video,
)
from tests.test_web import Pages as BrowserPages

RIG = "webclip"
BEFORE_S = AFTER_S = 1.0              # the default window
FAKE_PERIOD_NS = NS_PER_S // 30       # the code video's rate (F30:1)
NO_FRAME_CALLBACK = "delete HTMLVideoElement.prototype.requestVideoFrameCallback;"


class LossyLink:
    """The host's clip subscription, losing the first send of every chunk of the cameras in ``lose``
    (the gateway must send them again); ``seen``: (cam, chunk, attempt) of each chunk that came."""

    def __init__(self, store: ClipStore):
        self.store, self.lose, self.seen = store, set(), []

    def on_clip(self, payload: bytes, key: str) -> None:
        msg = decode(payload, ClipChunk)
        self.seen.append((msg.cam, msg.chunk, msg.attempt))
        if msg.cam in self.lose and msg.attempt == 1:
            return
        self.store.on_clip(payload, key)


@contextlib.contextmanager
def host_node(endpoint: str, data: Path):
    """A host on a router session with what the clip path needs: clock, presence, sync, frames, clips
    (through a ``LossyLink``). Yields (host, link)."""
    cfg = HostConfig(rig=RIG, mode="router", listen=(endpoint,), node_id="host", data=str(data),
                     frame_timeout_s=20.0, min_free_mb=0.0)
    with Node(cfg, "host", "host") as node:
        host = Host(node, cfg)
        link = LossyLink(ClipStore(host))
        try:
            yield _wire_host(node, host, link), link
        finally:
            host.close()


def _wire_host(node: Node, host: Host, link: LossyLink) -> Host:
    keys = node.keys
    node.queryable(keys.clock, host.on_clock_query)
    node.watch_liveliness(f"{keys.root}/alive/**", host.on_alive)
    node.subscribe(keys.shoot_request, host.on_shoot_request, ShootRequest)
    node.subscribe(keys.frame_all, host.on_frame, raw=True)
    node.subscribe(keys.clip_all, link.on_clip, raw=True)
    node.subscribe(keys.sync_all, host.on_sync_report, ClockReport)
    node.announce()  # alive/host/host: the gateway tells its pages the rig is up
    return host


@contextlib.contextmanager
def gateway_node(endpoint: str, data: Path, port: int):
    """The web gateway (``freezeframe web --capture clip``) serving the camera page on 127.0.0.1:port."""
    cfg = WebConfig(rig=RIG, mode="client", connect=(endpoint,), node_id="gw", data=str(data), host="127.0.0.1",
                    port=port, no_qr=True, resync_s=2.0, capture="clip")
    gw = Gateway(cfg, data, "gw")
    pages = Pages(gw)
    ctx, _ = tls_context(cfg, data, "127.0.0.1")
    gw.server.start(lambda: serve(pages.handler, "127.0.0.1", port, ssl=ctx, compression=None,
                                  process_request=lambda conn, req: http_response(conn, req, gw.static_dir,
                                                                                  gw.results_dir),
                                  max_size=WEB_UPLOAD_CHUNK_BYTES + 64 * 1024), "the camera page")
    try:
        with Node(cfg, "web", "gw") as node:
            gw.attach(node)
            node.announce()
            try:
                yield gw
            finally:
                gw.detach()
    finally:
        gw.server.stop()


@contextlib.contextmanager
def browser(video: Path):
    driver = chrome(["--use-fake-ui-for-media-stream", f"--use-file-for-fake-video-capture={video}"])
    try:
        yield driver
    finally:
        driver.quit()


@pytest.mark.process   # the browser is a process of its own; host and gateway run here
def test_browser_cameras_record_a_clip(tmp_path):
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    data = tmp_path / "data"
    video = tmp_path / "code.y4m"
    write_code_video(video)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    with host_node(endpoint, data) as (host, link), gateway_node(endpoint, tmp_path / "gw", port), browser(video) as driver:
        pages = BrowserPages(driver, tmp_path)
        pages.open("rvfc", f"https://127.0.0.1:{port}/")
        pages.open("grab", f"https://127.0.0.1:{port}/", before_load=NO_FRAME_CALLBACK)
        cams = {}
        for name in ("rvfc", "grab"):
            assert pages.wait_state(name, "synchronised", 60), pages.ff(name)
            cams[name] = pages.ff(name)["cam"]
        link.lose.add(cams["grab"])  # its clip's first send is lost: the gateway's resend (1 s) delivers it
        assert wait_for(lambda: all(c in host.sync for c in cams.values()), 20), (host.cameras, host.sync)
        # a full ring (its 2 s) on both pages before the trigger
        assert wait_for(lambda: all(pages.js(n, "return freezeframe.ring.frames.length") >= 50 for n in cams), 20), \
            {n: pages.js(n, "return [freezeframe.ring.frames.length, freezeframe.ring.skipped]") for n in cams}
        # no look at the pages from here until the clips are in: selenium switching windows stalls
        # the other page's frames, so the before-window is recorded untouched first
        time.sleep(BEFORE_S + 0.5)
        s = host.shoot(request_id="clip1", settings=capture_settings("clip", BEFORE_S, AFTER_S))
        assert s is not None and sorted(s.expected) == sorted(cams.values())
        assert wait_for(lambda: set(cams.values()) <= set(s.delivered), 40), (s.delivered, s.rejected)
        for name in cams:
            assert pages.wait_state(name, "uploaded", 10), pages.ff(name)
            assert "recording the clip" in pages.ff(name)["history"], pages.ff(name)
        pages.shot("rvfc", "clip-uploaded")

        # the lost first sends: each chunk of that clip came again (attempt 2) and the clip is whole
        lost = {(k, a) for c, k, a in link.seen if c == cams["grab"]}
        assert {a for _, a in lost} >= {1, 2} and {k for k, a in lost if a == 1} == {k for k, a in lost if a == 2}, lost
        assert all(a == 1 for c, _, a in link.seen if c == cams["rvfc"]), link.seen
        clips = read_clips(s.folder)
        figures = {}
        for name, cam in cams.items():
            rec = clips[cam]
            frames = rec["frames"]
            t = np.array([f["frame_host_ns"] for f in frames], np.int64)
            unc = np.array([f["uncertainty_ns"] for f in frames], np.int64)
            web = [f["extra"]["web"] for f in frames]
            page = rec["clip_extra"]["page"]
            sigma3 = 3 * int(unc.max())
            # in order, none repeated or dropped, each inside the window (the page cut it with the
            # offset it had; the gateway stamps each frame with the estimate at that frame: 3 sigma);
            # a frame the page missed (a busy main thread) is a gap, which the host names and keeps
            assert np.all(np.diff(t) > 0) and not rec["dropped"], rec["dropped"]
            assert all(r.endswith(tuple("0123456789")) and "gap(s) kept" in r for r in rec["repairs"]), rec["repairs"]
            assert t[0] >= s.capture_at_ns - int(BEFORE_S * NS_PER_S) - sigma3, (t[0] - s.capture_at_ns) / 1e6
            assert t[-1] <= s.capture_at_ns + int(AFTER_S * NS_PER_S) + sigma3, (t[-1] - s.capture_at_ns) / 1e6
            # the frame nearest the trigger: within half the stream's period of it, plus its 3 sigma
            # (half the spacing of the two frames around the trigger where the page missed frames there)
            ev = s.folder.read_frame_evidence(cam)
            n0 = ev["extra"]["clip"]["n"]
            assert ev["capture_mode"] == "clip" and ev["frame_host_ns"] == t[n0] and ev["image_size_wh"] == list(VIDEO_WH)
            k = int(np.searchsorted(t, s.capture_at_ns))
            assert 0 < k < len(t), "the clip does not hold frames on both sides of the trigger"
            around_ns = max(FAKE_PERIOD_NS, int(t[k] - t[k - 1]))
            assert abs(t[n0] - s.capture_at_ns) <= around_ns // 2 + 3 * unc[n0], (t[n0] - s.capture_at_ns) / 1e6
            assert read_code(s.folder.frame_jpg(cam)) is not None, f"{cam}: frames/{cam}.jpg is not a frame of the video"
            # host time against the truth: on loopback the host's clock is this machine's wall clock,
            # so Date.now() - performance clock is the page's true offset (Date.now ticks each 1 ms)
            err_ns = rec["host_from_local_ns"] - page["wall_minus_perf_us"] * 1000
            assert abs(err_ns) <= 3 * ev["offset_uncertainty_ns"] + 1_000_000, (err_ns, ev["offset_uncertainty_ns"])
            # each stamp is its frame's: the frames' own indices (the code video's, mod its length)
            codes = [read_code(s.folder.clip_frame(cam, f["n"])) for f in frames]
            assert None not in codes, codes
            step_codes = np.diff(codes) % VIDEO_FRAMES
            spacing_ms = np.diff(t) / 1e6
            if name == "rvfc":
                # captureTime: each frame once (its picture moves on at every step; the fake camera
                # shows the file's first frame twice when it loops), in order; a frame the loaded
                # page or the fake camera dropped is a step of more (presentedFrames may not count it)
                assert all(w["stamp_source"] == "captureTime" for w in web), {w["stamp_source"] for w in web}
                looped = np.array(codes[1:]) == 0
                assert np.all((step_codes >= 1) | looped), list(zip(codes[1:], step_codes))
                assert np.all(step_codes < VIDEO_FRAMES // 2), list(step_codes)
            else:
                # the grab: performance.now() on a timer at the stream's rate, so a frame may repeat
                # (step 0) or be missed; said so in the clip's evidence; the pictures still in order
                assert all(w["stamp_source"] == "performance.now" for w in web)
                assert "no requestVideoFrameCallback" in page["stamp"]
                assert np.all(step_codes < VIDEO_FRAMES // 2), list(step_codes)
            times = pages.js(name, f"return freezeframe.uploadTimes[{json.dumps(s.shot)}]")
            figures[cam] = {
                "page": name, "frames": len(frames), "window_frames": (BEFORE_S + AFTER_S) * NS_PER_S / FAKE_PERIOD_NS,
                "spacing_ms_median": float(np.median(spacing_ms)), "spacing_ms_max": float(spacing_ms.max()),
                "first_ms": (t[0] - s.capture_at_ns) / 1e6, "last_ms": (t[-1] - s.capture_at_ns) / 1e6,
                "nearest_ms": (t[n0] - s.capture_at_ns) / 1e6, "around_trigger_ms": around_ns / 1e6, "uncertainty_ms_max": unc.max() / 1e6,
                "offset_error_ms": err_ns / 1e6, "bytes": rec["clip_extra"]["bytes"],
                "gaps": len(rec["gaps"]), "skipped_busy": page["skipped_busy"],
                "presented_steps": sorted(set(np.diff([w.get("presented_frames", 0) for w in web]).tolist())), "encode_ms_median": page["encode_ms_median"],
                "page_to_gateway_s": (times["received_ms"] - times["begin_ms"]) / 1e3,
                "gateway_to_stored_s": (times["stored_ms"] - times["received_ms"]) / 1e3,  # grab: + a resend
                "window_end_to_gateway_s": (rec["clip_extra"]["received_host_ns"] - s.capture_at_ns
                                            - int(AFTER_S * NS_PER_S)) / 1e9,
            }
        print("\n" + json.dumps(figures, indent=1))
        target = os.environ.get("FF_WEB_SHOTS")
        if target:
            Path(target).mkdir(parents=True, exist_ok=True)
            (Path(target) / "clip_figures.json").write_text(json.dumps(figures, indent=1))
        assert statistics.median(f["spacing_ms_median"] for f in figures.values()) == pytest.approx(
            FAKE_PERIOD_NS / 1e6, rel=0.1)


@pytest.mark.unit
def test_convention_a_clip_frame_is_its_stamp_plus_the_browser_estimate_at_it():
    """host = browser local + host_from_local, each frame at its own stamp; its uncertainty the
    browser's, the gateway's and the stamp's in quadrature; the shot's window; chunked as a camera's."""
    host_from_local_ns, rtt_ns = 5 * NS_PER_S + 123_456, 400_000
    c = WebCam("web-1", "token", user_agent="test")
    for k in range(8):                     # symmetric exchanges: the estimate is the true offset
        t0 = 1_000 * NS_PER_S + k * 15_000_000
        t1 = t0 + rtt_ns // 2 + host_from_local_ns
        c.estimator.add_exchange(t0, t1, t1, t0 + rtt_ns)
    capture_local_us = 1_001 * 1_000_000
    capture_at_ns = capture_local_us * 1000 + host_from_local_ns
    shoot = Shoot("s1", capture_at_ns, capture_at_ns + 9 * NS_PER_S, ["web-1"],
                  capture_settings("clip", 0.5, 0.25))
    locals_us = [capture_local_us - 33_333, capture_local_us, capture_local_us + 33_334]
    jpegs = [b"\xff\xd8\xff" + bytes([i]) * 10 for i in range(3)]
    begin = WebClipBegin("s1", sum(map(len, jpegs)), [64, 48], capture_at_ns // 1000, host_from_local_ns // 1000,
                         1.0, 1.0, locals_us, [len(j) for j in jpegs], ["captureTime", "captureTime", "performance.now"],
                         [0, 0, 33_333], [7, 8, 9], evidence={"stamp": "requestVideoFrameCallback"})
    assert split_frames(b"".join(jpegs), begin.frame_bytes) == jpegs
    gateway = ClockEstimate(host_from_local_ns=0.0, uncertainty_ns=300_000.0, asymmetry_bound_ns=0.0,
                            host_from_local_drift_ppm=0.0, drift_uncertainty_ppm=0.0, delay_ns=0.0, max_delay_ns=0.0,
                            samples=8, used=8)
    chunks = chunks_from_clip(c, begin, jpegs, shoot, gateway, "gw", 11, 22)
    assert list(chunks) == [0]
    ch = chunks[0]
    est = c.estimator.estimate(capture_local_us * 1000)
    assert ch.frame_host_ns == [us * 1000 + host_from_local_ns for us in locals_us]
    assert ch.uncertainty_ns[0] == int(np.hypot(est.uncertainty_ns, 300_000))
    assert ch.uncertainty_ns[2] == int(np.sqrt(est.uncertainty_ns ** 2 + 300_000 ** 2 + 33_333_000 ** 2))
    # the shot's window (0.5 s / 0.25 s), not the page's 1 s / 1 s
    assert (ch.window_start_ns, ch.window_end_ns) == (capture_at_ns - NS_PER_S // 2, capture_at_ns + NS_PER_S // 4)
    assert ch.host_from_local_ns == host_from_local_ns and ch.cam == "web-1" and ch.n_frames == 3
    assert ch.extra[2]["web"]["stamp_source"] == "performance.now" and ch.extra[1]["web"]["presented_frames"] == 8
    assert ch.clip_extra["frame_period_ns"] == 33_333_500 and ch.clip_extra["cut_host_ns"] == 11  # median step
    with pytest.raises(ProtocolError, match="clip frame 0: the JPEG does not decode"):
        check_frames(jpegs, [64, 48])
    real = [cv2.imencode(".jpg", np.full((h, w, 3), 90, np.uint8))[1].tobytes() for w, h in ((64, 48), (64, 48), (72, 48))]
    check_frames(real[:2], [64, 48])
    with pytest.raises(ProtocolError, match="clip frame 2: about 72x48 px, not 64x48"):
        check_frames(real, [64, 48])
    # the page's message is checked as every message
    text = encode_json(begin)
    assert decode_json(text, WebClipBegin) == begin
    for bad, why in ((text.replace('"frame_bytes":[13,13,13]', '"frame_bytes":[13,13,12]'), "add up to size_bytes"),
                     (text.replace('"performance.now"', '"Date.now"'), "stamp_source"),
                     (text.replace('"stamp_uncertainty_us":[0,0,33333]', '"stamp_uncertainty_us":[0,0]'),
                      "3 frames but 2 stamp_uncertainty_us"),
                     (text.replace('"clip_before_s":1.0', '"clip_before_s":9.5'), "must span at most")):
        with pytest.raises(ProtocolError, match=why):
            decode_json(bad, WebClipBegin)
