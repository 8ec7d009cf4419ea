"""Simulated clocks with offset, drift and steps (the real one is ``protocol.clock.SystemClock``).

Convention:
    A simulated camera clock reads ``local = true + offset_ns + drift_ppm * 1e-6 * (true - epoch_ns)``
    where ``true`` is this machine's ``time.time_ns()`` (the host's clock in the simulated rig).
    ``to_true_ns`` inverts it, so the simulator knows when a local instant really happened.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np


@dataclass
class SkewedClock:
    """A clock with its own offset (ns), drift (ppm) and optional steps, over the system clock."""

    offset_ns: int = 0
    drift_ppm: float = 0.0
    epoch_ns: int = field(default_factory=time.time_ns)

    def from_true_ns(self, true_ns: int) -> int:
        return int(true_ns + self.offset_ns + self.drift_ppm * 1e-6 * (true_ns - self.epoch_ns))

    def to_true_ns(self, local_ns: int) -> int:
        return int(self.epoch_ns + (local_ns - self.offset_ns - self.epoch_ns) / (1 + self.drift_ppm * 1e-6))

    def now_ns(self) -> int:
        return self.from_true_ns(time.time_ns())

    def step(self, delta_ns: int) -> None:
        """A wall-clock jump (NTP step, user changing the time)."""
        self.offset_ns += int(delta_ns)


def random_camera_clock(rng: np.random.Generator, max_offset_s: float = 5.0, max_drift_ppm: float = 50.0) -> SkewedClock:
    """A camera clock with an offset uniform in +/- max_offset_s and drift in +/- max_drift_ppm."""
    return SkewedClock(
        offset_ns=int(rng.uniform(-max_offset_s, max_offset_s) * 1e9),
        drift_ppm=float(rng.uniform(-max_drift_ppm, max_drift_ppm)),
    )
