"""The trigger's lead: one retransmission on a lossy link, nothing extra on a clean one."""

from __future__ import annotations

import pytest

from protocol.clock import plan_capture_at_ns, trigger_retransmit_ns
from protocol.constants import NS_PER_MS, TRIGGER_RETRANSMIT_NS
from sim.network import RETRANSMIT_NS, NetworkModel

pytestmark = pytest.mark.unit


def test_lead_adds_one_retransmission():
    clean = plan_capture_at_ns(0, [10 * NS_PER_MS], [1 * NS_PER_MS], allowance_ns=100 * NS_PER_MS)
    lossy = plan_capture_at_ns(0, [10 * NS_PER_MS], [1 * NS_PER_MS], allowance_ns=100 * NS_PER_MS,
                               retransmit_ns=TRIGGER_RETRANSMIT_NS)
    assert clean == 113 * NS_PER_MS
    assert lossy - clean == TRIGGER_RETRANSMIT_NS
    with pytest.raises(ValueError):
        plan_capture_at_ns(0, [], [], retransmit_ns=-1)


def test_retransmission_lead_only_when_a_link_lost_a_message():
    assert trigger_retransmit_ns([0, 0, 0]) == 0
    assert trigger_retransmit_ns([]) == 0
    assert trigger_retransmit_ns([0, 2, 0]) == TRIGGER_RETRANSMIT_NS


def test_the_lead_covers_a_simulated_wifi_trigger_lost_once():
    # The simulator's retransmission is the one the host plans for; a wifi trigger lost once
    # (200 ms + its trip, up to ~2 + 3 * 10 + 80 ms) still comes before a lead of 200 ms + 100 ms.
    assert RETRANSMIT_NS == TRIGGER_RETRANSMIT_NS
    net = NetworkModel("wifi", seed=1)
    trips = [d for d in (net.delay_ns() for _ in range(20000)) if d is not None]
    lead = plan_capture_at_ns(0, [], [], allowance_ns=100 * NS_PER_MS, retransmit_ns=TRIGGER_RETRANSMIT_NS)
    assert sum(RETRANSMIT_NS + d > lead for d in trips) / len(trips) < 1e-3
