"""The person subject (sim.gltf, sim.person, the person scene of sim.scene, its truth)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from sim import gltf
from sim.person import PERSON_GLB, WalkPath, load_person, person_vertices, walk_time_s, world_from_gltf
from sim.scene import SceneRenderer, arc_rig, default_scene
from sim.stopwatch import read_stopwatch, shown_ms

pytestmark = [pytest.mark.unit,
              pytest.mark.skipif(not PERSON_GLB.is_file(), reason=f"shared data {PERSON_GLB} is absent")]

T0_NS = 1_767_268_800 * 1_000_000_000 + 123_456_789


@pytest.fixture(scope="module")
def model():
    return load_person()


@pytest.fixture(scope="module")
def scene():
    return default_scene(0, subject="person")


@pytest.fixture(scope="module")
def cams(scene):
    return arc_rig(8, scene=scene)


@pytest.fixture(scope="module")
def r03(scene, cams):
    return SceneRenderer(scene, cams["cam03"])


def _mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def _projected_mesh_mask(cam, verts: np.ndarray, triangles: np.ndarray, scale: int = 1) -> np.ndarray:
    """(H, W) bool: pixels covered by a projected triangle (cv2.fillConvexPoly, 8 bits subpixel).

    ``scale`` > 1 draws at that many times the resolution and keeps pixels at least half covered.
    """
    uv, _ = cam.project(verts)
    w, h = cam.image_size_wh
    out = np.zeros((h * scale, w * scale), np.uint8)
    shift = 8
    polys = np.rint((uv[triangles] * scale + (scale - 1) / 2) * (1 << shift)).astype(np.int32)
    for p in polys:                                 # one by one: fillPoly would cancel overlaps
        cv2.fillConvexPoly(out, p, 255, lineType=cv2.LINE_8, shift=shift)
    if scale > 1:
        out = cv2.resize(out, (w, h), interpolation=cv2.INTER_AREA)
    return out >= 128


# --- glTF reading and skinning ------------------------------------------------------------

def test_rest_pose_skinning_gives_position_and_needs_the_mesh_node_inverse(model):
    """Every node at rest: skinned vertices = POSITION (1e-5 m); without inverse(global(mesh)) they are not."""
    glb = model.glb
    G = gltf.global_matrices(glb.nodes, gltf.local_matrices(glb.nodes))
    assert not np.allclose(G[model.mesh_node], np.eye(4))        # Z_UP and Armature rotate the mesh node
    for with_inverse in (True, False):
        jm = gltf.joint_matrices(G, model.mesh_node, list(model.skin_joints), model.inverse_bind, with_inverse)
        v = gltf.skin_vertices(model.positions, model.joints, model.weights, jm)
        err_m = np.abs(v - model.positions).max() * model.scale
        if with_inverse:
            assert err_m < 1e-5
        else:
            assert err_m > 0.1                                   # the wrong variant is far off
    assert model.positions.shape == (3273, 3) and model.triangles.shape == (4672, 3)
    assert len(model.skin_joints) == 19 and model.texture.shape[2] == 3


def test_animation_keys_and_slerp_between_keys(model):
    """At a key a joint's local transform is that key; between keys its rotation is scipy's Slerp."""
    from scipy.spatial.transform import Rotation, Slerp

    glb = model.glb
    rot = next(c for c in model.channels if c.path == "rotation" and c.node == model.skin_joints[3])
    tra = next(c for c in model.channels if c.path == "translation" and c.node == rot.node)
    k = 17
    t_key = float(rot.times_s[k])
    local = gltf.local_matrices(glb.nodes, gltf.sample_animation(list(model.channels), t_key))[rot.node]
    np.testing.assert_allclose(local[:3, :3], Rotation.from_quat(rot.values[k]).as_matrix() @ np.diag(
        gltf.sample_animation(list(model.channels), t_key)[rot.node]["scale"]), atol=1e-7)
    np.testing.assert_allclose(local[:3, 3], tra.values[k], atol=1e-7)
    # Between keys k and k + 1: the rotation (scale is 1 within 2e-7 here) is scipy's Slerp.
    t_mid = t_key + 0.3 * float(rot.times_s[k + 1] - rot.times_s[k])
    q = gltf.sample_animation(list(model.channels), t_mid)[rot.node]["rotation"]
    ref = Slerp(rot.times_s[k:k + 2], Rotation.from_quat(rot.values[k:k + 2]))(t_mid)
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), ref.as_matrix(), atol=1e-9)
    lerp = (1 - 0.3) * tra.values[k] + 0.3 * tra.values[k + 1]
    np.testing.assert_allclose(gltf.sample_animation(list(model.channels), t_mid)[rot.node]["translation"], lerp, atol=1e-7)
    # A big rotation step shows slerp is not a normalised lerp.
    q0, q1 = np.array([0, 0, 0, 1.0]), Rotation.from_euler("z", 170, degrees=True).as_quat()
    half = gltf.slerp(q0, q1, 0.25)
    np.testing.assert_allclose(Rotation.from_quat(half).as_euler("xyz", degrees=True), [0, 0, 42.5], atol=1e-9)


def test_step_and_cubicspline_channels():
    times = np.array([0.0, 1.0, 3.0])
    step = gltf.Channel(0, "translation", times, np.array([[0, 0, 0], [1, 2, 3], [4, 4, 4.0]]), "STEP")
    np.testing.assert_allclose(step.sample(0.99), [0, 0, 0])
    np.testing.assert_allclose(step.sample(2.5), [1, 2, 3])
    # CUBICSPLINE: (in-tangent, value, out-tangent) per key; zero tangents give smoothstep.
    vals = np.zeros((9, 3))
    vals[1], vals[4], vals[7] = [0, 0, 0], [1, 1, 1], [3, 3, 3]
    cub = gltf.Channel(0, "translation", times, vals, "CUBICSPLINE")
    np.testing.assert_allclose(cub.sample(1.0), [1, 1, 1])
    np.testing.assert_allclose(cub.sample(0.5), [0.5] * 3)
    np.testing.assert_allclose(cub.sample(2.0), [2.0] * 3)       # midpoint of 1 -> 3, zero tangents
    vals[5] = [2, 0, 0]                                           # out-tangent of key 1: slope 2 per s
    u = 0.1 / 2.0
    expected = (2 * u**3 - 3 * u**2 + 1) * 1 + (u**3 - 2 * u**2 + u) * 2.0 * 2 + (-2 * u**3 + 3 * u**2) * 3
    assert gltf.Channel(0, "translation", times, vals, "CUBICSPLINE").sample(1.1)[0] == pytest.approx(expected)


def test_accessor_interleaved_normalized_and_mat4():
    """byteStride (interleaved), normalized integers and column-major MAT4 are decoded as glTF says."""
    n = 3
    rec = np.zeros(n, dtype=[("p", "<f4", 3), ("c", "u1", 4)])       # 16-byte stride
    rec["p"] = np.arange(9, dtype=np.float32).reshape(3, 3)
    rec["c"] = [[0, 255, 51, 102]] * n
    mat = np.arange(16, dtype="<f4").reshape(4, 4)                   # a row-major 4 x 4
    binary = rec.tobytes() + mat.T.copy().tobytes()                  # stored column-major
    doc = {"bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": rec.nbytes, "byteStride": 16},
                           {"buffer": 0, "byteOffset": rec.nbytes, "byteLength": 64}],
           "accessors": [{"bufferView": 0, "byteOffset": 0, "componentType": 5126, "count": n, "type": "VEC3"},
                         {"bufferView": 0, "byteOffset": 12, "componentType": 5121, "normalized": True,
                          "count": n, "type": "VEC4"},
                         {"bufferView": 1, "componentType": 5126, "count": 1, "type": "MAT4"}]}
    glb = gltf.Glb(doc, binary)
    np.testing.assert_array_equal(gltf.read_accessor(glb, 0), rec["p"])
    np.testing.assert_allclose(gltf.read_accessor(glb, 1), [[0, 1, 0.2, 0.4]] * n, atol=1e-7)
    np.testing.assert_array_equal(gltf.read_accessor(glb, 2)[0], mat)


# --- the walk ---------------------------------------------------------------------------

def _planted_slide_mps(model, distance_m) -> float:
    """Median world-frame horizontal speed of the lowest vertices over 40 phases of the front run (m/s)."""
    path, dt_s = WalkPath(), 0.004
    out = []

    def verts(t):
        point, heading = path.at(distance_m(t))
        M = world_from_gltf(point, heading, model.scale)
        return model.posed_gltf(t) @ M[:3, :3].T + M[:3, 3]

    for k in range(40):                                       # walk times 0 .. 1.09 s: the straight front run
        a, b = verts(0.028 * k), verts(0.028 * k + dt_s)
        low = a[:, 1] >= a[:, 1].max() - 0.01                # y down: the lowest vertices
        v = (b[low] - a[low]) / dt_s
        out.append(np.median(np.hypot(v[:, 0], v[:, 2])))
    return float(np.median(out))


def test_walk_feet_do_not_slide_and_figure_is_175_tall(model):
    """The planted foot barely moves on the floor; walking in place or at a constant speed it slides."""
    assert 0.6 < model.ground_speed_mps < 1.4                        # a walk, m/s
    assert 1.70 < model.stride_m < 1.6 * 1.4                          # per 2 s cycle (two steps)
    assert 2 * WalkPath().half_length_m > model.walk_distance_m(1.1)      # the samples stay on the straight run
    ours = _planted_slide_mps(model, model.walk_distance_m)
    in_place = _planted_slide_mps(model, lambda t: 0.0)
    constant = _planted_slide_mps(model, lambda t: t * model.ground_speed_mps)
    assert ours < 0.15 * in_place and ours < 0.5 * constant, (ours, in_place, constant)
    for k in range(10):                                              # the path's distance never goes back
        assert model.walk_distance_m(0.2 * k + 0.2) > model.walk_distance_m(0.2 * k)
    rest = model.posed_gltf(0.0)
    root = np.array([person_vertices(T0_NS + k * 100_000_000).mean(axis=0) for k in range(10)])
    assert np.linalg.norm(root[-1] - root[0]) > 0.5                   # it walks: ~0.8 m in 0.9 s
    assert model.scale * (rest[:, 1].max() - rest[:, 1].min()) == pytest.approx(1.65, abs=0.12)  # bent knees
    assert model.scale * model.rest_height == pytest.approx(1.75)


def test_path_is_continuous_and_closed():
    path = WalkPath()
    s = np.linspace(0, path.length_m, 2001)
    pts = np.array([path.at(x)[0] for x in s])
    heads = np.array([path.at(x)[1] for x in s])
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    np.testing.assert_allclose(step, path.length_m / 2000, rtol=1e-3)         # unit speed, no jump
    np.testing.assert_allclose(pts[0], pts[-1], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(heads, axis=1), 1.0)
    fd = np.diff(pts, axis=0) / step[:, None]
    assert np.all(np.einsum("ij,ij->i", fd, heads[:-1]) > 0.99)               # heading = direction of travel


def test_pose_depends_on_true_time_only_and_motion_speed_shows_15_ms(scene, cams):
    """Same instant, any camera: the same pose; 15 ms later at motion_speed 4 the picture changes visibly."""
    a = SceneRenderer(scene, cams["cam01"]).subject_vertices(T0_NS)
    b = SceneRenderer(scene, cams["cam06"]).subject_vertices(T0_NS)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        SceneRenderer(scene, cams["cam01"]).subject_mask()               # the person's truth needs its instant
    assert walk_time_s(T0_NS, 4.0) == pytest.approx(4.0 * walk_time_s(T0_NS, 1.0), rel=1e-15)
    assert walk_time_s(T0_NS + 1_000, 1.0) - walk_time_s(T0_NS, 1.0) == pytest.approx(1e-6, abs=3e-7)  # float64 at 1.8e9 s
    fast = default_scene(0, subject="person", motion_speed=4.0)
    r = SceneRenderer(fast, cams["cam03"])
    m0, m1 = r.subject_mask(T0_NS) > 127, r.subject_mask(T0_NS + 15_000_000) > 127
    i0, i1 = r.render(T0_NS), r.render(T0_NS + 15_000_000)
    moved = np.abs(r.subject_vertices(T0_NS + 15_000_000) - r.subject_vertices(T0_NS)).max()
    assert moved > 0.05                                              # metres: a limb moves > 5 cm
    assert _mask_iou(m0, m1) < 0.9
    assert (np.abs(i0.astype(int) - i1.astype(int)).max(axis=2) > 40).sum() > 2000   # pixels that changed
    slow = SceneRenderer(scene, cams["cam03"])
    assert _mask_iou(slow.subject_mask(T0_NS) > 127, slow.subject_mask(T0_NS + 15_000_000) > 127) > _mask_iou(m0, m1)


# --- rendering and truth ----------------------------------------------------------------

def test_rasterizer_row_spans_miss_no_subsample():
    """rasterize_mesh enumerates per-row spans, not bounding boxes: on random triangles (slivers,
    edges nearly along the rows, both windings) it covers exactly the subsamples whose edge
    functions, computed as over the whole box, are all >= 0, with the same nearest depth."""
    from sim.person import rasterize_mesh
    from viewsynth.camera import CameraModel

    rng = np.random.default_rng(7)
    w, h, s = 48, 36, 2
    K = np.array([[40.0, 0, (w - 1) / 2], [0, 40.0, (h - 1) / 2], [0, 0, 1]])
    cam = CameraModel("t", (w, h), K, np.zeros(5), np.eye(3), np.zeros(3))
    n = 150
    centre = np.column_stack([rng.uniform(-0.7, 0.7, n), rng.uniform(-0.5, 0.5, n), rng.uniform(1.5, 3.0, n)])
    offs = rng.normal(0, 0.15, (n, 3, 3))
    offs[: n // 3, :, 1] *= 1e-4                                   # edges nearly along the rows
    offs[n // 3: n // 2, 2] = offs[n // 3: n // 2, 1] * 1.001      # slivers
    verts = (centre[:, None, :] + offs).reshape(-1, 3)
    tris = np.arange(3 * n).reshape(n, 3)
    tex = rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)
    r = rasterize_mesh(cam, verts, tris, rng.random((3 * n, 2)), tex, (0, 0, w, h), s, cull_back_faces=False)
    # Brute force over every subsample of the box, the rasteriser's formulas.
    px, z = cam.project(verts)
    gx, gy = s * px[:, 0] + (s - 1) / 2.0, s * px[:, 1] + (s - 1) / 2.0
    qy, qx = (a.astype(np.float64) for a in np.mgrid[0:h * s, 0:w * s])
    nearest = np.zeros((h * s, w * s))
    for a, b, c in tris:
        area = (gx[b] - gx[a]) * (gy[c] - gy[a]) - (gy[b] - gy[a]) * (gx[c] - gx[a])
        if abs(area) <= 1e-12:
            continue
        inv = 1.0 / area
        Ab, Bb, Ac, Bc = (gy[c] - gy[a]) * inv, -(gx[c] - gx[a]) * inv, -(gy[b] - gy[a]) * inv, (gx[b] - gx[a]) * inv
        Cb, Cc = -(Ab * gx[a] + Bb * gy[a]), -(Ac * gx[a] + Bc * gy[a])
        lb, lc = Ab * qx + Bb * qy + Cb, Ac * qx + Bc * qy + Cc
        la = 1.0 - lb - lc
        ins = (la >= -1e-9) & (lb >= -1e-9) & (lc >= -1e-9)
        nearest = np.where(ins, np.maximum(nearest, la / z[a] + lb / z[b] + lc / z[c]), nearest)
    assert r.hit.sum() > 500
    np.testing.assert_array_equal(r.hit, nearest > 0)
    np.testing.assert_array_equal(r.depth_m[r.hit], (1.0 / nearest[r.hit]).astype(np.float32))


def test_rendered_mask_matches_projected_mesh(r03, model):
    for t in (T0_NS, T0_NS + 1_700_000_000):
        mask = r03.subject_mask(t)
        ref = _projected_mesh_mask(r03.camera, r03.subject_vertices(t), model.triangles, scale=4)
        assert _mask_iou(mask >= 128, ref) > 0.98
        # The figure is where the render differs from the subject-free background.
        diff = np.abs(r03.render(t).astype(int) - r03.background(t).astype(int)).max(axis=2) > 30
        assert (diff & ~ref).sum() < 0.02 * ref.sum()
        edge = (mask > 0) & (mask < 255)
        assert edge.sum() > 0.1 * np.sqrt(ref.sum())                 # anti-aliased outline


def test_depth_truth_is_the_mesh_depth(r03, model):
    """Depth at full-coverage pixels = the nearest ray-triangle hit (Moller-Trumbore); elsewhere the wall."""
    t = T0_NS + 600_000_000
    depth, mask = r03.depth(t), r03.subject_mask(t)
    verts = r03.subject_vertices(t)
    cam = r03.camera
    ys, xs = np.nonzero(mask == 255)
    pick = np.random.default_rng(1).choice(len(xs), 150, replace=False)
    tri = verts[model.triangles]                                     # (T, 3, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    for i in pick:
        d_cam = np.linalg.inv(cam.K) @ [xs[i], ys[i], 1.0]
        d = cam.R.T @ d_cam                                          # camera z of d is 1
        p = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, p)
        s = cam.center - tri[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.einsum("ij,ij->i", s, p) / det
            q = np.cross(s, e1)
            v = (q @ d) / det
            lam = np.einsum("ij,ij->i", e2, q) / det
        ok = (u >= 0) & (v >= 0) & (u + v <= 1) & (lam > 0)
        assert ok.any()
        assert depth[ys[i], xs[i]] == pytest.approx(lam[ok].min(), abs=1e-4)
    wall = mask == 0
    assert depth[mask == 255].max() < 4.0 < depth[wall].min()       # the figure is 2.2-3.8 m away, the wall >= 4.4 m


def test_stopwatch_reads_in_every_view_while_the_figure_walks(scene, cams, model):
    """A whole lap: the figure (its 1-sample mask) never meets the display and stays in the frame; renders read."""
    lap_s = WalkPath().length_m / model.ground_speed_mps
    coarse = {n: SceneRenderer(scene, c, supersample=1) for n, c in cams.items()}
    for k in range(30):
        t = T0_NS + int(k * lap_s / 30 * 1e9)
        for name, r in coarse.items():
            cov = r.subject_mask(t) > 0
            quad = np.zeros_like(cov, np.uint8)
            cv2.fillConvexPoly(quad, np.rint(r.stopwatch_quad()).astype(np.int32), 1)
            quad = cv2.dilate(quad, np.ones((5, 5), np.uint8)) > 0
            assert not (cov & quad).any(), f"{name} at step {k}: the figure hides the stopwatch"
            ys, xs = np.nonzero(cov)
            h, w = cov.shape
            assert xs.min() > 2 and ys.min() > 2 and xs.max() < w - 3 and ys.max() < h - 3, f"{name} at {k}: out of frame"
    renderers = {n: SceneRenderer(scene, c) for n, c in cams.items()}
    for k in (0, 11, 20):
        t = T0_NS + int(k * lap_s / 30 * 1e9)
        for name, r in renderers.items():
            assert read_stopwatch(r.render(t), r.stopwatch_quad()) == shown_ms(t), f"{name} at step {k}"


def test_cylinder_scene_is_unchanged():
    sc = default_scene(0)
    assert sc.subject == "cylinder" and sc.motion_speed == 1.0
    assert sc.stopwatch_rect_m == (-1.20, -1.45, 1.20, -1.00)
    r = SceneRenderer(sc, arc_rig(8, scene=sc)["cam03"])
    assert r.subject_vertices(T0_NS) is None
    np.testing.assert_array_equal(r.subject_mask(T0_NS), r.subject_mask())
    z = r.depth()
    # The centre ray meets the cylinder 0.3 m short of the axis, 2.7 of the 3 m horizontal run.
    assert z[300, 400] == pytest.approx(0.9 * np.hypot(3.0, 0.8), abs=0.01)
    with pytest.raises(ValueError):
        default_scene(0, subject="dog")


def test_truth_of_a_person_shot_and_from_frames(tmp_path, model):
    """make_sim_shot(subject='person') writes mask, depth, background and the posed mesh per camera;
    sim.rigtruth renders the same world from the frames' extra.sim."""
    from sim.rigtruth import write_truth_from_frames
    from sim.shot import make_sim_shot
    from sim.truth import load_truth, read_mesh_ply

    offsets = {"cam00": 0, "cam01": 40_000_000}
    make_sim_shot(tmp_path / "shot", n_cameras=2, image_size_wh=(400, 300), subject="person", motion_speed=2.0,
                  capture_offsets_ns=offsets, time_ns=T0_NS)
    truth = load_truth(tmp_path / "shot")
    assert truth["subject"] == "person" and truth["scene"]["motion_speed"] == 2.0
    assert truth["scene"]["person"]["height_m"] == 1.75
    for cam, off in offsets.items():
        v, f = truth["meshes"][cam]
        np.testing.assert_allclose(v, person_vertices(T0_NS + off, 2.0), atol=1e-5)
        np.testing.assert_array_equal(f, model.triangles)
        m = truth["masks"][cam] >= 128
        assert _mask_iou(m, _projected_mesh_mask(truth["cameras"][cam], v, f, scale=4)) > 0.97
        assert np.isfinite(truth["depths"][cam]).all() and truth["depths"][cam].dtype == np.float32
    assert _mask_iou(truth["masks"]["cam00"] >= 128, truth["masks"]["cam01"] >= 128) < 0.9   # two instants
    frames = json.loads((tmp_path / "shot" / "shot.json").read_text())["sim"]
    assert frames["subject"] == "person"
    # The live rig's truth: frames carry extra.sim with subject and motion_speed.
    ev = {c: {"extra": {"sim": {"index": i, "n_cameras": 2, "seed": 0, "image_size_wh": [400, 300],
                                "true_exposure_ns": T0_NS + offsets[c], "subject": "person", "motion_speed": 2.0}}}
          for i, c in enumerate(offsets)}
    assert write_truth_from_frames(tmp_path / "live", ev) == ["cam00", "cam01"]
    live = load_truth(tmp_path / "live")
    for cam in offsets:
        np.testing.assert_array_equal(live["masks"][cam], truth["masks"][cam])
        v, _ = read_mesh_ply(tmp_path / "live" / "truth" / "mesh" / f"{cam}.ply")
        np.testing.assert_array_equal(v, truth["meshes"][cam][0])
