"""Background inpainting (Telea, Navier-Stokes, pyramid, multi-view fill), textures, and the
``texture_camera`` stage function."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from viewsynth.camera import CameraModel
from viewsynth.inpaint import (
    METHODS,
    SourceView,
    fill_from_views,
    hole_from_mask,
    inpaint_background,
)
from viewsynth.imageio import read_rgb
from viewsynth.metrics import psnr
from viewsynth.scene import Plane, homography_dst_from_src

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from bench.texture import truth_geometry
    from sim.shot import make_sim_shot
    from sim.truth import load_truth

    d = tmp_path_factory.mktemp("sim") / "s1"
    make_sim_shot(d, n_cameras=5, image_size_wh=(400, 300), seed=2)
    truth = load_truth(d)
    images = {c: read_rgb(d / "frames" / f"{c}.jpg") for c in truth["cameras"]}
    return d, truth, images, truth_geometry(truth, n_fg=1500, n_bg=3000)


def _look_at(name, center, target=(0.0, 0.0, 2.0)):
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    K = [[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]]
    return CameraModel(name, (320, 240), K, np.zeros(5), R, -R @ np.asarray(center, float))


def test_convention_homography_dst_from_src_maps_src_pixels_to_dst_pixels():
    a = _look_at("a", np.array([0.0, -0.2, -1.0]))
    b = _look_at("b", np.array([0.8, 0.1, -0.7]))
    plane = Plane([0.0, 0.0, 2.0], [0.1, 0.0, -1.0])
    # points on the plane
    rng = np.random.default_rng(0)
    u = np.cross(plane.normal, [0, 1, 0])
    u /= np.linalg.norm(u)
    v = np.cross(plane.normal, u)
    X = plane.point + rng.uniform(-1, 1, (20, 1)) * u + rng.uniform(-1, 1, (20, 1)) * v
    xa, _ = a.project(X)
    xb, _ = b.project(X)
    H = homography_dst_from_src(b, a, plane)  # x_b ~ H x_a
    p = np.c_[xa, np.ones(20)] @ H.T
    assert np.abs(p[:, :2] / p[:, 2:] - xb).max() < 1e-8
    # not rescaled: the third coordinate is the depth in dst over the depth in src
    za = (X @ a.R.T + a.t)[:, 2]
    zb = (X @ b.R.T + b.t)[:, 2]
    assert np.allclose(p[:, 2], zb / za)
    # the other direction is its inverse
    H_ab = homography_dst_from_src(a, b, plane)
    assert np.allclose(H_ab @ H / (H_ab @ H)[2, 2], np.eye(3), atol=1e-10)
    # cv2.warpPerspective(src_image, H, dst_size) puts a src pixel where dst sees the same plane point
    img = np.zeros((240, 320), np.uint8)
    u, v = np.rint(xa[0]).astype(int)
    img[v - 1:v + 2, u - 1:u + 2] = 255
    warped = cv2.warpPerspective(img, H, (320, 240))
    m = cv2.moments(warped)
    q = H @ [u, v, 1.0]
    assert np.allclose([m["m10"] / m["m00"], m["m01"] / m["m00"]], q[:2] / q[2], atol=0.5)
    with pytest.raises(ValueError, match="passes through camera a"):
        homography_dst_from_src(b, a, Plane(a.center, [0.0, 0.0, 1.0]))


@pytest.mark.parametrize("method", ["telea", "ns", "pyramid"])
def test_single_view_methods_change_only_the_hole(sim, method):
    _, truth, images, _ = sim
    img = images["cam02"]
    hole = hole_from_mask(truth["masks"]["cam02"], 3)
    out, info = inpaint_background(img, hole, method)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert np.array_equal(out[hole == 0], img[hole == 0])
    assert not np.array_equal(out[hole > 0], img[hole > 0])
    assert info["method"] == method and info["hole_px"] == int((hole > 0).sum())


def test_multiview_fill_beats_telea_by_3_db(sim):
    _, truth, images, _ = sim
    cams = truth["cameras"]
    for cam in ("cam00", "cam02", "cam04"):
        hole = hole_from_mask(truth["masks"][cam], 4)
        near = sorted((n for n in cams if n != cam), key=lambda n: np.linalg.norm(cams[n].center - cams[cam].center))[:4]
        sources = [SourceView(images[n], truth["masks"][n], cams[n]) for n in near]
        mv, info = inpaint_background(images[cam], hole, "multiview", camera=cams[cam], sources=sources, plane=truth["plane"])
        te, _ = inpaint_background(images[cam], hole, "telea")
        bg = truth["backgrounds"][cam]
        assert info["multiview_filled_fraction"] > 0.9
        assert psnr(mv, bg, hole > 0) >= psnr(te, bg, hole > 0) + 3.0
        assert np.array_equal(mv[hole == 0], images[cam][hole == 0])


def test_multiview_never_copies_the_subject_of_a_source(sim):
    _, truth, images, _ = sim
    cams = truth["cameras"]
    # A source whose whole image is 'subject' contributes nothing.
    src = SourceView(images["cam01"], np.full((300, 400), 255, np.uint8), cams["cam01"])
    hole = hole_from_mask(truth["masks"]["cam02"], 4)
    out, remaining, rep = fill_from_views(images["cam02"], hole, cams["cam02"], [src], truth["plane"])
    assert rep.filled_px == 0 and np.array_equal(remaining, hole)


def test_multiview_skips_sources_that_disagree_around_the_hole(sim):
    _, truth, images, _ = sim
    cams = truth["cameras"]
    hole = hole_from_mask(truth["masks"]["cam02"], 4)
    sources = [SourceView(images[n], truth["masks"][n], cams[n]) for n in ("cam01", "cam03")]
    _, _, good = fill_from_views(images["cam02"], hole, cams["cam02"], sources, truth["plane"])
    assert good.rejected == [] and max(good.ring_errors.values()) < 15
    wrong = Plane(truth["plane"].point + 1.2 * truth["plane"].normal, truth["plane"].normal)  # 1.2 m nearer
    out, remaining, bad = fill_from_views(images["cam02"], hole, cams["cam02"], sources, wrong)
    assert sorted(bad.rejected) == ["cam01", "cam03"] and bad.filled_px == 0
    assert np.array_equal(out, images["cam02"])


def test_multiview_without_geometry_falls_back(sim):
    _, truth, images, _ = sim
    hole = hole_from_mask(truth["masks"]["cam02"], 4)
    out, info = inpaint_background(images["cam02"], hole, "multiview")
    assert info["method"] == "telea" and out.shape == images["cam02"].shape


def test_unknown_method_and_bad_hole_are_refused():
    img = np.zeros((20, 30, 3), np.uint8)
    with pytest.raises(ValueError, match="unknown inpainting method"):
        inpaint_background(img, np.zeros((20, 30), np.uint8), "magic")
    with pytest.raises(ValueError, match="shape"):
        inpaint_background(img, np.zeros((10, 30), np.uint8), "telea")
    assert set(METHODS) == {"telea", "ns", "pyramid", "multiview"}


# --- textures and the stage function -------------------------------------------------------

def test_texture_camera_writes_the_three_files(sim, tmp_path):
    import shutil

    from pipeline.shotdir import ShotDir
    from pipeline.texture import texture_camera
    from viewsynth.segment import make_segmenter
    from viewsynth.textures import as_stored, decode_textures

    shot, truth, images, geometry = sim
    work = tmp_path / "shot"
    shutil.copytree(shot / "frames", work / "frames")
    res = texture_camera(work, "cam02", geometry, make_segmenter("geometry"), inpaint="multiview")
    paths = ShotDir(work).texture_paths("cam02")
    assert all(p.is_file() for p in paths.values())
    t = decode_textures(paths["fg"].read_bytes(), paths["bg"].read_bytes(), paths["mask"].read_bytes())
    assert t.foreground.shape == (300, 400, 4) and t.background.shape == (300, 400, 3) and t.mask.shape == (300, 400)
    # what process hands the renderer in memory is what the renderer reads from the files
    kept = as_stored(res["textures"], res["encoded"])
    assert all(np.array_equal(getattr(kept, k), getattr(t, k)) for k in ("foreground", "background", "mask"))
    assert not np.array_equal(res["textures"].background, t.background)  # the JPEG is lossy: decoding it matters
    # T_F = I o M_F: no colour where the alpha is zero; the subject is opaque
    assert t.foreground[t.foreground[..., 3] == 0, :3].max() == 0
    subject = truth["masks"]["cam02"] >= 250
    assert np.median(t.foreground[..., 3][subject]) == 255
    # the background was filled from the neighbours and resembles the truth inside the hole
    hole = subject
    assert res["inpaint"]["method"] == "multiview" and res["inpaint"]["multiview_filled_fraction"] > 0.8
    assert psnr(t.background, truth["backgrounds"]["cam02"], hole) > 18.0
    assert set(res["stages_s"]) == {"segmentation", "inpainting"}
    assert not list((work / "textures").glob(".*.tmp"))  # atomic writes left no temporaries


def test_texture_camera_without_geometry_uses_telea(sim, tmp_path):
    import shutil

    from pipeline.texture import texture_camera
    from tests.tflite_reference import installed_models
    from viewsynth.segment import make_segmenter

    d, _, reason = installed_models()
    if d is None:
        pytest.skip(reason)
    shot, *_ = sim
    work = tmp_path / "shot"
    shutil.copytree(shot / "frames", work / "frames")
    res = texture_camera(work, "cam01", None, make_segmenter("selfie", d / "selfie_segmentation.onnx"))
    assert res["inpaint"]["method"] == "telea" and res["geometry"] is False
    assert res["image_size_wh"] == [400, 300]


def test_texture_camera_missing_frame(tmp_path):
    from pipeline.texture import texture_camera
    from viewsynth.segment import make_segmenter

    with pytest.raises(FileNotFoundError, match="cam09"):
        texture_camera(tmp_path, "cam09", None, make_segmenter("geometry"))
