"""Virtual camera path: ordering, smoothness, rotation averaging, reproduction of real cameras."""

from __future__ import annotations

import numpy as np
import pytest

from viewsynth.camera import CameraModel, rotation_angle_deg
from viewsynth.path import (PathError, gaussian_rotation, look_at_rotation, make_path, path_parameter,
                            project_to_so3)
from viewsynth.scene import Cylinder, Plane, ShotGeometry

pytestmark = pytest.mark.unit

UP = np.array([0.0, -1.0, 0.0])  # world y down, as in the simulator
TARGET = np.array([0.0, 0.0, 0.0])


def _rig(n=6, arc_deg=60.0, radius=3.0, ring=False, size=(800, 600), jitter=0.0, seed=0):
    """Cameras on an arc (z < 0, looking at the origin) or a full ring, with small roll/yaw jitter."""
    rng = np.random.default_rng(seed)
    w, h = size
    cams = {}
    # an arc's cameras are evenly spaced along x (so frame k * m of a path lands on a camera)
    half = radius * np.sin(np.radians(arc_deg / 2))
    angles = np.linspace(0, 360, n, endpoint=False) if ring else np.degrees(np.arcsin(np.linspace(-half, half, n) / radius))
    for i, a in enumerate(np.radians(angles)):
        C = np.array([radius * np.sin(a), -0.6 + 0.1 * np.cos(2 * a), -radius * np.cos(a)])
        R = look_at_rotation(C, TARGET + jitter * rng.normal(size=3), UP)
        f = 0.8 * w * (1 + 0.05 * (i % 2))  # intrinsics that differ between cameras
        K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
        cams[f"c{i}"] = CameraModel(f"c{i}", size, K, np.zeros(5), R, -R @ C)
    rig = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])  # x right, y up, z towards the subject
    order = list(cams) if ring else sorted(cams, key=lambda c: cams[c].center[0])
    return ShotGeometry(cameras=cams, order=order, layout="ring" if ring else "arc", points=np.zeros((0, 3)),
                        colors=np.zeros((0, 3), np.uint8), labels=np.zeros(0, np.int8),
                        cylinder=Cylinder([0, 0, 0], UP, 0.3, 0.85), plane=Plane([0, 0, 2.0], [0, 0, -1.0]),
                        up=UP, rig_from_world=rig, rig_origin=np.zeros(3))


def test_project_to_so3_is_a_rotation_and_fixes_rotations():
    rng = np.random.default_rng(1)
    for _ in range(20):
        M = rng.normal(size=(3, 3))
        R = project_to_so3(M)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-10)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-10)
    R0 = look_at_rotation(np.array([1.0, -0.5, -3.0]), TARGET, UP)
    assert np.allclose(project_to_so3(R0), R0, atol=1e-12)
    assert np.allclose(project_to_so3(2.5 * R0), R0, atol=1e-12)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        project_to_so3(np.eye(4))


def test_weighted_sum_of_rotations_is_not_a_rotation_but_the_average_is():
    geo = _rig(5, jitter=0.2)
    C = np.array([c.center for c in geo.cameras.values()])
    Rs = np.array([c.R for c in geo.cameras.values()])
    mid = 0.5 * (C[1] + C[2])
    raw = 0.5 * (Rs[1] + Rs[2])
    assert abs(np.linalg.det(raw) - 1.0) > 1e-4  # the plain weighted sum is not in SO(3)
    R = gaussian_rotation(mid, C, Rs, sigma=0.5)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-10) and np.linalg.det(R) == pytest.approx(1.0)
    # halfway between two cameras: about halfway between their rotations
    a, b = rotation_angle_deg(R, Rs[1]), rotation_angle_deg(R, Rs[2])
    assert a == pytest.approx(b, rel=0.25) and a + b == pytest.approx(rotation_angle_deg(Rs[1], Rs[2]), rel=0.1)


@pytest.mark.parametrize("ring", [False, True])
def test_every_virtual_rotation_is_orthonormal_with_determinant_one(ring):
    geo = _rig(6 if not ring else 8, ring=ring, jitter=0.15)
    path = make_path(geo, n_frames=97)
    assert len(path) == 97
    for cam in path.cameras:
        assert np.allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(cam.R) == pytest.approx(1.0, abs=1e-9)
        assert not np.any(cam.dist)


@pytest.mark.parametrize("ring", [False, True])
def test_virtual_camera_at_a_real_camera_reproduces_it(ring):
    n = 5 if not ring else 8
    geo = _rig(n, ring=ring, jitter=0.15)
    # (n - 1) * 6 + 1 frames put a virtual camera exactly on every real camera of the arc;
    # a full loop over n cameras needs n * 6 + 1.
    frames = (n - 1) * 6 + 1 if not ring else n * 6 + 1
    path = make_path(geo, n_frames=frames)
    for i, name in enumerate(geo.order):
        real = geo.cameras[name]
        v = path.cameras[i * 6]
        assert np.allclose(v.center, real.center, atol=1e-9), name
        assert np.abs(v.R - real.R).max() < 1e-9, name
        assert np.allclose(v.K, real.K, atol=1e-6), name
        assert path.order[path.sources[i * 6, 0]] == name and path.weights[i * 6, 0] == pytest.approx(1.0)


def test_without_the_exact_correction_the_gaussian_average_misses_the_end_cameras():
    geo = _rig(5, jitter=0.15)
    path = make_path(geo, n_frames=25, exact=False, sigma=1.0)
    real = geo.cameras[geo.order[0]]
    assert rotation_angle_deg(path.cameras[0].R, real.R) > 0.05  # what the exact correction is for


def test_arc_path_is_ordered_left_to_right_uniform_and_smooth():
    geo = _rig(6, jitter=0.1)
    path = make_path(geo, n_frames=120)
    rig = geo.rig_from_world
    x = (path.centers - geo.rig_origin) @ rig.T
    steps = np.diff(x[:, 0])
    assert np.all(steps > 0)  # left to right
    assert np.allclose(steps, steps.mean(), rtol=1e-9)  # uniform along the rig's x axis
    # smooth: the second difference of positions is small against the step, no kinks at cameras
    d2 = np.linalg.norm(np.diff(path.centers, 2, axis=0), axis=1)
    assert d2.max() < 0.05 * np.linalg.norm(np.diff(path.centers, axis=0), axis=1).mean()
    # orientation changes smoothly: no step much larger than the typical one
    rot_steps = np.array([rotation_angle_deg(a.R, b.R) for a, b in zip(path.cameras[:-1], path.cameras[1:])])
    assert rot_steps.max() < 2.5 * np.median(rot_steps)
    # the source weights change continuously (no jump at the switch from one camera to the next)
    w_near = np.array([dict(zip(path.sources[k], path.weights[k])).get(path.sources[k, 0]) for k in range(len(path))])
    assert np.all(w_near >= 0.5 - 1e-9)
    assert len(path.switch_frames()) == 5


def test_ring_full_loop_closes_and_stays_on_the_ring():
    geo = _rig(8, ring=True, jitter=0.05)
    path = make_path(geo, n_frames=81)
    assert path.closed
    assert np.allclose(path.cameras[0].center, path.cameras[-1].center, atol=1e-9)
    r = np.hypot(path.centers[:, 0], path.centers[:, 2])
    assert np.allclose(r, 3.0, atol=0.02)  # on the circle through the cameras
    az = np.unwrap(np.arctan2(path.centers[:, 0], -path.centers[:, 2]))
    assert np.all(np.diff(az) * np.sign(az[-1] - az[0]) > 0)
    assert abs(az[-1] - az[0]) == pytest.approx(2 * np.pi, abs=1e-6)


def test_ring_arc_of_adjacent_cameras():
    geo = _rig(8, ring=True)
    path = make_path(geo, n_frames=21, cameras=["c2", "c3", "c4"])
    assert not path.closed
    assert np.allclose(path.cameras[0].center, geo.cameras["c2"].center, atol=1e-9)
    assert np.allclose(path.cameras[-1].center, geo.cameras["c4"].center, atol=1e-9)
    with pytest.raises(PathError, match="azimuth order"):
        make_path(geo, n_frames=10, cameras=["c2", "c4", "c3"])


def test_look_at_mode_aims_at_the_foreground_centre():
    geo = _rig(5)
    path = make_path(geo, n_frames=30, orientation="look-at")
    for cam in path.cameras:
        uv, z = cam.project(geo.cylinder.center[None])
        assert z[0] > 0
        assert np.allclose(uv[0], cam.K[:2, 2], atol=1e-6)
        assert cam.R[1] @ UP < 0  # image y points down the world up


def test_loop_and_easing_and_frame_count():
    u = path_parameter(11, loop=True)
    assert u[0] == 0 and u[5] == pytest.approx(1.0) and u[-1] == pytest.approx(0.0)
    e = path_parameter(101, easing="smoothstep")
    assert e[1] < 0.5 * (1 / 100) and e[50] == pytest.approx(0.5)  # slow at the start, halfway at half time
    geo = _rig(4)
    assert len(make_path(geo, duration_s=2.0, fps=25)) == 50
    p = make_path(geo, n_frames=21, loop=True)
    assert np.allclose(p.cameras[0].center, p.cameras[-1].center)
    with pytest.raises(PathError, match="easing"):
        make_path(geo, n_frames=5, easing="bounce")
    with pytest.raises(PathError, match="frames or a duration"):
        make_path(geo)


def test_intrinsics_interpolate_between_cameras_and_scale_to_the_output():
    geo = _rig(3)  # c0, c2 have f = 640, c1 has f = 672
    path = make_path(geo, n_frames=5)
    fx = [c.K[0, 0] for c in path.cameras]
    assert fx[0] == pytest.approx(640) and fx[2] == pytest.approx(672) and 640 < fx[1] < 672
    half = make_path(geo, n_frames=5, image_size_wh=(400, 300))
    assert half.cameras[2].K[0, 0] == pytest.approx(336) and half.cameras[2].image_size_wh == (400, 300)


def test_arc_cameras_out_of_order_are_refused():
    geo = _rig(4)
    geo.order = [geo.order[1], geo.order[0]] + geo.order[2:]
    with pytest.raises(PathError, match="left to right"):
        make_path(geo, n_frames=10)


def test_subject_orientation_passes_through_the_real_cameras_and_keeps_the_subject_in_view():
    # a 4-camera ring, 90 degrees apart, each camera aimed 0.3 m off the subject (as real cameras
    # are): the Gaussian average between two such cameras looks past the subject
    geo = _rig(4, ring=True, jitter=0.3, seed=3)
    subject = np.array([0.0, 0.0, 0.0])
    m = 30  # frames per span: frame k * m is at a real camera
    for orientation in ("gaussian", "subject"):
        path = make_path(geo, n_frames=4 * m + 1, orientation=orientation, target=subject, full_loop=True)
        for i, c in enumerate(path.order):
            real = geo.cameras[c]
            assert rotation_angle_deg(path.cameras[i * m].R, real.R) < 1e-6, (orientation, c)
        off = []
        for v in path.cameras:
            uv, _ = v.project(subject[None])
            off.append(np.linalg.norm(uv[0] - np.array(v.image_size_wh) / 2))
        if orientation == "subject":
            # the subject stays within the real cameras' own offsets from the image centre
            real_off = [np.linalg.norm(geo.cameras[c].project(subject[None])[0][0] - np.array([400, 300])) for c in path.order]
            assert max(off) <= max(real_off) + 1.0
    # the check above is not vacuous: the paper's average looks farther off between these cameras
    gauss = make_path(geo, n_frames=4 * m + 1, orientation="gaussian", full_loop=True)
    g_off = max(np.linalg.norm(v.project(subject[None])[0][0] - np.array([400, 300])) for v in gauss.cameras)
    assert g_off > max(off) + 5.0


def test_dwell_pace_is_slow_at_the_cameras_and_keeps_the_knots():
    from viewsynth.path import DWELL_STRENGTH, dwell_coordinate

    knots = np.array([0.0, 1.0, 3.0])
    u = np.linspace(0.0, 3.0, 3001)
    q = dwell_coordinate(u, knots)
    assert np.allclose(dwell_coordinate(knots, knots), knots)
    assert np.all(np.diff(q) >= 0)
    speed = np.gradient(q, u)
    at_knot = speed[np.argmin(np.abs(u - 1.0)) + 1]
    half_way = speed[np.argmin(np.abs(u - 2.0))]
    assert at_knot == pytest.approx(1 - DWELL_STRENGTH, abs=0.01)
    assert half_way == pytest.approx(1 + DWELL_STRENGTH, abs=0.01)
    assert np.allclose(dwell_coordinate(u[::-1], knots[::-1]), q[::-1])
    geo = _rig(4, ring=True)
    with pytest.raises(PathError, match="pace"):
        make_path(geo, n_frames=10, pace="fast")
