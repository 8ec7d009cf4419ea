"""``freezeframe bench sync``: the paper's stopwatch experiment on the simulated rig.

Starts a host and N simulated cameras, each a separate process with its own skewed clock and
its own jittered link. Each trial fires one shot per method (``single``: one exchange, as the
paper; ``filtered``: the estimator), reads the stopwatch back from every stored image and takes
the standard deviation across cameras. A camera whose trigger came after the instant exposes at
its arrival (``late_triggers``): that stays in the figure. Also reported: the clock estimate's
own error at each exposure (the true offset is known here), with ``--subject person`` the
fastest joint's travel between a shot's earliest and latest exposure (mm, from the truth), the
simulator's exact exposure spread (no 1 ms quantisation), how late the camera processes woke (a
property of this machine, kept out of the sync figure), and trigger-to-stored times.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.common import shot_evidence, tool_options
from nodes.demo import sim_camera_args
from nodes.runtime import Node
from nodes.runtime.procs import ProcessGroup, free_port, freezeframe_cmd
from nodes.shoot import RigClient
from pipeline.options import SubjectOptions
from pipeline.shotdir import ShotDir
from protocol.constants import NS_PER_MS
from viewsynth.imageio import read_rgb

PAPER_SPREAD_MS = 15.77   # the paper's single-exchange sync figure (std across its phones)


@dataclass(frozen=True, kw_only=True)
class BenchSyncConfig(SubjectOptions):
    """``freezeframe bench sync``."""

    cameras: int = 8
    trials: int = 10
    profile: str = "wifi"
    capture: str = "still"  # still | stream | clip (bench.clipsync)
    clip_before_s: float = 1.0
    clip_after_s: float = 1.0
    fps: float = 30.0
    phase_align: bool = False
    port: int = 0  # router port; 0 = a free one
    json: bool = False


def stopwatch_quads(n_cameras: int, size_wh=(800, 600), seed: int = 0, subject: str = "cylinder") -> dict[str, np.ndarray]:
    """Each camera's stopwatch quad (the person's scene raises the stopwatch)."""
    from sim.scene import SceneRenderer, arc_rig, default_scene

    scene = default_scene(seed, subject=subject)
    return {name: SceneRenderer(scene, cam, supersample=1).stopwatch_quad()
            for name, cam in arc_rig(n_cameras, image_size_wh=size_wh, scene=scene).items()}


def read_shot(shot_dir: Path, quads: dict[str, np.ndarray]) -> dict:
    """Stopwatch readings (ms, absolute), exact exposures and wake lateness of one stored shot."""
    from sim.scene import read_stopwatch, unwrap_ms

    info, evidence = shot_evidence(shot_dir)
    read_ms, true_ns, wake_ns, clock_error_ns, late, unreadable = {}, {}, {}, {}, [], []
    for cam in info["delivered"]:
        ev = evidence[cam]
        img = read_rgb(ShotDir(shot_dir).frame_jpg(cam))
        shown = read_stopwatch(img, quads[cam])
        if shown is None:
            unreadable.append(cam)
        else:
            read_ms[cam] = unwrap_ms(shown, ev["capture_at_ns"])
        sim = ev["extra"]["sim"]
        true_ns[cam] = sim["true_exposure_ns"]
        wake_ns[cam] = ev["wake_late_ns"]
        # The host's clock is the true clock here: the estimate's own error at the exposure.
        clock_error_ns[cam] = ev["host_from_local_ns"] - (sim["true_exposure_ns"] - sim["exposure_local_ns"])
        if ev["extra"].get("late_trigger"):
            # How far after the instant (the camera's estimate of it) the trigger came, ms.
            late.append((cam, (ev["extra"]["trigger_arrived_local_ns"] - ev["capture_at_ns"] + ev["host_from_local_ns"])
                         / NS_PER_MS))
    return {"read_ms": read_ms, "true_ns": true_ns, "wake_ns": wake_ns, "clock_error_ns": clock_error_ns,
            "late": late, "unreadable": unreadable, "missing": info["missing"], "info": info}


def joint_travel(args: BenchSyncConfig, exposures: dict[str, list[list[int]]]) -> dict:
    """How far the person's fastest joint moves between a shot's earliest and latest exposure (mm, truth).

    Per method: mean and max over the shots; ``paper_15_77_ms``: what the paper's 15.77 ms spread
    would give as a spread (it is a standard deviation: 8 cameras' range is about 2.8 times it, so
    this is a lower bound), centred on each shot's mean exposure, mean over the shots.
    """
    from sim.motion import fastest_joint_travel_mm, joint_travel_for_spread_mm
    from sim.scene import default_scene

    scene = default_scene(0, subject=args.subject, motion_speed=args.motion_speed)
    out = {}
    for method, shots in exposures.items():
        mm = [fastest_joint_travel_mm(scene, min(t), max(t)) for t in shots if t]
        spread_ms = [(max(t) - min(t)) / NS_PER_MS for t in shots if t]
        out[method] = {"mean_mm": round(statistics.fmean(mm), 2) if mm else None,
                       "max_mm": round(max(mm), 2) if mm else None,
                       "spread_ms_mean": round(statistics.fmean(spread_ms), 3) if spread_ms else None}
    centres = [int(statistics.fmean(t)) for shots in exposures.values() for t in shots if t]
    paper = [joint_travel_for_spread_mm(scene, PAPER_SPREAD_MS, c) for c in centres]
    out["paper_15_77_ms"] = {"mean_mm": round(statistics.fmean(paper), 2) if paper else None}
    return out


def run(args: BenchSyncConfig, log) -> dict:
    port = args.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with tempfile.TemporaryDirectory(prefix="ff-bench-sync-") as tmp:
        data = Path(tmp) / "data"
        with ProcessGroup(Path(tmp) / "logs") as procs:
            procs.start("host", freezeframe_cmd("host", "--listen", endpoint, "--data", str(data),
                                                "--frame-timeout-s", "4"))
            for i in range(args.cameras):
                cmd = freezeframe_cmd("camera", "--connect", endpoint, "--source", "sim", "--sim-index", str(i),
                                      "--sim-cameras", str(args.cameras), "--sim-profile", args.profile,
                                      "--sim-seed", "0", "--capture", args.capture, "--fps", str(args.fps),
                                      "--resync-s", "3", *sim_camera_args(args))
                if args.phase_align:
                    cmd.append("--phase-align")
                procs.start(f"cam{i:02d}", cmd)
            quads = stopwatch_quads(args.cameras, subject=args.subject)
            with Node(tool_options(endpoint, data, "bench-sync"), "tool") as node:
                rig = RigClient(node)
                if not rig.wait_synced(args.cameras, 90):
                    raise RuntimeError(f"only {len(rig.synced)} of {args.cameras} cameras synchronised in 90 s:\n"
                                       + procs.log_tail("host"))
                time.sleep(2.0)  # let every camera finish its first burst and report
                methods = {"single": [], "filtered": []}
                exact = {"single": [], "filtered": []}
                clock_std = {"single": [], "filtered": []}
                late_triggers = {"single": 0, "filtered": 0}
                late_by_ms = {"single": [], "filtered": []}
                exposures = {"single": [], "filtered": []}   # per shot: the true exposure instants, ns
                wake_std, transfer_ms, unreadable, missing = [], [], 0, 0
                for trial in range(args.trials):
                    for method in ("single", "filtered"):
                        rid = rig.request({"clock_method": method})
                        shoot = rig.wait_shot(rid, 10)
                        if shoot is None:
                            raise RuntimeError("the host did not schedule a shot:\n" + procs.log_tail("host"))
                        ready = rig.wait_ready(shoot.shot, 30)
                        if ready is None:
                            raise RuntimeError(f"shot {shoot.shot} never became ready")
                        r = read_shot(Path(ready.shot_dir), quads)
                        missing += len(r["missing"])
                        unreadable += len(r["unreadable"])
                        if len(r["read_ms"]) >= 2:
                            methods[method].append(float(np.std(list(r["read_ms"].values()))))
                        exact[method].append(float(np.std(list(r["true_ns"].values())) / NS_PER_MS))
                        clock_std[method].append(float(np.std(list(r["clock_error_ns"].values())) / NS_PER_MS))
                        late_triggers[method] += len(r["late"])
                        late_by_ms[method] += [round(ms, 2) for _, ms in r["late"]]
                        exposures[method].append(list(r["true_ns"].values()))
                        wake_std.append(float(np.std(list(r["wake_ns"].values())) / NS_PER_MS))
                        if r["info"].get("capture_transfer_s"):
                            cap_to_store = r["info"]["capture_transfer_s"] * 1e3 - (
                                r["info"]["trigger"]["capture_at_ns"] - r["info"]["trigger"]["triggered_ns"]) / 1e6
                            transfer_ms.append(cap_to_store)
                        log(f"trial {trial + 1}/{args.trials} {method:8s}: std {methods[method][-1] if methods[method] else float('nan'):.3f} ms "
                            f"(exact {exact[method][-1]:.3f} ms, clock {clock_std[method][-1]:.3f} ms), "
                            f"{len(r['read_ms'])} read" + (f", late trigger: {', '.join(f'{c} {ms:.1f} ms' for c, ms in r['late'])}" if r["late"] else ""))
                        time.sleep(0.3)
    def summary(values):
        return {"mean_std_ms": round(statistics.fmean(values), 4) if values else None,
                "max_std_ms": round(max(values), 4) if values else None}
    return {
        "profile": args.profile,
        "cameras": args.cameras,
        "subject": args.subject,
        "motion_speed": args.motion_speed,
        "trials": args.trials,
        "capture": args.capture,
        "fps": args.fps if args.capture == "stream" else None,
        "phase_align": bool(args.phase_align),
        "methods": {m: {**summary(methods[m]), "exact_mean_std_ms": round(statistics.fmean(exact[m]), 4),
                        "clock_error_mean_std_ms": round(statistics.fmean(clock_std[m]), 4),
                        "late_triggers": late_triggers[m], "late_trigger_ms": late_by_ms[m]}
                    for m in methods},
        "late_triggers": sum(late_triggers.values()),
        **({"joint_travel": joint_travel(args, exposures)} if args.subject == "person" else {}),
        "wake_late_std_ms_mean": round(statistics.fmean(wake_std), 4),
        "capture_to_all_stored_ms_median": round(statistics.median(transfer_ms), 1) if transfer_ms else None,
        "unreadable_frames": unreadable,
        "missing_frames": missing,
    }


def main(args: BenchSyncConfig) -> int:
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    if args.capture == "clip":  # the frames chosen for an instant (bench.clipsync)
        from bench.clipsync import main_clip

        return main_clip(args, log)
    out = run(args, log)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"\nbench sync: {out['cameras']} cameras, {out['trials']} trials, profile {out['profile']}, "
              f"capture {out['capture']}")
        print(f"{'method':10s} {'mean std ms':>12s} {'max std ms':>11s} {'exact ms':>9s}")
        for m, v in out["methods"].items():
            print(f"{m:10s} {v['mean_std_ms']:12.3f} {v['max_std_ms']:11.3f} {v['exact_mean_std_ms']:9.3f}")
        print(f"late triggers (exposed at the trigger's arrival, counted in the figures): {out['late_triggers']}")
        if "joint_travel" in out:
            jt = out["joint_travel"]
            print("fastest joint's travel between a shot's earliest and latest exposure: "
                  + ", ".join(f"{m} {jt[m]['mean_mm']} mm (max {jt[m]['max_mm']})" for m in ("single", "filtered"))
                  + f"; the paper's 15.77 ms: {jt['paper_15_77_ms']['mean_mm']} mm")
        print(f"camera wake-up lateness, std across cameras: {out['wake_late_std_ms_mean']:.3f} ms (machine load, not sync)")
        print(f"capture instant to all frames stored: {out['capture_to_all_stored_ms_median']} ms (median)")
    return 0
