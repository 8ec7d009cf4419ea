"""The simulated scene (sim.scene, sim.stopwatch, sim.truth, sim.shot): exactness and round trips."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from sim.scene import SceneRenderer, arc_rig, default_scene, look_at_pose, read_stopwatch
from sim.shot import DEFAULT_SHOT_TIME_NS, encode_jpeg, make_sim_shot
from sim.stopwatch import (DATA_BITS, VALUE_MODULUS_MS, decode_bits, draw_stopwatch, encode_bits, shown_ms,
                           unwrap_ms)
from sim.truth import load_truth, write_truth
from viewsynth.imageio import read_rgb
from viewsynth.metrics import psnr

pytestmark = pytest.mark.unit

T0_NS = 1_765_612_345_678_901_234


@pytest.fixture(scope="module")
def scene():
    return default_scene(0)


@pytest.fixture(scope="module")
def cams(scene):
    return arc_rig(8, scene=scene)


@pytest.fixture(scope="module")
def renderers(scene, cams):
    return {name: SceneRenderer(scene, cams[name]) for name in ("cam00", "cam03", "cam04", "cam07")}


def _jpeg_round_trip(img: np.ndarray, quality: int) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(encode_jpeg(img, quality), np.uint8), cv2.IMREAD_COLOR)[..., ::-1]


def _bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(N, 3) float bilinear samples of an (H, W, 3) image at (N, 2) pixel positions."""
    mx = xy[:, 0].astype(np.float32).reshape(1, -1)
    my = xy[:, 1].astype(np.float32).reshape(1, -1)
    return cv2.remap(img.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0]


# --- conventions ---------------------------------------------------------------------------

def test_convention_world_frame_and_arc(scene, cams):
    """World y is down, cameras go left to right along +x, look at the subject centre, no roll."""
    names = list(cams)
    assert names == [f"cam{i:02d}" for i in range(8)]
    xs = [cams[n].center[0] for n in names]
    assert np.all(np.diff(xs) > 0)
    for cam in cams.values():
        uv, z = cam.project(scene.cylinder.center[None])
        assert z[0] > 0
        np.testing.assert_allclose(uv[0], cam.K[:2, 2], atol=1e-9)
        assert abs(cam.R[0, 1]) < 1e-12              # camera x axis horizontal: no roll
        assert cam.R[1, 1] > 0                       # camera y points (mostly) down = world +y
        top = scene.cylinder.center + scene.cylinder.half_height * scene.cylinder.axis
        bottom = scene.cylinder.center - scene.cylinder.half_height * scene.cylinder.axis
        assert cam.project(top[None])[0][0, 1] < cam.project(bottom[None])[0][0, 1]
        np.testing.assert_allclose(np.hypot(cam.center[0], cam.center[2]), 3.0)
    np.testing.assert_allclose(scene.cylinder.axis, [0, -1, 0])
    R, t = look_at_pose([0, 0, -3], [0, 0, 0])
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t, [0, 0, 3], atol=1e-12)


# --- stopwatch -----------------------------------------------------------------------------

def test_stopwatch_code_round_trip():
    for ms in (0, 1, 2, 12345, VALUE_MODULUS_MS - 1, shown_ms(T0_NS)):
        bits = encode_bits(ms)
        assert bits.shape == (DATA_BITS,)
        assert decode_bits(bits) == ms
        flipped = bits.copy()
        flipped[7] ^= 1
        assert decode_bits(flipped) is None          # a single wrong cell is detected
    # Gray code: consecutive counts differ in one value cell.
    assert np.sum(encode_bits(1000)[:36] != encode_bits(1001)[:36]) == 1
    assert shown_ms(5 * 1_000_000 + 999_999) == 5
    assert unwrap_ms(shown_ms(T0_NS), T0_NS + 200 * 86_400 * 10**9) == T0_NS // 1_000_000


def test_stopwatch_render_readback_round_trip(renderers):
    times = [T0_NS, T0_NS + 999_999, T0_NS + 1_000_000, T0_NS + 7 * 86_400 * 10**9 + 123_456_789,
             (1 << 35) * 1_000_000 - 1, (1 << 35) * 1_000_000]
    for name, r in renderers.items():
        quad = r.stopwatch_quad()
        for t in times:
            img = r.render(t)
            assert img.shape == (600, 800, 3) and img.dtype == np.uint8
            assert read_stopwatch(img, quad) == shown_ms(t), (name, t)
            assert read_stopwatch(_jpeg_round_trip(img, 90), quad) == shown_ms(t), (name, t, "jpeg")
        assert read_stopwatch(r.render(None), quad) is None
        assert read_stopwatch(r.render(T0_NS), quad[[1, 0, 3, 2]]) is None   # mirrored read
        # Only the stopwatch changes between captures.
        a, b = r.render(T0_NS).astype(int), r.render(T0_NS + 1_234_567_000).astype(int)
        x0, y0, x1, y1 = r._sw_box
        diff = np.abs(a - b).sum(axis=2) > 0
        assert diff.any() and not diff[:y0].any() and not diff[y1:].any() and not diff[:, :x0].any() and not diff[:, x1:].any()


def test_stopwatch_face_shows_digits():
    face = draw_stopwatch(T0_NS, (1200, 225))
    assert face.shape == (225, 1200, 3)
    assert (face == (255, 230, 40)).all(axis=2).any()   # the digits' colour
    assert (draw_stopwatch(None, (1200, 225)) == draw_stopwatch(None, (1200, 225))[0, 0]).all()


@pytest.mark.parametrize("n_cameras", [2, 3, 8, 16])
def test_stopwatch_visible_and_unoccluded_on_60_degree_arcs(scene, n_cameras):
    for cam in arc_rig(n_cameras, image_size_wh=(400, 300), scene=scene).values():
        r = SceneRenderer(scene, cam, supersample=1)
        quad = r.stopwatch_quad()
        assert quad.min() > 2 and quad[:, 0].max() < 397 and quad[:, 1].max() < 297, cam.name
        poly = np.zeros((300, 400), np.uint8)
        cv2.fillConvexPoly(poly, np.round(quad).astype(np.int32), 1)
        assert not (r.subject_mask()[cv2.dilate(poly, np.ones((7, 7), np.uint8)) > 0]).any(), cam.name
        assert r.plane_covers_view, cam.name
        assert read_stopwatch(r.render(T0_NS), quad) == shown_ms(T0_NS), cam.name   # even 400 x 300 point-sampled


# --- exactness -----------------------------------------------------------------------------

def test_subject_mask_and_colour_match_points_on_the_cylinder(scene, renderers):
    cyl = scene.cylinder
    e1 = scene.cylinder_ref_dir
    e2 = np.cross(cyl.axis, e1)
    rng = np.random.default_rng(1)
    tex = scene.cylinder_texture
    th, tw = tex.shape[:2]
    for name in ("cam00", "cam04"):
        r = renderers[name]
        cam = r.camera
        to_cam = cam.center - cyl.center
        phi_cam = np.arctan2(to_cam @ e2, to_cam @ e1)
        phi = phi_cam + rng.uniform(-0.8, 0.8, 400)              # facing the camera
        h = rng.uniform(-0.95, 0.95, 400) * cyl.half_height
        pts = (cyl.center + h[:, None] * cyl.axis
               + cyl.radius * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2))
        uv, z = cam.project(pts)
        mask = r.subject_mask()
        px = np.round(uv).astype(int)
        assert (mask[px[:, 1], px[:, 0]] == 255).all(), name
        # The rendered colour there is the texture's colour at (phi, h).
        phi_w = (phi + np.pi) % (2 * np.pi) - np.pi
        tcol = (phi_w + np.pi) / (2 * np.pi) * tw - 0.5
        trow = (cyl.half_height - h) / (2 * cyl.half_height / th) - 0.5
        expected = _bilinear(tex, np.stack([tcol, trow], 1))
        got = _bilinear(r.render(None), uv)
        corr = np.corrcoef(expected.ravel(), got.ravel())[0, 1]
        assert corr > 0.9, (name, corr)
        # Points on the plane far from the subject are not covered.
        uvf, _ = cam.project(scene.plane_to_world(np.array([[-2.5, 0.5], [2.5, 0.5]])))
        pf = np.round(uvf).astype(int)
        assert (mask[pf[:, 1], pf[:, 0]] == 0).all()
    # Anti-aliased edges: some partial coverage exists.
    m = renderers["cam03"].subject_mask()
    assert ((m > 0) & (m < 255)).sum() > 100


def test_background_has_no_subject(scene, renderers):
    tex = scene.plane_texture
    u_min, _, v_min, _ = scene.plane_extent_m
    texel = scene.plane_texel_m
    for name in ("cam03", "cam07"):
        r = renderers[name]
        img, bg, mask = r.render(T0_NS), r.background(T0_NS), r.subject_mask()
        clear = cv2.dilate(mask, np.ones((3, 3), np.uint8)) == 0
        assert np.abs(img.astype(int) - bg.astype(int))[clear].max() <= 1
        inside = mask == 255
        assert inside.sum() > 5000
        # Behind the subject the background is the plane's texture.
        ys, xs = np.nonzero(inside)
        sel = np.random.default_rng(0).choice(len(xs), 500, replace=False)
        xy = np.stack([xs[sel], ys[sel]], 1).astype(float)
        q = np.hstack([xy, np.ones((len(xy), 1))]) @ np.linalg.inv(r.H_px_from_plane).T
        plane_uv = q[:, :2] / q[:, 2:3]
        expected = _bilinear(tex, (plane_uv - [u_min, v_min]) / texel - 0.5)
        corr = np.corrcoef(expected.ravel(), bg[ys[sel], xs[sel]].astype(float).ravel())[0, 1]
        assert corr > 0.9, (name, corr)
        assert np.abs(bg.astype(int) - img.astype(int))[inside].mean() > 20


def test_antialiasing_plane_warp_psnr(scene, cams):
    """Warping one exact plane view into its neighbour: supersampled views agree far better."""
    results = {}
    for ss in (1, 3):
        ra, rb = SceneRenderer(scene, cams["cam03"], ss), SceneRenderer(scene, cams["cam04"], ss)
        a, b = ra.background(None), rb.background(None)
        H_b_from_a = rb.H_px_from_plane @ np.linalg.inv(ra.H_px_from_plane)
        warped = cv2.warpPerspective(a, H_b_from_a, (800, 600), flags=cv2.INTER_CUBIC)
        valid = cv2.warpPerspective(np.ones((600, 800), np.uint8), H_b_from_a, (800, 600), flags=cv2.INTER_NEAREST)
        valid = cv2.erode(valid, np.ones((5, 5), np.uint8)) > 0
        results[ss] = psnr(warped, b, valid)
    assert results[3] > 43.0, results
    assert results[3] > results[1] + 3.0, results


# --- truth and shots -----------------------------------------------------------------------

def test_truth_round_trip(tmp_path, scene):
    cams = arc_rig(2, image_size_wh=(320, 240), scene=scene)
    capture = {"cam00": T0_NS, "cam01": T0_NS + 1_500_000}
    rs = {n: SceneRenderer(scene, c) for n, c in cams.items()}
    write_truth(tmp_path, scene, cams, capture, rs)
    truth = load_truth(tmp_path)
    assert truth["capture_ns"] == capture
    for n, c in cams.items():
        got = truth["cameras"][n]
        np.testing.assert_allclose(got.K, c.K)
        np.testing.assert_allclose(got.R, c.R)
        np.testing.assert_allclose(got.t, c.t)
        assert got.image_size_wh == c.image_size_wh
        np.testing.assert_array_equal(truth["masks"][n], rs[n].subject_mask())
        np.testing.assert_array_equal(truth["backgrounds"][n], rs[n].background(capture[n]))
        np.testing.assert_allclose(truth["stopwatch"][n], rs[n].stopwatch_quad())
    np.testing.assert_allclose(truth["plane"].point, scene.plane.point)
    np.testing.assert_allclose(truth["plane"].normal, scene.plane.normal)
    np.testing.assert_allclose(truth["cylinder"].center, scene.cylinder.center)
    assert truth["cylinder"].radius == scene.cylinder.radius
    assert truth["cylinder"].half_height == scene.cylinder.half_height
    with pytest.raises(ValueError):
        write_truth(tmp_path, scene, cams, {"cam00": T0_NS})


def test_make_sim_shot_writes_all_files(tmp_path):
    shot_dir = tmp_path / "shots" / "s0001"
    offsets = {"cam00": 0, "cam01": 2_000_000, "cam02": -7_000_000}
    cams = make_sim_shot(shot_dir, n_cameras=3, image_size_wh=(640, 480), time_ns=T0_NS,
                         jpeg_quality=90, capture_offsets_ns=offsets)
    assert list(cams) == ["cam00", "cam01", "cam02"]
    shot = json.loads((shot_dir / "shot.json").read_text())
    assert shot["shot"] == "s0001" and shot["expected"] == list(cams) and shot["missing"] == []
    assert shot["capture_at_ns"] == T0_NS
    truth = load_truth(shot_dir)
    for name in cams:
        meta = json.loads((shot_dir / "frames" / f"{name}.json").read_text())
        for key in ("cam", "shot", "image_size_wh", "focal_px_guess", "capture_at_ns", "frame_host_ns"):
            assert key in meta
        assert meta["cam"] == name and meta["shot"] == "s0001" and meta["image_size_wh"] == [640, 480]
        # the seeded EXIF-like guess (sim.scene.focal_guess_px), within 5 % and never the truth
        f_true = cams[name].K[0, 0]
        assert meta["focal_px_guess"] != f_true and abs(meta["focal_px_guess"] / f_true - 1) <= 0.05
        img = read_rgb(shot_dir / "frames" / f"{name}.jpg")
        assert img.shape == (480, 640, 3)
        assert truth["capture_ns"][name] == T0_NS + offsets[name]
        assert read_stopwatch(img, truth["stopwatch"][name]) == shown_ms(T0_NS + offsets[name])
        for sub in ("masks", "background"):
            assert (shot_dir / "truth" / sub / f"{name}.png").is_file()
    for f in ("cameras.json", "capture_ns.json", "stopwatch.json", "scene.json"):
        assert (shot_dir / "truth" / f).is_file()
    assert not (shot_dir / "calibration.json").exists()
    assert DEFAULT_SHOT_TIME_NS % 1_000_000_000 == 0


def test_lens_distortion(scene, cams):
    """A distorted camera: rays are undistorted per subsample; projections land where they should."""
    from viewsynth.camera import CameraModel

    for name in ("cam00", "cam05"):
        c = cams[name]
        cam = CameraModel(name, c.image_size_wh, c.K, [-0.12, 0.03, 0.0005, -0.0003, 0.0], c.R, c.t)
        r = SceneRenderer(scene, cam)
        # The undistorted subsample rays reproject onto their subsamples.
        xn, yn = r._norm_grid(0, 0, 800, 600)
        idx = np.random.default_rng(0).integers(0, [1800, 2400], (3000, 2))
        rays = np.stack([xn[idx[:, 0], idx[:, 1]], yn[idx[:, 0], idx[:, 1]], np.ones(len(idx))], 1)
        uv, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), cam.K, cam.dist)
        px = (idx[:, ::-1] + 0.5) / 3 - 0.5
        assert np.abs(uv.reshape(-1, 2) - px).max() < 1e-3
        # Points on the cylinder project (with distortion) into the mask.
        cyl = scene.cylinder
        e1, e2 = scene.cylinder_ref_dir, np.cross(cyl.axis, scene.cylinder_ref_dir)
        to_cam = cam.center - cyl.center
        rng = np.random.default_rng(2)
        phi = np.arctan2(to_cam @ e2, to_cam @ e1) + rng.uniform(-0.8, 0.8, 300)
        h = rng.uniform(-0.9, 0.9, 300) * cyl.half_height
        pts = cyl.center + h[:, None] * cyl.axis + cyl.radius * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
        p = np.round(cam.project(pts)[0]).astype(int)
        mask = r.subject_mask()
        assert (mask[p[:, 1], p[:, 0]] == 255).all()
        ys, xs = np.nonzero(mask)                     # the silhouette is not clipped by the cast box
        bx0, by0, bx1, by1 = r._subject_box
        assert bx0 < xs.min() and xs.max() < bx1 - 1 and by0 < ys.min() and ys.max() < by1 - 1
        img = r.render(T0_NS)
        assert read_stopwatch(_jpeg_round_trip(img, 90), r.stopwatch_quad()) == shown_ms(T0_NS)
        # It differs from the pinhole view (the distortion is really applied).
        assert np.abs(img.astype(int) - SceneRenderer(scene, c, 1).render(T0_NS).astype(int)).mean() > 20


def test_bad_inputs(scene, cams):
    with pytest.raises(ValueError):
        SceneRenderer(scene, cams["cam00"], supersample=0)
    with pytest.raises(ValueError):
        read_stopwatch(np.zeros((10, 10, 3), np.uint8), np.zeros((3, 2)))
    assert read_stopwatch(np.zeros((10, 10, 3), np.uint8), np.array([[0, 0], [50, 0], [50, 5], [0, 5]])) is None
    with pytest.raises(ValueError):
        arc_rig(0)
    with pytest.raises(ValueError):
        make_sim_shot("/nonexistent-never-written", n_cameras=2, shot_id="bad/id")
