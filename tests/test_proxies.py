"""Rig frame, camera order, k-means split and the proxies on synthetic clouds with outliers."""

from __future__ import annotations

import numpy as np
import pytest

from sim.scene import arc_rig, look_at_pose
from viewsynth.camera import CameraModel
from viewsynth.proxies import (ThinForeground, aim_cylinder, build_geometry, fit_cylinder, kmeans, look_at_point,
                               paper_plane, ransac_plane, rig_frame, rig_layout, rig_up, robust_inliers,
                               split_foreground)
from viewsynth.scene import BACKGROUND, FOREGROUND, ShotGeometry

pytestmark = pytest.mark.unit

UP = np.array([0.0, -1.0, 0.0])  # the simulated world's y is down


def synthetic_scene(n_fg=400, n_bg=1500, n_out=40, seed=0):
    """A 0.3 m x 1.7 m cylinder at the origin (its visible front half), a 12 m wall 2 m behind, gross outliers."""
    rng = np.random.default_rng(seed)
    phi = rng.uniform(-0.6 * np.pi, 0.6 * np.pi, n_fg)  # the front, facing the rig at -z
    fg = np.stack([0.3 * np.sin(phi), rng.uniform(-0.85, 0.85, n_fg), -0.3 * np.cos(phi)], axis=1)
    bg = np.stack([rng.uniform(-6, 6, n_bg), rng.uniform(-4, 2, n_bg), np.full(n_bg, 2.0)], axis=1)
    bg += rng.normal(scale=0.005, size=bg.shape)
    out = rng.normal(scale=30.0, size=(n_out, 3)) + [0, 0, 40.0]
    pts = np.vstack([fg, bg, out])
    truth = np.concatenate([np.ones(n_fg, int), np.zeros(n_bg, int), -np.ones(n_out, int)])
    return pts, truth


def ring_rig(n=8, radius=3.0, height=1.5, roll_deg=0.0, skip=()):
    cams = {}
    for i in range(n):
        if i in skip:
            continue
        a = 2 * np.pi * i / n
        C = np.array([radius * np.sin(a), -height, -radius * np.cos(a)])
        R, t = look_at_pose(C, np.zeros(3))
        r = np.radians(roll_deg * (1 if i % 2 else -1))
        Rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
        cams[f"r{i}"] = CameraModel(f"r{i}", (640, 480), [[500, 0, 320], [0, 500, 240], [0, 0, 1]], R=Rz @ R, t=Rz @ t)
    return cams


def test_kmeans_separates_two_blobs_deterministically():
    rng = np.random.default_rng(1)
    X = np.vstack([rng.normal(0, 0.2, (100, 3)), rng.normal(5, 0.2, (60, 3))])
    lab, C = kmeans(X, 2, seed=0)
    assert len(set(lab[:100])) == 1 and len(set(lab[100:])) == 1 and lab[0] != lab[-1]
    lab2, _ = kmeans(X, 2, seed=0)
    assert np.array_equal(lab, lab2)
    with pytest.raises(ValueError, match="N >= k"):
        kmeans(X[:1], 2)


def test_split_and_cylinder_on_a_cloud_with_outliers():
    pts, truth = synthetic_scene()
    keep = robust_inliers(pts)
    assert not keep[truth == -1].any() or keep[truth == -1].mean() < 0.2  # gross outliers dropped
    assert keep[truth >= 0].all()
    cams = arc_rig(8)
    R, origin, layout, order = rig_frame(cams)
    p, t = pts[keep], truth[keep]
    lab = split_foreground(p, R, rig_up(cams), np.zeros(3), layout)
    fg = lab == FOREGROUND
    assert (t[fg] == 1).mean() > 0.97 and fg[t == 1].mean() > 0.97
    cyl = fit_cylinder(p[fg], rig_up(cams), toward=origin)
    assert cyl.radius == pytest.approx(0.3, rel=0.15)
    assert cyl.half_height == pytest.approx(0.85, rel=0.1)
    assert np.linalg.norm(cyl.center) < 0.06  # the axis, not the visible front surface (0.3 m nearer)
    assert abs(cyl.axis @ UP) > 0.999


def test_cylinder_ignores_outliers():
    rng = np.random.default_rng(2)
    phi = rng.uniform(0, 2 * np.pi, 500)
    pts = np.stack([0.5 * np.cos(phi), rng.uniform(0, 2, 500), 0.5 * np.sin(phi)], axis=1)
    outliers = rng.uniform(-50, 50, (25, 3))
    cyl = fit_cylinder(np.vstack([pts, outliers]), [0, 1.0, 0])
    assert cyl.radius == pytest.approx(0.5, rel=0.1)
    assert cyl.half_height == pytest.approx(1.0, rel=0.1)
    assert np.linalg.norm(cyl.center - [0, 1, 0]) < 0.05


def test_planes_paper_and_ransac():
    pts, truth = synthetic_scene()
    cams = arc_rig(8)
    R, origin, _, _ = rig_frame(cams)
    bg = pts[truth == 0]
    noisy = np.vstack([bg, np.random.default_rng(0).uniform(-3, 3, (150, 3))])  # 10 % clutter
    paper = paper_plane(noisy, R)
    np.testing.assert_allclose(paper.normal, R[2])
    assert abs(paper.normal @ [0, 0, 1]) > 0.99  # the rig's z: towards the wall
    fitted = ransac_plane(noisy, origin)
    assert abs(fitted.normal @ [0, 0, 1]) > 0.999 and fitted.normal[2] > 0
    assert abs(fitted.point[2] - 2.0) < 0.02


def test_convention_rig_frame_on_an_arc():
    cams = arc_rig(8)
    shuffled = {k: cams[k] for k in ["cam05", "cam01", "cam07", "cam00", "cam03", "cam06", "cam02", "cam04"]}
    R, origin, layout, order = rig_frame(shuffled)
    assert layout == "arc"
    assert order == sorted(cams)  # left to right
    x, y, z = R
    assert x @ np.mean([c.R[0] for c in cams.values()], axis=0) > 0.9  # x: the cameras' right
    assert y @ UP > 0.999  # y up: the true vertical although the cameras look down
    assert z @ [0, 0, 1.0] > 0.999  # z: from the rig towards the subject
    assert np.allclose(R @ R.T, np.eye(3))
    assert np.linalg.det(R) == pytest.approx(-1.0)  # x right, y up, z forward: left-handed


def test_ring_layout_order_and_up():
    cams = ring_rig(8, roll_deg=6.0)
    up = rig_up(cams)
    assert up @ UP > 0.999  # from the centres' plane, not from the rolled image axes
    R, origin, layout, order = rig_frame(cams)
    assert layout == "ring"
    idx = [int(n[1:]) for n in order]
    steps = {(b - a) % 8 for a, b in zip(idx, idx[1:])}
    assert len(steps) == 1 and steps <= {1, 7}  # adjacent cameras, one way round
    # each step goes towards the camera's own image right
    a, b = cams[order[0]], cams[order[1]]
    assert (b.center - a.center) @ a.R[0] > 0
    # an open ring starts after the gap
    open_ring = ring_rig(8, skip=(3, 4))
    _, _, layout2, order2 = rig_frame(open_ring)
    assert layout2 == "ring" and {order2[0], order2[-1]} == {"r2", "r5"}
    assert rig_layout(dict(list(arc_rig(6).items())), UP, np.zeros(3)) == "arc"


def test_build_geometry_roundtrip(tmp_path):
    pts, truth = synthetic_scene()
    cams = arc_rig(8)
    geo = build_geometry(cams, pts, source="calibration")
    assert geo.layout == "arc" and geo.order == sorted(cams)
    assert len(geo.points) < len(pts)  # the gross outliers are gone
    assert (geo.labels == FOREGROUND).sum() > 300 and (geo.labels == BACKGROUND).sum() > 1000
    assert geo.plane_kind == "paper" and set(geo.plane_candidates) == {"paper", "ransac"}
    geo.save(tmp_path)
    back = ShotGeometry.load(tmp_path)
    np.testing.assert_allclose(back.cylinder.center, geo.cylinder.center)
    assert back.plane_candidates.keys() == geo.plane_candidates.keys() and back.source == "calibration"
    with pytest.raises(ValueError, match="at least 8 points"):
        build_geometry(cams, pts[:5])


def test_visual_hull_and_silhouette_split():
    """Masks of a known cylinder seen by a ring: the hull hugs it, and the evidence puts near-subject
    clutter (a floor disc, as the Pose2Sim treadmill) in the background."""
    from viewsynth.proxies import cylinder_mask
    from viewsynth.reuse import silhouette_evidence, visual_hull_points
    from viewsynth.scene import Cylinder

    cams = ring_rig(8, radius=3.0, height=0.3)
    cyl = Cylinder([0, 0, 0], UP, 0.3, 0.85)
    masks = {c: cylinder_mask(cyl, cam, dilate_px=0) for c, cam in cams.items()}
    hull = visual_hull_points(masks, cams, np.zeros(3), 1.2, grid=48, tolerance_px=1)
    assert len(hull) > 200
    radial = np.linalg.norm(hull[:, [0, 2]], axis=1)
    assert np.percentile(radial, 95) < 0.3 * 1.25 and np.median(radial) > 0.2
    assert np.abs(hull[:, 1]).max() < 0.85 + 0.1
    rng = np.random.default_rng(0)
    a, r = rng.uniform(0, 2 * np.pi, 300), np.sqrt(rng.uniform(0.45 ** 2, 1.2 ** 2, 300))
    floor = np.stack([r * np.cos(a), np.full(300, 0.9), r * np.sin(a)], axis=1)  # just below the subject
    pts = np.vstack([hull, floor])
    ev = silhouette_evidence(pts, masks, cams)
    R, _, layout, _ = rig_frame(cams)
    lab = split_foreground(pts, R, rig_up(cams), np.zeros(3), layout, evidence=ev)
    assert (lab[: len(hull)] == FOREGROUND).mean() > 0.95
    assert (lab[len(hull):] == BACKGROUND).mean() > 0.9


def test_thin_foreground_raises_or_stands_on_the_aim():
    """A subject with 2 points against a wall of 1500: ThinForeground, or with aim_fallback a
    cylinder on the rig's aim, as tall as 0.9 of the view there."""
    cams = arc_rig(5, (800, 600))
    pts, _ = synthetic_scene(n_fg=2, n_out=0)
    with pytest.raises(ThinForeground) as err:
        build_geometry(cams, pts)
    assert err.value.n_foreground < 3
    geo = build_geometry(cams, pts, aim_fallback=True)
    aim = look_at_point(cams)
    up = rig_up(cams, aim)
    expect = aim_cylinder(cams, up, aim)
    np.testing.assert_allclose(geo.cylinder.center, aim, atol=1e-9)
    assert abs(abs(geo.cylinder.axis @ up) - 1) < 1e-9
    cam = cams["cam02"]
    view_m = 600 / cam.K[1, 1] * float((aim - cam.center) @ cam.R[2])
    assert geo.cylinder.half_height == pytest.approx(expect.half_height)
    assert 2 * geo.cylinder.half_height == pytest.approx(0.9 * view_m, rel=0.05)
    assert geo.cylinder.radius == pytest.approx(0.15 * 2 * geo.cylinder.half_height)
