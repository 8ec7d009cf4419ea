"""The simulated person: CesiumMan, skinned, walking a scripted path, rasterised with numpy.

The glTF humanoid (``../shared/data/person/cesium_man/CesiumMan.glb``, CC-BY 4.0, read in
place) walks in place in its file; here its pose is the animation at the true time, placed on a
scripted path on the floor at the stride's speed, so the feet do not slide.

Convention (sim world frame, ``sim.scene``: metres, y down, z from the rig to the wall):
    The glTF scene frame (after its ``Z_UP`` root: Y up, the walk's forward direction +Z) maps
    to the sim frame by ``x_sim = x, y_sim = -y, z_sim = -z`` (a half turn about x: the figure
    faces the rig at heading 0), scaled by ``PERSON_HEIGHT_M / rest height`` (the bind pose's
    height, 1.5065 file units), then turned about the vertical to the path's heading and moved
    to the path's point on the floor (``y = FLOOR_Y_M``).
    Walk time: ``walk_s = true_ns / 1e9 * motion_speed``; the animation phase is
    ``walk_s mod CYCLE_S`` (the file's 48 keys at 1/24 .. 2 s; the key at 2 s closes the loop at
    0 s), and the distance along the path is the distance the planted foot has moved backwards
    in the file up to that phase (``PersonModel.walk_distance_m``: whole strides plus the
    cumulative planted-foot speed within the cycle, scaled), so the root's speed follows the
    foot on the floor through the cycle and the feet do not slide; modulo the path's length.
    The path (``WalkPath``): a stadium on the floor, two straight runs along x at
    ``z = WALK_CENTER_Z_M -+ WALK_TURN_RADIUS_M`` joined by half circles, walked counter-clockwise as seen from
    above (front run left to right). It stays in front of the wall and inside every view of a
    60-degree ``arc_rig``, and far enough from the cameras that the head never hides the
    stopwatch (``PERSON_STOPWATCH_RECT_M`` in ``sim.scene``, tested).
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from sim import gltf
from viewsynth.camera import CameraModel

PERSON_GLB = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "person" / "cesium_man" / "CesiumMan.glb"
PERSON_HEIGHT_M = 1.75
FLOOR_Y_M = 0.85                      # the floor under the default scene's subject (its bottom, y down)
CYCLE_S = 2.0                         # the walk cycle: keys 1/24 .. 2 s, the 2 s key closing the loop at 0
WALK_HALF_LENGTH_M = 0.6              # the straight runs go from x = -0.6 to x = +0.6
WALK_TURN_RADIUS_M = 0.4              # half circles at the ends: the runs 0.8 m apart
WALK_CENTER_Z_M = 0.2                 # the path's centre, 0.2 m behind the rig's aim point: runs at z = -0.2 and 0.6
NS_PER_S = 1_000_000_000
SPAN_MARGIN = 1                       # rasterize_mesh: columns added on each side of a row's analytic span
# glTF scene frame (Y up, walking towards +Z) -> sim frame (y down, facing the rig at heading 0).
SIM_FROM_GLTF = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class PersonModel:
    """The humanoid as loaded from the GLB (file units; glTF frames).

    Attributes:
        positions: (V, 3) float32 bind-pose POSITION (the mesh node's frame).
        joints: (V, 4) joint indices (into ``skin_joints``); weights: (V, 4) float32.
        uv: (V, 2) float32 TEXCOORD_0 (glTF: (0, 0) at the image's top-left corner).
        triangles: (T, 3) int32 vertex indices, counter-clockwise front faces.
        texture: (H, W, 3) uint8 RGB base colour.
        glb: the parsed file; mesh_node: the skinned mesh's node; skin_joints: (J,) node indices;
        inverse_bind: (J, 4, 4); channels: the walk's animation channels.
        rest_height: the bind pose's height (glTF scene frame, file units).
        foot_speed: (N,) how fast the planted foot moves backwards in the file (file units / s)
            at the phases ``k * CYCLE_S / N``: the speed the figure must travel at for its
            feet not to slide.
    """

    positions: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    uv: np.ndarray
    triangles: np.ndarray
    texture: np.ndarray
    glb: gltf.Glb
    mesh_node: int
    skin_joints: tuple[int, ...]
    inverse_bind: np.ndarray
    channels: tuple[gltf.Channel, ...]
    rest_height: float
    foot_speed: np.ndarray

    @property
    def scale(self) -> float:
        """Sim metres per file unit: the bind pose is ``PERSON_HEIGHT_M`` tall."""
        return PERSON_HEIGHT_M / self.rest_height

    @property
    def stride_m(self) -> float:
        """Distance walked per cycle (two steps), sim metres."""
        return float(self._cumulative_m()[-1])

    @property
    def ground_speed_mps(self) -> float:
        """The mean walking speed in the sim, metres per second at ``motion_speed`` 1."""
        return self.stride_m / CYCLE_S

    def _cumulative_m(self) -> np.ndarray:
        """(N + 1,) distance walked from phase 0 to phase ``k * CYCLE_S / N``, sim metres (trapezoids)."""
        v = self.foot_speed * self.scale
        return np.concatenate([[0.0], np.cumsum(0.5 * (v + np.roll(v, -1)) * (CYCLE_S / len(v)))])

    def walk_distance_m(self, walk_s: float) -> float:
        """Distance along the path at walk time ``walk_s``: whole strides plus the cycle's planted-foot travel."""
        cycles, phase = divmod(float(walk_s), CYCLE_S)
        cum = self._cumulative_m()
        return cycles * float(cum[-1]) + float(np.interp(phase, np.linspace(0.0, CYCLE_S, len(cum)), cum))

    def posed_gltf(self, anim_s: float, mesh_node_inverse: bool = True) -> np.ndarray:
        """(V, 3) vertices in the glTF scene frame at animation time ``anim_s`` (seconds, looped)."""
        G = gltf.global_matrices(self.glb.nodes, gltf.local_matrices(self.glb.nodes, self.pose_overrides(anim_s)))
        jm = gltf.joint_matrices(G, self.mesh_node, list(self.skin_joints), self.inverse_bind, mesh_node_inverse)
        v = gltf.skin_vertices(self.positions, self.joints, self.weights, jm)
        return v @ G[self.mesh_node, :3, :3].T + G[self.mesh_node, :3, 3]

    def pose_overrides(self, anim_s: float) -> dict[int, dict[str, np.ndarray]]:
        """{node: {path: value}} at ``anim_s`` looped over ``CYCLE_S``.

        Between 0 s and the first key (1/24 s) the pose goes from the last key (2 s = 0 s) to
        the first one, interpolated as the channel's other segments.
        """
        t = float(anim_s) % CYCLE_S
        first = float(self.channels[0].times_s[0])
        if t >= first:
            return gltf.sample_animation(list(self.channels), t)
        u = t / first
        out: dict[int, dict[str, np.ndarray]] = {}
        for ch in self.channels:
            a, b = ch.sample(ch.times_s[-1]), ch.sample(ch.times_s[0])
            if ch.interpolation == "STEP":
                v = a
            elif ch.path == "rotation":
                v = gltf.slerp(a, b, u)
            else:
                v = (1 - u) * a + u * b
            out.setdefault(ch.node, {})[ch.path] = v
        return out


@functools.lru_cache(maxsize=2)
def load_person(path: str | os.PathLike = PERSON_GLB) -> PersonModel:
    """Load the humanoid (cached per process; arrays read-only).

    Raises:
        FileNotFoundError: the GLB is absent (the shared data folder is not next to the project).
        ValueError: the file has no skinned, textured triangle mesh with an animation.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is absent: the person subject needs the shared data folder's CesiumMan.glb")
    glb = gltf.read_glb(path)
    doc = glb.doc
    mesh_nodes = [i for i, n in enumerate(doc.get("nodes", [])) if "mesh" in n and "skin" in n]
    if not mesh_nodes or not doc.get("animations"):
        raise ValueError(f"{path}: needs a skinned mesh node and an animation")
    mesh_node = mesh_nodes[0]
    node = doc["nodes"][mesh_node]
    prim = doc["meshes"][node["mesh"]]["primitives"][0]
    if prim.get("mode", 4) != 4:
        raise ValueError(f"{path}: the primitive is not a triangle list (mode {prim.get('mode')})")
    attr = prim["attributes"]
    skin = doc["skins"][node["skin"]]
    positions = gltf.read_accessor(glb, attr["POSITION"]).astype(np.float32)
    triangles = gltf.read_accessor(glb, prim["indices"]).astype(np.int32).reshape(-1, 3)
    material = doc["materials"][prim["material"]]
    tex_index = doc["textures"][material["pbrMetallicRoughness"]["baseColorTexture"]["index"]]["source"]
    model = PersonModel(
        positions=positions,
        joints=gltf.read_accessor(glb, attr["JOINTS_0"]).astype(np.int32),
        weights=gltf.read_accessor(glb, attr["WEIGHTS_0"]).astype(np.float32),
        uv=gltf.read_accessor(glb, attr["TEXCOORD_0"]).astype(np.float32),
        triangles=triangles,
        texture=gltf.read_image_rgb(glb, tex_index),
        glb=glb,
        mesh_node=mesh_node,
        skin_joints=tuple(int(j) for j in skin["joints"]),
        inverse_bind=gltf.read_accessor(glb, skin["inverseBindMatrices"]).astype(np.float64),
        channels=tuple(gltf.read_animation(glb, 0)),
        rest_height=0.0,
        foot_speed=np.zeros(1),
    )
    G = gltf.global_matrices(glb.nodes, gltf.local_matrices(glb.nodes))
    rest = positions @ G[mesh_node, :3, :3].T + G[mesh_node, :3, 3]
    model = _replace(model, rest_height=float(rest[:, 1].max() - rest[:, 1].min()))
    model = _replace(model, foot_speed=_planted_foot_speed(model))
    for a in (model.positions, model.joints, model.weights, model.uv, model.triangles, model.texture, model.inverse_bind,
              model.foot_speed):
        a.setflags(write=False)
    return model


def _replace(model: PersonModel, **changes) -> PersonModel:
    return PersonModel(**{**model.__dict__, **changes})


def _planted_foot_speed(model: PersonModel, samples: int = 96, contact_band: float = 0.01) -> np.ndarray:
    """(samples,) how fast the vertices touching the ground move backwards (file units / s) through a cycle.

    At each phase ``k * CYCLE_S / samples`` the vertices within ``contact_band`` of the lowest
    one are the planted foot; their median velocity along -Z (the walk's backward direction, a
    1/240 s difference) is its speed. Where the lowest vertices move forwards (the swinging foot
    brushing lower than the planted one at the hand-over) the phase is filled from its
    neighbours; a 3-phase circular mean smooths the rest. The file's walk varies between about
    0.3 and 1.3 units/s, 0.75 on average (a 1.5-unit stride per 2 s cycle, two steps).
    """
    dt = 1.0 / 240.0
    speeds = np.empty(samples)
    for k, t in enumerate(np.arange(samples) * (CYCLE_S / samples)):
        a, b = model.posed_gltf(t), model.posed_gltf(t + dt)
        low = a[:, 1] <= a[:, 1].min() + contact_band
        speeds[k] = float(np.median(-(b[low, 2] - a[low, 2]) / dt))
    ok = speeds > 0
    idx = np.arange(samples)
    speeds = np.interp(idx, idx[ok], speeds[ok], period=samples)
    return (np.roll(speeds, 1) + speeds + np.roll(speeds, -1)) / 3.0


# --- the path --------------------------------------------------------------------------

@dataclass(frozen=True)
class WalkPath:
    """A stadium on the floor: straight runs along x, half circles at the ends (sim frame, metres).

    Walked counter-clockwise seen from above (-y): the front run (``z = center_z - turn_radius``,
    near the rig) from left to right, the right half circle, the back run right to left, the left
    half circle.
    """

    half_length_m: float = WALK_HALF_LENGTH_M
    turn_radius_m: float = WALK_TURN_RADIUS_M
    center_z_m: float = WALK_CENTER_Z_M

    @property
    def length_m(self) -> float:
        return 4.0 * self.half_length_m + 2.0 * math.pi * self.turn_radius_m

    def at(self, distance_m: float) -> tuple[np.ndarray, np.ndarray]:
        """The floor point (3,) (y = 0) and unit heading (3,) at a distance along the path (wrapped)."""
        point, heading = self._at_origin(distance_m)
        return point + np.array([0.0, 0.0, self.center_z_m]), heading

    def _at_origin(self, distance_m: float) -> tuple[np.ndarray, np.ndarray]:
        L, r = 2.0 * self.half_length_m, self.turn_radius_m
        s = float(distance_m) % self.length_m
        arc = math.pi * r
        if s < L:                                               # front run, left to right
            return np.array([-self.half_length_m + s, 0.0, -r]), np.array([1.0, 0.0, 0.0])
        s -= L
        if s < arc:                                             # right half circle, front to back
            a = s / r
            return (np.array([self.half_length_m + r * math.sin(a), 0.0, -r * math.cos(a)]),
                    np.array([math.cos(a), 0.0, math.sin(a)]))
        s -= arc
        if s < L:                                               # back run, right to left
            return np.array([self.half_length_m - s, 0.0, r]), np.array([-1.0, 0.0, 0.0])
        a = (s - L) / r                                         # left half circle, back to front
        return (np.array([-self.half_length_m - r * math.sin(a), 0.0, r * math.cos(a)]),
                np.array([-math.cos(a), 0.0, -math.sin(a)]))


def walk_time_s(true_time_ns: int, motion_speed: float = 1.0) -> float:
    """The walk's clock: ``true_ns / 1e9 * motion_speed`` seconds (the pose is a function of it only)."""
    if not motion_speed > 0:
        raise ValueError(f"motion_speed must be > 0, got {motion_speed}")
    whole_s, rest_ns = divmod(int(true_time_ns), NS_PER_S)
    # Split: the fraction keeps ns precision (a float of the epoch ns would round to 256 ns).
    return whole_s * float(motion_speed) + rest_ns / NS_PER_S * float(motion_speed)


def world_from_gltf(position_m: np.ndarray, heading: np.ndarray, scale: float) -> np.ndarray:
    """(4, 4) sim world from glTF scene frame: scale, half turn about x, yaw to ``heading``, move to the floor point."""
    hx, hz = float(heading[0]), float(heading[2])
    # Rotation about the vertical taking the figure's front (sim -z at heading 0) to the heading.
    yaw = np.array([[-hz, 0.0, -hx], [0.0, 1.0, 0.0], [hx, 0.0, -hz]])
    M = np.eye(4)
    M[:3, :3] = scale * yaw @ SIM_FROM_GLTF
    M[:3, 3] = np.asarray(position_m, dtype=np.float64) + np.array([0.0, FLOOR_Y_M, 0.0])
    return M


def person_vertices(true_time_ns: int, motion_speed: float = 1.0, model: PersonModel | None = None,
                    path: WalkPath = WalkPath()) -> np.ndarray:
    """(V, 3) float64 world vertices (sim frame, metres) of the walking figure at a true instant."""
    model = model or load_person()
    t, M = _placement(true_time_ns, motion_speed, model, path)
    return model.posed_gltf(t) @ M[:3, :3].T + M[:3, 3]


def joint_positions_world(true_time_ns: int, motion_speed: float = 1.0, model: PersonModel | None = None,
                          path: WalkPath = WalkPath()) -> np.ndarray:
    """(J, 3) float64 world positions (sim frame, metres) of the skin's joints at a true instant.

    Each joint's origin (its global matrix's translation) placed like the vertices: the
    animation's own root motion plus the scripted path and heading. Row k is the joint
    ``model.skin_joints[k]``.
    """
    model = model or load_person()
    t, M = _placement(true_time_ns, motion_speed, model, path)
    G = gltf.global_matrices(model.glb.nodes, gltf.local_matrices(model.glb.nodes, model.pose_overrides(t)))
    origins = G[list(model.skin_joints), :3, 3]
    return origins @ M[:3, :3].T + M[:3, 3]


def _placement(true_time_ns: int, motion_speed: float, model: PersonModel, path: WalkPath) -> tuple[float, np.ndarray]:
    """Walk time (s) and the (4, 4) world-from-glTF placement at a true instant."""
    t = walk_time_s(true_time_ns, motion_speed)
    point, heading = path.at(model.walk_distance_m(t))
    return t, world_from_gltf(point, heading, model.scale)


# --- rasterisation ---------------------------------------------------------------------

@dataclass(frozen=True)
class MeshRaster:
    """A textured mesh rasterised at the subsamples of a pixel box.

    Attributes:
        box: (x0, y0, x1, y1) the pixel box [x0, x1) x [y0, y1).
        colour: (h * s, w * s, 3) uint8 RGB where ``hit`` (undefined elsewhere).
        hit: (h * s, w * s) bool, a surface covers the subsample.
        depth_m: (h * s, w * s) float32 camera z of the nearest surface, inf where no hit.
    """

    box: tuple[int, int, int, int]
    colour: np.ndarray
    hit: np.ndarray
    depth_m: np.ndarray


def mesh_box(camera: CameraModel, vertices_world: np.ndarray, margin_px: int = 1) -> tuple[int, int, int, int] | None:
    """Pixel box [x0, x1) x [y0, y1) of the projected vertices (clipped to the image), None when out of view."""
    uv, z = camera.project(vertices_world)
    w, h = camera.image_size_wh
    if np.any(z <= 1e-6):
        return 0, 0, w, h
    x0 = max(0, int(math.floor(uv[:, 0].min())) - margin_px)
    y0 = max(0, int(math.floor(uv[:, 1].min())) - margin_px)
    x1 = min(w, int(math.ceil(uv[:, 0].max())) + margin_px + 1)
    y1 = min(h, int(math.ceil(uv[:, 1].max())) + margin_px + 1)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def rasterize_mesh(camera: CameraModel, vertices_world: np.ndarray, triangles: np.ndarray, uv: np.ndarray,
                   texture: np.ndarray, box: tuple[int, int, int, int], supersample: int = 3,
                   cull_back_faces: bool = True) -> MeshRaster:
    """Z-buffered, perspective-correct, textured rasterisation at the s x s subsamples of a pixel box.

    Vectorised over every (triangle, subsample of its bounding box) pair: barycentric
    coordinates from per-triangle affine edge functions in subsample coordinates, a subsample
    is inside when all three are >= 0 (shared edges belong to both triangles: no cracks), the
    nearest candidate per subsample wins (1/z interpolated linearly on screen), texture
    coordinates interpolated perspective-correctly and looked up bilinearly (``cv2.remap``,
    glTF REPEAT wrapping). Vertices are projected with ``camera.project`` (lens distortion
    moves the vertices; edges stay straight between them).

    Args:
        camera: the camera.
        vertices_world: (V, 3) world points, metres.
        triangles: (T, 3) vertex indices, counter-clockwise front faces (glTF).
        uv: (V, 2) texture coordinates, (0, 0) = the texture's top-left corner.
        texture: (H, W, 3) uint8 RGB.
        box: pixel box (x0, y0, x1, y1).
        supersample: subsamples per pixel side; subsample (i, j) of pixel (x, y) is at
            ``(x - 0.5 + (i + 0.5) / s, y - 0.5 + (j + 0.5) / s)``.
        cull_back_faces: skip triangles facing away (the mesh is closed: the z-buffer would
            hide them anyway; half the work).
    """
    s = int(supersample)
    x0, y0, x1, y1 = box
    W, H = (x1 - x0) * s, (y1 - y0) * s
    verts = np.asarray(vertices_world, dtype=np.float64)
    px, z = camera.project(verts)
    # Subsample-grid coordinates relative to the box: subsample centres at integers.
    gx = s * (px[:, 0] - x0) + (s - 1) / 2.0
    gy = s * (px[:, 1] - y0) + (s - 1) / 2.0
    tri = np.asarray(triangles, dtype=np.intp)
    ax, bx, cx = gx[tri[:, 0]], gx[tri[:, 1]], gx[tri[:, 2]]
    ay, by, cy = gy[tri[:, 0]], gy[tri[:, 1]], gy[tri[:, 2]]
    area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    keep = np.all(z[tri] > 1e-3, axis=1) & (np.abs(area) > 1e-12)
    if cull_back_faces:
        # Counter-clockwise in a y-up view is clockwise on the y-down image: front faces have area < 0.
        keep &= area < 0
    xmin = np.maximum(np.ceil(np.minimum(np.minimum(ax, bx), cx)), 0).astype(np.int64)
    xmax = np.minimum(np.floor(np.maximum(np.maximum(ax, bx), cx)), W - 1).astype(np.int64)
    ymin = np.maximum(np.ceil(np.minimum(np.minimum(ay, by), cy)), 0).astype(np.int64)
    ymax = np.minimum(np.floor(np.maximum(np.maximum(ay, by), cy)), H - 1).astype(np.int64)
    keep &= (xmax >= xmin) & (ymax >= ymin)
    ids = np.flatnonzero(keep)
    depth = np.full((H, W), np.inf, np.float32)
    if len(ids) == 0:
        return MeshRaster(box, np.zeros((H, W, 3), np.uint8), np.zeros((H, W), bool), depth)
    # Per-triangle affine barycentrics: l_b = A_b x + B_b y + C_b (same for l_c), l_a = 1 - l_b - l_c.
    inv = 1.0 / area[ids]
    axi, ayi = ax[ids], ay[ids]
    Ab, Bb = (cy - ay)[ids] * inv, -(cx - ax)[ids] * inv
    Ac, Bc = -(by - ay)[ids] * inv, (bx - ax)[ids] * inv
    Cb, Cc = -(Ab * axi + Bb * ayi), -(Ac * axi + Bc * ayi)
    eps = -1e-9
    # Candidates: per (triangle, subsample row) only the columns the triangle can cover there,
    # not its whole bounding box (a third of the pairs). Each computed edge function is
    # monotone in x along a row (rounding is monotone), so the inside columns are one interval;
    # its analytic bounds, widened by their rounding bound and SPAN_MARGIN columns, contain it, and the exact test below
    # decides, with the same float64 arithmetic as over the whole box: the same image.
    xmin_i, xmax_i, ymin_i = xmin[ids], xmax[ids], ymin[ids]
    rows = (ymax[ids] - ymin_i + 1)
    row_tri = np.repeat(np.arange(len(ids)), rows)
    row_y = (np.arange(int(rows.sum())) - np.repeat(np.cumsum(rows) - rows, rows) + ymin_i[row_tri]).astype(np.float64)
    By_b, By_c = Bb[row_tri] * row_y, Bc[row_tri] * row_y        # the per-row terms, as in A x + B y + C
    lo = xmin_i[row_tri].astype(np.float64)
    hi = xmax_i[row_tri].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for A, By, C in ((Ab[row_tri], By_b, Cb[row_tri]), (Ac[row_tri], By_c, Cc[row_tri]),
                         (-(Ab + Ac)[row_tri], -(By_b + By_c), 1.0 - (Cb + Cc)[row_tri])):
            # A x + By + C >= eps. The computed function crosses eps within ``err`` columns of
            # x_star (a generous bound on float64 rounding: 1e-12 relative to the terms); a span
            # is only narrowed where that bound is finite and small.
            x_star = (eps - By - C) / A
            err = 1e-12 * (np.abs(A) * W + np.abs(By) + np.abs(C) + 1.0) / np.abs(A)
            sure = np.isfinite(x_star) & (err < 1.0)
            lo = np.where(sure & (A > 0), np.maximum(lo, np.ceil(x_star - err) - SPAN_MARGIN), lo)
            hi = np.where(sure & (A < 0), np.minimum(hi, np.floor(x_star + err) + SPAN_MARGIN), hi)
    lo = np.maximum(lo, xmin_i[row_tri]).astype(np.int64)
    hi = np.minimum(hi, xmax_i[row_tri]).astype(np.int64)
    cnt = np.maximum(hi - lo + 1, 0)
    # Candidates are sorted by triangle: per-triangle values are spread by np.repeat with the
    # candidate counts (several times faster than fancy indexing, the same values).
    which = np.repeat(row_tri, cnt)
    qx_i = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt - lo, cnt)
    qx = qx_i.astype(np.float64)
    lb = np.repeat(Ab[row_tri], cnt) * qx + np.repeat(By_b, cnt) + np.repeat(Cb[row_tri], cnt)
    lc = np.repeat(Ac[row_tri], cnt) * qx + np.repeat(By_c, cnt) + np.repeat(Cc[row_tri], cnt)
    la = 1.0 - lb - lc
    keep_c = np.flatnonzero((la >= eps) & (lb >= eps) & (lc >= eps))
    which, lb, lc = which[keep_c], lb[keep_c], lc[keep_c]
    la = 1.0 - lb - lc                                                # recomputed: the same values
    pix = (np.repeat(row_y.astype(np.int64) * W, cnt) + qx_i)[keep_c]
    per_tri = np.bincount(which, minlength=len(ids))
    tri_k = tri[ids]
    za, zb, zc = (np.repeat(z[tri_k[:, k]], per_tri) for k in range(3))
    inv_z = la / za + lb / zb + lc / zc
    # Nearest per subsample: the largest 1/z. Exact ties (a shared edge) are the same surface
    # point; of them the last in (triangle, row, column) order is written, as over the box.
    nearest = np.zeros(W * H)
    np.maximum.at(nearest, pix, inv_z)
    win = np.flatnonzero(inv_z == nearest[pix])
    pix_w = pix[win]
    iz = inv_z[win]
    wa, wb, wc = la[win] / za[win] / iz, lb[win] / zb[win] / iz, lc[win] / zc[win] / iz
    per_tri_w = np.bincount(which[win], minlength=len(ids))
    uvv = np.asarray(uv, dtype=np.float64)
    u = [np.repeat(uvv[tri_k[:, k], 0], per_tri_w) for k in range(3)]
    v = [np.repeat(uvv[tri_k[:, k], 1], per_tri_w) for k in range(3)]
    u = wa * u[0] + wb * u[1] + wc * u[2]
    v = wa * v[0] + wb * v[1] + wc * v[2]
    th, tw_ = texture.shape[:2]
    # cv2.remap wants maps under 32767 columns: lay the samples out in rows of 1024.
    n, row = len(u), 1024
    pad = -n % row
    map_x = np.pad(np.mod(u, 1.0) * tw_ - 0.5, (0, pad)).astype(np.float32).reshape(-1, row)
    map_y = np.pad(np.mod(v, 1.0) * th - 0.5, (0, pad)).astype(np.float32).reshape(-1, row)
    # RGBA texels, one uint32 each: a single scalar scatter (same interpolated RGB per channel).
    looked = cv2.remap(cv2.cvtColor(texture, cv2.COLOR_RGB2RGBA), map_x, map_y, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_WRAP)
    rgba = np.zeros(H * W, np.uint32)
    rgba[pix_w] = looked.reshape(-1, 4).view(np.uint32)[:n, 0]
    colour = cv2.cvtColor(rgba.view(np.uint8).reshape(H, W, 4), cv2.COLOR_RGBA2RGB)   # contiguous (H, W, 3)
    depth.reshape(-1)[pix_w] = (1.0 / iz).astype(np.float32)
    hit = np.isfinite(depth)
    return MeshRaster(box, colour, hit, depth)
