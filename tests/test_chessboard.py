"""Chessboard calibration: mono against OpenCV's reference, stereo, the ``calibrate`` command."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from nodes import cli
from viewsynth import chessboard
from viewsynth.importers import load_calibration

pytestmark = pytest.mark.unit

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BOARDS = DATA / "calib" / "chessboard_stereo"

needs_boards = pytest.mark.skipif(not (BOARDS / "left01.jpg").is_file(),
                                  reason=f"shared chessboard images not found under {BOARDS}")


def test_parse_board():
    assert chessboard.parse_board("9x6") == (9, 6)
    for bad in ("9", "1x6", "9x6x2", "ax6"):
        with pytest.raises(ValueError, match="COLSxROWS"):
            chessboard.parse_board(bad)


def test_board_points_layout():
    pts = chessboard.board_points((3, 2), 0.5)
    assert pts.shape == (6, 3)
    np.testing.assert_allclose(pts[:4], [[0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [0, 0.5, 0]])


def test_pair_by_number():
    pairs, lonely_l, lonely_r = chessboard.pair_by_number(
        ["left01.jpg", "right01.jpg", "left02.jpg", "right03.jpg", "Left_10.png", "RIGHT_10.png", "notes.txt"])
    assert pairs == [("left01.jpg", "right01.jpg"), ("Left_10.png", "RIGHT_10.png")]
    assert lonely_l == ["left02.jpg"] and lonely_r == ["right03.jpg"]


def test_too_few_views_is_an_error():
    with pytest.raises(ValueError, match="at least 3"):
        chessboard.calibrate_mono([np.zeros((54, 2), np.float32)], (640, 480), (9, 6), 0.025)


@pytest.fixture(scope="module")
def corners():
    if not (BOARDS / "left01.jpg").is_file():
        pytest.skip(f"shared chessboard images not found under {BOARDS}")
    out = {}
    for p in sorted(BOARDS.glob("*.jpg")):
        c = chessboard.find_corners(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), (9, 6))
        assert c is not None, p.name
        out[p.name] = c
    return out


@needs_boards
def test_mono_matches_opencv_reference(corners):
    fs = cv2.FileStorage(str(BOARDS / "reference_left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K_ref = fs.getNode("camera_matrix").mat()
    fs.release()
    lefts = [corners[n] for n in sorted(corners) if n.startswith("left")]
    mono = chessboard.calibrate_mono(lefts, (640, 480), (9, 6), 0.025)
    for (i, j) in [(0, 0), (1, 1), (0, 2), (1, 2)]:
        assert mono.K[i, j] == pytest.approx(K_ref[i, j], rel=0.01)
    assert mono.rms_px <= 0.5
    assert mono.per_view_rms_px.shape == (13,) and mono.per_view_rms_px.max() < 2.0


@needs_boards
def test_stereo_extrinsics(corners):
    names = [n[4:] for n in sorted(corners) if n.startswith("left")]
    st = chessboard.calibrate_stereo([corners["left" + n] for n in names], [corners["right" + n] for n in names],
                                     (640, 480), (9, 6), 0.025)
    centre_right = -st.R.T @ st.t  # in the left camera's frame
    assert centre_right[0] == pytest.approx(st.baseline, rel=0.02)  # side by side, right at +x
    assert 0.05 < st.baseline < 0.12  # metres (OpenCV's sample: about 3.3 squares)
    assert st.rms_px <= 0.6
    assert st.per_view_rms_px.shape == (13, 2)


@needs_boards
def test_calibrate_command_stereo_skips_boardless_image(tmp_path, capsys):
    folder = tmp_path / "boards"
    folder.mkdir()
    for n in ["01", "03", "04", "05", "06", "07", "08"]:
        for side in ("left", "right"):
            shutil.copy(BOARDS / f"{side}{n}.jpg", folder)
    cv2.imwrite(str(folder / "left20.jpg"), np.full((480, 640), 128, np.uint8))
    shutil.copy(BOARDS / "right09.jpg", folder / "right20.jpg")
    out = tmp_path / "out"
    rc = cli.main(["calibrate", str(folder), "--board", "9x6", "--square", "0.025", "--out", str(out)])
    printed = capsys.readouterr().out
    assert rc == 0
    assert "skipped (no board found): left20.jpg" in printed
    cams = load_calibration(out / "calibration.json")
    assert set(cams) == {"left", "right"}
    assert cams["left"].image_size_wh == (640, 480)
    assert cams["right"].center[0] > 0.05
    report = json.loads((out / "calibration_report.json").read_text())
    assert report["mode"] == "stereo" and report["skipped"] == ["left20.jpg"]
    assert len(report["pairs"]) == 7 and "left20.jpg" not in report["cameras"]["left"]["views"]


@needs_boards
def test_calibrate_command_mono(tmp_path):
    folder = tmp_path / "mono"
    folder.mkdir()
    for n in ["01", "03", "04", "05", "06"]:
        shutil.copy(BOARDS / f"left{n}.jpg", folder / f"cam{n}.jpg")
    out = tmp_path / "out"
    assert cli.main(["calibrate", str(folder), "--out", str(out)]) == 0
    cams = load_calibration(out / "calibration.json")
    assert list(cams) == ["cam"]
    assert cams["cam"].K[0, 0] == pytest.approx(535.9, rel=0.05)


def test_calibrate_command_without_boards(tmp_path, capsys):
    folder = tmp_path / "empty"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"img{i}.png"), np.zeros((60, 80), np.uint8))
    rc = cli.main(["calibrate", str(folder), "--out", str(tmp_path / "o")])
    assert rc == 2 and "found in only 0 images" in capsys.readouterr().err


@needs_boards
def test_calibrated_to_right_lines_up_with_the_real_right_photo(tmp_path):
    """Rectify, synthesize the right camera through its own lens: its board corners land on the photo's."""
    out = tmp_path / "cal"
    assert cli.main(["calibrate", str(BOARDS), "--out", str(out)]) == 0
    holes_pct = {}
    for points in ("all", "measured"):
        novel_dir = tmp_path / points
        assert cli.main(["stereo", str(BOARDS / "left03.jpg"), str(BOARDS / "right03.jpg"), "--calib",
                         str(out / "calibration.json"), "--to-right", "--points", points, "--out", str(novel_dir)]) == 0
        holes_pct[points] = json.loads((novel_dir / "stereo.json").read_text())["holes_pct"]
    novel = cv2.imread(str(tmp_path / "all" / "novel.png"), cv2.IMREAD_GRAYSCALE)
    real = cv2.imread(str(BOARDS / "right03.jpg"), cv2.IMREAD_GRAYSCALE)
    assert novel.shape == real.shape
    c_novel = chessboard.find_corners(novel, (9, 6))
    c_real = chessboard.find_corners(real, (9, 6))
    assert c_novel is not None
    err = np.linalg.norm(c_novel - c_real, axis=1)
    assert err.mean() < 1.0 and err.max() < 2.0
    # The chessboard's flat squares and repeated pattern defeat SGBM's uniqueness test: built
    # from the measured pixels only, much more of the view is a hole.
    assert holes_pct["measured"] > holes_pct["all"] + 5
