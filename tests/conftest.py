"""Shared fixtures: the shared data folder and helpers to run a rig of real processes."""

from __future__ import annotations

import contextlib
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder {SHARED_DATA} is absent")
    return SHARED_DATA


def node_args(endpoint: str, data: Path, node_id: str, rig: str = "rig"):
    """A ``NodeOptions`` of a client node on an explicit loopback endpoint, scouting off."""
    from nodes.runtime.options import NodeOptions

    return NodeOptions(rig=rig, mode="client", connect=(endpoint,), node_id=node_id, data=str(data))


@contextlib.contextmanager
def tool_node(endpoint: str, data: Path, node_id: str = "test-tool"):
    from nodes.runtime import Node

    with Node(node_args(endpoint, data, node_id), "tool") as node:
        yield node


@contextlib.contextmanager
def sim_rig(tmp: Path, n_cameras: int, camera_cmd, host_extra: tuple[str, ...] = ()):
    """A host and ``n_cameras`` camera processes on a free loopback port, synchronised, with a tool
    node: yields ``{tmp, endpoint, data, procs, node, client, host_cmd}``; stops them all after.

    ``camera_cmd(endpoint, i)`` is camera ``i``'s command line.
    """
    from nodes.runtime.procs import ProcessGroup, free_port, freezeframe_cmd, port_listening, wait_for
    from nodes.shoot import RigClient

    data = tmp / "data"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = ProcessGroup(tmp / "logs")
    host_cmd = freezeframe_cmd("host", "--listen", endpoint, "--data", str(data), *host_extra)
    try:
        procs.start("host", host_cmd)
        assert wait_for(lambda: port_listening(endpoint), 30), procs.log_tail("host")
        for i in range(n_cameras):
            procs.start(f"cam{i:02d}", camera_cmd(endpoint, i))
        with tool_node(endpoint, data) as node:
            client = RigClient(node)
            assert client.wait_synced(n_cameras, 60), procs.log_tail("host") + procs.log_tail("cam00")
            yield {"tmp": tmp, "endpoint": endpoint, "data": data, "procs": procs, "node": node, "client": client,
                   "host_cmd": host_cmd}
    finally:
        procs.stop_all()


def wait_until(cond, timeout_s: float, what: str) -> None:
    """Wait for ``cond()``; fail the test naming ``what`` when it does not come true in time."""
    from nodes.runtime.procs import wait_for

    if not wait_for(cond, timeout_s, interval_s=0.05):
        raise AssertionError(f"timed out waiting for {what}")
