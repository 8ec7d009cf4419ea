"""Camera sources on real files: a video replay, a stream read through OpenCV's capture thread,
a folder of stills with an EXIF orientation (no physical camera here: a file stands in for the
device, read by the same code path)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from PIL import Image

from nodes.sources import FolderSource, OpenCVSource, SourceError, VideoSource, open_source
from protocol.clock import SystemClock

pytestmark = pytest.mark.unit


@pytest.fixture()
def video_file(tmp_path):
    path = tmp_path / "cam07.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    for i in range(30):
        frame = np.full((48, 64, 3), i * 8, np.uint8)  # the frame index is in its grey level
        w.write(frame)
    w.release()
    return path


def test_video_source_replays_at_file_rate(video_file):
    clock = SystemClock()
    src = VideoSource(clock, str(video_file))
    assert src.id_hint == "cam07"
    target = src.start_ns + 10 * src.period_ns + src.period_ns // 4  # nearer frame 10 than 11
    cap = src.capture(target, "stream")
    assert cap.extra["video_frame"] == 10
    assert abs(int(cap.image.mean()) - 80) <= 3
    assert cap.exposure_local_ns == src.start_ns + 10 * src.period_ns


def test_opencv_source_ring_buffer_gives_nearest_frame(video_file):
    clock = SystemClock()
    src = OpenCVSource(clock, str(video_file))
    try:
        time.sleep(0.2)
        target = clock.now_ns()
        cap = src.capture(target, "stream")
        assert cap.image.shape == (48, 64, 3)
        with src.lock:
            stamps = [s for s, _ in src.ring]
        assert abs(cap.exposure_local_ns - target) == min(abs(s - target) for s in stamps)
    finally:
        src.close()


def test_folder_source_honours_exif_orientation(tmp_path):
    img = np.zeros((40, 80, 3), np.uint8)
    img[:, :10] = 255  # a white band on the left of the stored pixels
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    Image.fromarray(img).save(tmp_path / "a.jpg", exif=exif.tobytes())
    src = FolderSource(SystemClock(), str(tmp_path))
    cap = src.capture(123, "still")
    assert cap.image.shape[:2] == (80, 40)  # displayed upright: portrait
    assert cap.image[:10].mean() > 200  # the band is now at the top
    assert cap.exposure_local_ns == 123


def test_bad_sources_named(tmp_path):
    with pytest.raises(SourceError, match="unknown camera source 'usb'"):
        open_source("usb", SystemClock())
    with pytest.raises(SourceError, match="does not exist"):
        open_source(f"video:{tmp_path / 'none.mp4'}", SystemClock())
    with pytest.raises(SourceError, match="holds no images"):
        open_source(f"folder:{tmp_path}", SystemClock())
    with pytest.raises(SourceError, match="cannot open OpenCV source"):
        open_source(f"opencv:{tmp_path / 'nothing.mjpg'}", SystemClock())
