"""The gateway's page side: one coroutine per WebSocket connection of a camera page.

Everything here runs on the gateway's event loop, which owns the ``WebCam`` state (no lock);
the JPEG check of an upload runs on a worker thread, the Zenoh side through ``Gateway``.
The browser <-> gateway messages are the ``web_*`` messages of ``protocol/messages.py``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import secrets
import time

from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed

from nodes.runtime.clocksync import burst_count
from nodes.web.cams import (BROWSER_BURST_COUNT, BROWSER_RESYNC_BURST_COUNT, Upload, WebCam, frame_from_upload,
                             validate_jpeg)
from nodes.web.gateway import Gateway
from protocol.constants import CLOCK_BURST_GAP_NS, NS_PER_MS
from protocol.errors import ProtocolError
from protocol.messages import (
    SCHEMA_VERSION,
    WEB_MAX_CLIP_BYTES,
    WEB_PAGE_MESSAGES,
    WEB_PROTOCOL_VERSION,
    WEB_UPLOAD_CHUNK_BYTES,
    WebBurst,
    WebCamera,
    WebClipBegin,
    WebClockDone,
    WebClockReply,
    WebClockRequest,
    WebError,
    WebHello,
    WebPageEvent,
    WebPreviewBegin,
    WebResult,
    WebSettingsReply,
    WebUploadBegin,
    WebUploadState,
    WebWelcome,
    decode_json,
    encode,
    encode_json,
)

HELLO_TIMEOUT_S = 10.0                      # a connection that says nothing by then is closed
BURST_CHECK_S = 0.2
CLOSE_VERSION = 4001                        # WebSocket close codes (4000-4999: the application's own)
CLOSE_PROTOCOL = 4002
CLOSE_REPLACED = 4003                       # the page connected again: its older connection is closed

log = logging.getLogger("web")


class Pages:
    """The WebSocket handler of the camera pages (``handler`` is websockets' connection handler)."""

    def __init__(self, gateway: Gateway):
        self.gw = gateway

    def _claim(self, hello: WebHello) -> tuple[WebCam, bool]:
        """The camera of this connection: the one it had (same id and token) or a new one."""
        gw = self.gw
        if hello.resume_cam and hello.token:
            c = gw.cams.get(hello.resume_cam)
            if c is not None and secrets.compare_digest(c.token, hello.token):
                # The same page again. Its old connection may not look dead yet (a dropped Wi-Fi
                # is noticed only by the ping timeout): this one replaces it.
                return c, True
            if c is None and re.fullmatch(r"web-\d{1,6}", hello.resume_cam):
                # The gateway restarted: keep the page's id (calibrations are keyed by it).
                c = gw.cams[hello.resume_cam] = WebCam(hello.resume_cam, hello.token)
                gw.next_index = max(gw.next_index, int(hello.resume_cam[4:]) + 1)
                return c, True
        while f"web-{gw.next_index}" in gw.cams:
            gw.next_index += 1
        c = WebCam(f"web-{gw.next_index}", secrets.token_urlsafe(18))
        gw.next_index += 1
        gw.cams[c.cam] = c
        return c, False

    async def handler(self, ws: ServerConnection) -> None:
        gw = self.gw
        peer = "%s:%s" % ws.remote_address[:2] if ws.remote_address else "?"
        try:
            first = await asyncio.wait_for(ws.recv(), HELLO_TIMEOUT_S)
        except (asyncio.TimeoutError, ConnectionClosed):
            log.warning("connection from %s said nothing within %.0f s: closed", peer, HELLO_TIMEOUT_S)
            await ws.close(CLOSE_PROTOCOL, "no hello")
            return
        hello = await self._check_hello(ws, peer, first)
        if hello is None:
            return
        c, resumed = self._claim(hello)
        old, old_peer = c.ws, c.peer
        c.new_connection(ws, peer, hello.user_agent)
        if old is not None:
            log.warning("%s connected again from %s: its older connection from %s is closed", c.cam, peer, old_peer)
            asyncio.get_running_loop().create_task(old.close(CLOSE_REPLACED, "replaced by a newer connection of this page"))
        log.info("%s %s from %s (%s)", c.cam, "reconnected" if resumed else "connected", peer,
                 hello.user_agent[:120] or "no user agent")
        cfg = gw.config
        await ws.send(encode_json(WebWelcome(
            c.cam, c.token, gw.node_id, cfg.rig, [cfg.width, cfg.height], cfg.capture, cfg.jpeg_quality,
            cfg.max_width, WEB_UPLOAD_CHUNK_BYTES, gw.max_upload_bytes)))
        await ws.send(encode_json(gw.rig_msg()))
        for shot in hello.pending:
            state = self._upload_state(c, shot)
            if state is not None:
                await ws.send(encode_json(state))
        last = [s for s in c.shoots if s in gw.results]
        if last:
            await ws.send(encode_json(WebResult(last[-1], gw.results[last[-1]])))
        burst_task = asyncio.create_task(self._burst_scheduler(c, ws))
        try:
            async for raw in ws:
                t_recv_ns = gw.host_now_ns()  # t1 of a clock request: stamped before anything else
                if isinstance(raw, bytes):
                    await self._on_chunk(c, ws, raw)
                    continue
                try:
                    msg = decode_json(raw, WEB_PAGE_MESSAGES)
                except ProtocolError as exc:
                    gw.counters["bad_messages"] = gw.counters.get("bad_messages", 0) + 1
                    log.warning("%s: bad message (%d chars): %s", c.cam, len(raw), exc)
                    await ws.send(encode_json(WebError("bad-message", f"the gateway could not read a message: {exc}")))
                    continue
                await self._dispatch(c, ws, msg, t_recv_ns)
        except ConnectionClosed:
            pass
        finally:
            burst_task.cancel()
            self._closed(c, ws)

    def _upload_state(self, c: WebCam, shot: str) -> WebUploadState | None:
        """What the gateway knows of a photo the page still holds (None: nothing)."""
        if shot in c.stored:
            return WebUploadState(shot, "stored", "stored at the host")
        if shot in c.pending or self.gw.clips.holds(c, shot):
            return WebUploadState(shot, "received", "at the gateway, waiting for the host")
        if shot in c.refused:
            return WebUploadState(shot, "refused", f"the host refused the photo: {c.refused[shot]}")
        return None

    async def _check_hello(self, ws: ServerConnection, peer: str, first) -> WebHello | None:
        body = None
        if isinstance(first, str):
            try:
                body = json.loads(first)
            except json.JSONDecodeError:
                body = None
        if not isinstance(body, dict) or body.get("type") != "web_hello":
            log.warning("connection from %s did not start with web_hello: closed", peer)
            await ws.send(encode_json(WebError("protocol", "this is the freezeframe camera WebSocket; it expects "
                                                            "the camera page's hello", True)))
            await ws.close(CLOSE_PROTOCOL, "expected web_hello")
            return None
        version, schema = body.get("page_version"), body.get("v")
        if version != WEB_PROTOCOL_VERSION or schema != SCHEMA_VERSION:
            ua = body.get("user_agent", "") if isinstance(body.get("user_agent"), str) else ""
            log.warning("refused a page of another version from %s: page protocol %r (schema %r), the gateway "
                        "speaks %d (schema %d); the page was told to reload (%s)", peer, version, schema,
                        WEB_PROTOCOL_VERSION, SCHEMA_VERSION, ua[:80])
            text = (f"This page is from another freezeframe version (page protocol {version}, the gateway speaks "
                    f"{WEB_PROTOCOL_VERSION}). Reload the page to get the current one.")
            await ws.send(encode_json(WebError("version", text, True)))
            await ws.close(CLOSE_VERSION, f"page version {version} is not {WEB_PROTOCOL_VERSION}: reload the page")
            return None
        try:
            return decode_json(first, WebHello)
        except ProtocolError as exc:
            log.warning("bad hello from %s: %s", peer, exc)
            await ws.send(encode_json(WebError("protocol", f"the gateway could not read the page's hello: {exc}",
                                               True)))
            await ws.close(CLOSE_PROTOCOL, "bad hello")
            return None

    async def _burst_scheduler(self, c: WebCam, ws: ServerConnection) -> None:
        while True:
            await asyncio.sleep(BURST_CHECK_S)
            if self.gw.rig_up and c.camera_ok and c.ws is ws and time.monotonic() >= c.next_burst_mono:
                c.next_burst_mono = time.monotonic() + self.gw.config.resync_s
                count = burst_count(len(c.estimator.samples), BROWSER_BURST_COUNT, BROWSER_RESYNC_BURST_COUNT)
                await ws.send(encode_json(WebBurst(count, CLOCK_BURST_GAP_NS / NS_PER_MS)))

    async def _dispatch(self, c: WebCam, ws: ServerConnection, msg, t_recv_ns: int | None) -> None:
        gw = self.gw
        if isinstance(msg, WebClockRequest):
            if t_recv_ns is None:
                return  # not synced to a host: the page counts the exchange lost
            t1 = t_recv_ns // 1000
            t2 = gw.host_now_ns() // 1000
            c.exchanges[msg.seq] = (msg.t0_local_us, t1, t2)
            if len(c.exchanges) > 256:
                for k in sorted(c.exchanges)[:128]:
                    c.exchanges.pop(k, None)
            await ws.send(encode_json(WebClockReply(msg.seq, msg.t0_local_us, t1, t2)))
        elif isinstance(msg, WebClockDone):
            ex = c.exchanges.pop(msg.seq, None)
            if ex is not None:
                t0, t1, t2 = ex
                if c.estimator.add_exchange(t0 * 1000, t1 * 1000, t2 * 1000, msg.t3_local_us * 1000):
                    log.warning("%s: the browser's clock stepped: re-synchronising", c.cam)
            if msg.burst_end:
                sync = gw.report(c)
                if sync is not None:
                    await ws.send(encode_json(sync))
                    gw.forward_missed(c)
                    if not c.sync_logged:
                        c.sync_logged = True
                        log.info("%s synchronised: offset %+.3f ms +/- %.3f ms, delay %.3f ms, %d samples", c.cam,
                                 sync.host_from_local_us / 1000, sync.uncertainty_us / 1000, sync.delay_us / 1000,
                                 sync.samples)
        elif isinstance(msg, WebCamera):
            c.camera_ok = msg.ok
            c.size_wh = list(msg.size_wh)
            c.next_burst_mono = 0.0
            if msg.ok:
                gw.declare(c)
                gw.controls.camera_ready(c)
                log.info("%s: camera %s %s, a camera of the rig", c.cam, msg.label or "(no label)",
                         "x".join(map(str, msg.size_wh)))
            else:
                gw.undeclare(c)
                log.error("%s: no camera on the page: %s", c.cam, msg.error)
        elif isinstance(msg, WebPageEvent):
            level = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}[msg.level]
            log.log(level, "%s page says (%s): %s", c.cam, msg.code, msg.message)
        elif isinstance(msg, (WebUploadBegin, WebClipBegin)):
            await ws.send(encode_json(self._upload_begin(c, msg)))
        elif isinstance(msg, WebPreviewBegin):
            gw.controls.preview_begin(c, msg)
        elif isinstance(msg, WebSettingsReply):
            gw.controls.settings_reply(c, msg)

    def _upload_begin(self, c: WebCam, msg: WebUploadBegin | WebClipBegin) -> WebUploadState:
        clip = isinstance(msg, WebClipBegin)
        limit = WEB_MAX_CLIP_BYTES if clip else self.gw.max_upload_bytes
        if msg.shot in c.stored or msg.shot in c.pending or self.gw.clips.holds(c, msg.shot):
            return self._upload_state(c, msg.shot)
        if msg.size_bytes > limit:
            text = (f"the {'clip' if clip else 'photo'} is {msg.size_bytes / 2**20:.1f} MiB, over the gateway's limit "
                    f"of {limit / 2**20:.1f} MiB: lower the resolution or "
                    f"{'shorten the window' if clip else 'raise --max-upload-mb'}")
            log.error("shot %s: upload from %s refused: %s", msg.shot, c.cam, text)
            c.refused[msg.shot] = text
            return WebUploadState(msg.shot, "refused", text)
        if c.upload is not None:
            text = f"an upload of shot {c.upload.begin.shot} is still in progress"
            log.error("shot %s: upload from %s refused: %s", msg.shot, c.cam, text)
            return WebUploadState(msg.shot, "refused", text)
        c.upload = Upload(msg, begin_host_ns=self.gw.host_now_ns() or 0)
        return WebUploadState(msg.shot, "go", "", 0)

    async def _on_chunk(self, c: WebCam, ws: ServerConnection, data: bytes) -> None:
        if c.preview_begin is not None:  # a thumbnail for the console (the page sends none mid-upload)
            self.gw.controls.preview_data(c, data)
            return
        up = c.upload
        if up is None:
            log.warning("%s: binary message of %d bytes with no upload announced: dropped", c.cam, len(data))
            return
        up.buf += data
        got, want = len(up.buf), up.begin.size_bytes
        if got < want:
            return
        c.upload = None
        if got > want:
            text = f"the upload is larger than the {want} bytes announced: discarded"
            log.error("shot %s: upload from %s refused: %s", up.begin.shot, c.cam, text)
            await ws.send(encode_json(WebUploadState(up.begin.shot, "refused", text, got)))
            return
        jpeg = bytes(up.buf)
        if isinstance(up.begin, WebClipBegin):
            await self.gw.clips.received(c, ws, up, jpeg)
            return
        try:
            size_wh = await asyncio.to_thread(validate_jpeg, jpeg, up.begin.image_size_wh)  # a full decode
            gateway = self.gw.sync.latest() if self.gw.sync is not None else None
            frame = frame_from_upload(c, up.begin, jpeg, size_wh, gateway, self.gw.node_id)
            encode(frame)  # the Frame's own checks (size) before anything is published
        except ProtocolError as exc:
            log.error("shot %s: upload from %s refused: %s", up.begin.shot, c.cam, exc)
            await ws.send(encode_json(WebUploadState(up.begin.shot, "refused", str(exc), got)))
            return
        c.pending[frame.shot] = frame
        log.info("shot %s: photo of %s received (%d bytes, %s, residual %.3f ms, +/- %.3f ms)", frame.shot, c.cam,
                 got, frame.capture_mode, frame.residual_ns / 1e6, frame.offset_uncertainty_ns / 1e6)
        await ws.send(encode_json(WebUploadState(frame.shot, "received", "at the gateway, sent to the host", got)))
        self.gw.publish_frame(c, frame.shot)

    def _closed(self, c: WebCam, ws: ServerConnection) -> None:
        code, reason = ws.close_code, ws.close_reason
        if c.ws is not ws:
            return
        up, c.upload = c.upload, None
        c.ws = None
        c.camera_ok = False
        self.gw.undeclare(c)
        if up is not None:
            log.warning("shot %s: %s's connection closed mid-upload (%d of %d bytes received): the partial photo is "
                        "discarded; the page sends it again after reconnecting", up.begin.shot, c.cam, len(up.buf),
                        up.begin.size_bytes)
        log.info("%s disconnected (close %s%s)", c.cam, code, f" {reason}" if reason else "")
