"""``freezeframe shoot``: ask the host for a shot and wait until it is ready.

Publishes ``cmd/shoot-request``; subscribes ``cmd/shoot`` (to learn the shot id) and
``shot/*/ready``. Exit 0: every expected frame stored; 3: some missing; 1: the shot failed.
"""

from __future__ import annotations

import argparse
import queue
import secrets
import time

from nodes.runtime import Node
from protocol.messages import Shoot, ShootRequest, ShotReady

EXIT_OK, EXIT_FAILED, EXIT_MISSING = 0, 1, 3


def main(args: argparse.Namespace) -> int:
    request_id = secrets.token_hex(6)
    events: queue.Queue = queue.Queue()
    with Node(args, "tool", args.node_id or f"shoot-{request_id}") as node:
        node.subscribe(node.keys.shoot, lambda m, k: events.put(("shoot", m)), Shoot)
        node.subscribe(node.keys.ready_all, lambda m, k: events.put(("ready", m)), ShotReady)
        time.sleep(0.3)  # let the subscriptions reach the router before asking
        settings = {}
        if args.clock_method:
            settings["clock_method"] = args.clock_method
        node.publish(node.keys.shoot_request, ShootRequest(node.id, request_id, settings))
        shot = None
        deadline = time.monotonic() + args.timeout_s
        while time.monotonic() < deadline and not node.stopping.is_set():
            try:
                kind, msg = events.get(timeout=0.2)
            except queue.Empty:
                if shot is None and time.monotonic() > deadline - args.timeout_s + 5.0:
                    print("freezeframe shoot: error: no host answered in 5 s (is `freezeframe host` running on this "
                          "rig, with at least one camera?)", flush=True)
                    return EXIT_FAILED
                continue
            if kind == "shoot" and msg.request_id == request_id:
                shot = msg.shot
                print(f"shot {shot}: {len(msg.expected)} cameras, capture in "
                      f"{(msg.capture_at_ns - time.time_ns()) / 1e6:.0f} ms", flush=True)
            elif kind == "ready" and shot is not None and msg.shot == shot:
                print(f"shot {shot}")
                print(f"folder {msg.shot_dir}")
                print(f"delivered {len(msg.delivered)}: {' '.join(msg.delivered)}")
                if msg.missing:
                    print(f"missing {len(msg.missing)}: {' '.join(msg.missing)}", flush=True)
                    return EXIT_MISSING if msg.delivered else EXIT_FAILED
                return EXIT_OK
        print(f"freezeframe shoot: error: shot {shot or '(none)'} not ready within {args.timeout_s:.0f} s", flush=True)
        return EXIT_FAILED
