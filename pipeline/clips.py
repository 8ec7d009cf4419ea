"""Clips (``--capture clip``, docs/clips.md): the rules a received clip passes, the frame nearest an
instant, the time slice's schedule, and an instant's own shot folder (no Zenoh).

A clip record (``clips/<cam>.json``, written by the host through ``ShotDir.write_clip``)::

    {"cam", "shot", "capture_at_ns", "window_start_ns", "window_end_ns", "image_size_wh",
     "focal_px_guess", "host_from_local_ns", "clip_extra",
     "frames": [{"n", "frame_host_ns", "uncertainty_ns", "extra"}],   # n: clips/<cam>/<n>.jpg, host-time order
     "dropped": [{"index", "frame_host_ns", "reason"}],               # index: the camera's order
     "repairs": [text], "gaps": [{"after_n", "gap_ms", "missing_frames"}]}

Times are host-clock nanoseconds; ``at_ns`` of an instant is host time, ``at_s`` seconds from the trigger.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field

import numpy as np

from pipeline.shotdir import ShotDir, StoreError, check_instant_label, write_json
from protocol.clock import nearest_frame_ns
from protocol.constants import CLIP_SLACK_NS, NS_PER_MS, NS_PER_S

GAP_PERIODS = 1.5  # a step between frames over this many frame periods is a gap


class ClipRejected(ValueError):
    """The clip as a whole is refused; the message says why (the host records it, the rest of the shot is kept)."""


@dataclass(frozen=True)
class ClipCheck:
    """What ``check_clip`` keeps of a clip and why it left the rest."""

    order: list[int]                                      # indices into the input, kept, in host-time order
    dropped: dict[int, str] = field(default_factory=dict)  # input index -> reason
    repairs: list[str] = field(default_factory=list)      # what was put right (sorted, duplicates)
    gaps: list[dict] = field(default_factory=list)        # {"after_n", "gap_ms", "missing_frames"} in kept order


def check_clip(frame_host_ns, window_start_ns: int, window_end_ns: int, slack_ns: int = CLIP_SLACK_NS,
               period_ns: int | None = None) -> ClipCheck:
    """The repair and reject rules of a received clip.

    Args:
        frame_host_ns: (N,) the frames' host times in the order they came, ns.
        window_start_ns, window_end_ns: the clip's window (host clock).
        slack_ns: a frame this far outside the window is still kept (its period, the clock's error).
        period_ns: the stream's frame period (gaps); None = the median step of the kept frames.

    Rules: a frame outside the window (beyond the slack) is dropped; frames out of order are
    sorted by host time; a frame at the same host time as an earlier one is dropped (a resent
    frame); a step over ``GAP_PERIODS`` periods is a gap, kept and named (an instant inside it
    takes the nearest frame, its error reported). Raises ClipRejected when no frame remains.
    """
    t = np.asarray(frame_host_ns, dtype=np.int64)
    dropped: dict[int, str] = {}
    repairs: list[str] = []
    lo, hi = window_start_ns - slack_ns, window_end_ns + slack_ns
    for i, ti in enumerate(t.tolist()):
        if ti < lo or ti > hi:
            off_ms = ((lo - ti) if ti < lo else (ti - hi)) / NS_PER_MS
            dropped[i] = f"host time {off_ms:.1f} ms outside the window (+{slack_ns / NS_PER_MS:g} ms slack)"
    inside = [i for i in range(len(t)) if i not in dropped]
    order = sorted(inside, key=lambda i: (int(t[i]), i))
    if order != inside:
        moved = sum(a != b for a, b in zip(order, inside))
        repairs.append(f"{moved} frames out of order: sorted by host time")
    kept: list[int] = []
    for i in order:
        if kept and t[i] == t[kept[-1]]:
            dropped[i] = f"same host time as frame {kept[-1]} (a repeated frame)"
            continue
        kept.append(i)
    if len(kept) < len(order):
        repairs.append(f"{len(order) - len(kept)} repeated frames dropped")
    if not kept:
        raise ClipRejected(f"none of the clip's {len(t)} frames lies in its window "
                           f"({(window_end_ns - window_start_ns) / NS_PER_S:.2f} s around the trigger)")
    steps = np.diff(t[kept])
    period = int(period_ns) if period_ns else (int(np.median(steps)) if len(steps) else 0)
    gaps = []
    if period > 0:
        for k in np.nonzero(steps > GAP_PERIODS * period)[0].tolist():
            gaps.append({"after_n": k, "gap_ms": round(float(steps[k]) / NS_PER_MS, 3),
                         "missing_frames": round(steps[k] / period) - 1})
    if gaps:
        repairs.append(f"{len(gaps)} gap(s) kept: " + ", ".join(f"{g['gap_ms']:.0f} ms after frame {g['after_n']}"
                                                                 for g in gaps))
    return ClipCheck(kept, dropped, repairs, gaps)


def clip_times_ns(record: dict) -> np.ndarray:
    """(N,) int64 host times of a clip record's frames, in ``n`` order."""
    return np.array([f["frame_host_ns"] for f in record["frames"]], dtype=np.int64)


def nearest_clip_frames(records: dict[str, dict], at_ns: int) -> dict[str, dict]:
    """Per camera the clip frame nearest the host instant ``at_ns``.

    Returns:
        ``{cam: {"n", "frame_host_ns", "error_ns" (frame - instant), "uncertainty_ns"}}``.
    """
    out = {}
    for cam, rec in records.items():
        n, t = nearest_frame_ns(clip_times_ns(rec), at_ns)
        out[cam] = {"n": n, "frame_host_ns": t, "error_ns": t - at_ns,
                    "uncertainty_ns": int(rec["frames"][n]["uncertainty_ns"])}
    return out


def true_exposure_spread_ms(records: dict[str, dict], chosen: dict[str, dict]) -> float | None:
    """Simulated clips: the spread (max - min) of the chosen frames' true exposure times, ms; None elsewhere."""
    true = [records[c]["frames"][s["n"]].get("extra", {}).get("sim", {}).get("true_exposure_ns") for c, s in chosen.items()]
    if not true or any(v is None for v in true):
        return None
    return (max(true) - min(true)) / NS_PER_MS


def instant_label(at_s: float) -> str:
    """``+0.400``: the folder and video name of the instant ``at_s`` seconds from the trigger."""
    return check_instant_label(f"{at_s:+.3f}")


def slice_label(t0_s: float, t1_s: float) -> str:
    return check_instant_label(f"{t0_s:+.3f}_{t1_s:+.3f}")


def time_slice_instants_ns(t0_ns: int, t1_ns: int, n_frames: int) -> np.ndarray:
    """(n_frames,) int64: the instant of each rendered frame, moving evenly from T0 to T1."""
    if n_frames < 1:
        raise ValueError("a time slice needs at least one frame")
    if n_frames == 1:
        return np.array([t0_ns], dtype=np.int64)
    return np.round(np.linspace(t0_ns, t1_ns, n_frames)).astype(np.int64)


def time_slice_schedule(sources: np.ndarray, order: list[str], records: dict[str, dict],
                        instants_ns: np.ndarray) -> list[dict[str, int]]:
    """Which clip frame each rendered frame takes from each of its source cameras.

    Args:
        sources: (L, 2) int, the path's nearest and second-nearest camera (indices into ``order``).
        order: the path's cameras.
        records: clip records by camera.
        instants_ns: (L,) the instants of the rendered frames (``time_slice_instants_ns``).

    Returns:
        per rendered frame ``{cam: n}`` for its source cameras.
    """
    times = {c: clip_times_ns(r) for c, r in records.items()}
    out = []
    for k, pair in enumerate(np.asarray(sources)):
        out.append({order[j]: nearest_frame_ns(times[order[j]], int(instants_ns[k]))[0]
                    for j in dict.fromkeys(pair.tolist())})
    return out


def clip_frame_evidence(record: dict, n: int) -> dict:
    """``frames/<cam>.json`` for frame ``n`` of a clip (the keys the host keeps for a still, ``capture_mode`` clip)."""
    f = record["frames"][n]
    return {"cam": record["cam"], "shot": record["shot"], "image_size_wh": list(record["image_size_wh"]),
            "focal_px_guess": record.get("focal_px_guess", 0.0), "capture_at_ns": record["capture_at_ns"],
            "frame_host_ns": f["frame_host_ns"], "residual_ns": f["frame_host_ns"] - record["capture_at_ns"],
            "host_from_local_ns": record.get("host_from_local_ns", 0), "offset_uncertainty_ns": f["uncertainty_ns"],
            "capture_mode": "clip", "clip_frame": n, "extra": dict(f.get("extra", {}))}


def read_clips(shot: ShotDir) -> dict[str, dict]:
    """The shot's clip records by camera (cameras whose record does not read are left out)."""
    out = {}
    for cam in shot.clip_cams():
        rec = shot.read_clip(cam)
        if isinstance(rec, dict) and rec.get("frames"):
            out[cam] = rec
    return out


def _link_or_copy(src, dst) -> None:
    """``dst`` as a hard link of ``src`` (a time slice stages each clip frame in many folders), else a copy."""
    dst.unlink(missing_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def stage_frames(shot: ShotDir, dest: ShotDir, records: dict[str, dict], chosen: dict[str, int],
                 info: dict) -> None:
    """Lay out ``dest`` as a shot folder of the chosen clip frames (``{cam: n}``): frames, their
    evidence, the shot's calibration, ``shot.json`` = ``info``."""
    for cam, n in chosen.items():
        dest.frames_dir.mkdir(parents=True, exist_ok=True)
        _link_or_copy(shot.clip_frame(cam, n), dest.frame_jpg(cam))
        write_json(dest.frame_json(cam), clip_frame_evidence(records[cam], n))
    if shot.calibration_json.is_file():
        shutil.copyfile(shot.calibration_json, dest.calibration_json)
    dest.write_shot(info)


def stage_instant(shot: ShotDir, at_ns: int | None = None, at_s: float | None = None) -> tuple[ShotDir, dict]:
    """``at/<T>/`` of ``shot``: per camera the clip frame nearest the instant, as a shot folder.

    Give ``at_s`` (seconds from the trigger) or ``at_ns`` (host clock). Raises StoreError when the
    shot has no clips. Returns the folder and ``{"label", "at_ns", "at_s", "frames": nearest_clip_frames,
    "true_spread_ms", "max_error_ms"}`` (also in its ``shot.json`` under ``instant``).
    """
    records = read_clips(shot)
    if not records:
        raise StoreError(f"{shot.root} has no clips (clips/<cam>.json): was it taken with --capture clip?")
    trigger_ns = next(iter(records.values()))["capture_at_ns"]
    if at_ns is None:
        at_ns = trigger_ns + round((at_s or 0.0) * NS_PER_S)
    at_s = (at_ns - trigger_ns) / NS_PER_S
    label = instant_label(at_s)
    chosen = nearest_clip_frames(records, at_ns)
    instant = {"label": label, "at_ns": int(at_ns), "at_s": at_s, "frames": chosen,
               "true_spread_ms": true_exposure_spread_ms(records, chosen),
               "max_error_ms": max(abs(s["error_ns"]) for s in chosen.values()) / NS_PER_MS}
    dest = shot.at(label)
    base = shot.read_shot({}) or {}
    stage_frames(shot, dest, records, {c: s["n"] for c, s in chosen.items()},
                 {"shot": f"{shot.shot}@{label}", "parent": shot.shot, "status": "ready", "delivered": sorted(chosen),
                  "expected": sorted(chosen), "missing": [], "trigger": base.get("trigger", {}), "instant": instant})
    return dest, instant
