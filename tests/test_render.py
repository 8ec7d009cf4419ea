"""Two-pass proxy renderer, colour matching, video output and the render stage.

The scene is a small ray-traced one made here: a smoothly textured cylinder in front of a
smoothly textured plane, so the proxies are exact and a held-out view can be predicted.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import RrdContents
from viewsynth.camera import CameraModel
from viewsynth.colormatch import brightness_jumps, match_colours, solve_gains
from viewsynth.metrics import psnr, ssim
from viewsynth.path import look_at_rotation, make_path
from viewsynth.render import (Renderer, _project_map, intersect_cylinder, intersect_cylinder_pinhole, pixel_rays,
                              plan_path, prepare_source)
from viewsynth.scene import Cylinder, Plane, ShotGeometry, homography_dst_from_src

pytestmark = pytest.mark.unit

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
UP = np.array([0.0, -1.0, 0.0])  # world y down, as in the simulator
CYL = Cylinder([0.0, 0.0, 0.0], UP, 0.3, 0.85)
PLANE = Plane([0.0, 0.0, 2.0], [0.0, 0.0, -1.0])


def _cameras(n=5, size=(320, 240), span_deg=40.0, radius=3.0, dist=None):
    w, h = size
    K = np.array([[0.8 * w, 0, w / 2 - 0.5], [0, 0.8 * w, h / 2 - 0.5], [0, 0, 1]])
    cams = {}
    for i, a in enumerate(np.radians(np.linspace(-span_deg / 2, span_deg / 2, n))):
        C = np.array([radius * np.sin(a), -0.5 + 0.05 * np.cos(3 * a), -radius * np.cos(a)])
        R = look_at_rotation(C, np.array([0.04 * (i - n // 2), 0.0, 0.0]), UP)
        d = np.zeros(5) if dist is None else dist
        cams[f"c{i:02d}"] = CameraModel(f"c{i:02d}", size, K, d, R, -R @ C)
    return cams


def _plane_colour(X):
    x, y = X[..., 0], X[..., 1]
    return np.stack([128 + 70 * np.sin(2.1 * x) * np.cos(1.7 * y), 120 + 60 * np.cos(1.3 * x + 0.8 * y),
                     110 + 50 * np.sin(2.9 * y - x)], -1)


def _cyl_colour(X):
    phi = np.arctan2(X[..., 0], -X[..., 2])
    return np.stack([150 + 80 * np.sin(3 * phi), 100 + 70 * np.cos(2.5 * X[..., 1] + phi),
                     90 + 60 * np.sin(4 * X[..., 1])], -1)


def _raytrace(cam, gain=1.0):
    """(photo, mask, background) seen by ``cam``: one ray per pixel centre, lens distortion honoured."""
    d = pixel_rays(cam)
    o = cam.center
    lam = ((PLANE.point - o) @ PLANE.normal) / (d @ PLANE.normal)
    bg = _plane_colour(o + lam[..., None] * d)
    X, _, hit = intersect_cylinder(o, d, CYL)
    img = np.where(hit[..., None], _cyl_colour(X), bg)
    q = lambda a: np.clip(np.rint(a * gain), 0, 255).astype(np.uint8)  # noqa: E731
    return q(img), (hit * 255).astype(np.uint8), q(bg)


def _geometry(cams):
    order = sorted(cams, key=lambda c: cams[c].center[0])
    rig = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])
    return ShotGeometry(cameras=cams, order=order, layout="arc", points=np.zeros((0, 3)),
                        colors=np.zeros((0, 3), np.uint8), labels=np.zeros(0, np.int8), cylinder=CYL, plane=PLANE,
                        up=UP, rig_from_world=rig, rig_origin=np.zeros(3), source="calibration")


@pytest.fixture(scope="module")
def scene():
    cams = _cameras()
    return cams, {n: _raytrace(c) for n, c in cams.items()}


def _renderer(cams, data, skip=(), **kw):
    views = {n: prepare_source(cams[n], *data[n], PLANE) for n in cams if n not in skip}
    return Renderer(views, CYL, **kw)


# --------------------------------------------------------------------------- geometry


def test_convention_homography_maps_virtual_pixels_to_source_pixels_through_the_plane():
    cams = _cameras(3)
    v, s = cams["c00"], cams["c02"]
    H = homography_dst_from_src(s, v, PLANE)
    X = np.array([[0.3, -0.2, 2.0], [-0.7, 0.4, 2.0]])  # on the plane
    uv_v, _ = v.project(X)
    uv_s, _ = s.project(X)
    p = np.hstack([uv_v, np.ones((2, 1))]) @ H.T
    assert np.allclose(p[:, :2] / p[:, 2:], uv_s, atol=1e-6)
    assert np.all(p[:, 2] > 0)  # positive: the source depth over the virtual depth


def test_cylinder_intersection_is_the_near_surface():
    o = np.array([0.0, 0.0, -3.0])
    X, n, hit = intersect_cylinder(o, np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [1.0, 0, 0.1]]), CYL)
    assert hit.tolist() == [True, False, False]
    assert np.allclose(X[0], [0, 0, -0.3]) and np.allclose(n[0], [0, 0, -1])
    # from above the cylinder, a ray straight down hits the top cap (up is -y)
    X, n, hit = intersect_cylinder(np.array([0.1, -2.0, 0.0]), np.array([[0.0, 1.0, 0.0]]), CYL)
    assert hit[0] and np.allclose(X[0], [0.1, -0.85, 0.0]) and np.allclose(n[0], UP)


@pytest.mark.parametrize("eye", [[0.0, -0.5, -3.0], [0.4, -2.2, -1.5], [0.05, 0.1, 0.0]],
                         ids=["side", "above-sees-cap", "inside"])
def test_pinhole_cylinder_fields_agree_with_the_general_intersection(eye):
    """The planner's fast path (affine fields over the ROI) gives the hits, source maps and
    facing of ``intersect_cylinder`` on ``pixel_rays``, up to float32 rounding at the outline."""
    size = (160, 120)
    K = np.array([[110.0, 0, 79.5], [0, 110.0, 59.5], [0, 0, 1]])
    eye = np.array(eye)
    R = look_at_rotation(eye, np.array([0.0, 0.0, 0.3]) if eye[2] == 0 else np.zeros(3), UP)
    virtual = CameraModel("v", size, K, np.zeros(5), R, -R @ eye)
    src = _cameras(3, size=size)["c02"]
    roi = (7, 3, 151, 117)
    fast = intersect_cylinder_pinhole(virtual, CYL, roi)
    X, normal, hit = intersect_cylinder(virtual.center, pixel_rays(virtual, roi), CYL)
    assert hit.any()
    differ = fast.hit != hit
    assert differ.sum() <= 0.002 * hit.size
    both = fast.hit & hit
    Xf = virtual.center + fast.lam[..., None].astype(np.float64) * pixel_rays(virtual, roi)
    err = np.linalg.norm(Xf[both] - X[both], axis=1)
    # float32 loses most near grazing rays (the outline); what rendering uses is the maps below
    assert np.median(err) < 1e-5 and err.max() < 1e-3
    mx, my, inside, faces = fast.project(src)
    mx0, my0, inside0 = _project_map(src, X, hit)
    faces0 = np.einsum("...i,...i->...", normal, src.center - X) > 0
    ok = both & inside & inside0
    assert ok.any()
    assert np.abs(mx[ok] - mx0[ok]).max() < 1e-2 and np.abs(my[ok] - my0[ok]).max() < 1e-2
    assert (inside != inside0)[both].sum() <= 0.002 * hit.size
    assert (faces != faces0)[ok].sum() <= 0.002 * hit.size
    assert np.all(mx[~fast.hit] < 0)  # no hit: outside every image


def test_pinhole_cylinder_fields_refuse_a_distorted_camera():
    cam = _cameras(1, dist=np.array([-0.1, 0.0, 0.0, 0.0, 0.0]))["c00"]
    with pytest.raises(ValueError, match="pinhole"):
        intersect_cylinder_pinhole(cam, CYL, (0, 0, 10, 10))


def test_rerun_eye_looks_at_the_subject_from_behind_and_above_the_cameras():
    from nodes.runtime import viz

    cams = _cameras()
    geo = _geometry(cams)
    eye, target = (np.array(v) for v in viz.rig_eye(geo))
    L = viz.level_from_world(geo)
    centroid = np.mean([L @ c.center for c in cams.values()], axis=0)
    assert np.allclose(target, L @ CYL.center)
    assert np.linalg.norm(eye - target) > np.linalg.norm(centroid - target)  # behind the cameras...
    assert (eye - target) @ (centroid - target) > 0  # ...on their side of the subject
    assert eye[2] > centroid[2]  # and above them (the levelled frame is Z up)


# --------------------------------------------------------------------------- rendering


def test_real_camera_view_is_reproduced_from_its_own_textures(scene):
    cams, data = scene
    r = _renderer(cams, data)
    img = r.render(r.plan(cams["c02"], ["c02"], [1.0]))
    assert psnr(img, data["c02"][0]) > 45


def test_held_out_view_matches_the_ray_traced_truth_and_beats_the_nearest_photo(scene):
    cams, data = scene
    r = _renderer(cams, data, skip=("c02",))
    plan = r.plan(cams["c02"], ["c01", "c03"], [0.5, 0.5], keep_seen=True)
    img, aux = r.render(plan, aux=True)
    truth, mask = data["c02"][0], data["c02"][1]
    assert psnr(img, truth) > 35
    assert psnr(img, truth, mask > 0) > 30
    assert ssim(img, truth) > 0.97
    assert psnr(img, truth) > psnr(data["c01"][0], truth) + 10
    # the rendered matte is the subject's silhouette
    assert np.mean((aux["alpha"] > 127) == (mask > 127)) > 0.995
    assert aux["fg_seen"][mask > 0].mean() > 0.95


def test_blending_two_cameras_beats_the_nearest_one_alone(scene):
    cams, data = scene
    r = _renderer(cams, data, skip=("c02",))
    two = r.render(r.plan(cams["c02"], ["c01", "c03"], [0.5, 0.5]))
    one = r.render(r.plan(cams["c02"], ["c01"], [1.0]))
    truth = data["c02"][0]
    assert psnr(two, truth) > psnr(one, truth)


def test_lens_distortion_is_honoured():
    dist = np.array([-0.12, 0.03, 0.0, 0.0, 0.0])
    cams = _cameras(3, dist=dist)
    data = {n: _raytrace(c) for n, c in cams.items()}
    views = {n: prepare_source(cams[n], *data[n], PLANE) for n in ("c00", "c02")}
    r = Renderer(views, CYL)
    truth = data["c01"][0]
    img, aux = r.render(r.plan(cams["c01"], ["c00", "c02"], [0.5, 0.5], keep_seen=True), aux=True)
    seen = aux["bg_coverage"] == 255  # a few rows at the top and bottom no source saw
    assert seen.mean() > 0.98
    assert psnr(img, truth, seen) > 40
    # ignoring the distortion misplaces everything away from the centre
    flat = {n: CameraModel(n, c.image_size_wh, c.K, np.zeros(5), c.R, c.t) for n, c in cams.items()}
    r0 = Renderer({n: prepare_source(flat[n], *data[n], PLANE) for n in ("c00", "c02")}, CYL)
    wrong = r0.render(r0.plan(flat["c01"], ["c00", "c02"], [0.5, 0.5]))
    assert psnr(img, truth, seen) > psnr(wrong, truth, seen) + 3


def test_visibility_hands_back_facing_points_to_the_other_camera():
    cams = _cameras(3, span_deg=90)
    data = {n: _raytrace(c) for n, c in cams.items()}
    truth = data["c01"][0]
    results = {}
    for vis in (True, False):
        r = Renderer({n: prepare_source(cams[n], *data[n], PLANE) for n in ("c00", "c02")}, CYL, visibility=vis)
        results[vis] = psnr(r.render(r.plan(cams["c01"], ["c00", "c02"], [0.5, 0.5])), truth, data["c01"][1] > 0)
    assert results[True] > results[False] + 1


def test_path_video_has_no_jump_where_the_nearest_camera_changes(scene):
    cams, data = scene
    geo = _geometry(cams)
    path = make_path(geo, n_frames=41)
    r = _renderer(cams, data)
    frames = [r.render(p) for p in plan_path(r, path)]
    steps = [np.abs(a.astype(float) - b).mean() for a, b in zip(frames[:-1], frames[1:])]
    sw = path.switch_frames()
    assert len(sw) == 4
    assert max(steps[k - 1] for k in sw) < 2.0 * np.median(steps)
    # the paper's single nearest camera does jump there
    rn = _renderer(cams, data, blend="nearest")
    near = [rn.render(p) for p in plan_path(rn, path)]
    nsteps = [np.abs(a.astype(float) - b).mean() for a, b in zip(near[:-1], near[1:])]
    assert max(nsteps[k - 1] for k in sw) > max(steps[k - 1] for k in sw)


def test_bad_inputs_are_refused_with_the_shape_named(scene):
    cams, data = scene
    img, mask, bg = data["c00"]
    with pytest.raises(ValueError, match=r"mask: expected \(240, 320\) uint8"):
        prepare_source(cams["c00"], img, mask[:10], bg, PLANE)
    r = _renderer(cams, data)
    with pytest.raises(ValueError, match="no textures for camera"):
        r.plan(cams["c00"], ["nope"], [1.0])


# --------------------------------------------------------------------------- colour matching


def test_colour_gains_undo_per_camera_exposure_and_remove_the_switch_jump():
    cams = _cameras(5)
    exposure = {"c00": 1.0, "c01": 0.85, "c02": 1.15, "c03": 0.9, "c04": 1.1}
    data = {n: _raytrace(c, exposure[n]) for n, c in cams.items()}
    geo = _geometry(cams)
    gains, report = match_colours(cams, geo.order, {n: d[2] for n, d in data.items()},
                                  {n: d[1] for n, d in data.items()}, lambda c: PLANE)
    assert all(p["pixels"] > 1000 for p in report["pairs"])
    prod = np.array([gains[n] * exposure[n] for n in geo.order])  # equal across cameras if undone
    assert np.all(np.abs(prod / prod.mean(axis=0) - 1) < 0.02)
    path = make_path(geo, n_frames=41)

    def jumps(g):
        r = Renderer({n: prepare_source(cams[n], *data[n], PLANE, None if g is None else g[n]) for n in cams}, CYL,
                     blend="nearest")
        lum = [f.mean() for f in (r.render(p) for p in plan_path(r, path))]
        return brightness_jumps(np.array(lum), path.switch_frames())

    raw, matched = jumps(None), jumps(gains)
    assert raw["switch_max"] > 5.0
    assert matched["switch_max"] < 0.3 * raw["switch_max"]


def test_solve_gains_closes_a_loop_in_least_squares():
    # three cameras whose pairwise ratios agree around the loop
    e = np.array([1.0, 1.2, 0.8])
    pairs = [(0, 1, np.full(3, e[1] / e[0]), 1.0), (1, 2, np.full(3, e[2] / e[1]), 1.0), (2, 0, np.full(3, e[0] / e[2]), 1.0)]
    G = solve_gains(3, pairs)
    assert np.allclose(G[:, 0] * e, (G[:, 0] * e).mean(), rtol=1e-9)
    assert np.prod(G[:, 0]) == pytest.approx(1.0)


# --------------------------------------------------------------------------- video and stage


@pytest.mark.parametrize("background", [False, True], ids=["inline", "encoder-thread"])
def test_h264_writer_writes_yuv420p_that_decodes(tmp_path, background):
    from viewsynth.video import H264Writer, probe, read_frames, write_gif

    frames = [np.full((61, 81, 3), 10 * k, np.uint8) for k in range(12)]  # odd size: padded to even
    frames[6][:, :40] = (200, 30, 30)  # colour survives the I420 conversion
    with H264Writer(tmp_path / "v.mp4", fps=24, background=background, queue_frames=2) as w:
        for f in frames:
            w.write(f)
    info = probe(tmp_path / "v.mp4")
    assert info["codec"] == "h264" and info["pix_fmt"] == "yuv420p" and info["frames"] == 12
    assert (info["width"], info["height"]) == (82, 62)
    back = read_frames(tmp_path / "v.mp4", [6])[0]
    assert np.abs(back[4:57, 4:36].astype(int).mean(axis=(0, 1)) - (200, 30, 30)).max() < 6
    assert abs(float(back[4:57, 46:77].mean()) - 60) < 3
    assert not list(tmp_path.glob(".*"))  # no temporary left behind
    g = write_gif(tmp_path / "v.gif", frames[:4], fps=10)
    assert g.read_bytes()[:6] == b"GIF89a"


def _shot_folder(tmp_path, cams, data):
    from pipeline.shotdir import ShotDir
    from viewsynth.textures import encode_textures, make_textures

    geo = _geometry(cams)
    geo.save(tmp_path)
    for n, (img, mask, bg) in data.items():
        ShotDir(tmp_path).write_textures(n, encode_textures(make_textures(img, mask, mask, bg)))
    return geo


DESIGN_REPORT_KEYS = {"shot", "cameras", "sync", "stages_s", "total_s"}


def test_render_shot_writes_the_video_and_reports_timings(tmp_path, scene):
    from pipeline.render import render_and_report
    from viewsynth.video import probe, read_frames

    cams, data = scene
    _shot_folder(tmp_path, cams, data)
    res = render_and_report(tmp_path, n_frames=30, fps=15, gif=True)
    video = Path(res["video"])
    assert video == tmp_path / "bullet_time.mp4" and video.exists()
    info = probe(video)
    assert info["codec"] == "h264" and info["pix_fmt"] == "yuv420p" and info["frames"] == 30
    assert set(res["stages_s"]) == {"depth", "path", "rendering", "encoding"}
    assert res["proxies"] == "depth" and res["depth"]["cameras"] == sorted(cams)
    assert res["gif"] and Path(res["gif"]).exists()
    first, last = read_frames(video, [0, 29])
    assert psnr(first, data["c00"][0]) > 28 and psnr(last, data["c04"][0]) > 28  # starts and ends on the real views
    rep = json.loads((tmp_path / "report.json").read_text())
    assert set(rep) >= DESIGN_REPORT_KEYS and set(rep["stages_s"]) >= {"path", "rendering", "encoding"}
    assert rep["render"]["frame_count"] == 30 and rep["stages_s"]["rendering"] == res["stages_s"]["rendering"]


def test_depth_proxies_draw_the_subject_where_it_is_and_the_cylinder_takes_over_without_depth(tmp_path, scene, caplog):
    """The scene's subject is the cylinder itself, so both proxies are exact: the depth path's
    in-between view matches the ray-traced truth nearly as well as the cylinder's does (within
    2 dB: five cameras within 40 degrees carve a hull deeper than the cylinder, and the mesh is
    drawn at half resolution; measured 36.1 against 37.5 dB). With every mask empty the depth stage has no
    camera: a warning, and the cylinder's video all the same."""
    import logging

    from pipeline.render import render_shot
    from pipeline.shotdir import ShotDir
    from viewsynth.path import make_path
    from viewsynth.video import read_frames

    cams, data = scene
    geo = _shot_folder(tmp_path, cams, data)
    k = 12  # between two cameras
    truth = _raytrace(make_path(geo, n_frames=25, image_size_wh=(320, 240)).cameras[k])[0]
    figures = {}
    for proxies in ("depth", "geometry"):  # geometry: the alias of cylinder
        res = render_shot(tmp_path, n_frames=25, proxies=proxies, colour_match=False)
        assert res["proxies"] == ("depth" if proxies == "depth" else "cylinder")
        figures[res["proxies"]] = psnr(read_frames(Path(res["video"]), [k])[0], truth)
        if res["proxies"] == "depth":
            # the subject once in every frame, as large as the cameras' masks say
            check = res["subject_check"]
            assert check["frames"] == 25 and check["max_parts"] == 1 and check["frames_outside_bounds"] == [], check
        else:
            assert res["subject_check"] is None
    assert all(ShotDir(tmp_path).depth_json(c).exists() for c in cams)
    assert figures["depth"] > 33 and figures["depth"] > figures["cylinder"] - 2.0, figures

    empty = tmp_path / "empty"
    _shot_folder(empty, cams, {n: (img, np.zeros_like(mask), bg) for n, (img, mask, bg) in data.items()})
    with caplog.at_level(logging.WARNING, logger="freezeframe.renderer"):
        res = render_shot(empty, n_frames=10, proxies="depth")
    assert res["proxies"] == "cylinder" and "no visual hull" in res["depth"]["error"]
    assert "rendering with the cylinder" in caplog.text and Path(res["video"]).exists()


def test_depth_started_before_the_backgrounds_is_the_one_rendered(tmp_path, scene, monkeypatch):
    """``start_depth`` on the cameras' photos and alphas (what ``freezeframe process`` has before
    it inpaints) gives the depth the render would compute, and the render takes it instead of
    carving again; started on other cameras than the render's, it is computed again."""
    from concurrent.futures import ThreadPoolExecutor

    import pipeline.depth as pd
    from pipeline.render import render_shot, start_depth
    from pipeline.shotdir import ShotDir
    from viewsynth.textures import to_u8

    cams, data = scene
    calls = []
    compute = pd.compute_depth
    monkeypatch.setattr(pd, "compute_depth", lambda *a, **k: calls.append(sorted(a[1])) or compute(*a, **k))
    later = tmp_path / "later"
    geo = _shot_folder(later, cams, data)
    render_shot(later, n_frames=4, colour_match=False)
    assert calls == [sorted(cams)]
    early = tmp_path / "early"
    _shot_folder(early, cams, data)
    fg = {n: (img, to_u8(mask)) for n, (img, mask, _) in data.items()}
    with ThreadPoolExecutor(1) as pool:
        res = render_shot(early, n_frames=4, colour_match=False, depth=start_depth(pool, early, geo, fg))
    assert calls == [sorted(cams)] * 2, "the render carved again"
    assert res["depth"]["cameras"] == sorted(cams)
    a, b = pd.read_depth(ShotDir(later), cams), pd.read_depth(ShotDir(early), cams)
    for c in cams:
        assert np.abs(a.depths[c] - b.depths[c]).max() <= a.unit_m and np.array_equal(a.depths[c] > 0, b.depths[c] > 0)
    other = tmp_path / "other"
    _shot_folder(other, cams, data)
    fewer = dict(list(fg.items())[:-1])
    with ThreadPoolExecutor(1) as pool:
        res = render_shot(other, n_frames=4, colour_match=False, depth=start_depth(pool, other, geo, fewer))
    assert calls[-2:] == [sorted(fewer), sorted(cams)] and res["depth"]["cameras"] == sorted(cams)


def test_early_depth_of_distorted_cameras_is_carved_from_their_undistorted_alphas_and_makes_no_colours_unused(
        tmp_path, monkeypatch):
    """``start_depth`` on cameras with lens distortion carves the alphas ``undistort_foreground``
    gives (the same depth as from them), and makes the undistorted colours only for the
    refinement: on a ring with no near neighbour, none."""
    from concurrent.futures import ThreadPoolExecutor
    from types import SimpleNamespace

    import pipeline.render as pr
    from pipeline.depth import compute_depth
    from tests.test_hull_depth import ring, sphere_view

    cams = {c: CameraModel(c, cam.image_size_wh, cam.K, np.array([-0.08, 0.02, 0.0, 0.0, 0.0]), cam.R, cam.t)
            for c, cam in ring(8).items()}  # 45 degrees apart: nothing to refine
    fg = {}
    for c, cam in cams.items():
        mask, _, rgb = sphere_view(cam)
        fg[c] = (rgb, mask)
    made = []
    undistort = pr.undistort_foreground
    monkeypatch.setattr(pr, "undistort_foreground", lambda *a, **k: made.append(a[0].name) or undistort(*a, **k))
    with ThreadPoolExecutor(1) as pool:
        early = pr.start_depth(pool, tmp_path, SimpleNamespace(cameras=cams), fg, refine=True).result()
    assert made == [], "colours undistorted for a refinement that did not run"
    pins, alphas = {}, {}
    for c, (rgb, mask) in fg.items():
        pins[c], fg4, _ = undistort(cams[c], rgb, mask)
        alphas[c] = fg4[..., 3]
    want = compute_depth(pins, alphas, draw_cameras=pins)
    assert set(early.depths) == set(want.depths) == set(cams)
    for c in cams:
        assert not np.any(early.cameras[c].dist) and np.array_equal(early.depths[c], want.depths[c])


def test_lazy_images_are_made_once_on_reading_not_on_membership():
    from pipeline.render import LazyImages

    made = []
    images = LazyImages(lambda c: made.append(c) or np.full((2, 2, 3), len(made), np.uint8), ["a", "b"])
    assert "a" in images and "z" not in images and len(images) == 2 and list(images) == ["a", "b"]
    assert made == []
    assert images["a"][0, 0, 0] == 1 and images["a"][0, 0, 0] == 1 and made == ["a"]
    with pytest.raises(KeyError):
        images["z"]


def test_proxies_choice_reaches_the_render_from_the_cli(tmp_path, scene, capsys):
    from nodes.cli import main

    cams, data = scene
    _shot_folder(tmp_path, cams, data)
    assert main(["render", str(tmp_path), "--frames", "6", "--proxies", "cylinder", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["proxies"] == "cylinder"
    assert main(["render", str(tmp_path), "--frames", "6", "--json"]) == 0  # the default
    assert json.loads(capsys.readouterr().out)["proxies"] == "depth"
    # the silhouettes' cylinder keeps its own floor-and-wall room (no depth fallback touches it)
    assert main(["render", str(tmp_path), "--frames", "6", "--proxies", "masks", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["proxies"] == "masks" and out["room"] is not None


def test_render_command_refuses_a_folder_without_geometry(tmp_path):
    from nodes.cli import main

    assert main(["render", str(tmp_path)]) == 1


# --------------------------------------------------------------------------- real data


@pytest.mark.skipif(not (DATA / "multiview" / "dinoSparseRing" / "dinoSR_par.txt").exists(),
                    reason="shared data multiview/dinoSparseRing is absent")
def test_middlebury_ring_path_is_a_loop_of_valid_rotations():
    from viewsynth.importers import load_calibration

    cams = load_calibration(DATA / "multiview" / "dinoSparseRing" / "dinoSR_par.txt")
    C = np.array([c.center for c in cams.values()])
    centre = C.mean(axis=0)  # the ring's centre: the cameras are 22.5 degrees apart around it
    up = np.linalg.svd(C - C.mean(axis=0))[2][2]  # the ring's axis: normal of the centres' plane
    e1 = C[0] - centre
    e1 -= (e1 @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    az = np.arctan2((C - centre) @ e2, (C - centre) @ e1)
    order = [list(cams)[i] for i in np.argsort(az)]
    geo = ShotGeometry(cameras=cams, order=order, layout="ring", points=np.zeros((0, 3)),
                       colors=np.zeros((0, 3), np.uint8), labels=np.zeros(0, np.int8),
                       cylinder=Cylinder(centre, up, 0.04, 0.04), plane=Plane(centre, up), up=up,
                       rig_from_world=np.stack([e1, up, np.cross(e1, up)]), rig_origin=centre)
    path = make_path(geo, n_frames=16 * 8 + 1)
    assert path.closed
    for cam in path.cameras:
        assert np.allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-9) and np.linalg.det(cam.R) == pytest.approx(1.0)
    first = cams[order[0]]
    # the file's rotations are orthonormal to about 1e-6 only; ours are exactly
    assert np.allclose(path.cameras[0].center, first.center, atol=1e-9) and np.abs(path.cameras[0].R - first.R).max() < 1e-5
    step = np.linalg.norm(np.diff(path.centers, axis=0), axis=1).max()
    for name in order:  # the loop passes by every camera (the ring is not evenly spaced)
        assert np.linalg.norm(path.centers - cams[name].center, axis=1).min() < step


# --------------------------------------------------------------------------- the node


def test_rerun_logging_of_the_path_and_frames(tmp_path, scene):
    import rerun as rr

    from nodes.runtime import viz

    cams, data = scene
    path = make_path(_geometry(cams), n_frames=5)
    rec = rr.RecordingStream("freezeframe", recording_id="test-render")
    rec.save(str(tmp_path / "r.rrd"))
    viz.log_virtual_path(rec, path)
    for k, cam in enumerate(path.cameras):
        viz.log_render_frame(rec, k, data["c00"][0], cam)
    viz.log_virtual_path(None, path)  # off: a no-op
    rec.flush()
    del rec
    got = RrdContents(tmp_path / "r.rrd")
    assert {f"/world/virtual/{k}" for k in range(5)} | {"/world/virtual/current", "/render/frame"} <= set(got.rows)
    for k in (0, 4):
        R, t = got.pose(f"/world/virtual/{k}")
        np.testing.assert_allclose(R, path.cameras[k].R, atol=1e-6)
        np.testing.assert_allclose(t, path.cameras[k].t, atol=1e-6)
    np.testing.assert_allclose(got.pose("/world/virtual/current")[0], path.cameras[-1].R, atol=1e-6)
    assert got.rows["/render/frame"] == 5 and got.image_shape("/render/frame") == data["c00"][0].shape


def test_rerun_logging_of_the_depth_maps_and_the_fused_cloud(tmp_path, scene):
    import rerun as rr

    from nodes.renderer import RerunRenderLog
    from pipeline.render import render_shot

    cams, data = scene
    _shot_folder(tmp_path, cams, data)
    rec = rr.RecordingStream("freezeframe", recording_id="test-render-depth")
    rec.save(str(tmp_path / "r.rrd"))
    render_shot(tmp_path, n_frames=5, observer=RerunRenderLog(rec))
    rec.flush()
    del rec
    got = RrdContents(tmp_path / "r.rrd")
    assert {f"/world/cams/{c}/depth" for c in cams} | {"/world/points/subject", "/render/frame"} <= set(got.rows)
    assert got.image_shape("/world/cams/c00/depth")[:2] == data["c00"][1].shape


# --------------------------------------------------------------------------- benches on the simulator


def test_bench_quality_oracle_on_a_simulated_shot_reaches_35_db_where_a_source_saw(tmp_path):
    from bench.quality import bench_quality
    from sim.shot import make_sim_shot

    make_sim_shot(tmp_path / "shot", n_cameras=8, image_size_wh=(400, 300), seed=1)
    res = bench_quality(tmp_path / "shot", "cam03", oracle=True)
    assert res["kind"] == "sim" and res["mode"] == "oracle" and sorted(res["sources"]) == ["cam02", "cam04"]
    assert res["seen_psnr_db"] >= 35 and res["seen_fraction"] > 0.85
    assert res["fg_psnr_db"] is not None and res["fg_psnr_db"] > 28
    assert res["psnr_db"] > res["baseline"]["psnr_db"] + 10 and res["ssim"] > res["baseline"]["ssim"]


def test_bench_render_reports_speed_and_the_colour_match_removes_the_switch_jump():
    from bench.render import bench_render

    res = bench_render((320, 240), n_cameras=6, n_frames=40, subject="cylinder")
    assert res["fps"] > 0 and res["encode_ms_per_frame"] > 0 and res["frames"] == 40
    steps = res["colour_match"]["brightness_steps"]
    assert steps["nearest_no_match"]["switch_max"] > 2 * steps["nearest_match"]["switch_max"]
    assert steps["two_match"]["switch_max"] < steps["two_no_match"]["switch_max"]
