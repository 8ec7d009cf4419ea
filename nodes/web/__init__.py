"""``freezeframe web``: the web gateway. Any phone's browser becomes a camera of the rig.

Serves the camera page (``web/``) and a WebSocket over HTTPS; for every connected browser it acts
as a camera node on the Zenoh side, id ``web-<n>``: liveliness ``alive/camera/web-<n>``,
``sync/web-<n>``, frames on ``shot/<s>/frame/web-<n>``, resent until ``shot/<s>/ack/web-<n>``,
clips on ``shot/<s>/clip/web-<n>`` until ``shot/<s>/clip-ack/web-<n>`` says complete (``clipupload``).
Its own clock is synced to the host with ``HostClockSync`` (nodes/runtime/clocksync.py); it
stamps the browser's clock exchanges with that host time, so the browser's estimate (the same
``ClockEstimator``, run here) comes out as host_from_browser directly. Queries ``clock``,
``store/<s>/bullet_time.mp4``; subscribes ``cmd/shoot``, ``shot/*/ack/*``, ``shot/*/clip-ack/*``,
``shot/*/result``; watches ``alive/host/*``; forwards ``cmd/preview-request`` and ``cmd/camera-settings`` to the pages
(``camctl``). ``/console`` is the operator's console (``console``, ``console_state``,
``console_pages``: a second session as the ``operator`` user). docs/web.md has the exchange, the
states and the decisions.

``https``: certificate, static page, the loop's thread; ``gateway``: the rig side;
``pages``: the page side; ``cams``: a browser camera's state and the pure steps on it;
``clipupload``: a page's clip to the rig's ``ClipChunk`` messages.
"""

from __future__ import annotations

import logging
import signal
import ssl
import threading
from dataclasses import dataclass
from pathlib import Path

from websockets.asyncio.server import serve

from nodes.runtime import Node, NodeOptions, NodeStartError, default_node_id
from nodes.web.console import Console
from nodes.web.console_pages import ConsolePages
from nodes.web.gateway import Gateway
from nodes.web.https import certificate_fingerprint, ensure_certificate, lan_address, qr_text
from nodes.web.pages import Pages
from protocol.ids import check_id
from protocol.messages import WEB_UPLOAD_CHUNK_BYTES

HANDSHAKE_TIMEOUT_S = 30.0  # TLS + WebSocket opening handshake (websockets' default 10 s is tight for phones on weak Wi-Fi)
RIG_RETRY_S = 2.0           # pause between attempts to reach the rig's router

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
    capture: str = "auto"            # auto | still | stream | clip
    jpeg_quality: int = 92
    max_width: int = 0               # px; 0 = never downscale
    max_upload_mb: float = 16.0      # MiB
    resync_s: float = 5.0            # seconds between clock bursts (gateway and pages)


def tls_context(config: WebConfig, data_dir: Path, url_host: str) -> tuple[ssl.SSLContext, Path]:
    """The server's TLS context and its certificate (``--cert``/``--key``, else DATA/web's self-signed one)."""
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
    return ctx, cert_path


def main(config: WebConfig) -> int:
    data_dir = Path(config.data).resolve()
    node_id = check_id(config.node_id or f"gateway-{default_node_id()}", "node id")
    url_host = config.url_host or (config.host if config.host not in ("0.0.0.0", "::", "") else lan_address())
    ctx, cert_path = tls_context(config, data_dir, url_host)
    logging.getLogger("websockets").setLevel(logging.WARNING)
    gateway = Gateway(config, data_dir, node_id)
    pages = Pages(gateway)
    console = Console(gateway)
    console_pages = ConsolePages(console)

    async def handler(ws) -> None:  # one server: the camera pages' WebSocket and the console's
        if ws.request is not None and ws.request.path.split("?", 1)[0] == "/console/ws":
            await console_pages.handler(ws)
        else:
            await pages.handler(ws)

    gateway.server.start(lambda: serve(
        handler, config.host, config.port, ssl=ctx, process_request=console_pages.process_request,
        compression=None, max_size=WEB_UPLOAD_CHUNK_BYTES + 64 * 1024, ping_interval=10, ping_timeout=20,
        server_header="freezeframe", open_timeout=HANDSHAKE_TIMEOUT_S), f"the camera page on {config.host}:{config.port}")
    port = config.port
    url = f"https://{url_host}:{port}/" if ":" not in url_host else f"https://[{url_host}]:{port}/"
    print(f"freezeframe web {node_id}: open {url} on each phone (rig {config.rig}); the operator's console is "
          f"{url}console", flush=True)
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
        console.close()
        gateway.server.stop()
    return 0
