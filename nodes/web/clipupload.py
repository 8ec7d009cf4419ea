"""A browser camera's clip at the gateway (``capture: clip``, docs/clips.md "Browser cameras").

The page keeps a ring of its video frames (JPEG, each stamped on the browser's clock); after a
clip trigger's after-window it sends the window's frames: ``web_clip_begin`` (per frame its stamp,
the stamp's source and uncertainty, the JPEG's length), then the JPEGs as binary messages. Here
each frame's host time is the browser's clock estimate at that frame's own instant (as for a
photo, drift included), its uncertainty the estimate's, the gateway's and the stamp's in
quadrature; the clip goes to the host as the ``ClipChunk`` messages a camera node sends
(``nodes.clip.clip_chunks``) on ``shot/<s>/clip/web-<n>``, kept in a ``nodes.clip.ClipOutbox``
and sent again until ``shot/<s>/clip-ack/web-<n>`` says the host holds the whole clip.

Runs on the gateway's event loop like the rest of its state; the JPEG checks on a worker
thread, the Zenoh calls on the rig thread (the outbox's resend loop on its own).
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import math
import statistics
import threading

import cv2
import numpy as np

from nodes.clip import ClipOutbox, clip_chunks, clip_window_s
from nodes.web.cams import Upload, WebCam, validate_jpeg
from protocol.clock import ClockEstimate
from protocol.constants import NS_PER_S
from protocol.errors import ProtocolError
from protocol.messages import (
    ClipAck,
    ClipChunk,
    Shoot,
    WebClipBegin,
    WebUploadState,
    decode,
    encode,
    encode_json,
)

log = logging.getLogger("web")


def split_frames(data: bytes, frame_bytes: list[int]) -> list[bytes]:
    """The JPEGs of a clip upload: ``data`` is their concatenation, ``frame_bytes`` each one's length."""
    out, at = [], 0
    for n in frame_bytes:
        out.append(data[at:at + n])
        at += n
    return out


def check_frames(jpegs: list[bytes], size_wh: list[int]) -> None:
    """Every frame a JPEG of ``size_wh`` (w, h) px; raises ProtocolError naming the first that is not.

    The first frame is checked as a photo is (``validate_jpeg``), the others decoded at 1/8 scale
    (a truncated file still fails; a quarter of a full decode: 60 full decodes held a clip at the
    loaded gateway for 0.2-0.8 s) and their size compared at that scale (libjpeg rounds up).
    """
    try:
        validate_jpeg(jpegs[0], size_wh)
    except ProtocolError as exc:
        raise ProtocolError(f"clip frame 0: {exc}") from None
    w, h = size_wh
    for i, jpeg in enumerate(jpegs[1:], 1):
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8) \
            if jpeg[:3] == b"\xff\xd8\xff" else None
        if img is None:
            raise ProtocolError(f"clip frame {i}: not a JPEG, or it does not decode")
        if img.shape != (-(-h // 8), -(-w // 8)):
            raise ProtocolError(f"clip frame {i}: about {img.shape[1] * 8}x{img.shape[0] * 8} px, not {w}x{h}")


def chunks_from_clip(c: WebCam, b: WebClipBegin, jpegs: list[bytes], shoot: Shoot | None,
                     gateway: ClockEstimate | None, gateway_id: str, begin_host_ns: int,
                     received_host_ns: int) -> dict[int, ClipChunk]:
    """The rig's ``ClipChunk`` messages of a checked clip upload; raises ProtocolError when the
    browser is not synchronised.

    Convention: host = browser local + host_from_local, by the browser's estimate at each frame's
    stamp. The window is the shot's (``shoot``, as the gateway forwarded it), else the page's.
    ``begin_host_ns`` / ``received_host_ns``: when the gateway got the ``web_clip_begin`` and the
    last byte (host clock, ns; the upload's time is recorded with the clip).
    """
    if not c.estimator.ready():
        raise ProtocolError("the browser's clock is not synchronised: the clip has no usable times")
    capture_at_ns = shoot.capture_at_ns if shoot is not None else b.capture_at_us * 1000
    before_s, after_s = clip_window_s(shoot.settings if shoot is not None else {}, b.clip_before_s, b.clip_after_s)
    window_ns = (capture_at_ns - int(before_s * NS_PER_S), capture_at_ns + int(after_s * NS_PER_S))
    g_unc = gateway.uncertainty_ns if gateway is not None else 0.0
    host_ns, unc_ns, extra = [], [], []
    for i, local_us in enumerate(b.frame_local_us):
        est = c.estimator.estimate(local_us * 1000)
        stamp_unc_ns = b.stamp_uncertainty_us[i] * 1000
        host_ns.append(local_us * 1000 + round(est.host_from_local_ns))
        unc_ns.append(int(math.sqrt(est.uncertainty_ns ** 2 + g_unc ** 2 + stamp_unc_ns ** 2)))
        web = {"frame_local_us": local_us, "stamp_source": b.stamp_source[i], "stamp_uncertainty_ns": stamp_unc_ns,
               "browser_uncertainty_ns": int(est.uncertainty_ns)}
        if b.presented_frames:
            web["presented_frames"] = b.presented_frames[i]
        extra.append({"web": web, "camera_settings": dict(c.camera_settings)})
    stamps = sorted(b.frame_local_us)
    steps_us = [t1 - t0 for t0, t1 in itertools.pairwise(stamps) if t1 > t0]
    at_instant = c.estimator.estimate((b.capture_at_us - b.host_from_local_us) * 1000)
    clip_extra = {"source": f"web {c.user_agent[:200]}", "clock_method": "browser", "n_frames": len(jpegs),
                  "frame_period_ns": int(statistics.median(steps_us) * 1000) if steps_us else 0,
                  "before_s": before_s, "after_s": after_s, "bytes": sum(map(len, jpegs)),
                  "cut_host_ns": begin_host_ns,  # when the upload began (host clock), as a camera node's
                  "received_host_ns": received_host_ns, "gateway": gateway_id,
                  "gateway_uncertainty_ns": int(g_unc), "page_attempt": b.attempt, "page": b.evidence}
    return clip_chunks(b.shot, c.cam, capture_at_ns, window_ns, jpegs, host_ns, unc_ns, list(b.image_size_wh), 0.0,
                       round(at_instant.host_from_local_ns), extra, clip_extra)


def check_chunks(chunks: dict[int, ClipChunk]) -> None:
    """Each chunk as the host will decode it (size, frames, window): a clip the host could not read is
    refused to the page now rather than sent again and again."""
    for chunk in chunks.values():
        decode(encode(chunk), ClipChunk)


class WebClips:
    """The browser cameras' clips at one gateway (``gw``: the ``Gateway``)."""

    def __init__(self, gw):
        self.gw = gw
        self.outbox = ClipOutbox(None, log, on_done=lambda *a: gw._soon(self._done, *a))
        self.held: set[tuple[str, str]] = set()      # (shot, cam) at the gateway, not yet stored; the loop's

    def attach(self, node) -> None:
        """(Main thread) The gateway reached the rig: acks in, resends out on ``node``."""
        self.outbox.node = node
        node.subscribe(f"{node.keys.root}/shot/*/clip-ack/*", self.outbox.on_ack, ClipAck)
        threading.Thread(target=self.outbox.resend_loop, args=(node,), daemon=True, name="gateway-clips").start()

    def detach(self) -> None:
        self.outbox.node = None

    def host_back(self) -> None:
        """(Loop) A host came up: every chunk not yet part of a stored clip goes again (it may have restarted)."""
        self.gw._rig_call(self.outbox.resend_all)

    async def received(self, c: WebCam, ws, up: Upload, data: bytes) -> None:
        """(Loop) A page's whole clip upload: checked, then to the host; the page hears received or refused."""
        gw, b = self.gw, up.begin
        received_host_ns = gw.host_now_ns() or 0  # its last byte, before the checks
        try:
            jpegs = split_frames(data, b.frame_bytes)
            await asyncio.to_thread(check_frames, jpegs, b.image_size_wh)  # a full decode of each frame
            gateway = gw.sync.latest() if gw.sync is not None else None
            chunks = chunks_from_clip(c, b, jpegs, c.shoots.get(b.shot), gateway, gw.node_id, up.begin_host_ns,
                                      received_host_ns)
            await asyncio.to_thread(check_chunks, chunks)
        except ProtocolError as exc:
            log.error("shot %s: clip upload from %s refused: %s", b.shot, c.cam, exc)
            c.refused[b.shot] = str(exc)
            await ws.send(encode_json(WebUploadState(b.shot, "refused", str(exc), len(data))))
            return
        self.held.add((b.shot, c.cam))
        first = chunks[0]
        times = [t for ch in chunks.values() for t in ch.frame_host_ns]
        log.info("shot %s: clip of %s received (%d frames, %.1f MB, %d chunks, %+.0f..%+.0f ms around the instant; "
                 "checked in %.0f ms)", b.shot, c.cam, len(jpegs), len(data) / 1e6, len(chunks),
                 (min(times) - first.capture_at_ns) / 1e6, (max(times) - first.capture_at_ns) / 1e6,
                 ((gw.host_now_ns() or 0) - received_host_ns) / 1e6)
        await ws.send(encode_json(WebUploadState(b.shot, "received", "at the gateway, sent to the host", len(data))))
        gw._rig_call(self.outbox.add, chunks)

    def holds(self, c: WebCam, shot: str) -> bool:
        return (shot, c.cam) in self.held

    def _done(self, shot: str, cam: str, stored: bool, reason: str) -> None:
        """(Loop) The host holds the whole clip, or refused it for good: the page is told."""
        self.held.discard((shot, cam))
        c = self.gw.cams.get(cam)
        if c is None:
            return
        if stored:
            c.stored.add(shot)
            log.info("shot %s: clip of %s stored at the host", shot, cam)
            state = WebUploadState(shot, "stored", "clip stored at the host")
        else:
            c.refused[shot] = reason
            state = WebUploadState(shot, "refused", f"the host refused the clip: {reason}")
        self.gw.send(c.ws, state)
