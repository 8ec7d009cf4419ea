"""``freezeframe camera``: clock sync with the host, capture at the scheduled instant, upload.

Queries ``clock``; publishes ``sync/<cam>``, ``shot/<s>/frame/<cam>``, ``preview/<cam>``;
subscribes ``cmd/shoot`` and ``shot/*/ack/<cam>``. Keeps every frame until the host
acknowledges it (resent every second and after a reconnect).
"""

from __future__ import annotations

import argparse
import itertools
import threading
import time
from collections import deque

import cv2
import numpy as np

from nodes.runtime import Node
from nodes.sources import Captured, SourceError, open_source
from protocol.clock import ClockEstimator, SystemClock, single_exchange_estimate, sleep_until
from protocol.constants import (
    CAMERA_RESEND_PERIOD_NS,
    CLOCK_BURST_COUNT,
    CLOCK_BURST_GAP_NS,
    CLOCK_QUERY_TIMEOUT_NS,
    CLOCK_STEP_THRESHOLD_NS,
    CLOCK_WATCH_BRACKET_NS,
    CLOCK_WATCH_PERIOD_NS,
    NS_PER_MS,
    NS_PER_S,
)
from protocol.errors import ProtocolError
from protocol.ids import sanitize_id
from protocol.messages import ClockReply, ClockReport, ClockRequest, Frame, FrameAck, Preview, Shoot, decode, encode
from sim.clock import SkewedClock, random_camera_clock
from viewsynth.imageio import encode_image
from sim.network import NetworkModel
from viewsynth.camera import write_atomic



def encode_jpeg(image_rgb: np.ndarray, quality: int, max_width: int) -> tuple[bytes, tuple[int, int], float]:
    """JPEG bytes, (w, h) and the scale applied (<= 1) for an RGB image."""
    h, w = image_rgb.shape[:2]
    scale = 1.0
    if max_width and w > max_width:
        scale = max_width / w
        image_rgb = cv2.resize(image_rgb, (max_width, round(h * scale)), interpolation=cv2.INTER_AREA)
    return encode_image(image_rgb, ".jpg", quality), (image_rgb.shape[1], image_rgb.shape[0]), scale


class HostClockSync:
    """This machine's ``host_from_local`` estimate, kept up to date by bursts of ``clock`` queries.

    Shared by the camera and the web gateway. ``net_sleep(reliable=False) -> bool`` applies a
    simulated one-way delay (False = the message is lost); by default there is none.
    """

    def __init__(self, node: Node, clock, net_sleep=None):
        self.node, self.clock = node, clock
        self.net_sleep = net_sleep or (lambda reliable=False: True)
        self.estimator = ClockEstimator()
        self.last_exchange: tuple[int, int, int, int] | None = None
        self.seq = itertools.count(1)
        self.lost = 0
        self.lock = threading.Lock()

    def exchange(self) -> bool:
        seq = next(self.seq)
        t0 = self.clock.now_ns()
        if not self.net_sleep():
            self.lost += 1
            return False
        session = self.node.session
        if session is None or self.node.stopping.is_set():
            return False
        try:
            replies = list(session.get(self.node.keys.clock, payload=encode(ClockRequest(seq, t0)),
                                       timeout=CLOCK_QUERY_TIMEOUT_NS / 1e9))
        except Exception:  # zenoh.ZError once the session closes under this thread
            if self.node.stopping.is_set():
                return False
            raise
        reply = None
        for r in replies:
            if r.ok is not None:
                try:
                    reply = decode(r.ok.payload.to_bytes(), ClockReply)
                except ProtocolError as exc:
                    self.node.log.warning("bad clock reply: %s", exc)
        if reply is None or reply.seq != seq:
            self.lost += 1
            return False
        if not self.net_sleep():
            self.lost += 1
            return False
        t3 = self.clock.now_ns()
        with self.lock:
            if self.estimator.add_exchange(t0, reply.t1_ns, reply.t2_ns, t3):
                self.node.log.warning("clock step detected: re-synchronising")
            self.last_exchange = (t0, reply.t1_ns, reply.t2_ns, t3)
        return True

    def burst(self, count: int) -> None:
        for _ in range(count):
            if self.node.stopping.is_set():
                return
            self.exchange()
            time.sleep(CLOCK_BURST_GAP_NS / 1e9)

    def run(self, resync_s: float, after_burst) -> None:
        """Sync now, then a shorter burst every ``resync_s``; ``after_burst()`` follows each burst."""
        self.burst(CLOCK_BURST_COUNT)
        after_burst()
        self.node.log.info("clock synchronised: %s", self.describe())
        while not self.node.wait(resync_s):
            self.burst(max(4, CLOCK_BURST_COUNT // 3))
            after_burst()
            if len(self.estimator.samples) < 4:  # after a clock step the window restarted
                self.burst(CLOCK_BURST_COUNT)
                after_burst()

    def ready(self) -> bool:
        with self.lock:
            return self.estimator.ready()

    def estimate(self, local_ns: int | None = None):
        """The estimator's ClockEstimate at ``local_ns`` (default now), or None before any sample."""
        with self.lock:
            if not self.estimator.ready():
                return None
            return self.estimator.estimate(self.clock.now_ns() if local_ns is None else local_ns)

    def describe(self) -> str:
        e = self.estimate()
        if e is None:
            return "no samples"
        return (f"offset {e.host_from_local_ns / 1e6:+.3f} ms +/- {e.uncertainty_ns / 1e6:.3f} ms, "
                f"delay {e.delay_ns / 1e6:.2f} ms, drift {e.host_from_local_drift_ppm:+.1f} ppm, {e.samples} samples")

    def offset_at(self, local_ns: int, method: str) -> tuple[float, float]:
        with self.lock:
            if method == "single" and self.last_exchange is not None:
                e = single_exchange_estimate(*self.last_exchange)
            else:
                e = self.estimator.estimate(local_ns)
        return int(round(e.host_from_local_ns)), e.uncertainty_ns  # ints: a float ns loses 256 ns at 1e18


class Camera:
    def __init__(self, node: Node, args: argparse.Namespace, clock, source, net: NetworkModel | None):
        self.node, self.args, self.clock, self.source, self.net = node, args, clock, source, net
        self.sync = HostClockSync(node, clock, self._net_sleep)
        self.lock = threading.Lock()
        self.pending: dict[str, Frame] = {}      # shot -> frame not yet acknowledged
        self.last_sent_ns: dict[str, int] = {}
        # Frames not yet acknowledged are also on disk, so a camera killed mid-upload resends them
        # when it starts again (no frame taken is lost).
        self.outbox = node.data_dir / "outbox" / node.id
        self.resync = threading.Event()          # set: run a full clock burst now
        self.host_seen = False

    # -- clock sync ---------------------------------------------------------------------
    def _net_sleep(self, reliable: bool = False) -> bool:
        """Apply the simulated one-way delay; False when the message is lost."""
        if self.net is None:
            return True
        d = self.net.reliable_delay_ns() if reliable else self.net.delay_ns()
        if d is None:
            return False
        time.sleep(d / 1e9)
        return True

    def report(self) -> None:
        with self.sync.lock:
            if not self.sync.estimator.ready():
                return
            est = self.sync.estimator.estimate(self.clock.now_ns())
            steps = self.sync.estimator.steps
        self.node.publish(self.node.keys.sync(self.node.id), ClockReport(
            self.node.id, int(est.host_from_local_ns), int(est.uncertainty_ns), int(est.asymmetry_bound_ns),
            int(est.delay_ns), int(est.max_delay_ns), est.host_from_local_drift_ppm, est.samples, self.sync.lost,
            steps, self.clock.now_ns()))

    def sync_loop(self) -> None:
        self.sync.run(self.args.resync_s, self.report)

    def resync_loop(self) -> None:
        """A full burst and a report whenever ``self.resync`` is set (host back, clock step)."""
        while not self.node.stopping.is_set():
            if self.resync.wait(0.25):
                self.resync.clear()
                self.sync.burst(CLOCK_BURST_COUNT)
                self.report()
                self.node.log.info("clock re-synchronised: %s", self.describe_sync())

    def clock_watch_loop(self) -> None:
        """Notice a wall-clock step (NTP step, the user setting the time) at once, without the network.

        The wall clock minus the monotonic clock only moves by drift (microseconds per second);
        a jump beyond CLOCK_STEP_THRESHOLD_NS is a step: the estimator's samples are moved by it,
        so the next shot is placed right already, and a full burst confirms the new offset.
        """
        est = self.sync.estimator
        last = self._wall_minus_monotonic_ns()
        steps_seen = est.steps
        while not self.node.wait(CLOCK_WATCH_PERIOD_NS / NS_PER_S):
            now = self._wall_minus_monotonic_ns()
            with self.sync.lock:
                restarted = est.steps != steps_seen
                steps_seen = est.steps
            if now is None or last is None:
                last = now if now is not None else last
                continue
            step_ns = now - last
            last = now
            if abs(step_ns) <= CLOCK_STEP_THRESHOLD_NS:
                continue
            with self.sync.lock:
                # An exchange since the last check may have revealed the step already: the window
                # then restarted from samples taken after it, which must not be moved.
                if not restarted and est.steps == steps_seen:
                    est.samples = deque((ClockSample(s.local_ns + step_ns, s.host_from_local_ns - step_ns, s.rtt_ns)
                                         for s in est.samples), maxlen=est.samples.maxlen)
                    est.steps += 1
                    if self.sync.last_exchange is not None:
                        t0, t1, t2, t3 = self.sync.last_exchange
                        self.sync.last_exchange = (t0 + step_ns, t1, t2, t3 + step_ns)
                steps_seen = est.steps
            self.node.counters["clock_steps"] += 1
            self.node.log.warning("wall clock stepped by %+.1f ms: estimate moved, re-synchronising", step_ns / 1e6)
            self.resync.set()

    def _wall_minus_monotonic_ns(self, tries: int = 5) -> int | None:
        """The wall clock minus the monotonic clock, read between two monotonic readings less than
        0.5 ms apart (a thread descheduled mid-reading must not look like a step); None if none was."""
        for _ in range(tries):
            m0 = time.monotonic_ns()
            wall = self.clock.now_ns()
            m1 = time.monotonic_ns()
            if m1 - m0 < CLOCK_WATCH_BRACKET_NS:
                return wall - (m0 + m1) // 2
        return None

    def on_host_alive(self, key: str, alive: bool) -> None:
        """The host's liveliness: when it comes back (host restart, reconnection) re-sync and resend."""
        if not alive:
            self.node.log.warning("host %s gone: keeping %d unacknowledged frame(s)", key.rsplit("/", 1)[-1],
                                  len(self.pending))
            return
        if self.host_seen:
            self.node.log.info("host %s is back: re-synchronising and resending", key.rsplit("/", 1)[-1])
            self.resync.set()
            with self.lock:
                shots = list(self.pending)
            for shot in shots:
                threading.Thread(target=self.send, args=(shot,), daemon=True).start()
        self.host_seen = True

    def describe_sync(self) -> str:
        return self.sync.describe()

    def offset_at(self, local_ns: int, method: str) -> tuple[float, float]:
        return self.sync.offset_at(local_ns, method)

    # -- capture ------------------------------------------------------------------------
    def on_shoot(self, msg: Shoot, key: str) -> None:
        if msg.expected and self.node.id not in msg.expected:
            return
        threading.Thread(target=self.capture_for, args=(msg,), daemon=True).start()

    def capture_for(self, msg: Shoot) -> None:
        self._net_sleep(reliable=True)  # the trigger's own trip
        if not self.sync.ready():
            self.node.log.error("shot %s: no clock sync yet, cannot place the instant", msg.shot)
            return
        method = msg.settings.get("clock_method", "filtered")
        now_local = self.clock.now_ns()
        offset, _ = self.offset_at(now_local, method)
        target_local = int(msg.capture_at_ns - offset)
        offset, unc = self.offset_at(target_local, method)  # the offset at the instant (drift)
        target_local = int(msg.capture_at_ns - offset)
        mode = msg.settings.get("capture_mode", self.args.capture)
        phase_align = bool(msg.settings.get("phase_align", self.args.phase_align))
        if target_local < self.clock.now_ns():
            self.node.log.warning("shot %s: trigger arrived %.1f ms after the instant", msg.shot,
                                  (self.clock.now_ns() - target_local) / 1e6)
        self.source.prepare(target_local, phase_align)
        wake_late_ns = sleep_until(self.clock, target_local)
        try:
            cap: Captured = self.source.capture(target_local, mode if mode == "stream" or self.source.can_still else "stream")
            jpeg, size_wh, scale = encode_jpeg(cap.image, self.args.jpeg_quality, self.args.max_width)
        except SourceError as exc:
            self.node.status(msg.shot, "capture", 0, 1, f"camera {self.node.id}: {exc}", True)
            return
        frame_host_ns = int(cap.exposure_local_ns + offset)
        frame = Frame(
            shot=msg.shot, cam=self.node.id, jpeg=jpeg, image_size_wh=list(size_wh),
            focal_px_guess=float(cap.focal_px_guess * scale), capture_at_ns=msg.capture_at_ns,
            frame_host_ns=frame_host_ns, residual_ns=frame_host_ns - msg.capture_at_ns,
            host_from_local_ns=int(offset), offset_uncertainty_ns=int(unc), wake_late_ns=int(wake_late_ns),
            capture_mode=mode, source=self.args.source, extra={**cap.extra, "clock_method": method},
        )
        with self.lock:
            self.pending[msg.shot] = frame
        self.spool(frame)
        self.node.log.info("shot %s: captured (residual %.3f ms, woke %.3f ms late)", msg.shot,
                           frame.residual_ns / 1e6, wake_late_ns / 1e6)
        upload_delay_s = float(getattr(self.args, "sim_upload_delay_s", 0.0) or 0.0)
        if upload_delay_s > 0:
            time.sleep(upload_delay_s)  # a slow uplink (simulation): the frame waits in the outbox
        self.send(msg.shot)

    # -- outbox -------------------------------------------------------------------------
    def spool(self, frame: Frame) -> None:
        try:
            write_atomic(self.outbox / f"{frame.shot}.frame", encode(frame))
        except (OSError, ProtocolError) as exc:
            self.node.log.warning("shot %s: frame kept in memory only (outbox: %s)", frame.shot, exc)

    def unspool(self, shot: str) -> None:
        try:
            (self.outbox / f"{shot}.frame").unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            self.node.log.warning("shot %s: outbox entry not removed: %s", shot, exc)

    def load_outbox(self) -> list[str]:
        """Frames an earlier run of this camera took and the host never acknowledged."""
        shots = []
        for path in sorted(self.outbox.glob("*.frame")) if self.outbox.is_dir() else []:
            try:
                frame = decode(path.read_bytes(), Frame)
            except (OSError, ProtocolError) as exc:
                self.node.log.warning("outbox entry %s dropped: %s", path.name, exc)
                path.unlink(missing_ok=True)
                continue
            if frame.cam != self.node.id:
                continue
            with self.lock:
                self.pending[frame.shot] = frame
            shots.append(frame.shot)
        if shots:
            self.node.log.info("outbox: %d frame(s) of an earlier run to deliver: %s", len(shots), ", ".join(shots))
        return shots

    def send(self, shot: str) -> None:
        with self.lock:
            frame = self.pending.get(shot)
            if frame is None:
                return
            self.last_sent_ns[shot] = time.monotonic_ns()
            attempt = frame.attempt
            frame.attempt += 1
        self._net_sleep(reliable=True)
        frame_to_send = Frame(**{**frame.__dict__, "attempt": attempt})
        self.node.publish(self.node.keys.frame(shot, self.node.id), frame_to_send)

    def on_ack(self, msg: FrameAck, key: str) -> None:
        if msg.cam != self.node.id:
            return
        with self.lock:
            if msg.stored:
                self.pending.pop(msg.shot, None)
                self.last_sent_ns.pop(msg.shot, None)
                drop = True
            elif msg.shot in self.pending:
                self.node.log.error("shot %s: host refused the frame: %s", msg.shot, msg.reason)
                # The host says whether a resend may succeed (a full disk, a host fault); anything
                # else (an unknown shot, a frame it judged malformed) would be refused again.
                drop = not msg.retry
                if drop:
                    self.pending.pop(msg.shot, None)
                    self.last_sent_ns.pop(msg.shot, None)
            else:
                drop = False
        if drop:
            self.unspool(msg.shot)

    def resend_loop(self) -> None:
        while not self.node.wait(0.25):
            now = time.monotonic_ns()
            with self.lock:
                due = [s for s, t in self.last_sent_ns.items() if now - t >= CAMERA_RESEND_PERIOD_NS]
            for shot in due:
                self.node.log.info("shot %s: no ack yet, sending again", shot)
                self.send(shot)

    def preview_loop(self) -> None:
        while not self.node.wait(self.args.preview_s):
            img = self.source.preview()
            if img is None:
                continue
            jpeg, _, _ = encode_jpeg(img, 60, 240)
            self.node.publish(self.node.keys.preview(self.node.id), Preview(self.node.id, jpeg, self.clock.now_ns()))


def make_clock(args: argparse.Namespace):
    if not args.source.startswith("sim"):
        return SystemClock()
    if args.sim_offset_s is not None or args.sim_drift_ppm is not None:
        return SkewedClock(int((args.sim_offset_s or 0.0) * NS_PER_S), args.sim_drift_ppm or 0.0)
    return random_camera_clock(np.random.default_rng(args.sim_seed * 7919 + args.sim_index))


def main(args: argparse.Namespace) -> int:
    clock = make_clock(args)
    source = open_source(args.source, clock, args)
    node_id = args.node_id or (sanitize_id(source.id_hint) if source.id_hint else None)
    net = NetworkModel(args.sim_profile, seed=args.sim_seed * 104729 + args.sim_index) if args.sim_profile != "none" else None
    try:
        with Node(args, "camera", node_id) as node:
            cam = Camera(node, args, clock, source, net)
            node.subscribe(node.keys.shoot, cam.on_shoot, Shoot)
            node.subscribe(node.keys.ack_all_for(node.id), cam.on_ack, FrameAck)
            node.watch_liveliness(node.keys.alive_all("host"), cam.on_host_alive)
            for shot in cam.load_outbox():
                with cam.lock:
                    cam.last_sent_ns[shot] = 0  # due at once: the resend loop delivers it
            threads = [threading.Thread(target=cam.sync_loop, daemon=True),
                       threading.Thread(target=cam.resend_loop, daemon=True),
                       threading.Thread(target=cam.resync_loop, daemon=True),
                       threading.Thread(target=cam.clock_watch_loop, daemon=True)]
            step_ms = float(getattr(args, "sim_step_ms", 0.0) or 0.0)
            if step_ms and isinstance(clock, SkewedClock):
                timer = threading.Timer(float(getattr(args, "sim_step_at_s", 0.0) or 0.0), clock.step,
                                        (int(step_ms * NS_PER_MS),))
                timer.daemon = True
                timer.start()
            if args.preview_s > 0:
                threads.append(threading.Thread(target=cam.preview_loop, daemon=True))
            for t in threads:
                t.start()
            print(f"freezeframe camera {node.id}: source {args.source}, capture {args.capture}", flush=True)
            node.wait()
    finally:
        source.close()
    return 0
