"""``freezeframe web``: the web gateway. Any phone's browser becomes a camera of the rig.

Serves the camera page (``web/``) and a WebSocket over HTTPS; for every connected browser it acts
as a camera node on the Zenoh side, id ``web-<n>``: liveliness ``alive/camera/web-<n>``,
``sync/web-<n>``, frames on ``shot/<s>/frame/web-<n>``, resent until ``shot/<s>/ack/web-<n>``.
Its own clock is synced to the host with the camera's ``HostClockSync``; it stamps the browser's
clock exchanges with that host time, so the browser's estimate (the same ``ClockEstimator``, run
here) comes out as host_from_browser directly. Queries ``clock``, ``store/<s>/bullet_time.mp4``;
subscribes ``cmd/shoot``, ``shot/*/ack/*``, ``shot/*/result``; watches ``alive/host/*``.
The browser <-> gateway messages are the ``web_*`` messages of ``protocol/messages.py``;
docs/web.md has the exchange, the states and the decisions.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import math
import re
import secrets
import signal
import socket
import ssl
import threading
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from nodes.runtime import Node, NodeOptions, NodeStartError, default_node_id
from nodes.runtime.clocksync import HostClockSync, burst_count
from nodes.security import SecurityError, ensure_self_signed
from protocol.clock import ClockEstimator, SystemClock
from protocol.constants import (
    CAMERA_RESEND_PERIOD_NS,
    CLOCK_BURST_GAP_NS,
    MAX_IMAGE_SIDE_PX,
    NS_PER_MS,
    NS_PER_S,
)
from protocol.errors import ProtocolError
from protocol.ids import check_id
from protocol.messages import (
    SCHEMA_VERSION,
    WEB_MAX_UPLOAD_BYTES,
    WEB_PAGE_MESSAGES,
    WEB_PROTOCOL_VERSION,
    WEB_UPLOAD_CHUNK_BYTES,
    ClockReport,
    Frame,
    FrameAck,
    Result,
    Shoot,
    WebBurst,
    WebCamera,
    WebClockDone,
    WebClockReply,
    WebClockRequest,
    WebError,
    WebHello,
    WebPageEvent,
    WebResult,
    WebRig,
    WebShoot,
    WebSync,
    WebUploadBegin,
    WebUploadState,
    WebWelcome,
    decode_json,
    encode,
    encode_json,
)
from viewsynth.camera import write_atomic

HELLO_TIMEOUT_S = 10.0                      # a connection that says nothing by then is closed
HANDSHAKE_TIMEOUT_S = 30.0                  # TLS + WebSocket opening handshake (websockets' default 10 s is tight for phones on weak Wi-Fi)
LOOP_STALL_WARN_S = 2.0                     # the event loop not running for this long is logged
RIG_RETRY_S = 2.0                           # pause between attempts to reach the rig's router
# A browser's exchanges jitter by milliseconds (event loop, timer coarsening): fit a drift only
# over a window this long, where it is pinned; shorter windows take the weighted mean.
BROWSER_DRIFT_SPAN_NS = 20 * NS_PER_S
MISSED_TRIGGER_MARGIN_NS = 50 * NS_PER_MS   # a trigger missed while reconnecting is sent if still this far ahead
CLOSE_REPLACED = 4003                       # the page connected again: its older connection is closed
CLOSE_VERSION = 4001                        # WebSocket close codes (4000-4999: the application's own)
CLOSE_PROTOCOL = 4002
STATIC_FILES = {"/": ("index.html", "text/html; charset=utf-8"),
                "/index.html": ("index.html", "text/html; charset=utf-8"),
                "/app.js": ("app.js", "text/javascript; charset=utf-8"),
                "/style.css": ("style.css", "text/css; charset=utf-8")}
# Same-origin only: no code from anywhere else; cross-origin isolation gives performance.now() its
# finest resolution (5 us in Chromium instead of 100 us).
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' blob: data:; media-src 'self' blob:; "
                               "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'",
    "Cross-Origin-Opener-Policy": "same-origin",
    "Cross-Origin-Embedder-Policy": "require-corp",
    "Cross-Origin-Resource-Policy": "same-origin",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}
RESULT_RE = re.compile(r"/results/([A-Za-z0-9_-]{1,64})\.mp4")

log = logging.getLogger("web")


@dataclass(frozen=True, kw_only=True)
class WebConfig(NodeOptions):
    """``freezeframe web`` (nodes/commands/web.py has each option's help)."""

    port: int = 8443                 # HTTPS port
    host: str = "0.0.0.0"            # address to serve on
    url_host: str | None = None      # the address phones use (default: this machine's LAN address)
    cert: str | None = None          # a PEM certificate (default: DATA/web/cert.pem, self-signed)
    key: str | None = None           # the PEM private key of cert
    no_qr: bool = False
    width: int = 1920                # ideal capture size asked of the phone (px)
    height: int = 1080
    capture: str = "auto"            # auto | still | stream
    jpeg_quality: int = 92
    max_width: int = 0               # px; 0 = never downscale
    max_upload_mb: float = 16.0      # MiB
    resync_s: float = 5.0            # seconds between clock bursts (gateway and pages)


# -- HTTPS ------------------------------------------------------------------------------

def lan_address() -> str:
    """This machine's address on its LAN (the one a default route would use), else 127.0.0.1.

    A UDP ``connect`` sends no packet: it only asks the kernel which source address it would use.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))
            return s.getsockname()[0]
        except OSError:
            return "127.0.0.1"


def ensure_certificate(folder: Path, hosts: list[str]) -> tuple[Path, Path]:
    """The gateway's self-signed certificate and key in ``folder`` (made on first run, and again
    when the address phones use is not among its names)."""
    existed = (folder / "cert.pem").exists()
    try:
        cert_path, key_path, made = ensure_self_signed(folder, hosts, f"freezeframe web gateway on {socket.gethostname()}")
    except SecurityError as exc:
        raise NodeStartError(f"the gateway's certificate: {exc}") from None
    if made:
        log.log(logging.WARNING if existed else logging.INFO, "made a self-signed certificate for %s in %s%s",
                ", ".join(dict.fromkeys(hosts)), folder, " (the old one did not name that address)" if existed else "")
    return cert_path, key_path


def certificate_fingerprint(cert_path: Path) -> str:
    der = ssl.PEM_cert_to_DER_cert(cert_path.read_text())
    digest = hashlib.sha256(der).hexdigest().upper()
    return ":".join(digest[i:i + 2] for i in range(0, len(digest), 2))


def qr_text(data: str) -> str:
    """A QR code of ``data`` as text for a terminal (half-block characters)."""
    import io

    import qrcode

    qr = qrcode.QRCode(border=2, error_correction=qrcode.constants.ERROR_CORRECT_L)
    qr.add_data(data)
    qr.make(fit=True)
    out = io.StringIO()
    qr.print_ascii(out=out, invert=True)
    return out.getvalue()


# -- state ------------------------------------------------------------------------------

@dataclass
class Upload:
    begin: WebUploadBegin
    buf: bytearray = field(default_factory=bytearray)


@dataclass
class WebCam:
    """One browser camera, kept across its reconnects (same id while the page keeps its token)."""

    cam: str
    token: str
    ws: ServerConnection | None = None
    peer: str = ""
    user_agent: str = ""
    camera_ok: bool = False
    size_wh: list[int] = field(default_factory=list)
    estimator: ClockEstimator = field(default_factory=lambda: ClockEstimator(min_drift_span_ns=BROWSER_DRIFT_SPAN_NS))
    exchanges: dict[int, tuple[int, int, int]] = field(default_factory=dict)   # seq -> (t0, t1, t2) in us
    lost: int = 0
    alive_token: object = None                       # the Zenoh liveliness token while the page is a camera
    next_burst_mono: float = 0.0
    shoots: dict[str, Shoot] = field(default_factory=dict)
    upload: Upload | None = None
    pending: dict[str, Frame] = field(default_factory=dict)     # at the gateway, not yet acknowledged
    last_sent_ns: dict[str, int] = field(default_factory=dict)
    stored: set[str] = field(default_factory=set)               # acknowledged by the host
    refused: dict[str, str] = field(default_factory=dict)       # shot -> the host's reason
    missed: dict[str, Shoot] = field(default_factory=dict)      # triggers that came while it reconnected
    sync_logged: bool = False                                   # the first sync of this connection was logged


def validate_jpeg(data: bytes, declared_wh: list[int]) -> tuple[int, int]:
    """(w, h) of a JPEG upload; raises ProtocolError saying what is wrong with it."""
    if data[:3] != b"\xff\xd8\xff":
        raise ProtocolError("the upload is not a JPEG (no JPEG start marker)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ProtocolError("the JPEG does not decode (corrupt or truncated)")
    h, w = img.shape[:2]
    if [w, h] != list(declared_wh):
        raise ProtocolError(f"the JPEG is {w}x{h} but the page said {declared_wh[0]}x{declared_wh[1]}")
    if max(w, h) > MAX_IMAGE_SIDE_PX or min(w, h) < 16:
        raise ProtocolError(f"image size {w}x{h} outside 16..{MAX_IMAGE_SIDE_PX} px")
    return w, h


class Gateway:
    """The gateway's state; the asyncio loop runs the WebSocket side, Zenoh threads the rig side."""

    def __init__(self, config: WebConfig, data_dir: Path, node_id: str, clock=None):
        self.config = config
        self.data_dir = data_dir
        self.node_id = node_id
        self.clock = clock or SystemClock()
        self.lock = threading.RLock()
        self.cams: dict[str, WebCam] = {}
        self.next_index = 1
        self.node: Node | None = None
        self.sync: HostClockSync | None = None
        self.hosts: set[str] = set()
        self.rig_up = False
        self.loop: asyncio.AbstractEventLoop | None = None
        self.results: dict[str, str] = {}      # shot -> video url
        self.max_upload_bytes = min(WEB_MAX_UPLOAD_BYTES, int(config.max_upload_mb * 2**20))
        self.static_dir = resources.files("web")
        self.counters: dict[str, int] = {}

    # -- host time ----------------------------------------------------------------------
    def host_now_ns(self) -> int | None:
        """The host's time now by the gateway's estimate, or None before it is synced."""
        sync = self.sync
        return None if sync is None else sync.host_now_ns()

    def _update_rig_state(self) -> None:
        with self.lock:
            up = self.node is not None and bool(self.hosts) and self.sync is not None and self.sync.latest() is not None
            changed = up != self.rig_up
            self.rig_up = up
            if changed and up:
                for c in self.cams.values():
                    c.next_burst_mono = 0.0  # sync every page now
        if changed:
            log.info("rig %s", "up: the gateway is synchronised to the host" if up else "down: waiting for the host")
            self._broadcast(self._rig_msg())

    def _rig_msg(self) -> WebRig:
        if self.rig_up:
            return WebRig(True, f"rig {self.config.rig}: host reachable, gateway synchronised")
        if self.node is None:
            where = ", ".join(self.config.connect) or "the default address"
            return WebRig(False, f"waiting for the rig: no router at {where}")
        if not self.hosts:
            return WebRig(False, f"waiting for the rig: the host of rig {self.config.rig} is not running")
        return WebRig(False, "waiting for the rig: synchronising the gateway's clock with the host")

    # -- sending (from any thread) ------------------------------------------------------
    def _post(self, ws: ServerConnection | None, msg) -> None:
        if ws is None or self.loop is None:
            return
        text = encode_json(msg)

        async def send():
            try:
                await ws.send(text)
            except ConnectionClosed:
                pass

        if threading.current_thread() is getattr(self, "_loop_thread", None):
            self.loop.create_task(send())
        else:
            asyncio.run_coroutine_threadsafe(send(), self.loop)

    def _broadcast(self, msg) -> None:
        with self.lock:
            sockets = [c.ws for c in self.cams.values() if c.ws is not None]
        for ws in sockets:
            self._post(ws, msg)

    # -- the rig side (Zenoh) -----------------------------------------------------------
    def attach(self, node: Node) -> None:
        """The gateway reached the rig's router: subscribe, start syncing, re-announce the cameras."""
        keys = node.keys
        with self.lock:
            self.node = node
            self.sync = HostClockSync(node, self.clock)
        node.watch_liveliness(keys.alive_all("host"), self._on_host_alive)
        node.subscribe(keys.shoot, self.on_shoot, Shoot)
        node.subscribe(f"{keys.root}/shot/*/ack/*", self.on_ack, FrameAck)
        node.subscribe(keys.result_all, self.on_result, Result)
        with self.lock:
            for c in self.cams.values():
                if c.ws is not None and c.camera_ok:
                    self._declare(c)
        threading.Thread(target=self.sync.run, args=(self.config.resync_s, self._update_rig_state),
                         daemon=True, name="gateway-sync").start()
        threading.Thread(target=self._resend_loop, daemon=True, name="resend").start()
        self._update_rig_state()

    def detach(self) -> None:
        with self.lock:
            for c in self.cams.values():
                self._undeclare(c)
            self.node = None
            self.sync = None
            self.hosts.clear()
        self._update_rig_state()

    def _on_host_alive(self, key: str, alive: bool) -> None:
        host = key.rsplit("/", 1)[-1]
        with self.lock:
            (self.hosts.add if alive else self.hosts.discard)(host)
        log.info("host %s %s", host, "is up" if alive else "left")
        self._update_rig_state()

    def _declare(self, c: WebCam) -> None:
        if self.node is not None and c.alive_token is None:
            c.alive_token = self.node.session.liveliness().declare_token(self.node.keys.alive("camera", c.cam))

    def _undeclare(self, c: WebCam) -> None:
        token, c.alive_token = c.alive_token, None
        if token is not None:
            try:
                token.undeclare()
            except Exception as exc:  # zenoh.ZError when the session is already closed
                log.debug("undeclare %s: %s", c.cam, exc)

    def _ready_for_shots(self, c: WebCam) -> bool:
        return c.ws is not None and c.alive_token is not None and c.estimator.ready()

    def _forward_shoot(self, c: WebCam, msg: Shoot) -> None:
        """Send ``msg`` to the page as a web_shoot, with the offset to apply at the instant (lock held)."""
        c.shoots[msg.shot] = msg
        c.missed.pop(msg.shot, None)
        # the offset at the instant (drift included), found on the browser's clock
        offset_ns = c.estimator.local_from_host_ns(msg.capture_at_ns)[1].host_from_local_ns
        capture = msg.settings.get("capture_mode", self.config.capture)
        if capture not in ("auto", "still", "stream"):
            capture = self.config.capture
        self._post(c.ws, WebShoot(msg.shot, msg.capture_at_ns // 1000, msg.deadline_ns // 1000,
                                  int(round(offset_ns / 1000)), capture,
                                  int(msg.settings.get("jpeg_quality", self.config.jpeg_quality)),
                                  int(msg.settings.get("max_width", self.config.max_width))))

    def on_shoot(self, msg: Shoot, key: str) -> None:
        with self.lock:
            concerned = [c for c in self.cams.values() if (c.cam in msg.expected if msg.expected else c.ws is not None)]
            targets = [c for c in concerned if self._ready_for_shots(c)]
            for c in concerned:
                if c in targets:
                    self._forward_shoot(c, msg)
                else:  # expected but reconnecting: forwarded if it is back in time (see _forward_missed)
                    c.missed[msg.shot] = msg
        if targets:
            log.info("shot %s: trigger forwarded to %s", msg.shot, ", ".join(c.cam for c in targets))
        late = [c.cam for c in concerned if c not in targets]
        if late:
            log.warning("shot %s: %s expected but not connected and synchronised: the trigger waits for them",
                        msg.shot, ", ".join(late))

    def _forward_missed(self, c: WebCam) -> None:
        """After a reconnect and a sync: the triggers this page missed whose instant is still ahead."""
        now = self.host_now_ns()
        with self.lock:
            if now is None or not self._ready_for_shots(c):
                return
            for shot, msg in list(c.missed.items()):
                if msg.capture_at_ns > now + MISSED_TRIGGER_MARGIN_NS:
                    self._forward_shoot(c, msg)
                    log.info("shot %s: trigger forwarded to %s after its reconnect", shot, c.cam)
                else:
                    c.missed.pop(shot)
                    log.warning("shot %s: %s came back after the instant: no photo", shot, c.cam)

    def on_ack(self, msg: FrameAck, key: str) -> None:
        with self.lock:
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
            ws = c.ws
        self._post(ws, state)

    def on_result(self, msg: Result, key: str) -> None:
        with self.lock:
            ours = [c for c in self.cams.values() if msg.shot in c.shoots]
        if not ours or not msg.ok:
            return
        threading.Thread(target=self._fetch_result, args=(msg,), daemon=True).start()

    def _fetch_result(self, msg: Result) -> None:
        data = None
        path = Path(msg.video_path)
        if path.is_file():
            data = path.read_bytes()
        elif self.node is not None:
            data = self.node.fetch_store(msg.shot, "bullet_time.mp4", timeout_s=30.0)
        if not data:
            log.warning("shot %s: the renderer is done but its video is neither at %s nor in the host's store",
                        msg.shot, msg.video_path)
            return
        write_atomic(self.data_dir / "web" / "results" / f"{msg.shot}.mp4", data)
        url = f"/results/{msg.shot}.mp4"
        with self.lock:
            self.results[msg.shot] = url
            targets = [c.ws for c in self.cams.values() if msg.shot in c.shoots and c.ws is not None]
        log.info("shot %s: bullet-time video (%d bytes) served at %s", msg.shot, len(data), url)
        for ws in targets:
            self._post(ws, WebResult(msg.shot, url, msg.frame_count))

    def _publish_frame(self, c: WebCam, shot: str) -> None:
        node = self.node
        with self.lock:
            frame = c.pending.get(shot)
            if frame is None or node is None:
                return
            c.last_sent_ns[shot] = time.monotonic_ns()
            attempt = frame.attempt
            frame.attempt += 1
        node.publish(node.keys.frame(shot, c.cam), Frame(**{**frame.__dict__, "attempt": attempt}))

    def _resend_loop(self) -> None:
        node = self.node
        while node is not None and not node.wait(0.25):
            now = time.monotonic_ns()
            with self.lock:
                due = [(c, s) for c in self.cams.values() for s, t in c.last_sent_ns.items()
                       if now - t >= CAMERA_RESEND_PERIOD_NS]
            for c, shot in due:
                log.info("shot %s: no ack for %s yet, sending again", shot, c.cam)
                self._publish_frame(c, shot)

    def _report(self, c: WebCam):
        """Publish ``sync/<cam>`` (the browser's offset to the host) and return the WebSync for the page."""
        gest = self.sync.latest() if self.sync is not None else None
        if gest is None or not c.estimator.ready():
            return None
        est = c.estimator.estimate()
        b_local_ns = (self.host_now_ns() or 0) - int(est.host_from_local_ns)  # the browser's clock now
        unc = math.hypot(est.uncertainty_ns, gest.uncertainty_ns)
        delay = est.delay_ns + gest.delay_ns
        if self.node is not None and c.alive_token is not None:
            self.node.publish(self.node.keys.sync(c.cam), ClockReport(
                c.cam, int(round(est.host_from_local_ns)), int(unc),
                int(est.asymmetry_bound_ns + gest.asymmetry_bound_ns), int(delay),
                int(est.max_delay_ns + gest.max_delay_ns), est.host_from_local_drift_ppm, est.samples, c.lost,
                c.estimator.steps, b_local_ns))
        return WebSync(int(round(est.host_from_local_ns / 1000)), unc / 1000, delay / 1000, est.samples, c.lost)

    # -- the web side (asyncio) ---------------------------------------------------------
    def _static(self, connection: ServerConnection, name: str, ctype: str, body: bytes | None = None, status=200,
                extra: dict | None = None):
        resp = connection.respond(status, "")
        data = body if body is not None else self.static_dir.joinpath(name).read_bytes()
        resp.body = data
        for k, v in {"Content-Type": ctype, "Content-Length": str(len(data)), **SECURITY_HEADERS,
                     **(extra or {})}.items():
            if k in resp.headers:
                del resp.headers[k]
            resp.headers[k] = v
        return resp

    def process_request(self, connection: ServerConnection, request):
        path = request.path.split("?", 1)[0]
        if path == "/ws":
            return None  # the WebSocket handshake
        if path in STATIC_FILES:
            name, ctype = STATIC_FILES[path]
            return self._static(connection, name, ctype)
        m = RESULT_RE.fullmatch(path)
        if m:
            f = self.data_dir / "web" / "results" / f"{check_id(m.group(1), 'shot id')}.mp4"
            if f.is_file():
                data = f.read_bytes()
                rng = re.fullmatch(r"bytes=(\d+)-(\d*)", request.headers.get("Range", ""))
                if rng:
                    a = int(rng.group(1))
                    b = min(int(rng.group(2)) if rng.group(2) else len(data) - 1, len(data) - 1)
                    if a <= b:
                        return self._static(connection, "", "video/mp4", data[a:b + 1], 206,
                                            {"Content-Range": f"bytes {a}-{b}/{len(data)}", "Accept-Ranges": "bytes"})
                return self._static(connection, "", "video/mp4", data, 200, {"Accept-Ranges": "bytes"})
        return self._static(connection, "", "text/plain; charset=utf-8", b"not found\n", 404)

    def _claim(self, hello: WebHello) -> tuple[WebCam, bool]:
        """The camera of this connection: the one it had (same id and token) or a new one."""
        with self.lock:
            if hello.resume_cam and hello.token:
                c = self.cams.get(hello.resume_cam)
                if c is not None and secrets.compare_digest(c.token, hello.token):
                    # The same page again. Its old connection may not look dead yet (a dropped Wi-Fi
                    # is noticed only by the ping timeout): this one replaces it.
                    return c, True
                if c is None and re.fullmatch(r"web-\d{1,6}", hello.resume_cam):
                    # The gateway restarted: keep the page's id (calibrations are keyed by it).
                    c = WebCam(hello.resume_cam, hello.token)
                    self.cams[c.cam] = c
                    self.next_index = max(self.next_index, int(hello.resume_cam[4:]) + 1)
                    return c, True
            while f"web-{self.next_index}" in self.cams:
                self.next_index += 1
            c = WebCam(f"web-{self.next_index}", secrets.token_urlsafe(18))
            self.next_index += 1
            self.cams[c.cam] = c
            return c, False

    async def handler(self, ws: ServerConnection) -> None:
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
        with self.lock:
            old, old_peer = c.ws, c.peer
            c.ws, c.peer, c.user_agent = ws, peer, hello.user_agent
            c.camera_ok = False
            # a new connection: perhaps a new path, and a clock that slept
            c.estimator = ClockEstimator(min_drift_span_ns=BROWSER_DRIFT_SPAN_NS)
            c.exchanges.clear()
            c.upload = None
            c.next_burst_mono = 0.0
            c.sync_logged = False
        if old is not None:
            log.warning("%s connected again from %s: its older connection from %s is closed", c.cam, peer, old_peer)
            self.loop.create_task(old.close(CLOSE_REPLACED, "replaced by a newer connection of this page"))
        log.info("%s %s from %s (%s)", c.cam, "reconnected" if resumed else "connected", peer,
                 hello.user_agent[:120] or "no user agent")
        await ws.send(encode_json(WebWelcome(
            c.cam, c.token, self.node_id, self.config.rig, [self.config.width, self.config.height], self.config.capture,
            self.config.jpeg_quality, self.config.max_width, WEB_UPLOAD_CHUNK_BYTES, self.max_upload_bytes)))
        await ws.send(encode_json(self._rig_msg()))
        for shot in hello.pending:
            with self.lock:
                if shot in c.stored:
                    state = WebUploadState(shot, "stored", "stored at the host")
                elif shot in c.pending:
                    state = WebUploadState(shot, "received", "at the gateway, waiting for the host")
                elif shot in c.refused:
                    state = WebUploadState(shot, "refused", f"the host refused the photo: {c.refused[shot]}")
                else:
                    state = None
            if state is not None:
                await ws.send(encode_json(state))
        with self.lock:
            last = [s for s in c.shoots if s in self.results]
        if last:
            await ws.send(encode_json(WebResult(last[-1], self.results[last[-1]])))
        burst_task = asyncio.create_task(self._burst_scheduler(c, ws))
        try:
            async for raw in ws:
                t_recv_ns = self.host_now_ns()  # t1 of a clock request: stamped before anything else
                if isinstance(raw, bytes):
                    await self._on_chunk(c, ws, raw)
                    continue
                try:
                    msg = decode_json(raw, WEB_PAGE_MESSAGES)
                except ProtocolError as exc:
                    self.counters["bad_messages"] = self.counters.get("bad_messages", 0) + 1
                    log.warning("%s: bad message (%d chars): %s", c.cam, len(raw), exc)
                    await ws.send(encode_json(WebError("bad-message", f"the gateway could not read a message: {exc}")))
                    continue
                await self._dispatch(c, ws, msg, t_recv_ns)
        except ConnectionClosed:
            pass
        finally:
            burst_task.cancel()
            await self._closed(c, ws)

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
            await asyncio.sleep(0.2)
            with self.lock:
                due = self.rig_up and c.camera_ok and c.ws is ws and time.monotonic() >= c.next_burst_mono
                if due:
                    count = burst_count(len(c.estimator.samples))
                    c.next_burst_mono = time.monotonic() + self.config.resync_s
            if due:
                await ws.send(encode_json(WebBurst(count, CLOCK_BURST_GAP_NS / NS_PER_MS)))

    async def _dispatch(self, c: WebCam, ws: ServerConnection, msg, t_recv_ns: int | None) -> None:
        if isinstance(msg, WebClockRequest):
            if t_recv_ns is None:
                return  # not synced to a host: the page counts the exchange lost
            t1 = t_recv_ns // 1000
            t2 = self.host_now_ns() // 1000
            with self.lock:
                c.exchanges[msg.seq] = (msg.t0_local_us, t1, t2)
                if len(c.exchanges) > 256:
                    for k in sorted(c.exchanges)[:128]:
                        c.exchanges.pop(k, None)
            await ws.send(encode_json(WebClockReply(msg.seq, msg.t0_local_us, t1, t2)))
        elif isinstance(msg, WebClockDone):
            with self.lock:
                ex = c.exchanges.pop(msg.seq, None)
                if ex is not None:
                    t0, t1, t2 = ex
                    if c.estimator.add_exchange(t0 * 1000, t1 * 1000, t2 * 1000, msg.t3_local_us * 1000):
                        log.warning("%s: the browser's clock stepped: re-synchronising", c.cam)
            if msg.burst_end:
                sync = self._report(c)
                if sync is not None:
                    await ws.send(encode_json(sync))
                    self._forward_missed(c)
                    if not c.sync_logged:
                        c.sync_logged = True
                        log.info("%s synchronised: offset %+.3f ms +/- %.3f ms, delay %.3f ms, %d samples", c.cam,
                                 sync.host_from_local_us / 1000, sync.uncertainty_us / 1000, sync.delay_us / 1000,
                                 sync.samples)
        elif isinstance(msg, WebCamera):
            with self.lock:
                c.camera_ok = msg.ok
                c.size_wh = list(msg.size_wh)
                c.next_burst_mono = 0.0
                if msg.ok:
                    self._declare(c)
                else:
                    self._undeclare(c)
            if msg.ok:
                log.info("%s: camera %s %s, a camera of the rig", c.cam, msg.label or "(no label)",
                         "x".join(map(str, msg.size_wh)))
            else:
                log.error("%s: no camera on the page: %s", c.cam, msg.error)
        elif isinstance(msg, WebPageEvent):
            level = {"info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}[msg.level]
            log.log(level, "%s page says (%s): %s", c.cam, msg.code, msg.message)
        elif isinstance(msg, WebUploadBegin):
            await self._on_upload_begin(c, ws, msg)

    async def _on_upload_begin(self, c: WebCam, ws: ServerConnection, msg: WebUploadBegin) -> None:
        with self.lock:
            if msg.shot in c.stored:
                state = WebUploadState(msg.shot, "stored", "stored at the host")
            elif msg.shot in c.pending:
                state = WebUploadState(msg.shot, "received", "at the gateway, waiting for the host")
            elif msg.size_bytes > self.max_upload_bytes:
                text = (f"the photo is {msg.size_bytes / 2**20:.1f} MiB, over the gateway's limit of "
                        f"{self.max_upload_bytes / 2**20:.1f} MiB: lower the resolution or raise --max-upload-mb")
                log.error("shot %s: upload from %s refused: %s", msg.shot, c.cam, text)
                c.refused[msg.shot] = text
                state = WebUploadState(msg.shot, "refused", text)
            elif c.upload is not None:
                text = f"an upload of shot {c.upload.begin.shot} is still in progress"
                log.error("shot %s: upload from %s refused: %s", msg.shot, c.cam, text)
                state = WebUploadState(msg.shot, "refused", text)
            else:
                c.upload = Upload(msg)
                state = WebUploadState(msg.shot, "go", "", 0)
        await ws.send(encode_json(state))

    async def _on_chunk(self, c: WebCam, ws: ServerConnection, data: bytes) -> None:
        with self.lock:
            up = c.upload
            if up is None:
                log.warning("%s: binary message of %d bytes with no upload announced: dropped", c.cam, len(data))
                return
            up.buf += data
            got, want = len(up.buf), up.begin.size_bytes
            if got > want:
                c.upload = None
        if got > want:
            text = f"the upload is larger than the {want} bytes announced: discarded"
            log.error("shot %s: upload from %s refused: %s", up.begin.shot, c.cam, text)
            await ws.send(encode_json(WebUploadState(up.begin.shot, "refused", text, got)))
            return
        if got < want:
            return
        with self.lock:
            c.upload = None
        try:
            frame = await asyncio.to_thread(self._frame_from_upload, c, up)
            encode(frame)  # the Frame's own checks (size) before anything is published
        except ProtocolError as exc:
            log.error("shot %s: upload from %s refused: %s", up.begin.shot, c.cam, exc)
            await ws.send(encode_json(WebUploadState(up.begin.shot, "refused", str(exc), got)))
            return
        with self.lock:
            c.pending[frame.shot] = frame
        log.info("shot %s: photo of %s received (%d bytes, %s, residual %.3f ms, +/- %.3f ms)", frame.shot, c.cam,
                 got, frame.capture_mode, frame.residual_ns / 1e6, frame.offset_uncertainty_ns / 1e6)
        await ws.send(encode_json(WebUploadState(frame.shot, "received", "at the gateway, sent to the host", got)))
        self._publish_frame(c, frame.shot)

    def _frame_from_upload(self, c: WebCam, up: Upload) -> Frame:
        b = up.begin
        data = bytes(up.buf)
        w, h = validate_jpeg(data, b.image_size_wh)
        with self.lock:
            if not c.estimator.ready():
                raise ProtocolError("the browser's clock is not synchronised: the photo has no usable time")
            frame_local_ns = b.frame_local_us * 1000
            est = c.estimator.estimate(frame_local_ns)
            shoot = c.shoots.get(b.shot)
        gw = self.sync.latest() if self.sync is not None else None
        g_unc = gw.uncertainty_ns if gw is not None else 0.0
        offset_ns = int(round(est.host_from_local_ns))
        capture_at_ns = shoot.capture_at_ns if shoot is not None else b.capture_at_us * 1000
        frame_host_ns = frame_local_ns + offset_ns
        return Frame(
            shot=b.shot, cam=c.cam, jpeg=data, image_size_wh=[w, h], focal_px_guess=0.0,
            capture_at_ns=capture_at_ns, frame_host_ns=frame_host_ns, residual_ns=frame_host_ns - capture_at_ns,
            host_from_local_ns=offset_ns, offset_uncertainty_ns=int(math.hypot(est.uncertainty_ns, g_unc)),
            wake_late_ns=b.wake_late_us * 1000, capture_mode=b.capture_mode,
            source=f"web {c.user_agent[:200]}",
            extra={"web": {
                "gateway": self.node_id, "page_attempt": b.attempt, "frame_local_us": b.frame_local_us,
                "target_local_us": b.target_local_us, "page_host_from_local_us": b.host_from_local_us,
                "browser_uncertainty_ns": int(est.uncertainty_ns), "gateway_uncertainty_ns": int(g_unc),
                "gateway_host_from_local_ns": int(gw.host_from_local_ns) if gw is not None else 0,
                "samples": est.samples, "lost": c.lost, "page": b.evidence,
            }},
        )

    async def _closed(self, c: WebCam, ws: ServerConnection) -> None:
        code, reason = ws.close_code, ws.close_reason
        with self.lock:
            if c.ws is not ws:
                return
            up, c.upload = c.upload, None
            c.ws = None
            c.camera_ok = False
            self._undeclare(c)
        if up is not None:
            log.warning("shot %s: %s's connection closed mid-upload (%d of %d bytes received): the partial photo is "
                        "discarded; the page sends it again after reconnecting", up.begin.shot, c.cam, len(up.buf),
                        up.begin.size_bytes)
        log.info("%s disconnected (close %s%s)", c.cam, code, f" {reason}" if reason else "")

    # -- running ------------------------------------------------------------------------
    def start_server(self, host: str, port: int, ssl_ctx: ssl.SSLContext) -> None:
        """Start the HTTPS + WebSocket server on its own asyncio loop thread."""
        started = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            self.loop = asyncio.new_event_loop()
            asyncio.set_event_loop(self.loop)
            self._loop_thread = threading.current_thread()

            async def main():
                try:
                    self._server = await serve(self.handler, host, port, ssl=ssl_ctx,
                                               process_request=self.process_request,
                                               compression=None, max_size=WEB_UPLOAD_CHUNK_BYTES + 64 * 1024,
                                               ping_interval=10, ping_timeout=20, server_header="freezeframe",
                                               open_timeout=HANDSHAKE_TIMEOUT_S)
                    asyncio.get_running_loop().create_task(self._watch_loop())
                except OSError as exc:
                    failure.append(exc)
                finally:
                    started.set()

            self.loop.run_until_complete(main())
            if not failure:
                self.loop.run_forever()

        threading.Thread(target=run, daemon=True, name="web-server").start()
        started.wait(10)
        if failure:
            raise NodeStartError(f"cannot serve the camera page on {host}:{port}: {failure[0]}")

    @staticmethod
    async def _watch_loop(period_s: float = 1.0) -> None:
        """Log when the event loop did not run for a while: every page's messages and handshakes wait then."""
        while True:
            t0 = time.monotonic()
            await asyncio.sleep(period_s)
            stall = time.monotonic() - t0 - period_s
            if stall > LOOP_STALL_WARN_S:
                log.warning("the web server's event loop did not run for %.1f s: pages and handshakes waited", stall)

    def stop_server(self) -> None:
        if self.loop is not None and getattr(self, "_server", None) is not None:
            async def close():
                self._server.close()
                try:
                    await asyncio.wait_for(self._server.wait_closed(), 3)
                except asyncio.TimeoutError:
                    pass
            try:
                asyncio.run_coroutine_threadsafe(close(), self.loop).result(5)
            except Exception as exc:  # the loop may already be gone
                log.debug("closing the server: %s", exc)
            self.loop.call_soon_threadsafe(self.loop.stop)


def main(config: WebConfig) -> int:
    data_dir = Path(config.data).resolve()
    node_id = check_id(config.node_id or f"gateway-{default_node_id()}", "node id")
    url_host = config.url_host or (config.host if config.host not in ("0.0.0.0", "::", "") else lan_address())
    if config.cert or config.key:
        if not (config.cert and config.key):
            raise NodeStartError("--cert and --key go together")
        cert_path, key_path = Path(config.cert), Path(config.key)
    else:
        cert_path, key_path = ensure_certificate(data_dir / "web", [url_host])
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        ctx.load_cert_chain(cert_path, key_path)
    except (OSError, ssl.SSLError) as exc:
        raise NodeStartError(f"cannot use the certificate {cert_path} / {key_path}: {exc}") from None
    logging.getLogger("websockets").setLevel(logging.WARNING)
    gateway = Gateway(config, data_dir, node_id)
    gateway.start_server(config.host, config.port, ctx)
    port = config.port
    url = f"https://{url_host}:{port}/" if ":" not in url_host else f"https://[{url_host}]:{port}/"
    print(f"freezeframe web {node_id}: open {url} on each phone (rig {config.rig})", flush=True)
    print(f"certificate {cert_path} (SHA-256 {certificate_fingerprint(cert_path)}): the browser warns once about "
          "a self-signed certificate; accept it for this address", flush=True)
    if not config.no_qr:
        print(qr_text(url), flush=True)

    stop = threading.Event()

    def on_signal(signum, frame):
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    waited = False
    try:
        while not stop.is_set():
            try:
                with Node(config, "web", node_id) as node:
                    # Node installed its own signal handlers: they set node.stopping.
                    gateway.attach(node)
                    node.wait()
                    stop.set()
                    gateway.detach()
            except NodeStartError as exc:
                if not waited:
                    log.warning("%s; serving the page meanwhile and trying again every %.0f s", exc, RIG_RETRY_S)
                    waited = True
                stop.wait(RIG_RETRY_S)
    finally:
        gateway.stop_server()
    return 0
