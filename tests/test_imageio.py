"""The BGR boundary (viewsynth.imageio) and the one video frame reader (viewsynth.video)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from viewsynth.imageio import (
    ImageMissingError,
    ImageReadError,
    bgr_from_rgb,
    decode_image,
    encode_image,
    read_gray,
    read_image,
    read_rgb,
    rgb_from_bgr,
    write_image,
)
from viewsynth.video import VideoError, read_video_frame

pytestmark = pytest.mark.unit

RED_RGB = (255, 0, 0)


def _picture(channels: int = 3) -> np.ndarray:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (24, 32, channels), dtype=np.uint8)
    img[:4, :4, :3] = RED_RGB
    return img


def test_convention_images_are_rgb_in_memory_and_bgr_only_inside_opencv(tmp_path):
    img = _picture()
    write_image(tmp_path / "a.png", img)
    assert tuple(cv2.imread(str(tmp_path / "a.png"))[0, 0]) == (0, 0, 255)  # OpenCV's own order: BGR
    assert np.array_equal(read_rgb(tmp_path / "a.png"), img)
    assert tuple(read_rgb(tmp_path / "a.png")[0, 0]) == RED_RGB
    rgba = _picture(4)
    for x in (img, rgba, img[..., 0]):
        assert np.array_equal(decode_image(encode_image(x, ".png"), cv2.IMREAD_UNCHANGED), x)
        assert np.array_equal(rgb_from_bgr(bgr_from_rgb(x)), x)
    write_image(tmp_path / "b.png", rgba)
    assert np.array_equal(read_image(tmp_path / "b.png"), rgba)
    assert read_gray(tmp_path / "a.png").shape == (24, 32)
    assert read_rgb(tmp_path / "a.png", cv2.IMREAD_REDUCED_COLOR_2).shape == (12, 16, 3)
    with pytest.raises(ValueError, match=r"\(24, 32, 2\)"):
        rgb_from_bgr(np.zeros((24, 32, 2), np.uint8))


def test_unreadable_images_raise_the_callers_error_naming_the_file(tmp_path):
    class StageError(ValueError):
        pass

    with pytest.raises(ImageMissingError, match="nope.png does not exist"):
        read_rgb(tmp_path / "nope.png")
    assert issubclass(ImageMissingError, FileNotFoundError)
    (tmp_path / "bad.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(ImageReadError, match="bad.jpg cannot be decoded"):
        read_rgb(tmp_path / "bad.jpg")
    with pytest.raises(StageError, match="nope.png does not exist"):
        read_rgb(tmp_path / "nope.png", error=StageError)
    with pytest.raises(StageError, match="bad.jpg cannot be decoded"):
        read_gray(tmp_path / "bad.jpg", error=StageError)
    with pytest.raises(ImageReadError, match="10 bytes cannot be decoded"):
        decode_image(b"not a jpeg")


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """A 10-frame 10 fps MJPEG video: frame k is uniformly (20 k, 0, 200) in RGB."""
    path = tmp_path_factory.mktemp("video") / "v.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert out.isOpened()
    for k in range(10):
        out.write(np.full((48, 64, 3), (200, 0, 20 * k), np.uint8))  # the writer takes BGR
    out.release()
    return path


def test_read_video_frame_by_index_and_by_time_is_rgb(video):
    img, index = read_video_frame(video, frame_index=3)
    assert index == 3 and img.shape == (48, 64, 3) and img.dtype == np.uint8
    assert np.allclose(img.reshape(-1, 3).mean(0), (60, 0, 200), atol=4)
    img_t, index_t = read_video_frame(video, time_s=0.7)
    assert index_t == 7 and np.allclose(img_t.reshape(-1, 3).mean(0), (140, 0, 200), atol=4)
    assert read_video_frame(video)[1] == 0


def test_read_video_frame_errors_name_the_problem(video, tmp_path):
    with pytest.raises(VideoError, match="v.avi has 10 frames; frame 10 does not exist"):
        read_video_frame(video, frame_index=10)
    with pytest.raises(VideoError, match="cannot be read by OpenCV"):
        read_video_frame(tmp_path / "missing.mp4")
