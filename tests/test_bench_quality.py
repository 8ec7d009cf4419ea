"""bench quality's end-to-end mode: the held-out photo reaches no stage, the figures recompute from --out.

A 5-camera simulated person rig at 400 x 300 (seconds): the real stages on the 4 other JPEGs,
the held-out camera's true pose mapped into the SfM frame, compared with the simulator's
lossless render of that camera at its true instant.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.quality import (
    OUT_FILES,
    holdout_in_sfm_frame,
    quality_sim_pipeline,
    region_figures,
    withhold_camera,
)
from pipeline.render import RenderInputError
from pipeline.shotdir import ShotDir
from sim.rigtruth import render_true_view
from viewsynth.camera import CameraModel
from viewsynth.imageio import read_gray, read_rgb
from viewsynth.metrics import psnr

pytestmark = pytest.mark.unit

HOLDOUT = "cam02"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    work = tmp_path_factory.mktemp("quality")
    out = work / "out"
    res = quality_sim_pipeline(work, HOLDOUT, n_cameras=5, image_size_wh=(400, 300), subject="person", save=out)
    return work, out, res


def test_the_held_out_photo_reaches_no_stage(run):
    work, _, res = run
    shot = ShotDir(work / "shot")
    # the photo and its evidence left the shot folder before the stages ran, and never came back
    assert not shot.frame_jpg(HOLDOUT).exists() and not shot.frame_json(HOLDOUT).exists()
    assert sorted(p.name for p in (work / "eval").iterdir()) == [f"{HOLDOUT}.jpg", f"{HOLDOUT}.json", "truth"]
    assert not shot.truth_dir.exists()  # nor the simulator's truth
    info = shot.read_shot()
    assert HOLDOUT not in info["expected"] and HOLDOUT not in info["delivered"]
    # what the stages listed, registered and wrote: the four other cameras only
    others = ["cam00", "cam01", "cam03", "cam04"]
    assert res["withheld"]["stage_inputs"] == others and HOLDOUT not in res["withheld"]["registered"]
    assert HOLDOUT not in json.loads(shot.geometry_json.read_text())["cameras"]
    assert not any(p.name.startswith(HOLDOUT) for p in (work / "shot" / "textures").iterdir())
    assert res["alignment"]["cameras"] == sorted(res["withheld"]["registered"])
    assert res["mode"] == "pipeline" and res["subject"] == "person"


def test_figures_are_against_the_lossless_reference_and_recompute_from_the_pngs(run):
    work, out, res = run
    assert sorted(p.name for p in out.iterdir()) == sorted(OUT_FILES)
    rendered, reference, baseline = (read_rgb(out / n) for n in OUT_FILES[:3])
    mask = read_gray(out / "subject_mask.png")
    # the reference is the simulator's lossless render at the true exposure instant, not the JPEG
    params = json.loads((work / "shot" / "shot.json").read_text())["sim"]
    true_view = render_true_view(params, HOLDOUT, res["true_exposure_ns"], image_size_wh=(400, 300))
    assert np.array_equal(reference, true_view.image) and np.array_equal(mask, true_view.subject_mask)
    photo = read_rgb(work / "eval" / f"{HOLDOUT}.jpg")
    assert 25 < psnr(photo, reference) < 60 and res["holdout_photo_vs_reference_psnr_db"] == round(psnr(photo, reference), 3)
    # the baseline is the nearest source's stored photo as it is
    assert np.array_equal(baseline, read_rgb(ShotDir(work / "shot").frame_jpg(res["baseline"]["camera"])))
    assert res["baseline"]["camera"] == res["sources"][0] != HOLDOUT
    # every figure recomputes from the files
    assert region_figures(rendered, reference, mask) == res["regions"]["rendered"]
    assert region_figures(baseline, reference, mask) == res["regions"]["nearest_photo"]
    whole, subject = res["regions"]["rendered"]["whole"], res["regions"]["rendered"]["subject"]
    assert res["psnr_db"] == whole["psnr_db"] and res["fg_psnr_db"] == subject["psnr_db"]
    for region in ("whole", "subject", "background"):
        f = res["regions"]["rendered"][region]
        assert 5 < f["psnr_db"] < 60 and -1 <= f["ssim"] <= 1 and 0 <= f["flip"] <= 1


def test_the_held_out_camera_maps_into_a_similar_frame():
    """A rig seen in a scaled, turned, moved frame: the mapped true camera projects the mapped
    points where the true camera projects the true points."""
    rng = np.random.default_rng(1)
    K = np.array([[300.0, 0, 200], [0, 300, 150], [0, 0, 1]])
    truth = {}
    for i in range(5):
        a = 0.2 * (i - 2)
        R = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
        truth[f"cam{i:02d}"] = CameraModel(f"cam{i:02d}", (400, 300), K, R=R, t=np.array([0.0, 0.0, 3.0]))
    ang, s, t = 0.9, 0.4, np.array([1.0, -2.0, 0.5])  # X_sfm = s Q X_true + t
    Q = np.array([[1, 0, 0], [0, np.cos(ang), -np.sin(ang)], [0, np.sin(ang), np.cos(ang)]])
    sfm = {c: CameraModel(c, cam.image_size_wh, K, R=cam.R @ Q.T, t=s * cam.t - cam.R @ Q.T @ t)
           for c, cam in truth.items() if c != HOLDOUT}
    cam, alignment = holdout_in_sfm_frame(truth, sfm, HOLDOUT)
    X = rng.normal(size=(20, 3))
    assert np.allclose(cam.project(s * X @ Q.T + t)[0], truth[HOLDOUT].project(X)[0], atol=1e-6)
    assert alignment["scale"] == pytest.approx(1 / s, rel=1e-6) and alignment["center_rms_m"] < 1e-6
    with pytest.raises(RenderInputError, match="need 3"):
        holdout_in_sfm_frame(truth, {c: sfm[c] for c in ("cam00", "cam01")}, HOLDOUT)


def test_withholding_an_unknown_camera_is_refused(tmp_path):
    ShotDir(tmp_path / "shot").write_frame("cam00", b"\xff\xd8", {"cam": "cam00"})
    with pytest.raises(RenderInputError, match="cam07"):
        withhold_camera(tmp_path / "shot", "cam07", tmp_path / "eval")
