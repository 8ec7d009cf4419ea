"""A vectorised z-buffer triangle rasteriser (numpy): depth and interpolated vertex attributes.

One place for drawing triangle meshes on the CPU: the visual hull's per-camera depth
(``viewsynth.hull``) and the depth-mesh renderer (``viewsynth.depthrender``) both use it.

Convention:
    Pixel ``(x, y)`` has its centre at integer coordinates ``(x, y)`` (OpenCV's ``remap`` and
    ``project``); a pixel is covered by a triangle when its centre is inside it or on an edge
    (shared edges belong to both triangles: no cracks). Depth is the camera z, interpolated as
    ``1/z`` linearly on screen; attributes are interpolated perspective-correctly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Candidate (triangle, pixel) pairs per batch: bounds the temporaries to a few tens of MB.
_BATCH_PAIRS = 1 << 21


@dataclass(frozen=True)
class Raster:
    """A rasterised mesh.

    Attributes:
        depth: (H, W) float32 camera z of the nearest surface, ``inf`` where nothing is drawn.
        attrs: (H, W, C) float32 perspective-correct attributes of the nearest surface (0 where
            nothing is drawn), or None when no attributes were given.
        triangle: (H, W) int32 index of the nearest triangle, -1 where nothing is drawn.
    """

    depth: np.ndarray
    attrs: np.ndarray | None
    triangle: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """(H, W) bool, a triangle covers the pixel."""
        return self.triangle >= 0


def rasterize(px: np.ndarray, z: np.ndarray, triangles: np.ndarray, size_wh: tuple[int, int],
              attrs: np.ndarray | None = None, min_z: float = 1e-6) -> Raster:
    """Draw triangles with a z-buffer.

    Vectorised over every (triangle, pixel of its bounding box) pair: per-triangle affine
    barycentrics, the nearest candidate per pixel kept (``np.minimum.at`` on z). Triangles
    with a vertex at ``z <= min_z`` are skipped (no near-plane clipping); both windings are drawn.

    Args:
        px: (V, 2) vertex pixel coordinates in the target image.
        z: (V,) vertex camera depth (any unit; the output is in the same unit).
        triangles: (T, 3) vertex indices.
        size_wh: (width, height) of the target image, pixels.
        attrs: optional (V, C) per-vertex attributes.
        min_z: the nearest depth drawn.

    Returns:
        ``Raster`` with (H, W) depth, (H, W, C) attributes and (H, W) triangle index.
    """
    px = np.asarray(px, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64).ravel()
    tri = np.asarray(triangles, dtype=np.intp).reshape(-1, 3)
    if px.ndim != 2 or px.shape[1] != 2 or len(z) != len(px):
        raise ValueError(f"rasterize needs px (V, 2) and z (V,), got {px.shape} and {z.shape}")
    if attrs is not None:
        attrs = np.asarray(attrs, dtype=np.float64)
        if attrs.ndim != 2 or len(attrs) != len(px):
            raise ValueError(f"rasterize needs attrs (V, C) with V = {len(px)}, got {attrs.shape}")
    w, h = (int(v) for v in size_wh)
    zbuf = np.full(h * w, np.inf)
    tbuf = np.full(h * w, -1, np.int64)
    abuf = None if attrs is None else np.zeros((h * w, attrs.shape[1]))
    if len(tri):
        _draw(px, z, tri, w, h, attrs, min_z, zbuf, tbuf, abuf)
    out_attrs = None if abuf is None else abuf.reshape(h, w, -1).astype(np.float32)
    return Raster(zbuf.reshape(h, w).astype(np.float32), out_attrs, tbuf.reshape(h, w).astype(np.int32))


def _draw(px, z, tri, w, h, attrs, min_z, zbuf, tbuf, abuf) -> None:
    x, y = px[:, 0], px[:, 1]
    tx, ty = x[tri], y[tri]  # (T, 3)
    area = (tx[:, 1] - tx[:, 0]) * (ty[:, 2] - ty[:, 0]) - (ty[:, 1] - ty[:, 0]) * (tx[:, 2] - tx[:, 0])
    with np.errstate(invalid="ignore"):
        x_lo = np.maximum(np.ceil(tx.min(axis=1)), 0)
        x_hi = np.minimum(np.floor(tx.max(axis=1)), w - 1)
        y_lo = np.maximum(np.ceil(ty.min(axis=1)), 0)
        y_hi = np.minimum(np.floor(ty.max(axis=1)), h - 1)
        ok = (np.all(z[tri] > min_z, axis=1) & (np.abs(area) > 1e-12) & (x_hi >= x_lo) & (y_hi >= y_lo))
    ids = np.flatnonzero(ok)
    if len(ids) == 0:
        return
    side = np.maximum(x_hi - x_lo, y_hi - y_lo)[ids].astype(np.int64) + 1
    # Triangles grouped by bounding-box side: each group is one broadcast over a fixed S x S
    # stencil (no per-pair gathers), the candidates beyond a triangle's own box fail the test.
    for lo_side, hi_side in _SIDE_CLASSES:
        sel = ids[(side > lo_side) & (side <= hi_side)]
        if len(sel) == 0:
            continue
        s = hi_side if hi_side < _BIG else int(side[np.searchsorted(ids, sel)].max())
        per = max(1, _BATCH_PAIRS // (s * s))
        for i in range(0, len(sel), per):
            _draw_group(sel[i:i + per], s, x_lo, y_lo, x_hi, y_hi, tx, ty, area, z, tri, w, attrs,
                        zbuf, tbuf, abuf)


_BIG = 1 << 30
_SIDE_CLASSES = ((0, 2), (2, 3), (3, 4), (4, 6), (6, 8), (8, 12), (12, 16), (16, 24), (24, 32), (32, 64),
                 (64, _BIG))


def _draw_group(ids, s, x_lo, y_lo, x_hi, y_hi, tx, ty, area, z, tri, w, attrs, zbuf, tbuf, abuf) -> None:
    off = np.arange(s, dtype=np.float64)
    if s * s * len(ids) > 4 * _BATCH_PAIRS:  # one huge triangle: rows of its box one at a time
        for t in ids:
            _draw_rows(t, x_lo, y_lo, x_hi, y_hi, tx, ty, area, z, tri, w, attrs, zbuf, tbuf, abuf)
        return
    qx = (x_lo[ids][:, None, None] + off[None, None, :])  # (n, 1, s)
    qy = (y_lo[ids][:, None, None] + off[None, :, None])  # (n, s, 1)
    in_box = (qx <= x_hi[ids][:, None, None]) & (qy <= y_hi[ids][:, None, None])
    _shade(ids, qx, qy, in_box, tx, ty, area, z, tri, w, attrs, zbuf, tbuf, abuf)


def _draw_rows(t, x_lo, y_lo, x_hi, y_hi, tx, ty, area, z, tri, w, attrs, zbuf, tbuf, abuf) -> None:
    ids = np.array([t])
    xs = np.arange(x_lo[t], x_hi[t] + 1)
    rows = max(1, _BATCH_PAIRS // len(xs))
    for y0 in np.arange(y_lo[t], y_hi[t] + 1, rows):
        ys = np.arange(y0, min(y0 + rows, y_hi[t] + 1))
        qx, qy = xs[None, None, :], ys[None, :, None]
        _shade(ids, qx, qy, np.ones((1, len(ys), len(xs)), bool), tx, ty, area, z, tri, w, attrs, zbuf, tbuf, abuf)


def _shade(ids, qx, qy, in_box, tx, ty, area, z, tri, w, attrs, zbuf, tbuf, abuf) -> None:
    """Barycentric test, z-test and attribute write of the pixel centres (qx, qy) (broadcast to
    (n, rows, cols)) against triangles ``ids`` (n,)."""
    inv = (1.0 / area[ids])[:, None, None]
    x0, y0 = tx[ids, 0][:, None, None], ty[ids, 0][:, None, None]
    dx, dy = qx - x0, qy - y0
    # Barycentric weights of vertices 1 and 2 as affine functions of the pixel centre.
    l1 = ((ty[ids, 2] - ty[ids, 0])[:, None, None] * dx - (tx[ids, 2] - tx[ids, 0])[:, None, None] * dy) * inv
    l2 = ((tx[ids, 1] - tx[ids, 0])[:, None, None] * dy - (ty[ids, 1] - ty[ids, 0])[:, None, None] * dx) * inv
    eps = -1e-9
    inside = in_box & (l1 >= eps) & (l2 >= eps) & (l1 + l2 <= 1.0 - eps)
    n_i, r_i, c_i = np.nonzero(inside)
    l1, l2 = l1[n_i, r_i, c_i], l2[n_i, r_i, c_i]
    l0 = 1.0 - l1 - l2
    qxb = np.broadcast_to(qx, inside.shape)[n_i, r_i, c_i]
    qyb = np.broadcast_to(qy, inside.shape)[n_i, r_i, c_i]
    pix = (qyb * w + qxb).astype(np.int64)
    t = ids[n_i]
    iz0, iz1, iz2 = (1.0 / z[tri[t, k]] for k in range(3))
    inv_z = l0 * iz0 + l1 * iz1 + l2 * iz2
    depth = 1.0 / inv_z
    np.minimum.at(zbuf, pix, depth)
    win = depth <= zbuf[pix]  # equal depths on a shared edge are the same surface point
    pix, t = pix[win], t[win]
    tbuf[pix] = t
    if abuf is not None:
        s = depth[win]
        w0, w1, w2 = l0[win] * iz0[win] * s, l1[win] * iz1[win] * s, l2[win] * iz2[win] * s
        abuf[pix] = (w0[:, None] * attrs[tri[t, 0]] + w1[:, None] * attrs[tri[t, 1]]
                     + w2[:, None] * attrs[tri[t, 2]])
