"""The host's side of clips (``--capture clip``, docs/clips.md): chunks in, ``clips/<cam>/<n>.jpg`` +
``clips/<cam>.json`` out, and ``frames/<cam>.jpg`` from the frame nearest the trigger, so every
still-mode stage works on a clip shot.

Subscribes ``shot/*/clip/*`` (``ClipChunk``); publishes ``shot/<s>/clip-ack/<cam>`` (``ClipAck``).
A chunk is acked when held; the clip is checked (``pipeline.clips.check_clip``: frames out of
order sorted, repeated ones and those outside the window dropped, gaps named) once it is whole,
written through ``ShotDir.write_clip``, and its trigger frame stored as a still would be
(``Host._store_frame``: the camera counts as delivered). A clip for another shot's instant, or
with no frame left, is refused with its reason in ``shot.json``'s ``rejected``; the other
cameras' clips are kept.
"""

from __future__ import annotations

import threading

import cv2
import numpy as np

from nodes.host.shots import decode_camera_upload
from pipeline.clips import ClipRejected, check_clip
from pipeline.shotdir import StoreError, check_free_space
from protocol.clock import nearest_frame_ns
from protocol.constants import NS_PER_S
from protocol.messages import ClipAck, ClipChunk, Frame


def clip_deadline_extra_ns(settings: dict) -> int:
    """What a shot's deadline gains in clip mode: the after-window (``clip_after_s``, default 1 s)."""
    if settings.get("capture_mode") != "clip":
        return 0
    after = settings.get("clip_after_s", 1.0)
    return int(float(after) * NS_PER_S) if isinstance(after, (int, float)) and after >= 0 else NS_PER_S


def assemble(chunks: dict[int, ClipChunk]) -> dict:
    """One clip from its chunks (all present): per-frame lists in the camera's order.

    Raises ClipRejected when the chunks disagree (frames overlapping or missing).
    """
    first = chunks[0]
    index, jpegs, host_ns, unc_ns, extra = [], [], [], [], []
    for k in range(first.n_chunks):
        c = chunks[k]
        index.extend(range(c.first_index, c.first_index + len(c.jpegs)))
        jpegs.extend(c.jpegs)
        host_ns.extend(c.frame_host_ns)
        unc_ns.extend(c.uncertainty_ns)
        extra.extend(c.extra or [{} for _ in c.jpegs])
    if sorted(index) != list(range(first.n_frames)):
        raise ClipRejected(f"the chunks hold frames {sorted(set(index))[:5]}... not each of 0..{first.n_frames - 1} once")
    return {"index": index, "jpegs": jpegs, "frame_host_ns": host_ns, "uncertainty_ns": unc_ns, "extra": extra}


def jpeg_decodes(jpeg: bytes) -> bool:
    # 1/8 scale reads every entropy-coded block (a truncated file fails) at a third of a full decode.
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8) is not None


class ClipStore:
    """Clips being received by the host (``host``: ``nodes.host.host.Host``)."""

    def __init__(self, host):
        self.host, self.node = host, host.node
        self.lock = threading.Lock()
        self.partial: dict[tuple[str, str], dict[int, ClipChunk]] = {}
        self.done: set[tuple[str, str]] = set()
        self.storing: set[tuple[str, str]] = set()  # whole clips being checked and written now

    def on_clip(self, payload: bytes, key: str) -> None:
        msg = decode_camera_upload(self.node, payload, key, ClipChunk, "clip chunk")  # shot/<shot>/clip/<cam>
        if msg is None:
            return
        self.host.frame_pool.submit(self._take_and_ack, msg)

    def _ack(self, msg: ClipChunk, stored: bool, reason: str = "", retry: bool = False, complete: bool = False) -> None:
        self.node.publish(self.node.keys.clip_ack(msg.shot, msg.cam),
                          ClipAck(msg.shot, msg.cam, msg.chunk, stored, reason, retry, complete))

    def _take_and_ack(self, msg: ClipChunk) -> None:
        try:
            self._take(msg)
        except Exception as exc:  # never leave a camera without an answer
            self.node.log.exception("shot %s: clip chunk %d of %s failed", msg.shot, msg.chunk, msg.cam)
            self._ack(msg, False, f"host error: {exc}", retry=True)

    def _take(self, msg: ClipChunk) -> None:
        host, clip = self.host, (msg.shot, msg.cam)
        with host.lock:
            s = host.known_shot(msg.shot)
            refused = None
            if s is None:
                refused = f"unknown shot {msg.shot}"
            elif msg.capture_at_ns != s.capture_at_ns:
                refused = (f"clip cut around {msg.capture_at_ns} ns but shot {msg.shot}'s instant is "
                           f"{s.capture_at_ns} ns (a clip for another shot)")
            delivered = s is not None and msg.cam in s.delivered
        if refused is not None:
            self.node.log.warning("shot %s: clip from %s refused: %s", msg.shot, msg.cam, refused)
            if s is not None:
                host._reject(s, msg.cam, refused)
            self._ack(msg, False, refused)
            return
        with self.lock:
            if clip in self.storing:
                return  # a resend racing the whole clip's write: that write answers
            if delivered or clip in self.done:
                whole = None
                complete_again = True
            else:
                complete_again = False
                chunks = self.partial.setdefault(clip, {})
                first = next(iter(chunks.values()), msg)
                if (first.n_chunks, first.n_frames, first.window_start_ns) != (msg.n_chunks, msg.n_frames,
                                                                               msg.window_start_ns):
                    self.partial.pop(clip, None)
                    whole = "mismatch"
                else:
                    chunks[msg.chunk] = msg
                    whole = dict(chunks) if len(chunks) == msg.n_chunks else None
                    if whole is not None:
                        self.partial.pop(clip, None)
                        self.storing.add(clip)
        if complete_again:
            self._ack(msg, True, complete=True)  # already stored: the camera may drop it
            return
        if whole == "mismatch":
            reason = "clip chunks disagree on the clip's frames or window: the clip is refused"
            host._reject(s, msg.cam, reason)
            self._ack(msg, False, reason)
            return
        if whole is None:
            self._ack(msg, True)
            return
        try:
            reason, retry = self._store(s, whole)
        finally:
            with self.lock:
                self.storing.discard(clip)
        if reason == "":
            with self.lock:
                self.done.add(clip)
        self._ack(msg, reason == "", reason, retry, complete=reason == "")

    def _store(self, s, chunks: dict[int, ClipChunk]) -> tuple[str, bool]:
        """Check, write the clip and store its trigger frame; ``(reason, retry)``, reason "" when stored."""
        host, first = self.host, chunks[0]
        try:
            clip = assemble(chunks)
            bad = {i for i, j in enumerate(clip["jpegs"]) if not jpeg_decodes(j)}
            check = check_clip(clip["frame_host_ns"], first.window_start_ns, first.window_end_ns,
                               period_ns=first.clip_extra.get("frame_period_ns") or None)
        except ClipRejected as exc:
            return host._reject(s, first.cam, f"clip refused: {exc}"), False
        dropped = dict(check.dropped)
        dropped.update({i: "the JPEG does not decode" for i in bad})
        kept = [i for i in check.order if i not in bad]
        if not kept:
            return host._reject(s, first.cam, "clip refused: no frame of it decodes"), False
        frames = [{"n": n, "index": clip["index"][i], "frame_host_ns": clip["frame_host_ns"][i],
                   "uncertainty_ns": clip["uncertainty_ns"][i], "extra": clip["extra"][i]} for n, i in enumerate(kept)]
        record = {"cam": first.cam, "shot": first.shot, "capture_at_ns": first.capture_at_ns,
                  "window_start_ns": first.window_start_ns, "window_end_ns": first.window_end_ns,
                  "image_size_wh": list(first.image_size_wh), "focal_px_guess": first.focal_px_guess,
                  "host_from_local_ns": first.host_from_local_ns, "clip_extra": first.clip_extra, "frames": frames,
                  "dropped": [{"index": clip["index"][i], "frame_host_ns": clip["frame_host_ns"][i], "reason": r}
                              for i, r in sorted(dropped.items())],
                  "repairs": check.repairs, "gaps": check.gaps, "received": first.n_frames}
        jpegs = [clip["jpegs"][i] for i in kept]
        try:
            check_free_space(s.dir, sum(map(len, jpegs)), int(host.config.min_free_mb) * 2**20)
            s.folder.write_clip(first.cam, jpegs, record)
        except (OSError, StoreError) as exc:
            return host._reject(s, first.cam, f"clip not stored: {exc}"), True
        if check.repairs or dropped:
            self.node.log.warning("shot %s: clip %s repaired: %s; dropped %d frame(s)%s", s.shot, first.cam,
                                  "; ".join(check.repairs) or "-", len(dropped),
                                  f" ({next(iter(dropped.values()))}, ...)" if dropped else "")
        n0, t0 = nearest_frame_ns(np.array([f["frame_host_ns"] for f in frames]), first.capture_at_ns)
        f0 = frames[n0]
        still = Frame(shot=first.shot, cam=first.cam, jpeg=jpegs[n0], image_size_wh=list(first.image_size_wh),
                      focal_px_guess=first.focal_px_guess, capture_at_ns=first.capture_at_ns, frame_host_ns=t0,
                      residual_ns=t0 - first.capture_at_ns, host_from_local_ns=first.host_from_local_ns,
                      offset_uncertainty_ns=f0["uncertainty_ns"], capture_mode="clip",
                      source=str(first.clip_extra.get("source", "")),
                      extra={**f0["extra"], "clip": {"n": n0, "frames": len(frames), "dropped": len(dropped)}})
        answer = host._store_frame(still)
        return answer if answer is not None else ("", False)
