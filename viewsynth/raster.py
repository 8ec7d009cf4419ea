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

    Vectorised in two passes. Coverage and depth: the triangles are grouped by the side of
    their pixel bounding box, each group is one broadcast over a fixed S x S stencil of pixel
    centres (barycentric and ``1/z`` planes, float32), the nearest candidate per pixel kept
    with ``np.maximum.at`` on ``1/z``. Attributes: evaluated once per drawn pixel, from its
    winning triangle's planes (so their cost does not grow with the candidates). Triangles with
    a vertex at ``z <= min_z`` are skipped (no near-plane clipping); both windings are drawn.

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
    izbuf = np.zeros(h * w, np.float32)  # 1/z of the nearest surface, 0 = none
    tbuf = np.full(h * w, -1, np.int64)
    planes = _planes(px, z, tri, w, h, min_z)
    out_attrs = None if attrs is None else np.zeros((h, w, attrs.shape[1]), np.float32)
    if planes is not None:
        candidates = _coverage(planes, w, izbuf)
        for pix, t, iz in candidates:  # the winners, once every candidate has been z-tested
            win = iz >= izbuf[pix]
            tbuf[pix[win]] = t[win]
        if attrs is not None:
            _attributes(planes, tri, z, attrs, w, tbuf, out_attrs.reshape(h * w, -1))
    hit = tbuf >= 0
    depth = np.full(h * w, np.inf, np.float32)
    depth[hit] = 1.0 / izbuf[hit]
    ids = planes.ids if planes is not None else None
    triangle = np.where(hit, ids[np.maximum(tbuf, 0)] if ids is not None else -1, -1)
    return Raster(depth.reshape(h, w), out_attrs, triangle.reshape(h, w).astype(np.int32))


def facing(vertices: np.ndarray, triangles: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """The triangles of a closed mesh that face a viewpoint (its nearest surface from ``eye`` is
    made of them alone: a ray enters the solid through a facing triangle).

    The winding's sense is read off the mesh's signed volume, so either orientation works.

    Args:
        vertices: (V, 3) world points; triangles: (T, 3) vertex indices of a closed surface.
        eye: (3,) the viewpoint, world coordinates.

    Returns:
        (F, 3) the rows of ``triangles`` whose outward normal points to ``eye``.
    """
    v = np.asarray(vertices, np.float64)
    tri = np.asarray(triangles, np.intp).reshape(-1, 3)
    v0, v1, v2 = v[tri[:, 0]], v[tri[:, 1]], v[tri[:, 2]]
    n = np.cross(v1 - v0, v2 - v0)
    outward = 1.0 if float(np.einsum("ij,ij->", v0, n)) >= 0 else -1.0  # 6 x the signed volume
    return tri[outward * np.einsum("ij,ij->i", n, np.asarray(eye, np.float64) - v0) > 0]


@dataclass(frozen=True)
class _Planes:
    """Per drawn triangle (n of them, index i): its id in the input, pixel box and the affine
    planes of its barycentrics l1, l2 and of 1/z over the pixel offsets from the box corner."""

    ids: np.ndarray  # (n,) input triangle index
    x_lo: np.ndarray  # (n,) int64 box corner
    y_lo: np.ndarray
    box_w: np.ndarray  # (n,) int64 box size
    box_h: np.ndarray
    l1: np.ndarray  # (n, 3) float64: value at the corner, d/dx, d/dy
    l2: np.ndarray
    iz: np.ndarray  # (n, 3) the vertices' 1/z


def _planes(px, z, tri, w, h, min_z) -> _Planes | None:
    tx, ty = px[:, 0][tri], px[:, 1][tri]  # (T, 3)
    area = (tx[:, 1] - tx[:, 0]) * (ty[:, 2] - ty[:, 0]) - (ty[:, 1] - ty[:, 0]) * (tx[:, 2] - tx[:, 0])
    with np.errstate(invalid="ignore"):
        x_lo = np.maximum(np.ceil(tx.min(axis=1)), 0)
        x_hi = np.minimum(np.floor(tx.max(axis=1)), w - 1)
        y_lo = np.maximum(np.ceil(ty.min(axis=1)), 0)
        y_hi = np.minimum(np.floor(ty.max(axis=1)), h - 1)
        ok = (z[tri].min(axis=1) > min_z) & (np.abs(area) > 1e-12) & (x_hi >= x_lo) & (y_hi >= y_lo)
    ids = np.flatnonzero(ok)
    if len(ids) == 0:
        return None
    tx, ty, inv = tx[ids], ty[ids], 1.0 / area[ids]
    x_lo, y_lo = x_lo[ids], y_lo[ids]
    dx0, dy0 = x_lo - tx[:, 0], y_lo - ty[:, 0]
    # l1 (vertex 1's weight) = ((y2 - y0)(x - x0) - (x2 - x0)(y - y0)) / area, l2 likewise
    a1, b1 = (ty[:, 2] - ty[:, 0]) * inv, -(tx[:, 2] - tx[:, 0]) * inv
    a2, b2 = -(ty[:, 1] - ty[:, 0]) * inv, (tx[:, 1] - tx[:, 0]) * inv
    return _Planes(ids, x_lo.astype(np.int64), y_lo.astype(np.int64),
                   (x_hi[ids] - x_lo + 1).astype(np.int64), (y_hi[ids] - y_lo + 1).astype(np.int64),
                   np.stack([a1 * dx0 + b1 * dy0, a1, b1], 1), np.stack([a2 * dx0 + b2 * dy0, a2, b2], 1),
                   1.0 / z[tri[ids]])


_SIDES = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64)  # stencil sides; larger boxes go row by row


def _coverage(pl: _Planes, w: int, izbuf: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Pass 1: every candidate's 1/z into ``izbuf`` (max); returns the candidates (pixel index,
    triangle row in ``pl``, 1/z) of each group for pass 2."""
    side = np.maximum(pl.box_w, pl.box_h)
    cls = np.searchsorted(np.asarray(_SIDES), side)  # the smallest stencil that holds the box
    out = []
    for c in np.unique(cls):
        rows = np.flatnonzero(cls == c)
        if c < len(_SIDES):
            s = _SIDES[c]
            per = max(1, _BATCH_PAIRS // (s * s))
            for i in range(0, len(rows), per):
                out.append(_stencil(pl, rows[i:i + per], np.arange(s), np.arange(s), w, izbuf))
        else:
            for r in rows:  # a big triangle: its box in bands of rows
                xs = np.arange(pl.box_w[r])
                band = max(1, _BATCH_PAIRS // len(xs))
                for y0 in range(0, int(pl.box_h[r]), band):
                    ys = np.arange(y0, min(y0 + band, int(pl.box_h[r])))
                    out.append(_stencil(pl, np.array([r]), xs, ys, w, izbuf))
    return out


def _stencil(pl: _Planes, rows: np.ndarray, xs: np.ndarray, ys: np.ndarray, w: int, izbuf: np.ndarray):
    f32 = np.float32
    ox = xs.astype(f32)[None, None, :]  # offsets from the box corner
    oy = ys.astype(f32)[None, :, None]

    def plane(p: np.ndarray) -> np.ndarray:
        p = p[rows].astype(f32)
        return p[:, 0, None, None] + p[:, 1, None, None] * ox + p[:, 2, None, None] * oy

    l1, l2 = plane(pl.l1), plane(pl.l2)
    eps = f32(-1e-6)
    inside = (l1 >= eps) & (l2 >= eps) & (l1 + l2 <= 1 - eps)
    inside &= (ox < pl.box_w[rows, None, None]) & (oy < pl.box_h[rows, None, None])
    idx = np.flatnonzero(inside)
    l1, l2 = l1.ravel()[idx], l2.ravel()[idx]
    n_i, rem = np.divmod(idx, len(ys) * len(xs))
    r_i, c_i = np.divmod(rem, len(xs))
    t = rows[n_i]
    iz = pl.iz[t].astype(f32)
    inv_z = iz[:, 0] + (iz[:, 1] - iz[:, 0]) * l1 + (iz[:, 2] - iz[:, 0]) * l2
    pix = (pl.y_lo[t] + ys[r_i]) * w + (pl.x_lo[t] + xs[c_i])
    np.maximum.at(izbuf, pix, inv_z)
    return pix, t, inv_z


def _attributes(pl: _Planes, tri: np.ndarray, z: np.ndarray, attrs: np.ndarray, w: int, tbuf: np.ndarray,
                out: np.ndarray) -> None:
    """Pass 2: perspective-correct attributes of each drawn pixel from its winning triangle."""
    pix = np.flatnonzero(tbuf >= 0)
    t = tbuf[pix]
    ox = (pix % w - pl.x_lo[t]).astype(np.float64)
    oy = (pix // w - pl.y_lo[t]).astype(np.float64)
    l1 = pl.l1[t, 0] + pl.l1[t, 1] * ox + pl.l1[t, 2] * oy
    l2 = pl.l2[t, 0] + pl.l2[t, 1] * ox + pl.l2[t, 2] * oy
    iz = pl.iz[t]
    w0, w1, w2 = (1 - l1 - l2) * iz[:, 0], l1 * iz[:, 1], l2 * iz[:, 2]
    norm = 1.0 / (w0 + w1 + w2)
    v = tri[pl.ids[t]]
    for ch in range(attrs.shape[1]):
        a = attrs[:, ch]
        out[pix, ch] = (w0 * a[v[:, 0]] + w1 * a[v[:, 1]] + w2 * a[v[:, 2]]) * norm
