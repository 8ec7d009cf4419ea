"""Tier 3 across real network stacks: host, relay and three cameras in their own network namespaces.

Topology (all addresses private, on veth links this test creates; nothing leaves the machine)::

    ffc0 10.231.1.2 ──veth── 10.231.1.1 ┐
    ffc1 10.231.2.2 ──veth── 10.231.2.1 ├ ffr: sim.relay 0.0.0.0:7447 ──veth── 10.231.0.1 ffh: host :7447
    ffc2 10.231.3.2 ──veth── 10.231.3.1 ┘     (wifi profile, user space)   10.231.0.2

The cameras have no route to the host: every byte of theirs crosses the relay, which adds the
``wifi`` profile's per-direction delay, jitter and loss (this kernel has no netem, so not ``tc``).
A shot taken from the host's namespace must store every frame, and the clock statistics the host
writes to shot.json must show the relay's delay. Skips, saying why, without root, ``ip`` or
network-namespace support.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from nodes.runtime.procs import ProcessGroup, freezeframe_cmd, wait_for
from sim.network import get_profile

pytestmark = pytest.mark.process

CAMERAS = 3
PORT = 7447
PROFILE = "wifi"
HOST_IP = "10.231.0.1"
RELAY_UPLINK_IP = "10.231.0.2"


def relay_ip(i: int) -> str:
    return f"10.231.{i + 1}.1"


def camera_ip(i: int) -> str:
    return f"10.231.{i + 1}.2"


def _run(cmd: list[str], timeout_s: float = 20.0) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)


def _ip(*args: str) -> None:
    out = _run(["ip", *args])
    if out.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {out.stderr.strip()}")


NAME_RE = re.compile(r"^ff(?:h|r|c\d+)-(\d+)-[0-9a-f]{4}$")


def delete_stale_namespaces() -> None:
    """Network namespaces this test left behind in an earlier run that was killed (its pid is gone)."""
    out = _run(["ip", "netns", "list"])
    for line in out.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        m = NAME_RE.match(name)
        if m and not Path(f"/proc/{m.group(1)}").exists():
            _run(["ip", "netns", "del", name])


class NetnsGroup:
    """Network namespaces of one test run (names unique per run: pid and a random tag), deleted by ``delete``.

    Interface names need only be unique inside their namespace, so they are fixed.
    """

    def __init__(self):
        tag = f"{os.getpid()}-{secrets.token_hex(2)}"
        self.host, self.relay = f"ffh-{tag}", f"ffr-{tag}"
        self.cams = [f"ffc{i}-{tag}" for i in range(CAMERAS)]
        self.created: list[str] = []

    def all(self) -> list[str]:
        return [self.host, self.relay, *self.cams]

    def add(self, name: str) -> None:
        _ip("netns", "add", name)
        self.created.append(name)
        _ip("-n", name, "link", "set", "lo", "up")

    def link(self, ns_a: str, if_a: str, ip_a: str, ns_b: str, if_b: str, ip_b: str) -> None:
        """A veth pair ``ns_a/if_a`` (ip_a/30) <-> ``ns_b/if_b`` (ip_b/30)."""
        _ip("-n", ns_a, "link", "add", if_a, "type", "veth", "peer", "name", if_b, "netns", ns_b)
        for ns, ifname, addr in ((ns_a, if_a, ip_a), (ns_b, if_b, ip_b)):
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", ifname)
            _ip("-n", ns, "link", "set", ifname, "up")

    def build(self) -> None:
        """The other namespaces (those not created yet) and the veth links."""
        for name in self.all():
            if name not in self.created:
                self.add(name)
        self.link(self.host, "ff-relay", HOST_IP, self.relay, "ff-host", RELAY_UPLINK_IP)
        for i, ns in enumerate(self.cams):
            self.link(ns, "ff-relay", camera_ip(i), self.relay, f"ff-cam{i}", relay_ip(i))

    def delete(self) -> None:
        for name in reversed(self.created):
            out = _run(["ip", "netns", "del", name])
            if out.returncode != 0:
                print(f"could not delete network namespace {name}: {out.stderr.strip()}")
        self.created.clear()


def exec_in(ns: str, cmd: list[str]) -> list[str]:
    return ["ip", "netns", "exec", ns, *cmd]


def listening(ns: str, port: int) -> bool:
    """A TCP socket listens on ``port`` in namespace ``ns`` (``ss`` of iproute2)."""
    out = _run(["ss", "-N", ns, "-Hltn", f"sport = :{port}"])
    return out.returncode == 0 and bool(out.stdout.strip())


def _skip_reason() -> str | None:
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no `ip` command (install iproute2)"
    return None


@pytest.fixture(scope="module")
def netns_rig(tmp_path_factory):
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    delete_stale_namespaces()
    nets = NetnsGroup()
    try:
        nets.add(nets.host)
        probe = _run(exec_in(nets.host, [sys.executable, "-c", "pass"]))
        if probe.returncode != 0:
            raise RuntimeError(f"`ip netns exec` fails: {probe.stderr.strip()}")
    except RuntimeError as exc:
        nets.delete()
        pytest.skip(f"cannot use a network namespace here: {exc}")
    tmp = tmp_path_factory.mktemp("netns")
    data = tmp / "data"
    procs = ProcessGroup(tmp / "logs")
    try:
        try:
            nets.build()
        except RuntimeError as exc:
            pytest.skip(f"cannot build the veth topology here: {exc}")
        stats = tmp / "relay-stats.json"
        procs.start("host", exec_in(nets.host, freezeframe_cmd(
            "host", "--listen", f"tcp/0.0.0.0:{PORT}", "--data", str(data), "--frame-timeout-s", "6")))
        procs.start("relay", exec_in(nets.relay, [
            sys.executable, "-m", "sim.relay", "--listen", f"0.0.0.0:{PORT}", "--upstream", f"{HOST_IP}:{PORT}",
            "--profile", PROFILE, "--seed", "7", "--stats", str(stats)]))
        # Clients give up on a router they cannot reach within seconds: start them once both listen.
        for name, ns in (("host", nets.host), ("relay", nets.relay)):
            assert wait_for(lambda: listening(ns, PORT) or not procs.alive(name), 60) and procs.alive(name), \
                procs.log_tail(name)
        for i, ns in enumerate(nets.cams):
            procs.start(f"cam{i:02d}", exec_in(ns, freezeframe_cmd(
                "camera", "--connect", f"tcp/{relay_ip(i)}:{PORT}", "--source", "sim", "--sim-index", str(i),
                "--sim-cameras", str(CAMERAS), "--resync-s", "2", "--data", str(tmp / f"cam{i}"))))
        yield {"nets": nets, "procs": procs, "data": data, "stats": stats}
    finally:
        procs.stop_all()
        nets.delete()


def test_cameras_reach_the_host_only_through_the_relay(netns_rig):
    nets = netns_rig["nets"]
    probe = ("import socket, sys\n"
             "try:\n"
             f"    socket.create_connection(({HOST_IP!r}, {PORT}), timeout=1.0)\n"
             "except OSError as exc:\n"
             "    print(exc); sys.exit(1)\n")
    out = _run(exec_in(nets.cams[0], [sys.executable, "-c", probe]))
    assert out.returncode == 1, "a camera namespace reached the host directly: " + out.stdout + out.stderr


def test_shot_across_namespaces_with_relay_delay(netns_rig):
    nets, procs = netns_rig["nets"], netns_rig["procs"]
    out = _run(exec_in(nets.host, freezeframe_cmd(
        "shoot", "--connect", f"tcp/127.0.0.1:{PORT}", "--data", str(netns_rig["data"]),
        "--wait-cameras", str(CAMERAS), "--timeout-s", "40")), timeout_s=90)
    logs = "\n".join(f"--- {n}\n{procs.log_tail(n, 8)}" for n in procs.procs)
    assert out.returncode == 0, out.stdout + out.stderr + logs
    folder = Path(next(line.split(" ", 1)[1] for line in out.stdout.splitlines() if line.startswith("folder ")))
    info = json.loads((folder / "shot.json").read_text())
    cams = [f"cam{i:02d}" for i in range(CAMERAS)]
    assert info["delivered"] == cams and info["missing"] == []
    capture_at_ns = info["trigger"]["capture_at_ns"]
    base_ms = get_profile(PROFILE).base_ms
    print(f"\nnetns shot {info['shot']}, relay profile {PROFILE} (one-way base {base_ms} ms + jitter, spikes, loss)")
    print("cam    delay_ms  max_delay_ms  uncertainty_ms  samples  lost  true_error_ms")
    for cam in cams:
        assert (folder / "frames" / f"{cam}.jpg").stat().st_size > 10_000
        ev = json.loads((folder / "frames" / f"{cam}.json").read_text())
        # Every namespace shares the machine's clock, so the simulator's truth is the real error.
        true_error_ms = (ev["extra"]["sim"]["true_exposure_ns"] - capture_at_ns) / 1e6
        s = info["sync"][cam]
        print(f"{cam}  {s['delay_ms']:8.3f}  {s['max_delay_ms']:12.3f}  {s['uncertainty_ms']:14.4f}  "
              f"{s['samples']:7d}  {s['lost']:4d}  {true_error_ms:+13.3f}")
        # The relay adds at least the profile's base delay each way: the estimate must see it.
        assert base_ms <= s["delay_ms"] < 60.0, s
        assert 0 < s["uncertainty_ms"] < 5.0, s
        assert s["samples"] >= 10, s
        # The filtered estimate keeps the exposure within a few ms of the instant despite the jitter.
        assert abs(true_error_ms) < 5.0, (cam, true_error_ms)
    procs.stop("relay")
    relay = json.loads(netns_rig["stats"].read_text())
    print(f"relay: {relay['connections']} connections; added one-way delay up median "
          f"{relay['up']['delay_ms_median']:.2f} ms, down median {relay['down']['delay_ms_median']:.2f} ms, "
          f"retransmits {relay['up']['retransmits']}+{relay['down']['retransmits']}")
    assert relay["connections"] >= CAMERAS
    assert relay["up"]["delay_ms_min"] >= base_ms and relay["down"]["delay_ms_min"] >= base_ms


def test_relay_adds_the_profile_delay_and_keeps_order_on_loopback():
    """The relay alone (no root needed): every byte arrives, in order, at least the base delay late each way."""
    import asyncio
    import time

    from sim.relay import Relay

    async def scenario() -> tuple[list[float], bytes, bytes, dict]:
        async def echo(reader, writer):
            while data := await reader.read(65536):
                writer.write(data)
                await writer.drain()
            writer.close()

        upstream = await asyncio.start_server(echo, "127.0.0.1", 0)
        up_port = upstream.sockets[0].getsockname()[1]
        relay = Relay(("127.0.0.1", 0), ("127.0.0.1", up_port), PROFILE, seed=3)
        stop = asyncio.Event()
        serving = asyncio.create_task(relay.serve(stop))
        while relay.server is None or not relay.server.sockets:
            await asyncio.sleep(0.01)
        port = relay.server.sockets[0].getsockname()[1]
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        rtts_ms = []
        for i in range(30):
            t0 = time.perf_counter()
            writer.write(bytes([i]) * 64)
            await writer.drain()
            assert await reader.readexactly(64) == bytes([i]) * 64
            rtts_ms.append((time.perf_counter() - t0) * 1e3)
        big = bytes(range(256)) * 2048  # 512 KiB: several chunks, each with its own delay
        writer.write(big)
        await writer.drain()
        back = await asyncio.wait_for(reader.readexactly(len(big)), 30)
        writer.close()
        stop.set()
        await serving
        upstream.close()
        return rtts_ms, big, back, relay.summary()

    rtts_ms, sent, received, summary = asyncio.run(scenario())
    base_ms = get_profile(PROFILE).base_ms
    assert received == sent
    assert min(rtts_ms) >= 2 * base_ms, rtts_ms
    assert summary["connections"] == 1 and summary["up"]["delay_ms_min"] >= base_ms
    assert summary["up"]["bytes"] == summary["down"]["bytes"] == 30 * 64 + len(sent)
