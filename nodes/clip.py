"""A camera's clips (``--capture clip``, docs/clips.md): the window around the trigger from the
stream, each frame stamped in host time with its uncertainty, sent as JPEG in chunks.

Publishes ``shot/<s>/clip/<cam>`` (``ClipChunk``); subscribes ``shot/*/clip-ack/<cam>``
(``ClipAck``). A chunk is kept until the host acks it and sent again every
``CAMERA_RESEND_PERIOD_NS`` (as frames are). Each chunk is also in the camera's outbox
(``DATA/outbox/<cam>/<shot>.<k>.clip``, beside the stills' ``<shot>.frame``) until the whole clip
is acked ``complete`` (or refused for good), so a camera restarted before that sends it again.
"""

from __future__ import annotations

import threading
import time

from nodes.sources import Captured
from protocol.errors import ProtocolError
from protocol.constants import (
    CAMERA_RESEND_PERIOD_NS,
    CLIP_AFTER_S,
    CLIP_BEFORE_S,
    MAX_CLIP_CHUNK_BYTES,
    NS_PER_S,
)
from protocol.messages import ClipAck, ClipChunk, Shoot, decode, encode
from viewsynth.camera import write_atomic

CHUNK_BUDGET_BYTES = MAX_CLIP_CHUNK_BYTES - 64 * 1024  # room for the chunk's other fields


def clip_window_s(settings: dict, before_s: float = CLIP_BEFORE_S, after_s: float = CLIP_AFTER_S) -> tuple[float, float]:
    """(before, after) seconds of a shot's clip: the shot's settings, else the camera's own."""
    b, a = settings.get("clip_before_s", before_s), settings.get("clip_after_s", after_s)
    return (float(b) if isinstance(b, (int, float)) and b >= 0 else before_s,
            float(a) if isinstance(a, (int, float)) and a >= 0 else after_s)


def split_chunks(sizes: list[int], budget_bytes: int = CHUNK_BUDGET_BYTES) -> list[tuple[int, int]]:
    """[start, stop) frame ranges of consecutive frames whose bytes fit ``budget_bytes`` (one frame at least)."""
    ranges, start, used = [], 0, 0
    for i, n in enumerate(sizes):
        if i > start and used + n > budget_bytes:
            ranges.append((start, i))
            start, used = i, 0
        used += n
    if sizes:
        ranges.append((start, len(sizes)))
    return ranges


class ClipSender:
    """One camera's clips awaiting the host's acks. ``camera``: the ``nodes.camera.Camera``."""

    def __init__(self, camera, encode_jpeg):
        self.camera, self.encode_jpeg = camera, encode_jpeg
        self.node = camera.node
        self.lock = threading.Lock()
        self.pending: dict[str, dict[int, ClipChunk]] = {}   # shot -> chunk -> chunk not acked
        self.last_sent_ns: dict[tuple[str, int], int] = {}

    # -- capture ---------------------------------------------------------------------------
    def capture(self, msg: Shoot, method: str) -> None:
        """Record the window around ``msg.capture_at_ns``, encode and send it."""
        cam, cfg = self.camera, self.camera.config
        before_s, after_s = clip_window_s(msg.settings, cfg.clip_before_s, cfg.clip_after_s)
        start_host = msg.capture_at_ns - int(before_s * NS_PER_S)
        end_host = msg.capture_at_ns + int(after_s * NS_PER_S)
        start_local, offset, _ = cam.sync.local_from_host_ns(start_host, method)
        end_local = end_host - offset
        t0 = time.perf_counter()
        frames: list[Captured] = cam.source.clip(start_local, end_local)
        render_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        jpegs, size_wh, scale = [], None, 1.0
        for f in frames:
            jpeg, size_wh, scale = self.encode_jpeg(f.image, cfg.jpeg_quality, cfg.max_width)
            jpegs.append(jpeg)
        encode_s = time.perf_counter() - t0
        host_ns, unc_ns = [], []
        for f in frames:
            est = cam.sync.estimate(f.exposure_local_ns) if method == "filtered" else None
            off = round(est.host_from_local_ns) if est is not None else offset
            host_ns.append(int(f.exposure_local_ns + off))
            unc_ns.append(int(est.uncertainty_ns) if est is not None else int(cam.sync.local_from_host_ns(
                msg.capture_at_ns, method)[2]))
        clip_extra = {"source": cfg.source, "clock_method": method, "n_frames": len(frames),
                      "frame_period_ns": int(getattr(cam.source, "frame_period_ns", 0)),
                      "before_s": before_s, "after_s": after_s, "render_s": round(render_s, 3),
                      "encode_s": round(encode_s, 3), "bytes": sum(map(len, jpegs)),
                      "cut_host_ns": cam.sync.host_now_ns() or 0}  # when the upload began (host clock)
        ranges = split_chunks([len(j) for j in jpegs])
        chunks = {k: ClipChunk(
            shot=msg.shot, cam=self.node.id, capture_at_ns=msg.capture_at_ns, window_start_ns=start_host,
            window_end_ns=end_host, chunk=k, n_chunks=len(ranges), n_frames=len(frames), first_index=a,
            jpegs=jpegs[a:b], frame_host_ns=host_ns[a:b], uncertainty_ns=unc_ns[a:b], image_size_wh=list(size_wh),
            focal_px_guess=float(frames[0].focal_px_guess * scale), host_from_local_ns=int(offset),
            extra=[cam.controls.frame_extra(f.extra) for f in frames[a:b]], clip_extra=clip_extra)
            for k, (a, b) in enumerate(ranges)}
        with self.lock:
            self.pending[msg.shot] = chunks
        self.spool(chunks.values())
        self.node.log.info("shot %s: clip of %d frames (%.1f MB, %d chunks) cut in %.1f s, encoded in %.1f s",
                           msg.shot, len(frames), clip_extra["bytes"] / 1e6, len(ranges), render_s, encode_s)
        if cfg.sim_upload_delay_s > 0:
            time.sleep(cfg.sim_upload_delay_s)  # a slow uplink (simulation): the clip waits in the outbox
        for k in chunks:
            self.send(msg.shot, k)

    # -- outbox ----------------------------------------------------------------------------
    def _outbox_path(self, shot: str, k: int):
        return self.camera.outbox / f"{shot}.{k}.clip"

    def spool(self, chunks) -> None:
        """Each chunk to the outbox (before its first upload: a restart resends it)."""
        for c in chunks:
            try:
                write_atomic(self._outbox_path(c.shot, c.chunk), encode(c))
            except (OSError, ProtocolError) as exc:
                self.node.log.warning("shot %s: clip chunk %d kept in memory only (outbox: %s)", c.shot, c.chunk, exc)

    def unspool(self, shot: str) -> None:
        """The shot's chunks out of the outbox (the clip is acked complete, or refused for good)."""
        for path in self.camera.outbox.glob(f"{shot}.*.clip") if self.camera.outbox.is_dir() else []:
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                self.node.log.warning("shot %s: outbox entry %s not removed: %s", shot, path.name, exc)

    def load_outbox(self) -> list[str]:
        """Clips an earlier run of this camera cut and the host never acked complete; each chunk is
        due at once (the resend loop sends it)."""
        outbox = self.camera.outbox
        loaded: dict[str, dict[int, ClipChunk]] = {}
        for path in sorted(outbox.glob("*.clip")) if outbox.is_dir() else []:
            try:
                chunk = decode(path.read_bytes(), ClipChunk)
            except (OSError, ProtocolError) as exc:
                self.node.log.warning("outbox entry %s dropped: %s", path.name, exc)
                path.unlink(missing_ok=True)
                continue
            if chunk.cam == self.node.id:
                loaded.setdefault(chunk.shot, {})[chunk.chunk] = chunk
        with self.lock:
            for shot, chunks in loaded.items():
                self.pending[shot] = chunks
                for k in chunks:
                    self.last_sent_ns[(shot, k)] = 0
        if loaded:
            self.node.log.info("outbox: %d clip(s) of an earlier run to deliver: %s", len(loaded),
                               ", ".join(f"{s} ({len(c)} chunks)" for s, c in loaded.items()))
        return list(loaded)

    # -- upload ----------------------------------------------------------------------------
    def send(self, shot: str, k: int) -> None:
        with self.lock:
            chunk = self.pending.get(shot, {}).get(k)
            if chunk is None:
                return
            self.last_sent_ns[(shot, k)] = time.monotonic_ns()
            attempt = chunk.attempt
            chunk.attempt += 1
        self.camera.upload_sleep(sum(map(len, chunk.jpegs)))
        self.node.publish(self.node.keys.clip(shot, self.node.id), ClipChunk(**{**chunk.__dict__, "attempt": attempt}))

    def on_ack(self, msg: ClipAck, key: str) -> None:
        if msg.cam != self.node.id:
            return
        drop = False
        with self.lock:
            chunks = self.pending.get(msg.shot)
            if chunks is None:
                return
            if msg.complete or (not msg.stored and not msg.retry):
                if not msg.stored:
                    self.node.log.error("shot %s: host refused the clip: %s", msg.shot, msg.reason)
                for k in chunks:
                    self.last_sent_ns.pop((msg.shot, k), None)
                self.pending.pop(msg.shot, None)
                drop = True
            elif not msg.stored:
                # Not stored for now (a full disk, a host fault): the host let the clip go, so
                # every chunk is due again.
                for k in chunks:
                    self.last_sent_ns[(msg.shot, k)] = 0
            elif msg.stored:
                # Held by the host (in memory until the clip is whole): no resend, but kept until
                # the clip is complete, so a host restart gets it again (``resend_all``).
                self.last_sent_ns.pop((msg.shot, msg.chunk), None)
        if drop:
            self.unspool(msg.shot)

    def resend_all(self) -> None:
        """Every chunk not yet part of a complete clip (the host is back)."""
        with self.lock:
            due = [(s, k) for s, chunks in self.pending.items() for k in chunks]
        for shot, k in due:
            self.send(shot, k)

    def resend_loop(self) -> None:
        while not self.node.wait(0.25):
            now = time.monotonic_ns()
            with self.lock:
                due = [sk for sk, t in self.last_sent_ns.items() if now - t >= CAMERA_RESEND_PERIOD_NS]
            for shot, k in due:
                self.node.log.info("shot %s: clip chunk %d not acked yet, sending again", shot, k)
                self.send(shot, k)
