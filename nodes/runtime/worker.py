"""The one worker loop of the geometry, texture and renderer nodes, and their shot-folder access.

Zenoh callbacks only queue jobs (``JobLoop.put``); the loop runs them one at a time on its own
thread, so a slow stage never blocks Zenoh's threads. A job that raises is logged, counted in
``counters["failed_<stage>"]`` and reported on ``shot/<shot>/status``; the loop goes on.
"""

from __future__ import annotations

import queue
from pathlib import Path
from typing import Callable, Generic, TypeVar

from pipeline.shotdir import CALIBRATION_JSON, FRAMES, SHOT_JSON, ShotDir

Job = TypeVar("Job")


class JobLoop(Generic[Job]):
    """Jobs in from any thread, run in order on the worker thread until the node stops.

    Args:
        node: the ``Node`` (its ``stopping``, ``counters``, ``status``, ``log``).
        stage: the status stage name (``geometry``, ``texture``, ``render``).
        run: does one job; raises for a failure it did not report itself.
        describe: job -> (shot id, label for messages), e.g. ``("s1", "cam03")``.
        idle: called when no job came within ``poll_s`` (the renderer's overdue check), or None.
        poll_s: seconds to wait for a job before checking ``stopping`` (and calling ``idle``).
    """

    def __init__(self, node, stage: str, run: Callable[[Job], None], describe: Callable[[Job], tuple[str, str]],
                 idle: Callable[[], None] | None = None, poll_s: float = 0.1):
        self.node, self.stage, self.run, self.describe, self.idle, self.poll_s = node, stage, run, describe, idle, poll_s
        self.jobs: queue.Queue[Job] = queue.Queue()

    @property
    def failed_counter(self) -> str:
        return f"failed_{self.stage}"

    def put(self, job: Job) -> None:
        self.jobs.put(job)

    def loop(self) -> None:
        while not self.node.stopping.is_set():
            try:
                job = self.jobs.get(timeout=self.poll_s)
            except queue.Empty:
                if self.idle is not None:
                    self.idle()
                continue
            try:
                self.run(job)
            except Exception as exc:  # a bug or an unexpected input must not stop the worker
                self.fail(job, f"unexpected error: {type(exc).__name__}: {exc}", exc_info=True)

    def fail(self, job: Job, message: str, exc_info: bool = False) -> None:
        """Count, log and publish one failed job (a failed status publish is logged, not raised)."""
        shot, label = self.describe(job)
        self.node.counters[self.failed_counter] += 1
        if exc_info:
            self.node.log.exception("%s %s/%s failed", self.stage, shot, label)
        try:
            self.node.status(shot, self.stage, 0, 0, f"{label}: {message}", error=True)
        except Exception:
            self.node.log.exception("status publish failed")

    def serve(self, join_timeout_s: float = 30.0) -> None:
        """Run the loop on its thread until the node stops (``Node.serve``)."""
        self.node.serve(self.loop, f"{self.stage}-jobs", join_timeout_s=join_timeout_s)


# -- the shot folder a worker reads ---------------------------------------------------------

def worker_shot_dir(node, shot: str, given_dir: str | None = None) -> ShotDir:
    """The shot folder a worker uses: the host's when it is on this machine, else our data folder."""
    if given_dir and Path(given_dir).is_dir():
        return ShotDir(given_dir)
    return ShotDir.of(node.data_dir, shot)


def ensure_local_frames(node, shot: ShotDir, cams: list[str]) -> list[str]:
    """Fetch from the host's store the frames (and ``shot.json``, ``calibration.json``) this machine
    lacks; returns the cameras whose frame is present."""
    from viewsynth.camera import write_atomic

    present = []
    for cam in cams:
        if not shot.frame_jpg(cam).exists():
            for rel in (f"{FRAMES}/{cam}.jpg", f"{FRAMES}/{cam}.json"):
                data = node.fetch_store(shot.shot, rel)
                if data is not None:
                    write_atomic(shot.store_path(rel), data)
        if shot.frame_jpg(cam).exists():
            present.append(cam)
    for rel in (SHOT_JSON, CALIBRATION_JSON):
        if not shot.store_path(rel).exists():
            data = node.fetch_store(shot.shot, rel)
            if data is not None:
                write_atomic(shot.store_path(rel), data)
    return present


def geometry_from_msg(node, msg):
    """The ShotGeometry a ``GeometryMsg`` carries, or None (logged and counted) when it is unusable."""
    from viewsynth.scene import ShotGeometry

    try:
        return ShotGeometry.from_dict(msg.geometry, msg.points, msg.colors, msg.labels)
    except (ValueError, KeyError, TypeError) as exc:
        node.counters["bad_geometry"] += 1
        node.log.warning("geometry of shot %s unusable: %s", msg.shot, exc)
        return None
