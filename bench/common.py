"""What the benchmarks share: the tool node that watches a rig, and the evidence of a stored shot."""

from __future__ import annotations

import math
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
