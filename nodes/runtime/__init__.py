"""The node runtime: what every process of the rig shares.

- ``options``: the shared node options (``add_node_args``, ``NodeOptions``)
- ``node``: ``Node`` (Zenoh session from the config, liveliness, shutdown, publish/subscribe, status)
- ``clocksync``: ``HostClockSync``, the clock client of the camera and the web gateway
- ``rerun``, ``viz``, ``blueprint``: opening a recording stream, Rerun logging, the one blueprint
- ``procs``: starting and stopping groups of rig processes (demo, benchmarks, tests)
- ``worker``: ``JobLoop``, the one worker loop of geometry, texture and renderer, and their shot-folder access

The names below are re-exported for the modules that import them from here.
"""

from nodes.runtime.errors import NodeStartError
from nodes.runtime.node import (
    Node,
    listen_endpoints,
    open_session,
    zenoh_config,
)
from nodes.runtime.options import (
    DEFAULT_DATA,
    DEFAULT_PORT,
    DEFAULT_RIG,
    NodeOptions,
    add_node_args,
    add_rerun_args,
    default_node_id,
)
from nodes.runtime.rerun import open_rerun, open_rerun_stream, parse_rerun_option

__all__ = [
    "DEFAULT_DATA", "DEFAULT_PORT", "DEFAULT_RIG", "Node", "NodeOptions", "NodeStartError", "add_node_args",
    "add_rerun_args", "default_node_id", "listen_endpoints",
    "open_rerun", "open_rerun_stream", "open_session", "parse_rerun_option", "zenoh_config",
]
