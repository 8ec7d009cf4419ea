"""Opening a node's Rerun recording stream from its ``--rerun`` option (logging itself: ``viz``)."""

from __future__ import annotations

from pathlib import Path

from nodes.runtime.options import DEFAULT_RIG
from nodes.runtime.errors import NodeStartError

DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"


def parse_rerun_option(values) -> tuple[str, str | None]:
    """``off`` | ``save PATH`` | ``connect [URL]`` | ``spawn`` -> (mode, argument)."""
    values = list(values or ())
    if not values:
        return "off", None
    mode, rest = values[0], values[1:]
    if mode == "off" and not rest:
        return "off", None
    if mode == "spawn" and not rest:
        return "spawn", None
    if mode == "save" and len(rest) == 1:
        return "save", rest[0]
    if mode == "connect" and len(rest) <= 1:
        return "connect", rest[0] if rest else DEFAULT_CONNECT_URL
    raise ValueError(f"--rerun {' '.join(values)}: expected off, save PATH, connect [URL] or spawn")


def open_rerun(config, node_id: str):
    """A Rerun recording stream for this node per ``config.rerun``, or None when off.

    ``config`` has ``rerun``, ``recording_id`` and ``rig`` (a ``NodeOptions``, or an offline
    command's config). All nodes of a rig session use one recording id so their data land in one view.
    """
    mode, arg = parse_rerun_option(getattr(config, "rerun", ("off",)))
    recording_id = getattr(config, "recording_id", None) or f"freezeframe-{getattr(config, 'rig', DEFAULT_RIG)}"
    return open_rerun_stream(mode, arg, recording_id)


def open_rerun_stream(mode: str, arg: str | None, recording_id: str):
    """A ``rerun.RecordingStream`` sending to ``mode`` (save PATH, connect URL, spawn), None for off."""
    if mode == "off":
        return None
    try:
        import rerun as rr  # only nodes that log import it
    except ImportError:
        raise NodeStartError("--rerun needs rerun-sdk, which the light install leaves out: "
                             "pip install 'freezeframe[server]' or run this node with --rerun off") from None
    rec = rr.RecordingStream("freezeframe", recording_id=recording_id)
    if mode == "save":
        Path(arg).parent.mkdir(parents=True, exist_ok=True)
        rec.save(arg)
    elif mode == "connect":
        rec.connect_grpc(arg)
    elif mode == "spawn":
        rec.spawn()
    return rec
