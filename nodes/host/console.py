"""The host's answers for the operator console: the store's listing (``store-list`` queryable).

``store/**`` answers one file per query and refuses wildcards; the console needs the shots
themselves: ``store_listing`` lists the newest shot folders with their state, files and report
figures (stage seconds, sync spread), within the message's size limit.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.shotdir import ShotDir, shots_root
from protocol.errors import ProtocolError
from protocol.ids import ID_RE
from protocol.messages import (
    MAX_LISTED_SHOTS,
    StoreListing,
    StoreListRequest,
    decode,
    encode,
)

MAX_FILES_LISTED = 512      # a shot's files beyond this are not listed (a shot of 100 cameras has ~500)


def shot_entry(folder: ShotDir) -> dict:
    """One shot of the listing: ``{shot, status, triggered_ns, delivered, missing, files, renders, report}``.

    ``status``: capturing | ready (frames in, processing) | rendered (its video exists);
    ``report``: ``{stages_s, total_s, sync_spread_ms}`` where report.json and the frames' evidence
    have them (``sync_spread_ms``: max - min of the frames' exposure instants on the host clock, ms).
    """
    info = folder.read_shot({}) or {}
    report = folder.read_report({}) or {}
    instants = [t.get("frame_host_ns") for t in (info.get("timing") or {}).values()
                if isinstance(t.get("frame_host_ns"), int)]
    files = folder.store_files()[:MAX_FILES_LISTED]
    status = "rendered" if folder.video.exists() else info.get("status", "unknown")
    return {
        "shot": folder.shot, "status": status,
        "triggered_ns": int((info.get("trigger") or {}).get("triggered_ns") or 0),
        "delivered": list(info.get("delivered", [])), "missing": list(info.get("missing", [])),
        "files": files, "renders": folder.render_ids(),
        "report": {"stages_s": report.get("stages_s", {}), "total_s": report.get("total_s"),
                   "sync_spread_ms": (max(instants) - min(instants)) / 1e6 if len(instants) > 1 else None},
    }


def store_listing(data_dir: Path, node_id: str, limit: int) -> StoreListing:
    """The newest ``limit`` shots of ``data_dir`` (shot ids sort by time), as a ``StoreListing``."""
    root = shots_root(data_dir)
    shots = sorted((p for p in root.iterdir() if p.is_dir() and ID_RE.fullmatch(p.name)), reverse=True) \
        if root.is_dir() else []
    entries = [shot_entry(ShotDir(p)) for p in shots[:min(limit, MAX_LISTED_SHOTS)]]
    listing = StoreListing(node_id, entries, len(shots))
    while listing.shots:  # within the message's size limit: the oldest entries go first
        try:
            encode(listing)
            break
        except ProtocolError:
            listing.shots.pop()
    return listing


def on_store_list(host, query) -> None:
    """Answer a ``store-list`` query (its payload a ``StoreListRequest``; none = the default limit)."""
    try:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        req = decode(payload, StoreListRequest) if payload else StoreListRequest(host.node.id)
    except ProtocolError as exc:
        host.node.counters["bad_store_queries"] += 1
        host.node.log.warning("store listing query refused: %s", exc)
        return
    query.reply(query.key_expr, encode(store_listing(host.node.data_dir, host.node.id, req.limit)))
