"""Two-view synthesis: disparity, point cloud, projection, holes, the ``stereo`` command, the bench."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from nodes import cli
from tests.conftest import RrdContents
from viewsynth import stereo
from viewsynth.imageio import read_rgb, write_image
from viewsynth.metrics import psnr
from viewsynth.scene import read_ply

pytestmark = pytest.mark.unit

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"

H, W = 96, 128
D_BG, D_FG = 6, 14  # integer disparities, pixels
FG_X0, FG_X1, FG_Y0, FG_Y1 = 48, 84, 24, 72  # foreground rectangle in the left view


def _texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    noise = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    return cv2.GaussianBlur(noise, (0, 0), 1.0)


def _layers():
    rng = np.random.default_rng(7)
    bg = _texture(rng, H, W + D_BG)  # background in left coordinates, wider than the view
    fg = _texture(rng, H, W)
    fg_mask = np.zeros((H, W), bool)
    fg_mask[FG_Y0:FG_Y1, FG_X0:FG_X1] = True
    return bg, fg, fg_mask


def _view(share: float):
    """The scene seen from ``share`` of the baseline to the right of the left camera.

    Returns the image, its own disparity (x + share * d = left x) and the pixels the left
    camera cannot see (occluded or beyond its border).
    """
    bg, fg, fg_mask = _layers()
    d_fg, d_bg = round(share * D_FG), round(share * D_BG)
    xs = np.arange(W)
    img = np.empty((H, W, 3), np.uint8)
    disp = np.empty((H, W), np.float32)
    unseen = np.zeros((H, W), bool)
    for y in range(H):
        on_fg = fg_mask[y, np.clip(xs + d_fg, 0, W - 1)] & (xs + d_fg < W)
        img[y] = np.where(on_fg[:, None], fg[y, np.clip(xs + d_fg, 0, W - 1)], bg[y, xs + d_bg])
        disp[y] = np.where(on_fg, D_FG, D_BG)
        x_left = xs + d_bg
        hidden = fg_mask[y, np.clip(x_left, 0, W - 1)] & (x_left < W)
        unseen[y] = ~on_fg & (hidden | (x_left >= W))
    return img, disp, unseen


@pytest.fixture(scope="module")
def pair():
    """A two-layer scene with exact integer disparities (background 6 px, a rectangle 14 px).

    Returns left, right images, left and right ground-truth disparities, and the right
    view's pixels that the left camera cannot see (occluded or beyond its border).
    """
    left, disp_left, _ = _view(0.0)
    right, disp_right, unseen = _view(1.0)
    return left, right, disp_left, disp_right, unseen


def _K(f: float = 100.0) -> np.ndarray:
    return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])


# --- point cloud and projection --------------------------------------------------------------


def test_round_trip_identity_reproduces_left(pair):
    left, _, disp_left, _, _ = pair
    view = stereo.render_novel_view(left, disp_left, _K(), 0.1, np.eye(3), np.zeros(3), _K(), (W, H))
    assert not view.holes.any()
    np.testing.assert_array_equal(view.image, left)


def test_round_trip_to_right_through_left_cloud(pair):
    """Forward splat of the left cloud + backward colours: the real right view where it is seen."""
    left, right, disp_left, _, unseen = pair
    B = 0.1
    view = stereo.render_novel_view(left, disp_left, _K(), B, np.eye(3), np.array([-B, 0, 0]), _K(), (W, H),
                                    inpaint_method=None)
    holes = view.holes > 0
    np.testing.assert_array_equal(holes, unseen)
    np.testing.assert_array_equal(view.warped[~holes], right[~holes])


def test_round_trip_to_right_from_measured_points_only(pair):
    """Pixels without a measured disparity give no point: they become holes, nothing else changes."""
    left, right, disp_left, _, unseen = pair
    B = 0.1
    measured = disp_left.copy()
    measured[40:50, 10:20] = np.nan  # background the left camera saw but could not match
    view = stereo.render_novel_view(left, disp_left, _K(), B, np.eye(3), np.array([-B, 0, 0]), _K(), (W, H),
                                    disp_points=measured, inpaint_method="telea")
    holes = view.holes > 0
    expected = unseen.copy()
    expected[40:50, 10 - D_BG:20 - D_BG] = True
    np.testing.assert_array_equal(holes, expected)
    np.testing.assert_array_equal(view.image[~holes], right[~holes])
    assert set(np.unique(view.holes)) <= {0, 255}


def test_round_trip_half_way_view(pair):
    """A camera half way along the baseline (``x_new = x_left - B/2``) sees the half-disparity scene."""
    left, _, disp_left, _, _ = pair
    B = 0.1
    middle, _, unseen = _view(0.5)
    view = stereo.render_novel_view(left, disp_left, _K(), B, np.eye(3), np.array([-B / 2, 0, 0]), _K(), (W, H))
    holes = view.holes > 0
    np.testing.assert_array_equal(holes, unseen)
    np.testing.assert_array_equal(view.image[~holes], middle[~holes])


def test_pure_rotation_is_a_homography(pair):
    """Turning the camera about its centre maps pixels by ``K R K^-1`` whatever the depth."""
    left, _, disp_left, _, _ = pair
    R, _ = stereo.pose_from_vector([0.0, 0.05, 0.02, 0, 0, 0])
    view = stereo.render_novel_view(left, disp_left, _K(), 0.1, R, np.zeros(3), _K(), (W, H))
    expected = cv2.warpPerspective(left, _K() @ R @ np.linalg.inv(_K()), (W, H), flags=cv2.INTER_LINEAR)
    inner = (cv2.erode(255 - view.holes, np.ones((5, 5), np.uint8)) > 0)
    assert inner.mean() > 0.6
    assert psnr(view.image, expected, inner) > 35.0


def test_points_have_depth_f_b_over_d(pair):
    left, _, disp_left, _, _ = pair
    pts, cols = stereo.disparity_to_points(disp_left, _K(100.0), 0.1, left)
    assert pts.shape == (H * W, 3) and cols.shape == (H * W, 3)
    assert set(np.round(np.unique(pts[:, 2]), 9)) == {round(100 * 0.1 / D_FG, 9), round(100 * 0.1 / D_BG, 9)}


def test_splat_leaves_no_cracks_when_moving_closer():
    """A plane brought to half its distance doubles in size; footprint splats still cover it."""
    f = 100.0
    depth = np.full((H, W), 2.0)
    pts, _ = stereo.depth_to_points(depth, _K(f))
    moved = stereo.rigid_transform(pts, np.eye(3), np.array([0, 0, -1.0]))
    foot = stereo.splat_footprint(pts[:, 2], moved[:, 2], f, f)
    got, _ = stereo.splat_depth(moved, _K(f), (W, H), foot)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, 1.0)
    thin, _ = stereo.splat_depth(moved, _K(f), (W, H), 0.0)  # one-pixel splats crack
    assert np.isnan(thin).any()


def test_splat_z_buffer_keeps_nearest():
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0], [0.0, 0.0, 3.0]])
    depth, vals = stereo.splat_depth(pts, _K(), (W, H), 1.0, values=np.array([[1], [2], [3]], np.uint8))
    y, x = np.argwhere(np.isfinite(depth))[0]
    assert depth[y, x] == 1.0 and vals[y, x, 0] == 2


def test_rigid_transform_and_pose_vector():
    R, t = stereo.pose_from_vector([0, 0, np.pi / 2, 1, 2, 3])
    out = stereo.rigid_transform(np.array([[1.0, 0, 0]]), R, t)
    np.testing.assert_allclose(out, [[1, 3, 3]], atol=1e-12)
    with pytest.raises(ValueError, match="6 numbers"):
        stereo.pose_from_vector([1, 2, 3])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        stereo.rigid_transform(np.zeros((4, 2)), np.eye(3), np.zeros(3))


# --- disparity ---------------------------------------------------------------------------------


def test_fill_background_takes_the_farther_neighbour():
    d = np.array([[5, np.nan, np.nan, 10, np.nan], [np.nan, 3, np.nan, np.nan, np.nan]], np.float32)
    np.testing.assert_array_equal(stereo.fill_background(d), [[5, 5, 5, 10, 10], [3, 3, 3, 3, 3]])


def test_left_right_check_drops_unconfirmed():
    dl = np.full((1, 20), 4.0, np.float32)
    dr = np.full((1, 20), 4.0, np.float32)
    dl[0, 10] = 9.0  # points to right x = 1, where the right view says 4
    cl, cr = stereo.left_right_check(dl, dr)
    assert np.isnan(cl[0, 10]) and np.isfinite(cl[0, 11])
    assert np.isnan(cl[0, :4]).all()  # they point outside the right image


def test_compute_disparity_recovers_synthetic(pair):
    left, right, disp_left, disp_right, _ = pair
    drange = stereo.estimate_disparity_range(left, right)
    assert drange.min_px <= D_BG and drange.max_px >= D_FG
    disp = stereo.compute_disparity(left, right, drange)
    dl, dr = disp.left, disp.right
    inner = np.zeros((H, W), bool)
    inner[8:-8, 24:-8] = True
    assert stereo.bad_pixel_rate(np.where(inner, dl, 0), np.where(inner, disp_left, 0), 1.0) < 3.0
    assert np.isfinite(dl).all() and np.isfinite(dr).all()
    assert np.mean(np.abs(dr - disp_right)[8:-8, 8:-24] > 1) < 0.03
    measured = disp.left_measured
    assert np.isnan(measured).any() and np.nanmax(np.abs(measured - disp_left)) > 0  # SGBM's own, unfilled
    assert np.isfinite(measured[:, :D_BG + 2]).mean() > 0.8  # the left border is matched too (padding)
    plain = stereo.sgbm_disparity(left, right, drange, pad_left=False)
    assert np.isnan(plain[:, :drange.min_px + drange.count_px - 1]).all()  # OpenCV's own blind border


def test_bad_pixel_rate_ignores_unknown_truth():
    truth = np.array([[0, 2, 2, 2]], np.float32)
    est = np.array([[50, 2, 2, 5]], np.float32)
    assert stereo.bad_pixel_rate(est, truth, 1.0) == pytest.approx(100 / 3)


def test_distortion_maps_identity_without_distortion():
    mx, my = stereo.distortion_maps(_K(), np.zeros(5), (W, H))
    ys, xs = np.mgrid[0:H, 0:W]
    np.testing.assert_allclose(mx, xs, atol=1e-3)
    np.testing.assert_allclose(my, ys, atol=1e-3)


# --- the command -------------------------------------------------------------------------------


def _write_pair(tmp_path: Path, pair) -> tuple[Path, Path]:
    left, right = pair[0], pair[1]
    lp, rp = tmp_path / "left.png", tmp_path / "right.png"
    write_image(lp, left)
    write_image(rp, right)
    return lp, rp


@pytest.mark.parametrize("how", [["--to-right"], ["--pose=0,0,0,0.1,0,0"]])
def test_convention_pose_is_new_camera_in_left_frame(tmp_path, pair, how):
    """``--pose 0,0,0,B,0,0`` (the new centre at +B on the left camera's x axis) is the right camera."""
    lp, rp = _write_pair(tmp_path, pair)
    out = tmp_path / "out"
    rc = cli.main(["stereo", str(lp), str(rp), "--rectified", "--focal", "100", "--baseline", "0.1", *how,
                   "--out", str(out)])
    assert rc == 0
    novel = read_rgb(out / "novel.png")
    mask = cv2.imread(str(out / "mask.png"), cv2.IMREAD_UNCHANGED)
    assert novel.shape == pair[1].shape and mask.shape == (H, W) and set(np.unique(mask)) <= {0, 255}
    assert psnr(novel, pair[1], mask == 0) > 30.0
    disp = np.load(out / "disparity.npy")
    assert disp.dtype == np.float32 and disp.shape == (H, W)
    assert np.median(disp) == pytest.approx(D_BG, abs=0.5)
    pts, cols, _ = read_ply(out / "points.ply")
    assert len(pts) == H * W and cols is not None
    assert cv2.imread(str(out / "disparity.png")) is not None
    assert json.loads((out / "stereo.json").read_text())["disparity_range_px"][1] >= D_FG


def test_missing_file_is_a_clear_error(tmp_path, pair, capsys):
    lp, _ = _write_pair(tmp_path, pair)
    rc = cli.main(["stereo", str(lp), str(tmp_path / "nope.png"), "--rectified", "--focal", "100", "--baseline",
                   "0.1", "--to-right", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "nope.png does not exist" in err


def test_images_of_different_sizes_are_a_clear_error(tmp_path, pair, capsys):
    lp, rp = _write_pair(tmp_path, pair)
    cv2.imwrite(str(rp), cv2.resize(cv2.imread(str(rp)), (W // 2, H // 2)))
    rc = cli.main(["stereo", str(lp), str(rp), "--rectified", "--focal", "100", "--baseline", "0.1", "--to-right",
                   "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "same size" in err and f"{W}x{H}" in err and f"{W // 2}x{H // 2}" in err


@pytest.mark.parametrize("content", ["{not json", json.dumps({"version": 99, "cameras": {}})])
def test_unreadable_calibration_is_a_clear_error(tmp_path, pair, capsys, content):
    lp, rp = _write_pair(tmp_path, pair)
    calib = tmp_path / "calibration.json"
    calib.write_text(content)
    rc = cli.main(["stereo", str(lp), str(rp), "--calib", str(calib), "--to-right", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and str(calib) in err and "freezeframe calibrate" in err
    assert not (tmp_path / "o" / "novel.png").exists()


def test_calibration_without_the_named_camera(tmp_path, pair, capsys):
    from viewsynth.camera import CameraModel, save_calibration

    lp, rp = _write_pair(tmp_path, pair)
    calib = tmp_path / "calibration.json"
    save_calibration(calib, {"a": CameraModel("a", (W, H), _K())})
    rc = cli.main(["stereo", str(lp), str(rp), "--calib", str(calib), "--to-right", "--out", str(tmp_path / "o")])
    assert rc == 2 and "no camera 'left'" in capsys.readouterr().err


# --- real data ---------------------------------------------------------------------------------

needs_tsukuba = pytest.mark.skipif(not (DATA / "stereo" / "tsukuba" / "im3.png").is_file(),
                                   reason=f"shared Middlebury data not found under {DATA / 'stereo'}")


@needs_tsukuba
def test_tsukuba_right_view_beats_target_and_baseline():
    from bench.stereo import run_bench

    r = run_bench(DATA, ["tsukuba"])["tsukuba"]
    assert r["psnr_seen_db"] >= 28.8
    assert r["ssim"] >= 0.85
    assert r["psnr_db"] > r["baseline"]["psnr_db"] + 1.0
    assert r["bad1_pct"] < 10.0 and r["bad2_pct"] <= r["bad1_pct"]


@needs_tsukuba
def test_estimated_range_covers_tsukuba_truth():
    left = read_rgb(DATA / "stereo/tsukuba/im3.png")
    right = read_rgb(DATA / "stereo/tsukuba/im4.png")
    truth = cv2.imread(str(DATA / "stereo/tsukuba/disp3.pgm"), cv2.IMREAD_UNCHANGED) / 16.0
    drange = stereo.estimate_disparity_range(left, right)
    assert drange.min_px <= truth[truth > 0].min() and drange.max_px >= truth.max()
    assert drange.count_px <= 64


def test_rerun_save_writes_a_recording(tmp_path, pair):
    pytest.importorskip("rerun")
    lp, rp = _write_pair(tmp_path, pair)
    rrd = tmp_path / "rec" / "stereo.rrd"
    rc = cli.main(["stereo", str(lp), str(rp), "--rectified", "--focal", "100", "--baseline", "0.1", "--to-right",
                   "--out", str(tmp_path / "o"), "--rerun", "save", str(rrd)])
    assert rc == 0
    got = RrdContents(rrd)
    assert {f"/stereo/{e}" for e in ("left", "right", "disparity", "novel", "mask", "points")} <= set(got.rows)
    assert got.image_shape("/stereo/left") == got.image_shape("/stereo/novel") == (H, W, 3)
    assert got.image_shape("/stereo/mask") == (H, W)
    points = json.loads((tmp_path / "o" / "stereo.json").read_text())["points"]
    assert len(got.values("/stereo/points", "Points3D:positions")[-1]) == points > 0


def test_bad_rerun_option_is_a_clear_error(tmp_path, pair, capsys):
    lp, rp = _write_pair(tmp_path, pair)
    rc = cli.main(["stereo", str(lp), str(rp), "--rectified", "--focal", "100", "--baseline", "0.1", "--to-right",
                   "--out", str(tmp_path / "o"), "--rerun", "save"])
    assert rc == 2 and "--rerun save: expected off, save PATH, connect [URL] or spawn" in capsys.readouterr().err


@needs_tsukuba
def test_bench_without_ground_truth_reports_null(tmp_path, capsys):
    scene = tmp_path / "stereo" / "tsukuba"
    scene.mkdir(parents=True)
    for name in ("im3.png", "im4.png"):
        (scene / name).symlink_to(DATA / "stereo" / "tsukuba" / name)
    assert cli.main(["bench", "stereo", "--json", "--data-dir", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["tsukuba"]  # venus and aloe are absent: skipped
    r = out["tsukuba"]
    assert r["bad1_pct"] is None and r["bad2_pct"] is None
    assert {"psnr_db", "psnr_seen_db", "ssim", "seconds"} <= set(r)
    assert set(r["baseline"]) >= {"psnr_db", "psnr_seen_db", "ssim"}
    assert r["psnr_seen_db"] > r["baseline"]["psnr_seen_db"]
