"""A simulated camera's still capture over real Zenoh: on time it exposes at the instant; a trigger
that reaches it after the instant gives an exposure at the trigger's arrival and says so."""

from __future__ import annotations

import contextlib
import threading

import pytest

from nodes.camera import Camera, CameraConfig
from nodes.runtime import Node
from nodes.runtime.options import NodeOptions
from nodes.runtime.procs import free_port
from nodes.sources import SimSource
from protocol.clock import SystemClock
from protocol.constants import NS_PER_MS
from protocol.messages import Frame, Shoot
from sim.network import NetProfile, NetworkModel
from tests.conftest import tool_node

pytestmark = pytest.mark.zenoh

TRIGGER_TRIP_MS = 300.0   # a trigger this slow reaches the camera after an instant 50 ms ahead


@contextlib.contextmanager
def camera_on_router(tmp_path, net):
    """A camera (cam00, real SimSource, system clock) in a router node, and a tool node receiving its frames."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    options = NodeOptions(mode="router", listen=(endpoint,), node_id="cam00", data=str(tmp_path / "cam"))
    clock = SystemClock()
    source = SimSource(clock, 0, 8, 0, (320, 240), supersample=1)
    with Node(options, "camera", "cam00") as node, tool_node(endpoint, tmp_path / "tool") as tool:
        cam = Camera(node, CameraConfig(), clock, source, net)
        now = clock.now_ns()
        cam.sync.add_exchange(now, now + 500, now + 500, now + 1000)  # host clock == this clock, 1 us round trip
        frames: list[Frame] = []
        got = threading.Event()

        def on_frame(msg: Frame, key: str) -> None:
            frames.append(msg)
            got.set()

        tool.subscribe(f"{tool.keys.root}/shot/*/frame/cam00", on_frame, Frame)
        yield cam, clock, frames, got


def shoot(cam: Camera, clock, lead_ms: float) -> tuple[Shoot, int]:
    received_local_ns = clock.now_ns()
    msg = Shoot("20261217-000000-001", received_local_ns + int(lead_ms * NS_PER_MS), received_local_ns + 10**10,
                ["cam00"])
    cam.capture_for(msg, received_local_ns)
    return msg, received_local_ns


def test_on_time_trigger_exposes_at_the_instant(tmp_path):
    with camera_on_router(tmp_path, None) as (cam, clock, frames, got):
        msg, _ = shoot(cam, clock, 50.0)
        assert got.wait(10), "no frame published"
    frame = frames[0]
    assert frame.extra["late_trigger"] is False
    assert frame.extra["sim"]["exposure_local_ns"] == msg.capture_at_ns
    assert frame.extra["sim"]["true_exposure_ns"] == msg.capture_at_ns
    assert frame.residual_ns == 0
    assert frame.focal_px_guess != pytest.approx(float(cam.source.cam.K[0, 0]), rel=1e-9)


def test_late_trigger_gives_a_late_exposure_and_a_flag(tmp_path):
    net = NetworkModel(NetProfile("slow-trigger", TRIGGER_TRIP_MS, 0.0), seed=0)
    with camera_on_router(tmp_path, net) as (cam, clock, frames, got):
        msg, received_local_ns = shoot(cam, clock, 50.0)
        assert got.wait(10), "no frame published"
        late_count = cam.node.counters["late_triggers"]
    frame = frames[0]
    arrived = received_local_ns + int(TRIGGER_TRIP_MS * NS_PER_MS)
    assert frame.extra["late_trigger"] is True and late_count == 1
    assert frame.extra["trigger_arrived_local_ns"] == arrived
    # Exposed at the arrival, 250 ms after the instant: not at the instant, and not when the thread woke.
    assert frame.extra["sim"]["exposure_local_ns"] == arrived
    assert frame.extra["sim"]["true_exposure_ns"] == arrived
    assert frame.residual_ns == arrived - msg.capture_at_ns == int((TRIGGER_TRIP_MS - 50.0) * NS_PER_MS)
