"""The clock client of the camera and the web gateway: this machine's ``host_from_local`` estimate.

``HostClockSync`` queries the host's ``clock`` queryable in bursts, feeds a ``ClockEstimator``
(protocol/clock.py, the one owner of the samples) and answers host <-> local conversions. The
burst policy (``burst_count``) serves the gateway's browser pages too.
"""

from __future__ import annotations

import itertools
import threading
import time
from typing import Callable

from protocol.clock import ClockEstimate, ClockEstimator, single_exchange_estimate
from protocol.constants import CLOCK_BURST_COUNT, CLOCK_BURST_GAP_NS, CLOCK_QUERY_TIMEOUT_NS, NS_PER_S
from protocol.errors import ProtocolError
from protocol.messages import ClockReply, ClockReport, ClockRequest, decode, encode

RESYNC_BURST_COUNT = max(4, CLOCK_BURST_COUNT // 4)  # a periodic burst on a window that holds samples
MIN_WINDOW_SAMPLES = 4                              # fewer (a fresh window, or one a step restarted): full burst


def burst_count(samples_in_window: int, full: int = CLOCK_BURST_COUNT, resync: int = RESYNC_BURST_COUNT) -> int:
    """How many exchanges the next burst makes: ``full`` for an empty or restarted window, else ``resync``."""
    return full if samples_in_window < MIN_WINDOW_SAMPLES else resync


class HostClockSync:
    """This machine's ``host_from_local`` estimate, kept up to date by bursts of ``clock`` queries.

    ``node`` gives the session, keys, log and stop event; ``clock`` is the injectable local clock
    (``now_ns()``). ``net_sleep(reliable=False) -> bool`` applies a simulated one-way delay
    (False = the message is lost); by default there is none. Every access to the estimator holds
    ``self._lock``; the estimate of the last burst is kept for lock-free ``host_now_ns`` reads.
    """

    def __init__(self, node, clock, net_sleep: Callable[..., bool] | None = None):
        self.node, self.clock = node, clock
        self.net_sleep = net_sleep or (lambda reliable=False: True)
        self._estimator = ClockEstimator()
        self._last_exchange: tuple[int, int, int, int] | None = None
        self._seq = itertools.count(1)
        self._lock = threading.Lock()
        # The estimate after the last burst and the local instant it is for (no fit per read).
        self._latest: tuple[ClockEstimate, int] | None = None
        self.lost = 0

    # -- exchanges ----------------------------------------------------------------------
    def exchange(self) -> bool:
        """One clock query; True when its four timestamps reached the estimator."""
        seq = next(self._seq)
        t0 = self.clock.now_ns()
        if not self.net_sleep():
            self.lost += 1
            return False
        session = self.node.session
        if session is None or self.node.stopping.is_set():
            return False
        try:
            replies = list(session.get(self.node.keys.clock, payload=encode(ClockRequest(seq, t0)),
                                       timeout=CLOCK_QUERY_TIMEOUT_NS / NS_PER_S))
        except Exception:  # zenoh.ZError once the session closes under this thread
            if self.node.stopping.is_set():
                return False
            raise
        reply = None
        for r in replies:
            if r.ok is not None:
                try:
                    reply = decode(r.ok.payload.to_bytes(), ClockReply)
                except ProtocolError as exc:
                    self.node.log.warning("bad clock reply: %s", exc)
        if reply is None or reply.seq != seq:
            self.lost += 1
            return False
        if not self.net_sleep():
            self.lost += 1
            return False
        self.add_exchange(t0, reply.t1_ns, reply.t2_ns, self.clock.now_ns())
        return True

    def add_exchange(self, t0_ns: int, t1_ns: int, t2_ns: int, t3_ns: int) -> bool:
        """Feed one exchange (t0, t3 local; t1, t2 host). True when it revealed a clock step."""
        with self._lock:
            stepped = self._estimator.add_exchange(t0_ns, t1_ns, t2_ns, t3_ns)
            self._last_exchange = (t0_ns, t1_ns, t2_ns, t3_ns)
        if stepped:
            self.node.log.warning("clock step detected: re-synchronising")
        return stepped

    def burst(self, count: int) -> None:
        for _ in range(count):
            if self.node.stopping.is_set():
                break
            self.exchange()
            time.sleep(CLOCK_BURST_GAP_NS / NS_PER_S)
        self._keep_latest()

    def _keep_latest(self) -> None:
        now = self.clock.now_ns()
        est = self.estimate(now)
        self._latest = None if est is None else (est, now)

    def run(self, resync_s: float, after_burst: Callable[[], None]) -> None:
        """Sync now, then a burst every ``resync_s`` (``burst_count``); ``after_burst()`` follows each."""
        self.burst(burst_count(0))
        after_burst()
        self.node.log.info("clock synchronised: %s", self.describe())
        while not self.node.wait(resync_s):
            self.burst(burst_count(self.samples()))
            after_burst()
            if self.samples() < MIN_WINDOW_SAMPLES:  # a clock step restarted the window meanwhile
                self.burst(burst_count(self.samples()))
                after_burst()

    def shift_local_clock(self, step_ns: int, unless_steps_changed_from: int) -> bool:
        """The local wall clock jumped by ``step_ns`` (seen without the network): move the estimate.

        Not done (False) when the estimator counted a step since ``unless_steps_changed_from``: an
        exchange revealed it first and the window restarted from samples taken after the jump,
        which must not be moved.
        """
        with self._lock:
            if self._estimator.steps != unless_steps_changed_from:
                return False
            self._estimator.shift_local_clock(step_ns)
            if self._last_exchange is not None:
                t0, t1, t2, t3 = self._last_exchange
                self._last_exchange = (t0 + step_ns, t1, t2, t3 + step_ns)
        self._keep_latest()
        return True

    # -- reading ------------------------------------------------------------------------
    def ready(self) -> bool:
        with self._lock:
            return self._estimator.ready()

    def samples(self) -> int:
        with self._lock:
            return len(self._estimator.samples)

    def steps(self) -> int:
        with self._lock:
            return self._estimator.steps

    def estimate(self, local_ns: int | None = None) -> ClockEstimate | None:
        """The ClockEstimate at ``local_ns`` (default now), or None before any sample."""
        with self._lock:
            if not self._estimator.ready():
                return None
            return self._estimator.estimate(self.clock.now_ns() if local_ns is None else local_ns)

    def latest(self) -> ClockEstimate | None:
        """The estimate of the last burst (no fit, no lock: for per-message use), or None."""
        latest = self._latest
        return None if latest is None else latest[0]

    def host_now_ns(self) -> int | None:
        """The host's clock now by the last burst's estimate, its drift carried forward; None before a sync."""
        latest = self._latest
        if latest is None:
            return None
        est, ref_local_ns = latest
        local_ns = self.clock.now_ns()
        return int(local_ns + est.host_from_local_ns + est.host_from_local_drift_ppm * 1e-6 * (local_ns - ref_local_ns))

    def local_from_host_ns(self, host_ns: int, method: str = "filtered") -> tuple[int, int, float]:
        """``(local_ns, host_from_local_ns, uncertainty_ns)`` of the instant ``host_ns`` on the host's clock.

        ``method`` ``filtered`` uses the estimator (drift to that instant included); ``single`` the
        last exchange alone (the paper's baseline). The offset is an int: a float ns loses 256 ns at 1e18.
        """
        with self._lock:
            if method == "single" and self._last_exchange is not None:
                e = single_exchange_estimate(*self._last_exchange)
                offset_ns = int(round(e.host_from_local_ns))
                return host_ns - offset_ns, offset_ns, e.uncertainty_ns
            local_ns, e = self._estimator.local_from_host_ns(host_ns)
        return local_ns, int(round(e.host_from_local_ns)), e.uncertainty_ns

    def report(self, cam: str) -> ClockReport | None:
        """This estimate as the ``sync/<cam>`` message, or None before any sample."""
        now = self.clock.now_ns()
        with self._lock:
            if not self._estimator.ready():
                return None
            est = self._estimator.estimate(now)
            steps = self._estimator.steps
        return ClockReport(cam, int(est.host_from_local_ns), int(est.uncertainty_ns), int(est.asymmetry_bound_ns),
                           int(est.delay_ns), int(est.max_delay_ns), est.host_from_local_drift_ppm, est.samples,
                           self.lost, steps, now)

    def describe(self) -> str:
        e = self.estimate()
        if e is None:
            return "no samples"
        return (f"offset {e.host_from_local_ns / 1e6:+.3f} ms +/- {e.uncertainty_ns / 1e6:.3f} ms, "
                f"delay {e.delay_ns / 1e6:.2f} ms, drift {e.host_from_local_drift_ppm:+.1f} ppm, {e.samples} samples")
