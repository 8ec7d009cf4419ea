"""``freezeframe bench soak``: many shots in a row on the simulated rig (issue 8's soak).

Starts a host and N simulated cameras as processes on loopback Zenoh (the camera traffic on a
simulated network profile), then takes shots one after the other. For every shot it records how
it ended (complete, missing cameras, refused with the host's reason, or not ready in time), how
long it took, and the sync figures: each camera's stated uncertainty and delay at the trigger and
the true error of its exposure (the simulator knows when each frame really was exposed). It
samples the resident memory (RSS) of every process at the shots named by ``--memory-at``.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import psutil

from bench.common import shot_evidence, tool_options
from nodes.demo import port_free, sim_camera_args
from nodes.runtime import Node
from nodes.runtime.procs import ProcessGroup, free_port, freezeframe_cmd, wait_for
from nodes.shoot import RigClient
from pipeline.options import SubjectOptions
from pipeline.shotdir import ShotDir
from protocol.constants import NS_PER_MS, NS_PER_S
from protocol.messages import Status

RIG = "soak"


@dataclass(frozen=True, kw_only=True)
class BenchSoakConfig(SubjectOptions):
    """``freezeframe bench soak``."""

    shots: int = 100
    cameras: int = 6
    profile: str = "congested"  # simulated network: none, lan, wifi, congested
    interval_s: float = 0.5  # pause between a shot's end and the next request
    sim_size: tuple[int, int] = (640, 480)  # W, H
    keep: int = 0  # host --keep (0 = keep all)
    data: str | None = None  # None = a temporary folder
    memory_at: tuple[int, ...] = (10, 100)  # shot numbers to sample RSS at
    json: bool = False
    out: str | None = None  # also write the JSON result here


def _rss_mb(procs: ProcessGroup) -> dict[str, float]:
    out = {}
    for name, p in procs.procs.items():
        try:
            out[name] = psutil.Process(p.pid).memory_info().rss / 2**20
        except psutil.Error:
            out[name] = float("nan")
    return out


def _shot_record(index: int, shot: str | None, outcome: str, reason: str, seconds: float,
                 shot_dir: Path | None) -> dict:
    rec = {"index": index, "shot": shot, "outcome": outcome, "reason": reason, "seconds": round(seconds, 3)}
    found = shot_evidence(shot_dir) if shot_dir is not None else None
    if found is None:
        return rec
    info, evidence = found
    capture_at = info["trigger"]["capture_at_ns"]
    errors_ms, residual_ms = {}, {}
    for cam, ev in evidence.items():
        true_ns = ev.get("extra", {}).get("sim", {}).get("true_exposure_ns")
        if true_ns is not None:
            errors_ms[cam] = (true_ns - capture_at) / NS_PER_MS
        residual_ms[cam] = ev["residual_ns"] / NS_PER_MS
    sync = info.get("sync", {})
    rec.update({
        "delivered": len(info.get("delivered", [])), "expected": len(info.get("expected", [])),
        "missing": info.get("missing", []),
        "true_error_ms": errors_ms,
        "residual_ms": residual_ms,
        "uncertainty_ms": {c: v["uncertainty_ms"] for c, v in sync.items()},
        "delay_ms": {c: v["delay_ms"] for c, v in sync.items()},
        "steps": {c: v["steps"] for c, v in sync.items()},
        "lost": {c: v["lost"] for c, v in sync.items()},
        "capture_transfer_s": info.get("capture_transfer_s"),
    })
    return rec


def _window_stats(records: list[dict], size: int) -> list[dict]:
    rows = []
    for start in range(0, len(records), size):
        chunk = [r for r in records[start:start + size] if "true_error_ms" in r]
        errs = [abs(v) for r in chunk for v in r["true_error_ms"].values()]
        uncs = [v for r in chunk for v in r["uncertainty_ms"].values()]
        delays = [v for r in chunk for v in r["delay_ms"].values()]
        rows.append({
            "shots": f"{start + 1}-{min(start + size, len(records))}",
            "frames": len(errs),
            "median_abs_error_ms": round(statistics.median(errs), 3) if errs else None,
            "max_abs_error_ms": round(max(errs), 3) if errs else None,
            "median_uncertainty_ms": round(statistics.median(uncs), 3) if uncs else None,
            "median_delay_ms": round(statistics.median(delays), 3) if delays else None,
            "median_shot_s": round(statistics.median(r["seconds"] for r in records[start:start + size]), 3),
        })
    return rows


def run_soak(shots: int, cameras: int, profile: str, data: Path, interval_s: float = 0.5,
             sim_size=(640, 480), keep: int = 0, memory_at=(10, 100), log=print,
             subject: SubjectOptions = SubjectOptions()) -> dict:
    """Run the soak; returns the result dict (see the module docstring)."""
    data = Path(data)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    procs = ProcessGroup(data / "logs")
    host_cmd = ["host", "--rig", RIG, "--listen", endpoint, "--data", str(data)]
    if keep:
        host_cmd += ["--keep", str(keep)]
    records: list[dict] = []
    memory: dict[int, dict[str, float]] = {}
    refusals: dict[str, str] = {}
    t_start = time.monotonic()
    with procs:
        procs.start("host", freezeframe_cmd(*host_cmd))
        # The clients give up on a router they cannot reach within 3 s: wait for its port (a loaded
        # machine takes longer than that to start the host), as the demo does.
        if not wait_for(lambda: not port_free(port) or not procs.alive("host"), 120):
            raise RuntimeError(f"the host did not listen on {endpoint} within 120 s:\n" + procs.log_tail("host"))
        for i in range(cameras):
            procs.start(f"cam{i:02d}", freezeframe_cmd(
                "camera", "--rig", RIG, "--connect", endpoint, "--source", "sim", "--sim-index", str(i),
                "--sim-cameras", str(cameras), "--sim-size", str(sim_size[0]), str(sim_size[1]),
                "--sim-profile", profile, *sim_camera_args(subject), "--data", str(data / f"cam{i:02d}")))
        time.sleep(1.0)
        with Node(tool_options(endpoint, data, "soak-bench", rig=RIG), "tool") as node:
            client = RigClient(node)

            def on_status(msg: Status, key: str) -> None:
                if msg.stage == "refused":
                    refusals[msg.shot] = msg.message
            node.subscribe(node.keys.status_all, on_status, Status)
            if not client.wait_synced(cameras, 120):
                raise RuntimeError(f"only {len(client.synced)} of {cameras} cameras synchronised:\n"
                                   + procs.log_tail("host"))
            for index in range(1, shots + 1):
                t0 = time.monotonic()
                rid = client.request()
                shoot = client.wait_shot(rid, 10)
                if shoot is None:
                    reason = refusals.get(f"refused-{rid}", "no trigger within 10 s (host silent)")
                    records.append(_shot_record(index, None, "refused", reason, time.monotonic() - t0, None))
                else:
                    wait_s = (shoot.deadline_ns - time.time_ns()) / NS_PER_S + 30
                    ready = client.wait_ready(shoot.shot, wait_s)
                    shot_dir = ShotDir.of(data, shoot.shot).root
                    if ready is None:
                        records.append(_shot_record(index, shoot.shot, "not ready", f"no ready within {wait_s:.0f} s",
                                                    time.monotonic() - t0, shot_dir))
                    elif ready.missing:
                        records.append(_shot_record(index, shoot.shot, "missing",
                                                    "missing: " + ", ".join(ready.missing),
                                                    time.monotonic() - t0, shot_dir))
                    else:
                        records.append(_shot_record(index, shoot.shot, "complete", "", time.monotonic() - t0, shot_dir))
                rec = records[-1]
                if index in memory_at:
                    memory[index] = _rss_mb(procs)
                errs = rec.get("true_error_ms", {})
                log(f"shot {index:3d}/{shots} {rec['outcome']:9s} {rec['seconds']:6.2f} s"
                    + (f"  max |error| {max(abs(v) for v in errs.values()):.2f} ms" if errs else "")
                    + (f"  {rec['reason']}" if rec["reason"] else ""))
                time.sleep(interval_s)
            counters_ok = all(procs.alive(n) for n in procs.procs)
    outcomes: dict[str, int] = {}
    for r in records:
        outcomes[r["outcome"]] = outcomes.get(r["outcome"], 0) + 1
    growth = {}
    if len(memory) >= 2:
        first, last = min(memory), max(memory)
        growth = {name: round(100 * (memory[last][name] / memory[first][name] - 1), 2)
                  for name in memory[first] if memory[first][name] > 0}
    errs = [abs(v) for r in records for v in r.get("true_error_ms", {}).values()]
    return {
        "shots": shots, "cameras": cameras, "profile": profile, "sim_size_wh": list(sim_size),
        "subject": subject.subject, "motion_speed": subject.motion_speed,
        "wall_s": round(time.monotonic() - t_start, 1),
        "outcomes": outcomes,
        "every_shot_explained": all(r["outcome"] == "complete" or r["reason"] for r in records),
        "all_processes_alive_at_end": counters_ok,
        "rss_mb": {str(k): {n: round(v, 1) for n, v in m.items()} for k, m in sorted(memory.items())},
        "rss_growth_pct": growth,
        "max_rss_growth_pct": max(growth.values()) if growth else None,
        "sync_over_time": _window_stats(records, 10),
        "abs_error_ms": {"median": round(statistics.median(errs), 3) if errs else None,
                         "p95": round(sorted(errs)[int(0.95 * (len(errs) - 1))], 3) if errs else None,
                         "max": round(max(errs), 3) if errs else None},
        "records": records,
    }


def print_table(res: dict) -> None:
    print(f"\nsoak: {res['shots']} shots x {res['cameras']} cameras on {res['profile']}, {res['wall_s']} s")
    print("outcomes: " + ", ".join(f"{k} {v}" for k, v in res["outcomes"].items())
          + f"; every shot complete or explained: {res['every_shot_explained']}")
    print(f"true exposure error |capture - instant| over all frames: median {res['abs_error_ms']['median']} ms, "
          f"p95 {res['abs_error_ms']['p95']} ms, max {res['abs_error_ms']['max']} ms")
    if res["rss_mb"]:
        at = list(res["rss_mb"])
        print(f"\n{'process':10s} " + " ".join(f"RSS@{a:>4s} MB" for a in at) + "  growth %")
        for name in res["rss_mb"][at[0]]:
            print(f"{name:10s} " + " ".join(f"{res['rss_mb'][a][name]:11.1f}" for a in at)
                  + f"  {res['rss_growth_pct'].get(name, float('nan')):+8.2f}")
    print(f"\n{'shots':8s} {'frames':>6s} {'med|err| ms':>11s} {'max|err| ms':>11s} {'med unc ms':>10s} "
          f"{'med delay ms':>12s} {'med shot s':>10s}")
    for w in res["sync_over_time"]:
        print(f"{w['shots']:8s} {w['frames']:6d} {w['median_abs_error_ms']!s:>11s} {w['max_abs_error_ms']!s:>11s} "
              f"{w['median_uncertainty_ms']!s:>10s} {w['median_delay_ms']!s:>12s} {w['median_shot_s']!s:>10s}")


def main(args: BenchSoakConfig) -> int:
    tmp = None
    if args.data:
        data = Path(args.data)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="freezeframe-soak-")
        data = Path(tmp.name)
    try:
        res = run_soak(args.shots, args.cameras, args.profile, data, args.interval_s, tuple(args.sim_size),
                       args.keep, tuple(args.memory_at), log=(lambda s: None) if args.json else print,
                       subject=args)
    finally:
        if tmp is not None:
            tmp.cleanup()
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=2))
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print_table(res)
    ok = res["every_shot_explained"] and (res["max_rss_growth_pct"] is None or res["max_rss_growth_pct"] <= 10)
    return 0 if ok else 1
