"""The host's per-shot state, its ``shot.json`` record, and the writer that keeps the file current.

The state lives in memory under the host's lock; ``shot.json`` is derived from it
(``shot_record``) and written atomically by ``ShotRecorder`` outside that lock, changes of a
burst of frames coalesced into one write. Transitions others act on (a new shot, ready) are
written at once, before the host announces them.
"""

from __future__ import annotations

import datetime as dt
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from pipeline.shotdir import ShotDir
from protocol.constants import NS_PER_MS, NS_PER_S
from protocol.errors import ProtocolError
from protocol.ids import check_id
from protocol.messages import ClockReport, decode

RECORD_COALESCE_S = 0.05  # changes within this long after the first go into one write


def new_shot_id(counter: int) -> str:
    return dt.datetime.now(dt.timezone.utc).strftime("%Y%m%d-%H%M%S") + f"-{counter:03d}"


@dataclass
class ShotState:
    shot: str
    dir: Path
    capture_at_ns: int
    deadline_ns: int
    expected: list[str]
    request_id: str = ""
    delivered: dict[str, dict] = field(default_factory=dict)   # cam -> timing evidence
    rejected: dict[str, str] = field(default_factory=dict)     # cam -> reason
    ready: bool = False
    triggered_ns: int = 0
    all_stored_ns: int = 0
    jobs: dict[str, str] = field(default_factory=dict)         # cam -> worker
    textures_done: set[str] = field(default_factory=set)
    offline: list[str] = field(default_factory=list)            # expected but offline at the trigger
    texture_seconds: dict[str, dict] = field(default_factory=dict)  # cam -> {"segmentation": s, "inpainting": s}
    storing: set[str] = field(default_factory=set)                  # frames being written now
    late: list[str] = field(default_factory=list)                   # stored after the shot was announced ready
    ready_mono_s: float = 0.0                                       # time.monotonic() when announced ready
    settings: dict | None = None                                    # the shot request's settings
    extra: dict = field(default_factory=dict)       # keys of a shot.json an earlier run wrote, kept as they were
    version: int = 0                                # changes of the state (under the host's lock)
    written_version: int = -1                       # the version shot.json holds
    write_lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    @property
    def folder(self) -> ShotDir:
        return ShotDir(self.dir)

    def complete(self) -> bool:
        """Every camera that could deliver has delivered."""
        return set(self.expected) - set(self.offline) <= set(self.delivered)

    def missing(self) -> list[str]:
        return sorted(set(self.expected) - set(self.delivered))


def shot_record(s: ShotState, rig: str, sync: dict[str, ClockReport]) -> dict:
    """``shot.json`` of ``s`` (DESIGN.md's keys and docs/ARCHITECTURE.md's additions); ``sync``:
    the cameras' latest clock reports (only the shot's cameras are recorded)."""
    sync_stats = {c: {"host_from_local_ms": r.host_from_local_ns / NS_PER_MS,
                      "uncertainty_ms": r.uncertainty_ns / NS_PER_MS,
                      "delay_ms": r.delay_ns / NS_PER_MS,
                      "max_delay_ms": r.max_delay_ns / NS_PER_MS,
                      "drift_ppm": r.drift_ppm, "samples": r.samples, "lost": r.lost, "steps": r.steps}
                  for c, r in sync.items() if c in s.expected}
    return {
        **s.extra,
        "shot": s.shot,
        "rig": rig,
        "status": "ready" if s.ready else "capturing",
        "trigger": {"capture_at_ns": s.capture_at_ns, "deadline_ns": s.deadline_ns,
                    "triggered_ns": s.triggered_ns, "request_id": s.request_id,
                    **({"settings": s.settings} if s.settings is not None else {})},
        "expected": list(s.expected),
        "delivered": sorted(s.delivered),
        "missing": s.missing(),
        "rejected": dict(s.rejected),
        "offline_at_trigger": list(s.offline),
        "timing": dict(s.delivered),
        "sync": sync_stats,
        "capture_transfer_s": (s.all_stored_ns - s.triggered_ns) / NS_PER_S if s.all_stored_ns else None,
        "textures_done": sorted(s.textures_done),
        "texture_seconds": dict(s.texture_seconds),
        "late": sorted(s.late),
    }


def shot_from_record(shot: str, d: Path, info: dict) -> ShotState:
    """The state an earlier run's ``shot.json`` describes (a host restart)."""
    trig = info.get("trigger", {})
    s = ShotState(shot, d, trig.get("capture_at_ns", 0), trig.get("deadline_ns", 0), info.get("expected", []),
                  trig.get("request_id", ""), ready=info.get("status") in ("ready", "done"),
                  triggered_ns=trig.get("triggered_ns", 0), settings=trig.get("settings"), extra=dict(info))
    for cam in info.get("delivered", []):
        s.delivered[cam] = info.get("timing", {}).get(cam, {})
    s.textures_done = set(info.get("textures_done", []))
    s.late = list(info.get("late", []))
    s.rejected = dict(info.get("rejected", {}))
    s.offline = list(info.get("offline_at_trigger", []))
    s.version = s.written_version = 0  # as on disk
    return s


class ShotRecorder:
    """Writes the ``shot.json`` of changed shots on a thread of its own, outside the host's lock.

    ``changed(s)`` (host lock held) marks a shot; the writer waits ``RECORD_COALESCE_S`` so that
    a burst of frames makes one write. ``write(s)`` writes now (host lock not held). Each write
    builds the record under the host's lock and renames the file under the shot's own
    ``write_lock``, so a newer record is never replaced by an older one.
    """

    def __init__(self, host_lock, build: Callable[[ShotState], dict], log: logging.Logger):
        self._host_lock, self._build, self._log = host_lock, build, log
        self._dirty: dict[str, ShotState] = {}
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="shot-json", daemon=True)
        self._thread.start()

    def changed(self, s: ShotState) -> None:
        s.version += 1
        with self._cond:
            self._dirty[s.shot] = s
            self._cond.notify()

    def write(self, s: ShotState) -> None:
        with s.write_lock:
            with self._host_lock:
                if s.written_version == s.version:
                    return
                record, version = self._build(s), s.version
            try:
                s.folder.write_shot(record)
            except OSError as exc:  # a full disk: the state stays in memory, the next change retries
                self._log.warning("shot %s: shot.json not updated: %s", s.shot, exc)
                return
            s.written_version = version

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._dirty and not self._closed:
                    self._cond.wait()
                if self._closed and not self._dirty:
                    return
            if not self._closed:
                time.sleep(RECORD_COALESCE_S)
            with self._cond:
                batch, self._dirty = list(self._dirty.values()), {}
            for s in batch:
                self.write(s)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is pending and stop the writer."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        self._thread.join(timeout_s)


def decode_camera_upload(node, payload: bytes, key: str, cls: type, what: str):
    """A camera's upload on ``shot/<shot>/<what>/<cam>`` decoded as ``cls``, or None (logged, counted).

    The message must name the shot and camera of its key: a camera may publish only its own.
    """
    parts = node.keys.parse(key)
    try:
        key_shot, key_cam = check_id(parts[1], "shot id"), check_id(parts[3], "camera id")
        msg = decode(payload, cls)
        if (msg.shot, msg.cam) != (key_shot, key_cam):
            raise ProtocolError(f"{what} for {msg.shot}/{msg.cam} published on the key of {key_shot}/{key_cam}")
    except ProtocolError as exc:
        node.counters["bad_messages"] += 1
        node.log.warning("bad %s on %s: %s", what, key, exc)
        return None
    return msg
