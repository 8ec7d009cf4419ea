"""Mapping a function over items on a few threads (OpenCV and numpy release the GIL)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, TypeVar

T = TypeVar("T")
R = TypeVar("R")


def default_threads(limit: int = 4) -> int:
    """The machine's cores, at most ``limit``."""
    return max(1, min(limit, os.cpu_count() or 1))


def thread_map(fn: Callable[[T], R], items: Iterable[T], threads: int | None = None) -> list[R]:
    """``[fn(x) for x in items]`` in order, on ``threads`` threads (default: the cores, at most 4).

    For work that spends its time in OpenCV or large numpy operations (image decoding, feature
    detection, matching); pure-Python work gains nothing. The first exception is raised.
    """
    items = list(items)
    n = default_threads() if threads is None else max(1, int(threads))
    if n == 1 or len(items) < 2:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(max_workers=min(n, len(items))) as pool:
        return list(pool.map(fn, items))
