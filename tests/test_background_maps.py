"""The background's coarse ray maps (``viewsynth.render.coarse_maps``) against the exact ones.

A cell interpolated bilinearly from its four nodes is off by at most ``step^2 / 8 (max |f_xx|
+ max |f_yy|)`` over the cell (the tensor-product linear interpolation bound); here the second
derivatives come from the exact full-resolution map (1 px second differences). Cells a crease
passes through (floor/wall, the plane's horizon) must be exact. The source's frame border is no
crease: the maps run on past it, and the remap's constant border cuts them there, so the
coarse and exact maps leave the frame within the bound of each other.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from viewsynth.camera import CameraModel
from viewsynth.path import look_at_rotation
from viewsynth.render import (BG_MAP_STEP_PX, BG_MAP_TOL_PX, INVALID_COORD, Renderer, Room, background_ray_maps,
                              coarse_maps, prepare_source)
from viewsynth.scene import Cylinder, Plane, homography_dst_from_src

pytestmark = pytest.mark.unit

UP = np.array([0.0, 0.0, 1.0])
SIZE = (320, 240)


def _camera(name, C, target, size=SIZE, f=1.2, dist=None):
    w, h = size
    K = np.array([[f * w, 0, w / 2 - 0.5], [0, f * w, h / 2 - 0.5], [0, 0, 1]])
    R = look_at_rotation(np.asarray(C, float), np.asarray(target, float), UP)
    d = np.zeros(5) if dist is None else np.asarray(dist, float)
    return CameraModel(name, size, K, d, R, -R @ np.asarray(C, float))


def _full(virtual):
    """(h, w) float64 x and y of every pixel of ``virtual``."""
    w, h = virtual.image_size_wh
    return np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))


def _cell_max(a, s):
    """(gh, gw) max of a (h, w) array over each s x s cell (cells cut by the frame edge included)."""
    h, w = a.shape
    gh, gw = -(-h // s), -(-w // s)
    p = np.full((gh * s, gw * s), -np.inf)
    p[:h, :w] = a
    return p.reshape(gh, s, gw, s).max(axis=(1, 3))


def _in_frame(x, y, w, h, margin):
    return (x > -margin) & (x < w - 1 + margin) & (y > -margin) & (y < h - 1 + margin)


def _check_against_exact(exact, virtual, step=BG_MAP_STEP_PX, frames_wh=None):
    """Coarse vs exact maps: the validity is the same, cells with a crease are exact and the others
    are within their bilinear bound; returns (max error px, fraction of pixels computed exactly,
    number of crease cells). With ``frames_wh`` the bound holds where the exact map lands within
    ``step`` px of the image, and elsewhere the coarse map lands outside the image too."""
    calls = []

    def counted(xs, ys):
        calls.append(xs.size)
        return exact(xs, ys)

    wh = virtual.image_size_wh
    coarse = coarse_maps(counted, wh, step, frames_wh=frames_wh)
    mx, my, lab = exact(*_full(virtual))
    worst, creases = 0.0, 0
    for k in range(len(lab)):
        valid = lab[k] > 0
        assert np.array_equal(coarse[k][..., 0] != INVALID_COORD, valid)
        err = np.where(valid, np.maximum(np.abs(coarse[k][..., 0] - mx[k]), np.abs(coarse[k][..., 1] - my[k])), 0.0)
        if frames_wh is not None:
            fw, fh = frames_wh[k]
            far = valid & ~_in_frame(mx[k], my[k], fw, fh, step)
            assert not np.any(_in_frame(coarse[k][..., 0], coarse[k][..., 1], fw, fh, 1)[far]), \
                "a pixel the source does not see was interpolated into its frame"
            err[far] = 0.0
        # a crease in the cell or one pixel around it: the labels are not all one
        lab_i = lab[k].astype(np.int16)
        lo = cv2.erode(lab_i, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
        hi = cv2.dilate(lab_i, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
        crease = _cell_max((lo != hi).astype(float), step) > 0
        creases += int(crease.sum())
        # 1 px second differences; a cell without a crease has one label over it and the pixel
        # around it, so there they are the map's own
        def per_pixel(cells, shape=valid.shape):
            return cells.repeat(step, 0).repeat(step, 1)[:shape[0], :shape[1]]

        d2 = np.zeros(valid.shape)
        for f in (mx[k].astype(np.float64), my[k].astype(np.float64)):
            d2x, d2y = np.zeros_like(f), np.zeros_like(f)
            d2x[:, 1:-1] = np.abs(f[:, 2:] - 2 * f[:, 1:-1] + f[:, :-2])
            d2y[1:-1] = np.abs(f[2:] - 2 * f[1:-1] + f[:-2])
            d2 = np.maximum(d2, per_pixel(_cell_max(d2x, step)) + per_pixel(_cell_max(d2y, step)))
        bound = step**2 / 8.0 * d2 + 1e-4  # + float32 rounding of the maps
        exact_cells = per_pixel(crease)
        assert err[exact_cells].max(initial=0) <= 1e-4, "a cell with a crease was interpolated"
        assert np.all(err[~exact_cells] <= bound[~exact_cells] * 1.05), "an interpolated cell is off by more than its bound"
        worst = max(worst, float(err.max()))
    return worst, (sum(calls) - calls[0]) / (wh[0] * wh[1]), creases


ROOM = Room(Plane([0.0, 0.0, 0.0], UP), np.array([0.0, 0.0, 1.0]), 3.0)


def _room_views():
    # the virtual camera sees floor and wall (their crease across the frame); the source, turned
    # away by 40 deg, covers part of the view (its frame border crosses the view)
    virtual = _camera("v", [1.2, 0.3, 1.4], [-1.5, 0.4, 0.5])
    source = _camera("s", [1.0, -0.6, 1.5], [-1.2, 1.8, 0.6])
    return virtual, source


def test_room_coarse_maps_are_exact_at_the_creases_and_within_the_bilinear_bound_elsewhere():
    virtual, source = _room_views()
    _, _, lab = background_ray_maps(virtual, [source], [None], ROOM, *_full(virtual))
    mx, my, lab = background_ray_maps(virtual, [source], [None], ROOM, *_full(virtual))
    assert {1, 2} <= set(np.unique(lab)), "the view must hold floor and wall"
    w, h = source.image_size_wh

    def in_frame(x, y):
        return (x > -1) & (x < w) & (y > -1) & (y < h)

    out = (lab[0] > 0) & ~in_frame(mx[0], my[0])
    assert 0.05 < out.mean() < 0.8, "the source's frame border must cross the view"
    worst, frac, creases = _check_against_exact(
        lambda xs, ys: background_ray_maps(virtual, [source], [None], ROOM, xs, ys), virtual, frames_wh=[(w, h)])
    assert creases > 20
    assert worst <= 2 * BG_MAP_TOL_PX  # the node estimate of the bound holds the tolerance to its own accuracy
    assert frac < 0.3, f"{frac:.0%} of the pixels computed exactly: the grid saves little"
    # what the remap takes from the source: the same pixels but within the error of the frame's edge
    coarse = coarse_maps(lambda xs, ys: background_ray_maps(virtual, [source], [None], ROOM, xs, ys), SIZE,
                         frames_wh=[(w, h)])[0]
    differ = in_frame(coarse[..., 0], coarse[..., 1]) != in_frame(mx[0], my[0])
    edge_px = np.minimum(np.minimum(np.abs(mx[0] + 1), np.abs(mx[0] - w)), np.minimum(np.abs(my[0] + 1), np.abs(my[0] - h)))
    assert np.all(edge_px[differ] <= worst + 1e-4)


def test_plane_ray_maps_are_the_homography():
    plane = Plane([0.0, 2.0, 1.0], [0.2, -1.0, 0.3])
    virtual = _camera("v", [0.3, -1.0, 1.2], [0.0, 2.0, 1.0])
    source = _camera("s", [-0.6, -1.1, 1.3], [0.1, 2.0, 1.1])
    xs, ys = _full(virtual)
    mx, my, lab = background_ray_maps(virtual, [source], [plane], None, xs, ys)
    H = homography_dst_from_src(source, virtual, plane)
    p = np.stack([xs, ys, np.ones_like(xs)], -1) @ H.T
    u, v = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
    ok = lab[0] > 0
    seen = ok & _in_frame(mx[0], my[0], *source.image_size_wh, 1)
    assert seen.mean() > 0.3 and not seen.all()
    assert np.abs(mx[0][ok] - u[ok]).max() < 1e-3 and np.abs(my[0][ok] - v[ok]).max() < 1e-3


def test_tilted_plane_through_a_distorted_camera_with_its_horizon_in_view():
    # a floor-like plane tilted 10 deg, seen at a grazing angle: the horizon (no hit beyond it)
    # crosses the view and the maps curve steeply just below it
    plane = Plane([0.0, 0.0, 0.0], [np.sin(np.radians(10)), 0.0, np.cos(np.radians(10))])
    virtual = _camera("v", [0.0, -2.0, 1.0], [0.0, 2.0, 0.6], dist=[-0.05, 0.12, 0.0, 0.0, 0.0])
    source = _camera("s", [0.5, -2.2, 1.2], [0.2, 2.0, 0.2])
    xs, ys = _full(virtual)
    _, _, lab = background_ray_maps(virtual, [source], [plane], None, xs, ys)
    assert 0.2 < (lab[0] > 0).mean() < 0.9
    worst, frac, creases = _check_against_exact(
        lambda a, b: background_ray_maps(virtual, [source], [plane], None, a, b), virtual)
    assert creases > 20
    assert worst <= 2 * BG_MAP_TOL_PX
    assert frac < 0.3


@pytest.mark.parametrize("proxy", ["room", "plane"])
def test_plan_background_maps_are_the_exact_maps_to_the_fixed_point_step(proxy):
    """``Renderer.plan`` goes through the coarse maps (a room, or a plane with a distorted virtual
    camera) and its fixed-point maps agree with the exact ones to the bound plus one rounding."""
    virtual, source = _room_views()
    plane = Plane([-2.5, 0.0, 0.0], [1.0, 0.0, 0.0])
    if proxy == "plane":
        virtual = CameraModel("v", SIZE, virtual.K, np.array([-0.05, 0.12, 0, 0, 0]), virtual.R, virtual.t)
    w, h = SIZE
    rgb = np.full((h, w, 3), 128, np.uint8)
    src = prepare_source(source, rgb, np.zeros((h, w), np.uint8), rgb, plane)
    r = Renderer({"s": src}, Cylinder([-1.0, 0.4, 0.9], UP, 0.2, 0.8), room=ROOM if proxy == "room" else None)
    p = r.plan(virtual, ["s"], [1.0], foreground=False)
    assert p.bg[0][0] == "map"
    m = cv2.convertMaps(p.bg[0][1], p.bg[0][2], cv2.CV_32FC2)[0]
    mx, my, lab = background_ray_maps(virtual, [source], [plane], r.room, *_full(virtual))
    ok = lab[0] > 0
    assert np.array_equal((m[..., 0] != INVALID_COORD) | (m[..., 1] != INVALID_COORD), ok)
    near = ok & _in_frame(mx[0], my[0], w, h, BG_MAP_STEP_PX)  # elsewhere the remap takes nothing
    assert not np.any(_in_frame(m[..., 0], m[..., 1], w, h, 1)[ok & ~near])
    err = np.maximum(np.abs(m[..., 0] - mx[0]), np.abs(m[..., 1] - my[0]))[near]
    assert near.mean() > 0.3
    assert err.max() <= 2 * BG_MAP_TOL_PX + 1.0 / 64.0 + 1e-4  # + half a fixed-point step (1/32 px)


def test_coarse_maps_refuse_an_odd_step():
    virtual, source = _room_views()
    with pytest.raises(ValueError, match="even"):
        coarse_maps(lambda a, b: background_ray_maps(virtual, [source], [None], ROOM, a, b), SIZE, 5)
