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

import cv2
import numpy as np

from nodes.runtime import Node
from nodes.sources import Captured, SourceError, open_source
from protocol.clock import ClockEstimator, single_exchange_estimate
from protocol.constants import (
    CAMERA_RESEND_PERIOD_NS,
    CLOCK_BURST_COUNT,
    CLOCK_BURST_GAP_NS,
    CLOCK_QUERY_TIMEOUT_NS,
    NS_PER_S,
)
from protocol.errors import ProtocolError
from protocol.ids import sanitize_id
from protocol.messages import ClockReply, ClockReport, ClockRequest, Frame, FrameAck, Preview, Shoot, decode, encode
from sim.clock import SkewedClock, SystemClock, random_camera_clock, sleep_until
from sim.network import NetworkModel


def encode_jpeg(image_rgb: np.ndarray, quality: int, max_width: int) -> tuple[bytes, tuple[int, int], float]:
    """JPEG bytes, (w, h) and the scale applied (<= 1) for an RGB image."""
    h, w = image_rgb.shape[:2]
    scale = 1.0
    if max_width and w > max_width:
        scale = max_width / w
        image_rgb = cv2.resize(image_rgb, (max_width, round(h * scale)), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise SourceError("JPEG encoding failed")
    return buf.tobytes(), (image_rgb.shape[1], image_rgb.shape[0]), scale


class Camera:
    def __init__(self, node: Node, args: argparse.Namespace, clock, source, net: NetworkModel | None):
        self.node, self.args, self.clock, self.source, self.net = node, args, clock, source, net
        self.estimator = ClockEstimator()
        self.last_exchange: tuple[int, int, int, int] | None = None
        self.seq = itertools.count(1)
        self.lost = 0
        self.lock = threading.Lock()
        self.pending: dict[str, Frame] = {}      # shot -> frame not yet acknowledged
        self.last_sent_ns: dict[str, int] = {}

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

    def exchange(self) -> bool:
        seq = next(self.seq)
        t0 = self.clock.now_ns()
        if not self._net_sleep():
            self.lost += 1
            return False
        replies = self.node.session.get(self.node.keys.clock, payload=encode(ClockRequest(seq, t0)),
                                        timeout=CLOCK_QUERY_TIMEOUT_NS / 1e9)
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
        if not self._net_sleep():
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
        self.report()

    def report(self) -> None:
        with self.lock:
            if not self.estimator.ready():
                return
            est = self.estimator.estimate(self.clock.now_ns())
            steps = self.estimator.steps
        self.node.publish(self.node.keys.sync(self.node.id), ClockReport(
            self.node.id, int(est.host_from_local_ns), int(est.uncertainty_ns), int(est.asymmetry_bound_ns),
            int(est.delay_ns), int(est.max_delay_ns), est.host_from_local_drift_ppm, est.samples, self.lost, steps,
            self.clock.now_ns()))

    def sync_loop(self) -> None:
        self.burst(CLOCK_BURST_COUNT)
        self.node.log.info("clock synchronised: %s", self.describe_sync())
        while not self.node.wait(self.args.resync_s):
            self.burst(max(4, CLOCK_BURST_COUNT // 3))
            if len(self.estimator.samples) < 4:  # after a clock step the window restarted
                self.burst(CLOCK_BURST_COUNT)

    def describe_sync(self) -> str:
        with self.lock:
            if not self.estimator.ready():
                return "no samples"
            e = self.estimator.estimate(self.clock.now_ns())
        return (f"offset {e.host_from_local_ns / 1e6:+.3f} ms +/- {e.uncertainty_ns / 1e6:.3f} ms, "
                f"delay {e.delay_ns / 1e6:.2f} ms, drift {e.host_from_local_drift_ppm:+.1f} ppm, {e.samples} samples")

    def offset_at(self, local_ns: int, method: str) -> tuple[float, float]:
        with self.lock:
            if method == "single" and self.last_exchange is not None:
                e = single_exchange_estimate(*self.last_exchange)
            else:
                e = self.estimator.estimate(local_ns)
        return int(round(e.host_from_local_ns)), e.uncertainty_ns  # ints: a float ns loses 256 ns at 1e18

    # -- capture ------------------------------------------------------------------------
    def on_shoot(self, msg: Shoot, key: str) -> None:
        if msg.expected and self.node.id not in msg.expected:
            return
        threading.Thread(target=self.capture_for, args=(msg,), daemon=True).start()

    def capture_for(self, msg: Shoot) -> None:
        self._net_sleep(reliable=True)  # the trigger's own trip
        with self.lock:
            ready = self.estimator.ready()
        if not ready:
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
        self.node.log.info("shot %s: captured (residual %.3f ms, woke %.3f ms late)", msg.shot,
                           frame.residual_ns / 1e6, wake_late_ns / 1e6)
        self.send(msg.shot)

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
            elif msg.shot in self.pending:
                self.node.log.error("shot %s: host refused the frame: %s", msg.shot, msg.reason)
                if msg.reason.startswith("unknown shot"):
                    self.pending.pop(msg.shot, None)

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
            threads = [threading.Thread(target=cam.sync_loop, daemon=True),
                       threading.Thread(target=cam.resend_loop, daemon=True)]
            if args.preview_s > 0:
                threads.append(threading.Thread(target=cam.preview_loop, daemon=True))
            for t in threads:
                t.start()
            print(f"freezeframe camera {node.id}: source {args.source}, capture {args.capture}", flush=True)
            node.wait()
    finally:
        source.close()
    return 0
