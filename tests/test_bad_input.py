"""Bad input to the offline commands (issue 15): one unreadable photo or video among several is
skipped with a message naming it while 3 or more remain; fewer is an error saying how many."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from nodes.errors import UserError
from nodes.process import collect_inputs
from pipeline.geometry import GeometryError, sfm_folder
from viewsynth.imageio import unreadable_images
from viewsynth.video import H264Writer

pytestmark = pytest.mark.unit


def _photo(path, seed):
    img = np.random.default_rng(seed).integers(0, 255, (48, 64, 3), np.uint8)
    cv2.imwrite(str(path), img)


def test_unreadable_photos_are_named_and_the_others_kept(tmp_path, capsys):
    for i in range(3):
        _photo(tmp_path / f"cam{i}.jpg", i)
    (tmp_path / "cam3.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    assert set(unreadable_images({p.stem: p for p in tmp_path.glob("*.jpg")})) == {"cam3"}
    assert sorted(collect_inputs(tmp_path, None, None)) == ["cam0", "cam1", "cam2"]
    assert "skipped unreadable inputs: cam3.jpg" in capsys.readouterr().out


def test_one_unreadable_video_among_four_is_skipped_two_left_is_an_error(tmp_path, capsys):
    for i in range(3):
        w = H264Writer(tmp_path / f"cam{i}.mp4", fps=10)
        for k in range(3):
            w.write(np.full((48, 64, 3), 40 * i + k, np.uint8))
        w.close()
    (tmp_path / "cam3.mp4").write_bytes(b"\x00" * 100)
    assert sorted(collect_inputs(tmp_path, 1, None)) == ["cam0", "cam1", "cam2"]
    assert "cam3.mp4" in capsys.readouterr().out
    (tmp_path / "cam2.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(UserError, match="2 usable"):
        collect_inputs(tmp_path, 1, None)


def test_sfm_skips_an_unreadable_photo_by_name_and_needs_three(tmp_path, caplog):
    for i in range(2):
        _photo(tmp_path / f"cam{i}.jpg", i)
    (tmp_path / "cam2.jpg").write_bytes(b"truncated")
    with caplog.at_level(logging.WARNING, logger="freezeframe.geometry"), \
            pytest.raises(GeometryError, match=r"2 readable images \(skipped cam2\)"):
        sfm_folder(tmp_path, tmp_path / "out")
    assert "sfm: skipping cam2.jpg" in caplog.text
