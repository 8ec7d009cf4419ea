"""The depth stage (``pipeline.depth``) on a 8-camera analytic sphere (tests/test_hull_depth.py's
scene): the files round-trip through ``ShotDir`` to within the chosen unit, the unit is under the
parallax bound, a bad camera is named and left out while the others get depth, and the stage
refuses a shot with no usable camera."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from pipeline.depth import DepthError, compute_depth, depth_unit_m, read_depth, shot_depth, UNIT_PARALLAX_PX
from pipeline.shotdir import ShotDir, safe_relpath
from tests.test_hull_depth import ring, sphere_view

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def scene8():
    cams = ring(8)
    views = {c: sphere_view(cam) for c, cam in cams.items()}
    return cams, {c: v[0] for c, v in views.items()}, {c: v[1] for c, v in views.items()}


def test_depth_files_round_trip_within_the_unit_and_the_unit_is_below_the_parallax_bound(tmp_path, scene8):
    cams, masks, true_depth = scene8
    result = shot_depth(tmp_path, cams, masks)
    assert set(result.depths) == set(cams) and result.issues == []
    assert result.k == 0  # the final carve; k = 1 only screened
    shot = ShotDir(tmp_path)
    for c in cams:
        assert safe_relpath(shot.depth(c).relative_to(tmp_path).as_posix()) in shot.store_files()
    back = read_depth(shot, cams)
    for c, d in result.depths.items():
        ok = d > 0
        assert np.array_equal(back.depths[c] > 0, ok)
        assert np.abs(back.depths[c][ok] - d[ok]).max() <= 0.5 * result.unit_m + 1e-6  # float32 at 3 m: 2.4e-7
        assert np.abs(back.confs[c] - result.confs[c]).max() <= 0.5 / 255 + 1e-6
        # the hull holds the sphere: its depth is never behind the true surface (by a voxel)
        both = ok & (true_depth[c] > 0)
        assert np.median(true_depth[c][both] - d[both]) >= -0.01
    # one unit moves a point by at most UNIT_PARALLAX_PX in the nearest camera (f B dz / z^2)
    f, baseline = 500.0, min(np.linalg.norm(cams["c0"].center - cams[o].center) for o in cams if o != "c0")
    z_min = min(float(d[d > 0].min()) for d in result.depths.values())
    assert f * baseline * result.unit_m / z_min ** 2 <= UNIT_PARALLAX_PX * 1.001
    assert result.unit_m == depth_unit_m(cams, result.depths)
    again = shot_depth(tmp_path, cams, masks)  # the files are reused
    assert set(again.timings_s) == {"read"}


def test_a_camera_with_a_bad_mask_is_named_and_left_out_the_others_get_depth(tmp_path, scene8, caplog):
    cams, masks, _ = scene8
    bad = dict(masks)
    bad["c2"] = np.zeros_like(masks["c2"])
    bad["c4"] = np.roll(masks["c4"], 120, axis=1)  # a mask of something else: inconsistent with the hull
    with caplog.at_level(logging.WARNING, logger="freezeframe.depth"):
        result = shot_depth(tmp_path, cams, bad)
    reasons = {i.camera: i.reason for i in result.issues}
    assert reasons == {"c2": "empty_mask", "c4": "inconsistent"}
    assert set(result.depths) == set(cams) - {"c2", "c4"}
    assert "camera c2 left out (empty_mask)" in caplog.text and "camera c4 left out (inconsistent)" in caplog.text
    assert not ShotDir(tmp_path).depth("c2").exists()
    again = shot_depth(tmp_path, cams, bad)  # reused: the cameras left out are recorded with the files
    assert set(again.timings_s) == {"read"} and {i.camera for i in again.issues} == {"c2", "c4"}


def test_no_usable_camera_is_a_depth_error(scene8):
    cams, masks, _ = scene8
    with pytest.raises(DepthError, match="no visual hull"):
        compute_depth(cams, {c: np.zeros_like(m) for c, m in masks.items()})


def test_refinement_pairs_cameras_with_near_neighbours_only(scene8, monkeypatch):
    import pipeline.depth as stage
    from pipeline.depth import REFINE_MAX_DEG, REFINE_MIN_SHIFT_PX, refine_plan
    from viewsynth.planesweep import DEFAULT_SWEEP, shift_px

    cams, masks, true_depth = scene8  # 8 cameras 45 degrees apart in azimuth (elevations +-20)
    images = {c: np.zeros((*m.shape, 3), np.uint8) for c, m in masks.items()}
    assert refine_plan(cams, true_depth, images) == {}  # every neighbour is over 50 degrees away
    close = ring(6, step_deg=12.0)  # 12 degrees apart in azimuth, 40 in elevation between neighbours
    close_depth = {c: sphere_view(cam)[1] for c, cam in close.items()}
    flat = ring(6, elevations_deg=(0.0,), step_deg=12.0)
    flat_depth = {c: sphere_view(cam)[1] for c, cam in flat.items()}
    # at 400x300 the flat ring's sweep moves a neighbour's samples by a few pixels only: not run
    d = flat_depth["c0"]
    ys, xs = np.nonzero(d > 0)
    z = float(np.median(d[ys, xs]))
    moves = [shift_px(flat["c0"], flat[o], float(xs.mean()), float(ys.mean()), z * (1 + DEFAULT_SWEEP[0]),
                      z * (1 + DEFAULT_SWEEP[-1])) for o in ("c1", "c2")]
    assert 1.0 < np.median(moves) < REFINE_MIN_SHIFT_PX
    assert refine_plan(flat, flat_depth, {c: images["c0"] for c in flat}) == {}
    monkeypatch.setattr(stage, "REFINE_MIN_SHIFT_PX", 0.0)  # the angles alone from here on
    plan = refine_plan(flat, flat_depth, {c: images["c0"] for c in flat})
    assert plan["c0"] == ["c1", "c2"] and plan["c3"] in (["c2", "c4"], ["c4", "c2"])
    assert all(len(v) == 2 for v in plan.values())
    # at the subject, with 40 degrees of elevation between neighbours: the camera of the same
    # elevation 24 degrees of azimuth away is 26 degrees away, the next one down or up 47, both
    # within REFINE_MAX_DEG; the next of the same elevation (51) and the rest (60, 78) are not
    assert 47.2 < REFINE_MAX_DEG < 50.7
    plan = refine_plan(close, close_depth, {c: images["c0"] for c in close})
    # c1 and c4 have two cameras at 47 degrees (one up, one down): either is the second
    assert {c: v for c, v in plan.items() if c not in ("c1", "c4")} == {
        "c0": ["c2", "c1"], "c2": ["c0", "c4"], "c3": ["c1", "c5"], "c5": ["c3", "c4"]}
    assert plan["c1"][0] == "c3" and plan["c1"][1] in ("c0", "c2")
    assert plan["c4"][0] == "c2" and plan["c4"][1] in ("c3", "c5")


def test_the_files_written_on_a_writer_are_on_disk_once_it_is_done_and_a_failure_is_a_warning(tmp_path, scene8,
                                                                                                caplog, monkeypatch):
    """``shot_depth(writer=)`` returns the arrays before the files exist (the render needs the
    arrays, a re-render the files); the files are the inline write's; a write that fails is
    logged, not raised (the render goes on; a re-render computes the depth again)."""
    from concurrent.futures import ThreadPoolExecutor
    import threading

    import pipeline.depth as stage

    cams, masks, _ = scene8
    inline = shot_depth(tmp_path / "inline", cams, masks)
    gate = threading.Event()
    write = stage.write_depth
    monkeypatch.setattr(stage, "write_depth", lambda *a: gate.wait(30) and write(*a))
    shot = ShotDir(tmp_path / "later")
    with ThreadPoolExecutor(1) as pool:
        result = shot_depth(shot.root, cams, masks, writer=pool)
        assert not any(shot.depth_json(c).exists() for c in cams), "written before the result was returned"
        gate.set()
    assert "write" not in result.timings_s
    back, want = read_depth(shot, cams), read_depth(ShotDir(tmp_path / "inline"), cams)
    for c in cams:
        assert np.array_equal(back.depths[c], want.depths[c]) and np.array_equal(back.confs[c], want.confs[c])
    assert set(result.depths) == set(inline.depths)

    def full_disk(*a):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(stage, "write_depth", full_disk)
    with caplog.at_level(logging.WARNING, logger="freezeframe.depth"), ThreadPoolExecutor(1) as pool:
        result = shot_depth(tmp_path / "full", cams, masks, writer=pool)
    assert set(result.depths) == set(cams)
    assert "depth files of" in caplog.text and "No space left on device" in caplog.text
