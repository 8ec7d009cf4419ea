"""Commands of the capture rig: host, camera, shoot, demo, process, bench sync, bench pipeline."""

from __future__ import annotations

import argparse

from nodes.commands import command
from nodes.runtime.options import add_node_args
from pipeline.options import PROXIES, PROXIES_HELP, PROXY_ALIASES, SIM_SUBJECTS, SubjectOptions

# Start-up errors of a node (unreachable router, unusable source): one line, exit 1.
NODE_ERRORS = ("nodes.runtime.errors:NodeStartError", "nodes.sources:SourceError")


def add_subject_args(p: argparse.ArgumentParser) -> None:
    """The simulated rig's subject (``pipeline.options.SubjectOptions``): the demo and every bench that builds one."""
    g = p.add_argument_group("simulated subject")
    g.add_argument("--subject", choices=list(SIM_SUBJECTS), default=SubjectOptions.subject,
                   help="person: a walking figure (default); cylinder: the paper's proxies, still (the paper-check scene)")
    g.add_argument("--motion-speed", type=float, default=SubjectOptions.motion_speed,
                   help="the person's walk speed factor (default 1.0)")


def add_clip_args(p: argparse.ArgumentParser, capture_default: str | None = "still") -> None:
    """``--capture`` with ``clip`` and the clip's window (docs/clips.md); ``capture_default`` None: the cameras' own."""
    p.add_argument("--capture", choices=["still", "stream", "clip"], default=capture_default,
                   help="still at the instant, the nearest stream frame, or a clip of the stream around it")
    p.add_argument("--clip-before-s", type=float, default=1.0, help="clip: seconds kept before the trigger (default 1)")
    p.add_argument("--clip-after-s", type=float, default=1.0, help="clip: seconds kept after the trigger (default 1)")


def register(sub, bench_sub) -> None:
    p = sub.add_parser("host", help="run the rig's host: Zenoh router, clock server, trigger and shot store")
    add_node_args(p, default_mode="router", with_id=True)
    p.add_argument("--allowance-ms", type=float, default=100.0, help="trigger allowance on top of the largest delay (paper: 100)")
    p.add_argument("--frame-timeout-s", type=float, default=8.0, help="frames later than capture + this are missing")
    p.add_argument("--shots", type=int, default=0, help="fire this many shots by itself")
    p.add_argument("--interval", type=float, default=5.0, help="seconds between those shots")
    p.add_argument("--wait-cameras", type=int, default=1, help="with --shots: wait for this many synced cameras")
    p.add_argument("--first-shot-after-s", type=float, default=1.0, help="with --shots: earliest first shot")
    p.add_argument("--forget-s", type=float, default=600.0,
                   help="a camera offline for longer than this is no longer expected (until then: reported missing)")
    p.add_argument("--keep", type=int, default=0, help="keep only the newest N shots (0 = keep all)")
    p.add_argument("--min-free-mb", type=float, default=200.0, help="refuse new shots and frames below this free space")
    p.add_argument("--sim-truth", action="store_true", help="write truth/ for frames from simulated cameras")
    p.set_defaults(func=command("nodes.host", "HostConfig", errors=NODE_ERRORS))

    p = sub.add_parser("camera", help="run a camera: sync its clock, capture at the instant, upload")
    add_node_args(p)
    p.add_argument("--source", default="sim", help="sim | opencv:<index-or-url> | video:<file> | folder:<dir>")
    add_clip_args(p)
    p.add_argument("--fps", type=float, default=None, help="stream frame rate (sim default 30)")
    p.add_argument("--phase-align", action="store_true", help="shift the stream's frame phase so a frame lands on the instant")
    p.add_argument("--jpeg-quality", type=int, default=92)
    p.add_argument("--max-width", type=int, default=800, help="downscale wider images to this width (0 = never; paper: 800)")
    p.add_argument("--resync-s", type=float, default=5.0, help="seconds between clock bursts")
    p.add_argument("--preview-s", type=float, default=0.0, help="publish an aiming thumbnail this often (0 = off)")
    g = p.add_argument_group("simulation (source sim)")
    g.add_argument("--sim-index", type=int, default=0, help="this camera's place on the arc, 0 = leftmost")
    g.add_argument("--sim-cameras", type=int, default=8, help="cameras on the simulated arc")
    g.add_argument("--sim-seed", type=int, default=0)
    g.add_argument("--sim-size", type=int, nargs=2, default=[800, 600], metavar=("W", "H"))
    g.add_argument("--sim-offset-s", type=float, default=None, help="clock offset (default: random within 5 s)")
    g.add_argument("--sim-drift-ppm", type=float, default=None, help="clock drift (default: random within 50 ppm)")
    g.add_argument("--sim-subject", choices=["person", "cylinder"], default="cylinder",
                   help="the simulated subject: the walking person, or the paper's still cylinder")
    g.add_argument("--motion-speed", type=float, default=1.0, help="the person walks this many times faster than real time")
    g.add_argument("--sim-profile", default="none", help="network profile on this camera's traffic: none, lan, wifi, congested")
    g.add_argument("--sim-step-at-s", type=float, default=0.0, help="with --sim-step-ms: when (s after start) the clock steps")
    g.add_argument("--sim-step-ms", type=float, default=0.0, help="make this camera's wall clock jump by this much once")
    g.add_argument("--sim-upload-delay-s", type=float, default=0.0,
                   help="hold each frame this long before its first upload (a slow uplink; the frame waits in the outbox)")
    g.add_argument("--sim-exposure-spread", type=float, default=0.0,
                   help="give this camera a seeded auto exposure and white balance offset (1 = 0.35 EV, 500 K "
                        "1-sigma; 0 = none), which a console lock (cmd/camera-settings) replaces")
    p.set_defaults(func=command("nodes.camera", "CameraConfig", errors=NODE_ERRORS))

    p = sub.add_parser("shoot", help="ask the host for a shot and wait until it is stored")
    add_node_args(p)
    p.add_argument("--timeout-s", type=float, default=60.0)
    p.add_argument("--wait-cameras", type=int, default=0, help="first wait until this many cameras are synchronised")
    p.add_argument("--clock-method", choices=["filtered", "single"], default=None, help=argparse.SUPPRESS)
    add_clip_args(p, capture_default=None)
    p.set_defaults(func=command("nodes.shoot", "ShootConfig", errors=NODE_ERRORS))

    p = sub.add_parser("demo", help="a whole simulated rig on this machine, ending in a bullet-time video")
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument("--shots", type=int, default=1)
    p.add_argument("--profile", default="lan", help="simulated network: none, lan, wifi, congested")
    p.add_argument("--rerun", nargs="+", default=None, metavar="MODE",
                   help="off | save PATH | connect [URL] | spawn (default: save under DATA/runs/<session>/)")
    p.add_argument("--data", default="./freezeframe-data")
    p.add_argument("--rig", default="demo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--texture-workers", type=int, default=2, help="texture worker processes (each image goes to one)")
    p.add_argument("--start-timeout-s", type=float, default=120.0)
    p.add_argument("--shot-timeout-s", type=float, default=300.0)
    p.add_argument("--sim-exposure-spread", type=float, default=1.0,
                   help="the cameras' seeded auto exposure / white balance offsets (0 = none; see freezeframe camera)")
    add_clip_args(p)
    add_subject_args(p)
    p.set_defaults(func=command("nodes.demo", "DemoConfig"))

    p = sub.add_parser("process", help="the whole pipeline, offline, on photos or synchronised videos you already have")
    p.add_argument("input", help="a folder of photos taken at one instant, or of synchronised videos (one per camera)")
    p.add_argument("--calib", help="a rig calibration: calibration.json, Middlebury *_par.txt or Qualisys .qca.txt")
    p.add_argument("--frame", type=int, default=None, help="videos: the frame index to use (default 0)")
    p.add_argument("--time", dest="time_s", type=float, default=None, help="videos: the time in seconds to use")
    p.add_argument("--segmenter", choices=["person", "selfie", "pose", "geometry", "onnx"], default=None,
                   help="default: selfie (people) when the model is installed, else geometry; pose: the "
                        "full-body model (`freezeframe models install`)")
    p.add_argument("--seg-model", default=None, help="an ONNX segmentation model (with --segmenter onnx)")
    p.add_argument("--max-width", type=int, default=800, help="downscale wider images to this width (0 = never)")
    p.add_argument("--duration-s", type=float, default=4.0)
    p.add_argument("--proxies", choices=[*PROXIES, *PROXY_ALIASES], default="depth", help=PROXIES_HELP)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--name", default=None, help="the shot id (default: the input folder's name + time)")
    p.add_argument("--data", default="./freezeframe-data")
    p.add_argument("--rerun", nargs="+", default=["off"], metavar="MODE", help="off | save PATH | connect [URL] | spawn")
    p.set_defaults(func=command("nodes.process", "ProcessConfig"))

    p = bench_sub.add_parser("pipeline", help="trigger to video on the simulated rig: cold and warm shot, per stage")
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument("--profile", default="lan")
    p.add_argument("--runs", type=int, default=3, help="repeat the whole measurement and report medians (default 3)")
    p.add_argument("--proxies", nargs="+", choices=[*PROXIES, *PROXY_ALIASES], default=["depth", "cylinder"],
                   help="one rig per value in each run, compared in the same run (default: depth cylinder); "
                        "the first value's shots are cold/warm. " + PROXIES_HELP)
    add_subject_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=command("bench.pipeline", "BenchPipelineConfig"))

    p = bench_sub.add_parser("sync", help="the paper's stopwatch experiment on the simulated rig")
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--profile", default="wifi")
    add_clip_args(p)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--phase-align", action="store_true")
    p.add_argument("--port", type=int, default=0, help="router port (default: a free one)")
    add_subject_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=command("bench.sync", "BenchSyncConfig"))
