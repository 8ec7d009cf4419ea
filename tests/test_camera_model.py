"""``CameraModel.project`` with lens distortion: the vectorised OpenCV model (k1, k2, p1, p2, k3)
against ``cv2.projectPoints`` itself."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from viewsynth.camera import CameraModel
from viewsynth.path import look_at_rotation

pytestmark = pytest.mark.unit


def _camera(dist) -> CameraModel:
    K = np.array([[612.0, 0.0, 401.5], [0.0, 608.0, 707.25], [0.0, 0.0, 1.0]])
    C = np.array([2.5, -1.0, 1.4])
    R = look_at_rotation(C, np.array([0.0, 0.3, 0.9]), np.array([0.0, 0.0, 1.0]))
    return CameraModel("c", (800, 1422), K, np.asarray(dist, float), R, -R @ C)


@pytest.mark.parametrize("dist", [
    [-0.21, 0.08, 0.001, -0.0007, -0.012],  # a wide phone lens, barrel
    [0.05, -0.3, 0.0, 0.0],  # four coefficients: k3 = 0
    [0.0, 0.0, 0.002, -0.001, 0.0],  # tangential only
])
def test_distorted_projection_is_opencv_s(dist):
    cam = _camera(dist)
    pts = np.random.default_rng(3).uniform([-1.5, -1.5, 0.0], [1.5, 2.0, 2.0], (5000, 3))
    uv, z = cam.project(pts)
    rvec, _ = cv2.Rodrigues(cam.R)
    ref, _ = cv2.projectPoints(pts, rvec, cam.t, cam.K, cam.dist)
    ref = ref.reshape(-1, 2)
    front = z > 0.1
    assert front.mean() > 0.5
    assert np.abs(uv[front] - ref[front]).max() < 1e-6
    assert np.allclose(z, (pts @ cam.R.T + cam.t)[:, 2])
    flat, _ = cam.project(pts, distort=False)
    assert np.abs(flat[front] - uv[front]).max() > 1.0  # the distortion is not a no-op here


def test_same_as_compares_size_intrinsics_lens_and_pose():
    cam = _camera([-0.21, 0.08, 0.0, 0.0, 0.0])
    copy = CameraModel("other name", cam.image_size_wh, cam.K.copy(), cam.dist.copy(), cam.R.copy(), cam.t + 1e-12)
    assert cam.same_as(copy)
    moved = CameraModel("c", cam.image_size_wh, cam.K, cam.dist, cam.R, cam.t + [0.0, 0.0, 0.01])
    pinhole = CameraModel("c", cam.image_size_wh, cam.K, np.zeros(5), cam.R, cam.t)
    assert not cam.same_as(moved) and not cam.same_as(pinhole) and not cam.same_as(cam.scaled(0.5))
