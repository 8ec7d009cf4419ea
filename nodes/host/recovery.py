"""The host after a restart, or a worker after one: finish what was left unfinished.

``resume`` drops half-written files and picks up the shots an earlier run left capturing or
unprocessed; ``reannounce_for`` announces recent shots again to a geometry worker or renderer
that (re)joined and lacks its output.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from nodes.host.shots import ShotState
from pipeline.shotdir import read_json, remove_partial_files, shots_root
from protocol.constants import LIVELINESS_SETTLE_NS, NS_PER_S, RESUME_GRACE_NS
from protocol.errors import ProtocolError
from protocol.messages import GeometryMsg, ShotReady

# role -> the ShotDir path of what it makes
REANNOUNCE_FOR = {"geometry": "geometry_json", "renderer": "video"}


def _has_output(s: ShotState, role: str) -> bool:
    return getattr(s.folder, REANNOUNCE_FOR[role]).exists()


def reannounce_for(host, role: str, node_id: str) -> None:
    """A geometry worker or renderer (re)joined (host lock held): announce again this run's recent
    ready shots that still lack its output, so a worker killed mid-shot and restarted finishes them.

    A renderer also gets the stored geometry again (it keeps geometry in memory only); the
    textures it reads from the shot folder.
    """
    recent = time.monotonic() - host.config.forget_s
    todo = [s for s in host.shots.values()
            if s.ready and s.ready_mono_s >= recent and s.delivered and not _has_output(s, role)]
    if todo:
        threading.Thread(target=reannounce, args=(host, todo, f"{role} {node_id} joined", role == "renderer"),
                         daemon=True).start()


def reannounce(host, shots: list[ShotState], why: str, with_geometry: bool) -> None:
    from viewsynth.scene import ShotGeometry

    node = host.node
    time.sleep(LIVELINESS_SETTLE_NS / NS_PER_S)  # let the newcomer's subscriptions reach the router
    for s in shots:
        node.log.info("%s: shot %s announced again", why, s.shot)
        with host.lock:
            missing, delivered = s.missing(), sorted(s.delivered)
        node.publish(node.keys.ready(s.shot), ShotReady(s.shot, str(s.dir), delivered, missing, s.capture_at_ns))
        if with_geometry and s.folder.geometry_json.exists():
            try:
                g = ShotGeometry.load(s.dir)
                node.publish(node.keys.geometry(s.shot), GeometryMsg(
                    s.shot, node.id, g.to_dict(), g.points.astype(np.float32), g.colors.astype(np.uint8),
                    g.labels.astype(np.int8)))
            except (OSError, ValueError, KeyError, ProtocolError) as exc:
                node.log.warning("shot %s: stored geometry not sent again: %s", s.shot, exc)


def resume(host, newest: int = 20) -> list[str]:
    """After a restart: drop half-written files, and finish what an earlier run left unfinished.

    A shot left capturing gets its deadline again, at least RESUME_GRACE_NS from now, so that
    cameras reconnecting to this host can deliver the frames they still hold. A ready shot of
    the last ``--forget-s`` seconds whose textures, geometry or video are not all stored has
    its texture jobs handed out again and is announced ready again (a worker that has done its
    part ignores that). Only the ``newest`` shot folders are looked at. Returns the shots resumed
    capturing.
    """
    node = host.node
    removed = remove_partial_files(node.data_dir)
    if removed:
        node.log.warning("removed %d half-written file(s) of an earlier run", len(removed))
    root = shots_root(node.data_dir)
    resumed, again = [], []
    dirs = sorted((p for p in root.iterdir() if p.is_dir()), reverse=True)[:newest] if root.is_dir() else []
    for d in dirs:
        try:
            info = read_json(d / "shot.json") or {}
        except ValueError as exc:
            node.log.warning("shot %s: shot.json unreadable, not resumed: %s", d.name, exc)
            continue
        triggered_ns = (info.get("trigger") or {}).get("triggered_ns", 0)
        if info.get("status") in ("ready", "done") and info.get("delivered") \
                and host.clock() - triggered_ns <= host.config.forget_s * NS_PER_S:
            with host.lock:
                s = host.known_shot(d.name)
                if s is None:
                    continue
                s.ready_mono_s = time.monotonic()
                host.work.assign_shot(s)  # counts the textures written while this host was down
                textures_left = [c for c in s.delivered if c not in s.textures_done]
            if textures_left or not all(_has_output(s, role) for role in REANNOUNCE_FOR):
                again.append(s)
            continue
        if info.get("status") != "capturing":
            continue
        with host.lock:
            s = host.known_shot(d.name)
            if s is None or s.ready:
                continue
            s.deadline_ns = max(s.deadline_ns, host.clock() + RESUME_GRACE_NS)
        resumed.append(s.shot)
        node.log.warning("shot %s of an earlier run resumed: %d/%d frames stored, waiting %.0f s more",
                         s.shot, len(s.delivered), len(s.expected), (s.deadline_ns - host.clock()) / 1e9)
        threading.Thread(target=host.deadline_watch, args=(s,), daemon=True).start()
    if again:
        node.log.warning("shots of an earlier run not processed to the end, announced again: %s",
                         ", ".join(x.shot for x in again))
        threading.Thread(target=reannounce, args=(host, again, "host restarted", False), daemon=True).start()
    return resumed
