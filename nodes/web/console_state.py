"""The console's picture of the rig: camera tiles and the shot in progress, as pure steps on plain state.

The console (``nodes/web/console.py``) feeds these from the rig's messages (liveliness, ``sync/*``,
``preview/*``, ``settings/*``, ``cmd/shoot``, ``shot/*/status|ready|result``) and sends
``tile_dict`` / ``ShotProgress.to_dict`` to its pages as ``console_state``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from protocol.constants import NS_PER_MS
from protocol.messages import CameraSettingsReply, ClockReport, Shoot, ShotReady, Status

SHOT_STALE_S = 600.0        # a shot with no result this long after its trigger no longer counts as running
TILE_STATES = ("syncing", "ready", "capturing", "uploading", "missing")


@dataclass
class Tile:
    """What the console knows of one camera of the rig."""

    cam: str
    alive: bool = False
    last_seen_mono: float = 0.0              # time.monotonic() of its last message or liveliness change
    sync: ClockReport | None = None
    preview: bytes = b""                      # the latest thumbnail, JPEG
    preview_count: int = 0
    settings: CameraSettingsReply | None = None   # its last answer to cmd/camera-settings


@dataclass
class ShotProgress:
    """The shot the console asked for (or saw), stage by stage."""

    shot: str = ""
    request_id: str = ""
    state: str = "idle"                       # idle | requested | capturing | processing | done | failed
    started_mono: float = 0.0
    capture_at_ns: int = 0                    # host clock
    expected: list[str] = field(default_factory=list)
    stored: list[str] = field(default_factory=list)
    frames: tuple[int, int] = (0, 0)          # stored, expected
    geometry: str = ""                        # "" | running | done
    textures: tuple[int, int] = (0, 0)
    rendering: tuple[int, int] = (0, 0)       # frames rendered, of
    missing: list[str] = field(default_factory=list)
    video_url: str = ""
    message: str = ""
    errors: list[str] = field(default_factory=list)

    def running(self, now_mono: float) -> bool:
        return self.state in ("requested", "capturing", "processing") and now_mono - self.started_mono < SHOT_STALE_S

    def to_dict(self) -> dict:
        return {"shot": self.shot, "request_id": self.request_id, "state": self.state,
                "frames": list(self.frames), "geometry": self.geometry, "textures": list(self.textures),
                "rendering": list(self.rendering), "missing": list(self.missing), "video_url": self.video_url,
                "message": self.message, "errors": self.errors[-5:]}


def natural_key(cam: str) -> tuple:
    """Sort key: ``cam2`` before ``cam10``; browser cameras after the others."""
    parts = re.split(r"(\d+)", cam)
    return (cam.startswith("web-"), [int(p) if p.isdigit() else p for p in parts])


def sweep_order(cams: list[str], geometry_order: list[str]) -> list[str]:
    """The cameras in their sweep order: the last shot's geometry order, then the others by ``natural_key``."""
    known = [c for c in geometry_order if c in cams]
    return known + sorted((c for c in cams if c not in known), key=natural_key)


def tile_state(t: Tile, p: ShotProgress, host_now_ns: int | None) -> str:
    """One of TILE_STATES: missing (not live), capturing (before the instant of a shot it is in),
    uploading (after it, frame not stored yet), syncing (no clock report yet), ready."""
    if not t.alive:
        return "missing"
    if p.state == "capturing" and t.cam in p.expected and t.cam not in p.stored:
        if host_now_ns is not None and host_now_ns < p.capture_at_ns:
            return "capturing"
        return "uploading"
    return "ready" if t.sync is not None else "syncing"


def tile_dict(t: Tile, place: int, count: int, p: ShotProgress, host_now_ns: int | None, now_mono: float) -> dict:
    """A tile for the page: id, state, sync figures (ms), last seen (s ago), place in the sweep, settings."""
    sync = t.sync
    settings = t.settings
    return {
        "cam": t.cam, "browser": t.cam.startswith("web-"), "state": tile_state(t, p, host_now_ns),
        "place": place, "of": count, "last_seen_s": round(max(0.0, now_mono - t.last_seen_mono), 1),
        "offset_ms": sync.host_from_local_ns / NS_PER_MS if sync else None,
        "uncertainty_ms": sync.uncertainty_ns / NS_PER_MS if sync else None,
        "delay_ms": sync.delay_ns / NS_PER_MS if sync else None,
        "previews": t.preview_count,
        "settings": None if settings is None else {
            "mode": settings.mode, "locked": settings.locked, "applied": settings.applied,
            "unsupported": settings.unsupported, "current": settings.current, "request_id": settings.request_id},
    }


# -- the shot's stages from the rig's messages ------------------------------------------------

def on_shoot(p: ShotProgress, msg: Shoot) -> bool:
    """A trigger: it is the console's shot when the request ids match (True then)."""
    if not p.request_id or msg.request_id != p.request_id:
        return False
    p.shot, p.state, p.capture_at_ns, p.expected = msg.shot, "capturing", msg.capture_at_ns, list(msg.expected)
    p.frames = (0, len(msg.expected))
    p.message = f"shot {msg.shot}: {len(msg.expected)} cameras triggered"
    return True


def on_status(p: ShotProgress, st: Status) -> None:
    """Advance ``p`` by one ``shot/<s>/status`` of its shot (or the host's refusal of its request)."""
    if p.request_id and st.shot == f"refused-{p.request_id}"[:64]:
        p.state, p.message = "failed", f"the host took no shot: {st.message}"
        p.errors.append(p.message)
        return
    if st.shot != p.shot or not p.shot:
        return
    if st.error:
        p.errors.append(f"{st.node} ({st.stage}): {st.message}")
    if st.stage == "capture":
        p.frames = (st.done, st.total)
        m = re.match(r"frame (\S+) stored", st.message)
        if m and m.group(1) not in p.stored:
            p.stored.append(m.group(1))
    elif st.stage == "ready":
        p.frames = (st.done, st.total)
        p.state = "processing" if p.state in ("capturing", "requested") else p.state
        p.geometry = p.geometry or "running"
    elif st.stage == "geometry":
        p.geometry = "done" if st.total and st.done >= st.total else "running"
    elif st.stage == "render":
        if st.message.startswith("textures"):
            p.textures = (st.done, st.total)
            p.geometry = "done"
        elif st.message.startswith("frame") or st.total:
            p.rendering = (st.done, st.total)
    if st.stage in ("capture", "ready", "geometry", "render") and not st.error:
        p.message = f"{st.stage}: {st.message}"


def on_ready(p: ShotProgress, msg: ShotReady) -> None:
    if msg.shot == p.shot:
        p.missing = list(msg.missing)
        p.stored = sorted(set(p.stored) | set(msg.delivered))
        p.state = "processing" if p.state in ("capturing", "requested") else p.state
        p.message = (f"frames in: {len(msg.delivered)}; missing: {', '.join(msg.missing)}" if msg.missing
                     else f"all {len(msg.delivered)} frames in")
