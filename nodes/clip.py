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
from protocol.constants import (
    CAMERA_RESEND_PERIOD_NS,
    CLIP_AFTER_S,
    CLIP_BEFORE_S,
    MAX_CLIP_CHUNK_BYTES,
    NS_PER_S,
)
from protocol.errors import ProtocolError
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


def clip_chunks(shot: str, cam: str, capture_at_ns: int, window_ns: tuple[int, int], jpegs: list[bytes],
                frame_host_ns: list[int], uncertainty_ns: list[int], image_size_wh: list[int], focal_px_guess: float,
                host_from_local_ns: int, extra: list[dict], clip_extra: dict) -> dict[int, ClipChunk]:
    """A clip's ``ClipChunk`` messages by chunk index: consecutive frames, each chunk within
    ``CHUNK_BUDGET_BYTES`` (``split_chunks``). Per-frame lists are in the camera's order; times on
    the host's clock, ns; ``window_ns`` is (start, end) on the host's clock."""
    ranges = split_chunks([len(j) for j in jpegs])
    return {k: ClipChunk(
        shot=shot, cam=cam, capture_at_ns=capture_at_ns, window_start_ns=window_ns[0], window_end_ns=window_ns[1],
        chunk=k, n_chunks=len(ranges), n_frames=len(jpegs), first_index=a, jpegs=jpegs[a:b],
        frame_host_ns=frame_host_ns[a:b], uncertainty_ns=uncertainty_ns[a:b], image_size_wh=list(image_size_wh),
        focal_px_guess=float(focal_px_guess), host_from_local_ns=int(host_from_local_ns), extra=extra[a:b],
        clip_extra=clip_extra) for k, (a, b) in enumerate(ranges)}


class ClipOutbox:
    """Clips awaiting the host's acks, by (shot, camera): a camera's own, or a gateway's browser cameras'.

    ``node``: the session they go out on (the gateway sets it when it reaches the rig; None: kept,
    sent again once it is set); ``upload_sleep(n_bytes)``: a simulated uplink; ``on_done(shot, cam,
    stored, reason)``: the host holds the whole clip (stored) or refused it for good;
    ``spool_root``: an outbox folder (``DATA/outbox``) where each chunk is also kept, as
    ``<cam>/<shot>.<k>.clip``, until then (``load_outbox`` after a restart), or None.
    """

    def __init__(self, node, log, upload_sleep=None, on_done=None, spool_root=None):
        self.node, self.log = node, log
        self.upload_sleep, self.on_done, self.spool_root = upload_sleep, on_done, spool_root
        self.lock = threading.Lock()
        self.pending: dict[tuple[str, str], dict[int, ClipChunk]] = {}   # (shot, cam) -> chunk -> chunk not acked
        self.last_sent_ns: dict[tuple[str, str, int], int] = {}

    def add(self, chunks: dict[int, ClipChunk], hold_s: float = 0.0) -> None:
        """Keep a clip's chunks until the host acks them (in the outbox too), and send each
        (after ``hold_s``: a slow uplink in simulation, the clip waits in the outbox)."""
        first = chunks[0]
        with self.lock:
            self.pending[(first.shot, first.cam)] = chunks
        self.spool(chunks.values())
        if hold_s > 0:
            time.sleep(hold_s)
        for k in chunks:
            self.send(first.shot, first.cam, k)

    # -- outbox on disk --------------------------------------------------------------------
    def spool(self, chunks) -> None:
        """Each chunk to the outbox before its first upload (a restart sends it again)."""
        for c in chunks if self.spool_root is not None else ():
            try:
                write_atomic(self.spool_root / c.cam / f"{c.shot}.{c.chunk}.clip", encode(c))
            except (OSError, ProtocolError) as exc:
                self.log.warning("shot %s: clip chunk %d of %s kept in memory only (outbox: %s)", c.shot, c.chunk,
                                 c.cam, exc)

    def unspool(self, shot: str, cam: str) -> None:
        """The clip's chunks out of the outbox (acked complete, or refused for good)."""
        folder = self.spool_root / cam if self.spool_root is not None else None
        for path in folder.glob(f"{shot}.*.clip") if folder is not None and folder.is_dir() else []:
            try:
                path.unlink()
            except FileNotFoundError:
                pass
            except OSError as exc:
                self.log.warning("shot %s: outbox entry %s not removed: %s", shot, path.name, exc)

    def load_outbox(self, cam: str) -> list[str]:
        """The clips of ``cam`` an earlier run kept and the host never acked complete; each chunk
        is due at once (the resend loop sends it). Returns their shots."""
        folder = self.spool_root / cam if self.spool_root is not None else None
        loaded: dict[str, dict[int, ClipChunk]] = {}
        for path in sorted(folder.glob("*.clip")) if folder is not None and folder.is_dir() else []:
            try:
                chunk = decode(path.read_bytes(), ClipChunk)
            except (OSError, ProtocolError) as exc:
                self.log.warning("outbox entry %s dropped: %s", path.name, exc)
                path.unlink(missing_ok=True)
                continue
            if chunk.cam == cam:
                loaded.setdefault(chunk.shot, {})[chunk.chunk] = chunk
        with self.lock:
            for shot, chunks in loaded.items():
                self.pending[(shot, cam)] = chunks
                for k in chunks:
                    self.last_sent_ns[(shot, cam, k)] = 0
        if loaded:
            self.log.info("outbox: %d clip(s) of an earlier run to deliver: %s", len(loaded),
                          ", ".join(f"{s} ({len(c)} chunks)" for s, c in loaded.items()))
        return list(loaded)

    def send(self, shot: str, cam: str, k: int) -> None:
        node = self.node
        with self.lock:
            chunk = self.pending.get((shot, cam), {}).get(k)
            if chunk is None:
                return
            self.last_sent_ns[(shot, cam, k)] = time.monotonic_ns()
            if node is None:
                return  # not on the rig now: due again when it is (resend_all)
            attempt = chunk.attempt
            chunk.attempt += 1
        if self.upload_sleep is not None:
            self.upload_sleep(sum(map(len, chunk.jpegs)))
        node.publish(node.keys.clip(shot, cam), ClipChunk(**{**chunk.__dict__, "attempt": attempt}))

    def on_ack(self, msg: ClipAck, key: str) -> None:
        clip, done = (msg.shot, msg.cam), False
        with self.lock:
            chunks = self.pending.get(clip)
            if chunks is None:
                return
            if msg.complete or (not msg.stored and not msg.retry):
                if not msg.stored:
                    self.log.error("shot %s: host refused the clip of %s: %s", msg.shot, msg.cam, msg.reason)
                for k in chunks:
                    self.last_sent_ns.pop((*clip, k), None)
                self.pending.pop(clip, None)
                done = True
            elif not msg.stored:
                # Not stored for now (a full disk, a host fault): the host let the clip go, so
                # every chunk is due again.
                for k in chunks:
                    self.last_sent_ns[(*clip, k)] = 0
            elif msg.stored:
                # Held by the host (in memory until the clip is whole): no resend, but kept until
                # the clip is complete, so a host restart gets it again (``resend_all``).
                self.last_sent_ns.pop((*clip, msg.chunk), None)
        if done:
            self.unspool(msg.shot, msg.cam)
        if done and self.on_done is not None:
            self.on_done(msg.shot, msg.cam, msg.stored, msg.reason)

    def resend_all(self) -> None:
        """Every chunk not yet part of a complete clip (the host is back)."""
        with self.lock:
            due = [(*clip, k) for clip, chunks in self.pending.items() for k in chunks]
        for shot, cam, k in due:
            self.send(shot, cam, k)

    def resend_loop(self, node=None) -> None:
        """Until ``node`` (default: this outbox's) stops: each chunk not acked within ``CAMERA_RESEND_PERIOD_NS`` again."""
        node = node or self.node
        while not node.wait(0.25):
            now = time.monotonic_ns()
            with self.lock:
                due = [sck for sck, t in self.last_sent_ns.items() if now - t >= CAMERA_RESEND_PERIOD_NS]
            for shot, cam, k in due:
                self.log.info("shot %s: clip chunk %d of %s not acked yet, sending again", shot, k, cam)
                self.send(shot, cam, k)


class ClipSender(ClipOutbox):
    """One camera's clips: cut from its source, then the outbox's. ``camera``: the ``nodes.camera.Camera``."""

    def __init__(self, camera, encode_jpeg):
        super().__init__(camera.node, camera.node.log, camera.upload_sleep, spool_root=camera.outbox.parent)
        self.camera, self.encode_jpeg = camera, encode_jpeg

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
        chunks = clip_chunks(msg.shot, self.node.id, msg.capture_at_ns, (start_host, end_host), jpegs, host_ns, unc_ns,
                             list(size_wh), frames[0].focal_px_guess * scale, offset,
                             [cam.controls.frame_extra(f.extra) for f in frames], clip_extra)
        self.node.log.info("shot %s: clip of %d frames (%.1f MB, %d chunks) cut in %.1f s, encoded in %.1f s",
                           msg.shot, len(frames), clip_extra["bytes"] / 1e6, len(chunks), render_s, encode_s)
        self.add(chunks, hold_s=cfg.sim_upload_delay_s)
