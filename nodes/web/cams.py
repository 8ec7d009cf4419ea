"""A browser camera's state at the gateway, and the pure steps from its messages to the rig's.

The browser's clock estimate is a ``ClockEstimator`` run here on exchanges stamped with the
gateway's host time, so it comes out as ``host_from_browser`` directly; the gateway's own
uncertainty (``gateway``, its ``HostClockSync`` estimate) adds in quadrature.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from protocol.clock import ClockEstimate, ClockEstimator
from protocol.constants import MAX_IMAGE_SIDE_PX, NS_PER_S
from protocol.errors import ProtocolError
from protocol.messages import (
    ClockReport,
    Frame,
    Shoot,
    WebClipBegin,
    WebSync,
    WebUploadBegin,
)

# A browser's exchanges jitter by milliseconds (event loop, timer coarsening): fit a drift only
# over a window this long, where it is pinned; shorter windows take the weighted mean.
BROWSER_DRIFT_SPAN_NS = 20 * NS_PER_S
# A page's bursts stay short (a phone reconnecting mid-upload re-syncs before it sends): the node
# cameras' 96 / 24 serve their young window's drift fit, which a browser does not make (20 s span).
BROWSER_BURST_COUNT = 24
BROWSER_RESYNC_BURST_COUNT = 8


def browser_estimator() -> ClockEstimator:
    return ClockEstimator(min_drift_span_ns=BROWSER_DRIFT_SPAN_NS)


@dataclass
class Upload:
    begin: WebUploadBegin | WebClipBegin            # a photo, or a clip's frames (nodes.web.clipupload)
    buf: bytearray = field(default_factory=bytearray)
    begin_host_ns: int = 0                          # host clock: when the begin arrived (0 = not synced)


@dataclass
class WebCam:
    """One browser camera, kept across its reconnects (same id while the page keeps its token).

    Owned by the gateway's event loop: only code running on it reads or changes it.
    """

    cam: str
    token: str
    ws: object = None                                # the page's ServerConnection while connected
    peer: str = ""
    user_agent: str = ""
    camera_ok: bool = False
    size_wh: list[int] = field(default_factory=list)
    estimator: ClockEstimator = field(default_factory=browser_estimator)
    exchanges: dict[int, tuple[int, int, int]] = field(default_factory=dict)   # seq -> (t0, t1, t2) in us
    lost: int = 0
    announced: bool = False                          # its liveliness token is declared (a camera of the rig)
    next_burst_mono: float = 0.0
    shoots: dict[str, Shoot] = field(default_factory=dict)
    upload: Upload | None = None
    pending: dict[str, Frame] = field(default_factory=dict)     # at the gateway, not yet acknowledged
    last_sent_ns: dict[str, int] = field(default_factory=dict)
    stored: set[str] = field(default_factory=set)               # acknowledged by the host
    refused: dict[str, str] = field(default_factory=dict)       # shot -> the host's reason
    missed: dict[str, Shoot] = field(default_factory=dict)      # triggers that came while it reconnected
    sync_logged: bool = False                                   # the first sync of this connection was logged
    preview_begin: object = None                                # a web_preview_begin whose JPEG comes next
    camera_settings: dict = field(default_factory=dict)         # its last settings answer (frame evidence)

    def ready_for_shots(self) -> bool:
        return self.ws is not None and self.announced and self.estimator.ready()

    def new_connection(self, ws, peer: str, user_agent: str) -> None:
        """A new connection of this page: perhaps a new path, and a clock that slept."""
        self.ws, self.peer, self.user_agent = ws, peer, user_agent
        self.camera_ok = False
        self.estimator = browser_estimator()
        self.exchanges.clear()
        self.upload = None
        self.next_burst_mono = 0.0
        self.sync_logged = False
        self.preview_begin = None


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


def frame_from_upload(c: WebCam, b: WebUploadBegin, jpeg: bytes, size_wh: tuple[int, int],
                      gateway: ClockEstimate | None, gateway_id: str) -> Frame:
    """The rig's Frame of a checked upload: the photo's instant on the host's clock by the
    browser's estimate at that instant; raises ProtocolError when the browser is not synchronised."""
    if not c.estimator.ready():
        raise ProtocolError("the browser's clock is not synchronised: the photo has no usable time")
    frame_local_ns = b.frame_local_us * 1000
    est = c.estimator.estimate(frame_local_ns)
    shoot = c.shoots.get(b.shot)
    g_unc = gateway.uncertainty_ns if gateway is not None else 0.0
    offset_ns = int(round(est.host_from_local_ns))
    capture_at_ns = shoot.capture_at_ns if shoot is not None else b.capture_at_us * 1000
    frame_host_ns = frame_local_ns + offset_ns
    return Frame(
        shot=b.shot, cam=c.cam, jpeg=jpeg, image_size_wh=list(size_wh), focal_px_guess=0.0,
        capture_at_ns=capture_at_ns, frame_host_ns=frame_host_ns, residual_ns=frame_host_ns - capture_at_ns,
        host_from_local_ns=offset_ns, offset_uncertainty_ns=int(math.hypot(est.uncertainty_ns, g_unc)),
        wake_late_ns=b.wake_late_us * 1000, capture_mode=b.capture_mode,
        source=f"web {c.user_agent[:200]}",
        extra={"web": {
            "gateway": gateway_id, "page_attempt": b.attempt, "frame_local_us": b.frame_local_us,
            "target_local_us": b.target_local_us, "page_host_from_local_us": b.host_from_local_us,
            "browser_uncertainty_ns": int(est.uncertainty_ns), "gateway_uncertainty_ns": int(g_unc),
            "gateway_host_from_local_ns": int(gateway.host_from_local_ns) if gateway is not None else 0,
            "samples": est.samples, "lost": c.lost, "page": b.evidence,
        }, "camera_settings": dict(c.camera_settings)},
    )


def browser_sync(c: WebCam, gateway: ClockEstimate, host_now_ns: int) -> tuple[ClockReport, WebSync]:
    """The browser's ``sync/<cam>`` report and the page's WebSync: the browser's estimate with the
    gateway's uncertainty, delays and bounds added (the two hops in series)."""
    est = c.estimator.estimate()
    b_local_ns = host_now_ns - int(est.host_from_local_ns)  # the browser's clock now
    unc = math.hypot(est.uncertainty_ns, gateway.uncertainty_ns)
    delay = est.delay_ns + gateway.delay_ns
    report = ClockReport(c.cam, int(round(est.host_from_local_ns)), int(unc),
                         int(est.asymmetry_bound_ns + gateway.asymmetry_bound_ns), int(delay),
                         int(est.max_delay_ns + gateway.max_delay_ns), est.host_from_local_drift_ppm, est.samples,
                         c.lost, c.estimator.steps, b_local_ns)
    return report, WebSync(int(round(est.host_from_local_ns / 1000)), unc / 1000, delay / 1000, est.samples, c.lost)
