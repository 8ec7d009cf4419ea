"""The subject's visual hull from every camera's soft mask, and its depth map in each camera.

Voxel carving on a grid sized to the subject, robust to a bad mask: each camera votes, for each
voxel in its frustum, a signed distance in metres to its silhouette's cone (positive inside,
from the mask's distance transform in pixels times ``z / f``); the hull's field is the
(k+1)-th smallest vote, so a voxel survives when at most ``k`` cameras see it outside their
mask, and a voxel outside a camera's image gets no vote from it. Marching cubes (scikit-image)
on that field at level 0 gives a mesh whose vertices lie within a small fraction of a voxel of
the cones' intersection (the field is close to a distance, not a 0/1 occupancy). The mesh is
drawn into each camera with a z-buffer (``viewsynth.raster``) for the per-camera depth map.

Cameras that would spoil the hull are reported (``CameraIssue``) and left out: an empty mask,
a mask that covers the frame, a mask inconsistent with the hull of the others (most of it
projects outside the hull, or most of the hull's projection is outside it).

Convention:
    Masks are (H, W) uint8 0..255 or float 0..1, subject high, at the camera's image size;
    a pixel is on the subject when its value is >= half the range. World units are the
    calibration's (metres for a rig). Depth maps are float32 (H, W) camera z, 0 = none.
    The voxel grid's voxel ``(i, j, l)`` has its centre at ``origin + voxel_m * (i, j, l)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from viewsynth.camera import CameraModel
from viewsynth.parallel import thread_map
from viewsynth.raster import facing, rasterize

MIN_MASK_FRACTION = 1e-3  # below: an empty mask
MAX_MASK_FRACTION = 0.98  # above: a mask that covers the frame (segmentation failed)
INCONSISTENT_FRACTION = 0.5  # "most of its mask projects outside the hull"
BOX_GAP_VOXELS = 1  # subject_box: coarse parts farther from the largest are stray cone crossings
BOX_GROW = 0.25  # of the box's size, added on each face the subject's main part reaches (subject_box cut it)
BOX_GROW_ROUNDS = 2
ROUND_MAX_CAMERAS = 4  # a hull carved by this many cameras or fewer has its slices rounded (round_slices)
ROUND_CUT_D2 = 3.5  # round_slices: squared Mahalanobis radius kept (Pose2Sim end to end, docs/depth.md section 7)
ROUND_MIN_INSIDE = 0.9  # round_slices: an ellipse-like part of a slice (a rectangle 0.93)
PHANTOM_GAP_VOXELS = 3  # a hull part farther than this from the largest is a stray crossing of cones
PHANTOM_MIN_OWN_SHARE = 0.2  # a nearer part is kept when a camera sees this much of it on the outer silhouette
_REMAP_ROW = 1024  # cv2.remap maps must stay under 32767 columns


@dataclass(frozen=True)
class CameraIssue:
    """A camera left out of the hull or of the depth maps.

    Attributes:
        camera: camera id (``"*"`` for ``"outside_box"``: the whole hull, not one camera).
        reason: ``"empty_mask"``, ``"full_mask"``, ``"missing_mask"``, ``"inconsistent"``,
            ``"outside_box"`` or ``"no_depth"``.
        detail: a sentence with the measured figure.
    """

    camera: str
    reason: str
    detail: str


@dataclass(frozen=True)
class VoxelGrid:
    """A regular grid: voxel ``(i, j, l)`` is centred at ``origin + voxel_m * (i, j, l)``.

    Attributes:
        origin: (3,) world centre of voxel (0, 0, 0).
        voxel_m: voxel side, world units.
        shape: (nx, ny, nz) voxel counts.
    """

    origin: np.ndarray
    voxel_m: float
    shape: tuple[int, int, int]

    def centres(self) -> np.ndarray:
        """(nx * ny * nz, 3) float32 voxel centres, C order (``l`` fastest)."""
        axes = [np.arange(n, dtype=np.float32) * np.float32(self.voxel_m) + np.float32(o)
                for n, o in zip(self.shape, self.origin)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)

    @classmethod
    def around(cls, lo: np.ndarray, hi: np.ndarray, voxels: int) -> "VoxelGrid":
        """A grid covering the box [lo, hi] with ``voxels`` along its longest side."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
            raise ValueError(f"VoxelGrid.around needs lo < hi, (3,) each, got {lo} and {hi}")
        voxel_m = float((hi - lo).max()) / max(int(voxels) - 1, 1)
        shape = tuple(int(np.ceil((h - l) / voxel_m)) + 1 for l, h in zip(lo, hi))
        return cls(lo, voxel_m, shape)


@dataclass(frozen=True)
class Hull:
    """A visual hull.

    Attributes:
        grid: the voxel grid.
        field_m: (nx, ny, nz) float32, the (k+1)-th smallest signed distance to the cameras'
            cones (world units, > 0 inside the hull, clipped to a few voxels).
        vertices: (V, 3) mesh vertices, world units.
        triangles: (T, 3) vertex indices.
        cameras: ids of the cameras carved with.
        k: cameras allowed to see a hull voxel outside their mask.
        issues: cameras left out, with the reason.
    """

    grid: VoxelGrid
    field_m: np.ndarray
    vertices: np.ndarray
    triangles: np.ndarray
    cameras: tuple[str, ...]
    k: int
    issues: tuple[CameraIssue, ...]

    @property
    def occupancy(self) -> np.ndarray:
        """(nx, ny, nz) bool, the voxel centre is inside the hull."""
        return self.field_m > 0


def mask_unit(mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 in [0, 1] from a uint8 0..255 or float 0..1 mask (a trailing channel axis
    of size 1 is dropped)."""
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[2] == 1:
        m = m[:, :, 0]
    if m.ndim != 2:
        raise ValueError(f"a mask must be (H, W), got {m.shape}")
    if m.dtype == np.uint8:
        return m.astype(np.float32) / 255.0
    return m.astype(np.float32)


def screen_masks(cameras: dict[str, CameraModel], masks: dict[str, np.ndarray],
                 min_fraction: float = MIN_MASK_FRACTION,
                 max_fraction: float = MAX_MASK_FRACTION) -> tuple[list[str], list[CameraIssue]]:
    """Cameras whose mask can carve: present, of the camera's size, neither empty nor full.

    Returns:
        (usable camera ids in the cameras' order, issues for the others).
    """
    usable, issues = [], []
    for name, cam in cameras.items():
        if name not in masks:
            issues.append(CameraIssue(name, "missing_mask", f"camera {name}: no mask"))
            continue
        m = mask_unit(masks[name])
        w, h = cam.image_size_wh
        if m.shape != (h, w):
            raise ValueError(f"camera {name}: mask is {m.shape[::-1]} (w, h) but the camera is {(w, h)}")
        frac = float((m >= 0.5).mean())
        if frac < min_fraction:
            issues.append(CameraIssue(name, "empty_mask", f"camera {name}: mask covers {frac:.2%} of the frame"))
        elif frac > max_fraction:
            issues.append(CameraIssue(name, "full_mask", f"camera {name}: mask covers {frac:.2%} of the frame"))
        else:
            usable.append(name)
    return usable, issues


def silhouette_distance_px(mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 signed distance to the silhouette's edge in pixels, > 0 on the subject.

    The edge lies half-way between a subject pixel and a background one, hence the 0.5.
    """
    on = (mask_unit(mask) >= 0.5).astype(np.uint8)
    d_in = cv2.distanceTransform(on, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_out = cv2.distanceTransform(1 - on, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(on > 0, d_in - 0.5, 0.5 - d_out).astype(np.float32)


def sample_bilinear(image: np.ndarray, uv: np.ndarray, border: float = 0.0) -> np.ndarray:
    """(N,) or (N, C) float32 values of ``image`` at pixel positions ``uv`` (N, 2), bilinear,
    ``border`` outside the image."""
    uv = np.asarray(uv, np.float32).reshape(-1, 2)
    n = len(uv)
    pad = -n % _REMAP_ROW
    mx = np.pad(uv[:, 0], (0, pad)).reshape(-1, _REMAP_ROW)
    my = np.pad(uv[:, 1], (0, pad)).reshape(-1, _REMAP_ROW)
    img = np.asarray(image, np.float32)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border)
    return out.reshape(-1, *img.shape[2:])[:n]


def _project_grid(grid: VoxelGrid, cam: CameraModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, z) float32 of every voxel centre, each (nx, ny, nz): the camera coordinates are a
    sum of one term per grid axis (separable), far cheaper than projecting N points."""
    axes = [np.arange(n, dtype=np.float64) * grid.voxel_m for n in grid.shape]
    base = cam.R @ np.asarray(grid.origin, float) + cam.t
    terms = [np.outer(a, cam.R[:, i]).astype(np.float32) for i, a in enumerate(axes)]  # (n_i, 3)
    xc = [terms[0][:, None, None, c] + terms[1][None, :, None, c] + (terms[2][None, None, :, c] + np.float32(base[c]))
          for c in range(3)]
    z = xc[2]
    if np.any(cam.dist):  # lens distortion: the general projection
        uv, _ = cam.project(grid.centres())
        return (uv[:, 0].reshape(grid.shape).astype(np.float32), uv[:, 1].reshape(grid.shape).astype(np.float32), z)
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.float32(1.0) / z
        u = xc[0] * iz * np.float32(cam.K[0, 0]) + (xc[1] * iz * np.float32(cam.K[0, 1]) + np.float32(cam.K[0, 2]))
        v = xc[1] * iz * np.float32(cam.K[1, 1]) + np.float32(cam.K[1, 2])
    return u, v, z


def _votes_m(grid: VoxelGrid, cam: CameraModel, sdf_px: np.ndarray, tolerance_px: float,
             clip_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One camera's votes: (nx, ny, nz) float32 signed distance in world units and bool in frustum."""
    u, v, z = _project_grid(grid, cam)
    w, h = cam.image_size_wh
    seen = (z > 0) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    d_px = cv2.remap(sdf_px, u.reshape(-1, grid.shape[2]), v.reshape(-1, grid.shape[2]), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).reshape(grid.shape)
    f = np.float32(0.5 * (cam.K[0, 0] + cam.K[1, 1]))
    d_m = np.clip((d_px + np.float32(tolerance_px)) * (np.maximum(z, 0) / f), -clip_m, clip_m)
    return d_m.astype(np.float32), seen


def carve(grid: VoxelGrid, cameras: dict[str, CameraModel], masks: dict[str, np.ndarray], k: int,
          tolerance_px: float = 1.0, clip_m: float = np.inf, min_views: int | None = None,
          sdf_px: dict[str, np.ndarray] | None = None) -> np.ndarray:
    """The hull's field on a voxel grid: the (k+1)-th smallest camera vote.

    Args:
        grid: the voxel grid (world frame).
        cameras, masks: camera id -> CameraModel / (H, W) mask (the cameras in ``cameras`` vote).
        k: cameras allowed to see a voxel outside their mask.
        tolerance_px: the masks grow by this much (calibration error).
        clip_m: votes are clipped to [-clip_m, clip_m] (world units).
        min_views: a voxel in fewer cameras' frustums is outside (``-clip_m``); default half
            the cameras and at least ``k + 2``, so that a voxel seen by few cameras (far from
            the subject, in few frustums) is not kept for lack of votes.
        sdf_px: optional precomputed ``silhouette_distance_px`` per camera.

    Returns:
        (nx, ny, nz) float32 field, > 0 inside the hull.
    """
    k = int(k)
    if min_views is None:
        min_views = max(k + 2, (len(cameras) + 1) // 2)
    big = np.float32(np.inf)
    # The k+1 smallest votes so far, sorted: low[0] <= low[1] <= ... (inf = no vote yet).
    low = np.full((k + 1, *grid.shape), big, np.float32)
    seen_n = np.zeros(grid.shape, np.int32)
    for name, cam in cameras.items():
        sdf = sdf_px[name] if sdf_px is not None and name in sdf_px else silhouette_distance_px(masks[name])
        v, seen = _votes_m(grid, cam, sdf, tolerance_px, clip_m)
        v[~seen] = big
        seen_n += seen
        for i in range(k + 1):  # insert v into the sorted list, carrying the larger one on
            lo_i = np.minimum(low[i], v)
            np.maximum(low[i], v, out=v)
            low[i] = lo_i
    fallback = np.float32(-clip_m if np.isfinite(clip_m) else -1.0)
    return np.where(seen_n >= max(min_views, 1), low[-1], fallback).astype(np.float32)


def auto_k(n_cameras: int) -> int:
    """Outside votes tolerated by default: 0 under 4 cameras, else 1 (one bad mask)."""
    return 0 if n_cameras < 4 else 1


def subject_box(cameras: dict[str, CameraModel], masks: dict[str, np.ndarray], voxels: int = 40,
                pad: float = 0.1, k: int | None = None,
                sdf_px: dict[str, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The subject's bounding box from the masks' back-projected rays.

    The median of the closest points of pairs of rays through the masks' centroids is the centre;
    a cube around it sized from the masks' extents (4x the second largest half-extent seen by a
    camera at that depth, so that one bad mask does not set it) is carved coarsely with ``k``
    (default ``auto_k``: one bad mask tolerated from 4 cameras on); the box of the largest part
    of the surviving voxels (``main_part``: with 4 cameras 90 degrees apart, stray crossings of
    the cones 1-2 m from the subject survive, and a k = 1 carve joins them to it), padded by
    ``pad`` of its size and one coarse voxel, is returned.

    Returns:
        (lo (3,), hi (3,)) world corners.
    """
    names = [c for c in cameras if c in masks]
    if len(names) < 2:
        raise ValueError(f"subject_box needs 2 or more cameras with masks, got {len(names)}")
    rays = []  # (camera, xs, ys, unit direction of the mask's centroid)
    for c in names:
        cam, m = cameras[c], mask_unit(masks[c]) >= 0.5
        ys, xs = np.nonzero(m)
        if len(xs) == 0:
            continue
        ray = cam.R.T @ np.linalg.solve(cam.K, [xs.mean(), ys.mean(), 1.0])
        rays.append((c, xs, ys, ray / np.linalg.norm(ray)))
    if len(rays) < 2:
        raise ValueError("subject_box needs 2 or more non-empty masks")
    # The centre: the median of the pairwise closest points of the centroid rays (one bad mask
    # moves only its own pairs; a least-squares point would follow it).
    mids = []
    for i in range(len(rays)):
        for j in range(i + 1, len(rays)):
            mid = _closest_point(cameras[rays[i][0]].center, rays[i][3], cameras[rays[j][0]].center, rays[j][3])
            if mid is not None:
                mids.append(mid)
    if not mids:
        raise ValueError("subject_box: the masks' centroid rays are parallel")
    centre = np.median(np.array(mids), axis=0)
    halves = []
    for c, xs, ys, _ in rays:
        cam = cameras[c]
        uv, z = cam.project(centre[None])
        if z[0] > 0:
            ext_px = max(np.abs(xs - uv[0, 0]).max(), np.abs(ys - uv[0, 1]).max())
            halves.append(ext_px * z[0] / cam.K[0, 0])
    if not halves:
        raise ValueError("subject_box: the masks' centre is behind every camera")
    half = 4.0 * sorted(halves)[-2 if len(halves) > 2 else -1]
    grid = VoxelGrid.around(centre - half, centre + half, voxels)
    use = {r[0]: cameras[r[0]] for r in rays}
    # in every camera's frustum first: with few cameras, the cones of two can cross outside a
    # third's frame, where it does not vote (the sim's 3-camera arc: a 5 m box there, out of view)
    kk = auto_k(len(use)) if k is None else int(k)
    inside = carve(grid, use, masks, kk, min_views=len(use), sdf_px=sdf_px) > 0
    if not inside.any():
        inside = carve(grid, use, masks, kk, sdf_px=sdf_px) > 0
    if not inside.any() and k is not None and int(k) < auto_k(len(use)):  # one bad mask empties a k = 0 carve
        inside = carve(grid, use, masks, auto_k(len(use)), sdf_px=sdf_px) > 0
    if not inside.any():
        raise ValueError("subject_box: the masks' cones do not intersect (calibration or masks wrong)")
    # the subject's own volume: with few cameras, stray cone crossings far from it survive
    # (Pose2Sim: 1.4 m away, a box 4x the person's and 28 mm voxels)
    idx = np.argwhere(main_part(inside, BOX_GAP_VOXELS))
    lo = grid.origin + grid.voxel_m * (idx.min(axis=0) - 1)
    hi = grid.origin + grid.voxel_m * (idx.max(axis=0) + 1)
    margin = pad * (hi - lo) + grid.voxel_m
    return lo - margin, hi + margin


def main_part(occupancy: np.ndarray, gap_voxels: int) -> np.ndarray:
    """(nx, ny, nz) bool: the largest 26-connected part of ``occupancy`` with every part that
    comes within ``gap_voxels`` of it (a limb cut off by a coarse grid stays)."""
    from scipy import ndimage

    # a (2 gap + 1)^3 cube's dilation, separable (binary_dilation's 3^3 cube gap times over, 3-4x faster)
    grown = (ndimage.maximum_filter(occupancy.view(np.uint8), size=2 * gap_voxels + 1, mode="constant").view(bool)
             if gap_voxels else occupancy)
    lab, n = ndimage.label(grown, structure=np.ones((3, 3, 3), bool))
    if n <= 1:
        return occupancy
    counts = np.bincount(lab[occupancy], minlength=n + 1)
    return occupancy & (lab == int(np.argmax(counts[1:])) + 1)


def phantom_parts(occupancy: np.ndarray, grid: VoxelGrid, cameras: dict[str, CameraModel],
                  masks: dict[str, np.ndarray], gap_voxels: int = PHANTOM_GAP_VOXELS,
                  min_own_share: float = PHANTOM_MIN_OWN_SHARE) -> tuple[np.ndarray, int]:
    """The hull's phantom volumes: parts no camera needs.

    With few cameras far apart, the cones of two thin limbs cross where there is nothing (four
    cameras 90 degrees apart are two directions twice over). A 26-connected part of the hull other
    than the largest is a phantom when it lies farther than ``gap_voxels`` from the largest (a
    crossing of cones far from the subject), or when no camera sees it as part of the outer
    silhouette: in every camera, under ``min_own_share`` of its footprint (cells of the voxel's
    size in pixels) is on the mask and outside the footprint of the other parts, i.e. each camera
    sees it only against another part of the subject and the silhouettes need it nowhere.

    Args:
        occupancy: (nx, ny, nz) bool, the hull's voxels.
        grid: its grid; cameras, masks: the carving cameras and their (H, W) masks.

    Returns:
        ((nx, ny, nz) bool voxels of the phantoms, the number of phantom parts).
    """
    from scipy import ndimage

    lab, n = ndimage.label(occupancy, structure=np.ones((3, 3, 3), bool))
    if n <= 1:
        return np.zeros_like(occupancy), 0
    sizes = np.bincount(lab.ravel())[1:]
    near = main_part(occupancy, gap_voxels)
    candidates = [p for p in np.unique(lab[near]) if p and p != int(np.argmax(sizes)) + 1]
    phantoms = [p for p in range(1, n + 1) if p != int(np.argmax(sizes)) + 1 and p not in candidates]
    idx = np.argwhere(occupancy)
    labels = lab[occupancy]
    pts = grid.origin + grid.voxel_m * idx
    own = {p: 0.0 for p in candidates}
    for c, cam in cameras.items():
        if not candidates:
            break
        uv, z = cam.project(pts)
        w, h = cam.image_size_wh
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        if not ok.any():
            continue
        cell_px = max(1.0, float(grid.voxel_m * cam.K[0, 0] / np.median(z[ok])))
        cx, cy = (uv[ok] // cell_px).astype(np.int64).T
        cell = cy * (int(w // cell_px) + 2) + cx
        lab_ok = labels[ok]
        on = mask_unit(masks[c])[np.minimum(uv[ok, 1].astype(int), h - 1), np.minimum(uv[ok, 0].astype(int), w - 1)] >= 0.5
        for p in candidates:
            mine = lab_ok == p
            if not mine.any():
                continue
            cells = np.unique(cell[mine])
            alone = ~np.isin(cells, cell[~mine]) & np.isin(cells, cell[mine & on])
            own[p] = max(own[p], float(alone.mean()))
    phantoms += [p for p in candidates if own[p] < min_own_share]
    return np.isin(lab, phantoms), len(phantoms)


def up_axis(cameras: dict[str, CameraModel]) -> int:
    """The grid axis (0, 1, 2: world x, y, z) most nearly perpendicular to the cameras' optical
    axes: a ring's up."""
    return int(np.argmin(np.mean([np.abs(cam.R[2]) for cam in cameras.values()], axis=0)))


def round_slices(field: np.ndarray, grid: VoxelGrid, axis: int, cut_d2: float = ROUND_CUT_D2,
                 min_inside: float = ROUND_MIN_INSIDE, min_voxels: int = 6) -> np.ndarray:
    """The hull's field with each slice across ``axis`` rounded to ellipses.

    Two directions (four cameras 90 degrees apart) carve a limb's or the torso's cross-section
    into the quadrilateral of its two silhouettes' widths; a view between them sees its diagonal,
    about 1.4x the body's width, and each camera's texture painted on its own face: the person
    twice, side by side. Each 8-connected part of a slice that is ellipse-like (at least
    ``min_inside`` of its voxels within Mahalanobis distance 2 of its own centroid and
    covariance: an ellipse has 1, a rectangle 0.93, an L-shaped arm-and-torso less) keeps only the voxels
    within ``sqrt(cut_d2)`` of it (3 is the ellipse inscribed in a rectangle, which still touches
    its four sides, so each silhouette keeps its width; 4 cuts the corners only). The field there
    becomes the smaller of the two (a distance in metres), so the mesh stays smooth.

    Args:
        field: (nx, ny, nz) float32 hull field, > 0 inside.
        grid: its grid; axis: the slicing axis (``up_axis``).

    Returns:
        (nx, ny, nz) float32 field.
    """
    out = field.copy()
    f = np.moveaxis(out, axis, 0)  # a view: writing it writes ``out``
    for s in range(f.shape[0]):
        on = (f[s] > 0).astype(np.uint8)
        if not on.any():
            continue
        n, lab = cv2.connectedComponents(on, connectivity=8)
        ys, xs = np.nonzero(on)
        part = lab[ys, xs]
        cnt = np.bincount(part, minlength=n).astype(np.float64)
        mean_x, mean_y = np.bincount(part, xs, n) / np.maximum(cnt, 1), np.bincount(part, ys, n) / np.maximum(cnt, 1)
        dx, dy = xs - mean_x[part], ys - mean_y[part]
        cxx = np.bincount(part, dx * dx, n) / np.maximum(cnt, 1) + 1 / 12  # + a voxel's own extent
        cyy = np.bincount(part, dy * dy, n) / np.maximum(cnt, 1) + 1 / 12
        cxy = np.bincount(part, dx * dy, n) / np.maximum(cnt, 1)
        det = cxx * cyy - cxy**2
        d2 = (cyy[part] * dx * dx - 2 * cxy[part] * dx * dy + cxx[part] * dy * dy) / det[part]
        ok = (np.bincount(part, d2 <= 4.0, n) / np.maximum(cnt, 1) >= min_inside) & (cnt >= min_voxels)
        ok[0] = False
        take = ok[part]
        if not take.any():
            continue
        lam_min = 0.5 * (cxx + cyy) - np.sqrt(0.25 * (cxx - cyy) ** 2 + cxy**2)
        # signed distance to the ellipse, roughly: its minor semi-axis times (1 - d / d_cut), metres
        inner = (1.0 - np.sqrt(d2 / cut_d2)) * np.sqrt(cut_d2 * np.maximum(lam_min, 1e-6))[part] * grid.voxel_m
        yt, xt = ys[take], xs[take]
        f[s, yt, xt] = np.minimum(f[s, yt, xt], inner[take].astype(np.float32))
    return out


def _closest_point(c1: np.ndarray, d1: np.ndarray, c2: np.ndarray, d2: np.ndarray) -> np.ndarray | None:
    """The midpoint of the closest points of two rays (unit directions), None when parallel or
    when it lies behind either camera."""
    b = float(d1 @ d2)
    den = 1.0 - b * b
    if den < 1e-9:
        return None
    w = c1 - c2
    s = (b * (d2 @ w) - d1 @ w) / den
    t = ((d2 @ w) - b * (d1 @ w)) / den
    if s <= 0 or t <= 0:
        return None
    return 0.5 * (c1 + s * d1 + c2 + t * d2)


def _mesh(field: np.ndarray, grid: VoxelGrid, fallback: float) -> tuple[np.ndarray, np.ndarray]:
    from skimage.measure import marching_cubes

    if not (field > 0).any():
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    padded = np.pad(field, 1, constant_values=fallback)  # a closed surface where the subject touches the box
    verts, faces, _, _ = marching_cubes(padded, level=0.0, spacing=(grid.voxel_m,) * 3)
    return verts - grid.voxel_m + grid.origin, faces.astype(np.int64)


def visual_hull(cameras: dict[str, CameraModel], masks: dict[str, np.ndarray],
                box: tuple[np.ndarray, np.ndarray] | None = None, voxels: int = 128, k: int | None = None,
                tolerance_px: float = 1.0, check_consistency: bool = True,
                sdf_px: dict[str, np.ndarray] | None = None) -> Hull:
    """The visual hull of the cameras' masks, with a mesh.

    Args:
        cameras: camera id -> CameraModel (world frame of the rig).
        masks: camera id -> (H, W) mask at the camera's image size.
        box: (lo, hi) world box of the subject; default ``subject_box`` from the masks.
        voxels: voxels along the box's longest side.
        k: cameras allowed to see a hull voxel outside their mask; default ``auto_k`` of the
            usable cameras.
        tolerance_px: the masks grow by this much (calibration error).
        check_consistency: drop the cameras the hull says are inconsistent (``hull_consistency``)
            and carve again without them.
        sdf_px: the masks' ``silhouette_distance_px`` by camera id, when the caller carves the
            same masks more than once (missing ones are computed here).

    Returns:
        ``Hull``; its ``issues`` name every camera left out.

    Raises:
        ValueError: fewer than 2 usable cameras.
    """
    usable, issues = screen_masks(cameras, masks)
    if len(usable) < 2:
        raise ValueError(f"visual_hull needs 2 or more usable masks, got {len(usable)}: "
                         + "; ".join(i.detail for i in issues))
    sdf = {c: sdf_px[c] if sdf_px is not None and c in sdf_px else silhouette_distance_px(masks[c]) for c in usable}
    hull = _carve_hull(cameras, masks, usable, sdf, box, voxels, k, tolerance_px, tuple(issues))
    if not check_consistency:
        return hull
    bad = hull_consistency(hull, {c: cameras[c] for c in usable}, masks)
    if not bad or len(usable) - len(bad) < 2:
        return hull
    keep = [c for c in usable if c not in {b.camera for b in bad}]
    return _carve_hull(cameras, masks, keep, sdf, box, voxels, k, tolerance_px, tuple(issues) + tuple(bad))


def _carve_hull(cameras, masks, names, sdf, box, voxels, k, tolerance_px, issues, drop_phantoms=True) -> Hull:
    use = {c: cameras[c] for c in names}
    k = auto_k(len(use)) if k is None else int(k)
    lo, hi = subject_box(use, masks, k=k, sdf_px=sdf) if box is None else box
    for _ in range(1 if box is not None else 1 + BOX_GROW_ROUNDS):
        grid = VoxelGrid.around(lo, hi, voxels)
        clip_m = 3.0 * grid.voxel_m  # the field is only needed near the surface
        field = carve(grid, use, masks, k, tolerance_px, clip_m, sdf_px=sdf)
        occ = field > 0
        low_face, high_face = face_hits(main_part(occ, PHANTOM_GAP_VOXELS))
        if box is not None or not (low_face.any() or high_face.any()):
            break
        # the coarse box cut the subject (a limb between its voxels' centres): grow it there
        lo, hi = lo - BOX_GROW * (hi - lo) * low_face, hi + BOX_GROW * (hi - lo) * high_face
    if drop_phantoms:
        ghost, n_ghost = phantom_parts(occ, grid, use, masks)
        if n_ghost:
            field = np.where(ghost, np.float32(-clip_m), field)
            occ = field > 0
    if len(use) <= ROUND_MAX_CAMERAS:
        field = round_slices(field, grid, up_axis(use))
        occ = field > 0
    if box is not None and any(f.any() for f in face_hits(occ)):
        issues = issues + (CameraIssue("*", "outside_box", "the subject reaches the given box's faces: "
                                       "the hull is cut there"),)
    verts, tris = _mesh(field, grid, -clip_m)
    return Hull(grid, field, verts, tris, tuple(names), k, issues)


def face_hits(occupancy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((3,) bool, (3,) bool): whether ``occupancy`` reaches the grid's low / high face on each axis."""
    low = np.array([np.take(occupancy, 0, axis=a).any() for a in range(3)])
    high = np.array([np.take(occupancy, -1, axis=a).any() for a in range(3)])
    return low, high


def hull_depth(hull: Hull, cam: CameraModel) -> np.ndarray:
    """(H, W) float32 depth of the hull mesh along the camera's z (world units), 0 = none."""
    w, h = cam.image_size_wh
    if len(hull.triangles) == 0:
        return np.zeros((h, w), np.float32)
    uv, z = cam.project(hull.vertices)
    # the mesh is closed: its facing half alone holds the nearest surface (1.6x faster)
    r = rasterize(uv, z, facing(hull.vertices, hull.triangles, cam.center), (w, h))
    return np.where(r.hit, r.depth, 0).astype(np.float32)


def hull_consistency(hull: Hull, cameras: dict[str, CameraModel], masks: dict[str, np.ndarray],
                     max_fraction: float = INCONSISTENT_FRACTION, check_miss: bool = True) -> list[CameraIssue]:
    """Cameras inconsistent with the hull: most of the mask falls outside the hull's projection,
    or (``check_miss``) most of the hull's projection falls outside the mask (both >
    ``max_fraction``). A hull carved with k >= 1 is fat by construction where few cameras
    see it: its projection may exceed a good mask by more than half, so only the first test
    means something there."""
    def fractions(c: str) -> tuple[float, float]:
        sil = hull_depth(hull, cameras[c]) > 0
        on = mask_unit(masks[c]) >= 0.5
        return float((on & ~sil).sum()) / max(int(on.sum()), 1), float((sil & ~on).sum()) / max(int(sil.sum()), 1)

    bad = []
    for c, (out, miss) in zip(cameras, thread_map(fractions, list(cameras))):  # a raster each: OpenCV and numpy
        if out > max_fraction or (check_miss and miss > max_fraction):
            bad.append(CameraIssue(c, "inconsistent", f"camera {c}: {out:.0%} of its mask is outside the hull "
                                   f"of the others, {miss:.0%} of the hull's projection outside its mask"))
    return bad


def backproject(depth: np.ndarray, cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """World points of a depth map's valid pixels (pinhole; undistorted pixels).

    Args:
        depth: (H, W) camera z, 0 = none.

    Returns:
        ((N, 3) world points, (N, 2) int pixel (x, y)).
    """
    ys, xs = np.nonzero(depth > 0)
    z = depth[ys, xs].astype(np.float64)
    Kinv = np.linalg.inv(cam.K)
    rays = np.stack([xs, ys, np.ones_like(xs)], axis=1).astype(np.float64) @ Kinv.T
    Xc = rays * z[:, None]
    return (Xc - cam.t) @ cam.R, np.stack([xs, ys], axis=1)


def hull_confidence(depth: np.ndarray, cam: CameraModel, cameras: dict[str, CameraModel],
                    masks: dict[str, np.ndarray], edge_px: float = 4.0, tolerance_px: float = 1.0,
                    sdf_px: dict[str, np.ndarray] | None = None, stride_px: int = 1) -> np.ndarray:
    """(H, W) float32 confidence in [0, 1] of a hull depth map, 0 where there is no depth.

    The product of the fraction of the other cameras that see the pixel's surface point on
    their silhouette (among those that have it in their frame; 1 when none has) and the
    distance to the depth map's edge over ``edge_px`` (clipped to 1): near the silhouette's
    edge the hull's surface is grazing and its depth least certain. ``sdf_px``: the masks'
    ``silhouette_distance_px`` by camera id, when the caller already has them (a shot's stage
    computes each once, not once per camera drawn). ``stride_px`` > 1: the agreement is
    computed every ``stride_px`` pixels and held (nearest) in between: projecting every pixel
    into every camera is most of the stage's time, and the renderer samples the confidence
    only at its mesh's vertices (``step_px`` apart).
    """
    h, w = depth.shape
    conf = np.zeros((h, w), np.float32)
    s = max(int(stride_px), 1)
    sub = np.zeros_like(depth)
    sub[::s, ::s] = depth[::s, ::s]
    pts, pix = backproject(sub, cam)
    if len(pts) == 0:
        return conf
    inside = np.zeros(len(pts), np.float32)
    seen = np.zeros(len(pts), np.float32)
    for c, other in cameras.items():
        if c == cam.name or c not in masks:
            continue
        uv, z = other.project(pts)
        ow, oh = other.image_size_wh
        ok = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= ow - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= oh - 0.5)
        sdf = sdf_px[c] if sdf_px is not None and c in sdf_px else silhouette_distance_px(masks[c])
        d = sample_bilinear(sdf, np.where(ok[:, None], uv, 0.0))
        seen += ok
        inside += ok & (d + tolerance_px >= 0)
    agree = np.where(seen > 0, inside / np.maximum(seen, 1), 1.0)
    edge = cv2.distanceTransform((depth > 0).astype(np.uint8), cv2.DIST_L2, 3)
    if s > 1:
        grid = np.ones(((h + s - 1) // s, (w + s - 1) // s), np.float32)  # 1 where no sample: the edge term rules
        grid[pix[:, 1] // s, pix[:, 0] // s] = agree
        full = np.repeat(np.repeat(grid, s, axis=0), s, axis=1)[:h, :w]
        return np.where(depth > 0, full * np.clip(edge / edge_px, 0, 1), 0).astype(np.float32)
    conf[pix[:, 1], pix[:, 0]] = agree * np.clip(edge[pix[:, 1], pix[:, 0]] / edge_px, 0, 1)
    return conf


def hull_depths(hull: Hull, cameras: dict[str, CameraModel], masks: dict[str, np.ndarray],
                names: list[str] | None = None) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], list[CameraIssue]]:
    """Depth and confidence maps of the hull in each camera.

    Args:
        names: the cameras to draw (default all of ``cameras``); confidence uses every camera
            of the hull with a mask.

    Returns:
        (camera id -> (H, W) float32 depth, 0 = none; camera id -> (H, W) float32 confidence;
        issues: ``"no_depth"`` for a camera the hull does not cover at all, left out of both dicts).
    """
    voters = {c: cameras[c] for c in hull.cameras if c in cameras}
    depths, confs, issues = {}, {}, []
    for c in (list(cameras) if names is None else names):
        d = hull_depth(hull, cameras[c])
        if not (d > 0).any():
            issues.append(CameraIssue(c, "no_depth", f"camera {c}: the hull does not project into its image"))
            continue
        depths[c] = d
        confs[c] = hull_confidence(d, cameras[c], voters, masks)
    return depths, confs, issues
