"""``freezeframe bench sync``: the paper's stopwatch experiment on the simulated rig.

Starts a host and N simulated cameras, each a separate process with its own skewed clock and
its own jittered link. Each trial fires one shot per method (``single``: one exchange, as the
paper; ``filtered``: the estimator), reads the stopwatch back from every stored image and takes
the standard deviation across cameras. Also reported: the simulator's exact exposure spread
(no 1 ms quantisation), how late the camera processes woke (a property of this machine, kept
out of the sync figure), and trigger-to-stored times.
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
from nodes.runtime import Node
from nodes.runtime.procs import ProcessGroup, free_port, freezeframe_cmd
from nodes.shoot import RigClient
from pipeline.shotdir import ShotDir
from protocol.constants import NS_PER_MS
from viewsynth.imageio import read_rgb


@dataclass(frozen=True, kw_only=True)
class BenchSyncConfig:
    """``freezeframe bench sync``."""

    cameras: int = 8
    trials: int = 10
    profile: str = "wifi"
    capture: str = "still"  # still | stream
    fps: float = 30.0
    phase_align: bool = False
    port: int = 0  # router port; 0 = a free one
    json: bool = False


def stopwatch_quads(n_cameras: int, size_wh=(800, 600), seed: int = 0) -> dict[str, np.ndarray]:
    from sim.scene import SceneRenderer, arc_rig, default_scene

    scene = default_scene(seed)
    return {name: SceneRenderer(scene, cam, supersample=1).stopwatch_quad()
            for name, cam in arc_rig(n_cameras, image_size_wh=size_wh, scene=scene).items()}


def read_shot(shot_dir: Path, quads: dict[str, np.ndarray]) -> dict:
    """Stopwatch readings (ms, absolute), exact exposures and wake lateness of one stored shot."""
    from sim.scene import read_stopwatch, unwrap_ms

    info, evidence = shot_evidence(shot_dir)
    read_ms, true_ns, wake_ns, unreadable = {}, {}, {}, []
    for cam in info["delivered"]:
        ev = evidence[cam]
        img = read_rgb(ShotDir(shot_dir).frame_jpg(cam))
        shown = read_stopwatch(img, quads[cam])
        if shown is None:
            unreadable.append(cam)
        else:
            read_ms[cam] = unwrap_ms(shown, ev["capture_at_ns"])
        true_ns[cam] = ev["extra"]["sim"]["true_exposure_ns"]
        wake_ns[cam] = ev["wake_late_ns"]
    return {"read_ms": read_ms, "true_ns": true_ns, "wake_ns": wake_ns, "unreadable": unreadable,
            "missing": info["missing"], "info": info}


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
                                      "--resync-s", "3")
                if args.phase_align:
                    cmd.append("--phase-align")
                procs.start(f"cam{i:02d}", cmd)
            quads = stopwatch_quads(args.cameras)
            with Node(tool_options(endpoint, data, "bench-sync"), "tool") as node:
                rig = RigClient(node)
                if not rig.wait_synced(args.cameras, 90):
                    raise RuntimeError(f"only {len(rig.synced)} of {args.cameras} cameras synchronised in 90 s:\n"
                                       + procs.log_tail("host"))
                time.sleep(2.0)  # let every camera finish its first burst and report
                methods = {"single": [], "filtered": []}
                exact = {"single": [], "filtered": []}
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
                        wake_std.append(float(np.std(list(r["wake_ns"].values())) / NS_PER_MS))
                        if r["info"].get("capture_transfer_s"):
                            cap_to_store = r["info"]["capture_transfer_s"] * 1e3 - (
                                r["info"]["trigger"]["capture_at_ns"] - r["info"]["trigger"]["triggered_ns"]) / 1e6
                            transfer_ms.append(cap_to_store)
                        log(f"trial {trial + 1}/{args.trials} {method:8s}: std {methods[method][-1] if methods[method] else float('nan'):.3f} ms "
                            f"(exact {exact[method][-1]:.3f} ms), {len(r['read_ms'])} read")
                        time.sleep(0.3)
    def summary(values):
        return {"mean_std_ms": round(statistics.fmean(values), 4) if values else None,
                "max_std_ms": round(max(values), 4) if values else None}
    return {
        "profile": args.profile,
        "cameras": args.cameras,
        "trials": args.trials,
        "capture": args.capture,
        "fps": args.fps if args.capture == "stream" else None,
        "phase_align": bool(args.phase_align),
        "methods": {m: {**summary(methods[m]), "exact_mean_std_ms": round(statistics.fmean(exact[m]), 4)}
                    for m in methods},
        "wake_late_std_ms_mean": round(statistics.fmean(wake_std), 4),
        "capture_to_all_stored_ms_median": round(statistics.median(transfer_ms), 1) if transfer_ms else None,
        "unreadable_frames": unreadable,
        "missing_frames": missing,
    }


def main(args: BenchSyncConfig) -> int:
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    out = run(args, log)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"\nbench sync: {out['cameras']} cameras, {out['trials']} trials, profile {out['profile']}, "
              f"capture {out['capture']}")
        print(f"{'method':10s} {'mean std ms':>12s} {'max std ms':>11s} {'exact ms':>9s}")
        for m, v in out["methods"].items():
            print(f"{m:10s} {v['mean_std_ms']:12.3f} {v['max_std_ms']:11.3f} {v['exact_mean_std_ms']:9.3f}")
        print(f"camera wake-up lateness, std across cameras: {out['wake_late_std_ms_mean']:.3f} ms (machine load, not sync)")
        print(f"capture instant to all frames stored: {out['capture_to_all_stored_ms_median']} ms (median)")
    return 0
