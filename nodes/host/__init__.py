"""``freezeframe host``: Zenoh router, clock server, trigger, shot store, work distribution.

Publishes ``cmd/shoot``, ``shot/<s>/ack/<cam>``, ``shot/<s>/ready``, ``work/texture/<w>``,
``shot/<s>/status``; subscribes ``cmd/shoot-request``, ``shot/*/frame/*``, ``shot/*/texture/*``,
``shot/*/depth/*`` (stored by ``work.store_depth``), ``sync/*``, ``preview/*``, ``shot/*/clip/*`` (``clips``); answers ``clock``, ``store/**`` and ``store-list`` (``console``); watches
``alive/**``.

``host.Host`` is the state machine, ``shots`` the per-shot state and its ``shot.json``,
``work`` the texture jobs and the depth's store, ``recovery`` what a restart picks up again, ``console`` the store's listing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from nodes.host.clips import ClipStore
from nodes.host.console import on_store_list
from nodes.host.host import Host
from nodes.host.previews import label_thumbnail
from nodes.host.recovery import resume
from nodes.host.shots import ShotState
from nodes.host.work import store_depth
from nodes.runtime import Node, NodeOptions, listen_endpoints
from protocol.messages import ClockReport, Depth, Preview, ShootRequest, Status, TextureMsg

__all__ = ["Host", "HostConfig", "ShotState", "label_thumbnail", "main"]


@dataclass(frozen=True, kw_only=True)
class HostConfig(NodeOptions):
    """``freezeframe host`` (nodes/commands/rig.py has each option's help)."""

    mode: str = "router"
    allowance_ms: float = 100.0       # trigger allowance on top of the largest delay (paper: 100)
    frame_timeout_s: float = 8.0      # frames later than capture + this are missing
    shots: int = 0                    # fire this many shots by itself
    interval: float = 5.0             # seconds between those shots
    wait_cameras: int = 1
    first_shot_after_s: float = 1.0
    forget_s: float = 600.0           # a camera offline longer than this is no longer expected
    keep: int = 0                     # keep only the newest N shots (0 = all)
    min_free_mb: float = 200.0        # refuse new shots and frames below this free space
    sim_truth: bool = False           # write truth/ for frames from simulated cameras


def main(config: HostConfig) -> int:
    with Node(config, "host", config.node_id or "host") as node:
        host = Host(node, config)
        keys = node.keys
        node.queryable(keys.clock, host.on_clock_query)
        node.queryable(keys.store_all, host.on_store_query)
        node.queryable(keys.store_list, lambda query: on_store_list(host, query))
        node.watch_liveliness(f"{keys.root}/alive/**", host.on_alive)
        node.subscribe(keys.shoot_request, host.on_shoot_request, ShootRequest)
        node.subscribe(keys.frame_all, host.on_frame, raw=True)
        node.subscribe(keys.clip_all, ClipStore(host).on_clip, raw=True)
        node.subscribe(keys.texture_all, host.on_texture, TextureMsg)
        node.subscribe(keys.depth_all, lambda msg, key: store_depth(host, msg, key), Depth)
        node.subscribe(keys.sync_all, host.on_sync_report, ClockReport)
        node.subscribe(keys.preview_all, host.on_preview, Preview)
        node.subscribe(keys.status_all, host.on_status, Status)
        resume(host)
        print(f"freezeframe host: rig {config.rig}, data {node.data_dir}, listening on "
              f"{', '.join(listen_endpoints(config)) or 'tcp/0.0.0.0:7447'}", flush=True)
        try:
            fired = 0
            next_at = time.monotonic() + config.first_shot_after_s
            while not node.stopping.is_set():
                if fired < config.shots and time.monotonic() >= next_at:
                    if len(host.cameras) >= config.wait_cameras and all(c in host.sync for c in host.cameras):
                        if host.shoot() is not None:
                            fired += 1
                        next_at = time.monotonic() + config.interval
                node.wait(0.05)
        finally:
            host.close()
        return 0
