"""The still-exposure rule: a still camera exposes at max(target, trigger arrival)."""

from __future__ import annotations

import pytest

from protocol.clock import still_exposure_local_ns

pytestmark = pytest.mark.unit


def test_on_time_trigger_exposes_at_the_target():
    assert still_exposure_local_ns(1_000_000_000, 900_000_000) == (1_000_000_000, False)


def test_trigger_arriving_at_the_target_is_not_late():
    assert still_exposure_local_ns(1_000_000_000, 1_000_000_000) == (1_000_000_000, False)


def test_late_trigger_exposes_at_its_arrival():
    # A lost trigger resent 200 ms later.
    assert still_exposure_local_ns(1_000_000_000, 1_200_000_001) == (1_200_000_001, True)


def test_returns_plain_ints():
    exposure, late = still_exposure_local_ns(10.0, 12.0)
    assert type(exposure) is int and exposure == 12 and late is True
