"""The gateway's rig side: its browser cameras as cameras of the rig over Zenoh.

The event loop owns every ``WebCam`` and the gateway's state, so nothing needs a lock: Zenoh
callbacks and the clock thread hand their work to the loop (``_soon``), and the loop hands its
Zenoh calls (publish, liveliness tokens) to one rig thread (``_rig_call``), in order, so a
blocking put never stalls the pages.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from importlib import resources
from pathlib import Path

from websockets.exceptions import ConnectionClosed

from nodes.clip import clip_window_s
from nodes.runtime import Node
from nodes.runtime.clocksync import HostClockSync
from nodes.web.camctl import BrowserControls
from nodes.web.cams import WebCam, browser_sync
from nodes.web.clipupload import WebClips
from nodes.web.https import LoopThread
from protocol.clock import SystemClock
from protocol.constants import CAMERA_RESEND_PERIOD_NS, NS_PER_MS
from protocol.messages import (
    WEB_CAPTURE_MODES,
    WEB_MAX_UPLOAD_BYTES,
    Frame,
    FrameAck,
    Result,
    Shoot,
    WebResult,
    WebRig,
    WebShoot,
    WebSync,
    WebUploadState,
    encode_json,
)
from viewsynth.camera import write_atomic

MISSED_TRIGGER_MARGIN_NS = 50 * NS_PER_MS   # a trigger missed while reconnecting is sent if still this far ahead
RESEND_CHECK_S = 0.25

log = logging.getLogger("web")


class Gateway:
    """The gateway's state (``config`` a ``WebConfig``); ``server`` runs its event loop."""

    def __init__(self, config, data_dir: Path, node_id: str, clock=None):
        self.config = config
        self.data_dir = data_dir
        self.results_dir = data_dir / "web" / "results"
        self.node_id = node_id
        self.clock = clock or SystemClock()
        self.cams: dict[str, WebCam] = {}
        self.next_index = 1
        self.node: Node | None = None
        self.sync: HostClockSync | None = None
        self.hosts: set[str] = set()
        self.rig_up = False
        self.results: dict[str, str] = {}      # shot -> video url
        self.max_upload_bytes = min(WEB_MAX_UPLOAD_BYTES, int(config.max_upload_mb * 2**20))
        self.static_dir = resources.files("web")
        self.counters: dict[str, int] = {}
        self.server = LoopThread()
        self._rig = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rig")
        self._tokens: dict[str, object] = {}   # cam -> liveliness token; the rig thread's alone
        self._resend: asyncio.Task | None = None
        self.controls = BrowserControls(self)      # the console's previews and settings for the browser cameras
        self.clips = WebClips(self)                # the browser cameras' clips, until the host holds them

    # -- threads and the loop -----------------------------------------------------------
    def _soon(self, fn, *args) -> None:
        """From any thread: run ``fn(*args)`` on the loop."""
        loop = self.server.loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(fn, *args)

    def _rig_call(self, fn, *args) -> asyncio.Future:
        """On the loop: ``fn(*args)`` (a Zenoh call) on the rig thread, after those asked before."""
        return self.server.loop.run_in_executor(self._rig, fn, *args)

    def host_now_ns(self) -> int | None:
        """The host's time now by the gateway's estimate, or None before it is synced."""
        sync = self.sync
        return None if sync is None else sync.host_now_ns()

    def send(self, ws, msg) -> None:
        """On the loop: send ``msg`` to a page without waiting (a closed page is skipped)."""
        if ws is None:
            return
        text = encode_json(msg)

        async def send():
            try:
                await ws.send(text)
            except ConnectionClosed:
                pass

        self.server.loop.create_task(send())

    def broadcast(self, msg) -> None:
        for c in self.cams.values():
            self.send(c.ws, msg)

    # -- rig state ------------------------------------------------------------------------
    def update_rig_state(self) -> None:
        sync = self.sync
        up = self.node is not None and bool(self.hosts) and sync is not None and sync.latest() is not None
        changed = up != self.rig_up
        self.rig_up = up
        if changed and up:
            for c in self.cams.values():
                c.next_burst_mono = 0.0  # sync every page now
        if changed:
            log.info("rig %s", "up: the gateway is synchronised to the host" if up else "down: waiting for the host")
            self.broadcast(self.rig_msg())

    def rig_msg(self) -> WebRig:
        if self.rig_up:
            return WebRig(True, f"rig {self.config.rig}: host reachable, gateway synchronised")
        if self.node is None:
            where = ", ".join(self.config.connect) or "the default address"
            return WebRig(False, f"waiting for the rig: no router at {where}")
        if not self.hosts:
            return WebRig(False, f"waiting for the rig: the host of rig {self.config.rig} is not running")
        return WebRig(False, "waiting for the rig: synchronising the gateway's clock with the host")

    def attach(self, node: Node) -> None:
        """(Main thread) The gateway reached the rig's router: subscribe, then re-announce the
        connected cameras and start syncing."""
        keys = node.keys
        node.watch_liveliness(keys.alive_all("host"), lambda k, alive: self._soon(self._on_host_alive, k, alive))
        node.subscribe(keys.shoot, lambda m, k: self._soon(self.on_shoot, m), Shoot)
        node.subscribe(f"{keys.root}/shot/*/ack/*", lambda m, k: self._soon(self.on_ack, m), FrameAck)
        node.subscribe(keys.result_all, lambda m, k: self._soon(self.on_result, m), Result)
        self.controls.attach(node)
        self.clips.attach(node)
        sync = HostClockSync(node, self.clock)
        asyncio.run_coroutine_threadsafe(self._attached(node, sync), self.server.loop).result(10)
        threading.Thread(target=sync.run, args=(self.config.resync_s, lambda: self._soon(self.update_rig_state)),
                         daemon=True, name="gateway-sync").start()

    async def _attached(self, node: Node, sync: HostClockSync) -> None:
        self.node, self.sync = node, sync
        for c in self.cams.values():
            if c.ws is not None and c.camera_ok:
                self.declare(c)
        self._resend = asyncio.get_running_loop().create_task(self._resend_loop())
        self.update_rig_state()

    def detach(self) -> None:
        """(Main thread) Before the session closes: every token undeclared, the rig thread idle."""
        asyncio.run_coroutine_threadsafe(self._detached(), self.server.loop).result(15)

    async def _detached(self) -> None:
        for c in self.cams.values():
            self.undeclare(c)
        if self._resend is not None:
            self._resend.cancel()
        self.clips.detach()
        self.node = None
        self.sync = None
        self.hosts.clear()
        self.update_rig_state()
        await self._rig_call(lambda: None)  # the calls asked before have run

    def _on_host_alive(self, key: str, alive: bool) -> None:
        host = key.rsplit("/", 1)[-1]
        (self.hosts.add if alive else self.hosts.discard)(host)
        log.info("host %s %s", host, "is up" if alive else "left")
        if alive:
            self.clips.host_back()
        self.update_rig_state()

    # -- liveliness of the browser cameras (tokens live on the rig thread) -------------------
    def declare(self, c: WebCam) -> None:
        if self.node is not None and not c.announced:
            c.announced = True
            self._rig_call(self._declare_token, self.node, c.cam)

    def undeclare(self, c: WebCam) -> None:
        if c.announced:
            c.announced = False
            self._rig_call(self._undeclare_token, c.cam)

    def _declare_token(self, node: Node, cam: str) -> None:
        if cam not in self._tokens and node.session is not None:
            self._tokens[cam] = node.session.liveliness().declare_token(node.keys.alive("camera", cam))

    def _undeclare_token(self, cam: str) -> None:
        token = self._tokens.pop(cam, None)
        if token is not None:
            try:
                token.undeclare()
            except Exception as exc:  # zenoh.ZError when the session is already closed
                log.debug("undeclare %s: %s", cam, exc)

    # -- triggers -------------------------------------------------------------------------
    def forward_shoot(self, c: WebCam, msg: Shoot) -> None:
        """Send ``msg`` to the page as a web_shoot, with the offset to apply at the instant."""
        c.shoots[msg.shot] = msg
        c.missed.pop(msg.shot, None)
        # the offset at the instant (drift included), found on the browser's clock
        offset_ns = c.estimator.local_from_host_ns(msg.capture_at_ns)[1].host_from_local_ns
        capture = msg.settings.get("capture_mode", self.config.capture)
        if capture not in WEB_CAPTURE_MODES:
            capture = self.config.capture
        self.send(c.ws, WebShoot(msg.shot, msg.capture_at_ns // 1000, msg.deadline_ns // 1000,
                                 int(round(offset_ns / 1000)), capture,
                                 int(msg.settings.get("jpeg_quality", self.config.jpeg_quality)),
                                 int(msg.settings.get("max_width", self.config.max_width)),
                                 *clip_window_s(msg.settings)))

    def on_shoot(self, msg: Shoot) -> None:
        concerned = [c for c in self.cams.values() if (c.cam in msg.expected if msg.expected else c.ws is not None)]
        targets = [c for c in concerned if c.ready_for_shots()]
        for c in concerned:
            if c in targets:
                self.forward_shoot(c, msg)
            else:  # expected but reconnecting: forwarded if it is back in time (see forward_missed)
                c.missed[msg.shot] = msg
        if targets:
            log.info("shot %s: trigger forwarded to %s", msg.shot, ", ".join(c.cam for c in targets))
        late = [c.cam for c in concerned if c not in targets]
        if late:
            log.warning("shot %s: %s expected but not connected and synchronised: the trigger waits for them",
                        msg.shot, ", ".join(late))

    def forward_missed(self, c: WebCam) -> None:
        """After a reconnect and a sync: the triggers this page missed whose instant is still ahead."""
        now = self.host_now_ns()
        if now is None or not c.ready_for_shots():
            return
        for shot, msg in list(c.missed.items()):
            if msg.capture_at_ns > now + MISSED_TRIGGER_MARGIN_NS:
                self.forward_shoot(c, msg)
                log.info("shot %s: trigger forwarded to %s after its reconnect", shot, c.cam)
            else:
                c.missed.pop(shot)
                log.warning("shot %s: %s came back after the instant: no photo", shot, c.cam)

    # -- frames and results ---------------------------------------------------------------
    def publish_frame(self, c: WebCam, shot: str) -> None:
        node, frame = self.node, c.pending.get(shot)
        if frame is None or node is None:
            return
        c.last_sent_ns[shot] = time.monotonic_ns()
        attempt = frame.attempt
        frame.attempt += 1
        self._rig_call(node.publish, node.keys.frame(shot, c.cam), Frame(**{**frame.__dict__, "attempt": attempt}))

    async def _resend_loop(self) -> None:
        while True:
            await asyncio.sleep(RESEND_CHECK_S)
            now = time.monotonic_ns()
            due = [(c, s) for c in self.cams.values() for s, t in c.last_sent_ns.items()
                   if now - t >= CAMERA_RESEND_PERIOD_NS]
            for c, shot in due:
                log.info("shot %s: no ack for %s yet, sending again", shot, c.cam)
                self.publish_frame(c, shot)

    def on_ack(self, msg: FrameAck) -> None:
        c = self.cams.get(msg.cam)
        if c is None or msg.shot not in c.pending:
            return
        if msg.stored:
            c.pending.pop(msg.shot, None)
            c.last_sent_ns.pop(msg.shot, None)
            c.stored.add(msg.shot)
            state = WebUploadState(msg.shot, "stored", "stored at the host")
            log.info("shot %s: frame %s stored at the host", msg.shot, msg.cam)
        else:
            log.error("shot %s: host refused the frame of %s: %s", msg.shot, msg.cam, msg.reason)
            c.refused[msg.shot] = msg.reason
            if not msg.retry:  # as the camera does: only what may succeed later is resent
                c.pending.pop(msg.shot, None)
                c.last_sent_ns.pop(msg.shot, None)
            state = WebUploadState(msg.shot, "refused", f"the host refused the photo: {msg.reason}")
        self.send(c.ws, state)

    def on_result(self, msg: Result) -> None:
        if msg.ok and any(msg.shot in c.shoots for c in self.cams.values()):
            self.server.loop.create_task(self._fetch_result(msg, self.node))

    async def _fetch_result(self, msg: Result, node: Node | None) -> None:
        def read() -> bytes | None:  # a file of this machine, or the host's store (up to 30 s): off the loop
            path = Path(msg.video_path)
            if path.is_file():
                return path.read_bytes()
            return node.fetch_store(msg.shot, "bullet_time.mp4", timeout_s=30.0) if node is not None else None

        data = await asyncio.to_thread(read)
        if not data:
            log.warning("shot %s: the renderer is done but its video is neither at %s nor in the host's store",
                        msg.shot, msg.video_path)
            return
        await asyncio.to_thread(write_atomic, self.results_dir / f"{msg.shot}.mp4", data)
        url = f"/results/{msg.shot}.mp4"
        self.results[msg.shot] = url
        log.info("shot %s: bullet-time video (%d bytes) served at %s", msg.shot, len(data), url)
        for c in self.cams.values():
            if msg.shot in c.shoots:
                self.send(c.ws, WebResult(msg.shot, url, msg.frame_count))

    def report(self, c: WebCam) -> WebSync | None:
        """Publish ``sync/<cam>`` (the browser's offset to the host) and return the WebSync for the page."""
        gateway = self.sync.latest() if self.sync is not None else None
        if gateway is None or not c.estimator.ready():
            return None
        report, page_sync = browser_sync(c, gateway, self.host_now_ns() or 0)
        node = self.node
        if node is not None and c.announced:
            self._rig_call(node.publish, node.keys.sync(c.cam), report)
        return page_sync
