"""``freezeframe demo``: a whole simulated rig on this machine, ending in a bullet-time video.

Starts the host (with its in-process Zenoh router), N simulated cameras, the geometry worker,
a texture worker and the renderer as separate processes; waits for the clocks to settle;
fires the shots; shows each stage's progress; prints the video and the Rerun recording; stops
every process it started, also on Ctrl-C.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from nodes.errors import UserError
from nodes.runtime import DEFAULT_PORT, Node, NodeOptions, parse_rerun_option
from nodes.runtime.options import DEFAULT_DATA
from nodes.runtime.procs import ProcessGroup, free_port, freezeframe_cmd, wait_for
from nodes.shoot import RigClient, capture_settings
from pipeline.options import SubjectOptions, segmenter_for_subject
from pipeline.report import format_stages, write_report
from pipeline.shotdir import ShotDir
from protocol.messages import Status


def sim_camera_args(subject: SubjectOptions) -> list[str]:
    """The simulated camera's subject flags (``freezeframe camera --sim-subject --motion-speed``)."""
    return ["--sim-subject", subject.subject, "--motion-speed", repr(float(subject.motion_speed))]


@dataclass(frozen=True, kw_only=True)
class DemoConfig(SubjectOptions):
    """``freezeframe demo``."""

    cameras: int = 8
    shots: int = 1
    profile: str = "lan"  # simulated network: none, lan, wifi, congested
    rerun: tuple[str, ...] | None = None  # None = save under DATA/runs/<session>/
    data: str = DEFAULT_DATA
    rig: str = "demo"
    seed: int = 0
    texture_workers: int = 2  # texture worker processes (each image goes to one)
    start_timeout_s: float = 120.0
    shot_timeout_s: float = 300.0
    sim_exposure_spread: float = 1.0  # the cameras' seeded auto-exposure offsets (sim.exposure; 0 = none)
    capture: str = "still"  # still | stream | clip (docs/clips.md)
    clip_before_s: float = 1.0
    clip_after_s: float = 1.0
    proxies: str = "depth"  # the renderer's --proxies (bench pipeline; the demo has no flag for it)


def shot_settings(args: DemoConfig) -> dict:
    """The demo's shot settings: none for stills (the cameras' default); a clip's window, and a
    deadline that leaves the simulated cameras time to render their clips (~0.15 s a frame, the
    cameras sharing the machine's cores)."""
    if args.capture == "still":
        return {}
    settings = capture_settings(args.capture, args.clip_before_s, args.clip_after_s)
    if args.capture == "clip":
        frames = (args.clip_before_s + args.clip_after_s) * 30
        settings["frame_timeout_s"] = 8.0 + 0.6 * frames * args.cameras / max(1, os.cpu_count() or 1)
        settings["phase_align"] = True  # the frames from the trigger's arrival on land on the instant's grid
    return settings


def port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


class Progress:
    """Prints one line per stage change, from the rig's status messages."""

    def __init__(self, out=sys.stdout):
        self.out = out
        self.last: dict[tuple[str, str], tuple[int, int]] = {}
        self.lock = threading.Lock()

    def on_status(self, msg: Status, key: str) -> None:
        with self.lock:
            k = (msg.node, msg.stage)
            if not msg.error and self.last.get(k) == (msg.done, msg.total):
                return
            self.last[k] = (msg.done, msg.total)
            count = f" {msg.done}/{msg.total}" if msg.total else ""
            flag = " ERROR" if msg.error else ""
            print(f"  [{msg.stage:9s}]{count} {msg.node}: {msg.message}{flag}", file=self.out, flush=True)


def stage_failure(messages: list[Status], shot: str) -> str | None:
    """The first failed stage of ``shot`` among status messages, or None.

    The workers publish ``shot/<shot>/status`` with ``error=True`` and the reason when a job
    fails (``nodes.runtime.worker.JobLoop.fail``); the shot then never gets a video.

    Returns:
        ``"<stage> stage failed on <node>: <message>"`` for the first such message, else None.
    """
    for msg in messages:
        if msg.error and msg.shot == shot:
            return f"{msg.stage} stage failed on {msg.node}: {msg.message}"
    return None


class FailureWatch:
    """Keeps the rig's error status messages (subscribed to every shot's status)."""

    def __init__(self):
        self.errors: list[Status] = []
        self.lock = threading.Lock()

    def on_status(self, msg: Status, key: str) -> None:
        if msg.error:
            with self.lock:
                self.errors.append(msg)

    def failure(self, shot: str) -> str | None:
        with self.lock:
            return stage_failure(list(self.errors), shot)


def wait_result_or_failure(rig: RigClient, watch: FailureWatch, shot: str, timeout_s: float, poll_s: float = 0.5):
    """(the shot's Result or None, the first stage failure or None): returns as soon as either comes."""
    until = time.monotonic() + timeout_s
    while True:
        result = rig.wait_result(shot, min(poll_s, max(0.0, until - time.monotonic())))
        failure = watch.failure(shot)
        if result is not None or failure is not None or time.monotonic() >= until:
            return result, failure


def node_rerun_args(mode: str, arg: str | None, rerun_dir: Path, name: str) -> list[str]:
    if mode == "off":
        return ["--rerun", "off"]
    if mode == "save":
        return ["--rerun", "save", str(rerun_dir / f"{name}.rrd")]
    return ["--rerun", "connect", arg or "rerun+http://127.0.0.1:9876/proxy"]


def merge_recordings(parts: list[Path], out: Path) -> Path | None:
    """Merge per-process .rrd files into one with the Rerun CLI (same recording id: one view)."""
    rerun = shutil.which("rerun")
    parts = [p for p in parts if p.exists() and p.stat().st_size > 0]
    if not rerun or not parts:
        return None
    with open(out, "wb") as f:
        r = subprocess.run([rerun, "rrd", "merge", *map(str, parts)], stdout=f, stderr=subprocess.PIPE, timeout=300)
    if r.returncode != 0 or out.stat().st_size == 0:
        return None
    return out


def run_rig(args: DemoConfig, log=print, progress: bool = False,
            sim_truth: bool = True) -> tuple[list[dict], Path | None]:
    """Start the simulated rig, take ``args.shots`` shots through the whole pipeline, stop it.

    ``progress`` prints the rig's status messages; ``sim_truth`` has the host write ``truth/``.

    Returns:
        the shots' reports (with ``video`` and ``shot_dir``), and the merged Rerun recording (or None).
    """
    data = Path(args.data).resolve()
    session = "demo-" + dt.datetime.now(dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    run_dir = data / "runs" / session
    rerun_dir = run_dir / "rerun"
    final_rrd = run_dir / f"{session}.rrd"
    rerun_mode, rerun_arg = parse_rerun_option(args.rerun or ["save", str(final_rrd)])
    if rerun_mode == "save":
        final_rrd = Path(rerun_arg).resolve()
    if rerun_mode == "spawn":
        import rerun as rr

        rr.spawn(connect=False)  # one viewer; every node connects to it
        rerun_mode, rerun_arg = "connect", "rerun+http://127.0.0.1:9876/proxy"
    port = DEFAULT_PORT if port_free(DEFAULT_PORT) else free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--rig", args.rig, "--data", str(data), "--recording-id", session]
    segmenter, why = segmenter_for_subject(args.subject)
    speed = f" at motion speed {args.motion_speed:g}" if args.subject == "person" else ""
    log(f"freezeframe demo: {args.cameras} simulated cameras, subject {args.subject}{speed}, network profile "
        f"{args.profile}, {args.shots} shot(s); data {data}")
    log(f"  segmenter: {segmenter} ({why})")
    log(f"  logs: {run_dir / 'logs'}")
    procs = ProcessGroup(run_dir / "logs")
    reports: list[dict] = []
    try:
        truth_flag = ["--sim-truth"] if sim_truth else []
        procs.start("host", freezeframe_cmd("host", "--listen", endpoint, *common, *truth_flag,
                                            *node_rerun_args(rerun_mode, rerun_arg, rerun_dir, "host")))
        # The clients give up on a router they cannot reach within 3 s: wait for its port (a loaded
        # machine can take longer than that to start the host).
        if not wait_for(lambda: not port_free(port) or not procs.alive("host"), args.start_timeout_s):
            raise UserError(f"the host did not listen on {endpoint} within {args.start_timeout_s:.0f} s", 1)
        if not procs.alive("host"):
            raise UserError(f"the host exited at start:\n{procs.log_tail('host')}", 1)
        client_common = ["--connect", endpoint, *common]
        for i in range(args.cameras):
            procs.start(f"cam{i:02d}", freezeframe_cmd(
                "camera", *client_common, "--source", "sim", "--sim-index", str(i), "--sim-cameras", str(args.cameras),
                "--sim-profile", args.profile, "--sim-seed", str(args.seed), *sim_camera_args(args), "--rerun", "off",
                "--sim-exposure-spread", repr(float(args.sim_exposure_spread))))
        procs.start("geometry", freezeframe_cmd("geometry", *client_common, "--id", "geometry",
                                                *node_rerun_args(rerun_mode, rerun_arg, rerun_dir, "geometry")))
        # Two texture workers: the texture stage runs while nothing else does, one per core.
        for w in range(1, args.texture_workers + 1):
            procs.start(f"texture-{w}", freezeframe_cmd(
                "texture", *client_common, "--id", f"texture-{w}", "--segmenter", segmenter, "--geometry-wait-s", "120",
                *node_rerun_args(rerun_mode, rerun_arg, rerun_dir, f"texture-{w}")))
        procs.start("renderer", freezeframe_cmd("renderer", *client_common, "--id", "renderer", "--proxies", args.proxies,
                                                *node_rerun_args(rerun_mode, rerun_arg, rerun_dir, "renderer")))
        tool = NodeOptions(rig=args.rig, connect=(endpoint,), node_id="demo", data=str(data), recording_id=session,
                           rerun=tuple(node_rerun_args(rerun_mode, rerun_arg, rerun_dir, "demo")[1:]))
        with Node(tool, "tool") as node:
            aimed = False  # the blueprint goes out once, aimed at the first shot's geometry
            if progress:
                node.subscribe(node.keys.status_all, Progress().on_status, Status)
            watch = FailureWatch()  # a failed stage ends the wait at once (no video will come)
            node.subscribe(node.keys.status_all, watch.on_status, Status)
            rig = RigClient(node)
            log(f"  waiting for {args.cameras} cameras to start and synchronise their clocks ...")
            if not rig.wait_synced(args.cameras, args.start_timeout_s):
                dead = [n for n in procs.procs if not procs.alive(n)]
                raise UserError(f"only {len(rig.synced)} of {args.cameras} cameras synchronised within "
                                f"{args.start_timeout_s:.0f} s; stopped processes: {dead or 'none'}; see {run_dir / 'logs'}", 1)
            for role in ("geometry", "texture-1", "renderer"):
                if not procs.alive(role):
                    raise UserError(f"the {role} worker exited at start:\n{procs.log_tail(role)}", 1)
            time.sleep(1.0)
            for k in range(args.shots):
                rid = rig.request(shot_settings(args))
                shoot = rig.wait_shot(rid, 10)
                if shoot is None:
                    raise UserError("the host did not schedule the shot; see " + str(run_dir / "logs" / "host.log"), 1)
                log(f"shot {shoot.shot} ({k + 1}/{args.shots}): triggered {len(shoot.expected)} cameras")
                ready = rig.wait_ready(shoot.shot, 60 + max(0, shoot.deadline_ns - time.time_ns()) / 1e9)
                if ready is None:
                    raise UserError(f"shot {shoot.shot}: frames never became ready", 1)
                result, failure = wait_result_or_failure(rig, watch, shoot.shot, args.shot_timeout_s)
                if result is None or not result.ok:
                    why = (result.error if result is not None else
                           failure or f"no video within {args.shot_timeout_s:.0f} s")
                    for role in ("geometry", "renderer", *(f"texture-{w}" for w in range(1, args.texture_workers + 1))):
                        if not procs.alive(role):
                            why += f"; the {role} worker died:\n{procs.log_tail(role)}"
                    raise UserError(f"shot {shoot.shot}: {why}", 1)
                shot_dir = Path(ready.shot_dir)
                if not aimed and node.rr is not None:
                    aimed = _send_blueprint(node.rr, args.cameras, shot_dir)
                info = ShotDir(shot_dir).read_shot({})
                total_s = (time.time_ns() - info["trigger"]["triggered_ns"]) / 1e9
                report = write_report(shot_dir, total_s=total_s)
                reports.append({**report, "video": result.video_path, "frame_count": result.frame_count,
                                "shot_dir": str(shot_dir)})
                log(f"shot {shoot.shot}: video {result.video_path} ({result.frame_count} frames)")
                log("\n".join("    " + line for line in format_stages(report).splitlines()))
            if not aimed and node.rr is not None:
                _send_blueprint(node.rr, args.cameras, None)
    finally:
        procs.stop_all()
    recording = None
    if rerun_mode == "save":
        recording = merge_recordings(sorted(rerun_dir.glob("*.rrd")), final_rrd)
    return reports, recording


def _send_blueprint(rec, n_cameras: int, shot_dir: Path | None) -> bool:
    """Send the rig's blueprint, with the 3D eye behind the cameras when ``shot_dir`` has a
    geometry. Sent once per recording: a viewer opening a saved recording keeps the first
    blueprint it finds, so it goes out when the eye can be aimed (after the first shot)."""
    from nodes.runtime import viz
    from nodes.runtime.blueprint import rig_blueprint
    from viewsynth.scene import ShotGeometry

    eye = None
    if shot_dir is not None:
        try:
            eye = viz.rig_eye(ShotGeometry.load(shot_dir))
        except (OSError, ValueError, KeyError):
            eye = None  # the viewer frames the whole scene
    rec.send_blueprint(rig_blueprint([f"cam{i:02d}" for i in range(n_cameras)], eye=eye))
    return True


def main(args: DemoConfig) -> int:
    try:
        reports, recording = run_rig(args, log=lambda s: print(s, flush=True), progress=True)
    except KeyboardInterrupt:
        print("\ninterrupted: the rig is stopped", flush=True)
        return 130
    for r in reports:
        print(f"video: {r['video']}")
    if recording:
        print(f"rerun recording: {recording} (open with `rerun {recording}`)")
    return 0
