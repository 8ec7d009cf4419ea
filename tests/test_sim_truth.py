"""Simulator helpers for the benches and nodes: joint travel, lossless true views, focal guesses."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sim.motion import fastest_joint_travel_mm, joint_travel_for_spread_mm
from sim.person import PERSON_GLB, joint_positions_world, load_person, person_vertices
from sim.rigtruth import render_true_view, sim_world, write_truth_from_frames
from sim.scene import SceneRenderer, arc_rig, default_scene, focal_guess_px
from viewsynth.imageio import read_rgb

pytestmark = pytest.mark.unit
needs_person = pytest.mark.skipif(not PERSON_GLB.is_file(), reason=f"shared data {PERSON_GLB} is absent")

T0_NS = 1_767_268_800 * 1_000_000_000 + 123_456_789
PAPER_SPREAD_MS = 15.77


@needs_person
def test_joints_sit_inside_the_posed_figure():
    model = load_person()
    for k in range(4):
        t = T0_NS + k * 370_000_000
        joints, verts = joint_positions_world(t, 1.0, model), person_vertices(t, 1.0, model)
        assert joints.shape == (len(model.skin_joints), 3)
        lo, hi = verts.min(axis=0) - 0.05, verts.max(axis=0) + 0.05
        assert np.all((joints >= lo) & (joints <= hi))


@needs_person
def test_joint_travel_zero_linear_and_scales_with_motion_speed():
    s1 = default_scene(0, subject="person")
    s2 = default_scene(0, subject="person", motion_speed=2.0)
    assert fastest_joint_travel_mm(s1, T0_NS, T0_NS) == 0.0
    assert joint_travel_for_spread_mm(s1, 0.0, T0_NS) == 0.0
    d2, d4, d8 = (joint_travel_for_spread_mm(s1, ms, T0_NS) for ms in (2.0, 4.0, 8.0))
    assert 0 < d2 < d4 < d8
    assert d4 / d2 == pytest.approx(2.0, rel=0.1) and d8 / d4 == pytest.approx(2.0, rel=0.1)
    # The pose depends on true_ns * motion_speed only: twice as fast = twice the spread at twice the time.
    assert joint_travel_for_spread_mm(s2, 4.0, T0_NS) == pytest.approx(joint_travel_for_spread_mm(s1, 8.0, 2 * T0_NS),
                                                                       rel=1e-6)
    paper = joint_travel_for_spread_mm(s1, PAPER_SPREAD_MS, T0_NS)
    assert 10.0 < paper < 150.0                     # a walking figure's hand: metres per second
    assert joint_travel_for_spread_mm(s2, PAPER_SPREAD_MS, T0_NS) > paper
    # Symmetric in the instants and centred on t.
    assert fastest_joint_travel_mm(s1, T0_NS + 2_000_000, T0_NS - 2_000_000) == pytest.approx(d4)
    with pytest.raises(ValueError):
        joint_travel_for_spread_mm(s1, -1.0, T0_NS)


def test_joint_travel_of_the_cylinder_is_zero():
    scene = default_scene(0, subject="cylinder")
    assert fastest_joint_travel_mm(scene, T0_NS, T0_NS + 50_000_000) == 0.0
    assert joint_travel_for_spread_mm(scene, PAPER_SPREAD_MS, T0_NS) == 0.0


def test_focal_guess_is_seeded_bounded_stable_and_never_the_truth():
    f = 640.0
    guesses = [focal_guess_px(f, 0, i) for i in range(400)]
    assert all(g != f and abs(g / f - 1.0) <= 0.05 for g in guesses)
    assert focal_guess_px(f, 0, 3) == guesses[3]                        # stable per camera
    assert len(set(guesses[:8])) == 8                                   # cameras differ
    assert focal_guess_px(f, 1, 3) != guesses[3]                        # and seeds
    errors = np.array(guesses) / f - 1.0
    assert errors.min() < -0.045 and errors.max() > 0.045 and abs(errors.mean()) < 0.01   # uniform over +-5 %
    assert abs(focal_guess_px(1280.0, 0, 3) / 1280.0 - guesses[3] / f) < 1e-12           # relative: per camera
    assert abs(focal_guess_px(f, 0, 5, rel_error=0.01) / f - 1.0) <= 0.01
    for bad in (0.0, -0.05, 1.0):
        with pytest.raises(ValueError):
            focal_guess_px(f, 0, 0, rel_error=bad)


def test_sim_world_is_the_arc_the_camera_rendered():
    params = {"seed": 3, "n_cameras": 4, "image_size_wh": [400, 300], "index": 2}
    scene, rig = sim_world(params)
    assert scene.subject == "cylinder" and scene.motion_speed == 1.0
    ref = list(arc_rig(4, image_size_wh=(400, 300), scene=default_scene(3)).values())
    assert [c.name for c in rig] == [c.name for c in ref]
    for a, b in zip(rig, ref):
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t, b.t)
    _, big = sim_world(params, image_size_wh=(800, 600))
    np.testing.assert_array_equal(big[2].R, rig[2].R)
    assert big[2].image_size_wh == (800, 600) and big[2].K[0, 0] == 2 * rig[2].K[0, 0]


@needs_person
def test_true_view_matches_the_rig_truth_and_the_photo(tmp_path):
    """render_true_view from a frame's extra.sim gives exactly the truth sim.rigtruth writes, and
    from a make_sim_shot shot.json's sim the world of its photos."""
    from sim.shot import make_sim_shot
    from sim.truth import load_truth

    t_ns = T0_NS + 7_000_000
    extra = {"index": 1, "n_cameras": 3, "seed": 0, "image_size_wh": [400, 300], "true_exposure_ns": t_ns,
             "subject": "person", "motion_speed": 2.0}
    assert write_truth_from_frames(tmp_path / "live", {"left": {"extra": {"sim": extra}}}) == ["left"]
    truth = load_truth(tmp_path / "live")
    view = render_true_view(extra, "left", t_ns)
    assert view.camera.name == "left" and view.image.shape == (300, 400, 3) and view.image.dtype == np.uint8
    np.testing.assert_array_equal(view.subject_mask, truth["masks"]["left"])
    np.testing.assert_array_equal(view.depth_m, truth["depths"]["left"])
    np.testing.assert_array_equal(view.camera.K, truth["cameras"]["left"].K)
    assert (view.subject_mask > 0).sum() > 1000
    # The image is the scene renderer's at that instant (subject included, not the background).
    scene, rig = sim_world(extra)
    np.testing.assert_array_equal(view.image, SceneRenderer(scene, rig[1]).render(t_ns))
    assert np.abs(view.image.astype(int) - truth["backgrounds"]["left"]).max() > 50

    make_sim_shot(tmp_path / "shot", n_cameras=3, image_size_wh=(400, 300), subject="person", motion_speed=2.0,
                  time_ns=T0_NS, capture_offsets_ns={"cam02": 9_000_000})
    sim = json.loads((tmp_path / "shot" / "shot.json").read_text())["sim"]
    shot_truth = load_truth(tmp_path / "shot")
    ref = render_true_view(sim, "cam02", shot_truth["capture_ns"]["cam02"])
    np.testing.assert_array_equal(ref.subject_mask, shot_truth["masks"]["cam02"])
    photo = read_rgb(tmp_path / "shot" / "frames" / "cam02.jpg").astype(np.float64)
    psnr = 10 * np.log10(255.0 ** 2 / np.mean((photo - ref.image) ** 2))
    assert psnr > 30.0                               # only the JPEG between them
    with pytest.raises(KeyError):
        render_true_view(sim, "cam07", T0_NS)
