"""``freezeframe bench sync --capture clip``: how close in time the frames chosen for an instant are.

Starts a host and N simulated cameras (each streaming at its own seeded rate near ``--fps``,
with a random phase, or phase-aligned to the trigger with ``--phase-align``), takes ``--trials``
clip shots (``filtered`` clock method) and, in each, picks per camera the clip frame nearest
each of 10 instants spread over the window (``pipeline.clips.nearest_clip_frames``; ``render
--at`` takes these too, except where both frames around the instant are over a quarter period
from it: it blends them, ``instant_clip_frames``). Reported per instant: the spread (max - min) across cameras of the
chosen frames' true exposure times (the simulator's truth), ms; its mean and max over the
instants and shots; and the chosen frames' distance from the instant.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import tool_options
from nodes.demo import sim_camera_args
from nodes.runtime import Node
from nodes.runtime.procs import ProcessGroup, free_port, freezeframe_cmd, port_listening, wait_for
from nodes.shoot import RigClient, capture_settings
from pipeline.clips import nearest_clip_frames, read_clips, true_exposure_spread_ms
from pipeline.shotdir import ShotDir
from protocol.constants import NS_PER_MS, NS_PER_S

INSTANTS = 10


def instants_s(before_s: float, after_s: float, n: int = INSTANTS) -> list[float]:
    """``n`` instants (seconds from the trigger) evenly inside the window, half a frame from its ends."""
    return np.linspace(-before_s + 0.02, after_s - 0.02, n).round(4).tolist()


def spread_at_instants(shot: ShotDir, at_s: list[float]) -> list[dict]:
    """Per instant: ``{"at_s", "true_spread_ms", "host_spread_ms", "max_error_ms"}`` of the frames nearest it."""
    records = read_clips(shot)
    trigger_ns = next(iter(records.values()))["capture_at_ns"]
    out = []
    for t in at_s:
        chosen = nearest_clip_frames(records, trigger_ns + int(t * NS_PER_S))
        host = [c["frame_host_ns"] for c in chosen.values()]
        out.append({"at_s": t, "true_spread_ms": round(true_exposure_spread_ms(records, chosen), 3),
                    "host_spread_ms": round((max(host) - min(host)) / NS_PER_MS, 3),
                    "max_error_ms": round(max(abs(c["error_ns"]) for c in chosen.values()) / NS_PER_MS, 3)})
    return out


def run_clip(args, log) -> dict:
    """``args``: ``bench.sync.BenchSyncConfig`` with ``capture == "clip"``."""
    port = args.port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    per_shot, sizes, upload_ms, window_end_ms = [], [], [], []
    with tempfile.TemporaryDirectory(prefix="ff-bench-clipsync-") as tmp:
        data = Path(tmp) / "data"
        with ProcessGroup(Path(tmp) / "logs") as procs:
            procs.start("host", freezeframe_cmd("host", "--listen", endpoint, "--data", str(data)))
            # The clients give up on a router they cannot reach in 3 s: a loaded machine starts the host slower.
            if not wait_for(lambda: port_listening(endpoint), 120):
                raise RuntimeError("the host did not listen within 120 s:\n" + procs.log_tail("host"))
            for i in range(args.cameras):
                cmd = freezeframe_cmd("camera", "--connect", endpoint, "--source", "sim", "--sim-index", str(i),
                                      "--sim-cameras", str(args.cameras), "--sim-profile", args.profile,
                                      "--sim-seed", "0", "--capture", "clip", "--fps", str(args.fps),
                                      "--resync-s", "3", *sim_camera_args(args))
                procs.start(f"cam{i:02d}", cmd + (["--phase-align"] if args.phase_align else []))
            with Node(tool_options(endpoint, data, "bench-clipsync"), "tool") as node:
                rig = RigClient(node)
                if not rig.wait_synced(args.cameras, 90):
                    raise RuntimeError(f"only {len(rig.synced)} of {args.cameras} cameras synchronised in 90 s")
                time.sleep(2.0)
                settings = {**capture_settings("clip", args.clip_before_s, args.clip_after_s),
                            "frame_timeout_s": 600.0}
                for trial in range(args.trials):
                    shoot = rig.wait_shot(rig.request(settings), 10)
                    if shoot is None:
                        raise RuntimeError("the host did not schedule a shot:\n" + procs.log_tail("host"))
                    ready = rig.wait_ready(shoot.shot, 900)
                    if ready is None or ready.missing:
                        raise RuntimeError(f"shot {shoot.shot}: clips missing: {ready and ready.missing}")
                    shot = ShotDir(Path(ready.shot_dir))
                    rows = spread_at_instants(shot, instants_s(args.clip_before_s, args.clip_after_s))
                    per_shot.append(rows)
                    info = shot.read_shot({})
                    for cam, rec in read_clips(shot).items():
                        sizes.append(rec["clip_extra"]["bytes"])
                        stored = info["timing"][cam]["received_host_ns"]
                        window_end_ms.append((stored - rec["window_end_ns"]) / NS_PER_MS)
                        if rec["clip_extra"].get("cut_host_ns"):  # upload began -> whole clip stored
                            upload_ms.append((stored - rec["clip_extra"]["cut_host_ns"]) / NS_PER_MS)
                    log(f"trial {trial + 1}/{args.trials}: spread of the chosen frames' true exposures "
                        + ", ".join(f"{r['at_s']:+.2f} s {r['true_spread_ms']:.2f} ms" for r in rows))
    spreads = [r["true_spread_ms"] for rows in per_shot for r in rows]
    return {"profile": args.profile, "cameras": args.cameras, "capture": "clip", "fps": args.fps,
            "phase_align": bool(args.phase_align), "trials": args.trials, "instants_per_shot": INSTANTS,
            "clip_s": [args.clip_before_s, args.clip_after_s],
            "true_spread_ms": {"mean": round(statistics.fmean(spreads), 3), "max": round(max(spreads), 3)},
            "per_instant": per_shot,
            "clip_mb_per_camera_mean": round(statistics.fmean(sizes) / 1e6, 2),
            "window_end_to_stored_ms_median": round(statistics.median(window_end_ms), 1),
            "upload_to_stored_ms": {"median": round(statistics.median(upload_ms), 1), "max": round(max(upload_ms), 1)}
            if upload_ms else None}


def main_clip(args, log) -> int:
    """Print ``run_clip``'s figures (``--json``: the whole result)."""
    import json

    out = run_clip(args, log)
    if args.json:
        print(json.dumps(out))
        return 0
    s = out["true_spread_ms"]
    print(f"\nbench sync --capture clip: {out['cameras']} cameras at ~{out['fps']:g} fps, profile {out['profile']}, "
          f"phase alignment {'on' if out['phase_align'] else 'off'}, {out['trials']} shot(s) x {INSTANTS} instants")
    print(f"spread across cameras of the frames chosen for an instant (true exposures): mean {s['mean']:.3f} ms, "
          f"max {s['max']:.3f} ms")
    print(f"clip per camera {out['clip_mb_per_camera_mean']} MB; window end to stored (median, the simulated "
          f"cameras render after the window) {out['window_end_to_stored_ms_median']} ms; upload to stored "
          f"{out['upload_to_stored_ms']}")
    return 0
