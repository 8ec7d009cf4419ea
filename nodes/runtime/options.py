"""The options every node shares, as a frozen dataclass (the CLI layer builds it; tests construct it)."""

from __future__ import annotations

import os
from dataclasses import dataclass

DEFAULT_PORT = 7447
DEFAULT_RIG = "rig"
DEFAULT_DATA = "./freezeframe-data"


@dataclass(frozen=True, kw_only=True)
class NodeOptions:
    """Zenoh, identity, data folder and Rerun options of a node (``add_node_args``).

    A node command's config subclasses this and adds its own fields, so ``Node(config, role)``
    takes any node's config.
    """

    rig: str = DEFAULT_RIG
    mode: str = "client"  # peer | client | router
    listen: tuple[str, ...] = ()  # Zenoh endpoints, e.g. tcp/0.0.0.0:7447
    connect: tuple[str, ...] = ()
    multicast: str = "off"  # on | off
    zenoh_config: str | None = None  # a JSON5 file (TLS, access control)
    node_id: str | None = None  # default: <role>-<host name>
    data: str = DEFAULT_DATA
    rerun: tuple[str, ...] = ("off",)  # off | save PATH | connect [URL] | spawn
    recording_id: str | None = None

    @staticmethod
    def env_rig() -> str:
        return os.environ.get("FREEZEFRAME_RIG", DEFAULT_RIG)
