"""The console's requests to the gateway's browser cameras: leased thumbnails and the exposure lock.

``cmd/preview-request`` and ``cmd/camera-settings`` reach the gateway (as the ``web`` user) and go
to each connected page as ``web_preview_request`` / ``web_camera_settings``; a page's thumbnail
(``web_preview_begin`` + one binary message) goes out on ``preview/web-<n>``, its answer
(``web_settings_reply``) on ``settings/web-<n>`` and into the evidence of its next frames. A lock
is kept by the gateway too and applied again to a page that reconnects, until an unlock.

Runs on the gateway's event loop like the rest of its state (Zenoh callbacks hand over with ``_soon``).
"""

from __future__ import annotations

import logging
import time

from protocol.messages import (
    CameraSettings,
    CameraSettingsReply,
    Preview,
    PreviewRequest,
    WebCameraSettings,
    WebPreviewBegin,
    WebPreviewRequest,
    WebSettingsReply,
)

log = logging.getLogger("web")


class BrowserControls:
    """Previews and settings of the browser cameras of one gateway (``gw`` a ``Gateway``)."""

    def __init__(self, gw):
        self.gw = gw
        self.lease: PreviewRequest | None = None
        self.lease_until_mono = 0.0
        self.lock: CameraSettings | None = None      # the lock in force (None: auto)

    def attach(self, node) -> None:
        """(Main thread) Subscribe on the gateway's rig session."""
        gw = self.gw
        node.subscribe(node.keys.preview_request, lambda m, k: gw._soon(self.on_preview_request, m), PreviewRequest)
        node.subscribe(node.keys.camera_settings, lambda m, k: gw._soon(self.on_settings, m), CameraSettings)

    # -- rig -> pages ---------------------------------------------------------------------
    def _lease_msg(self) -> WebPreviewRequest | None:
        left_ms = int((self.lease_until_mono - time.monotonic()) * 1000)
        if self.lease is None or left_ms <= 0:
            return None
        return WebPreviewRequest(left_ms, self.lease.interval_ms, self.lease.max_width_px)

    def on_preview_request(self, msg: PreviewRequest) -> None:
        self.lease = msg if msg.lease_ms else None
        self.lease_until_mono = time.monotonic() + msg.lease_ms / 1000
        out = self._lease_msg() or WebPreviewRequest(0)
        for c in self.gw.cams.values():
            if c.ws is not None and c.camera_ok:
                self.gw.send(c.ws, out)

    def _page_settings(self, msg: CameraSettings) -> WebCameraSettings:
        return WebCameraSettings(msg.request_id, msg.mode, msg.exposure_us, msg.iso, msg.wb_kelvin)

    def on_settings(self, msg: CameraSettings) -> None:
        mine = [c for c in self.gw.cams.values() if c.announced and (not msg.cams or c.cam in msg.cams)]
        if msg.mode == "lock" and not msg.cams:
            self.lock = msg
        elif msg.mode == "unlock" and not msg.cams:
            self.lock = None
        for c in mine:
            self.gw.send(c.ws, self._page_settings(msg))
        if mine and msg.mode != "report":
            log.info("camera settings %s (%s) sent to %s", msg.mode, msg.request_id, ", ".join(c.cam for c in mine))

    def camera_ready(self, c) -> None:
        """A page's camera is on: the lease running and the lock in force reach it too."""
        lease = self._lease_msg()
        if lease is not None:
            self.gw.send(c.ws, lease)
        if self.lock is not None:
            self.gw.send(c.ws, self._page_settings(self.lock))

    # -- pages -> rig ---------------------------------------------------------------------
    def preview_begin(self, c, msg: WebPreviewBegin) -> None:
        c.preview_begin = msg

    def preview_data(self, c, data: bytes) -> None:
        begin, c.preview_begin = c.preview_begin, None
        node = self.gw.node
        if len(data) != begin.size_bytes or data[:3] != b"\xff\xd8\xff":
            log.warning("%s: a thumbnail of %d bytes (announced %d) that is not a JPEG: dropped", c.cam, len(data),
                        begin.size_bytes)
            return
        if node is not None and c.announced:
            self.gw._rig_call(node.publish, node.keys.preview(c.cam), Preview(c.cam, data, self.gw.host_now_ns() or 0))

    def settings_reply(self, c, msg: WebSettingsReply) -> None:
        c.camera_settings = {"locked": msg.locked, "locked_values": dict(msg.applied) if msg.mode == "lock" else
                             ({} if msg.mode == "unlock" else c.camera_settings.get("locked_values", {})),
                             "unsupported": dict(msg.unsupported), "request_id": msg.request_id,
                             "current": dict(msg.current)}
        node = self.gw.node
        if node is not None and c.announced:
            reply = CameraSettingsReply(c.cam, msg.request_id, msg.mode, msg.locked, dict(msg.applied),
                                        dict(msg.unsupported), dict(msg.current))
            self.gw._rig_call(node.publish, node.keys.settings(c.cam), reply)
        if msg.mode != "report":
            log.info("%s: settings %s applied %s%s", c.cam, msg.mode, msg.applied or "-",
                     f", unsupported {sorted(msg.unsupported)}" if msg.unsupported else "")
