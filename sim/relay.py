"""A user-space TCP relay that adds a simulated network's delay, jitter and loss to a real path.

Where the kernel has no netem (``tc qdisc ... netem``), this relay stands on the path instead:
it accepts connections on ``--listen``, opens one to ``--upstream`` for each, and forwards every
chunk it reads after a one-way delay drawn from a ``sim.network`` profile, independently per
chunk and per direction (so the two directions are asymmetric, as on a real Wi-Fi link).

Convention:
    A chunk read at relay time ``t`` is written at ``max(t + delay, due time of the previous
    chunk of that direction)``: TCP keeps order, so a late chunk holds back the ones behind it
    (head-of-line blocking). Loss on TCP is a retransmission: a lost chunk costs
    ``sim.network.RETRANSMIT_NS`` more and is drawn again (as ``NetworkModel.reliable_delay_ns``).
    The timer resolution of the event loop (about 1 ms on Linux) comes on top of the profile's
    delay, so profiles much below a millisecond (``lan``) are upper bounds here.

Run: ``python -m sim.relay --listen 0.0.0.0:7447 --upstream 10.231.0.1:7447 --profile wifi``.
On SIGINT/SIGTERM it prints (and with ``--stats FILE`` writes) per-direction counts and delays.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import signal
import sys
from collections import deque
from dataclasses import dataclass, field

from sim.network import RETRANSMIT_NS, NetworkModel, get_profile

NS_PER_MS = 1_000_000
NS_PER_S = 1_000 * NS_PER_MS
READ_CHUNK_BYTES = 64 * 1024
KEPT_DELAYS = 100_000                  # per direction, for the summary (the newest ones)


@dataclass
class DirectionStats:
    """Counts and added delays of one direction (``up`` = client to upstream)."""

    chunks: int = 0
    bytes: int = 0
    retransmits: int = 0
    delays_ms: deque[float] = field(default_factory=lambda: deque(maxlen=KEPT_DELAYS))

    def summary(self) -> dict:
        d = sorted(self.delays_ms)
        pick = (lambda q: d[min(len(d) - 1, int(q * len(d)))]) if d else (lambda q: None)
        return {"chunks": self.chunks, "bytes": self.bytes, "retransmits": self.retransmits,
                "delay_ms_min": d[0] if d else None, "delay_ms_median": pick(0.5),
                "delay_ms_mean": sum(d) / len(d) if d else None, "delay_ms_p90": pick(0.9)}


def reliable_delay_ns(model: NetworkModel) -> tuple[int, int]:
    """One chunk's delay on TCP and how many times it was lost first (each loss: a retransmission)."""
    lost = 0
    while (delay_ns := model.delay_ns()) is None:
        lost += 1
    return lost * RETRANSMIT_NS + delay_ns, lost


def parse_hostport(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (an optional ``tcp/`` prefix, Zenoh's locator style, is accepted)."""
    text = text.removeprefix("tcp/")
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


class Relay:
    """Forwards connections from ``listen`` to ``upstream`` through a simulated network profile."""

    def __init__(self, listen: tuple[str, int], upstream: tuple[str, int], profile: str, seed: int = 0):
        self.listen, self.upstream = listen, upstream
        self.profile = get_profile(profile)
        self.seed = seed
        self.connections = itertools.count(1)
        self.stats = {"up": DirectionStats(), "down": DirectionStats()}
        self.opened = 0
        self.server: asyncio.AbstractServer | None = None

    def _model(self, conn: int, direction: int) -> NetworkModel:
        return NetworkModel(self.profile, seed=self.seed * 1_000_003 + conn * 2 + direction)

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, model: NetworkModel,
                    stats: DirectionStats) -> None:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[float, bytes | None]] = asyncio.Queue()

        async def deliver() -> None:
            while True:
                due_s, data = await queue.get()
                if data is None:
                    return
                wait_s = due_s - loop.time()
                if wait_s > 0:
                    await asyncio.sleep(wait_s)
                writer.write(data)
                await writer.drain()

        sender = asyncio.create_task(deliver())
        last_due_s = 0.0
        try:
            while not sender.done():  # a sender that failed (the peer is gone) ends this direction
                data = await reader.read(READ_CHUNK_BYTES)
                if not data:
                    break
                delay_ns, lost = reliable_delay_ns(model)
                due_s = max(last_due_s, loop.time() + delay_ns / NS_PER_S)
                last_due_s = due_s
                stats.chunks += 1
                stats.bytes += len(data)
                stats.retransmits += lost
                stats.delays_ms.append(delay_ns / NS_PER_MS)
                queue.put_nowait((due_s, data))
        except (ConnectionError, OSError):
            pass
        finally:
            queue.put_nowait((last_due_s, None))
            try:
                await sender
            except (ConnectionError, OSError):
                pass
            try:
                if writer.can_write_eof():
                    writer.write_eof()
            except (ConnectionError, OSError):
                pass

    async def _handle(self, client_reader: asyncio.StreamReader, client_writer: asyncio.StreamWriter) -> None:
        conn = next(self.connections)
        peer = client_writer.get_extra_info("peername")
        try:
            up_reader, up_writer = await asyncio.open_connection(*self.upstream)
        except OSError as exc:
            print(f"relay: connection {conn} from {peer}: upstream {self.upstream[0]}:{self.upstream[1]} "
                  f"unreachable: {exc}", flush=True)
            client_writer.close()
            return
        self.opened += 1
        print(f"relay: connection {conn} from {peer[0]}:{peer[1]}", flush=True)
        try:
            await asyncio.gather(
                self._pipe(client_reader, up_writer, self._model(conn, 0), self.stats["up"]),
                self._pipe(up_reader, client_writer, self._model(conn, 1), self.stats["down"]),
            )
        except asyncio.CancelledError:
            pass  # the relay is stopping: this connection's handler ends here, not as an error
        finally:
            for w in (up_writer, client_writer):
                w.close()
            print(f"relay: connection {conn} closed", flush=True)

    def summary(self) -> dict:
        return {"profile": self.profile.name, "listen": f"{self.listen[0]}:{self.listen[1]}",
                "upstream": f"{self.upstream[0]}:{self.upstream[1]}", "connections": self.opened,
                **{k: v.summary() for k, v in self.stats.items()}}

    async def serve(self, stop: asyncio.Event) -> None:
        self.server = await asyncio.start_server(self._handle, *self.listen)
        print(f"relay: {self.listen[0]}:{self.listen[1]} -> {self.upstream[0]}:{self.upstream[1]}, "
              f"profile {self.profile.name}", flush=True)
        async with self.server:
            await stop.wait()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.relay", description=__doc__.splitlines()[0])
    p.add_argument("--listen", type=parse_hostport, required=True, help="HOST:PORT to accept connections on")
    p.add_argument("--upstream", type=parse_hostport, required=True, help="HOST:PORT to forward them to")
    p.add_argument("--profile", default="wifi", help="sim.network profile: none, lan, wifi, congested")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stats", default=None, metavar="FILE", help="write the per-direction statistics here on exit")
    args = p.parse_args(argv)
    try:
        relay = Relay(args.listen, args.upstream, args.profile, args.seed)
    except ValueError as exc:
        print(f"relay: error: {exc}", file=sys.stderr)
        return 2

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await relay.serve(stop)

    try:
        asyncio.run(run())
    except OSError as exc:
        print(f"relay: error: cannot listen on {args.listen[0]}:{args.listen[1]}: {exc}", file=sys.stderr)
        return 1
    summary = relay.summary()
    print("relay: " + json.dumps(summary), flush=True)
    if args.stats:
        tmp = f"{args.stats}.tmp"
        with open(tmp, "w") as f:
            json.dump(summary, f, indent=2)
        os.replace(tmp, args.stats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
