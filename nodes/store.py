"""The host's shot store: the folder layout of DESIGN.md, written atomically, with safe paths."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from protocol.ids import check_id
from viewsynth.camera import write_atomic

STORE_ALLOWED_TOP = ("frames", "textures", "truth")
STORE_ALLOWED_FILES = ("shot.json", "calibration.json", "geometry.json", "points.ply", "bullet_time.mp4", "report.json")


class StoreError(ValueError):
    """A request would read or write outside the store, or the disk refused."""


def shots_root(data_dir: Path) -> Path:
    return Path(data_dir) / "shots"


def shot_path(data_dir: Path, shot: str) -> Path:
    return shots_root(data_dir) / check_id(shot, "shot id")


def safe_relpath(relpath: str) -> str:
    """Accept only ``<file>`` of STORE_ALLOWED_FILES or ``<top>/<name>[/<name>]`` with plain names."""
    parts = relpath.split("/")
    if any(p in ("", ".", "..") or "\\" in p or "\x00" in p for p in parts):
        raise StoreError(f"unsafe store path {relpath!r}")
    if len(parts) == 1 and parts[0] in STORE_ALLOWED_FILES:
        return relpath
    if parts[0] in STORE_ALLOWED_TOP and 2 <= len(parts) <= 3:
        return relpath
    raise StoreError(f"store path {relpath!r} is not part of a shot folder")


def write_json(path: Path, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=2, sort_keys=True).encode())


def read_json(path: Path, default=None):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        return default


def check_free_space(path: Path, need_bytes: int, reserve_bytes: int) -> None:
    """Raise StoreError when writing ``need_bytes`` would leave less than ``reserve_bytes`` free."""
    path.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(path).free
    if free - need_bytes < reserve_bytes:
        raise StoreError(
            f"disk nearly full at {path}: {free // 2**20} MiB free, {reserve_bytes // 2**20} MiB reserve; "
            "free space or lower --keep"
        )


def prune_shots(data_dir: Path, keep: int, protect: set[str] = frozenset()) -> list[str]:
    """Delete all but the newest ``keep`` shot folders (name order = time order); returns removed ids.

    ``keep`` 0 removes every shot not in ``protect`` (the host calls it with ``--keep`` - 1 before
    a new shot); protected shots are neither removed nor counted.
    """
    root = shots_root(data_dir)
    if keep < 0 or not root.is_dir():
        return []
    shots = sorted(p for p in root.iterdir() if p.is_dir() and p.name not in protect)
    removed = []
    for p in shots[:max(0, len(shots) - keep)]:
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p.name)
    return removed


def remove_partial_files(data_dir: Path) -> list[Path]:
    """Remove the temporary files a killed writer left (``write_atomic``'s ``.<name>.*.tmp``)."""
    root = shots_root(data_dir)
    removed = []
    if root.is_dir():
        for p in root.rglob(".*.tmp"):
            try:
                p.unlink()
                removed.append(p)
            except OSError:
                pass
    return removed
