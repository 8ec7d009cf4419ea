"""The room's floor and walls fitted to points (``viewsynth.roomfit``) and the room's ray
intersection with wall planes (``viewsynth.render.intersect_room``, ``background_ray_maps``).

The synthetic room: a box 8 m x 6 m (x from -3.5 to 4.5, y from -2.5 to 3.5), the floor at
z = 0, up = +z; a subject (a cylinder of radius 0.3 m, 1.8 m tall) off the box's centre; four
cameras on a ring of radius 2.5 m at 1.7 m height. 150 points on each wall and 300 on the floor
with 1 cm Gaussian noise, 200 outliers uniform in the box, 400 points on the subject's surface.
With n inliers of noise sigma the least-squares plane's offset error is about sigma / sqrt(n)
(under 1 mm here) and its tilt about sigma / (sqrt(n) x half the inliers' extent) (under 0.1
degree): the stated tolerance of 1 cm and 1 degree is 10x that, for the inlier threshold (3.75 cm
= 1.5 % of the ring's radius) letting a few outliers in.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import pipeline.render as pr
from tests.test_background_maps import BG_MAP_TOL_PX, _camera, _check_against_exact, _full
from viewsynth.camera import CameraModel
from viewsynth.path import look_at_rotation
from viewsynth.render import (ROOM_CYLINDER, ROOM_FLOOR, ROOM_WALL0, Room, background_ray_maps, intersect_room,
                              pixel_rays)
from viewsynth.roomfit import fit_room_planes
from viewsynth.scene import Cylinder, Plane

pytestmark = pytest.mark.unit

UP = np.array([0.0, 0.0, 1.0])
X0, X1, Y0, Y1, HEIGHT_M = -3.5, 4.5, -2.5, 3.5, 3.0
SUBJECT = Cylinder([0.3, 0.2, 0.9], UP, 0.3, 0.9)
RING_M, CAM_Z_M = 2.5, 1.7
CAMERAS = np.array([[SUBJECT.center[0] + RING_M * np.cos(a), SUBJECT.center[1] + RING_M * np.sin(a), CAM_Z_M]
                    for a in np.radians([10, 100, 190, 280])])
# inward normals: each wall faces the subject
TRUE_WALLS = [Plane([X0, 0, 0], [1, 0, 0]), Plane([X1, 0, 0], [-1, 0, 0]),
              Plane([0, Y0, 0], [0, 1, 0]), Plane([0, Y1, 0], [0, -1, 0])]
TOL_M, TOL_DEG = 0.01, 1.0


def _box_points(rng, noise_m=0.01, per_wall=150, floor=300, outliers=200, subject=400):
    u = rng.uniform
    walls = [np.c_[np.full(per_wall, X0), u(Y0, Y1, per_wall), u(0, HEIGHT_M, per_wall)],
             np.c_[np.full(per_wall, X1), u(Y0, Y1, per_wall), u(0, HEIGHT_M, per_wall)],
             np.c_[u(X0, X1, per_wall), np.full(per_wall, Y0), u(0, HEIGHT_M, per_wall)],
             np.c_[u(X0, X1, per_wall), np.full(per_wall, Y1), u(0, HEIGHT_M, per_wall)]]
    ground = np.c_[u(X0, X1, floor), u(Y0, Y1, floor), np.zeros(floor)]
    clean = np.vstack(walls + [ground])
    clean += rng.normal(0, noise_m, clean.shape)
    junk = np.c_[u(X0, X1, outliers), u(Y0, Y1, outliers), u(0, HEIGHT_M, outliers)]
    a = u(0, 2 * np.pi, subject)
    body = np.c_[SUBJECT.center[0] + SUBJECT.radius * np.cos(a), SUBJECT.center[1] + SUBJECT.radius * np.sin(a),
                 u(0, 2 * SUBJECT.half_height, subject)]
    return np.vstack([clean, junk, body])


def _angle_deg(a, b):
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)))


def _offset_m(fitted: Plane, true: Plane):
    """Distance of the true plane's point from the fitted plane (the planes' normals agree)."""
    return abs(float((true.point - fitted.point) @ fitted.normal))


def test_box_room_with_noise_and_outliers_recovers_floor_and_four_walls():
    fit = fit_room_planes(_box_points(np.random.default_rng(1)), UP, SUBJECT, CAMERAS)
    assert fit.supported and fit.floor is not None
    assert _angle_deg(fit.floor.normal, UP) < TOL_DEG and abs(float(fit.floor.point @ UP)) < TOL_M
    assert len(fit.walls) == 4, fit.reasons
    for true in TRUE_WALLS:
        best = min(fit.walls, key=lambda w: _angle_deg(w.normal, true.normal))
        assert _angle_deg(best.normal, true.normal) < TOL_DEG  # also the normal's sign: into the room
        assert _offset_m(best, true) < TOL_M
    # nearest the subject first (the walls at 2.7, 3.3, 3.8 and 4.2 m from it)
    dists = [float((SUBJECT.center - w.point) @ w.normal) for w in fit.walls]
    assert dists == sorted(dists)
    assert min(fit.floor_inliers, *fit.wall_inliers) >= 140  # the planes' own points, not the subject's


def test_too_few_points_give_the_reason_and_no_plane():
    fit = fit_room_planes(_box_points(np.random.default_rng(2))[::120], UP, SUBJECT, CAMERAS)  # 13 points
    assert not fit.supported and fit.floor is None and fit.walls == ()
    assert len(fit.reasons) == 2
    assert fit.reasons[0].startswith("floor:") and "need 15" in fit.reasons[0]
    assert fit.reasons[1].startswith("wall:") and "need 15" in fit.reasons[1]


def test_the_subject_does_not_become_a_wall():
    pts = _box_points(np.random.default_rng(3), per_wall=0, floor=0, outliers=0, subject=2000)
    fit = fit_room_planes(pts, UP, SUBJECT, CAMERAS)
    assert not fit.supported and fit.points_used == 0 and fit.reasons


def test_a_wall_that_cuts_the_cameras_ring_is_refused():
    # a dense plane of points at x = 1.5 m, between the subject and the camera at +x (2.8 m)
    rng = np.random.default_rng(4)
    pts = np.c_[np.full(400, 1.5), rng.uniform(-2, 2, 400), rng.uniform(0, 3, 400)]
    fit = fit_room_planes(pts, UP, SUBJECT, CAMERAS)
    assert fit.walls == () and "cuts the cameras' ring" in fit.reasons[-1]


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        fit_room_planes(np.zeros((5, 2)), UP, SUBJECT, CAMERAS)
    with pytest.raises(ValueError, match="camera_centres"):
        fit_room_planes(np.zeros((5, 3)), UP, SUBJECT, np.zeros((0, 3)))


# --------------------------------------------------------------------------- the room's rays

# one wall plane at x = -3 (facing +x) and one at y = 2.5 (facing -y); the cylinder (radius 4
# around the origin) elsewhere
ROOM = Room(Plane([0.0, 0.0, 0.0], UP), np.array([0.0, 0.0, 1.0]), 4.0,
            [Plane([-3.0, 0.0, 0.0], [1.0, 0.0, 0.0]), Plane([0.0, 2.5, 0.0], [0.0, -1.0, 0.0])])


def test_rays_meet_the_floor_then_the_nearest_wall_plane_then_the_cylinder():
    o = np.array([0.0, 0.0, 1.5])
    dirs = np.array([[-1.0, 0.0, 0.0],   # the x = -3 wall
                     [0.0, 1.0, 0.0],    # the y = 2.5 wall
                     [-1.0, 1.0, 0.0],   # both: y = 2.5 at 2.5 x sqrt 2, x = -3 at 3 x sqrt 2
                     [1.0, 0.0, 0.0],    # no plane: the cylinder at x = 4
                     [-1.0, 0.0, -0.4],  # down: the wall at z = 0.3 before the floor (at x = -3.75)
                     [-1.0, 0.0, -0.6],  # down: the floor at x = -2.5, before the wall
                     [1.0, 0.3, 0.0],    # the y = 2.5 wall at x = 8.3, past the cylinder: a plane wall reaches on
                     [0.0, 0.0, 1.0]])   # straight up: the cylinder's far root does not exist
    X, ok, piece = intersect_room(o, dirs, ROOM)
    assert ok[:7].all() and not ok[7]
    assert list(piece[:7]) == [ROOM_WALL0, ROOM_WALL0 + 1, ROOM_WALL0 + 1, ROOM_CYLINDER, ROOM_WALL0, ROOM_FLOOR,
                               ROOM_WALL0 + 1]
    np.testing.assert_allclose(X[0], [-3.0, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(X[1], [0.0, 2.5, 1.5], atol=1e-12)
    np.testing.assert_allclose(X[2], [-2.5, 2.5, 1.5], atol=1e-12)
    np.testing.assert_allclose(X[3], [4.0, 0.0, 1.5], atol=1e-12)
    np.testing.assert_allclose(X[4], [-3.0, 0.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(X[5], [-2.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(X[6], [2.5 / 0.3, 2.5, 1.5], atol=1e-9)
    # a wall plane the origin stands behind is not seen from it: from x = -3.5 the -x ray meets the cylinder
    X, ok, piece = intersect_room(np.array([-3.5, 0.0, 1.5]), dirs[:1], ROOM)
    assert ok[0] and piece[0] == ROOM_CYLINDER and np.isclose(np.hypot(*X[0, :2]), 4.0)


def test_without_walls_the_room_is_the_floor_and_the_cylinder():
    bare = Room(ROOM.floor, ROOM.center, ROOM.radius)
    X, ok, piece = intersect_room(np.array([0.0, 0.0, 1.5]), np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]), bare)
    assert list(piece) == [ROOM_CYLINDER, ROOM_FLOOR] and ok.all()
    np.testing.assert_allclose(X, [[-4.0, 0.0, 1.5], [0.0, 0.0, 0.0]], atol=1e-12)
    assert bare.to_dict()["walls"] == [] and len(ROOM.to_dict()["walls"]) == 2


def test_each_wall_plane_is_its_own_piece_in_the_coarse_maps():
    # the virtual camera looks into the corner of the two wall planes above the floor; the
    # source beside it: every crease (floor/wall, wall/wall, wall/cylinder) exact
    virtual = _camera("v", [0.5, -0.5, 1.4], [-3.0, 2.5, 0.8])
    source = _camera("s", [0.9, -0.9, 1.5], [-2.8, 2.2, 1.0])
    _, _, lab = background_ray_maps(virtual, [source], [None], ROOM, *_full(virtual))
    assert {ROOM_FLOOR, ROOM_WALL0, ROOM_WALL0 + 1} <= set(np.unique(lab))
    worst, frac, creases = _check_against_exact(
        lambda xs, ys: background_ray_maps(virtual, [source], [None], ROOM, xs, ys), virtual)
    assert creases > 20
    assert worst <= 2 * BG_MAP_TOL_PX
    assert frac < 0.3, f"{frac:.0%} of the pixels computed exactly: the grid saves little"


# --------------------------------------------------------------------------- the renderer's room

def _ring_cameras():
    return {f"c{i}": _camera(f"c{i}", C, SUBJECT.center) for i, C in enumerate(CAMERAS)}


def test_room_for_takes_the_planes_the_points_support_and_keeps_the_cylinder_otherwise(monkeypatch):
    cams = _ring_cameras()
    # the subject's cylinder ends 20 cm above the floor: the fitted floor replaces its bottom
    lifted = Cylinder(SUBJECT.center + 0.2 * UP, UP, SUBJECT.radius, SUBJECT.half_height)
    room = pr.room_for(cams, lifted, None, points=_box_points(np.random.default_rng(5)))
    assert len(room.walls) == 4 and room.reasons == []
    assert abs(float(room.floor.point @ UP)) < TOL_M
    assert room.radius == pytest.approx(1.05 * RING_M)
    # too few points: the floor at the cylinder's bottom (no masks), no wall plane, the reasons kept
    room = pr.room_for(cams, SUBJECT, None, points=_box_points(np.random.default_rng(5))[::120])
    assert room.walls == [] and len(room.reasons) == 2
    np.testing.assert_allclose(room.floor.point, SUBJECT.center - SUBJECT.half_height * UP)
    monkeypatch.setattr(pr, "ROOM_FROM_POINTS", False)
    room = pr.room_for(cams, SUBJECT, None, points=_box_points(np.random.default_rng(5)))
    assert room.walls == [] and room.reasons == []


def _box_colour(X):
    x, y, z = X[..., 0], X[..., 1], X[..., 2]
    return np.stack([128 + 70 * np.sin(2.1 * x + 0.9 * z) * np.cos(1.7 * y - 1.1 * z),
                     120 + 60 * np.cos(1.3 * x + 0.8 * y + 1.7 * z), 110 + 50 * np.sin(2.9 * y - x + 1.3 * z)], -1)


def _trace_box(cam):
    """(H, W, 3) uint8: the box room (floor and four walls, no ceiling) seen by ``cam``."""
    d, o = pixel_rays(cam), cam.center
    lam = np.full(d.shape[:-1], np.inf)
    for p in TRUE_WALLS + [Plane([0.0, 0.0, 0.0], UP)]:
        with np.errstate(divide="ignore", invalid="ignore"):
            lp = ((p.point - o) @ p.normal) / (d @ p.normal)
        lam = np.where((lp > 0) & (lp < lam), lp, lam)
    return np.clip(np.rint(_box_colour(o + lam[..., None] * d)), 0, 255).astype(np.uint8)


def _ring_camera(name, az_deg, size=(320, 240)):
    a, c = np.radians(az_deg), SUBJECT.center
    C = np.array([c[0] + RING_M * np.cos(a), c[1] + RING_M * np.sin(a), CAM_Z_M])
    w, h = size
    K = np.array([[0.6 * w, 0, w / 2 - 0.5], [0, 0.6 * w, h / 2 - 0.5], [0, 0, 1]])
    R = look_at_rotation(C, c, UP)
    return CameraModel(name, size, K, np.zeros(5), R, -R @ C)


def test_the_fitted_room_carries_a_photo_to_a_view_45_degrees_away_as_the_true_planes_do():
    # the photo of the camera at 10 degrees brought through the room to a view at 55 degrees and
    # compared with the ray-traced view where the room covers it. Through the true planes the
    # error is the resampling of the texture alone (measured 33.4 dB); the fitted planes are
    # within a few mm of them, well under a tenth of a pixel at 3-5 m with f = 192 px, so within
    # 0.5 dB; the cylinder wall puts the walls up to a metre off (measured 20.8 dB).
    cams = {f"c{i}": _ring_camera(f"c{i}", a) for i, a in enumerate([10, 100, 190, 280])}
    virtual, src = _ring_camera("v", 55), cams["c0"]
    photo, truth = _trace_box(src), _trace_box(virtual).astype(np.float64)
    cylinder = pr.room_for(cams, SUBJECT, None)
    fitted = pr.room_for(cams, SUBJECT, None, points=_box_points(np.random.default_rng(5)))
    exact = Room(Plane([0.0, 0.0, 0.0], UP), SUBJECT.center, cylinder.radius, TRUE_WALLS)

    def psnr(room):
        mx, my, lab = background_ray_maps(virtual, [src], [None], room, *_full(virtual))
        w, h = src.image_size_wh
        ok = (lab[0] > 0) & (mx[0] > -1) & (mx[0] < w) & (my[0] > -1) & (my[0] < h)  # the source sees it
        assert ok.mean() > 0.6  # the two views share most of the room
        out = cv2.remap(photo, mx[0], my[0], cv2.INTER_LINEAR).astype(np.float64)
        return 10 * np.log10(255.0**2 / np.mean((out - truth)[ok] ** 2))

    p_exact, p_fitted, p_cylinder = psnr(exact), psnr(fitted), psnr(cylinder)
    assert len(fitted.walls) == 4 and cylinder.walls == []
    assert p_fitted > p_exact - 0.5 and p_exact > 30.0
    assert p_fitted > p_cylinder + 10.0, (p_fitted, p_cylinder)
