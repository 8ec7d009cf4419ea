"""Visual hull, per-camera hull depth, photo-consistency refinement and the depth-mesh renderer on
an analytic sphere: its masks, depth and (solid-textured) photos are ray-cast exactly, and the
visual hull of its masks is known in closed form (a point is inside camera j's silhouette cone
when the angle between ``X - C_j`` and ``c - C_j`` is at most ``asin(r / |c - C_j|)``)."""

from __future__ import annotations

import numpy as np
import pytest

from sim.scene import look_at_pose
from viewsynth.camera import CameraModel
from viewsynth.depthrender import depth_mesh, prepare_depth_source, render_depth_view
from viewsynth.hull import (
    CameraIssue,
    VoxelGrid,
    carve,
    hull_depth,
    hull_depths,
    phantom_parts,
    screen_masks,
    subject_box,
    visual_hull,
)
from viewsynth.metrics import psnr
from viewsynth.planesweep import refine_depth_photo
from viewsynth.raster import facing, rasterize

pytestmark = pytest.mark.unit

CENTRE = np.array([0.05, -0.02, 0.03])  # off the origin, so nothing relies on a centred subject
RADIUS_M = 0.5
SIZE_WH = (400, 300)
FOCAL_PX = 500.0
RING_M = 3.0
TEXTURE_FREQ = np.array([[9.0, 4.0, 0.0], [0.0, 7.0, 5.0], [6.0, 0.0, -8.0]])  # rad/m per channel
TEXTURE_AMP = 90.0


def ring(n: int, elevations_deg=(20.0, -20.0), azimuth0_deg: float = 0.0, step_deg: float | None = None):
    """n cameras around CENTRE at RING_M, elevations alternating, looking at CENTRE."""
    step = 360.0 / n if step_deg is None else step_deg
    cams = {}
    for i in range(n):
        az, el = np.radians(azimuth0_deg + step * i), np.radians(elevations_deg[i % len(elevations_deg)])
        C = CENTRE + RING_M * np.array([np.cos(el) * np.sin(az), -np.sin(el), -np.cos(el) * np.cos(az)])
        R, t = look_at_pose(C, CENTRE)
        K = [[FOCAL_PX, 0, SIZE_WH[0] / 2 - 0.3], [0, FOCAL_PX, SIZE_WH[1] / 2 + 0.2], [0, 0, 1]]
        cams[f"c{i}"] = CameraModel(f"c{i}", SIZE_WH, K, np.zeros(5), R, t)
    return cams


def pixel_rays(cam: CameraModel, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """(N, 3) world directions with camera z = 1 (so a ray parameter is the depth)."""
    d_cam = np.stack([xs, ys, np.ones_like(xs)], -1).astype(float) @ np.linalg.inv(cam.K).T
    return d_cam @ cam.R


def sphere_view(cam: CameraModel, texture_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact (H, W) uint8 mask, (H, W) float32 depth (0 = none) and (H, W, 3) uint8 solid-textured
    photo (sinusoids of ``TEXTURE_FREQ * texture_scale``)."""
    w, h = cam.image_size_wh
    ys, xs = np.mgrid[0:h, 0:w]
    d = pixel_rays(cam, xs.ravel(), ys.ravel())
    oc = cam.center - CENTRE
    a, b, c = (d * d).sum(1), 2 * d @ oc, oc @ oc - RADIUS_M**2
    disc = b * b - 4 * a * c
    hit = disc >= 0
    t = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0)
    X = cam.center + t[:, None] * d
    rgb = np.where(hit[:, None], 127.5 + TEXTURE_AMP * np.sin(X @ (texture_scale * TEXTURE_FREQ).T), 0)
    return ((hit * 255).reshape(h, w).astype(np.uint8), t.reshape(h, w).astype(np.float32),
            np.clip(rgb + 0.5, 0, 255).astype(np.uint8).reshape(h, w, 3))


def analytic_hull_depth(cam: CameraModel, voters: dict[str, CameraModel], xs, ys, k: int = 0) -> np.ndarray:
    """Depth of the first point along each pixel's ray inside all but k of the voters' sphere cones
    (the exact visual hull of exact masks), to 0.25 mm (a 5 mm search, then 0.25 mm steps
    behind the last point found outside); 0 where none."""
    d = pixel_rays(cam, xs, ys)

    def inside(ts: np.ndarray) -> np.ndarray:  # ts (N, S) -> (N, S) bool
        X = cam.center + ts[:, :, None] * d[:, None, :]
        outside = np.zeros(ts.shape, int)
        for v in voters.values():
            axis = CENTRE - v.center
            dist = np.linalg.norm(axis)
            rel = X - v.center
            cos_pt = (rel @ axis) / (np.linalg.norm(rel, axis=-1) * dist)
            outside += cos_pt < np.cos(np.arcsin(RADIUS_M / dist))
        return outside <= k

    dist_c = np.linalg.norm(cam.center - CENTRE)
    coarse = np.arange(dist_c - 2 * RADIUS_M, dist_c + RADIUS_M, 5e-3)
    hit = inside(np.broadcast_to(coarse, (len(d), len(coarse))))
    t0 = coarse[np.maximum(np.argmax(hit, axis=1) - 1, 0)]
    fine = t0[:, None] + np.arange(0, 5.25e-3, 2.5e-4)[None, :]
    hit_f = inside(fine)
    t = fine[np.arange(len(d)), np.argmax(hit_f, axis=1)]
    return np.where(hit.any(axis=1), t, 0.0)


def interior_pixels(mask: np.ndarray, margin_px: int, every: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """Pixels at least ``margin_px`` inside the mask (subsampled): a grazing ray's depth is ill-conditioned."""
    import cv2

    inner = cv2.erode(mask, np.ones((2 * margin_px + 1,) * 2, np.uint8)) > 0
    ys, xs = np.nonzero(inner)
    return xs[::every], ys[::every]


@pytest.fixture(scope="module")
def scene8():
    cams = ring(8)
    views = {c: sphere_view(cam) for c, cam in cams.items()}
    masks = {c: v[0] for c, v in views.items()}
    return cams, views, masks


# --- rasteriser --------------------------------------------------------------------------------

def test_rasterize_square_has_no_cracks_and_nearest_wins():
    px = np.array([[10.3, 10.7], [50.2, 10.1], [10.6, 40.9], [50.8, 40.4]])
    tris = np.array([[0, 1, 2], [1, 3, 2]])
    r = rasterize(px, np.full(4, 2.0), tris, (64, 48))
    # the pixel centres inside the quad (edges are straight between the corners): all drawn, once
    ys, xs = np.nonzero(r.hit)
    assert r.hit[11:40, 11:50].all() and not r.hit[:10].any() and not r.hit[:, :10].any()
    assert np.allclose(r.depth[r.hit], 2.0)
    # a nearer triangle over part of it wins the z-test there and only there
    px2 = np.vstack([px, [[20, 15], [30, 15], [20, 30]]])
    r2 = rasterize(px2, np.r_[np.full(4, 2.0), np.full(3, 1.0)], np.vstack([tris, [[4, 5, 6]]]), (64, 48))
    assert r2.triangle[20, 22] == 2 and r2.depth[20, 22] == pytest.approx(1.0)
    assert r2.triangle[35, 45] in (0, 1) and r2.depth[35, 45] == pytest.approx(2.0)


def test_convention_rasterize_interpolates_depth_and_attributes_perspective_correctly():
    """A tilted plane's corners drawn in a pinhole camera: every pixel's depth is the plane's
    along its ray, and an attribute linear on the plane (its world x) is exact, not screen-linear."""
    cam = CameraModel("c", (80, 60), [[70, 0, 40], [0, 70, 30], [0, 0, 1]])
    quad = np.array([[-1.0, -0.8, 2.0], [1.0, -0.8, 4.0], [-1.0, 0.8, 2.0], [1.0, 0.8, 4.0]])
    uv, z = cam.project(quad)
    r = rasterize(uv, z, np.array([[0, 1, 2], [1, 3, 2]]), cam.image_size_wh, attrs=quad[:, :1])
    ys, xs = np.nonzero(r.hit)
    d = pixel_rays(cam, xs, ys)  # camera = world here; plane z = 3 + x
    t = 3.0 / (d[:, 2] - d[:, 0])
    assert np.abs(r.depth[ys, xs] - t).max() < 1e-4
    assert np.abs(r.attrs[ys, xs, 0] - t * d[:, 0]).max() < 1e-4


def test_the_facing_half_of_a_closed_mesh_draws_its_nearest_surface_in_either_winding(scene8):
    """``facing`` keeps about half the hull's triangles and they give the whole mesh's depth and
    silhouette; reversing the winding changes nothing (the sense is read off the signed volume)."""
    cams, _, masks = scene8
    hull = visual_hull(cams, masks)
    for c in ("c0", "c3"):
        cam = cams[c]
        uv, z = cam.project(hull.vertices)
        for tris in (hull.triangles, np.ascontiguousarray(hull.triangles[:, ::-1])):
            full = rasterize(uv, z, tris, cam.image_size_wh)
            front = facing(hull.vertices, tris, cam.center)
            assert 0.3 < len(front) / len(tris) < 0.7
            half = rasterize(uv, z, front, cam.image_size_wh)
            assert np.array_equal(half.hit, full.hit) and np.array_equal(half.depth, full.depth)
        front = {tuple(t) for t in facing(hull.vertices, hull.triangles, cam.center)}
        back = np.array([t for t in hull.triangles if tuple(t) not in front])
        behind = rasterize(uv, z, back, cam.image_size_wh)  # the far side of the sphere
        assert np.median(behind.depth[full.hit & behind.hit] - full.depth[full.hit & behind.hit]) > 0.5 * RADIUS_M


# --- hull -----------------------------------------------------------------------------------------

def test_subject_box_contains_the_sphere_and_is_sized_to_it(scene8):
    cams, _, masks = scene8
    lo, hi = subject_box(cams, masks)
    assert np.all(lo < CENTRE - RADIUS_M) and np.all(hi > CENTRE + RADIUS_M)
    assert np.all(hi - lo < 4 * RADIUS_M), "the box is sized to the subject, not to the rig"


def test_hull_depth_matches_the_exact_visual_hull_within_a_voxel(scene8):
    cams, views, masks = scene8
    hull = visual_hull(cams, masks, voxels=80, k=0, tolerance_px=0.0)
    assert hull.issues == () and hull.k == 0 and len(hull.triangles) > 1000
    for c in ("c0", "c3"):
        d = hull_depth(hull, cams[c])
        xs, ys = interior_pixels(masks[c], margin_px=10)
        ref = analytic_hull_depth(cams[c], cams, xs, ys)
        assert np.all(ref > 0) and np.all(d[ys, xs] > 0)
        err = np.abs(d[ys, xs] - ref)
        # the masks' half-pixel quantisation at 3 m is 3 mm, a third of the 16 mm voxel
        assert err.max() < hull.grid.voxel_m, f"{c}: max error {err.max() * 1000:.1f} mm"
        # the hull contains the sphere: never behind its surface by more than a voxel
        assert np.all(d[ys, xs] <= views[c][1][ys, xs] + hull.grid.voxel_m)


def test_one_corrupted_mask_is_reported_and_the_k1_hull_stays_right(scene8):
    cams, _, masks = scene8
    bad = dict(masks)
    bad["c5"] = np.zeros_like(masks["c5"])  # a mask of something else: a disc in a corner, clear of the sphere
    bad["c5"][np.hypot(*np.mgrid[-50:250, -50:350]) < 40] = 255
    hull = visual_hull(cams, bad, voxels=80, tolerance_px=0.0)
    assert hull.k == 1  # 8 cameras: one bad mask tolerated
    assert [(i.camera, i.reason) for i in hull.issues] == [("c5", "inconsistent")]
    assert "c5" not in hull.cameras
    # carved with the bad mask and k=1, not checked: the bad camera's vote is outvoted
    robust = visual_hull(cams, bad, voxels=80, k=1, tolerance_px=0.0, check_consistency=False)
    good = {c: cam for c, cam in cams.items() if c != "c5"}
    for c in ("c0", "c2"):
        xs, ys = interior_pixels(masks[c], margin_px=10)
        ref = analytic_hull_depth(cams[c], good, xs, ys, k=0)
        d = hull_depth(robust, cams[c])[ys, xs]
        assert np.abs(d - ref).max() < robust.grid.voxel_m
    # and with k=0 the same bad mask carves the sphere away: the tolerance is what saves it
    fragile = visual_hull(cams, bad, voxels=80, k=0, tolerance_px=0.0, check_consistency=False)
    assert fragile.occupancy.sum() < 0.2 * robust.occupancy.sum()


def test_empty_and_full_masks_are_reported_and_left_out(scene8):
    cams, _, masks = scene8
    m = dict(masks)
    m["c1"] = np.zeros_like(masks["c1"])
    m["c2"] = np.full_like(masks["c2"], 255)
    usable, issues = screen_masks(cams, m)
    assert [(i.camera, i.reason) for i in issues] == [("c1", "empty_mask"), ("c2", "full_mask")]
    assert "c1" not in usable and "c2" not in usable and len(usable) == 6
    hull = visual_hull(cams, m, voxels=48)
    assert {"c1", "c2"}.isdisjoint(hull.cameras) and hull.occupancy.any()
    assert {(i.camera, i.reason) for i in hull.issues} >= {("c1", "empty_mask"), ("c2", "full_mask")}


def test_a_subject_cut_by_the_given_box_is_reported(scene8):
    cams, _, masks = scene8
    cut = visual_hull(cams, masks, box=(CENTRE - 0.3, CENTRE + 0.3), voxels=32)
    assert [(i.camera, i.reason) for i in cut.issues] == [("*", "outside_box")]
    whole = visual_hull(cams, masks, box=(CENTRE - 0.7, CENTRE + 0.7), voxels=32)
    assert whole.issues == ()


def balls_mask(cam: CameraModel, balls: list[tuple[np.ndarray, float]]) -> np.ndarray:
    """(H, W) uint8 0/255 exact silhouette of a union of balls (centre, radius)."""
    w, h = cam.image_size_wh
    ys, xs = np.mgrid[0:h, 0:w]
    d = pixel_rays(cam, xs.ravel(), ys.ravel())
    hit = np.zeros(len(d), bool)
    for centre, r in balls:
        oc = cam.center - centre
        a, b, c = (d * d).sum(1), 2 * d @ oc, oc @ oc - r**2
        hit |= b * b - 4 * a * c >= 0
    return (hit * 255).reshape(h, w).astype(np.uint8)


def test_four_cameras_a_far_crossing_of_cones_is_dropped_and_the_box_fits_the_subject():
    """Four cameras 90 degrees apart (Pose2Sim's rig): a second blob in every mask, consistent
    with a point 1.4 m from the subject, survives the carve as a separate part. It is dropped
    (farther than PHANTOM_GAP_VOXELS from the largest part) and the box, and so the voxel, is
    sized to the subject; without that the box holds both and the voxel is 4x coarser."""
    cams = ring(4, elevations_deg=(10.0, -10.0))
    stray = CENTRE + np.array([1.0, 0.1, 1.0])
    masks = {c: balls_mask(cam, [(CENTRE, RADIUS_M), (stray, 0.12)]) for c, cam in cams.items()}
    lo, hi = subject_box(cams, masks, k=0)
    assert np.all(lo < CENTRE - RADIUS_M) and np.all(hi > CENTRE + RADIUS_M)
    assert np.all(hi - lo < 4 * RADIUS_M), "the box is sized to the subject (6.6 m with the stray)"
    assert np.any(hi < stray), "the stray crossing is outside the box"
    hull = visual_hull(cams, masks, voxels=64, k=0, check_consistency=False)
    assert hull.grid.voxel_m < 4 * RADIUS_M / 63
    # one part, and the sphere's own silhouette is all covered
    from scipy import ndimage

    assert ndimage.label(hull.occupancy, structure=np.ones((3, 3, 3)))[1] == 1
    alone = {c: balls_mask(cam, [(CENTRE, RADIUS_M)]) for c, cam in cams.items()}
    for c, cam in cams.items():
        on = alone[c] > 0
        assert ((hull_depth(hull, cam) > 0) & on).sum() > 0.97 * on.sum()


def test_four_cameras_the_hull_slices_are_rounded_and_a_view_between_them_sees_the_subject_s_width():
    """Four cameras 90 degrees apart carve a sphere into a rounded box; a view half-way between
    two of them sees its diagonal (the silhouette 18 % too large, IoU 0.85 with the sphere's:
    in a real rig each camera's texture on its own face, the person twice). With the slices
    rounded to ellipses (``round_slices``) it sees the sphere's disc (measured: area 1.03x, IoU
    0.975) and every camera's silhouette is still covered whole."""
    cams = ring(4, elevations_deg=(10.0, -10.0))
    masks = {c: balls_mask(cam, [(CENTRE, RADIUS_M)]) for c, cam in cams.items()}
    between = ring(8, elevations_deg=(0.0,))["c1"]  # 45 degrees from c0 and c1
    disc = balls_mask(between, [(CENTRE, RADIUS_M)]) > 0
    hull = visual_hull(cams, masks, voxels=64, k=0, check_consistency=False)
    for c, cam in cams.items():
        on = masks[c] > 0
        assert ((hull_depth(hull, cam) > 0) & on).sum() > 0.99 * on.sum(), c
    sil = hull_depth(hull, between) > 0
    assert sil.sum() < 1.06 * disc.sum()
    assert (sil & disc).sum() > 0.95 * (sil | disc).sum()


def rod_mask(cam: CameraModel, a: np.ndarray, b: np.ndarray, radius_m: float) -> np.ndarray:
    """(H, W) uint8 0/255 silhouette of a thin rod (the segment a-b, radius ``radius_m``; the
    segment sampled every 0.5 % of its length, far finer than a pixel here)."""
    w, h = cam.image_size_wh
    ys, xs = np.mgrid[0:h, 0:w]
    d = pixel_rays(cam, xs.ravel(), ys.ravel())
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rel = (a[None] + np.linspace(0, 1, 200)[:, None] * (b - a)[None]) - cam.center  # (S, 3)
    dist2 = (rel**2).sum(-1)[None] - (d @ rel.T) ** 2  # squared distance of each ray to each sample
    return ((dist2.min(axis=1) <= radius_m**2).reshape(h, w) * 255).astype(np.uint8)


def test_a_thin_limb_the_coarse_box_cuts_is_carved_whole():
    """A 4 cm rod 0.6 m out of the sphere falls between the coarse voxels' centres of
    ``subject_box`` (k = 0), which ends short of its tip; the hull's main part then reaches the
    box's face, the box grows there and the hull holds the rod to its tip."""
    cams = ring(8)
    tip = CENTRE + np.array([1.1, 0.0, 0.0])
    masks = {c: np.maximum(balls_mask(cam, [(CENTRE, RADIUS_M)]), rod_mask(cam, CENTRE, tip, 0.02))
             for c, cam in cams.items()}
    _, hi = subject_box(cams, masks, k=0)
    assert hi[0] < tip[0] - 0.1, "the coarse box cuts the rod (what this test is about)"
    hull = visual_hull(cams, masks, voxels=96, k=0, check_consistency=False)
    assert hull.issues == ()
    assert tip[0] - hull.grid.voxel_m < hull.vertices[:, 0].max() < tip[0] + 0.02 + hull.grid.voxel_m


def test_a_part_every_camera_sees_against_the_rest_is_a_phantom_and_a_needed_part_is_kept():
    """The voxels of a sphere's 4-camera hull with parts split off: its corners outside the sphere
    (which each camera sees inside the sphere's silhouette, i.e. only against the body: the
    phantoms of few cameras) and a hand beside it (which the cameras at its side see on the outer
    silhouette). With no distance limit, the corners are phantoms and the hand is kept."""
    cams = ring(4, elevations_deg=(10.0, -10.0))
    hand = CENTRE + np.array([0.75, 0.0, 0.0])
    masks = {c: balls_mask(cam, [(CENTRE, RADIUS_M), (hand, 0.12)]) for c, cam in cams.items()}
    grid = VoxelGrid.around(CENTRE - 1.0, CENTRE + 1.0, 81)
    occ = carve(grid, cams, masks, k=0) > 0
    r = np.linalg.norm(grid.centres().reshape(*grid.shape, 3) - CENTRE, axis=-1)
    occ &= ~((r > RADIUS_M + 0.03) & (r < RADIUS_M + 0.09))  # corners and hand split off the body
    from scipy import ndimage

    lab, n = ndimage.label(occ, structure=np.ones((3, 3, 3)))
    assert n >= 3, "the corners and the hand are parts of their own"
    at_hand = lab[tuple(np.round((hand - grid.origin) / grid.voxel_m).astype(int))]
    ghost, n_ghost = phantom_parts(occ, grid, cams, masks, gap_voxels=1000)
    assert n_ghost == n - 2, "every corner is a phantom, the body and the hand are not"
    assert not ghost[lab == at_hand].any() and not ghost[r < RADIUS_M].any()
    corners = occ & (r > RADIUS_M + 0.09) & (lab != at_hand)
    assert corners.any() and ghost[corners].all()


def test_no_valid_depth_is_a_named_issue(scene8):
    cams, views, masks = scene8
    hull = visual_hull(cams, masks, voxels=48)
    away = CameraModel("away", SIZE_WH, cams["c0"].K, np.zeros(5), *look_at_pose(CENTRE + [0, 0, -3.0], CENTRE + [0, 0, -6.0]))
    depths, confs, issues = hull_depths(hull, {**cams, "away": away}, masks, names=["c0", "away"])
    assert list(depths) == ["c0"] and list(confs) == ["c0"]
    assert [(i.camera, i.reason) for i in issues] == [("away", "no_depth")]
    c = confs["c0"]
    assert c.max() == pytest.approx(1.0) and np.all(c[depths["c0"] == 0] == 0)
    issue = prepare_depth_source(cams["c0"], views["c0"][2], np.zeros_like(views["c0"][1]))
    assert isinstance(issue, CameraIssue) and (issue.camera, issue.reason) == ("c0", "no_depth")


def test_voxel_grid_covers_its_box():
    g = VoxelGrid.around(np.array([0, 0, 0.0]), np.array([1.0, 0.5, 0.25]), 11)
    assert g.voxel_m == pytest.approx(0.1) and g.shape == (11, 6, 4)
    c = g.centres()
    assert c.shape == (11 * 6 * 4, 3) and np.allclose(c[-1], [1.0, 0.5, 0.3])


# --- photo-consistency ---------------------------------------------------------------------------

def test_refine_depth_photo_pulls_a_wrong_depth_onto_the_textured_surface():
    """Neighbours 25 degrees apart (a 12 mm depth error moves a pixel by about 1.2 px), a texture
    of 13 px periods (a smooth one matches at every offset: NCC ignores a linear ramp's shift)."""
    cams = ring(3, elevations_deg=(0.0,), step_deg=25.0)
    views = {c: sphere_view(cam, texture_scale=8.0) for c, cam in cams.items()}
    _, true_d, img = views["c1"]
    start = np.where(true_d > 0, true_d + 0.012, 0).astype(np.float32)  # 12 mm behind the surface
    refined, conf = refine_depth_photo(start, cams["c1"], img, [(cams[c], views[c][2]) for c in ("c0", "c2")],
                                       offsets_m=np.linspace(-0.03, 0.01, 41))
    xs, ys = interior_pixels(views["c1"][0], margin_px=12, every=1)
    kept = conf[ys, xs] > 0
    assert kept.mean() > 0.95
    err = np.abs(refined[ys, xs] - true_d[ys, xs])
    assert np.median(np.abs(start[ys, xs] - true_d[ys, xs])) == pytest.approx(0.012, abs=1e-4)
    # 1 mm is a tenth of a pixel of parallax here; the sub-step parabola gets under that
    assert np.median(err[kept]) < 0.0005 and np.percentile(err[kept], 90) < 0.001
    assert np.all(refined[true_d == 0] == 0)


def test_deep_offsets_find_a_surface_past_the_sweep_only_where_they_move_a_window():
    """The surface 60 mm behind the start, past the near sweep (-10..+20 mm): deep offsets to
    +110 mm move the neighbours' samples by 8.1 px past its end (1 px per ~11 mm here, over the
    7 px window), so they are swept and find it; deep offsets to +60 mm move them by 3.7 px,
    under a window, and are left out (the result is the near sweep's alone)."""
    from viewsynth.planesweep import shift_px

    cams = ring(3, elevations_deg=(0.0,), step_deg=25.0)
    views = {c: sphere_view(cam, texture_scale=8.0) for c, cam in cams.items()}
    _, true_d, img = views["c1"]
    start = np.where(true_d > 0, true_d - 0.06, 0).astype(np.float32)
    nbrs = [(cams[c], views[c][2]) for c in ("c0", "c2")]
    near = np.linspace(-0.01, 0.02, 16)
    xs, ys = interior_pixels(views["c1"][0], margin_px=12, every=1)
    z_c = float(np.median(start[start > 0]))
    ray = pixel_rays(cams["c1"], np.array([200.0]), np.array([150.0]))  # camera z = 1
    uv, _ = cams["c0"].project(cams["c1"].center + np.array([[z_c], [z_c + 0.08]]) * ray, distort=False)
    assert shift_px(cams["c1"], cams["c0"], 200.0, 150.0, z_c, z_c + 0.08) == pytest.approx(
        float(np.hypot(*(uv[1] - uv[0]))), abs=1e-3)
    refined, conf = refine_depth_photo(start, cams["c1"], img, nbrs, offsets_m=near,
                                       deep_offsets_m=np.linspace(0.024, 0.11, 44))
    kept = conf[ys, xs] > 0
    assert kept.mean() > 0.9
    assert np.median(np.abs(refined[ys, xs] - true_d[ys, xs])[kept]) < 0.001
    alone = refine_depth_photo(start, cams["c1"], img, nbrs, offsets_m=near)
    short = refine_depth_photo(start, cams["c1"], img, nbrs, offsets_m=near, deep_offsets_m=np.linspace(0.024, 0.06, 19))
    assert np.array_equal(short[0], alone[0]) and np.array_equal(short[1], alone[1])
    assert np.median(np.abs(alone[0][ys, xs] - true_d[ys, xs])) > 0.03  # the near sweep alone cannot reach it


# --- rendering ------------------------------------------------------------------------------------

def test_depth_mesh_splits_at_a_depth_jump():
    cam = CameraModel("c", (64, 48), [[60, 0, 32], [0, 60, 24], [0, 0, 1]])
    d = np.full((48, 64), 2.0, np.float32)
    d[:, 32:] = 3.0  # a step: 1 m over 4 px at 2 m is far steeper than 6 x 4 px x 2 m / 60 px
    verts, px, tris = depth_mesh(d, cam, step_px=4)
    spans = px[tris][:, :, 0]
    assert not np.any((spans.min(axis=1) < 32) & (spans.max(axis=1) >= 32)), "a triangle bridges the step"
    # every other cell is kept: columns 0-28 (7 cells) | 32-63 (8), rows 0-44 and 44-47 (12)
    assert len(tris) == 2 * (7 + 8) * 12


def test_render_at_a_source_gives_back_its_photo():
    cams = ring(3, elevations_deg=(0.0,), step_deg=20.0)
    srcs = {}
    for c, cam in cams.items():
        mask, depth, img = sphere_view(cam)
        srcs[c] = prepare_depth_source(cam, img, depth, mask)
    out = render_depth_view(cams["c1"], srcs, n_blend=2, n_fill=0)
    mask, _, img = sphere_view(cams["c1"])
    assert out.blended[0] == "c1"
    inner = interior_pixels(mask, margin_px=3, every=1)
    assert psnr(out.rgb[inner[1], inner[0]], img[inner[1], inner[0]]) > 40


def test_render_between_two_sources_matches_the_true_view():
    """Sources at -10 and +10 degrees with their exact depth, the virtual camera at 0.

    The bound, from the geometry: the grid mesh (one vertex per 4 px on a sphere of r = 83 px)
    is a chord surface, at most ``s^2 / (8 r) = 0.024 px`` (1.5 mm at 3 m) inside the sphere,
    which the 10-degree baseline moves by ``1.5 mm x sin(10 deg) / 6 mm/px < 0.05 px`` in the
    virtual view; the texture's steepest slope is ``90 x 10 rad/m x 6 mm/px = 5.4`` grey levels
    per pixel, so the inside error is under 0.3 grey levels plus bilinear resampling of that
    smooth texture (curvature ``90 x (10 x 6e-3)^2 / 8 = 0.04``) and 8-bit rounding (0.29 rms):
    well above 40 dB inside. The whole frame adds the silhouette's edge: binary masks resampled
    bilinearly give up to half a pixel of edge error, about 2 x pi x 83 = 520 edge pixels of
    rms 70 over 120 000 px: 10 log10(255^2 x 120000 / (520 x 70^2)) = 30 dB.
    """
    cams = ring(3, elevations_deg=(0.0,), azimuth0_deg=-10.0, step_deg=10.0)
    virtual = cams.pop("c1")
    srcs = {}
    for c, cam in cams.items():
        mask, depth, img = sphere_view(cam)
        srcs[c] = prepare_depth_source(cam, img, depth, mask)
    out = render_depth_view(virtual, srcs, n_blend=2, n_fill=0)
    mask, _, truth = sphere_view(virtual)
    assert set(out.blended) == {"c0", "c2"}
    xs, ys = interior_pixels(mask, margin_px=2, every=1)
    inside = psnr(out.rgb[ys, xs], truth[ys, xs])
    whole = psnr(out.rgb, truth)
    assert inside > 40.0, f"inside the silhouette {inside:.2f} dB"
    assert whole > 30.0, f"whole frame {whole:.2f} dB"
    assert out.coverage[ys, xs].all()


def test_what_the_blended_sources_did_not_see_is_filled_from_the_next_one():
    """The two nearest sources have depth on the left half of their images only; the third, 25
    degrees away, has all of it and fills the right half (same error budget as above: exact
    depth, a chord error under 0.05 px at this baseline, so > 40 dB inside). At a source's own
    position, whose mesh covers all the view sees, no fill source is drawn at all."""
    cams = ring(4, elevations_deg=(0.0,), azimuth0_deg=-10.0, step_deg=10.0)
    cams["c3"] = ring(1, elevations_deg=(0.0,), azimuth0_deg=25.0)["c0"]
    cams["c3"].name = "c3"
    virtual = cams["c1"]
    full, half = {}, {}
    for c, cam in cams.items():
        mask, depth, img = sphere_view(cam)
        full[c] = prepare_depth_source(cam, img, depth, mask)
        cut = depth.copy()
        if c != "c3":
            cut[:, SIZE_WH[0] // 2:] = 0
        half[c] = prepare_depth_source(cam, img, cut, mask)
    assert render_depth_view(virtual, full, n_blend=2, n_fill=1).filled == ()
    del half["c1"]
    mask, _, truth = sphere_view(virtual)
    out = render_depth_view(virtual, half, n_blend=2, n_fill=1)
    assert set(out.blended) == {"c0", "c2"} and out.filled == ("c3",)
    xs, ys = interior_pixels(mask, margin_px=3, every=1)
    right = xs > SIZE_WH[0] // 2 + 10
    assert out.coverage[ys, xs].all()
    assert psnr(out.rgb[ys[right], xs[right]], truth[ys[right], xs[right]]) > 40.0
    assert psnr(render_depth_view(virtual, half, n_blend=2, n_fill=0).rgb[ys[right], xs[right]],
                truth[ys[right], xs[right]]) < 15.0, "without the fill the right half is background"


def test_close_tears_fills_a_split_gap_inside_the_subject_and_not_the_space_beside_it():
    """Two slabs at different depths seen by a source straight on; a virtual camera to the side
    sees a gap open between them where the source never looked (its mesh is split there). The
    gap is filled; the space to the left of the subject is not."""
    from viewsynth.depthrender import DepthRender, close_tears, prepare_depth_source

    cams = ring(8)
    src = cams["c0"]
    w, h = src.image_size_wh
    depth = np.zeros((h, w), np.float32)
    z0 = float(np.linalg.norm(src.center - CENTRE))
    depth[h // 4: 3 * h // 4, w // 3: w // 2] = z0 - 0.5  # near slab (a jump over max_slope x 4 px x z / f = 0.14)
    depth[h // 4: 3 * h // 4, w // 2: 2 * w // 3] = z0  # far slab, touching it in the source
    image = np.full((h, w, 3), 200, np.uint8)
    ds = prepare_depth_source(src, image, depth, step_px=4)
    assert len(ds.split_triangles) > 0  # the seam between the slabs
    # a rendered frame of the subject with a narrow vertical gap and empty space around it
    virtual = src
    alpha = (depth > 0).astype(np.float32)
    gap_x = slice(w // 2 - 2, w // 2 + 2)
    alpha[:, gap_x] = 0.0
    rgb = (image * alpha[..., None]).astype(np.uint8)
    def render():  # close_tears fills a frame's arrays in place
        return DepthRender(rgb.copy(), alpha.copy(), alpha > 0, ("c0",), ())

    fixed = close_tears(virtual, render(), {"c0": ds})
    rows = slice(h // 4 + 8, 3 * h // 4 - 8)
    assert (fixed.alpha[rows, gap_x] == 1.0).mean() > 0.9
    assert np.abs(fixed.rgb[rows, gap_x].astype(int) - 200).max() <= 2
    assert (fixed.alpha[:, : w // 3 - 4] == 0).all() and (fixed.alpha[: h // 4 - 4] == 0).all()
    # without split triangles under it, the same gap is a real one and stays
    plain = prepare_depth_source(src, image, np.where(depth > 0, z0, 0).astype(np.float32), step_px=4)
    assert len(plain.split_triangles) == 0
    assert (close_tears(virtual, render(), {"c0": plain}).alpha[rows, gap_x] == 0).all()


def test_a_mask_s_thin_part_the_hull_lost_is_drawn_and_a_stray_blob_or_a_thick_part_is_not():
    """A hull carved with k = 0 loses what one other camera's mask misses (the sim person's
    forearm): the depth map lacks a 10 px crescent at the sphere's left edge that the source's
    mask has. The crescent gets the hull's nearest depth (``mask_past_depth``) and, at the
    source's own position, is drawn and gives back the photo whatever that depth (> 40 dB, the
    same budget as the render at a source). A blob of the mask apart from the subject, and a
    piece past the hull thicker than ``PAST_MAX_HALF_WIDTH`` of the subject's height (the right
    half of the sphere: half-width about a quarter of it), stay undrawn; the extension's
    confidence is the floor (no hull there)."""
    import cv2

    from viewsynth.depthrender import PAST_MAX_HALF_WIDTH, mask_past_depth

    cams = ring(3, elevations_deg=(0.0,), step_deg=20.0)
    cam = cams["c1"]
    mask, depth, img = sphere_view(cam)
    w, h = cam.image_size_wh
    ys, xs = np.nonzero(mask)
    left = xs.min()
    crescent = (mask > 0) & (np.arange(w)[None, :] < left + 10)
    blob = np.zeros_like(mask)
    cv2.circle(blob, (20, 20), 8, 255, -1)  # segmented background, not touching the sphere
    cut = np.where(crescent, 0, depth).astype(np.float32)
    past = mask_past_depth(cut, np.maximum(mask, blob) / 255.0)
    assert past[crescent].all() and not past[blob > 0].any()
    assert not past[~crescent].any()

    src = prepare_depth_source(cam, img, cut, np.maximum(mask, blob))
    out = render_depth_view(cam, {"c1": src}, n_blend=1, n_fill=0)
    inner = crescent & (cv2.erode(mask, np.ones((5, 5), np.uint8)) > 0)  # off the silhouette's edge
    assert inner.sum() > 50
    assert out.coverage[inner].all()
    assert psnr(out.rgb[inner], img[inner]) > 40
    assert not out.coverage[blob > 0].any()
    vx, vy = src.vertex_px[:, 0].astype(int), src.vertex_px[:, 1].astype(int)
    deep = cv2.erode(crescent.view(np.uint8), np.ones((3, 3), np.uint8)).view(bool)  # past the rim's 3x3 dilation
    assert deep[vy, vx].sum() > 5 and np.allclose(src.vertex_conf[deep[vy, vx]], 1e-3)

    half = np.where(np.arange(w)[None, :] > xs.mean(), 0, depth).astype(np.float32)
    thick = (mask > 0) & (half == 0)
    assert cv2.distanceTransform(thick.view(np.uint8), cv2.DIST_L2, 5).max() > PAST_MAX_HALF_WIDTH * (np.ptp(ys) + 1)
    assert not mask_past_depth(half, mask / 255.0).any()


def test_a_piece_past_the_hull_that_two_cameras_round_see_as_background_is_dropped():
    """A bar on top of the sphere in the source's mask but not in its depth (past the hull): it
    gets the hull's nearest depth. Cameras 90 and 180 degrees round whose masks are the sphere
    alone see that guess off their subject (three misses): the bar is dropped, not drawn. Where
    two of them have it and one misses it (one segmentation missing a limb), it is kept and
    drawn; a camera 20 degrees away that misses it does not judge (``PAST_MIN_DEG``)."""
    cams = ring(4, elevations_deg=(0.0,))
    cams["near"] = ring(1, elevations_deg=(0.0,), azimuth0_deg=20.0)["c0"]
    src = cams["c0"]
    mask, depth, img = sphere_view(src)
    w, h = src.image_size_wh
    ys, xs = np.nonzero(mask)
    cx, top = int(round(xs.mean())), ys.min()
    bar = np.zeros_like(mask)
    bar[top - 25: top + 4, cx - 4: cx + 4] = 255  # 8 px wide, touching the sphere's top
    with_bar = np.maximum(mask, bar)
    on_bar = (bar > 0) & (mask == 0)
    assert on_bar.sum() > 150 and (depth[on_bar] == 0).all()
    on_bar[top - 8:] = False  # past the mesh's rim, grown 1.5 steps from the sphere's depth

    def others(lacking: tuple[str, ...]) -> dict:
        out = {}
        for c in ("c1", "c2", "c3", "near"):
            m = sphere_view(cams[c])[0]
            out[c] = (cams[c], m if c in lacking else np.full_like(m, 255))
        return out

    def drawn(oth) -> float:
        ds = prepare_depth_source(src, img, depth, with_bar, others=oth)
        return float(render_depth_view(src, {"c0": ds}, n_blend=1, n_fill=0).coverage[on_bar].mean())

    assert drawn(None) > 0.95  # mask_past_depth alone draws it
    assert drawn(others(("c1", "c2", "c3"))) < 0.05
    assert drawn(others(("c2", "near"))) > 0.95


def test_one_blended_source_covers_all_its_mesh_past_the_next_source_s_angle():
    """The wide rig blends one source: its weight must not fall to 0 where the angle to the
    virtual ray passes the next source's (``p_k``), or its near side is a hole a fill source may
    not cover. A view 22 degrees from c0 and 23 from c1: c0 alone (no fill) covers the sphere's
    interior as the view sees it but for the sliver c0 does not see."""
    cams = ring(2, elevations_deg=(0.0,), step_deg=45.0)
    virtual = ring(1, elevations_deg=(0.0,), azimuth0_deg=22.0)["c0"]
    srcs = {}
    for c, cam in cams.items():
        mask, depth, img = sphere_view(cam)
        srcs[c] = prepare_depth_source(cam, img, depth, mask)
    xs, ys = interior_pixels(sphere_view(virtual)[0], margin_px=3, every=1)
    out = render_depth_view(virtual, srcs, n_blend=1, n_fill=0)
    assert out.blended == ("c0",)
    assert out.coverage[ys, xs].mean() > 0.95  # measured 0.99; 0.64 with the weight cut at p_k


def test_a_piece_cut_off_at_a_depth_jump_is_joined_where_the_other_masks_hold_the_gap():
    """Two slabs side by side in a source, the right one 0.5 m nearer (its mesh split at the
    seam); a view 25 degrees round sees a gap open between them, wider than ``close_tears``'
    closing: two parts. The split triangles stretched across the seam (a sheet) lie in the gap;
    where two other cameras' masks hold it (the subject, seen round), the sheet joins the slabs
    into one part; where they see background there (the space between two legs), it does not."""
    from viewsynth.depthrender import close_tears
    from viewsynth.metrics import subject_parts

    cams = ring(8, elevations_deg=(0.0,))
    src = cams["c0"]
    w, h = src.image_size_wh
    z0 = float(np.linalg.norm(src.center - CENTRE))
    depth = np.zeros((h, w), np.float32)
    depth[h // 4: 3 * h // 4, w // 3: w // 2] = z0
    depth[h // 4: 3 * h // 4, w // 2: 2 * w // 3] = z0 - 0.5
    image = np.full((h, w, 3), 200, np.uint8)
    ds = prepare_depth_source(src, image, depth, (depth > 0).astype(np.uint8) * 255)
    virtual = ring(1, elevations_deg=(0.0,), azimuth0_deg=-25.0)["c0"]

    def parts(other_mask: np.ndarray, max_misses) -> int:
        others = {c: prepare_depth_source(cams[c], image, depth, other_mask) for c in ("c2", "c4")}
        r = render_depth_view(virtual, {"c0": ds}, n_blend=1, n_fill=0)
        return subject_parts(close_tears(virtual, r, {"c0": ds, **others}, max_misses=max_misses).alpha)["parts"]

    everywhere = np.full((h, w), 255, np.uint8)
    nowhere = np.zeros((h, w), np.uint8)
    nowhere[h // 4: 3 * h // 4, w // 3: w // 2] = 255  # a mask, but not where the gap's points land
    assert parts(everywhere, None) == 2  # the closing alone leaves the gap
    assert parts(everywhere, 1) == 1
    assert parts(nowhere, 1) == 2


def test_fill_nearest_on_the_reachable_box_is_the_whole_frame_transform():
    """``fill_nearest`` transforms only the box its radius (or ``where``) can reach: the same
    result as the whole frame's transform (the reference below), at the frame's edges too."""
    import cv2

    from viewsynth.depthrender import fill_nearest

    def whole_frame(depth, radius_px, where=None):
        valid = depth > 0
        dist, labels = cv2.distanceTransformWithLabels((~valid).astype(np.uint8), cv2.DIST_L2, 5,
                                                       labelType=cv2.DIST_LABEL_PIXEL)
        ys, xs = np.nonzero(valid)
        lut = np.zeros(labels.max() + 1, np.float32)
        lut[labels[ys, xs]] = depth[ys, xs]
        take = dist <= radius_px if where is None else (dist <= radius_px) & where
        out = np.where(take, lut[labels], 0).astype(np.float32)
        out[valid] = depth[valid]
        return out

    rng = np.random.default_rng(3)
    for i in range(120):
        depth = np.zeros((70, 90), np.float32)
        for _ in range(rng.integers(1, 4)):
            y, x = rng.integers(0, 70), rng.integers(0, 90)
            depth[max(0, y - 6):y + 6, max(0, x - 8):x + 8] = rng.uniform(1, 5)
        depth[rng.random(depth.shape) < 0.01] = rng.uniform(1, 5)
        where = (rng.random(depth.shape) < 0.3) if i % 3 == 1 else None
        if i % 3 == 2:  # a far piece past the depth, as prepare_depth_source's mask past the hull
            where = np.zeros(depth.shape, bool)
            where[rng.integers(0, 60):, :rng.integers(5, 30)] = True
        radius = [np.inf, 1.5, 6.0, 13.0][i % 4]
        assert np.array_equal(fill_nearest(depth, radius, where), whole_frame(depth, radius, where)), (i, radius)
    assert not fill_nearest(np.zeros((5, 5), np.float32), 3.0).any()


def test_a_hole_in_the_drawn_subject_is_filled_where_the_hull_is_solid_and_kept_where_the_cameras_see_through():
    """A plate facing c0 (the virtual view) drawn with a square hole 40 px across, wider than the
    tears' closing and with no split triangle under it (a view far from its source looks past the
    mesh there). Where the cameras round see the plate whole (their masks: the hull is solid
    there), the hole is filled with the subject's colour; where the plate really has that hole
    (every camera sees through it), it stays."""
    from viewsynth.depthrender import DepthRender, close_tears

    cams = ring(8, elevations_deg=(0.0,))
    src = cams["c0"]
    w, h = src.image_size_wh
    z0 = float(np.linalg.norm(src.center - CENTRE))
    plate = np.zeros((h, w), bool)
    plate[h // 4: 3 * h // 4, w // 4: 3 * w // 4] = True
    hole = np.zeros((h, w), bool)
    hole[h // 2 - 20: h // 2 + 20, w // 2 - 20: w // 2 + 20] = True
    image = np.full((h, w, 3), 200, np.uint8)

    def plate_mask(cam: CameraModel, with_hole: bool) -> np.ndarray:
        """The plate (at depth z0 in c0) as ``cam`` sees it: each pixel's ray met with its plane."""
        ys, xs = np.mgrid[0:h, 0:w]
        d = pixel_rays(cam, xs.ravel(), ys.ravel())
        n = src.R[2]  # the plane: n . X + t0_z = z0
        s = (z0 - src.t[2] - n @ cam.center) / (d @ n)
        uv, _ = src.project(cam.center + s[:, None] * d, distort=False)
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        ok = (s > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        on = np.zeros(len(u), bool)
        on[ok] = plate[v[ok], u[ok]] & ~(with_hole & hole[v[ok], u[ok]])
        return (on.reshape(h, w) * 255).astype(np.uint8)

    ds = prepare_depth_source(src, image, np.where(plate, z0, 0).astype(np.float32), step_px=4)
    assert len(ds.split_triangles) == 0
    alpha = (plate & ~hole).astype(np.float32)
    drawn = DepthRender((image * alpha[..., None]).astype(np.uint8), alpha, alpha > 0, ("c0",), ())

    def closed(with_hole: bool) -> DepthRender:
        # the cameras round (c2 and c6 see the plate edge on); their depth is not used, their masks are
        others = {c: prepare_depth_source(cams[c], image, (plate_mask(cams[c], with_hole) > 0).astype(np.float32),
                                          plate_mask(cams[c], with_hole)) for c in ("c1", "c3", "c5", "c7")}
        r = DepthRender(drawn.rgb.copy(), drawn.alpha.copy(), drawn.coverage.copy(), ("c0",), ())
        return close_tears(src, r, {"c0": ds, **others})

    solid = closed(with_hole=False)
    assert (solid.alpha[hole] == 1.0).mean() > 0.95
    assert np.abs(solid.rgb[hole].astype(int) - 200).max() <= 2
    assert (solid.alpha[~plate] == 0).all()
    assert (closed(with_hole=True).alpha[hole] == 0).all()


def test_a_source_s_mesh_seen_from_behind_is_not_drawn():
    """A source's mesh is the half of the sphere it saw; a view opposite it sees that half from
    behind (its triangles wind the other way there), the far side of a surface the view cannot
    see: culled, nothing is drawn (the hole is the hull's or another source's to fill); drawn,
    the far side's colour would cover the whole disc. A view 20 degrees round still sees its
    whole interior, and its back faces (the mesh's folds at the silhouette) are kept: only a
    source over 90 degrees round is culled."""
    from viewsynth.depthrender import facing_triangles, far_sources

    cams = ring(2, elevations_deg=(0.0,), step_deg=180.0)
    mask, depth, img = sphere_view(cams["c0"])
    ds = prepare_depth_source(cams["c0"], img, depth, mask)
    behind = cams["c1"]
    xs, ys = interior_pixels(sphere_view(behind)[0], margin_px=3, every=1)
    assert render_depth_view(behind, {"c0": ds}, n_blend=1, n_fill=0).coverage[ys, xs].mean() < 0.05
    uv, z = behind.project(ds.vertices, distort=False)
    assert len(facing_triangles(uv, z, ds.triangles)) < 0.05 * len(ds.triangles)
    near = ring(1, elevations_deg=(0.0,), azimuth0_deg=20.0)["c0"]
    assert far_sources(behind, {"c0": ds}, ["c0"]) == {"c0"} and far_sources(near, {"c0": ds}, ["c0"]) == set()
    xs, ys = interior_pixels(sphere_view(near)[0], margin_px=3, every=1)
    assert render_depth_view(near, {"c0": ds}, n_blend=1, n_fill=0).coverage[ys, xs].mean() > 0.85


def test_mask_misses_with_a_bound_decides_as_the_full_count(scene8):
    """``mask_misses(max_misses=k)`` stops looking at a point once it has more than k misses:
    whether a point has at most k misses (and which points two views see) is the full count's."""
    from viewsynth.depthrender import mask_misses

    cams, exact, _ = scene8
    rng = np.random.default_rng(5)
    pts = CENTRE + rng.uniform(-1.5 * RADIUS_M, 1.5 * RADIUS_M, (4000, 3))  # inside, outside and around the sphere
    views = [(cams[c], exact[c][0]) for c in cams]  # each camera's exact mask
    full_misses, full_seen = mask_misses(pts, views)
    assert 0 < (full_misses <= 1).sum() < len(pts) and full_misses.max() >= 3
    for k in (0, 1, 2):
        misses, seen = mask_misses(pts, views, max_misses=k)
        assert np.array_equal(misses <= k, full_misses <= k)
        keep = full_misses <= k  # counted to the end: the same counts
        assert np.array_equal(misses[keep], full_misses[keep]) and np.array_equal(seen[keep], full_seen[keep])
