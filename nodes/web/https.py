"""The gateway's HTTPS side: its certificate, the static camera page, the result videos, and the
thread its asyncio loop runs on."""

from __future__ import annotations

import asyncio
import hashlib
import logging
import re
import socket
import ssl
import threading
import time
from pathlib import Path

from nodes.runtime import NodeStartError
from nodes.security import SecurityError, ensure_self_signed
from protocol.ids import check_id

LOOP_STALL_WARN_S = 2.0                     # the event loop not running for this long is logged
STATIC_FILES = {"/": ("index.html", "text/html; charset=utf-8"),
                "/index.html": ("index.html", "text/html; charset=utf-8"),
                "/app.js": ("app.js", "text/javascript; charset=utf-8"),
                "/style.css": ("style.css", "text/css; charset=utf-8"),
                "/console": ("console.html", "text/html; charset=utf-8"),
                "/console.js": ("console.js", "text/javascript; charset=utf-8"),
                "/console.css": ("console.css", "text/css; charset=utf-8")}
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


def _response(connection, ctype: str, data: bytes, status: int = 200, extra: dict | None = None):
    resp = connection.respond(status, "")
    resp.body = data
    for k, v in {"Content-Type": ctype, "Content-Length": str(len(data)), **SECURITY_HEADERS, **(extra or {})}.items():
        if k in resp.headers:
            del resp.headers[k]
        resp.headers[k] = v
    return resp


def file_response(connection, request, data: bytes, ctype: str, extra: dict | None = None):
    """A file's bytes, with byte ranges (which video elements ask for)."""
    rng = re.fullmatch(r"bytes=(\d+)-(\d*)", request.headers.get("Range", ""))
    if rng:
        a = int(rng.group(1))
        b = min(int(rng.group(2)) if rng.group(2) else len(data) - 1, len(data) - 1)
        if a <= b:
            return _response(connection, ctype, data[a:b + 1], 206,
                             {"Content-Range": f"bytes {a}-{b}/{len(data)}", "Accept-Ranges": "bytes", **(extra or {})})
    return _response(connection, ctype, data, 200, {"Accept-Ranges": "bytes", **(extra or {})})


def not_found(connection, text: str = "not found"):
    return _response(connection, "text/plain; charset=utf-8", (text + "\n").encode(), 404)


def http_response(connection, request, static_dir, results_dir: Path):
    """The answer to a plain HTTPS request (websockets' ``process_request``); None for ``/ws``.

    Serves the camera page from ``static_dir`` and ``/results/<shot>.mp4`` from ``results_dir``
    (with byte ranges, which video elements ask for).
    """
    path = request.path.split("?", 1)[0]
    if path in ("/ws", "/console/ws"):
        return None  # the WebSocket handshakes (camera pages, console pages)
    if path in STATIC_FILES:
        name, ctype = STATIC_FILES[path]
        return _response(connection, ctype, static_dir.joinpath(name).read_bytes())
    m = RESULT_RE.fullmatch(path)
    if m:
        f = results_dir / f"{check_id(m.group(1), 'shot id')}.mp4"
        if f.is_file():
            return file_response(connection, request, f.read_bytes(), "video/mp4")
    return _response(connection, "text/plain; charset=utf-8", b"not found\n", 404)


class LoopThread:
    """An asyncio loop on a thread of its own, running a server that ``start(make_server)`` opens."""

    def __init__(self):
        self.loop: asyncio.AbstractEventLoop | None = None
        self.thread: threading.Thread | None = None
        self._server = None

    def start(self, make_server, what: str) -> None:
        """``await make_server()`` on the new loop; raises NodeStartError naming ``what`` when it fails."""
        started = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            self.loop = asyncio.new_event_loop()
            asyncio.set_event_loop(self.loop)

            async def open_server():
                try:
                    self._server = await make_server()
                    asyncio.get_running_loop().create_task(self._watch())
                except OSError as exc:
                    failure.append(exc)
                finally:
                    started.set()

            self.loop.run_until_complete(open_server())
            if not failure:
                self.loop.run_forever()

        self.thread = threading.Thread(target=run, daemon=True, name="web-server")
        self.thread.start()
        started.wait(10)
        if failure:
            raise NodeStartError(f"cannot serve {what}: {failure[0]}")

    @staticmethod
    async def _watch(period_s: float = 1.0) -> None:
        """Log when the event loop did not run for a while: every page's messages and handshakes wait then."""
        while True:
            t0 = time.monotonic()
            await asyncio.sleep(period_s)
            stall = time.monotonic() - t0 - period_s
            if stall > LOOP_STALL_WARN_S:
                log.warning("the web server's event loop did not run for %.1f s: pages and handshakes waited", stall)

    def stop(self) -> None:
        if self.loop is None or self._server is None:
            return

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
