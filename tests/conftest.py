"""Shared fixtures: the shared data folder and helpers to run a rig of real processes."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder {SHARED_DATA} is absent")
    return SHARED_DATA


def node_args(endpoint: str, data: Path, node_id: str, rig: str = "rig") -> argparse.Namespace:
    """Options of a client node on an explicit loopback endpoint, scouting off."""
    return argparse.Namespace(rig=rig, mode="client", listen=[], connect=[endpoint], multicast="off",
                              zenoh_config=None, node_id=node_id, data=str(data), rerun=["off"], recording_id=None)


@contextlib.contextmanager
def tool_node(endpoint: str, data: Path, node_id: str = "test-tool"):
    from nodes.runtime import Node

    with Node(node_args(endpoint, data, node_id), "tool") as node:
        yield node


def wait_until(cond, timeout_s: float, what: str) -> None:
    """Wait for ``cond()``; fail the test naming ``what`` when it does not come true in time."""
    from nodes.procs import wait_for

    if not wait_for(cond, timeout_s, interval_s=0.05):
        raise AssertionError(f"timed out waiting for {what}")
