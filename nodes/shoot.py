"""``freezeframe shoot``: ask the host for a shot and wait until it is ready.

Publishes ``cmd/shoot-request``; subscribes ``cmd/shoot`` (to learn the shot id),
``shot/*/ready``, ``shot/*/result`` and ``sync/*``. Exit 0: every expected frame stored;
3: some missing; 1: the shot failed.
"""

from __future__ import annotations

import secrets
import sys
import threading
import time
from dataclasses import dataclass

from nodes.runtime import Node, NodeOptions
from protocol.messages import ClockReport, Result, Shoot, ShootRequest, ShotReady, Status

EXIT_OK, EXIT_FAILED, EXIT_MISSING = 0, 1, 3
REFUSED_PREFIX = "refused-"


@dataclass(frozen=True, kw_only=True)
class ShootConfig(NodeOptions):
    """``freezeframe shoot``."""

    timeout_s: float = 60.0
    wait_cameras: int = 0            # first wait until this many cameras are synchronised
    clock_method: str | None = None  # filtered | single (the benchmarks' baseline); None: the cameras' default
    capture: str | None = None       # still | stream | clip; None: the cameras' own --capture
    clip_before_s: float = 1.0       # clip: seconds before the trigger
    clip_after_s: float = 1.0        # clip: seconds after it (the host's deadline grows by this)


def capture_settings(capture: str | None, clip_before_s: float = 1.0, clip_after_s: float = 1.0) -> dict:
    """The shot settings that ask every camera for ``capture`` (clip: with its window); {} for None."""
    if capture is None:
        return {}
    if capture != "clip":
        return {"capture_mode": capture}
    return {"capture_mode": "clip", "clip_before_s": float(clip_before_s), "clip_after_s": float(clip_after_s)}


class RigClient:
    """Asks a running rig for shots (used by ``shoot``, ``demo`` and the benchmarks)."""

    def __init__(self, node: Node):
        self.node = node
        self.synced: dict[str, ClockReport] = {}
        self.shoots: dict[str, Shoot] = {}       # request_id -> Shoot
        self.ready: dict[str, ShotReady] = {}    # shot -> ShotReady
        self.results: dict[str, Result] = {}     # shot -> Result
        self.refusals: dict[str, str] = {}       # request_id -> why the host refused the shot
        self.cond = threading.Condition()
        node.subscribe(node.keys.sync_all, self._on(lambda m: self.synced.__setitem__(m.cam, m)), ClockReport)
        node.subscribe(node.keys.shoot, self._on(lambda m: self.shoots.__setitem__(m.request_id, m)), Shoot)
        node.subscribe(node.keys.ready_all, self._on(lambda m: self.ready.__setitem__(m.shot, m)), ShotReady)
        node.subscribe(node.keys.result_all, self._on(lambda m: self.results.__setitem__(m.shot, m)), Result)
        node.subscribe(node.keys.status_all, self._on(self._on_status), Status)

    def _on(self, store):
        def handler(msg, key):
            with self.cond:
                store(msg)
                self.cond.notify_all()
        return handler

    def _on_status(self, msg: Status) -> None:
        # The host answers a shot it cannot take on shot/refused-<request_id>/status.
        if msg.error and msg.shot.startswith(REFUSED_PREFIX):
            self.refusals[msg.shot[len(REFUSED_PREFIX):]] = msg.message

    def _wait(self, predicate, timeout_s: float):
        until = time.monotonic() + timeout_s
        with self.cond:
            while not predicate():
                left = until - time.monotonic()
                if left <= 0 or self.node.stopping.is_set():
                    return None
                self.cond.wait(min(left, 0.2))
            return predicate()

    def wait_synced(self, count: int, timeout_s: float) -> bool:
        """Wait until ``count`` live cameras have reported a clock estimate."""
        def enough():
            return len(self.synced) >= count and len(set(self.synced) & set(self.node.alive("camera"))) >= count
        return bool(self._wait(lambda: len(self.synced) >= count, timeout_s)) and enough()

    def request(self, settings: dict | None = None) -> str:
        request_id = secrets.token_hex(6)
        self.node.publish(self.node.keys.shoot_request, ShootRequest(self.node.id, request_id, settings or {}))
        return request_id

    def wait_shot(self, request_id: str, timeout_s: float) -> Shoot | None:
        """The host's Shoot for our request; None when it refused (see ``refusals``) or never answered."""
        got = self._wait(lambda: self.shoots.get(request_id) or self.refusals.get(request_id), timeout_s)
        return got if isinstance(got, Shoot) else None

    def wait_ready(self, shot: str, timeout_s: float) -> ShotReady | None:
        return self._wait(lambda: self.ready.get(shot), timeout_s)

    def wait_result(self, shot: str, timeout_s: float) -> Result | None:
        return self._wait(lambda: self.results.get(shot), timeout_s)


def main(config: ShootConfig) -> int:
    with Node(config, "tool", config.node_id or f"shoot-{secrets.token_hex(4)}") as node:
        rig = RigClient(node)
        time.sleep(0.3)  # let the subscriptions reach the router before asking
        if config.wait_cameras and not rig.wait_synced(config.wait_cameras, config.timeout_s):
            print(f"freezeframe shoot: error: only {len(rig.synced)} of {config.wait_cameras} cameras synchronised "
                  f"within {config.timeout_s:.0f} s", file=sys.stderr, flush=True)
            return EXIT_FAILED
        settings = {"clock_method": config.clock_method} if config.clock_method else {}
        settings.update(capture_settings(config.capture, config.clip_before_s, config.clip_after_s))
        request_id = rig.request(settings)
        shoot = rig.wait_shot(request_id, 5.0)
        if shoot is None and request_id in rig.refusals:
            print(f"freezeframe shoot: error: the host refused the shot: {rig.refusals[request_id]}", file=sys.stderr, flush=True)
            return EXIT_FAILED
        if shoot is None:
            print("freezeframe shoot: error: no host answered in 5 s (is `freezeframe host` running on this rig, "
                  "with at least one synchronised camera?)", file=sys.stderr, flush=True)
            return EXIT_FAILED
        print(f"shot {shoot.shot}: {len(shoot.expected)} cameras, capture in "
              f"{max(0, shoot.capture_at_ns - time.time_ns()) / 1e6:.0f} ms", flush=True)
        ready = rig.wait_ready(shoot.shot, (shoot.deadline_ns - time.time_ns()) / 1e9 + config.timeout_s)
        if ready is None:
            print(f"freezeframe shoot: error: shot {shoot.shot} not ready within {config.timeout_s:.0f} s", file=sys.stderr, flush=True)
            return EXIT_FAILED
        print(f"shot {ready.shot}")
        print(f"folder {ready.shot_dir}")
        print(f"delivered {len(ready.delivered)}: {' '.join(ready.delivered)}")
        if ready.missing:
            print(f"missing {len(ready.missing)}: {' '.join(ready.missing)}", flush=True)
            return EXIT_MISSING if ready.delivered else EXIT_FAILED
        return EXIT_OK
