"""The host's state machine: clock server, presence, trigger, frame store; Zenoh callbacks call it.

One lock (``Host.lock``) guards the in-memory state and is held only for state changes: frames
are checked and written by a pool outside it, ``shot.json`` by the ``ShotRecorder``, old shots
are removed before it is taken.
"""

from __future__ import annotations

import itertools
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from nodes.host.clips import clip_deadline_extra_ns
from nodes.host.previews import label_thumbnail
from nodes.host.recovery import REANNOUNCE_FOR, reannounce_for
from nodes.host.shots import (
    ShotRecorder,
    ShotState,
    decode_camera_upload,
    new_shot_id,
    shot_from_record,
    shot_record,
)
from nodes.host.work import TextureWork
from nodes.runtime import Node, viz
from pipeline.shotdir import ShotDir, StoreError, check_free_space, prune_shots, read_json, shot_path
from protocol.clock import plan_capture_at_ns, trigger_retransmit_ns
from protocol.constants import MAX_IMAGE_SIDE_PX, NS_PER_MS, NS_PER_S
from protocol.errors import ProtocolError
from protocol.ids import check_id
from protocol.messages import (
    ClockReply,
    ClockReport,
    ClockRequest,
    Frame,
    FrameAck,
    Preview,
    Shoot,
    ShootRequest,
    ShotReady,
    Status,
    decode,
    encode,
)
from viewsynth.camera import write_atomic


class Host:
    """The host's state; ``config`` is a ``HostConfig``."""

    def __init__(self, node: Node, config, clock=time.time_ns):
        self.node = node
        self.config = config
        self.clock = clock
        self.lock = threading.RLock()
        self.shots: dict[str, ShotState] = {}
        self.cameras: set[str] = set()
        self.sync: dict[str, ClockReport] = {}
        self.counter = itertools.count(1)
        self.allowance_ns = int(config.allowance_ms * NS_PER_MS)
        self.deadline_ns = int(config.frame_timeout_s * NS_PER_S)
        self.rr = node.rr
        self.known: dict[str, float] = {}  # camera id -> last seen (monotonic s)
        self.work = TextureWork(self)
        self.recorder = ShotRecorder(self.lock, lambda s: shot_record(s, self.config.rig, self.sync), node.log)
        # Frames are checked and written in parallel (decode and fsync release the GIL).
        self.frame_pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="store")

    @property
    def workers(self) -> list[str]:
        return self.work.workers

    def on_texture(self, msg, key: str) -> None:
        self.work.on_texture(msg, key)

    def close(self) -> None:
        """Finish the frames being stored and write every pending ``shot.json``."""
        self.frame_pool.shutdown(wait=True, cancel_futures=False)
        self.recorder.close()

    # -- clock --------------------------------------------------------------------------
    def on_clock_query(self, query) -> None:
        t1_ns = self.clock()
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            req = decode(payload, ClockRequest)
        except ProtocolError as exc:
            self.node.counters["bad_messages"] += 1
            self.node.log.warning("bad clock query: %s", exc)
            return
        reply = ClockReply(req.seq, req.t0_ns, t1_ns, 0)
        reply.t2_ns = self.clock()
        query.reply(query.key_expr, encode(reply))

    def _plan_capture_at_ns(self, now_ns: int, cams: list[str], settings: dict) -> int:
        """The shot's instant from ``now_ns`` (host clock): the cameras' delays, one retransmission on
        a lossy link, the allowance (``protocol.clock.plan_capture_at_ns``). Call with ``self.lock`` held."""
        reports = [self.sync[c] for c in cams if c in self.sync]
        allowance = int(settings.get("allowance_ms", self.allowance_ns / NS_PER_MS) * NS_PER_MS)
        return plan_capture_at_ns(now_ns, [r.max_delay_ns for r in reports], [r.uncertainty_ns for r in reports],
                                  allowance, retransmit_ns=trigger_retransmit_ns([r.lost for r in reports]))

    def on_sync_report(self, msg: ClockReport, key: str) -> None:
        with self.lock:
            self.sync[msg.cam] = msg
        viz.set_time_ns(self.rr, "host_time", self.clock())
        viz.log_scalar(self.rr, f"sync/{msg.cam}/offset_ms", msg.host_from_local_ns / NS_PER_MS)
        viz.log_scalar(self.rr, f"sync/{msg.cam}/uncertainty_ms", msg.uncertainty_ns / NS_PER_MS)
        viz.log_scalar(self.rr, f"sync/{msg.cam}/delay_ms", msg.delay_ns / NS_PER_MS)

    # -- presence -----------------------------------------------------------------------
    def on_alive(self, key: str, alive: bool) -> None:
        parts = key.split("/")
        role, node_id = parts[-2], parts[-1]
        with self.lock:
            if role == "camera":
                (self.cameras.add if alive else self.cameras.discard)(node_id)
                self.known[node_id] = time.monotonic()
                if not alive:
                    self.sync.pop(node_id, None)
                self.node.log.info("camera %s %s", node_id, "joined" if alive else "left")
            elif role == "texture":
                (self.work.joined if alive else self.work.left)(node_id)
            elif role in REANNOUNCE_FOR and alive:
                reannounce_for(self, role, node_id)

    # -- shots --------------------------------------------------------------------------
    def on_shoot_request(self, msg: ShootRequest, key: str) -> None:
        self.node.log.info("shoot requested by %s (%s)", msg.requester, msg.request_id)
        self.shoot(request_id=msg.request_id, settings=msg.settings)

    def shoot(self, request_id: str = "", settings: dict | None = None) -> ShotState | None:
        settings = dict(settings or {})
        with self.lock:
            unsynced = sorted(c for c in self.cameras if c not in self.sync)
            cams = sorted(c for c in self.cameras if c in self.sync)
            forget_before = time.monotonic() - self.config.forget_s
            offline = sorted(c for c, seen in self.known.items() if c not in self.cameras and seen >= forget_before)
            # A shot still capturing or with texture jobs out is never removed by --keep.
            busy = {x.shot for x in self.shots.values() if not x.ready or x.jobs}
        if unsynced:
            self.node.log.warning("cameras not synchronised yet, left out of this shot: %s", ", ".join(unsynced))
        if offline:
            self.node.log.warning("cameras of this rig offline at the trigger (reported missing): %s",
                                  ", ".join(offline))
        if not cams:
            self.node.log.error("no synchronised camera is live: nothing to shoot")
            self._refuse(request_id, "no synchronised camera is live"
                         + (f" (synchronising: {', '.join(unsynced)})" if unsynced else ""))
            return None
        if self.config.keep:
            # Keep the newest keep-1 shots plus the new one; the folders go before the lock is taken.
            removed = prune_shots(self.node.data_dir, self.config.keep - 1, protect=busy)
            with self.lock:
                for gone in removed:
                    self.shots.pop(gone, None)
            for gone in removed:
                self.node.log.info("shot %s removed (--keep %d)", gone, self.config.keep)
        try:
            check_free_space(self.node.data_dir, 64 * 2**20, int(self.config.min_free_mb) * 2**20)
        except StoreError as exc:
            self.node.log.error("shot refused: %s", exc)
            self._refuse(request_id, f"shot refused: {exc}")
            return None
        with self.lock:
            shot = new_shot_id(next(self.counter))
            now = self.clock()
            capture_at = self._plan_capture_at_ns(now, cams, settings)
            timeout_s = settings.get("frame_timeout_s")
            deadline_ns = int(float(timeout_s) * NS_PER_S) if isinstance(timeout_s, (int, float)) and timeout_s > 0 \
                else self.deadline_ns
            deadline_ns += clip_deadline_extra_ns(settings)  # a clip's after-window comes first
            state = ShotState(shot, shot_path(self.node.data_dir, shot), capture_at, capture_at + deadline_ns,
                              cams + offline, request_id, triggered_ns=now, offline=offline, settings=settings)
            self.shots[shot] = state
            self.recorder.changed(state)
        state.dir.mkdir(parents=True, exist_ok=True)
        rig_calib = self.node.data_dir / "rig" / "calibration.json"
        if rig_calib.exists():
            write_atomic(state.folder.calibration_json, rig_calib.read_bytes())
        self.recorder.write(state)
        with self.lock:
            # The folder and shot.json went to disk first (a host restart finds the shot); on a busy
            # disk that ate into the lead: planned again from now, the instant only moves later.
            replanned = self._plan_capture_at_ns(self.clock(), cams, settings)
            if replanned > state.capture_at_ns:
                state.deadline_ns += replanned - state.capture_at_ns
                state.capture_at_ns = capture_at = replanned
                self.recorder.changed(state)
        msg = Shoot(shot, capture_at, state.deadline_ns, cams, settings, request_id)  # only live cameras are asked
        self.node.publish(self.node.keys.shoot, msg)
        self.node.log.info("shot %s: %d cameras, capture in %.0f ms", shot, len(cams), (capture_at - now) / 1e6)
        self.node.status(shot, "capture", 0, len(cams), f"triggered {len(cams)} cameras")
        threading.Thread(target=self.deadline_watch, args=(state,), daemon=True).start()
        return state

    def _refuse(self, request_id: str, reason: str) -> None:
        """Tell the asker why no shot was taken: ``shot/refused-<request>/status`` with error set."""
        try:
            pseudo = check_id(f"refused-{request_id}" if request_id else "refused", "shot id")
        except ProtocolError:
            pseudo = "refused"
        self.node.status(pseudo, "refused", 0, 0, reason, True)

    def known_shot(self, shot: str) -> ShotState | None:
        """The state of ``shot`` (host lock held): in memory, or from the ``shot.json`` of an
        earlier host run (frames arriving after a host restart), or None."""
        s = self.shots.get(shot)
        if s is not None:
            return s
        d = shot_path(self.node.data_dir, shot)
        info = read_json(ShotDir(d).shot_json)
        if not info:
            return None
        s = self.shots[shot] = shot_from_record(shot, d, info)
        return s

    # -- frames -------------------------------------------------------------------------
    def on_frame(self, payload: bytes, key: str) -> None:
        msg = decode_camera_upload(self.node, payload, key, Frame, "frame")  # shot/<shot>/frame/<cam>
        if msg is None:
            return
        self.frame_pool.submit(self._store_and_ack, msg)

    def _store_and_ack(self, msg: Frame) -> None:
        try:
            answer = self._store_frame(msg)
        except Exception as exc:  # never leave a camera without an answer
            self.node.log.exception("shot %s: storing frame %s failed", msg.shot, msg.cam)
            answer = (f"host error: {exc}", True)
        if answer is None:
            return
        reason, retry = answer
        self.node.publish(self.node.keys.ack(msg.shot, msg.cam), FrameAck(msg.shot, msg.cam, reason == "", reason, retry))

    def _store_frame(self, msg: Frame) -> tuple[str, bool] | None:
        """Store one frame; returns ``(reason, retry)``: reason "" when stored, else why it was refused,
        retry True when a resend may succeed (disk full, host fault); None when no answer is due."""
        with self.lock:
            s = self.known_shot(msg.shot)
            if s is None:
                self.node.log.warning("frame from %s for unknown shot %s refused", msg.cam, msg.shot)
                return f"unknown shot {msg.shot}", False
            if msg.cam in s.delivered:
                self.node.counters["duplicate_frames"] += 1
                return "", False  # already on disk: acknowledge again so the camera drops it
            if msg.cam in s.storing:
                return None  # a resend racing the first copy: that one will answer
            s.storing.add(msg.cam)
        try:
            return self._check_and_write(s, msg)
        finally:
            with self.lock:
                s.storing.discard(msg.cam)

    def _check_and_write(self, s: ShotState, msg: Frame) -> tuple[str, bool]:
        # Decoding at 1/8 scale reads every entropy-coded block (a truncated or corrupt file fails)
        # but skips most of the IDCT: a third of the cost of a full decode.
        img = cv2.imdecode(np.frombuffer(msg.jpeg, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8)
        if img is None:
            return self._reject(s, msg.cam, "the JPEG does not decode (corrupt or not a JPEG)"), False
        h8, w8 = img.shape[:2]
        w, h = msg.image_size_wh
        if (w8, h8) != (-(-w // 8), -(-h // 8)):
            return self._reject(s, msg.cam, f"image is about {w8 * 8}x{h8 * 8} but the frame says {msg.image_size_wh}"), False
        if max(w, h) > MAX_IMAGE_SIDE_PX or min(w, h) < 16:
            return self._reject(s, msg.cam, f"image size {w}x{h} outside 16..{MAX_IMAGE_SIDE_PX} px"), False
        evidence = {
            "cam": msg.cam, "shot": msg.shot, "image_size_wh": list(msg.image_size_wh),
            "focal_px_guess": msg.focal_px_guess, "capture_at_ns": msg.capture_at_ns,
            "frame_host_ns": msg.frame_host_ns, "residual_ns": msg.residual_ns,
            "host_from_local_ns": msg.host_from_local_ns, "offset_uncertainty_ns": msg.offset_uncertainty_ns,
            "wake_late_ns": msg.wake_late_ns, "capture_mode": msg.capture_mode, "source": msg.source,
            "attempt": msg.attempt, "received_host_ns": self.clock(), "extra": msg.extra,
        }
        try:
            check_free_space(s.dir, len(msg.jpeg), int(self.config.min_free_mb) * 2**20)
            s.folder.write_frame(msg.cam, msg.jpeg, evidence)
        except (OSError, StoreError) as exc:
            return self._reject(s, msg.cam, f"not stored: {exc}"), True
        with self.lock:
            late = s.ready
            if late:
                s.late.append(msg.cam)
            s.delivered[msg.cam] = evidence
            if msg.cam not in s.expected:
                s.expected.append(msg.cam)
            complete = s.complete()
            if complete and not s.all_stored_ns:
                s.all_stored_ns = self.clock()
            self.recorder.changed(s)
            delivered, expected = len(s.delivered), len(s.expected)
        self.node.log.info("shot %s: frame %s stored (%d/%d)%s", s.shot, msg.cam, delivered, expected,
                           " (late)" if late else "")
        self.node.status(s.shot, "capture", delivered, expected, f"frame {msg.cam} stored")
        viz.set_time_ns(self.rr, "capture_ns", msg.frame_host_ns)
        viz.log_encoded_jpeg(self.rr, f"capture/{msg.cam}", msg.jpeg)
        if complete and not late:
            self.announce_ready(s)
        return "", False

    def _reject(self, s: ShotState, cam: str, reason: str) -> str:
        self.node.counters["rejected_frames"] += 1
        self.node.log.warning("shot %s: frame %s rejected: %s", s.shot, cam, reason)
        with self.lock:
            s.rejected[cam] = reason  # the shot's record names the refusal too
            self.recorder.changed(s)
        self.node.status(s.shot, "capture", len(s.delivered), len(s.expected), f"frame {cam} rejected: {reason}", True)
        return reason

    def deadline_watch(self, s: ShotState) -> None:
        while not self.node.stopping.is_set():
            with self.lock:
                if s.ready:
                    return
            if self.clock() >= s.deadline_ns:
                self.announce_ready(s)
                return
            time.sleep(0.05)

    def announce_ready(self, s: ShotState) -> None:
        """Every expected frame stored or the deadline passed: ``shot.json`` says ready, then
        ``shot/<s>/ready`` goes out and the texture jobs are handed out."""
        with self.lock:
            if s.ready:
                return
            s.ready = True
            s.ready_mono_s = time.monotonic()
            self.recorder.changed(s)
            missing, delivered, expected = s.missing(), sorted(s.delivered), len(s.expected)
        self.recorder.write(s)  # on disk before anyone is told
        if missing:
            self.node.log.warning("shot %s ready with %d/%d frames; missing: %s", s.shot, len(delivered), expected,
                                  ", ".join(missing))
        else:
            self.node.log.info("shot %s ready: all %d frames stored", s.shot, len(delivered))
        self.node.publish(self.node.keys.ready(s.shot), ShotReady(s.shot, str(s.dir), delivered, missing,
                                                                   s.capture_at_ns))
        self.node.status(s.shot, "ready", len(delivered), expected,
                         "missing: " + ", ".join(missing) if missing else "all frames stored", bool(missing))
        if delivered and self.config.sim_truth:
            threading.Thread(target=self._write_sim_truth, args=(s, delivered), daemon=True).start()
        with self.lock:
            self.work.assign_shot(s)

    def _write_sim_truth(self, s: ShotState, cams: list[str]) -> None:
        # Evaluation material, not pipeline work: a separate process at the lowest CPU priority,
        # so its ~2 CPU-seconds per shot never delay the geometry, the textures or the video.
        cmd = [sys.executable, "-m", "sim.rigtruth", "--nice", "19", str(s.dir), *cams]
        try:
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        except (OSError, subprocess.SubprocessError) as exc:
            self.node.log.error("shot %s: writing the simulator's truth failed: %s", s.shot, exc)
            return
        if out.returncode != 0:
            last = (out.stderr.strip().splitlines() or [""])[-1]
            self.node.log.error("shot %s: writing the simulator's truth failed (exit %d): %s", s.shot, out.returncode, last)

    # -- store, previews, status ----------------------------------------------------------
    def on_store_query(self, query) -> None:
        key = str(query.key_expr)
        try:
            parts = self.node.keys.parse(key)  # store/<shot>/<relpath...>
            path = ShotDir.of(self.node.data_dir, check_id(parts[1], "shot id")).store_path("/".join(parts[2:]))
            if "*" in key or not path.is_file():
                return  # no reply = not stored
            query.reply(query.key_expr, path.read_bytes())
        except (ProtocolError, StoreError, ValueError, IndexError) as exc:
            self.node.counters["bad_store_queries"] += 1
            self.node.log.warning("store query %s refused: %s", key, exc)

    def on_preview(self, msg: Preview, key: str) -> None:
        if self.rr is None:
            return  # previews are only for the Rerun viewer
        image = label_thumbnail(msg.jpeg, msg.cam)
        if image is None:
            self.node.counters["bad_previews"] += 1
            self.node.log.warning("preview from %s does not decode as a JPEG", msg.cam)
            return
        viz.set_time_ns(self.rr, "host_time", self.clock())
        viz.log_image(self.rr, f"preview/{msg.cam}", image)

    def on_status(self, msg: Status, key: str) -> None:
        if msg.error:
            self.node.log.warning("shot %s: %s reports %s: %s", msg.shot, msg.node, msg.stage, msg.message)
