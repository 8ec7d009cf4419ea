"""The demo's status watching: a failed stage ends the wait for a video with its reason."""

from __future__ import annotations

import pytest

from nodes.demo import FailureWatch, stage_failure
from protocol.messages import Status

pytestmark = pytest.mark.unit


def test_the_first_error_of_the_shot_is_the_failure():
    progress = Status(shot="s1", node="geometry", stage="geometry", done=1, total=2, message="features")
    other = Status(shot="s0", node="texture-1", stage="texture", message="cam00: gone", error=True)
    failed = Status(shot="s1", node="geometry", stage="geometry", message="s1: k-means left 1 foreground", error=True)
    later = Status(shot="s1", node="renderer", stage="render", message="s1: no geometry", error=True)
    assert stage_failure([progress, other], "s1") is None
    assert stage_failure([progress, other, failed, later], "s1") == \
        "geometry stage failed on geometry: s1: k-means left 1 foreground"


def test_watch_keeps_only_errors_by_shot():
    watch = FailureWatch()
    watch.on_status(Status(shot="s1", node="renderer", stage="render", done=3, total=10), "rig/shot/s1/status")
    assert watch.failure("s1") is None
    watch.on_status(Status(shot="s1", node="texture-2", stage="texture", message="cam01: bad JPEG", error=True),
                    "rig/shot/s1/status")
    assert watch.failure("s1") == "texture stage failed on texture-2: cam01: bad JPEG"
    assert watch.failure("s2") is None
    assert len(watch.errors) == 1
