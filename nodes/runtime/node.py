"""A running node: its Zenoh session from the config, liveliness, shutdown, messaging and status.

Every node runs inside ``with Node(config, role) as node:`` (``config`` a ``NodeOptions``). The
node owns its Zenoh session, declares its liveliness token ``ff/<rig>/alive/<role>/<id>``, turns
SIGINT/SIGTERM into ``node.stopping``, and on exit undeclares everything it declared before
closing the session (zenoh-python can hang at exit otherwise).
"""

from __future__ import annotations

import json
import logging
import signal
import threading
from collections import Counter
from pathlib import Path
from typing import Callable

import zenoh

from nodes.runtime.errors import NodeStartError
from nodes.runtime.options import DEFAULT_PORT, NodeOptions, default_node_id
from nodes.runtime.rerun import open_rerun
from protocol.errors import ProtocolError
from protocol.ids import check_id
from protocol.keys import Keys
from protocol.messages import Status, decode, encode


def zenoh_config(config: NodeOptions) -> zenoh.Config:
    """A Zenoh config from the node options.

    With ``--zenoh-config FILE`` the file is the starting point: its endpoints (e.g. ``tls/...``
    from ``freezeframe security init``) stay unless ``--listen`` / ``--connect`` are given, which
    replace them; the role's default endpoints apply only when neither the file nor the options
    name any.
    """
    if config.zenoh_config:
        try:
            conf = zenoh.Config.from_file(config.zenoh_config)
        except Exception as exc:  # zenoh raises ZError with the parser's message
            reason = str(exc).split(" at /")[0]
            raise NodeStartError(f"cannot read Zenoh config {config.zenoh_config}: {reason}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(config.mode))
    listen = list(config.listen)
    connect = list(config.connect)
    defaults = zenoh.Config()  # Zenoh's own default endpoints do not count as the file's
    file_listen = _config_list(conf, "listen/endpoints") if conf.get_json("listen") != defaults.get_json("listen") else []
    file_connect = _config_list(conf, "connect/endpoints") if conf.get_json("connect") != defaults.get_json("connect") else []
    if (config.mode != "router" and not connect and not listen and not file_connect and not file_listen
            and config.multicast == "off"):
        connect = [f"tcp/127.0.0.1:{DEFAULT_PORT}"]
    if config.mode == "router" and not listen and not file_listen:
        listen = [f"tcp/0.0.0.0:{DEFAULT_PORT}"]
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "true" if config.multicast == "on" else "false")
    if config.mode == "client":
        # At start, fail after 3 s with a clear message; once connected, a client whose router goes
        # away keeps trying to reach it again (a restarted host is found by itself).
        conf.insert_json5("connect/timeout_ms", json.dumps({"client": 3000}))
        conf.insert_json5("connect/exit_on_failure", json.dumps({"client": True}))
    return conf


def listen_endpoints(config: NodeOptions) -> list[str]:
    """The endpoints this node listens on, as its Zenoh config says (for messages to the user)."""
    return [str(e) for e in _config_list(zenoh_config(config), "listen/endpoints")]


def _config_list(conf: zenoh.Config, key: str) -> list:
    """A list-valued config entry (a mode-keyed map counts when it holds any endpoint)."""
    try:
        value = json.loads(conf.get_json(key))
    except Exception:  # an absent key
        return []
    if isinstance(value, dict):
        return [e for v in value.values() if isinstance(v, list) for e in v]
    return value if isinstance(value, list) else []


def open_session(config: NodeOptions) -> zenoh.Session:
    conf = zenoh_config(config)
    try:
        return zenoh.open(conf)
    except Exception as exc:  # zenoh.ZError
        reason = str(exc).split(" at /")[0]  # drop the Rust source location
        if config.mode == "router":
            where = ", ".join(_config_list(conf, "listen/endpoints")) or "port 7447"
            raise NodeStartError(f"cannot start the Zenoh router on {where}: {reason}") from None
        target = ", ".join(_config_list(conf, "connect/endpoints")) or f"tcp/127.0.0.1:{DEFAULT_PORT}"
        hint = (f" With --zenoh-config {config.zenoh_config}: check that the host runs with its TLS config, "
                "that this file's CA and user/password match it (freezeframe security init)"
                if config.zenoh_config else "")
        raise NodeStartError(
            f"cannot reach the rig's router at {target}: {reason}. Start `freezeframe host` there, or pass "
            f"--connect tcp/<host-ip>:7447.{hint}"
        ) from None


class Node:
    """A running node: session, liveliness, stop event, counters, status and Rerun."""

    def __init__(self, config: NodeOptions, role: str, node_id: str | None = None):
        self.config = config
        self.role = role
        self.id = check_id(node_id or config.node_id or f"{role}-{default_node_id()}", "node id")
        self.keys = Keys(config.rig)
        self.data_dir = Path(config.data).resolve()
        self.log = logging.getLogger(f"{role}.{self.id}")
        self.stopping = threading.Event()
        self.counters: Counter[str] = Counter()
        self.session: zenoh.Session | None = None
        self._declared: list = []
        self._token = None
        self.rr = None  # a rerun.RecordingStream when --rerun is on

    # -- lifecycle ----------------------------------------------------------------------
    def __enter__(self) -> "Node":
        self.session = open_session(self.config)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._on_signal)
        self.rr = open_rerun(self.config, self.id)
        self.log.info("%s %s up on rig %s (mode %s)", self.role, self.id, self.config.rig, self.config.mode)
        return self

    def _on_signal(self, signum, frame) -> None:
        self.log.info("signal %s: stopping", signal.Signals(signum).name)
        self.stopping.set()

    def __exit__(self, *exc) -> None:
        self.stopping.set()
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception as e:  # already gone with the session
                self.log.debug("undeclare: %s", e)
        self._declared.clear()
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception as e:
                self.log.debug("token undeclare: %s", e)
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.rr is not None:
            try:
                self.rr.flush()
            except Exception as e:
                self.log.debug("rerun flush: %s", e)
        self.log.info("%s %s stopped", self.role, self.id)

    def announce(self) -> None:
        """Declare this node's liveliness token (once).

        Called after the node's subscriptions are declared (``wait`` does it), so that whoever
        reacts to the token's appearance (the host handing out work) reaches a node that listens.
        """
        if self._token is None and self.session is not None:
            self._token = self.session.liveliness().declare_token(self.keys.alive(self.role, self.id))

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the node is asked to stop (or the timeout passes). True if stopping.

        The first call announces the node (liveliness token)."""
        self.announce()
        return self.stopping.wait(timeout_s)

    # -- messaging ----------------------------------------------------------------------
    def serve(self, work: Callable[[], None], name: str, join_timeout_s: float = 30.0) -> None:
        """Run ``work`` on a thread until the node is asked to stop (announcing the node first)."""
        thread = threading.Thread(target=work, name=name, daemon=True)
        thread.start()
        while not self.wait(0.2):
            pass
        thread.join(timeout=join_timeout_s)

    def track(self, entity):
        self._declared.append(entity)
        return entity

    def subscribe(self, key: str, on_message: Callable, expected=None, raw: bool = False):
        """Subscribe to ``key``; ``on_message(msg, key)`` gets decoded, validated messages.

        A bad message is logged, counted in ``counters['bad:<type>']`` and dropped; the node
        keeps running. An exception in the handler is logged and counted too.
        """

        def callback(sample: zenoh.Sample) -> None:
            key_str = str(sample.key_expr)
            payload = sample.payload.to_bytes()
            if raw:
                msg = payload
            else:
                try:
                    msg = decode(payload, expected)
                except ProtocolError as exc:
                    self.counters["bad_messages"] += 1
                    self.log.warning("bad message on %s (%d bytes): %s", key_str, len(payload), exc)
                    return
            try:
                on_message(msg, key_str)
            except Exception:
                self.counters["handler_errors"] += 1
                self.log.exception("handler for %s failed", key_str)

        return self.track(self.session.declare_subscriber(key, callback))

    def queryable(self, key: str, on_query: Callable):
        return self.track(self.session.declare_queryable(key, on_query))

    def watch_liveliness(self, key: str, on_change: Callable[[str, bool], None]):
        """``on_change(key, alive)`` for every token under ``key`` (with history)."""

        def callback(sample: zenoh.Sample) -> None:
            try:
                on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self.log.exception("liveliness handler failed")

        return self.track(self.session.liveliness().declare_subscriber(key, callback, history=True))

    def alive(self, role: str = "*") -> list[str]:
        """Ids of the live nodes of ``role``."""
        ids = []
        for reply in self.session.liveliness().get(self.keys.alive_all(role), timeout=1.0):
            if reply.ok is not None:
                ids.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return ids

    def publish(self, key: str, msg) -> None:
        # Block rather than drop when the link's queue is full: frames, acks and results must arrive
        # (Zenoh's default for put drops under congestion).
        payload = encode(msg)
        session = self.session
        if session is None:  # closed: the node is stopping
            return
        try:
            session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        except Exception as exc:  # zenoh.ZError once the session closes under a background thread
            if self.stopping.is_set():
                self.log.debug("not published while stopping: %s (%s)", key, exc)
                return
            raise

    def status(self, shot: str, stage: str, done: int = 0, total: int = 0, message: str = "", error: bool = False) -> None:
        """Publish ``shot/<shot>/status``; errors also go to the log naming node and shot."""
        if error:
            self.log.error("shot %s, %s: %s", shot, stage, message)
        self.publish(self.keys.status(shot), Status(shot, self.id, stage, done, total, message, error))

    def fetch_store(self, shot: str, relpath: str, timeout_s: float = 10.0) -> bytes | None:
        """A file the host stored for ``shot`` (``store/<shot>/<relpath>``), or None."""
        for reply in self.session.get(self.keys.store(shot, relpath), timeout=timeout_s):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None
