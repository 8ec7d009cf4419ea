"""The options every node shares: the argparse group (CLI layer) and the frozen config it builds.

``add_node_args`` defines the flags; their dests are the fields of ``NodeOptions``, which every
node command's config subclasses, so ``Node(config, role)`` takes any node's config and tests
construct one directly.
"""

from __future__ import annotations

import argparse
import os
import socket
from dataclasses import dataclass

from protocol.ids import sanitize_id

DEFAULT_PORT = 7447
DEFAULT_RIG = "rig"
DEFAULT_DATA = "./freezeframe-data"


@dataclass(frozen=True, kw_only=True)
class NodeOptions:
    """Zenoh, identity, data folder and Rerun options of a node (``add_node_args``)."""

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


def default_node_id() -> str:
    return sanitize_id(socket.gethostname(), "node")


def add_node_args(parser: argparse.ArgumentParser, default_mode: str = "client", with_id: bool = True) -> None:
    """The options every node shares (Zenoh, identity, data folder, Rerun): ``NodeOptions``' fields."""
    g = parser.add_argument_group("rig and network (Zenoh)")
    g.add_argument("--rig", default=os.environ.get("FREEZEFRAME_RIG", DEFAULT_RIG),
                   help="rig id: the key prefix ff/<rig>/ (env FREEZEFRAME_RIG)")
    g.add_argument("--mode", choices=["peer", "client", "router"], default=default_mode,
                   help=f"Zenoh mode (default {default_mode})")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"Zenoh endpoint to connect to, e.g. tcp/192.168.1.10:{DEFAULT_PORT} (repeatable; "
                        f"default for non-routers: tcp/127.0.0.1:{DEFAULT_PORT})")
    g.add_argument("--multicast", choices=["on", "off"], default="off",
                   help="Zenoh multicast scouting (default off; use --connect on networks that block multicast)")
    g.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file to start from (TLS, access control)")
    if with_id:
        g.add_argument("--id", dest="node_id", default=None, help="node id (default: the host name)")
    parser.add_argument("--data", default=os.environ.get("FREEZEFRAME_DATA", DEFAULT_DATA),
                        help=f"data folder (default {DEFAULT_DATA}, env FREEZEFRAME_DATA)")
    add_rerun_args(parser)


def add_rerun_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rerun", nargs="+", default=["off"], metavar="MODE",
                        help="Rerun sink: off | save PATH | connect [URL] | spawn (default off)")
    parser.add_argument("--recording-id", default=os.environ.get("FREEZEFRAME_RECORDING_ID"),
                        help="Rerun recording id shared by all nodes of a rig session (default freezeframe-<rig>)")
