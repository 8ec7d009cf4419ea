"""Tier 1: the Rerun logging of nodes/runtime/viz.py, read back from the .rrd file it wrote."""

import numpy as np
import pytest

from tests.conftest import RrdContents
from viewsynth.camera import CameraModel

pytestmark = pytest.mark.unit

rr = pytest.importorskip("rerun", reason="rerun-sdk (the server extra)")


def record(tmp_path, log) -> RrdContents:
    path = tmp_path / "viz.rrd"
    rec = rr.RecordingStream("freezeframe", recording_id="viz-test")
    rec.save(str(path))
    log(rec)
    rec.flush()
    del rec
    return RrdContents(path)


def camera() -> CameraModel:
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # not symmetric: catches a transpose
    return CameraModel("c03", (320, 240), [[300, 0, 160], [0, 300, 120], [0, 0, 1]], R=R, t=[0.1, -0.2, 2.0])


def test_a_camera_is_its_cam_from_world_pose_pinhole_and_photo(tmp_path):
    from nodes.runtime import viz

    cam = camera()
    photo = np.zeros((240, 320, 3), np.uint8)
    got = record(tmp_path, lambda rec: viz.log_camera(rec, cam, photo, path="world/cams/c03", image_plane_distance=0.5))
    assert {"/world/cams/c03", "/world/cams/c03/image"} <= set(got.rows)
    R, t = got.pose("/world/cams/c03")
    np.testing.assert_allclose(R, cam.R)
    np.testing.assert_allclose(t, cam.t, atol=1e-6)
    # the pose is cam_from_world: Rerun's ChildFromParent
    assert got.values("/world/cams/c03", "Transform3D:relation")[-1] == [rr.TransformRelation.ChildFromParent.value]
    assert got.values("/world/cams/c03", "Pinhole:resolution")[-1] == [[320.0, 240.0]]
    assert got.values("/world/cams/c03", "Pinhole:image_plane_distance")[-1] == [0.5]
    assert got.values("/world/cams/c03", "TransformAxes3D:axis_length")[-1] == [0.0]  # no axis arrows
    assert got.image_shape("/world/cams/c03/image") == (240, 320, 3)


def test_a_rendered_frame_and_the_moving_camera(tmp_path):
    from nodes.runtime import viz

    cam = camera()
    frame = np.full((90, 160, 3), 200, np.uint8)
    got = record(tmp_path, lambda rec: viz.log_render_frame(rec, 7, frame, cam, image_plane_distance=0.2))
    assert got.image_shape("/render/frame") == (90, 160, 3)
    np.testing.assert_allclose(got.pose("/world/virtual/current")[0], cam.R)

