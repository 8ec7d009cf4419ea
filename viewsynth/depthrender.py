"""CPU rendering of a virtual view from the source cameras' depth maps (issue 15, "Rendering").

Each source's depth map becomes a mesh once per shot (``prepare_depth_source``): one vertex per
``step_px`` pixels, two triangles per grid cell, a cell split where the depth jumps (a surface
steeper than ``max_slope`` to the source's ray: an occlusion edge, not a surface). The
silhouette's edge is sharp although the grid is coarse: the mesh reaches ``step_px`` past the
depth map (nearest depth) and the source's own soft mask, sampled at full resolution, is the
alpha.

A frame (``render_depth_view``): the nearest ``n_blend`` sources' meshes are drawn into the
virtual camera with a z-buffer (``viewsynth.raster``), each vertex carrying its source pixel
and an unstructured-lumigraph penalty (the angle at the surface point between the virtual ray
and the source ray, plus a resolution term when the source is farther than the virtual camera).
Per pixel, a source counts where its surface is the front one (z-test against the nearest of
all drawn surfaces: a source whose depth says it sees something else there does not paint the
hidden side), weighted ``conf * max(0, 1 - p / p_k) / (p + eps)`` (Buehler et al. 2001) with
``p_k`` the penalty of the next source not blended (the weight of a source reaches 0 just as it
leaves the blended set: no jump along a path). Colour is the full-resolution photo remapped
through the per-pixel source coordinates. What none of them saw is filled from the next
sources, then from ``background``.

Convention:
    Images RGB uint8 (H, W, 3), undistorted (pinhole: ``dist`` is ignored); depth float32
    (H, W) camera z in world units, 0 = none; masks and confidence float32 0..1 (uint8 masks
    0..255 accepted). Pixel centres at integer coordinates (``cv2.remap``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from viewsynth.camera import CameraModel, vector_angle_deg
from viewsynth.hull import CameraIssue, mask_unit, sample_bilinear
from viewsynth.metrics import subject_parts
from viewsynth.raster import rasterize

ULR_EPS_RAD = np.deg2rad(0.5)  # a source within half a degree of the virtual ray is taken as it is
RESOLUTION_PENALTY = 0.1  # radians of penalty per 100 % of extra distance from the source
VISIBILITY_TOLERANCE = 0.01  # a source's surface within 1 % of the front depth is the front surface
ONE_LAYER_MIN_WEIGHT = 1e-6  # a lone blended source's weight where it is drawn (viewsynth.gldepth's too)
_OFF_IMAGE = -16.0  # a remap coordinate outside every image


@dataclass(frozen=True)
class DepthSource:
    """A source camera's depth mesh, built once per shot.

    Attributes:
        cam: the source camera.
        image: (H, W, 3) uint8 RGB photo.
        alpha: (H, W) float32 0..1 subject mask (1 = subject).
        vertices: (V, 3) world points of the mesh.
        vertex_px: (V, 2) float32 their source pixel (x, y).
        vertex_conf: (V,) float32 confidence 0..1.
        triangles: (T, 3) vertex indices.
        split_triangles: (S, 3) the grid cells dropped at depth jumps (``depth_mesh``): where
            they land in a virtual view and nothing else does is a tear (``close_tears``).
    """

    cam: CameraModel
    image: np.ndarray
    alpha: np.ndarray
    vertices: np.ndarray
    vertex_px: np.ndarray
    vertex_conf: np.ndarray
    triangles: np.ndarray
    split_triangles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))

    @cached_property
    def centroid(self) -> np.ndarray:
        """(3,) mean of the mesh's vertices."""
        return self.vertices.mean(axis=0)

    @cached_property
    def subject_vertices(self) -> np.ndarray:
        """(N, 3) world points of the vertices on the subject (alpha >= 0.5 at their pixel; the
        fill test projects them every frame, so they are picked once)."""
        xi, yi = self.vertex_px[:, 0].astype(int), self.vertex_px[:, 1].astype(int)
        return self.vertices[self.alpha[yi, xi] >= 0.5]

    @cached_property
    def split_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """``split_triangles`` as their own small mesh: (U, 3) world points and (S, 3) indices
        into them (projected every frame by ``close_tears``, so the vertices are picked once)."""
        used, tris = np.unique(self.split_triangles, return_inverse=True)
        return self.vertices[used], tris.reshape(-1, 3)


@dataclass(frozen=True)
class DepthRender:
    """A rendered virtual view.

    Attributes:
        rgb: (H, W, 3) uint8.
        alpha: (H, W) float32 0..1, the subject's coverage (1 - the background's share).
        coverage: (H, W) bool, some source's mesh was drawn at the pixel.
        blended: names of the sources blended; filled: of those that filled holes.
    """

    rgb: np.ndarray
    alpha: np.ndarray
    coverage: np.ndarray
    blended: tuple[str, ...]
    filled: tuple[str, ...]


def fill_nearest(depth: np.ndarray, radius_px: float, where: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float32 depth with the empty pixels within ``radius_px`` of a valid one (and on
    ``where``, (H, W) bool, when given) set to the nearest valid value (0 elsewhere)."""
    valid = depth > 0
    rows, cols = np.nonzero(valid.any(axis=1))[0], np.nonzero(valid.any(axis=0))[0]
    if len(rows) == 0:
        return depth.astype(np.float32)
    # only the box that can be reached: the valid pixels' grown by the radius (and the pixels of
    # ``where``); a chamfer distance's shortest path stays in its ends' box, so it is the same there
    h, w = depth.shape
    grow = int(np.ceil(radius_px)) + 1 if np.isfinite(radius_px) else max(h, w)
    y0, y1, x0, x1 = rows[0] - grow, rows[-1] + 1 + grow, cols[0] - grow, cols[-1] + 1 + grow
    if where is not None and not np.isfinite(radius_px):
        wr, wc = np.nonzero(where.any(axis=1))[0], np.nonzero(where.any(axis=0))[0]
        y0, y1, x0, x1 = (rows[0], rows[-1] + 1, cols[0], cols[-1] + 1) if len(wr) == 0 else (
            min(rows[0], wr[0]), max(rows[-1], wr[-1]) + 1, min(cols[0], wc[0]), max(cols[-1], wc[-1]) + 1)
    y0, y1, x0, x1 = max(y0, 0), min(y1, h), max(x0, 0), min(x1, w)
    box_valid, box_depth = valid[y0:y1, x0:x1], depth[y0:y1, x0:x1]
    dist, labels = cv2.distanceTransformWithLabels((~box_valid).astype(np.uint8), cv2.DIST_L2, 5,
                                                   labelType=cv2.DIST_LABEL_PIXEL)
    ys, xs = np.nonzero(box_valid)
    lut = np.zeros(labels.max() + 1, np.float32)
    lut[labels[ys, xs]] = box_depth[ys, xs]
    take = dist <= radius_px if where is None else (dist <= radius_px) & where[y0:y1, x0:x1]
    out = np.zeros((h, w), np.float32)
    out[y0:y1, x0:x1] = np.where(take, lut[labels], 0)
    out[valid] = depth[valid]
    return out


PAST_MAX_HALF_WIDTH = 0.04  # of the subject's height: a part of the mask past the hull this thick is not a limb
PAST_MIN_DEG = 40.0  # only cameras this far round judge a pixel past the hull (see _past_in_silhouettes)
PAST_MAX_MISSES = 1  # other cameras whose masks may lack a pixel past the hull (the one that carved it out)


def mask_past_depth(depth: np.ndarray, alpha: np.ndarray, max_half_width: float = PAST_MAX_HALF_WIDTH) -> np.ndarray:
    """(H, W) bool: the source's own subject pixels (``alpha`` >= 0.5) without depth, in the
    mask's 8-connected parts that hold some depth, and in pieces (8-connected) no thicker than
    ``max_half_width`` of the depth's height (the largest distance to the piece's edge).

    A hull carved with k = 0 keeps only what every camera's mask agrees on, so one camera's
    segmentation missing a forearm carves it out of every depth map, though this source's mask
    has it (the sim person: 43 % of the subject's squared error was such pixels drawn as
    background). A part of the mask with no depth at all (a stray blob) stays out, and so does a
    thick piece: a limb's half-width is at most ~4 % of a person's height (a thigh), a thicker
    piece past the hull is a segmentation's spill onto the background (Pose2Sim cam01's selfie
    mask: pieces 4.2 and 7.0 % thick; the sim person's limbs 1-3.4 %)."""
    on = alpha >= 0.5
    has = depth > 0
    n, parts = cv2.connectedComponents((on | has).view(np.uint8), connectivity=8)
    held = np.zeros(n, bool)
    held[np.unique(parts[has])] = True
    held[0] = False
    past = held[parts] & on & ~has
    if not past.any():
        return past
    rows = np.nonzero(has.any(axis=1))[0]
    n, pieces = cv2.connectedComponents(past.view(np.uint8), connectivity=8)
    half = cv2.distanceTransform(past.view(np.uint8), cv2.DIST_L2, 5)
    thickest = np.zeros(n, np.float32)
    np.maximum.at(thickest, pieces[past], half[past])
    thin = thickest <= max_half_width * (rows[-1] - rows[0] + 1)
    thin[0] = False
    return thin[pieces]


def mask_misses(points: np.ndarray, views: list[tuple[CameraModel, np.ndarray]],
                max_misses: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """How many of the ``views`` (pinhole camera, (H, W) subject mask) see each world point (N, 3)
    off their subject, and how many see it at all (in front, inside the frame).

    Args:
        max_misses: a point with more misses than this is not looked at by the views after
            (its counts stop there): for a caller that only asks whether misses <= max_misses.

    Returns:
        ((N,) int32 misses, (N,) int32 views that see the point): the point is inside the visual
        hull of those masks carved with k = misses (``viewsynth.hull.carve``'s k).
    """
    misses = np.zeros(len(points), np.int32)
    seen = np.zeros(len(points), np.int32)
    live = np.arange(len(points))  # the points still looked at
    for cam, mask in views:
        if max_misses is not None:
            live = live[misses[live] <= max_misses]
            if not len(live):
                break
        uv, z = cam.project(points[live], distort=False)
        unit = mask if mask.dtype == np.float32 and mask.ndim == 2 else mask_unit(mask)  # no copy a frame
        a = sample_bilinear(unit, uv, border=-1.0)
        look = (z > 0) & (a >= 0)
        seen[live] += look
        misses[live] += look & (a < 0.5)
    return misses, seen


def _past_in_silhouettes(near: np.ndarray, past: np.ndarray, cam: CameraModel,
                         others: dict[str, tuple[CameraModel, np.ndarray]], max_misses: int) -> np.ndarray:
    """``near`` (H, W) with the ``past`` pixels whose point (at their nearest hull depth) more
    than ``max_misses`` of the ``others`` (camera, (H, W) mask) see off their subject set to 0.

    Only cameras ``PAST_MIN_DEG`` or more round the piece from the source judge: the depth given
    to the piece is a guess (the hull's nearest), which a camera beside the source cannot refute
    (its sample moves little), while its own segmentation misses what this one's does (the sim
    person's arc, 7 degrees apart: 2-4 of the 6 other GrabCut masks lack its real forearms). On a
    wide rig (Pose2Sim, 90 degrees) a piece that two cameras round see as background is a guess
    gone wrong: it floated beside the person (a piece of a hand 67 px away)."""
    ys, xs = np.nonzero(past)
    rays = np.stack([xs, ys, np.ones(len(xs))], axis=1) @ np.linalg.inv(cam.K).T
    pts = (rays * near[ys, xs, None].astype(np.float64) - cam.t) @ cam.R
    at = pts.mean(axis=0)
    misses, _ = mask_misses(pts, [(c, m) for c, m in others.values()
                                  if vector_angle_deg(cam.center - at, c.center - at) >= PAST_MIN_DEG],
                            max_misses=max_misses)
    out = near.copy()
    drop = misses > max_misses
    out[ys[drop], xs[drop]] = 0
    return out


def depth_mesh(depth: np.ndarray, cam: CameraModel, step_px: int = 4, max_slope: float = 6.0,
               with_split: bool = False) -> tuple[np.ndarray, ...]:
    """A depth map as a grid mesh, split where the depth jumps.

    Args:
        depth: (H, W) camera z (world units), 0 = none.
        cam: the camera (pinhole).
        step_px: grid spacing in pixels (the last row and column are included).
        max_slope: a triangle is dropped when its depth span exceeds ``max_slope`` times its
            pixel span at that depth (``step_px * z / f``): steeper than ~80 degrees to the ray.

    Returns:
        ((V, 3) world vertices, (V, 2) float32 pixel (x, y) of each, (T, 3) triangles), and
        with ``with_split`` the (S, 3) triangles dropped at depth jumps.
    """
    h, w = depth.shape
    if (w, h) != tuple(cam.image_size_wh):
        raise ValueError(f"depth is {(w, h)} (w, h) but camera {cam.name} is {cam.image_size_wh}")
    xs = np.unique(np.r_[np.arange(0, w, step_px), w - 1])
    ys = np.unique(np.r_[np.arange(0, h, step_px), h - 1])
    z = depth[np.ix_(ys, xs)].astype(np.float64)
    node = np.full(z.shape, -1, np.int64)
    valid = z > 0
    node[valid] = np.arange(int(valid.sum()))
    gx, gy = np.meshgrid(xs, ys)
    px = np.stack([gx[valid], gy[valid]], axis=1).astype(np.float64)
    zv = z[valid]
    rays = np.c_[px, np.ones(len(px))] @ np.linalg.inv(cam.K).T
    verts = (rays * zv[:, None] - cam.t) @ cam.R
    a, b, c, d = node[:-1, :-1], node[:-1, 1:], node[1:, :-1], node[1:, 1:]
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)])
    tris = tris[np.all(tris >= 0, axis=1)]
    split = tris[:0]
    if len(tris):
        tz = zv[tris]
        f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
        smooth = (tz.max(axis=1) - tz.min(axis=1)) <= max_slope * step_px * tz.min(axis=1) / f
        tris, split = tris[smooth], tris[~smooth]
    if with_split:
        return verts, px.astype(np.float32), tris, split
    return verts, px.astype(np.float32), tris


def prepare_depth_source(cam: CameraModel, image: np.ndarray, depth: np.ndarray, alpha: np.ndarray | None = None,
                         conf: np.ndarray | None = None, step_px: int = 4, max_slope: float = 6.0,
                         edge_px: float | None = None,
                         others: dict[str, tuple[CameraModel, np.ndarray]] | None = None,
                         past_misses: int = PAST_MAX_MISSES) -> DepthSource | CameraIssue:
    """A source's depth mesh (once per shot).

    Args:
        cam: the source camera.
        image: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 camera z, 0 = none.
        alpha: (H, W) subject mask; default the depth map's support. Its subject past the
            depth (``mask_past_depth``: a limb another camera's mask missed) gets the nearest
            depth and the floor confidence.
        conf: (H, W) float32 0..1 confidence; default 1.
        step_px, max_slope: see ``depth_mesh``.
        edge_px: the confidence ramps from 0 at the depth map's edge to 1 this far inside
            (default ``2 * step_px``): at its silhouette a source sees the surface at grazing
            angles through the coarsest part of its mesh, and another source sees it better.
        others: the other cameras, id -> (pinhole camera, (H, W) subject mask at its size): a
            pixel past the depth whose point (at that nearest depth) more than ``past_misses``
            of those ``PAST_MIN_DEG`` or more round see off their subject is left out
            (``_past_in_silhouettes``). None: no such test.
        past_misses: see ``others``.

    Returns:
        ``DepthSource``, or a ``CameraIssue`` ``"no_depth"`` when the depth has no valid pixel.
    """
    w, h = cam.image_size_wh
    if image.shape != (h, w, 3) or depth.shape != (h, w):
        raise ValueError(f"camera {cam.name}: image {image.shape} and depth {depth.shape} must be ({h}, {w}[, 3])")
    if not (depth > 0).any():
        return CameraIssue(cam.name, "no_depth", f"camera {cam.name}: the depth map has no valid pixel")
    a = (depth > 0).astype(np.float32) if alpha is None else mask_unit(alpha)
    # the mask's subject past the hull gets the hull's nearest depth (its confidence is the
    # hull's there, 0, so a source whose hull reaches the pixel outweighs it: it paints only what
    # no other source's hull covers), then the mesh reaches 1.5 steps past that; alpha cuts it
    past = mask_past_depth(depth, a) if alpha is not None else np.zeros(depth.shape, bool)
    near = fill_nearest(depth, np.inf, where=past) if past.any() else depth
    if others and past.any():
        near = _past_in_silhouettes(near, past, cam, others, past_misses)
        past &= near > 0
    grown = fill_nearest(near, 1.5 * step_px)
    verts, px, tris, split = depth_mesh(grown, cam, step_px, max_slope, with_split=True)
    if len(tris) == 0:
        return CameraIssue(cam.name, "no_depth", f"camera {cam.name}: the depth map gives no triangle")
    cf = np.ones(depth.shape, np.float32) if conf is None else np.asarray(conf, np.float32)
    cf = np.where(past, np.float32(0), cf)  # no hull there: the floor, whatever the caller's default
    cf = cv2.dilate(cf, np.ones((3, 3), np.uint8))  # the grown rim keeps its neighbours'
    edge = cv2.distanceTransform((depth > 0).astype(np.uint8), cv2.DIST_L2, 3)
    ramp = np.clip((edge + 1.0) / (2.0 * step_px if edge_px is None else edge_px), 0, 1)
    xi, yi = px[:, 0].astype(int), px[:, 1].astype(int)
    c = np.maximum(cf[yi, xi] * ramp[yi, xi], 1e-3)
    return DepthSource(cam, np.ascontiguousarray(image), a, verts, px, c, tris, split)


TEAR_MAX_SHARE = 0.03  # a tear is at most this share of the subject's height across (wider: a real gap)
SPECK_SHARE = 0.01  # a part under this share of the subject's area is a speck (viewsynth.metrics.subject_parts)
SHEET_REACH = 0.1  # of the subject's box height: how far from a detached part a joining sheet is looked for
TEAR_HULL_MISSES = 1  # a tear's sheet may leave this many sources' masks (one segmentation missing a limb)


def _drawn_split_meshes(virtual: CameraModel, render: DepthRender, sources: dict[str, DepthSource]):
    """For each source the frame drew (blended, then filling) that has split triangles: their
    vertices projected into ``virtual`` ((U, 2) pixels, (U,) depths) and the (S, 3) triangles."""
    for name in (*render.blended, *render.filled):
        src = sources.get(name)
        if src is None or len(src.split_triangles) == 0:
            continue
        verts, tris = src.split_mesh
        uv, z = virtual.project(verts, distort=False)
        yield uv, z, tris


def _drawn_back_faces(virtual: CameraModel, render: DepthRender, sources: dict[str, DepthSource]):
    """For each source the frame drew without its back faces (``far_sources``): those triangles
    (seen from behind), as ``_drawn_split_meshes`` gives the split ones: (V, 2) pixels, (V,)
    depths and (B, 3) triangles."""
    drawn = [c for c in (*render.blended, *render.filled) if c in sources]
    for name in far_sources(virtual, sources, drawn):
        src = sources[name]
        uv, z = virtual.project(src.vertices, distort=False)
        front = facing_mask(uv, z, src.triangles)
        if not front.all():
            yield uv, z, src.triangles[~front]


def _sheet_in_hull(virtual: CameraModel, render: DepthRender, sources: dict[str, DepthSource],
                   origin_xy: tuple[int, int], scale: float, small: np.ndarray, half: np.ndarray,
                   max_misses: int) -> np.ndarray:
    """(sh, sw) uint8: the low-res pixels of ``close_tears``' box where the drawn sources' split
    triangles, stretched across their depth jump (a rubber sheet), lie inside the sources'
    silhouettes but ``max_misses`` (``mask_misses``; at least two see them), the subject is not
    drawn whole there (``small`` 0: the box at the low scale, whole pixels on; ``half``: half
    on) and the sheet's 8-connected part touches two parts of the subject (not specks).

    A jump inside one body (a forearm before the torso, the head above the shoulders) leaves a
    gap in a view beside the source that the closing of ``close_tears`` does not bridge where it
    opens onto the silhouette's edge: a limb then floats beside the body. The sheet spans it;
    whether the gap is the subject is what the other cameras' masks say: the space between two
    legs or an arm and the torso is background in the masks that look through it."""
    x0, y0 = origin_xy
    sh, sw = small.shape
    out = np.zeros((sh, sw), np.uint8)
    # only a sheet that joins two parts of the subject: where the subject is one piece already,
    # the hull beside it is a fatter figure (a view between two cameras sees the hull's corners)
    n, parts, stats, _ = cv2.connectedComponentsWithStats(half.view(np.uint8), connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= SPECK_SHARE * stats[1:, cv2.CC_STAT_AREA].sum()
    big[0] = False
    if big.sum() < 2:
        return out
    # a joining sheet touches a part other than the largest: only the split triangles near those
    # are drawn (the raster's cost is per triangle and pixel)
    detached = big.copy()
    detached[np.argmax(np.where(big, stats[:, cv2.CC_STAT_AREA], 0))] = False
    bx, by, bw, bh = cv2.boundingRect(detached[parts].view(np.uint8))
    pad = int(np.ceil(SHEET_REACH * sh))
    lo, hi = np.array([bx - pad, by - pad]), np.array([bx + bw + pad, by + bh + pad])
    depth = np.full((sh, sw), np.inf, np.float32)
    # the split triangles and the culled back faces: both the sources' surfaces, not drawn
    for uv, z, tris in (*_drawn_split_meshes(virtual, render, sources), *_drawn_back_faces(virtual, render, sources)):
        # pixel centres at integers at both scales: x_low = (x + 0.5) s - 0.5
        uvs = (uv - np.array([x0, y0]) + 0.5) * scale - 0.5
        near = np.all((uvs[tris].max(axis=1) >= lo) & (uvs[tris].min(axis=1) <= hi), axis=1)
        if near.any():
            depth = np.minimum(depth, rasterize(uvs, z, tris[near], (sw, sh)).depth)
    cand = np.isfinite(depth) & (small == 0)
    if not cand.any():
        return out
    ys, xs = np.nonzero(cand)
    px = np.stack([x0 + (xs + 0.5) / scale - 0.5, y0 + (ys + 0.5) / scale - 0.5, np.ones(len(xs))], axis=1)
    pts = (px @ np.linalg.inv(virtual.K).T * depth[ys, xs, None].astype(np.float64) - virtual.t) @ virtual.R
    misses, seen = mask_misses(pts, [(src.cam, src.alpha) for src in sources.values()], max_misses=max_misses)
    inside = (seen >= 2) & (misses <= max_misses)
    out[ys[inside], xs[inside]] = 1
    if not out.any():
        return out
    m, sheets = cv2.connectedComponents(out, connectivity=8)
    touch = cv2.dilate(sheets.astype(np.float32), np.ones((3, 3), np.uint8)).astype(np.int32)
    # which parts each sheet touches: pairs (sheet, part) along the sheet's dilated rim
    ring = (touch > 0) & big[parts]
    pairs = np.unique(np.stack([touch[ring], parts[ring]], axis=1), axis=0)
    joins = np.bincount(pairs[:, 0], minlength=m) >= 2
    joins[0] = False
    return joins[sheets].view(np.uint8)


HOLE_STEP_SHARE = 0.01  # the rays through a hole are sampled every 1 % of the subject's nearest depth
HOLE_MAX_SAMPLES = 64
RAYS_AT_ONCE = 20000  # ray samples looked at in one pass (more: coarse to fine)


def _holes_in_hull(virtual: CameraModel, render: DepthRender, sources: dict[str, DepthSource],
                   origin_xy: tuple[int, int], scale: float, half: np.ndarray, max_misses: int) -> np.ndarray:
    """(sh, sw) uint8: the low-res pixels of ``close_tears``' box in the subject's holes (the
    background's 4-connected parts, ``half`` 0, that do not reach the box's edge) whose ray
    passes inside the sources' silhouettes but ``max_misses`` (``mask_misses``; at least two
    see the point) somewhere within the drawn meshes' depth range.

    A view far from every source (Pose2Sim's held-out cam02, 46 degrees from the nearest) looks
    through the blended mesh where its source saw the surface at a grazing angle or not at all:
    holes inside the figure (round ones 30-40 px across in the shorts), wider than the tears'
    closing, with no split triangle under most of them. The hull the masks carve is solid
    there; a hole the cameras see background through (an arm on the hip) is not in it."""
    x0, y0 = origin_xy
    sh, sw = half.shape
    out = np.zeros((sh, sw), np.uint8)
    n, parts = cv2.connectedComponents((1 - half).view(np.uint8), connectivity=4)
    enclosed = np.ones(n, bool)
    enclosed[np.unique(np.r_[parts[0], parts[-1], parts[:, 0], parts[:, -1]])] = False
    enclosed[0] = False  # the label of half's pixels
    if not enclosed.any():
        return out
    ys, xs = np.nonzero(enclosed[parts])
    px = np.stack([x0 + (xs + 0.5) / scale - 0.5, y0 + (ys + 0.5) / scale - 0.5], axis=1)
    out[ys, xs] = _rays_in_hull(virtual, render, sources, px, max_misses)
    return out


def _rays_in_hull(virtual: CameraModel, render: DepthRender, sources: dict[str, DepthSource],
                  px: np.ndarray, max_misses: int) -> np.ndarray:
    """(N,) bool: whether the ray of each virtual pixel (N, 2) passes inside the sources'
    silhouettes but ``max_misses`` (``mask_misses``; at least two see the point), sampled every
    ``HOLE_STEP_SHARE`` of the depth over the depth range of the drawn meshes' vertices that
    land on the pixels' box (every 4th vertex: a range, not a surface)."""
    inside = np.zeros(len(px), bool)
    lo, hi = px.min(axis=0), px.max(axis=0)
    zs = []
    for name in (*render.blended, *render.filled):  # the depths the drawn meshes have over the holes
        src = sources.get(name)
        if src is None:
            continue
        uv, z = virtual.project(src.vertices[::4], distort=False)
        zs.append(z[(z > 0) & np.all((uv >= lo - 1) & (uv <= hi + 1), axis=1)])
    zs = np.concatenate(zs) if zs else np.zeros(0)
    if not len(zs):
        return inside
    z0, z1 = float(zs.min()), float(zs.max())
    depths = np.linspace(z0, z1, int(np.clip(np.ceil((z1 - z0) / (HOLE_STEP_SHARE * z0)) + 1, 2, HOLE_MAX_SAMPLES)))
    rays = np.c_[px, np.ones(len(px))] @ np.linalg.inv(virtual.K).T
    views = [(src.cam, src.alpha) for src in sources.values()]
    # coarse to fine (every 4th depth, then those between): a ray found inside is not sampled
    # again; few samples at once (a frame's holes are often a few pixels: the views' calls cost more)
    passes = [(0, 1)] if len(px) * len(depths) <= RAYS_AT_ONCE else [(0, 4), (2, 4), (1, 4), (3, 4)]
    for first, step in passes:
        todo, d = np.nonzero(~inside)[0], depths[first::step]
        if not len(todo) or not len(d):
            continue
        pts = ((rays[todo, None, :] * d[None, :, None]).reshape(-1, 3) - virtual.t) @ virtual.R
        misses, seen = mask_misses(pts, views, max_misses=max_misses)
        inside[todo] = ((seen >= 2) & (misses <= max_misses)).reshape(len(todo), len(d)).any(axis=1)
    return inside


def close_tears(virtual: CameraModel, render: DepthRender, sources: dict[str, DepthSource],
                scale: float = 0.5, max_share: float = TEAR_MAX_SHARE,
                max_misses: int | None = TEAR_HULL_MISSES) -> DepthRender:
    """Fill the tears of a rendered subject: where a drawn source's mesh was split at a depth
    jump (an arm before the body) and the virtual view looks into the gap the source never saw.

    The blended and filling sources' ``split_triangles`` are drawn into the virtual camera (at
    ``scale`` of its resolution, coverage only). A tear is where they land, the subject's alpha
    is under 0.5, and the subject closes over the pixel (a morphological closing of the
    subject's silhouette with a disc ``max_share`` of the subject's height across, at ``scale``):
    a narrow gap inside the subject, not the space beside it. There the colour is the subject's
    around it, averaged by a normalised Gaussian (its alpha-weighted blur over the blur of its
    alpha, sigma a quarter of the widest tear), and the alpha is set to 1. Then, with
    ``max_misses``: the subject's holes (background enclosed by it) whose rays pass inside the
    sources' silhouettes but ``max_misses`` (``_holes_in_hull``) are filled the same way (sigma
    half their reach); and where the subject is still more than one part (``viewsynth.metrics.
    subject_parts``, the frame's own check), the split triangles stretched across their jump (a
    rubber sheet) are drawn with their depth, and a sheet that joins two parts and lies inside the
    sources' silhouettes but ``max_misses`` (``_sheet_in_hull``) is filled the same way (sigma
    half its reach). A frame without tears or holes is returned as it is.

    Args:
        virtual: the virtual camera of ``render`` (pinhole).
        render: ``render_depth_view``'s (or the GL engine's) result: colour over black. Its
            arrays are filled in place (each frame's render is its own).
        sources: camera id -> ``DepthSource`` (those named in ``render.blended``/``filled`` are used).
        scale: the raster scale of the split triangles and of the closing.
        max_share: the widest tear, as a share of the subject's height in the frame.
        max_misses: the sources' masks a joining sheet or a filled hole may leave
            (``TEAR_HULL_MISSES``: one segmentation missing a limb); None: neither.

    Returns:
        the ``DepthRender`` with the tears filled (``coverage`` includes them).
    """
    w, h = virtual.image_size_wh
    on = render.alpha >= 0.5
    bx, by, bw, bh = cv2.boundingRect(on.view(np.uint8))
    if bw == 0 or bh == 0:
        return render
    width = max(3, int(round(max_share * bh)) | 1)
    y0, y1, x0, x1 = max(0, by - width), min(h, by + bh + width), max(0, bx - width), min(w, bx + bw + width)
    on_roi = on[y0:y1, x0:x1]
    s = float(min(max(scale, 0.05), 1.0))
    sw, sh = max(1, round((x1 - x0) * s)), max(1, round((y1 - y0) * s))
    on_u8 = on_roi.view(np.uint8) * np.uint8(255)
    # a low-res pixel is on only where all of it is: a narrow gap must not vanish at this scale
    small = ((cv2.resize(on_u8, (sw, sh), interpolation=cv2.INTER_AREA) if s < 1 else on_u8) >= 250).view(np.uint8)
    sw_disc = (int(np.ceil(width * s)) + 2) | 1  # + a pixel each side lost to the strict threshold
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (sw_disc, sw_disc))
    between = cv2.morphologyEx(small, cv2.MORPH_CLOSE, disc) & (1 - small)
    box = (x0, y0, x1, y1)
    # the colour's normalised Gaussian: sigma a quarter of the widest tear reaches about half of it
    # from each side
    sigma = max(1.0, width * s / 4.0)
    if between.any():
        cov = np.zeros((sh, sw), np.uint8)
        for uv, z, tris in _drawn_split_meshes(virtual, render, sources):
            tris = tris[np.all(z[tris] > 0, axis=1)]  # in front of the camera (no clipping)
            if len(tris):  # coverage only: every triangle filled at 1/16 px (cv2's fixed point)
                pts = np.round((uv[tris] - np.array([x0, y0])) * (16 * s)).astype(np.int32)
                cv2.fillPoly(cov, list(pts), 1, lineType=cv2.LINE_8, shift=4)
        _fill_low(render, between & cv2.dilate(cov, np.ones((3, 3), np.uint8)), box, sigma)
    if max_misses is None:
        return render
    on_u8 = (render.alpha[y0:y1, x0:x1] >= 0.5).view(np.uint8) * np.uint8(255)
    on_small = cv2.resize(on_u8, (sw, sh), interpolation=cv2.INTER_AREA) if s < 1 else on_u8
    half, small = (on_small >= 128).view(np.uint8), (on_small >= 250).view(np.uint8)
    holes = _holes_in_hull(virtual, render, sources, (x0, y0), s, half, max_misses)
    if holes.any():  # the colour reaches a hole's middle: sigma half its widest distance to the subject
        reach = float(cv2.distanceTransform(1 - half, cv2.DIST_L2, 3)[holes > 0].max())
        # a pixel more, as the sheets below: the hole's rim is partly on
        holes = cv2.dilate(holes, np.ones((3, 3), np.uint8)) & (1 - small)
        _fill_low(render, holes, box, max(sigma, reach / 2.0))
        # a hole is inside one part (its rim is 8-connected): the parts are as they were
        half, small = half | holes, small | holes
    if subject_parts(render.alpha[y0:y1, x0:x1], min_share=SPECK_SHARE)["parts"] < 2:
        return render  # one region (the frame's own check, at full resolution): no sheet is needed
    # what still stands apart after the closing: the sheets across the jumps that join it
    sheets = _sheet_in_hull(virtual, render, sources, (x0, y0), s, small, half, max_misses)
    # a pixel more, where the subject's edge is partly on: the sheet meets it at full resolution
    sheets = cv2.dilate(sheets, np.ones((3, 3), np.uint8)) & (1 - small)
    if sheets.any():  # the colour reaches the sheet's far middle: sigma half its distance to the subject
        reach = float(cv2.distanceTransform(1 - half, cv2.DIST_L2, 3)[sheets > 0].max())
        _fill_low(render, sheets, box, max(sigma, reach / 2.0))
    return render


def _fill_low(render: DepthRender, gap_small: np.ndarray, box: tuple[int, int, int, int], sigma: float) -> None:
    """Fill ``render`` in place where ``gap_small`` (the box's (sh, sw) uint8 at the low scale) is
    set and the subject is not drawn: the colour of the subject around, by a normalised Gaussian of
    ``sigma`` low-res pixels (its alpha-weighted blur over the blur of its alpha), alpha 1."""
    if not gap_small.any():
        return
    x0, y0, x1, y1 = box
    sh, sw = gap_small.shape
    m = int(np.ceil(3 * sigma))
    gx, gy, gw, gh = cv2.boundingRect(gap_small)
    lx0, ly0, lx1, ly1 = max(0, gx - m), max(0, gy - m), min(sw, gx + gw + m), min(sh, gy + gh + m)
    fx = (x1 - x0) / sw  # full-resolution pixels per low-res pixel
    fy = (y1 - y0) / sh
    X0, Y0 = x0 + int(lx0 * fx), y0 + int(ly0 * fy)
    X1, Y1 = min(x1, x0 + int(np.ceil(lx1 * fx))), min(y1, y0 + int(np.ceil(ly1 * fy)))
    lw, lh = lx1 - lx0, ly1 - ly0
    keep = (1 - gap_small[ly0:ly1, lx0:lx1]).astype(np.float32)
    a_low = cv2.resize(render.alpha[Y0:Y1, X0:X1], (lw, lh), interpolation=cv2.INTER_AREA) * keep
    c_low = cv2.resize(render.rgb[Y0:Y1, X0:X1].astype(np.float32), (lw, lh), interpolation=cv2.INTER_AREA) * keep[..., None]
    wsum = cv2.GaussianBlur(a_low, (0, 0), sigma)
    colour = cv2.GaussianBlur(c_low, (0, 0), sigma) / np.maximum(wsum, 1e-6)[..., None]  # colour is premultiplied
    # the tears at full resolution: the low-res ones, where the subject is not drawn, and with
    # some subject around them
    low = gap_small[ly0:ly1, lx0:lx1].view(bool) & (wsum > 1e-3)
    g = cv2.resize(low.view(np.uint8), (X1 - X0, Y1 - Y0), interpolation=cv2.INTER_NEAREST).view(bool)
    g &= render.alpha[Y0:Y1, X0:X1] < 0.5
    if not g.any():
        return
    ys, xs = np.nonzero(g)
    ly = np.minimum(((ys + (Y0 - y0) + 0.5) / fy).astype(int) - ly0, lh - 1)
    lx = np.minimum(((xs + (X0 - x0) + 0.5) / fx).astype(int) - lx0, lw - 1)
    rgb = render.rgb[Y0:Y1, X0:X1]
    fill = colour[ly, lx] + (0.0 if np.issubdtype(rgb.dtype, np.floating) else 0.5)
    rgb[ys, xs] = np.clip(fill, 0, 255).astype(rgb.dtype)
    render.alpha[Y0:Y1, X0:X1][ys, xs] = 1.0
    render.coverage[Y0:Y1, X0:X1][ys, xs] = True


def view_angles_rad(virtual: CameraModel, sources: dict[str, DepthSource], at: np.ndarray) -> dict[str, float]:
    """Angle at the point ``at`` (3,) between the virtual camera's ray and each source's ray."""
    v = virtual.center - at
    return {name: float(np.radians(vector_angle_deg(v, s.cam.center - at))) for name, s in sources.items()}


def _view_centre(sources: dict[str, DepthSource], at: np.ndarray | None) -> np.ndarray:
    """(3,) where the sources' angles to a view are measured: ``at``, default their meshes' centroid."""
    return np.mean([s.centroid for s in sources.values()], axis=0) if at is None else np.asarray(at, float)


CULL_BEYOND_DEG = 90.0  # a source farther round the subject from the view sees its far side: back faces culled


def far_sources(virtual: CameraModel, sources: dict[str, DepthSource], names, at: np.ndarray | None = None) -> set[str]:
    """Of ``names``, the sources more than ``CULL_BEYOND_DEG`` round from the virtual view (the
    angle at ``at``, default the sources' mesh centroid, as ``rank_sources``): their meshes are
    drawn without the triangles seen from behind (``facing_triangles``), by either engine.

    Such a source sees mostly the subject's far side (of a sphere's hemisphere it saw, the view
    shares less than half): its back faces are that far side, and drawn they paint it through the
    nearer surface's holes (Pose2Sim's held-out cam02, 114 degrees from its fill source cam03:
    77 % of that mesh). Nearer than 90 degrees the back faces are the mesh's folds along its
    grazing silhouette, which hold the figure together (culled at every angle, a foot came off
    in a frame of the Pose2Sim video between two cameras, its fill 80 degrees away)."""
    angles = view_angles_rad(virtual, {n: sources[n] for n in names}, _view_centre(sources, at))
    return {n for n, a in angles.items() if a > np.deg2rad(CULL_BEYOND_DEG)}


def rank_sources(virtual: CameraModel, sources: dict[str, DepthSource], n_blend: int = 2, n_fill: int = 2,
                 at: np.ndarray | None = None) -> tuple[list[str], list[str], float]:
    """Which sources a frame blends and which fill (every engine's one choice).

    Args:
        virtual: the virtual camera.
        sources: camera id -> ``DepthSource``.
        n_blend, n_fill, at: see ``render_depth_view``.

    Returns:
        (the ``n_blend`` nearest by angle at ``at``, the next ``n_fill``, the ULR threshold
        ``p_k`` in radians).
    """
    angles = view_angles_rad(virtual, sources, _view_centre(sources, at))
    ranked = sorted(sources, key=angles.get)
    blend, fill = ranked[:n_blend], ranked[n_blend:n_blend + n_fill]
    # The ULR threshold: the next source's angle, so a source's weight reaches 0 as it leaves the set.
    p_k = angles[ranked[n_blend]] if len(ranked) > n_blend else max(angles[blend[-1]] * 1.5, np.deg2rad(5.0))
    return blend, fill, float(max(p_k, np.deg2rad(1.0)))


@dataclass(frozen=True)
class _Layer:
    depth: np.ndarray  # (h, w) float32, inf = none
    colour: np.ndarray  # (h, w, 3) float32
    alpha: np.ndarray  # (h, w) float32
    penalty: np.ndarray  # (h, w) float32 radians
    conf: np.ndarray  # (h, w) float32


def facing_triangles(uv: np.ndarray, z: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """The rows of a depth mesh's ``triangles`` (T, 3) that face a virtual view, given the
    vertices projected into it ((V, 2) pixels, (V,) depths): a grid mesh's triangles all wind
    the same way in their source's image (``depth_mesh``: positive area, y down), so one whose
    projection winds the other way is seen from behind. A triangle with a vertex behind the
    camera is kept (the rasteriser clips it).

    Which sources are drawn so: ``far_sources``."""
    return triangles[facing_mask(uv, z, triangles)]


def facing_mask(uv: np.ndarray, z: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T,) bool: which of ``triangles`` ``facing_triangles`` keeps."""
    p0, p1, p2 = uv[triangles[:, 0]], uv[triangles[:, 1]], uv[triangles[:, 2]]
    area = (p1[:, 0] - p0[:, 0]) * (p2[:, 1] - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (p2[:, 0] - p0[:, 0])
    return (area > 0) | np.any(z[triangles] <= 0, axis=1)


def _draw_source(virtual: CameraModel, src: DepthSource, roi: tuple[int, int, int, int],
                 raster_scale: float, cull: bool = False) -> _Layer:
    """One source's mesh drawn into the virtual camera's pixel box ``roi`` (x0, y0, x1, y1).

    The mesh is rasterised at ``raster_scale`` of the virtual resolution and its per-pixel
    attributes (source pixel, depth, penalty, confidence) brought back to full resolution by
    normalised bilinear interpolation (over drawn pixels only); the photo and its mask are then
    sampled at full resolution, so the silhouette stays sharp."""
    x0, y0, x1, y1 = roi
    uv, z = virtual.project(src.vertices, distort=False)
    tris = facing_triangles(uv, z, src.triangles) if cull else src.triangles
    uv = uv - np.array([x0, y0])
    to_v = virtual.center - src.vertices
    to_s = src.cam.center - src.vertices
    d_v = np.linalg.norm(to_v, axis=1)
    d_s = np.linalg.norm(to_s, axis=1)
    angle = np.arccos(np.clip(np.einsum("ij,ij->i", to_v, to_s) / (d_v * d_s), -1.0, 1.0))
    penalty = angle + RESOLUTION_PENALTY * np.maximum(d_s / d_v - 1.0, 0.0)
    attrs = np.c_[src.vertex_px, penalty, src.vertex_conf]
    w, h = x1 - x0, y1 - y0
    if raster_scale >= 1.0:
        r = rasterize(uv, z, tris, (w, h), attrs)
        hit, depth, a = r.hit, r.depth, r.attrs
    else:
        # pixel centres at integers at both scales: x_low = (x + 0.5) s - 0.5 (cv2.resize's own)
        ws, hs = max(1, round(w * raster_scale)), max(1, round(h * raster_scale))
        sx, sy = ws / w, hs / h
        uvs = np.c_[(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5]
        r = rasterize(uvs, z, tris, (ws, hs), attrs)
        hit_low = r.hit.astype(np.float32)
        stack = np.dstack([r.attrs, np.where(r.hit, r.depth, 0)]) * hit_low[:, :, None]
        num = cv2.resize(stack, (w, h), interpolation=cv2.INTER_LINEAR)
        den = cv2.resize(hit_low, (w, h), interpolation=cv2.INTER_LINEAR)
        hit = den >= 0.5
        num = num / np.maximum(den, 1e-6)[:, :, None]
        a = num[:, :, :4]
        depth = np.where(hit, num[:, :, 4], np.inf).astype(np.float32)
    mx = np.where(hit, a[:, :, 0], _OFF_IMAGE).astype(np.float32)
    my = np.where(hit, a[:, :, 1], _OFF_IMAGE).astype(np.float32)
    colour = cv2.remap(src.image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT).astype(np.float32)
    alpha = cv2.remap(src.alpha, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return _Layer(depth, colour, alpha, a[:, :, 2], a[:, :, 3])


def _roi(virtual: CameraModel, sources: list[DepthSource]) -> tuple[int, int, int, int] | None:
    w, h = virtual.image_size_wh
    boxes = []
    for s in sources:
        uv, z = virtual.project(s.vertices, distort=False)
        ok = z > 0
        if not ok.any():
            continue
        if not ok.all():
            return 0, 0, w, h
        boxes.append((uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()))
    if not boxes:
        return None
    b = np.array(boxes)
    x0, y0 = max(0, int(np.floor(b[:, 0].min()))), max(0, int(np.floor(b[:, 1].min())))
    x1, y1 = min(w, int(np.ceil(b[:, 2].max())) + 1), min(h, int(np.ceil(b[:, 3].max())) + 1)
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


_FILL_CELL_PX = 8  # the fill test's grid cell


def _fills_a_hole(virtual: CameraModel, src: DepthSource, hole: np.ndarray, roi: tuple[int, int, int, int],
                  min_vertices: int = 3) -> bool:
    """Whether at least ``min_vertices`` of the source's subject vertices land on a pixel of
    ``hole`` (the ROI's (h, w) bool: no blended mesh drawn there, ``drawn_of``) in a mostly-empty
    cell of a ``_FILL_CELL_PX`` grid (not a sliver along a drawn edge): drawing a fill source
    costs as much as a blended one, and most frames need none."""
    x0, y0, x1, y1 = roi
    subject = src.subject_vertices
    if not len(subject):
        return False
    uv, z = virtual.project(subject, distort=False)
    h, w = hole.shape
    ux, uy = np.round(uv[:, 0] - x0).astype(np.int64), np.round(uv[:, 1] - y0).astype(np.int64)
    ok = (z > 0) & (ux >= 0) & (ux < w) & (uy >= 0) & (uy < h)
    ux, uy = ux[ok], uy[ok]
    ux, uy = ux[hole[uy, ux]], uy[hole[uy, ux]]
    if len(ux) < min_vertices:
        return False
    gh, gw = -(-h // _FILL_CELL_PX), -(-w // _FILL_CELL_PX)
    pad = np.ones((gh * _FILL_CELL_PX, gw * _FILL_CELL_PX), np.float32)
    pad[:h, :w] = hole
    # half or more of the cell: the cells' means by OpenCV's box average (exact in float32 for
    # an integer factor; numpy's mean over the strided axes took 5x as long)
    cell_hole = cv2.resize(pad, (gw, gh), interpolation=cv2.INTER_AREA) >= 0.5
    return int(cell_hole[uy // _FILL_CELL_PX, ux // _FILL_CELL_PX].sum()) >= min_vertices


def drawn_of(hit_low: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """Where a layer is drawn at full resolution: (h, w) bool of its (hs, ws) low-res raster's
    hits, as ``_draw_source`` decides it (the normalised upsampling's weight >= 0.5). Both
    engines choose the fills on it, from the low-res rasters alone, before any
    full-resolution pass (the GL engine then draws the blend and its fills in one pass)."""
    if hit_low.shape[::-1] == tuple(size_wh):
        return hit_low
    return cv2.resize(hit_low.astype(np.float32), tuple(size_wh), interpolation=cv2.INTER_LINEAR) >= 0.5


def _blend(layers: list[_Layer], p_k: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Premultiplied colour (h, w, 3), alpha (h, w) and the weight sum (h, w) of the layers
    (z-test against the front one, unstructured-lumigraph weights)."""
    if len(layers) == 1:  # the wide rig's one source: its own surface is the front one everywhere
        l = layers[0]
        p = l.penalty
        wgt = np.maximum(1.0 - p / np.float32(p_k), 0.0) / (p + np.float32(ULR_EPS_RAD)) * l.conf
        # one source has no other to hand over to: its weight does not fall to 0 at p_k (its
        # far side would be a hole where the fill has no surface), only a fill takes over
        wgt = np.maximum(wgt, np.float32(ONE_LAYER_MIN_WEIGHT))
        wgt = np.where(np.isfinite(l.depth), wgt, 0).astype(np.float32)
        a = np.where(wgt > 0, l.alpha, 0).astype(np.float32)
        return l.colour * a[:, :, None], a, wgt
    # The front surface is the nearest that some source sees as subject: a mesh's rim past its
    # own silhouette (alpha 0) must not hide the subject behind it.
    front = np.minimum.reduce([np.where(l.alpha >= 0.5, l.depth, np.inf) for l in layers])
    tol = np.float32(1.0 + VISIBILITY_TOLERANCE)
    none = ~np.isfinite(front)
    acc_c = np.zeros(layers[0].colour.shape, np.float32)
    acc_a = np.zeros(front.shape, np.float32)
    acc_w = np.zeros(front.shape, np.float32)
    for l in layers:
        p = l.penalty
        wgt = np.maximum(1.0 - p / np.float32(p_k), 0.0) / (p + np.float32(ULR_EPS_RAD)) * l.conf
        # the same surface as the front one (a rim past a silhouette, nearer than it, is not)
        same = (l.depth <= front * tol) & (l.depth * tol >= front)
        wgt = np.where(np.isfinite(l.depth) & (same | none), wgt, 0).astype(np.float32)
        wa = wgt * l.alpha
        acc_c += wa[:, :, None] * l.colour
        acc_a += wa
        acc_w += wgt
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = np.where(acc_w > 0, 1.0 / acc_w, 0).astype(np.float32)
    return acc_c * inv[:, :, None], acc_a * inv, acc_w


def start_frame(virtual: CameraModel, sources: dict[str, DepthSource], background: np.ndarray | None,
                n_blend: int, n_fill: int, at: np.ndarray | None):
    """Every engine's start of a frame: the sources to blend and fill (``rank_sources``), the
    region they can reach (``_roi``) and the empty result (the background, no alpha).

    Returns:
        (blend, fill, p_k, roi or None, ``DepthRender`` with a copy of ``background`` (black when
        None), zero alpha and coverage: the frame itself when ``roi`` is None).
    """
    w, h = virtual.image_size_wh
    blend, fill, p_k = rank_sources(virtual, sources, n_blend, n_fill, at)
    rgb = np.zeros((h, w, 3), np.uint8) if background is None else np.array(background, np.uint8)
    empty = DepthRender(rgb, np.zeros((h, w), np.float32), np.zeros((h, w), bool), tuple(blend), ())
    return blend, fill, p_k, _roi(virtual, [sources[c] for c in blend + fill]), empty


def render_depth_view(virtual: CameraModel, sources: dict[str, DepthSource], background: np.ndarray | None = None,
                      n_blend: int = 2, n_fill: int = 2, at: np.ndarray | None = None,
                      raster_scale: float = 0.5) -> DepthRender:
    """Render the virtual camera from the sources' depth meshes.

    Args:
        virtual: the virtual camera (pinhole; its ``dist`` is ignored).
        sources: camera id -> ``DepthSource``.
        background: (H, W, 3) uint8 behind the subject at the virtual size; default black.
        n_blend: sources blended (the nearest by angle at ``at``).
        n_fill: further sources that fill what the blended ones did not see. A blended or
            filling source over ``CULL_BEYOND_DEG`` round is drawn without its back faces
            (``far_sources``).
        at: (3,) the point the angles are measured at; default the sources' mesh centroid.
        raster_scale: the meshes are rasterised at this fraction of the virtual resolution
            (1: full; 0.5 draws a quarter of the pixels, the photos are still sampled at full
            resolution: only depth-jump edges inside the subject lose sharpness).

    Returns:
        ``DepthRender`` with the (H, W, 3) uint8 image and the (H, W) coverage.
    """
    w, h = virtual.image_size_wh
    bg = np.zeros((h, w, 3), np.uint8) if background is None else np.asarray(background)
    if bg.shape != (h, w, 3):
        raise ValueError(f"background is {bg.shape}, the virtual camera is ({h}, {w}, 3)")
    if not sources:
        raise ValueError("render_depth_view needs at least one source")
    blend, fill, p_k, roi, empty = start_frame(virtual, sources, bg, n_blend, n_fill, at)
    if roi is None:
        return empty
    rgb, alpha, coverage = empty.rgb, empty.alpha, empty.coverage
    x0, y0, x1, y1 = roi
    cull = far_sources(virtual, sources, blend + fill, at)
    layers = [_draw_source(virtual, sources[c], roi, raster_scale, cull=c in cull) for c in blend]
    # the fill sources are chosen where no blended mesh is drawn (the upsampled hit under 0.5:
    # ``drawn_of``, which the GL engine reads off its rasters), before the full-resolution blend
    hole = ~np.logical_or.reduce([np.isfinite(l.depth) for l in layers])
    fills = []
    for c in fill:
        if _fills_a_hole(virtual, sources[c], hole, roi):
            fills.append((c, _draw_source(virtual, sources[c], roi, raster_scale, cull=c in cull)))
            hole &= ~np.isfinite(fills[-1][1].depth)
    col, a, wsum = _blend(layers, p_k)
    used_fill = []
    for c, lay in fills:
        hole = wsum <= 0
        take = hole & np.isfinite(lay.depth)
        if take.any():
            used_fill.append(c)
            col[take] = lay.colour[take] * lay.alpha[take, None]
            a[take] = lay.alpha[take]
            wsum[take] = 1.0
    out = col if background is None else col + (1.0 - a)[:, :, None] * bg[y0:y1, x0:x1].astype(np.float32)
    rgb[y0:y1, x0:x1] = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    alpha[y0:y1, x0:x1] = a
    coverage[y0:y1, x0:x1] = wsum > 0
    return DepthRender(rgb, alpha, coverage, tuple(blend), tuple(used_fill))
