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
from viewsynth.camera import write_atomic
from viewsynth.imageio import encode_image, read_rgb

GAP_PERIODS = 1.5  # a step between frames over this many frame periods is a gap
BLEND_BEYOND_PERIODS = 0.25  # an instant farther than this from both frames around it takes their blend
BLEND_JPEG_QUALITY = 95      # a blended frame's JPEG (a clip frame is 92: one more lossy step, kept small)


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


def blend_weights(times_ns: np.ndarray, at_ns: int,
                  beyond_periods: float = BLEND_BEYOND_PERIODS) -> tuple[tuple[int, float], tuple[int, float]] | None:
    """The two frames around an instant and their weights by time distance, when it is farther
    than ``beyond_periods`` of their step from both; None when one is that near, the instant is
    outside the clip, or the step is a gap (over ``GAP_PERIODS`` times the clip's median step).

    Args:
        times_ns: (N,) int64 host times in ``n`` order, increasing.
        at_ns: the instant, host clock.

    Returns:
        ((n0, w0), (n1, w1)) with n1 = n0 + 1, w0 + w1 = 1, w1 = (at - t0) / (t1 - t0).
    """
    t = np.asarray(times_ns, dtype=np.int64)
    n0 = int(np.searchsorted(t, at_ns, side="right")) - 1
    if n0 < 0 or n0 + 1 >= len(t):
        return None
    step = int(t[n0 + 1] - t[n0])
    if step <= 0 or step > GAP_PERIODS * float(np.median(np.diff(t))):
        return None
    if min(at_ns - int(t[n0]), int(t[n0 + 1]) - at_ns) <= beyond_periods * step:
        return None
    w1 = (at_ns - int(t[n0])) / step
    return (n0, 1.0 - w1), (n0 + 1, w1)


def instant_clip_frames(records: dict[str, dict], at_ns: int, blend: bool = True) -> dict[str, dict]:
    """``nearest_clip_frames``, and per camera whose two frames around the instant are both farther
    than a quarter of their step from it (``blend_weights``) ``"blend": [{"n", "weight"}] x 2``:
    those frames mixed by time distance stand for the instant (on the simulated walker that is
    nearer the truth than the nearest frame, docs/clips.md)."""
    out = nearest_clip_frames(records, at_ns)
    for cam, rec in records.items() if blend else ():
        pair = blend_weights(clip_times_ns(rec), at_ns)
        if pair is not None:
            out[cam]["blend"] = [{"n": n, "weight": round(w, 6)} for n, w in pair]
    return out


def _true_ns(record: dict, chosen: dict) -> int | None:
    """A chosen frame's true exposure (simulated clips), the weighted one of a blend; None elsewhere."""
    parts = chosen.get("blend") or [{"n": chosen["n"], "weight": 1.0}]
    true = [record["frames"][p["n"]].get("extra", {}).get("sim", {}).get("true_exposure_ns") for p in parts]
    if any(v is None for v in true):
        return None
    return true[0] + round(sum(p["weight"] * (v - true[0]) for p, v in zip(parts, true)))  # ints: ns since the epoch


def true_exposure_spread_ms(records: dict[str, dict], chosen: dict[str, dict]) -> float | None:
    """Simulated clips: the spread (max - min) of the chosen frames' true exposure times (a blend's
    weighted by its weights), ms; None elsewhere."""
    true = [_true_ns(records[c], s) for c, s in chosen.items()]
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


def time_slice_keys(instants_ns: np.ndarray, n_keys: int) -> tuple[np.ndarray, np.ndarray]:
    """The key instants of a time slice and which one each rendered frame takes.

    The rendered frames are cut into ``n_keys`` runs of consecutive frames, as equal as they
    divide; a run's key instant is the instant of its middle frame.

    Args:
        instants_ns: (L,) int64, each rendered frame's instant (``time_slice_instants_ns``).
        n_keys: key instants wanted (at most L are made).

    Returns:
        ((K,) int64 key instants, (L,) int index of each frame's key instant, non-decreasing).
    """
    instants_ns = np.asarray(instants_ns, dtype=np.int64)
    n = len(instants_ns)
    if n < 1 or n_keys < 1:
        raise ValueError(f"a time slice needs a frame and a key instant, got {n} frames and {n_keys} keys")
    k = min(int(n_keys), n)
    frame_key = (np.arange(n) * k) // n
    middles = [int(np.nonzero(frame_key == j)[0].mean().round()) for j in range(k)]
    return instants_ns[middles], frame_key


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


def blend_frames(shot: ShotDir, cam: str, parts: list[dict]) -> bytes:
    """JPEG (quality ``BLEND_JPEG_QUALITY``) of the camera's clip frames ``[{"n", "weight"}]`` mixed by their weights."""
    acc = sum(p["weight"] * read_rgb(shot.clip_frame(cam, p["n"]), error=StoreError).astype(np.float32) for p in parts)
    return encode_image(np.clip(acc + 0.5, 0, 255).astype(np.uint8), ".jpg", BLEND_JPEG_QUALITY)


def stage_frames(shot: ShotDir, dest: ShotDir, records: dict[str, dict], chosen: dict[str, int],
                 info: dict, blends: dict[str, list[dict]] | None = None) -> None:
    """Lay out ``dest`` as a shot folder of the chosen clip frames (``{cam: n}``; a camera of
    ``blends`` gets the blend of its ``[{"n", "weight"}]`` instead): frames, their evidence (a
    blend's host time its weighted one, ``blend`` naming its parts), the shot's calibration,
    ``shot.json`` = ``info``."""
    for cam, n in chosen.items():
        dest.frames_dir.mkdir(parents=True, exist_ok=True)
        evidence = clip_frame_evidence(records[cam], n)
        parts = (blends or {}).get(cam)
        if parts:
            write_atomic(dest.frame_jpg(cam), blend_frames(shot, cam, parts))
            t0 = records[cam]["frames"][parts[0]["n"]]["frame_host_ns"]
            t = t0 + round(sum(p["weight"] * (records[cam]["frames"][p["n"]]["frame_host_ns"] - t0) for p in parts))
            evidence.update(frame_host_ns=t, residual_ns=t - records[cam]["capture_at_ns"], blend=parts)
        else:
            _link_or_copy(shot.clip_frame(cam, n), dest.frame_jpg(cam))
        write_json(dest.frame_json(cam), evidence)
    if shot.calibration_json.is_file():
        shutil.copyfile(shot.calibration_json, dest.calibration_json)
    dest.write_shot(info)


def stage_instant(shot: ShotDir, at_ns: int | None = None, at_s: float | None = None,
                  dest: ShotDir | None = None, blend: bool = True) -> tuple[ShotDir, dict]:
    """``at/<T>/`` of ``shot`` (or ``dest``): per camera the clip frame nearest the instant, or
    the blend of the two around it (``instant_clip_frames``; ``blend`` False: always the nearest),
    as a shot folder.

    Give ``at_s`` (seconds from the trigger) or ``at_ns`` (host clock). Raises StoreError when the
    shot has no clips. Returns the folder and ``{"label", "at_ns", "at_s", "frames":
    instant_clip_frames, "blended" (cameras), "true_spread_ms", "nearest_true_spread_ms",
    "max_error_ms"}`` (also in its ``shot.json`` under ``instant``); a blend's true exposure
    is its weighted one, ``max_error_ms`` is of the nearest frames.
    """
    records = read_clips(shot)
    if not records:
        raise StoreError(f"{shot.root} has no clips (clips/<cam>.json): was it taken with --capture clip?")
    trigger_ns = next(iter(records.values()))["capture_at_ns"]
    if at_ns is None:
        at_ns = trigger_ns + round((at_s or 0.0) * NS_PER_S)
    at_s = (at_ns - trigger_ns) / NS_PER_S
    label = instant_label(at_s)
    chosen = instant_clip_frames(records, at_ns, blend)
    nearest = {c: {k: v for k, v in s.items() if k != "blend"} for c, s in chosen.items()}
    instant = {"label": label, "at_ns": int(at_ns), "at_s": at_s, "frames": chosen,
               "blended": sorted(c for c, s in chosen.items() if "blend" in s),
               "true_spread_ms": true_exposure_spread_ms(records, chosen),
               "nearest_true_spread_ms": true_exposure_spread_ms(records, nearest),
               "max_error_ms": max(abs(s["error_ns"]) for s in chosen.values()) / NS_PER_MS}
    dest = dest or shot.at(label)
    # Depth files of an earlier staging are of its masks (pipeline.depth reuses what it finds):
    # the frames may differ now (blend rules, new clips), so they go; the stage carves again.
    for cam in chosen:
        for path in (dest.depth(cam), dest.depth_conf(cam), dest.depth_json(cam)):
            path.unlink(missing_ok=True)
    base = shot.read_shot({}) or {}
    stage_frames(shot, dest, records, {c: s["n"] for c, s in chosen.items()},
                 {"shot": f"{shot.shot}@{label}", "parent": shot.shot, "status": "ready", "delivered": sorted(chosen),
                  "expected": sorted(chosen), "missing": [], "trigger": base.get("trigger", {}), "instant": instant},
                 blends={c: s["blend"] for c, s in chosen.items() if "blend" in s})
    return dest, instant
