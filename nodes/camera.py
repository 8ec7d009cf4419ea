"""``freezeframe camera``: clock sync with the host, capture at the scheduled instant, upload.

Queries ``clock``; publishes ``sync/<cam>``, ``shot/<s>/frame/<cam>``, ``preview/<cam>``;
subscribes ``cmd/shoot`` and ``shot/*/ack/<cam>``. Keeps every frame until the host
acknowledges it (resent every second and after a reconnect), in memory and in its outbox on disk,
as ``nodes.clip`` keeps a clip's chunks: a restarted camera sends them again.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np

from nodes.runtime import Node, NodeOptions
from nodes.runtime.clocksync import HostClockSync, burst_count
from nodes.camera_settings import CameraControls, attach_sim_exposure
from nodes.clip import ClipSender
from nodes.sources import Captured, SourceError, open_source
from protocol.clock import SystemClock, sleep_until, still_exposure_local_ns
from protocol.constants import (
    CAMERA_RESEND_PERIOD_NS,
    CLOCK_STEP_THRESHOLD_NS,
    CLOCK_WATCH_BRACKET_NS,
    CLOCK_WATCH_PERIOD_NS,
    NS_PER_MS,
    NS_PER_S,
)
from protocol.errors import ProtocolError
from protocol.ids import sanitize_id
from protocol.messages import (CameraSettings, ClipAck, Frame, FrameAck, Preview, PreviewRequest, Shoot, decode,
                               encode)
from viewsynth.camera import write_atomic
from viewsynth.imageio import encode_image


@dataclass(frozen=True, kw_only=True)
class CameraConfig(NodeOptions):
    """``freezeframe camera`` (nodes/commands/rig.py has each option's help)."""

    source: str = "sim"                # sim | opencv:<index-or-url> | video:<file> | folder:<dir>
    capture: str = "still"             # still | stream | clip
    clip_before_s: float = 1.0         # clip: seconds of stream kept before the trigger
    clip_after_s: float = 1.0          # clip: and after it
    fps: float | None = None           # stream frame rate (sim default 30)
    phase_align: bool = False
    jpeg_quality: int = 92
    max_width: int = 800               # px; 0 = never downscale
    resync_s: float = 5.0              # seconds between clock bursts
    preview_s: float = 0.0             # seconds between aiming thumbnails; 0 = off
    sim_index: int = 0
    sim_cameras: int = 8
    sim_seed: int = 0
    sim_size: tuple[int, int] = (800, 600)   # (W, H) px
    sim_subject: str = "cylinder"      # person | cylinder
    motion_speed: float = 1.0          # the person's walk speed factor
    sim_offset_s: float | None = None  # None: random within 5 s
    sim_drift_ppm: float | None = None  # None: random within 50 ppm
    sim_profile: str = "none"          # network profile: none, lan, wifi, congested
    sim_step_at_s: float = 0.0
    sim_step_ms: float = 0.0
    sim_upload_delay_s: float = 0.0
    sim_exposure_spread: float = 0.0   # seeded per-camera auto exposure / white balance offset (0 = none)



def encode_jpeg(image_rgb: np.ndarray, quality: int, max_width: int) -> tuple[bytes, tuple[int, int], float]:
    """JPEG bytes, (w, h) and the scale applied (<= 1) for an RGB image."""
    h, w = image_rgb.shape[:2]
    scale = 1.0
    if max_width and w > max_width:
        scale = max_width / w
        image_rgb = cv2.resize(image_rgb, (max_width, round(h * scale)), interpolation=cv2.INTER_AREA)
    return encode_image(image_rgb, ".jpg", quality), (image_rgb.shape[1], image_rgb.shape[0]), scale


class Camera:
    """A camera node's state: clock client, frames awaiting the host's ack (memory and outbox)."""

    def __init__(self, node: Node, config: CameraConfig, clock, source, net=None):
        self.node, self.config, self.clock, self.source, self.net = node, config, clock, source, net
        self.sync = HostClockSync(node, clock, self._net_sleep)
        self.lock = threading.Lock()
        self.pending: dict[str, Frame] = {}      # shot -> frame not yet acknowledged
        self.last_sent_ns: dict[str, int] = {}
        # Frames not yet acknowledged are also on disk, so a camera killed mid-upload resends them
        # when it starts again (no frame taken is lost).
        self.outbox = node.data_dir / "outbox" / node.id
        self.resync = threading.Event()          # set: run a full clock burst now
        self.host_seen = False
        self.controls = CameraControls(node, source, clock, encode_jpeg)  # exposure lock, leased thumbnails
        self.clips = ClipSender(self, encode_jpeg)  # --capture clip: the window's frames, chunked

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

    def upload_sleep(self, nbytes: int) -> None:
        """The simulated uplink: one reliable trip plus ``nbytes`` at the profile's rate."""
        if self.net is not None:
            time.sleep((self.net.reliable_delay_ns() + self.net.upload_ns(nbytes)) / 1e9)

    def report(self) -> None:
        report = self.sync.report(self.node.id)
        if report is not None:
            self.node.publish(self.node.keys.sync(self.node.id), report)

    def sync_loop(self) -> None:
        self.sync.run(self.config.resync_s, self.report)

    def resync_loop(self) -> None:
        """A full burst and a report whenever ``self.resync`` is set (host back, clock step)."""
        while not self.node.stopping.is_set():
            if self.resync.wait(0.25):
                self.resync.clear()
                self.sync.burst(burst_count(0))
                self.report()
                self.node.log.info("clock re-synchronised: %s", self.sync.describe())

    def clock_watch_loop(self) -> None:
        """Notice a wall-clock step (NTP step, the user setting the time) at once, without the network.

        The wall clock minus the monotonic clock only moves by drift (microseconds per second);
        a jump beyond CLOCK_STEP_THRESHOLD_NS is a step: the estimate is moved by it, so the next
        shot is placed right already, and a full burst confirms the new offset.
        """
        last = self._wall_minus_monotonic_ns()
        steps_seen = self.sync.steps()
        while not self.node.wait(CLOCK_WATCH_PERIOD_NS / NS_PER_S):
            now = self._wall_minus_monotonic_ns()
            step_ns = None if now is None or last is None else now - last
            last = now if now is not None else last
            if step_ns is not None and abs(step_ns) > CLOCK_STEP_THRESHOLD_NS:
                # An exchange since the last check may have revealed the step already (the window
                # restarted after it): then the estimate is left alone.
                self.sync.shift_local_clock(step_ns, unless_steps_changed_from=steps_seen)
                self.node.counters["clock_steps"] += 1
                self.node.log.warning("wall clock stepped by %+.1f ms: estimate moved, re-synchronising",
                                      step_ns / 1e6)
                self.resync.set()
            steps_seen = self.sync.steps()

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
            threading.Thread(target=self.clips.resend_all, daemon=True).start()
        self.host_seen = True

    # -- capture ------------------------------------------------------------------------
    def on_shoot(self, msg: Shoot, key: str) -> None:
        received_local_ns = self.clock.now_ns()  # in the Zenoh callback: as close to the wire as Python gets
        if msg.expected and self.node.id not in msg.expected:
            return
        threading.Thread(target=self.capture_for, args=(msg, received_local_ns), daemon=True).start()

    def _trigger_arrival_local_ns(self, received_local_ns: int) -> int:
        """When the trigger reached this camera, its clock: the Zenoh arrival plus the simulated trip.

        The simulated one-way delay (a loss: a retransmission) is added to the callback's stamp, so
        this thread's own scheduling is not part of it; the camera waits until then (it cannot act
        on a trigger it has not received yet).
        """
        if self.net is None:
            return received_local_ns
        arrived_local_ns = received_local_ns + self.net.reliable_delay_ns()
        time.sleep(max(0, arrived_local_ns - self.clock.now_ns()) / NS_PER_S)
        return arrived_local_ns

    def capture_for(self, msg: Shoot, received_local_ns: int) -> None:
        arrived_local_ns = self._trigger_arrival_local_ns(received_local_ns)
        if not self.sync.ready():
            self.node.log.error("shot %s: no clock sync yet, cannot place the instant", msg.shot)
            return
        method = msg.settings.get("clock_method", "filtered")
        target_local, offset, unc = self.sync.local_from_host_ns(msg.capture_at_ns, method)
        mode = msg.settings.get("capture_mode", self.config.capture)
        source_mode = mode if mode == "stream" or self.source.can_still else "stream"
        phase_align = bool(msg.settings.get("phase_align", self.config.phase_align))
        if mode == "clip":  # nodes.clip: the window around the instant, from the stream
            self.source.prepare(target_local, phase_align)
            try:
                self.clips.capture(msg, method)
            except SourceError as exc:
                self.node.status(msg.shot, "capture", 0, 1, f"camera {self.node.id}: {exc}", True)
            return
        late = False
        if source_mode == "still":
            # A still exposes once the camera knows the instant: a late trigger gives a late photo.
            exposure_local, late = still_exposure_local_ns(target_local, arrived_local_ns)
        else:
            exposure_local = target_local  # a stream keeps the frame nearest the instant, past or not
        if late:
            self.node.counters["late_triggers"] += 1
            self.node.log.warning("shot %s: trigger arrived %.1f ms after the instant: exposing at its arrival",
                                  msg.shot, (arrived_local_ns - target_local) / 1e6)
        self.source.prepare(exposure_local, phase_align)
        wake_late_ns = sleep_until(self.clock, exposure_local)
        try:
            cap: Captured = self.source.capture(exposure_local, source_mode)
            jpeg, size_wh, scale = encode_jpeg(cap.image, self.config.jpeg_quality, self.config.max_width)
        except SourceError as exc:
            self.node.status(msg.shot, "capture", 0, 1, f"camera {self.node.id}: {exc}", True)
            return
        frame_host_ns = int(cap.exposure_local_ns + offset)
        evidence = {"clock_method": method, "trigger_arrived_local_ns": int(arrived_local_ns), "late_trigger": late}
        frame = Frame(
            shot=msg.shot, cam=self.node.id, jpeg=jpeg, image_size_wh=list(size_wh),
            focal_px_guess=float(cap.focal_px_guess * scale), capture_at_ns=msg.capture_at_ns,
            frame_host_ns=frame_host_ns, residual_ns=frame_host_ns - msg.capture_at_ns,
            host_from_local_ns=int(offset), offset_uncertainty_ns=int(unc), wake_late_ns=int(wake_late_ns),
            capture_mode=mode, source=self.config.source, extra=self.controls.frame_extra({**cap.extra, **evidence}),
        )
        with self.lock:
            self.pending[msg.shot] = frame
        self.spool(frame)
        self.node.log.info("shot %s: captured (residual %.3f ms, woke %.3f ms late%s)", msg.shot,
                           frame.residual_ns / 1e6, wake_late_ns / 1e6, ", late trigger" if late else "")
        if self.config.sim_upload_delay_s > 0:
            time.sleep(self.config.sim_upload_delay_s)  # a slow uplink (simulation): the frame waits in the outbox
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
        self.upload_sleep(len(frame.jpeg))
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
        while not self.node.wait(self.config.preview_s):
            img = self.source.preview()
            if img is None:
                continue
            jpeg, _, _ = encode_jpeg(img, 60, 240)
            self.node.publish(self.node.keys.preview(self.node.id), Preview(self.node.id, jpeg, self.clock.now_ns()))


def make_clock(config: CameraConfig):
    """The camera's clock: the system clock, or for ``--source sim`` a skewed simulated one."""
    if not config.source.startswith("sim"):
        return SystemClock()
    from sim.clock import SkewedClock, random_camera_clock  # the simulator only when asked for

    if config.sim_offset_s is not None or config.sim_drift_ppm is not None:
        return SkewedClock(int((config.sim_offset_s or 0.0) * NS_PER_S), config.sim_drift_ppm or 0.0)
    return random_camera_clock(np.random.default_rng(config.sim_seed * 7919 + config.sim_index))


def make_network(config: CameraConfig):
    """The simulated network on this camera's traffic (``--sim-profile``), None for none."""
    if config.sim_profile == "none":
        return None
    from sim.network import NetworkModel

    return NetworkModel(config.sim_profile, seed=config.sim_seed * 104729 + config.sim_index)


def main(config: CameraConfig) -> int:
    clock = make_clock(config)
    source = open_source(config.source, clock, config.fps, config.sim_index, config.sim_cameras, config.sim_seed,
                         config.sim_size, config.sim_subject, config.motion_speed)
    if config.source.startswith("sim"):
        attach_sim_exposure(source, config.sim_seed, config.sim_index, config.sim_exposure_spread)
    node_id = config.node_id or (sanitize_id(source.id_hint) if source.id_hint else None)
    net = make_network(config)
    try:
        with Node(config, "camera", node_id) as node:
            cam = Camera(node, config, clock, source, net)
            node.subscribe(node.keys.camera_settings, cam.controls.on_settings, CameraSettings)
            node.subscribe(node.keys.preview_request, cam.controls.on_preview_request, PreviewRequest)
            node.subscribe(node.keys.shoot, cam.on_shoot, Shoot)
            node.subscribe(node.keys.ack_all_for(node.id), cam.on_ack, FrameAck)
            node.subscribe(node.keys.clip_ack_all_for(node.id), cam.clips.on_ack, ClipAck)
            node.watch_liveliness(node.keys.alive_all("host"), cam.on_host_alive)
            for shot in cam.load_outbox():
                with cam.lock:
                    cam.last_sent_ns[shot] = 0  # due at once: the resend loop delivers it
            cam.clips.load_outbox(node.id)  # clips too (each chunk due at once)
            threads = [threading.Thread(target=cam.sync_loop, daemon=True),
                       threading.Thread(target=cam.resend_loop, daemon=True),
                       threading.Thread(target=cam.clips.resend_loop, daemon=True),
                       threading.Thread(target=cam.resync_loop, daemon=True),
                       threading.Thread(target=cam.clock_watch_loop, daemon=True)]
            if config.sim_step_ms and hasattr(clock, "step"):
                timer = threading.Timer(config.sim_step_at_s, clock.step, (int(config.sim_step_ms * NS_PER_MS),))
                timer.daemon = True
                timer.start()
            threads.append(threading.Thread(target=cam.controls.preview_lease_loop, daemon=True))
            if config.preview_s > 0:
                threads.append(threading.Thread(target=cam.preview_loop, daemon=True))
            for t in threads:
                t.start()
            print(f"freezeframe camera {node.id}: source {config.source}, capture {config.capture}", flush=True)
            node.wait()
            end = time.monotonic() + 3.0  # let the loops leave their C calls (a render, an encode) before exit
            for t in threads:
                t.join(max(0.0, end - time.monotonic()))
    finally:
        source.close()
    return 0
