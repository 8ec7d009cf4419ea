"""Structure from motion, the geometry stage and calibration reuse, on simulated shots."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")
pytestmark = pytest.mark.unit

from pipeline.geometry import process_shot  # noqa: E402
from sim.shot import make_sim_shot  # noqa: E402
from sim.truth import load_truth  # noqa: E402
from viewsynth.camera import CameraModel, rotation_angle_deg  # noqa: E402
from viewsynth.imageio import read_rgb  # noqa: E402
from viewsynth.importers import load_calibration  # noqa: E402
from viewsynth.proxies import score_plane  # noqa: E402
from viewsynth.reuse import camera_moved  # noqa: E402
from viewsynth.scene import FOREGROUND, Plane, ShotGeometry, read_ply  # noqa: E402
from viewsynth.sfm import SfMError, SfMOptions, align_similarity, cameras_alike, pose_errors, run_sfm  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def quiet_colmap():
    pycolmap.logging.minloglevel = 2


@pytest.fixture(scope="module")
def sim_shot(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sim") / "shot1"
    make_sim_shot(d, n_cameras=6, image_size_wh=(640, 480), seed=1, supersample=1)
    return d


@pytest.fixture(scope="module")
def sim_geometry(sim_shot) -> ShotGeometry:
    return process_shot(sim_shot)


def test_sfm_recovers_simulated_poses(sim_shot, sim_geometry):
    truth = load_truth(sim_shot)
    err = pose_errors(sim_geometry.cameras, truth["cameras"])
    assert err["registered"] == 6 and sim_geometry.dropped == []
    assert err["rotation_error_deg_median"] <= 0.5
    assert err["center_error_pct_median"] <= 1.0
    assert sim_geometry.source == "sfm"
    assert 0 < sim_geometry.reprojection_error_px < 1.5
    assert set(sim_geometry.stages_s) >= {"features", "matching", "mapping", "proxies"}


def test_geometry_of_simulated_shot(sim_shot, sim_geometry):
    """Order left to right, files written, foreground points on the true subject."""
    g = sim_geometry
    assert g.layout == "arc"
    assert g.order == sorted(load_truth(sim_shot)["cameras"])  # cam00 is the leftmost
    loaded = ShotGeometry.load(sim_shot)
    assert loaded.order == g.order and len(loaded.points) == len(g.points)
    assert loaded.plane_kind == g.plane_kind and set(loaded.plane_candidates) == {"paper", "ransac"}
    pts, _, labels = read_ply(sim_shot / "points.ply")
    assert (labels == FOREGROUND).sum() >= 20 and (labels != FOREGROUND).sum() >= 20
    # the foreground points, aligned to the truth, lie near the true cylinder's surface
    truth = load_truth(sim_shot)
    common = sorted(g.cameras)
    s, R, t = align_similarity(np.array([g.cameras[c].center for c in common]),
                               np.array([truth["cameras"][c].center for c in common]))
    F = (s * (R @ g.points[g.labels == FOREGROUND].T)).T + t
    radial = np.linalg.norm(F[:, [0, 2]], axis=1)  # true axis: the world y axis through the origin
    assert np.median(np.abs(radial - 0.3)) < 0.05
    assert abs(s * g.cylinder.radius - 0.3) < 0.06
    cal = load_calibration(sim_shot / "calibration.json")
    assert set(cal) == set(g.cameras)


def test_true_plane_renders_better_than_a_wrong_one(sim_shot, sim_geometry):
    truth = load_truth(sim_shot)
    images = {c: read_rgb(sim_shot / "frames" / f"{c}.jpg") for c in truth["cameras"]}
    order = sorted(truth["cameras"])
    good = score_plane(truth["plane"], truth["cameras"], order, images, truth["cylinder"])
    wrong = score_plane(Plane([0, 0, 1.0], [0, 0, -1]), truth["cameras"], order, images, truth["cylinder"])
    assert good < 0.6 * wrong


def test_reuse_when_nothing_moved(sim_shot, sim_geometry, tmp_path):
    """The same rig again: the poses are reused and the foreground rebuilt from ORB."""
    again = tmp_path / "shot2"
    make_sim_shot(again, n_cameras=6, image_size_wh=(640, 480), seed=1, supersample=1,
                  time_ns=1_767_268_801_000_000_000)
    g = process_shot(again, previous=sim_shot)
    assert g.source == "reuse"
    assert set(g.cameras) == set(sim_geometry.cameras)
    for c in g.cameras:
        np.testing.assert_allclose(g.cameras[c].R, sim_geometry.cameras[c].R)
    assert (g.labels == FOREGROUND).sum() >= 20


def test_camera_moved_detects_a_shift_and_accepts_jpeg_noise(sim_shot):
    img = read_rgb(sim_shot / "frames" / "cam02.jpg")
    ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 70])
    noisy = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
    assert not camera_moved(img, noisy).moved
    M = np.float32([[1, 0, 12], [0, 1, 5]])
    shifted = cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), borderMode=cv2.BORDER_REFLECT)
    check = camera_moved(img, shifted)
    assert check.moved and check.shift_px > 5


def test_textureless_shot_fails_with_a_clear_error(tmp_path):
    files = {}
    rng = np.random.default_rng(0)
    for i in range(5):
        img = np.full((480, 640, 3), 120 + 5 * i, np.uint8) + rng.integers(0, 2, (480, 640, 1), dtype=np.uint8)
        p = tmp_path / f"cam{i:02d}.png"
        cv2.imwrite(str(p), img)
        files[p.stem] = p
    with pytest.raises(SfMError) as exc:
        run_sfm(files, {c: 500.0 for c in files})
    msg = str(exc.value)
    assert "too little overlap or texture" in msg
    assert "--calib" in msg  # says what to do
    assert "registered only 0 of 5" in msg


def test_partial_registration_names_the_dropped_camera(sim_shot, tmp_path):
    files = {p.stem: p for p in sorted((sim_shot / "frames").glob("*.jpg"))}
    rng = np.random.default_rng(3)
    stranger = tmp_path / "camXX.jpg"
    noise = cv2.GaussianBlur(rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), (0, 0), 2)
    cv2.imwrite(str(stranger), noise)
    files["camXX"] = stranger
    res = run_sfm(files, {c: 512.0 for c in files}, SfMOptions())
    assert res.dropped == ["camXX"]
    assert len(res.cameras) == 6


def test_sfm_command_writes_calibration_and_points(sim_shot, tmp_path):
    from nodes.cli import main

    images = tmp_path / "photos"
    images.mkdir()
    for p in (sim_shot / "frames").glob("*.jpg"):
        (images / p.name).write_bytes(p.read_bytes())
    out = tmp_path / "out"
    assert main(["sfm", str(images), "--out", str(out), "--focal-px", "512"]) == 0
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["version"] == 1 and len(cal["cameras"]) == 6
    cams = load_calibration(out / "calibration.json")
    err = pose_errors(cams, load_truth(sim_shot)["cameras"])
    assert err["rotation_error_deg_median"] <= 0.5
    pts, cols, labels = read_ply(out / "points.ply")
    assert len(pts) > 100 and cols is not None and labels is not None


def test_sfm_command_reports_textureless_as_user_error(tmp_path, capsys):
    from nodes.cli import main

    for i in range(3):
        cv2.imwrite(str(tmp_path / f"c{i}.png"), np.full((200, 300, 3), 90, np.uint8))
    assert main(["sfm", str(tmp_path), "--out", str(tmp_path / "o")]) != 0
    assert "too little overlap or texture" in capsys.readouterr().err


def test_convention_similarity_alignment():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(10, 3))
    ang = 0.7
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    dst = 2.5 * src @ R.T + [1, 2, 3]
    s, R2, t = align_similarity(src, dst)
    assert s == pytest.approx(2.5) and np.allclose(R2, R) and np.allclose(t, [1, 2, 3])
    # pose_errors is zero for a scaled, moved copy of a rig
    # world' = 3 R X + tw  ->  cam_from_world' = (R_c R^T, 3 t_c - R_c R^T tw)
    tw = np.array([0.5, -1.0, 2.0])
    cams = {f"c{i}": CameraModel(f"c{i}", (640, 480), np.eye(3), R=np.eye(3), t=rng.normal(size=3)) for i in range(4)}
    moved = {k: CameraModel(k, c.image_size_wh, c.K, R=c.R @ R.T, t=3 * c.t - c.R @ R.T @ tw) for k, c in cams.items()}
    e = pose_errors(moved, cams)
    assert e["rotation_error_deg_median"] < 1e-9 and e["center_error_pct_median"] < 1e-6


def test_convention_rotation_angle_deg():
    """rotation_angle_deg(R_a, R_b) is the angle of R_a R_b^T, exact to rounding at 0, tiny and 180 degrees."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    for deg in (0.0, 1e-7, 1e-3, 37.0, 179.999, 180.0):
        axis = rng.normal(size=3)
        Rb = Rotation.random(random_state=rng).as_matrix()
        Ra = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix() @ Rb
        assert rotation_angle_deg(Ra, Rb) == pytest.approx(deg, abs=1e-10)
    assert rotation_angle_deg(np.eye(3), np.eye(3)) == 0.0
    batch = Rotation.random(5, random_state=rng).as_matrix()
    assert np.allclose(rotation_angle_deg(batch, np.eye(3)), np.degrees(Rotation.from_matrix(batch).magnitude()))
    with pytest.raises(ValueError, match="3, 3"):
        rotation_angle_deg(np.eye(4), np.eye(3))


def test_cameras_alike():
    assert cameras_alike({"a": (800, 600), "b": (800, 600)}, {"a": 640, "b": 641})
    assert not cameras_alike({"a": (800, 600), "b": (640, 480)}, {})
    assert not cameras_alike({"a": (800, 600), "b": (800, 600)}, {"a": 640, "b": 900})


def test_person_seen_by_4_cameras_gets_a_cylinder_around_it(tmp_path, caplog):
    """The walking person at 400x300 by 4 cameras: structure from motion triangulates 1 point on
    the weakly textured figure against ~300 on the wall (the geometry stage stopped on it). The
    SIFT points matched along the solved cameras' epipolar lines join (logged), and the cylinder
    stands around the figure in every camera: it holds most of the true silhouette (the render
    stage's ``enclose_masks`` grows it to the rest) and does not fill the frame (measured: 98 %
    of the silhouette, an image 4.5 times its area)."""
    import logging

    import cv2

    from pipeline.geometry import process_shot
    from sim.shot import DEFAULT_SHOT_TIME_NS
    from viewsynth.proxies import cylinder_mask

    d = tmp_path / "person4"
    make_sim_shot(d, n_cameras=4, image_size_wh=(400, 300), subject="person",
                  time_ns=DEFAULT_SHOT_TIME_NS + 700_000_000)
    with caplog.at_level(logging.WARNING, logger="freezeframe.geometry"):
        geo = process_shot(d, save=False)
    assert any("foreground points" in r.getMessage() for r in caplog.records)
    assert geo.source == "sfm" and len(geo.cameras) == 4
    for cam_id, cam in geo.cameras.items():
        truth = cv2.imread(str(d / "truth" / "masks" / f"{cam_id}.png"), cv2.IMREAD_GRAYSCALE) > 127
        inside = cylinder_mask(geo.cylinder, cam, dilate_px=0) > 0
        assert (truth & inside).sum() >= 0.75 * truth.sum(), cam_id
        assert inside.sum() <= 6 * truth.sum(), cam_id
