"""A network model applied in user space to each camera's traffic.

Each message's delay is drawn independently per message and per direction, so delays are
asymmetric. Profiles are the benchmark's contract:

| profile | base | jitter | spikes | loss | uplink per camera |
|---|---|---|---|---|---|
| ``none`` | 0 | 0 | - | 0 | unlimited |
| ``lan`` | 0.2 ms | exp(mean 0.1 ms) | - | 0 | 100 Mbit/s |
| ``wifi`` | 2 ms | exp(mean 3 ms) | 5 %: +U(20, 80) ms | 1 % | 20 Mbit/s |
| ``congested`` | 5 ms | exp(mean 10 ms) | 15 %: +U(50, 200) ms | 5 % | 5 Mbit/s |

The uplink rate turns an upload's size into time on the wire (frames and clips:
``upload_ns``), so upload times are not loopback times.

Loss: a lost clock probe is simply lost (the exchange times out, like a UDP NTP probe);
on the reliable channels (trigger, frames over Zenoh/TCP) a loss becomes a retransmission
delay of ``RETRANSMIT_NS``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RETRANSMIT_NS = 200_000_000


@dataclass(frozen=True)
class NetProfile:
    name: str
    base_ms: float
    jitter_mean_ms: float
    spike_p: float = 0.0
    spike_ms: tuple[float, float] = (0.0, 0.0)
    loss_p: float = 0.0
    uplink_mbit_s: float = 0.0   # one camera's upload rate, Mbit/s; 0 = unlimited


PROFILES: dict[str, NetProfile] = {
    "none": NetProfile("none", 0.0, 0.0),
    "lan": NetProfile("lan", 0.2, 0.1, uplink_mbit_s=100.0),
    "wifi": NetProfile("wifi", 2.0, 3.0, 0.05, (20.0, 80.0), 0.01, uplink_mbit_s=20.0),
    "congested": NetProfile("congested", 5.0, 10.0, 0.15, (50.0, 200.0), 0.05, uplink_mbit_s=5.0),
}


def get_profile(name: str) -> NetProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown network profile {name!r}; choose one of {', '.join(PROFILES)}") from None


class NetworkModel:
    """Draws one-way delays for one camera's link."""

    def __init__(self, profile: NetProfile | str, seed: int | None = None):
        self.profile = get_profile(profile) if isinstance(profile, str) else profile
        self.rng = np.random.default_rng(seed)

    def delay_ns(self) -> int | None:
        """One message's one-way delay in ns, or None when the message is lost."""
        p = self.profile
        if p.loss_p and self.rng.random() < p.loss_p:
            return None
        d_ms = p.base_ms
        if p.jitter_mean_ms:
            d_ms += self.rng.exponential(p.jitter_mean_ms)
        if p.spike_p and self.rng.random() < p.spike_p:
            d_ms += self.rng.uniform(*p.spike_ms)
        return int(d_ms * 1e6)

    def upload_ns(self, nbytes: int) -> int:
        """Time ``nbytes`` take on this camera's uplink, ns (0 for an unlimited one)."""
        rate = self.profile.uplink_mbit_s
        return int(nbytes * 8 / (rate * 1e6) * 1e9) if rate > 0 else 0

    def reliable_delay_ns(self) -> int:
        """Delay on a reliable channel: a loss costs a retransmission."""
        total = 0
        while True:
            d = self.delay_ns()
            if d is not None:
                return total + d
            total += RETRANSMIT_NS
