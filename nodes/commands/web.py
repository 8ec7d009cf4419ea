"""The web gateway command: ``freezeframe web`` (phones join the rig from a web page)."""

from __future__ import annotations

from nodes.commands import command
from nodes.runtime.options import add_node_args

DEFAULT_WEB_PORT = 8443


def register(sub, bench_sub) -> None:
    p = sub.add_parser("web", help="serve the camera page: any phone's browser becomes a camera of the rig")
    add_node_args(p, default_mode="client", with_id=True)
    g = p.add_argument_group("web page")
    g.add_argument("--port", type=int, default=DEFAULT_WEB_PORT, help=f"HTTPS port (default {DEFAULT_WEB_PORT})")
    g.add_argument("--host", default="0.0.0.0", help="address to serve on (default all interfaces)")
    g.add_argument("--url-host", default=None,
                   help="the address phones use in the printed URL and QR code (default: this machine's LAN address)")
    g.add_argument("--cert", default=None, help="a PEM certificate to serve with (default: DATA/web/cert.pem, "
                                                "made on first run, self-signed)")
    g.add_argument("--key", default=None, help="the PEM private key of --cert")
    g.add_argument("--no-qr", action="store_true", help="do not print the QR code")
    g = p.add_argument_group("browser cameras")
    g.add_argument("--width", type=int, default=1920, help="ideal capture width asked of the phone (px)")
    g.add_argument("--height", type=int, default=1080, help="ideal capture height asked of the phone (px)")
    g.add_argument("--capture", choices=["auto", "still", "stream", "clip"], default="auto",
                   help="auto: ImageCapture.takePhoto where the browser has it, else the video frame nearest the "
                        "instant; still; stream (a page may override these with ?capture=...); clip: the pages keep "
                        "a ring of their video frames and send the window around each trigger (a shot's own "
                        "capture_mode wins, as for camera nodes; docs/clips.md)")
    g.add_argument("--jpeg-quality", type=int, default=92)
    g.add_argument("--max-width", type=int, default=0, help="downscale wider photos to this width (0 = never)")
    g.add_argument("--max-upload-mb", type=float, default=16.0, help="refuse larger photo uploads (MiB)")
    g.add_argument("--resync-s", type=float, default=5.0, help="seconds between clock bursts (gateway and pages)")
    p.set_defaults(func=command("nodes.web", "WebConfig", errors=("nodes.runtime.errors:NodeStartError",)))

    p = bench_sub.add_parser("lock", help="the brightness step at camera switches: exposure lock off/on x colour "
                                          "matching off/on, on a real rig",
                             description="Runs a host, simulated cameras with their seeded exposure offsets, a "
                                         "geometry and a texture worker; takes a shot on auto exposure, locks every "
                                         "camera (cmd/camera-settings, as the console does), takes another, and "
                                         "renders each with colour matching off and on.")
    p.add_argument("--cameras", type=int, default=5)
    p.add_argument("--size", type=int, nargs=2, default=[480, 360], metavar=("W", "H"), help="camera image size")
    p.add_argument("--frames", type=int, default=60, help="virtual cameras of each render")
    p.add_argument("--spread", type=float, default=1.0, help="--sim-exposure-spread of every camera")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout-s", type=float, default=240.0, help="per shot: trigger to textures")
    p.add_argument("--data", default=None, help="keep the rig's data and logs here (default: a temporary folder)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=command("bench.lock", "BenchLockConfig", errors=("nodes.runtime.errors:NodeStartError",)))
