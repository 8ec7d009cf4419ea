"""Four-timestamp clock math (NTP style; paper section 3.1) and the trigger planner.

Convention:
    ``t0`` and ``t3`` are on the client's (camera's) clock: when the request left and the
    reply arrived. ``t1`` and ``t2`` are on the host's clock: when the request arrived and
    the reply left. Then

        host_from_local_ns = ((t1 - t0) + (t2 - t3)) / 2     so that  host = local + host_from_local_ns
        delay_ns           = ((t3 - t0) - (t2 - t1)) / 2     (one-way delay, assuming symmetry)

    The true offset lies within ``+/- delay_ns`` of the estimate (the asymmetry bound).
    ``host_from_local_drift_ppm`` is d(host_from_local_ns)/d(local time) in parts per million.

The math is pure; time comes in as integers (ns). ``SystemClock`` and ``sleep_until`` are the
injectable clock every node uses (the simulator's clocks in ``sim/clock.py`` have the same shape).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from protocol.constants import (
    CLOCK_BEST_FRACTION,
    CLOCK_MIN_DRIFT_SPAN_NS,
    CLOCK_STEP_THRESHOLD_NS,
    CLOCK_WINDOW_SAMPLES,
    TRIGGER_ALLOWANCE_NS,
    TRIGGER_RETRANSMIT_NS,
    TRIGGER_UNCERTAINTY_SIGMAS,
)


class SystemClock:
    """The machine's wall clock, nanoseconds since the epoch (the injectable clock's real form)."""

    def now_ns(self) -> int:
        return time.time_ns()

    def to_true_ns(self, local_ns: int) -> int:
        return int(local_ns)

    def from_true_ns(self, true_ns: int) -> int:
        return int(true_ns)


def sleep_until(clock, target_ns: int, spin_ns: int = 2_000_000) -> int:
    """Sleep until ``clock.now_ns() >= target_ns``; the last ``spin_ns`` are spun for precision.

    Returns how late the wake-up was (ns, >= 0), measured on ``clock``.
    """
    while True:
        remaining = target_ns - clock.now_ns()
        if remaining <= 0:
            break
        if remaining > spin_ns:
            time.sleep((remaining - spin_ns) / 1e9)
        else:
            time.sleep(0)
    return max(0, clock.now_ns() - target_ns)


def offset_and_delay(t0_ns: int, t1_ns: int, t2_ns: int, t3_ns: int) -> tuple[float, float]:
    """One exchange's ``(host_from_local_ns, delay_ns)`` (see the module docstring)."""
    host_from_local_ns = ((t1_ns - t0_ns) + (t2_ns - t3_ns)) / 2
    delay_ns = ((t3_ns - t0_ns) - (t2_ns - t1_ns)) / 2
    return host_from_local_ns, delay_ns


@dataclass(frozen=True)
class ClockSample:
    """One exchange: its client-side midpoint, offset and round trip."""

    local_ns: int           # client clock, midpoint of t0 and t3
    host_from_local_ns: float
    rtt_ns: float           # (t3 - t0) - (t2 - t1), the network round trip

    @classmethod
    def from_exchange(cls, t0_ns: int, t1_ns: int, t2_ns: int, t3_ns: int) -> "ClockSample":
        offset, delay = offset_and_delay(t0_ns, t1_ns, t2_ns, t3_ns)
        return cls((t0_ns + t3_ns) // 2, offset, 2 * delay)


@dataclass(frozen=True)
class ClockEstimate:
    """The estimator's answer at one local instant."""

    host_from_local_ns: float       # host = local + this
    uncertainty_ns: float           # 1-sigma of the offset estimate (fit scatter, standard error)
    asymmetry_bound_ns: float       # half the smallest round trip: no symmetric estimate can beat it
    host_from_local_drift_ppm: float
    drift_uncertainty_ppm: float    # 1-sigma of the drift (0 when no drift was fitted)
    delay_ns: float                 # one-way delay estimate (median of the best exchanges)
    max_delay_ns: float             # a high quantile of one-way delays (for the trigger)
    samples: int                    # samples in the window
    used: int                       # samples the fit used

    def to_host_ns(self, local_ns: int) -> int:
        return int(round(local_ns + self.host_from_local_ns))


class ClockEstimator:
    """Keeps a window of exchanges, prefers the smallest round trips, fits offset and drift.

    The fit is a least-squares line ``offset(local) = a + b (local - ref)`` over the
    ``best_fraction`` of the window with the smallest round trips (at least 3, taken evenly from
    up to 8 consecutive time segments so the slope is pinned at both ends), when the samples
    span enough time for a slope to mean something (``min_drift_span_ns``); otherwise a
    round-trip-weighted mean with no drift. A jump of the offset larger than ``step_threshold_ns``
    against the current fit is a clock step: the window restarts from that sample.
    """

    def __init__(self, window: int = CLOCK_WINDOW_SAMPLES, best_fraction: float = CLOCK_BEST_FRACTION,
                 min_drift_span_ns: int = CLOCK_MIN_DRIFT_SPAN_NS, step_threshold_ns: int = CLOCK_STEP_THRESHOLD_NS):
        if window < 3:
            raise ValueError("window must hold at least 3 samples")
        if not 0 < best_fraction <= 1:
            raise ValueError("best_fraction must be in (0, 1]")
        self.samples: deque[ClockSample] = deque(maxlen=window)
        self.best_fraction = best_fraction
        self.min_drift_span_ns = min_drift_span_ns
        self.step_threshold_ns = step_threshold_ns
        self.steps = 0

    def add_exchange(self, t0_ns: int, t1_ns: int, t2_ns: int, t3_ns: int) -> bool:
        """Add one exchange. Returns True when it revealed a clock step (window restarted)."""
        s = ClockSample.from_exchange(t0_ns, t1_ns, t2_ns, t3_ns)
        if s.rtt_ns < 0:
            return False  # timestamps out of order: impossible for a real exchange
        stepped = False
        if len(self.samples) >= 3:
            est = self.estimate(s.local_ns)
            # A step must exceed both the threshold and what this sample's own delay can explain.
            if abs(s.host_from_local_ns - est.host_from_local_ns) > self.step_threshold_ns + s.rtt_ns / 2:
                self.samples.clear()
                self.steps += 1
                stepped = True
        self.samples.append(s)
        return stepped

    def shift_local_clock(self, step_ns: int) -> None:
        """The local clock jumped by ``step_ns`` (seen without the network): move every sample with it.

        A sample's local instant moves by the step and its offset by minus the step, so the fit
        keeps describing the host's clock through the new local one (``host = local + offset``).
        Counts as a clock step.
        """
        self.samples = deque((ClockSample(s.local_ns + step_ns, s.host_from_local_ns - step_ns, s.rtt_ns)
                              for s in self.samples), maxlen=self.samples.maxlen)
        self.steps += 1

    def ready(self) -> bool:
        return len(self.samples) > 0

    def local_from_host_ns(self, host_ns: int) -> tuple[int, ClockEstimate]:
        """The local instant that is ``host_ns`` on the host's clock, and the estimate there.

        ``local = host - host_from_local_ns(local)``: the offset is taken once at the newest sample,
        then again at the instant found, so the drift up to that instant is included.
        """
        local_ns = int(host_ns - self.estimate().host_from_local_ns)
        est = self.estimate(local_ns)
        return int(host_ns - round(est.host_from_local_ns)), est

    def _best_indices(self, local: np.ndarray, rtt: np.ndarray) -> np.ndarray:
        """The smallest round trips, chosen per time segment so the fit spans the whole window."""
        n = len(rtt)
        k = max(3, int(np.ceil(self.best_fraction * n)))
        if n < 12:
            return np.argsort(rtt, kind="stable")[: min(k, n)]
        order = np.argsort(local, kind="stable")
        segments = np.array_split(order, min(8, n // 6))
        per = max(1, int(np.ceil(k / len(segments))))
        return np.concatenate([seg[np.argsort(rtt[seg], kind="stable")[:per]] for seg in segments])

    def estimate(self, at_local_ns: int | None = None) -> ClockEstimate:
        """Offset, drift and uncertainty at ``at_local_ns`` (default: the newest sample)."""
        if not self.samples:
            raise ValueError("no clock samples yet")
        samples = list(self.samples)
        rtt = np.array([s.rtt_ns for s in samples], dtype=np.float64)
        local = np.array([s.local_ns for s in samples], dtype=np.int64)
        offset = np.array([s.host_from_local_ns for s in samples], dtype=np.float64)
        if at_local_ns is None:
            at_local_ns = int(local.max())
        best = self._best_indices(local, rtt)
        x = (local[best] - local[best].min()).astype(np.float64)
        y = offset[best]
        delays = rtt / 2
        asym = float(rtt.min() / 2)
        span = float(x.max() - x.min()) if len(x) else 0.0
        if len(best) >= 4 and span >= self.min_drift_span_ns:
            A = np.stack([np.ones_like(x), x], axis=1)
            coef, *_ = np.linalg.lstsq(A, y, rcond=None)
            resid = y - A @ coef
            dof = max(1, len(y) - 2)
            sigma2 = float(resid @ resid) / dof
            xq = float(at_local_ns - local[best].min())
            cov = sigma2 * np.linalg.inv(A.T @ A)
            se = float(np.sqrt(max(0.0, cov[0, 0] + 2 * xq * cov[0, 1] + xq * xq * cov[1, 1])))
            value = float(coef[0] + coef[1] * xq)
            drift_ppm = float(coef[1] * 1e6)
            drift_sigma_ppm = float(np.sqrt(max(0.0, cov[1, 1])) * 1e6)
        else:
            w = 1.0 / np.maximum(rtt[best], 1.0)
            value = float(np.sum(w * y) / np.sum(w))
            spread = float(np.std(y)) if len(y) > 1 else asym
            se = spread / np.sqrt(len(y)) if len(y) > 1 else asym
            drift_ppm = 0.0
            drift_sigma_ppm = 0.0
        return ClockEstimate(
            host_from_local_ns=value,
            uncertainty_ns=max(se, 1.0),
            asymmetry_bound_ns=asym,
            host_from_local_drift_ppm=drift_ppm,
            drift_uncertainty_ppm=drift_sigma_ppm,
            delay_ns=float(np.median(delays[best])),
            max_delay_ns=float(np.quantile(delays, 0.9)),
            samples=len(samples),
            used=int(len(best)),
        )


def single_exchange_estimate(t0_ns: int, t1_ns: int, t2_ns: int, t3_ns: int) -> ClockEstimate:
    """The paper's baseline: the offset of one exchange, taken as it is."""
    offset, delay = offset_and_delay(t0_ns, t1_ns, t2_ns, t3_ns)
    return ClockEstimate(offset, max(abs(delay), 1.0), abs(delay), 0.0, 0.0, delay, delay, 1, 1)


def plan_capture_at_ns(now_host_ns: int, delays_ns: list[float], uncertainties_ns: list[float],
                       allowance_ns: int = TRIGGER_ALLOWANCE_NS,
                       sigmas: float = TRIGGER_UNCERTAINTY_SIGMAS, retransmit_ns: int = 0) -> int:
    """When to capture: far enough ahead for the trigger to reach every live camera.

    ``capture_at = now + max_i(delay_i + sigmas * uncertainty_i) + retransmit + allowance`` (host
    clock, ns). ``retransmit_ns``: one retransmission of the trigger on a lossy link (a TCP loss
    is resent after the retransmission timeout; a repeated trigger would queue behind the lost
    one on the same connection, so only the lead can cover it); 0 on a clean link. With no camera
    estimates yet the allowance (and the retransmission) alone are used.
    """
    if len(delays_ns) != len(uncertainties_ns):
        raise ValueError("delays_ns and uncertainties_ns differ in length")
    if retransmit_ns < 0:
        raise ValueError("retransmit_ns must be >= 0")
    worst = max((d + sigmas * u for d, u in zip(delays_ns, uncertainties_ns)), default=0.0)
    return int(now_host_ns + max(0.0, worst) + retransmit_ns + allowance_ns)


def trigger_retransmit_ns(lost_per_camera: list[int], retransmit_ns: int = TRIGGER_RETRANSMIT_NS) -> int:
    """The lead a trigger needs for one retransmission: ``retransmit_ns`` when any camera's link lost a message.

    ``lost_per_camera``: each camera's lost clock exchanges (``ClockReport.lost``), the only sign
    of a lossy link the host has; a link that lost none so far gets no extra lead.
    """
    return int(retransmit_ns) if any(n > 0 for n in lost_per_camera) else 0


def nearest_frame_ns(frame_times_ns: np.ndarray, target_ns: int) -> tuple[int, int]:
    """Index and time of the frame nearest ``target_ns`` in a (N,) array of frame times."""
    frame_times_ns = np.asarray(frame_times_ns, dtype=np.int64)
    if frame_times_ns.size == 0:
        raise ValueError("no frames to choose from")
    i = int(np.argmin(np.abs(frame_times_ns - target_ns)))
    return i, int(frame_times_ns[i])


def phase_shift_ns(frame_period_ns: int, some_frame_ns: int, target_ns: int) -> int:
    """The smallest shift of a periodic frame train that puts a frame exactly at ``target_ns``.

    Returns a value in ``[-period/2, period/2)``: add it to every future frame time.
    """
    if frame_period_ns <= 0:
        raise ValueError("frame_period_ns must be positive")
    phase = (target_ns - some_frame_ns) % frame_period_ns
    if phase >= frame_period_ns / 2:
        phase -= frame_period_ns
    return int(phase)


def still_exposure_local_ns(target_local_ns: int, trigger_arrived_local_ns: int) -> tuple[int, bool]:
    """When a still camera can expose, camera clock (ns): ``max(target, trigger arrival)``, and whether it is late.

    A still camera cannot expose before it knows the instant: a trigger that arrives after the
    target (a slow or retransmitted message) gives an exposure at the arrival, ``late = True``.
    Process wake-up lateness is not part of this (it is reported beside the frame).

    Args:
        target_local_ns: the instant the trigger asks for, on the camera's clock.
        trigger_arrived_local_ns: when the trigger reached the camera, on the same clock.

    Returns:
        (exposure_local_ns, late): late is True when the trigger arrived after the target.
    """
    target, arrived = int(target_local_ns), int(trigger_arrived_local_ns)
    return (arrived, True) if arrived > target else (target, False)
