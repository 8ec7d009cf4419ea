"""``freezeframe bench pipeline``: trigger to encoded video on the simulated rig, stage by stage.

Runs the demo's rig (separate processes) for two shots: a cold one (structure from motion) and a
warm one that reuses the calibration because the rig did not move. The simulator's truth
(``truth/``, for ``bench quality``) is not written: it is evaluation material, not pipeline work. Stages use the DESIGN.md
``stages_s`` names (the paper's Figure 8 table). Repeats ``--runs`` times and reports medians.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
from dataclasses import dataclass

from nodes.demo import DemoConfig, run_rig
from pipeline.options import SubjectOptions
from pipeline.report import STAGES


@dataclass(frozen=True, kw_only=True)
class BenchPipelineConfig(SubjectOptions):
    """``freezeframe bench pipeline``."""

    cameras: int = 8
    profile: str = "lan"
    runs: int = 3  # repeat the whole measurement and report medians
    proxies: str = "depth"  # the renderer's (pipeline.options.PROXIES)
    json: bool = False


def _median_report(reports: list[dict]) -> dict:
    return {
        "total_s": round(statistics.median(r["total_s"] for r in reports), 3),
        "totals_s": [round(r["total_s"], 3) for r in reports],  # every run, for the spread
        "stages_s": {k: round(statistics.median(r["stages_s"].get(k, 0.0) for r in reports), 3) for k in STAGES},
        "geometry_source": [r.get("geometry_source") for r in reports],
        "frame_count": [r.get("frame_count") for r in reports],
        "runs": len(reports),
    }


def main(args: BenchPipelineConfig) -> int:
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    cold, warm = [], []
    for run in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="ff-bench-pipeline-") as tmp:
            rig = DemoConfig(cameras=args.cameras, shots=2, profile=args.profile, rerun=("off",), data=tmp,
                             rig="bench", seed=0, texture_workers=2, start_timeout_s=180.0, shot_timeout_s=300.0,
                             subject=args.subject, motion_speed=args.motion_speed, proxies=args.proxies,
                             sim_exposure_spread=0.0)  # a bench measures time, not the exposure lock
            reports, _ = run_rig(rig, log=log, sim_truth=False)  # truth/: evaluation material, not pipeline work
            cold.append(reports[0])
            warm.append(reports[1])
    out = {"cameras": args.cameras, "profile": args.profile, "proxies": args.proxies, "subject": args.subject, "motion_speed": args.motion_speed, "cold": _median_report(cold), "warm": _median_report(warm)}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"\nbench pipeline: {args.cameras} cameras, subject {args.subject}, profile {args.profile}, "
              f"median of {args.runs} run(s)")
        print(f"{'stage':18s} {'cold s':>8s} {'warm s':>8s}")
        for k in STAGES:
            print(f"{k:18s} {out['cold']['stages_s'][k]:8.3f} {out['warm']['stages_s'][k]:8.3f}")
        print(f"{'total (wall)':18s} {out['cold']['total_s']:8.3f} {out['warm']['total_s']:8.3f}")
    return 0
