"""What the benchmarks share: the tool node that watches a rig, and the evidence of a stored shot."""

from __future__ import annotations

import math
import os
import subprocess
import tempfile
import time
from pathlib import Path

from nodes.runtime import NodeOptions
from pipeline.shotdir import ShotDir

#: The shared real data sets (``../shared/data`` next to the project).
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def map_floats(obj, fn):
    """The same structure (dicts; lists and tuples as lists) with every float ``x`` as ``fn(x)``;
    other values as they are."""
    if isinstance(obj, dict):
        return {k: map_floats(v, fn) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [map_floats(v, fn) for v in obj]
    if isinstance(obj, float):
        return fn(obj)
    return obj


def finite_or_none(obj):
    """The same structure with NaN / inf floats as ``None`` (valid JSON); other values as they are."""
    return map_floats(obj, lambda x: float(x) if math.isfinite(x) else None)


def tool_options(endpoint: str, data: Path, node_id: str, rig: str = "rig") -> NodeOptions:
    """The options of the in-process tool node a benchmark watches a rig with (a Zenoh client of ``endpoint``)."""
    return NodeOptions(rig=rig, connect=(endpoint,), node_id=node_id, data=str(data))


def shot_evidence(shot_dir: Path) -> tuple[dict, dict[str, dict]] | None:
    """A stored shot's ``shot.json`` and each delivered camera's frame evidence (``frames/<cam>.json``),
    or None when the shot has no ``shot.json``. Cameras without evidence are left out."""
    shot = ShotDir(shot_dir)
    info = shot.read_shot()
    if info is None:
        return None
    evidence = {}
    for cam in info.get("delivered", []):
        ev = shot.read_frame_evidence(cam)
        if ev is not None:
            evidence[cam] = ev
    return info, evidence



def _vm_hwm_kib(pid: int) -> int | None:
    """The high-water mark of a live process's resident set (``VmHWM``, KiB; Linux), or None."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return None


def run_measured(cmd: list[str], cwd: str | Path | None = None, poll_s: float = 0.05) -> dict:
    """Run ``cmd`` as a child process to its end, and what that child alone used.

    The peak memory is the child's own address space's high-water mark (``VmHWM``), read every
    ``poll_s`` while it runs: its ``ru_maxrss`` (``wait4``, ``getrusage``) would not do, as Linux
    carries the parent's resident size at the fork over the ``exec`` into it.

    Returns:
        ``{"returncode", "stdout", "stderr" (text), "wall_s", "cpu_s" (user + system, ``wait4``),
        "peak_rss_mb" (MiB; None where ``/proc`` has no ``VmHWM``)}``.
    """
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=out, stderr=err, cwd=cwd)
        peak_kib = None
        try:
            while True:
                hwm = _vm_hwm_kib(p.pid)  # before the reap: a zombie has no address space left
                if hwm is not None:
                    peak_kib = max(peak_kib or 0, hwm)
                pid, status, ru = os.wait4(p.pid, os.WNOHANG)
                if pid:
                    break
                time.sleep(poll_s)
        except BaseException:  # interrupted: the child does not outlive the bench
            p.kill()
            p.wait()
            raise
        wall_s = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait again
        out.seek(0)
        err.seek(0)
        return {"returncode": p.returncode, "stdout": out.read().decode(errors="replace"),
                "stderr": err.read().decode(errors="replace"), "wall_s": wall_s,
                "cpu_s": ru.ru_utime + ru.ru_stime, "peak_rss_mb": peak_kib / 1024 if peak_kib is not None else None}
