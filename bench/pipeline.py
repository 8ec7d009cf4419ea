"""``freezeframe bench pipeline``: trigger to encoded video on the simulated rig, stage by stage.

Runs the demo's rig (separate processes) for two shots: a cold one (structure from motion) and a
warm one that reuses the calibration because the rig did not move. The simulator's truth
(``truth/``, for ``bench quality``) is not written: it is evaluation material, not pipeline work. Stages use the DESIGN.md
``stages_s`` names (the paper's Figure 8 table). Repeats ``--runs`` times and reports medians.

Each run starts one rig per ``--proxies`` value (default depth, then cylinder; the order turns
round from run to run so that neither always meets the same load), so the proxies are compared
within the run. The floor: after each rig stops, the warm shot's own frames (decoded from its
video) are encoded alone with the renderer's encoder and settings (``floor_encode_s``), and the
warm shot's wall time is reported against it (``warm_over_floor``). The first ``--proxies``
value's shots are ``cold`` / ``warm`` (the keys of a single-proxies run); every value's are under
``by_proxies``.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from nodes.demo import DemoConfig, run_rig
from pipeline.options import PROXY_ALIASES, PathOptions, SubjectOptions
from pipeline.report import STAGES


@dataclass(frozen=True, kw_only=True)
class BenchPipelineConfig(SubjectOptions):
    """``freezeframe bench pipeline``."""

    cameras: int = 8
    profile: str = "lan"
    runs: int = 3  # repeat the whole measurement and report medians
    proxies: tuple[str, ...] = ("depth", "cylinder")  # the renderer's (pipeline.options.PROXIES), one rig each per run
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


def encode_floor_s(video: str | Path, crf: int = PathOptions.crf) -> tuple[float, float, int]:
    """Seconds to encode a video's own frames again, alone, as the renderer encodes them
    (``viewsynth.video.H264Writer`` on its own thread, x264 superfast, ``crf``, the video's rate).
    The frames are decoded first, untimed.

    Returns:
        (wall seconds from opening the writer to the closed file, CPU seconds of this process
        meanwhile: less sensitive to the machine's load, frames encoded).
    """
    from viewsynth.video import H264Writer, probe, read_frames

    fps = probe(video)["fps"] or PathOptions.fps
    frames = read_frames(video)
    with tempfile.TemporaryDirectory(prefix="ff-bench-floor-") as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        with H264Writer(Path(tmp) / "floor.mp4", fps=fps, crf=crf, background=True) as w:
            for f in frames:
                w.write(f)
        return time.perf_counter() - t0, time.process_time() - c0, len(frames)


def _ratio(a: float, b: float) -> float | None:
    return round(a / b, 3) if b > 0 else None


def _summary(cold: list[dict], warm: list[dict], floors: list[float], floors_cpu: list[float]) -> dict:
    """One proxies value's medians: its cold and warm shots, the floor and the warm shot over it."""
    c, w = _median_report(cold), _median_report(warm)
    floor = round(statistics.median(floors), 3)
    return {"cold": c, "warm": w, "floor_encode_s": floor, "floor_encode_s_runs": [round(f, 3) for f in floors],
            "floor_encode_cpu_s": round(statistics.median(floors_cpu), 3),
            "warm_over_floor": _ratio(w["total_s"], floor),
            "warm_over_floor_runs": [_ratio(r["total_s"], f) for r, f in zip(warm, floors)]}


def rig_order(proxies: list[str], run: int) -> list[str]:
    """The order of the rigs of run ``run`` (0-based): the proxies turned round by one each run, so
    that each value goes first as often as the others (the machine's load drifts)."""
    turn = run % len(proxies)
    return proxies[turn:] + proxies[:turn]


def main(args: BenchPipelineConfig) -> int:
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    proxies = list(dict.fromkeys(PROXY_ALIASES.get(p, p) for p in args.proxies))  # each once, in the order given
    load_before = os.getloadavg()[0]
    shots = {p: {"cold": [], "warm": [], "floor": [], "floor_cpu": []} for p in proxies}
    for run in range(args.runs):
        for p in rig_order(proxies, run):
            log(f"bench pipeline: run {run + 1}/{args.runs}, proxies {p}")
            with tempfile.TemporaryDirectory(prefix="ff-bench-pipeline-") as tmp:
                rig = DemoConfig(cameras=args.cameras, shots=2, profile=args.profile, rerun=("off",), data=tmp,
                                 rig="bench", seed=0, texture_workers=2, start_timeout_s=180.0, shot_timeout_s=300.0,
                                 subject=args.subject, motion_speed=args.motion_speed, proxies=p,
                                 sim_exposure_spread=0.0)  # a bench measures time, not the exposure lock
                reports, _ = run_rig(rig, log=log, sim_truth=False)  # truth/: evaluation material, not pipeline work
                floor_s, floor_cpu_s, n = encode_floor_s(reports[1]["video"])  # the rig has stopped: the encoder alone
                log(f"  floor: the warm shot's {n} frames encoded alone in {floor_s:.3f} s ({floor_cpu_s:.3f} CPU s)")
            shots[p]["cold"].append(reports[0])
            shots[p]["warm"].append(reports[1])
            shots[p]["floor"].append(floor_s)
            shots[p]["floor_cpu"].append(floor_cpu_s)
    by = {p: _summary(s["cold"], s["warm"], s["floor"], s["floor_cpu"]) for p, s in shots.items()}
    first = by[proxies[0]]
    out = {"cameras": args.cameras, "profile": args.profile, "proxies": proxies[0], "subject": args.subject,
           "motion_speed": args.motion_speed, "cold": first["cold"], "warm": first["warm"],
           "floor_encode_s": first["floor_encode_s"], "floor_encode_cpu_s": first["floor_encode_cpu_s"],
           "warm_over_floor": first["warm_over_floor"],
           "by_proxies": by,
           # the check: the depth warm shot within 1.5x of the cylinder's, same run
           "warm_depth_over_cylinder": (_ratio(by["depth"]["warm"]["total_s"], by["cylinder"]["warm"]["total_s"])
                                        if {"depth", "cylinder"} <= set(by) else None),
           "load_avg_1m_before": round(load_before, 2), "load_avg_1m_after": round(os.getloadavg()[0], 2),
           "cpu_count": os.cpu_count()}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"\nbench pipeline: {args.cameras} cameras, subject {args.subject}, profile {args.profile}, "
              f"median of {args.runs} run(s); load average {out['load_avg_1m_before']} -> {out['load_avg_1m_after']}")
        print(f"{'stage':18s}" + "".join(f" {p + ' cold':>14s} {p + ' warm':>14s}" for p in proxies))
        for k in STAGES:
            print(f"{k:18s}" + "".join(f" {by[p]['cold']['stages_s'][k]:14.3f} {by[p]['warm']['stages_s'][k]:14.3f}"
                                       for p in proxies))
        print(f"{'total (wall)':18s}" + "".join(f" {by[p]['cold']['total_s']:14.3f} {by[p]['warm']['total_s']:14.3f}"
                                                 for p in proxies))
        for p in proxies:
            print(f"{p}: floor (the warm shot's frames encoded alone) {by[p]['floor_encode_s']:.3f} s "
                  f"({by[p]['floor_encode_cpu_s']:.3f} CPU s); "
                  f"warm / floor {by[p]['warm_over_floor']}")
        if out["warm_depth_over_cylinder"] is not None:
            print(f"warm depth / warm cylinder: {out['warm_depth_over_cylinder']}")
    return 0
