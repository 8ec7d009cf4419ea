"""``freezeframe host``: Zenoh router, clock server, trigger, shot store, work distribution.

Publishes ``cmd/shoot``, ``shot/<s>/ack/<cam>``, ``shot/<s>/ready``, ``work/texture/<w>``,
``shot/<s>/status``; subscribes ``cmd/shoot-request``, ``shot/*/frame/*``, ``shot/*/texture/*``,
``sync/*``, ``preview/*``; answers ``clock`` and ``store/**``; watches ``alive/**``.
"""

from __future__ import annotations

import datetime as dt
import itertools
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from nodes.runtime import Node, NodeOptions, listen_endpoints, viz
from pipeline.shotdir import (
    StoreError,
    check_free_space,
    prune_shots,
    read_json,
    remove_partial_files,
    safe_relpath,
    shot_path,
    shots_root,
    write_json,
)
from protocol.clock import plan_capture_at_ns
from protocol.constants import (
    LIVELINESS_SETTLE_NS,
    MAX_IMAGE_SIDE_PX,
    NS_PER_MS,
    NS_PER_S,
    RESUME_GRACE_NS,
)
from protocol.errors import ProtocolError
from protocol.ids import check_id
from protocol.messages import (
    ClockReply,
    GeometryMsg,
    ClockReport,
    ClockRequest,
    Frame,
    FrameAck,
    Preview,
    Shoot,
    ShootRequest,
    ShotReady,
    Status,
    TextureJob,
    TextureMsg,
    decode,
    encode,
)
from viewsynth.camera import write_atomic

@dataclass(frozen=True, kw_only=True)
class HostConfig(NodeOptions):
    """``freezeframe host`` (nodes/commands/rig.py has each option's help)."""

    mode: str = "router"
    allowance_ms: float = 100.0       # trigger allowance on top of the largest delay (paper: 100)
    frame_timeout_s: float = 8.0      # frames later than capture + this are missing
    shots: int = 0                    # fire this many shots by itself
    interval: float = 5.0             # seconds between those shots
    wait_cameras: int = 1
    first_shot_after_s: float = 1.0
    forget_s: float = 600.0           # a camera offline longer than this is no longer expected
    keep: int = 0                     # keep only the newest N shots (0 = all)
    min_free_mb: float = 200.0        # refuse new shots and frames below this free space
    sim_truth: bool = False           # write truth/ for frames from simulated cameras


TEXTURE_FILES = ("{cam}_fg.png", "{cam}_bg.jpg", "{cam}_mask.png")
REANNOUNCE_FOR = {"geometry": "geometry.json", "renderer": "bullet_time.mp4"}  # role -> the file it makes


@dataclass
class ShotState:
    shot: str
    dir: Path
    capture_at_ns: int
    deadline_ns: int
    expected: list[str]
    request_id: str = ""
    delivered: dict[str, dict] = field(default_factory=dict)   # cam -> timing evidence
    rejected: dict[str, str] = field(default_factory=dict)     # cam -> reason
    ready: bool = False
    triggered_ns: int = 0
    all_stored_ns: int = 0
    jobs: dict[str, str] = field(default_factory=dict)         # cam -> worker
    textures_done: set[str] = field(default_factory=set)
    offline: list[str] = field(default_factory=list)            # expected but offline at the trigger
    texture_seconds: dict[str, dict] = field(default_factory=dict)  # cam -> {"segmentation": s, "inpainting": s}
    storing: set[str] = field(default_factory=set)                  # frames being written now
    late: list[str] = field(default_factory=list)                   # stored after the shot was announced ready
    ready_mono_s: float = 0.0                                       # time.monotonic() when announced ready

    def complete(self) -> bool:
        """Every camera that could deliver has delivered."""
        return set(self.expected) - set(self.offline) <= set(self.delivered)


def new_shot_id(counter: int) -> str:
    return dt.datetime.now(dt.timezone.utc).strftime("%Y%m%d-%H%M%S") + f"-{counter:03d}"


def label_thumbnail(jpeg: bytes, label: str) -> np.ndarray | None:
    """An aiming thumbnail as RGB ``(H, W, 3)`` uint8 with ``label`` (the camera id) in its top-left corner.

    White text on a black box, sized to the thumbnail's width; None when ``jpeg`` does not decode.
    """
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        return None
    scale = max(0.4, bgr.shape[1] / 480)
    thickness = max(1, round(1.5 * scale))
    pad = max(2, round(4 * scale))
    (text_w, text_h), baseline = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    cv2.rectangle(bgr, (0, 0), (text_w + 2 * pad, text_h + baseline + 2 * pad), (0, 0, 0), -1)
    cv2.putText(bgr, label, (pad, pad + text_h), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness,
                cv2.LINE_AA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def texture_complete(shot_dir: Path, cam: str) -> bool:
    return all((shot_dir / "textures" / f.format(cam=cam)).exists() for f in TEXTURE_FILES)


class Host:
    """The host's state machine; Zenoh callbacks call its methods."""

    def __init__(self, node: Node, config: HostConfig, clock=time.time_ns):
        self.node = node
        self.config = config
        self.clock = clock
        self.lock = threading.RLock()
        self.shots: dict[str, ShotState] = {}
        self.cameras: set[str] = set()
        self.workers: list[str] = []
        self.sync: dict[str, ClockReport] = {}
        self.counter = itertools.count(1)
        self.allowance_ns = int(config.allowance_ms * NS_PER_MS)
        self.deadline_ns = int(config.frame_timeout_s * NS_PER_S)
        self.rr = node.rr
        self.worker_cycle = 0
        self.known: dict[str, float] = {}  # camera id -> last seen (monotonic s)
        # Frames are checked and written in parallel (decode and fsync release the GIL).
        self.frame_pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="store")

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
                if alive and node_id not in self.workers:
                    self.workers.append(node_id)
                    self.node.log.info("texture worker %s joined", node_id)
                    self._assign_pending()
                elif not alive and node_id in self.workers:
                    self.workers.remove(node_id)
                    self.node.log.warning("texture worker %s left: reassigning its jobs", node_id)
                    self._reassign_from(node_id)
            elif role in REANNOUNCE_FOR and alive:
                self._reannounce_for(role, node_id)

    def _reannounce_for(self, role: str, node_id: str) -> None:
        """A geometry worker or renderer (re)joined: announce again this run's recent ready shots
        that still lack its output, so a worker killed mid-shot and restarted finishes them.

        A renderer also gets the stored geometry again (it keeps geometry in memory only); the
        textures it reads from the shot folder.
        """
        output = REANNOUNCE_FOR[role]
        recent = time.monotonic() - self.config.forget_s
        todo = [s for s in self.shots.values()
                if s.ready and s.ready_mono_s >= recent and s.delivered and not (s.dir / output).exists()]
        if todo:
            threading.Thread(target=self._reannounce, args=(todo, f"{role} {node_id} joined", role == "renderer"),
                             daemon=True).start()

    def _reannounce(self, shots: list[ShotState], why: str, with_geometry: bool) -> None:
        from viewsynth.scene import ShotGeometry

        time.sleep(LIVELINESS_SETTLE_NS / NS_PER_S)  # let the newcomer's subscriptions reach the router
        for s in shots:
            self.node.log.info("%s: shot %s announced again", why, s.shot)
            with self.lock:
                missing = sorted(set(s.expected) - set(s.delivered))
                delivered = sorted(s.delivered)
            self.node.publish(self.node.keys.ready(s.shot), ShotReady(s.shot, str(s.dir), delivered, missing,
                                                                       s.capture_at_ns))
            if with_geometry and (s.dir / "geometry.json").exists():
                try:
                    g = ShotGeometry.load(s.dir)
                    self.node.publish(self.node.keys.geometry(s.shot), GeometryMsg(
                        s.shot, self.node.id, g.to_dict(), g.points.astype(np.float32), g.colors.astype(np.uint8),
                        g.labels.astype(np.int8)))
                except (OSError, ValueError, KeyError, ProtocolError) as exc:
                    self.node.log.warning("shot %s: stored geometry not sent again: %s", s.shot, exc)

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
            offline = sorted(c for c, seen in self.known.items()
                             if c not in self.cameras and seen >= forget_before)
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
                # Keep the newest keep-1 shots plus the new one; a shot still capturing or with
                # texture jobs out is never removed.
                busy = {x.shot for x in self.shots.values() if not x.ready or x.jobs}
                for gone in prune_shots(self.node.data_dir, self.config.keep - 1, protect=busy):
                    self.shots.pop(gone, None)
                    self.node.log.info("shot %s removed (--keep %d)", gone, self.config.keep)
            try:
                check_free_space(self.node.data_dir, 64 * 2**20, int(self.config.min_free_mb) * 2**20)
            except StoreError as exc:
                self.node.log.error("shot refused: %s", exc)
                self._refuse(request_id, f"shot refused: {exc}")
                return None
            shot = new_shot_id(next(self.counter))
            reports = [self.sync[c] for c in cams if c in self.sync]
            allowance = int(settings.get("allowance_ms", self.allowance_ns / NS_PER_MS) * NS_PER_MS)
            now = self.clock()
            capture_at = plan_capture_at_ns(now, [r.max_delay_ns for r in reports],
                                            [r.uncertainty_ns for r in reports], allowance)
            timeout_s = settings.get("frame_timeout_s")
            deadline_ns = int(float(timeout_s) * NS_PER_S) if isinstance(timeout_s, (int, float)) and timeout_s > 0 \
                else self.deadline_ns
            deadline = capture_at + deadline_ns
            state = ShotState(shot, shot_path(self.node.data_dir, shot), capture_at, deadline, cams + offline,
                              request_id, triggered_ns=now, offline=offline)
            self.shots[shot] = state
            state.dir.mkdir(parents=True, exist_ok=True)
            rig_calib = self.node.data_dir / "rig" / "calibration.json"
            if rig_calib.exists():
                write_atomic(state.dir / "calibration.json", rig_calib.read_bytes())
            self._write_shot_json(state, "capturing", settings)
        msg = Shoot(shot, capture_at, deadline, cams, settings, request_id)  # only live cameras are asked
        self.node.publish(self.node.keys.shoot, msg)
        self.node.log.info("shot %s: %d cameras, capture in %.0f ms", shot, len(cams), (capture_at - now) / 1e6)
        self.node.status(shot, "capture", 0, len(cams), f"triggered {len(cams)} cameras")
        threading.Thread(target=self._deadline_watch, args=(shot,), daemon=True).start()
        return state

    def _refuse(self, request_id: str, reason: str) -> None:
        """Tell the asker why no shot was taken: ``shot/refused-<request>/status`` with error set."""
        try:
            pseudo = check_id(f"refused-{request_id}" if request_id else "refused", "shot id")
        except ProtocolError:
            pseudo = "refused"
        self.node.status(pseudo, "refused", 0, 0, reason, True)

    def resume(self, newest: int = 20) -> list[str]:
        """After a restart: drop half-written files, and finish what an earlier run left unfinished.

        A shot left capturing gets its deadline again, at least RESUME_GRACE_NS from now, so that
        cameras reconnecting to this host can deliver the frames they still hold. A ready shot of
        the last ``--forget-s`` seconds whose textures, geometry or video are not all stored has
        its texture jobs handed out again and is announced ready again (a worker that has done its
        part ignores that). Only the ``newest`` shot folders are looked at.
        """
        removed = remove_partial_files(self.node.data_dir)
        if removed:
            self.node.log.warning("removed %d half-written file(s) of an earlier run", len(removed))
        root = shots_root(self.node.data_dir)
        resumed = []
        dirs = sorted((p for p in root.iterdir() if p.is_dir()), reverse=True)[:newest] if root.is_dir() else []
        again = []
        for d in dirs:
            try:
                info = read_json(d / "shot.json") or {}
            except ValueError as exc:
                self.node.log.warning("shot %s: shot.json unreadable, not resumed: %s", d.name, exc)
                continue
            triggered_ns = (info.get("trigger") or {}).get("triggered_ns", 0)
            if info.get("status") in ("ready", "done") and info.get("delivered") \
                    and self.clock() - triggered_ns <= self.config.forget_s * NS_PER_S:
                with self.lock:
                    s = self._known_shot(d.name)
                    if s is None:
                        continue
                    s.ready_mono_s = time.monotonic()
                    self._assign_shot(s)  # counts the textures written while this host was down
                    textures_left = [c for c in s.delivered if c not in s.textures_done]
                if textures_left or not all((s.dir / f).exists() for f in REANNOUNCE_FOR.values()):
                    again.append(s)
                continue
            if info.get("status") != "capturing":
                continue
            with self.lock:
                s = self._known_shot(d.name)
                if s is None or s.ready:
                    continue
                s.deadline_ns = max(s.deadline_ns, self.clock() + RESUME_GRACE_NS)
                s.triggered_ns = (info.get("trigger") or {}).get("triggered_ns", 0)
            resumed.append(s.shot)
            self.node.log.warning("shot %s of an earlier run resumed: %d/%d frames stored, waiting %.0f s more",
                                  s.shot, len(s.delivered), len(s.expected), (s.deadline_ns - self.clock()) / 1e9)
            threading.Thread(target=self._deadline_watch, args=(s.shot,), daemon=True).start()
        if again:
            self.node.log.warning("shots of an earlier run not processed to the end, announced again: %s",
                                  ", ".join(x.shot for x in again))
            threading.Thread(target=self._reannounce, args=(again, "host restarted", False), daemon=True).start()
        return resumed

    def _write_shot_json(self, s: ShotState, status: str, settings: dict | None = None) -> None:
        prev = read_json(s.dir / "shot.json", {}) or {}
        sync_stats = {c: {"host_from_local_ms": r.host_from_local_ns / NS_PER_MS,
                          "uncertainty_ms": r.uncertainty_ns / NS_PER_MS,
                          "delay_ms": r.delay_ns / NS_PER_MS,
                          "max_delay_ms": r.max_delay_ns / NS_PER_MS,
                          "drift_ppm": r.drift_ppm, "samples": r.samples, "lost": r.lost, "steps": r.steps}
                      for c, r in self.sync.items() if c in s.expected}
        write_json(s.dir / "shot.json", {
            **prev,
            "shot": s.shot,
            "rig": self.config.rig,
            "status": status,
            "trigger": {"capture_at_ns": s.capture_at_ns, "deadline_ns": s.deadline_ns,
                        "triggered_ns": s.triggered_ns, "request_id": s.request_id,
                        **({"settings": settings} if settings is not None else {})},
            "expected": s.expected,
            "delivered": sorted(s.delivered),
            "missing": sorted(set(s.expected) - set(s.delivered)),
            "rejected": s.rejected,
            "offline_at_trigger": s.offline,
            "timing": s.delivered,
            "sync": sync_stats,
            "capture_transfer_s": (s.all_stored_ns - s.triggered_ns) / NS_PER_S if s.all_stored_ns else None,
            "textures_done": sorted(s.textures_done),
            "texture_seconds": s.texture_seconds,
            "late": sorted(s.late),
        })

    def _known_shot(self, shot: str) -> ShotState | None:
        s = self.shots.get(shot)
        if s is not None:
            return s
        # A shot of an earlier host run (frames arriving after a host restart): its folder exists.
        d = shot_path(self.node.data_dir, shot)
        info = read_json(d / "shot.json")
        if not info:
            return None
        trig = info.get("trigger", {})
        s = ShotState(shot, d, trig.get("capture_at_ns", 0), trig.get("deadline_ns", 0), info.get("expected", []),
                      trig.get("request_id", ""), ready=info.get("status") in ("ready", "done"))
        for cam in info.get("delivered", []):
            s.delivered[cam] = info.get("timing", {}).get(cam, {})
        s.textures_done = set(info.get("textures_done", []))
        s.late = list(info.get("late", []))
        s.rejected = dict(info.get("rejected", {}))
        s.offline = list(info.get("offline_at_trigger", []))
        self.shots[shot] = s
        return s

    def on_frame(self, payload: bytes, key: str) -> None:
        parts = self.node.keys.parse(key)  # shot/<shot>/frame/<cam>
        try:
            key_shot, key_cam = check_id(parts[1], "shot id"), check_id(parts[3], "camera id")
            msg = decode(payload, Frame)
            if (msg.shot, msg.cam) != (key_shot, key_cam):
                raise ProtocolError(f"frame for {msg.shot}/{msg.cam} published on the key of {key_shot}/{key_cam}")
        except ProtocolError as exc:
            self.node.counters["bad_messages"] += 1
            self.node.log.warning("bad frame on %s: %s", key, exc)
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
            s = self._known_shot(msg.shot)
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
            write_atomic(s.dir / "frames" / f"{msg.cam}.jpg", msg.jpeg)
            write_json(s.dir / "frames" / f"{msg.cam}.json", evidence)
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
            self._write_shot_json(s, "ready" if s.ready else "capturing")
        self.node.log.info("shot %s: frame %s stored (%d/%d)%s", s.shot, msg.cam, len(s.delivered), len(s.expected),
                           " (late)" if late else "")
        self.node.status(s.shot, "capture", len(s.delivered), len(s.expected), f"frame {msg.cam} stored")
        viz.set_time_ns(self.rr, "capture_ns", msg.frame_host_ns)
        viz.log_encoded_jpeg(self.rr, f"capture/{msg.cam}", msg.jpeg)
        if complete and not late:
            self._announce_ready(s)
        return "", False

    def _reject(self, s: ShotState, cam: str, reason: str) -> str:
        self.node.counters["rejected_frames"] += 1
        self.node.log.warning("shot %s: frame %s rejected: %s", s.shot, cam, reason)
        with self.lock:
            s.rejected[cam] = reason
            try:  # the shot's record names the refusal too (best effort: the disk may be full)
                self._write_shot_json(s, "ready" if s.ready else "capturing")
            except OSError as exc:
                self.node.log.warning("shot %s: shot.json not updated: %s", s.shot, exc)
        self.node.status(s.shot, "capture", len(s.delivered), len(s.expected), f"frame {cam} rejected: {reason}", True)
        return reason

    def _deadline_watch(self, shot: str) -> None:
        s = self.shots[shot]
        while not self.node.stopping.is_set():
            with self.lock:
                if s.ready:
                    return
            if self.clock() >= s.deadline_ns:
                self._announce_ready(s)
                return
            time.sleep(0.05)

    def _announce_ready(self, s: ShotState) -> None:
        with self.lock:
            if s.ready:
                return
            s.ready = True
            s.ready_mono_s = time.monotonic()
            missing = sorted(set(s.expected) - set(s.delivered))
            self._write_shot_json(s, "ready")
        if missing:
            self.node.log.warning("shot %s ready with %d/%d frames; missing: %s", s.shot, len(s.delivered),
                                  len(s.expected), ", ".join(missing))
        else:
            self.node.log.info("shot %s ready: all %d frames stored", s.shot, len(s.delivered))
        self.node.publish(self.node.keys.ready(s.shot),
                          ShotReady(s.shot, str(s.dir), sorted(s.delivered), missing, s.capture_at_ns))
        self.node.status(s.shot, "ready", len(s.delivered), len(s.expected),
                         "missing: " + ", ".join(missing) if missing else "all frames stored", bool(missing))
        if len(s.delivered) and self.config.sim_truth:
            threading.Thread(target=self._write_sim_truth, args=(s,), daemon=True).start()
        with self.lock:
            self._assign_shot(s)

    def _write_sim_truth(self, s: ShotState) -> None:
        # Evaluation material, not pipeline work: a separate process at the lowest CPU priority,
        # so its ~2 CPU-seconds per shot never delay the geometry, the textures or the video.
        cmd = [sys.executable, "-m", "sim.rigtruth", "--nice", "19", str(s.dir), *sorted(s.delivered)]
        try:
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        except (OSError, subprocess.SubprocessError) as exc:
            self.node.log.error("shot %s: writing the simulator's truth failed: %s", s.shot, exc)
            return
        if out.returncode != 0:
            last = (out.stderr.strip().splitlines() or [""])[-1]
            self.node.log.error("shot %s: writing the simulator's truth failed (exit %d): %s", s.shot, out.returncode, last)

    # -- texture work -------------------------------------------------------------------
    def _adopt_stored_textures(self, s: ShotState) -> None:
        """Count as done the cameras whose textures are complete on disk but unrecorded: a worker
        wrote them while this host was down or not yet subscribed, and its message was lost."""
        on_disk = {c for c in s.delivered if c not in s.textures_done and texture_complete(s.dir, c)}
        if on_disk:
            s.textures_done |= on_disk
            for c in on_disk:
                s.jobs.pop(c, None)
            self._write_shot_json(s, "ready")

    def _assign_shot(self, s: ShotState) -> None:
        self._adopt_stored_textures(s)
        for cam in sorted(s.delivered):
            if cam not in s.jobs and cam not in s.textures_done and not texture_complete(s.dir, cam):
                self._assign(s, cam, attempt=1)

    def _assign(self, s: ShotState, cam: str, attempt: int) -> None:
        if not self.workers:
            s.jobs.pop(cam, None)
            return  # assigned when a worker joins
        worker = self.workers[self.worker_cycle % len(self.workers)]
        self.worker_cycle += 1
        s.jobs[cam] = worker
        self.node.publish(self.node.keys.texture_work(worker), TextureJob(s.shot, cam, worker, str(s.dir), attempt))

    def _assign_pending(self) -> None:
        for s in self.shots.values():
            if s.ready:
                self._adopt_stored_textures(s)
                for cam in sorted(s.delivered):
                    if cam not in s.textures_done and cam not in s.jobs and not texture_complete(s.dir, cam):
                        self._assign(s, cam, 1)

    def _reassign_from(self, worker: str) -> None:
        for s in self.shots.values():
            for cam, w in list(s.jobs.items()):
                if w == worker and cam not in s.textures_done:
                    if texture_complete(s.dir, cam):
                        s.textures_done.add(cam)
                        continue
                    self.node.counters["reassigned_jobs"] += 1
                    self._assign(s, cam, attempt=2)

    def on_texture(self, msg: TextureMsg, key: str) -> None:
        with self.lock:
            s = self._known_shot(msg.shot)
            if s is None:
                self.node.log.warning("texture for unknown shot %s dropped", msg.shot)
                return
            if msg.cam in s.textures_done:
                self.node.counters["duplicate_textures"] += 1
                return
            tex = s.dir / "textures"
            # A worker on this machine wrote the files already; a remote one sent them here.
            for name, data in ((f"{msg.cam}_fg.png", msg.fg_png), (f"{msg.cam}_bg.jpg", msg.bg_jpg),
                               (f"{msg.cam}_mask.png", msg.mask_png)):
                if not (tex / name).exists():
                    write_atomic(tex / name, data)
            s.textures_done.add(msg.cam)
            s.texture_seconds[msg.cam] = {k: float(v) for k, v in msg.seconds.items() if isinstance(v, (int, float))}
            s.jobs.pop(msg.cam, None)
            self._write_shot_json(s, "ready")

    # -- store --------------------------------------------------------------------------
    def on_store_query(self, query) -> None:
        key = str(query.key_expr)
        try:
            parts = self.node.keys.parse(key)  # store/<shot>/<relpath...>
            shot = check_id(parts[1], "shot id")
            rel = safe_relpath("/".join(parts[2:]))
            path = shot_path(self.node.data_dir, shot) / rel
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


def main(config: HostConfig) -> int:
    with Node(config, "host", config.node_id or "host") as node:
        host = Host(node, config)
        keys = node.keys
        node.queryable(keys.clock, host.on_clock_query)
        node.queryable(keys.store_all, host.on_store_query)
        node.watch_liveliness(f"{keys.root}/alive/**", host.on_alive)
        node.subscribe(keys.shoot_request, host.on_shoot_request, ShootRequest)
        node.subscribe(keys.frame_all, host.on_frame, raw=True)
        node.subscribe(keys.texture_all, host.on_texture, TextureMsg)
        node.subscribe(keys.sync_all, host.on_sync_report, ClockReport)
        node.subscribe(keys.preview_all, host.on_preview, Preview)
        node.subscribe(keys.status_all, host.on_status, Status)
        host.resume()
        print(f"freezeframe host: rig {config.rig}, data {node.data_dir}, listening on "
              f"{', '.join(listen_endpoints(config)) or 'tcp/0.0.0.0:7447'}", flush=True)
        fired = 0
        next_at = time.monotonic() + config.first_shot_after_s
        while not node.stopping.is_set():
            if fired < config.shots and time.monotonic() >= next_at:
                if len(host.cameras) >= config.wait_cameras and all(c in host.sync for c in host.cameras):
                    if host.shoot() is not None:
                        fired += 1
                    next_at = time.monotonic() + config.interval
            node.wait(0.05)
        return 0
