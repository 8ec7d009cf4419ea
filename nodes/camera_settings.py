"""A camera node's console side: exposure / white-balance lock and leased aiming thumbnails.

``cmd/camera-settings`` (``CameraSettings``) is applied to the camera's source and answered on
``settings/<cam>`` with what was applied and what not; the lock is kept until an unlock and
recorded in every frame's evidence (``extra.camera_settings``). ``cmd/preview-request``
(``PreviewRequest``) makes the camera send thumbnails on ``preview/<cam>`` until its lease ends,
so they stop by themselves when the console that renews it closes.

How each source applies a lock: the simulated camera changes its simulated exposure
(``sim.exposure``); an OpenCV device sets its ``CAP_PROP_*`` (the driver says which it took);
file sources (video, folder) have what they recorded and refuse every field.
"""

from __future__ import annotations

import threading
import time

import cv2

from protocol.messages import (
    SETTINGS_FIELDS,
    CameraSettings,
    CameraSettingsReply,
    Preview,
    PreviewRequest,
)

FILE_SOURCE_REASON = "a recorded source: its exposure and white balance are what was recorded"
# OpenCV property per field, and the factor from our unit to the property's (V4L2: exposure in 100 us).
OPENCV_PROPS = {"exposure_us": (cv2.CAP_PROP_EXPOSURE, 0.01), "iso": (cv2.CAP_PROP_ISO_SPEED, 1.0),
                "wb_kelvin": (cv2.CAP_PROP_WB_TEMPERATURE, 1.0)}
V4L2_MANUAL_EXPOSURE, V4L2_AUTO_EXPOSURE = 1, 3


class RenderWithExposure:
    """A simulated camera's scene renderer seen through its ``SimExposure`` (everything else passes through)."""

    def __init__(self, renderer, exposure):
        self._renderer, self.exposure = renderer, exposure

    def render(self, true_ns: int):
        return self.exposure.apply(self._renderer.render(true_ns))

    def __getattr__(self, name):
        return getattr(self._renderer, name)


def attach_sim_exposure(source, seed: int, index: int, spread: float) -> None:
    """Give a ``SimSource`` its seeded auto exposure (``sim.exposure.auto_settings``) and a lock."""
    from sim.exposure import (  # the simulator only for a simulated camera
        SimExposure,
        auto_settings,
    )

    source.exposure = SimExposure(auto_settings(seed, index, spread))
    source.renderer = RenderWithExposure(source.renderer, source.exposure)


class CameraControls:
    """The settings and preview-lease state of one camera node (``source`` its ``nodes.sources`` source)."""

    def __init__(self, node, source, clock, encode_jpeg):
        """``encode_jpeg(rgb, quality, max_width) -> (bytes, wh, scale)``: the camera's JPEG encoder."""
        self.node, self.source, self.clock, self.encode_jpeg = node, source, clock, encode_jpeg
        self.lock = threading.Lock()
        self.locked: dict[str, float] = {}          # field -> value locked (empty: auto)
        self.unsupported: dict[str, str] = {}
        self.request_id = ""
        self.preview_until_mono = 0.0
        self.preview_interval_s = 1.0
        self.preview_width_px = 240

    # -- settings -----------------------------------------------------------------------
    def on_settings(self, msg: CameraSettings, key: str) -> None:
        if msg.cams and self.node.id not in msg.cams:
            return
        values = {f: getattr(msg, f) for f in SETTINGS_FIELDS if getattr(msg, f) > 0}
        applied: dict[str, float] = {}
        unsupported: dict[str, str] = {}
        if msg.mode == "lock":
            applied, unsupported = self._lock(values)
        elif msg.mode == "unlock":
            self._unlock()
        with self.lock:
            if msg.mode == "lock":
                self.locked.update(applied)
                self.unsupported = unsupported
            elif msg.mode == "unlock":
                self.locked, self.unsupported = {}, {}
            self.request_id = msg.request_id if msg.mode != "report" else self.request_id
            locked = bool(self.locked)
        reply = CameraSettingsReply(self.node.id, msg.request_id, msg.mode, locked, applied, unsupported,
                                    self.current())
        self.node.publish(self.node.keys.settings(self.node.id), reply)
        if msg.mode != "report":
            self.node.log.info("camera settings %s (%s): applied %s%s", msg.mode, msg.request_id, applied or "-",
                               f", unsupported {sorted(unsupported)}" if unsupported else "")

    def _lock(self, values: dict[str, float]) -> tuple[dict[str, float], dict[str, str]]:
        exposure = getattr(self.source, "exposure", None)
        if exposure is not None:  # the simulated camera
            return exposure.lock(values), {}
        cap = getattr(self.source, "cap", None)
        if cap is not None:
            return self._lock_opencv(cap, values)
        return {}, {f: FILE_SOURCE_REASON for f in values}

    @staticmethod
    def _lock_opencv(cap, values: dict[str, float]) -> tuple[dict[str, float], dict[str, str]]:
        applied, unsupported = {}, {}
        if "exposure_us" in values or "iso" in values:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_MANUAL_EXPOSURE)
        if "wb_kelvin" in values:
            cap.set(cv2.CAP_PROP_AUTO_WB, 0)
        for name, value in values.items():
            prop, factor = OPENCV_PROPS[name]
            if cap.set(prop, value * factor):
                applied[name] = value
            else:
                unsupported[name] = f"the device refused CAP_PROP {prop} (its driver has no manual {name})"
        return applied, unsupported

    def _unlock(self) -> None:
        exposure = getattr(self.source, "exposure", None)
        if exposure is not None:
            exposure.unlock()
            return
        cap = getattr(self.source, "cap", None)
        if cap is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_AUTO_EXPOSURE)
            cap.set(cv2.CAP_PROP_AUTO_WB, 1)

    def current(self) -> dict[str, float]:
        """The values in use, where the source can tell."""
        exposure = getattr(self.source, "exposure", None)
        if exposure is not None:
            return exposure.current()
        cap = getattr(self.source, "cap", None)
        if cap is None:
            return {}
        out = {}
        for name, (prop, factor) in OPENCV_PROPS.items():
            value = cap.get(prop)
            if value > 0:
                out[name] = float(value) / factor
        return out

    def frame_extra(self, extra: dict) -> dict:
        """A frame's ``extra`` with the settings it was taken with (and, simulated, in ``extra.sim`` for its truth)."""
        with self.lock:
            record = {"locked": bool(self.locked), "locked_values": dict(self.locked),
                      "unsupported": dict(self.unsupported), "request_id": self.request_id, "current": self.current()}
        out = {**extra, "camera_settings": record}
        if isinstance(extra.get("sim"), dict) and getattr(self.source, "exposure", None) is not None:
            out["sim"] = {**extra["sim"], "exposure": record["current"]}
        return out

    # -- previews -----------------------------------------------------------------------
    def on_preview_request(self, msg: PreviewRequest, key: str) -> None:
        with self.lock:
            first = self.preview_until_mono < time.monotonic()
            self.preview_until_mono = time.monotonic() + msg.lease_ms / 1000
            self.preview_interval_s = msg.interval_ms / 1000
            self.preview_width_px = msg.max_width_px
        if first and msg.lease_ms:
            self.node.log.info("thumbnails for %s every %.1f s (lease %.0f s)", msg.requester,
                               msg.interval_ms / 1000, msg.lease_ms / 1000)

    def preview_lease_loop(self) -> None:
        """Send a thumbnail every interval while a lease runs."""
        while not self.node.wait(0.1):
            with self.lock:
                active = time.monotonic() < self.preview_until_mono
                interval, width = self.preview_interval_s, self.preview_width_px
            if not active:
                continue
            img = self.source.preview()
            if img is not None:
                jpeg, _, _ = self.encode_jpeg(img, 60, width)
                self.node.publish(self.node.keys.preview(self.node.id), Preview(self.node.id, jpeg, self.clock.now_ns()))
            self.node.wait(max(0.0, interval - 0.1))
