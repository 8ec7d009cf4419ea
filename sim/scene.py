"""The simulated scene: a textured wall with a stopwatch, and a subject in front of it.

A textured background plane, a subject in front of it, and on the plane a stopwatch display
(``sim.stopwatch``) that shows the true time. Two subjects (``SimScene.subject``):
``"cylinder"``, exactly the paper's proxies (a textured vertical cylinder, still: the
paper-check scene), ray-cast; and ``"person"``, the walking CesiumMan humanoid of
``sim.person`` (its pose a function of the true time), rasterised. Images are rendered with
3 x 3 supersampling and a box downsample, so later stages (structure from motion, proxies,
textures, rendering) can be checked against the truth.

Convention (world frame, metres; see docs/sim.md):
    Origin at the subject's centre (on the cylinder axis, at mid-height). ``x`` to the right as
    seen from the rig (the rig's left-to-right), ``y`` DOWN (gravity, like the cameras' image
    y), ``z`` from the rig towards the background. The world up is ``(0, -1, 0)``. Cameras of
    ``arc_rig`` sit on an arc in a horizontal plane ``y = -height_m`` around the origin, at
    ``z < 0``, and look at the origin with no roll. Poses are cam_from_world
    (``x ~ K [R | t] X``), pixel centres at integer coordinates (OpenCV).

Plane coordinates ``(u, v)`` (metres) on the background: ``X = plane.point + u * plane_u_axis
+ v * plane_v_axis``; for the default scene ``u`` = world x and ``v`` = world y (down), origin
right behind the subject. Plane texel ``(col, row)`` has its centre at
``u = u_min + (col + 0.5) * texel``, ``v = v_min + (row + 0.5) * texel``.

Cylinder surface coordinates: ``phi`` = angle around the axis from ``cylinder_ref_dir``
(pointing at the rig) towards ``cross(axis, ref_dir)`` (world +x), in [-pi, pi); texture column
``col = (phi + pi) / (2 pi) * W - 0.5`` (the seam is at the back, away from the rig); row from
the top rim, ``row = (half_height - h) / texel - 0.5`` with ``h`` the height above the centre
along ``axis``. The cylinder is closed (capped); a cap pixel takes the colour of the rim texel
at its angle (radial continuation). Cameras of ``arc_rig`` are between the caps' heights, so
they never see a cap.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from sim.stopwatch import draw_stopwatch, read_stopwatch, shown_ms, unwrap_ms  # noqa: F401  (re-exported API)
from sim import person as person_mod
from viewsynth.camera import CameraModel
from viewsynth.scene import Cylinder, Plane

__all__ = [
    "SimScene", "default_scene", "arc_rig", "look_at_pose", "SceneRenderer", "read_stopwatch",
    "procedural_texture", "shown_ms", "unwrap_ms", "SUBJECTS",
]

#: The subjects a scene can hold: the walking person, or the paper's cylinder (still).
SUBJECTS = ("person", "cylinder")

# --- default scene sizes (metres) ------------------------------------------------------
SUBJECT_RADIUS_M = 0.30
SUBJECT_HEIGHT_M = 1.70
PLANE_BEHIND_SUBJECT_M = 2.0
PLANE_TEXEL_M = 0.006                      # 6 mm: ~0.7 px at 5.5 m with the default focal
PLANE_TEXTURE_WH = (3328, 2048)            # 19.97 m x 12.29 m
PLANE_V_MIN_M = -3.5                       # top edge of the plane (y down): 3.5 m above the subject centre
CYLINDER_TEXTURE_WH = (512, 462)           # circumference 1.885 m -> 3.68 mm texels (~0.9 px at 2.7 m)
STOPWATCH_RECT_M = (-1.20, -1.45, 1.20, -1.00)   # (u0, v0, u1, v1): 2.4 m x 0.45 m above the subject
STOPWATCH_TEXEL_M = 0.002                  # the display face is drawn at 2 mm per texel
# With the person the display sits 0.1 m higher (2.2 m x 0.4 m, narrower to stay in the outer
# views): the 1.75 m figure's head (y = -0.90) stays under every camera's line of sight to its
# bottom edge on the whole walk, and its top edge stays inside 4:3 frames (tests/test_sim_person.py reads it in every view of the 8-camera arc).
PERSON_STOPWATCH_RECT_M = (-1.10, -1.50, 1.10, -1.10)

# --- default rig ---------------------------------------------------------------------
ARC_RADIUS_M = 3.0
CAMERA_HEIGHT_M = 0.8                      # camera centres this far above the subject centre (eye level)
FOCAL_FRACTION_OF_WIDTH = 0.8              # focal_px = 0.8 * min(width, 4/3 height): 64 deg across a 4:3 frame


@dataclass
class SimScene:
    """The simulated scene: background plane, cylinder subject, their textures and the stopwatch.

    Attributes:
        plane: the background plane (world), normal facing the rig.
        plane_u_axis: (3,) unit world direction of plane coordinate u (texture columns).
        plane_v_axis: (3,) unit world direction of plane coordinate v (texture rows).
        plane_extent_m: (u_min, u_max, v_min, v_max) of the textured rectangle, metres.
        plane_texture: (Hp, Wp, 3) uint8 RGB covering ``plane_extent_m`` with square texels.
        cylinder: the subject (closed cylinder, axis = world up).
        cylinder_ref_dir: (3,) unit direction perpendicular to the axis where phi = 0.
        cylinder_texture: (Hc, Wc, 3) uint8 RGB; columns = phi, rows = height from the top rim.
        stopwatch_rect_m: (u0, v0, u1, v1) the display's rectangle in plane coordinates; (u0, v0)
            is its top-left corner.
        seed: the texture seed.
        subject: ``"cylinder"`` (the cylinder above is the subject, still) or ``"person"``
            (the walking figure of ``sim.person``; the cylinder is then only the region the rig
            looks at and is not drawn).
        motion_speed: the person's walk runs this many times faster than real time (> 0).
    """

    plane: Plane
    plane_u_axis: np.ndarray
    plane_v_axis: np.ndarray
    plane_extent_m: tuple[float, float, float, float]
    plane_texture: np.ndarray
    cylinder: Cylinder
    cylinder_ref_dir: np.ndarray
    cylinder_texture: np.ndarray
    stopwatch_rect_m: tuple[float, float, float, float]
    seed: int = 0
    subject: str = "cylinder"
    motion_speed: float = 1.0

    def __post_init__(self) -> None:
        if self.subject not in SUBJECTS:
            raise ValueError(f"SimScene: subject must be one of {SUBJECTS}, got {self.subject!r}")
        if not (math.isfinite(self.motion_speed) and self.motion_speed > 0):
            raise ValueError(f"SimScene: motion_speed must be > 0, got {self.motion_speed}")
        self.plane_u_axis = _unit(self.plane_u_axis)
        self.plane_v_axis = _unit(self.plane_v_axis)
        self.cylinder_ref_dir = _unit(self.cylinder_ref_dir)
        for name in ("plane_texture", "cylinder_texture"):
            tex = getattr(self, name)
            if tex.ndim != 3 or tex.shape[2] != 3 or tex.dtype != np.uint8:
                raise ValueError(f"SimScene.{name} must be (H, W, 3) uint8, got {tex.shape} {tex.dtype}")
        n = self.plane.normal
        if abs(n @ self.plane_u_axis) > 1e-9 or abs(n @ self.plane_v_axis) > 1e-9 or abs(self.plane_u_axis @ self.plane_v_axis) > 1e-9:
            raise ValueError("SimScene: plane_u_axis, plane_v_axis and the plane normal must be orthogonal")
        if abs(self.cylinder_ref_dir @ self.cylinder.axis) > 1e-9:
            raise ValueError("SimScene: cylinder_ref_dir must be perpendicular to the cylinder axis")
        u_min, u_max, v_min, v_max = self.plane_extent_m
        h, w = self.plane_texture.shape[:2]
        if not math.isclose((u_max - u_min) / w, (v_max - v_min) / h, rel_tol=1e-6):
            raise ValueError("SimScene: plane texels must be square (extent / texture size)")

    @property
    def plane_texel_m(self) -> float:
        """Side of one plane texel, metres."""
        return (self.plane_extent_m[1] - self.plane_extent_m[0]) / self.plane_texture.shape[1]

    def plane_to_world(self, uv_m: np.ndarray) -> np.ndarray:
        """(N, 2) plane coordinates (metres) -> (N, 3) world points."""
        uv = np.asarray(uv_m, dtype=np.float64).reshape(-1, 2)
        return self.plane.point + uv[:, :1] * self.plane_u_axis + uv[:, 1:2] * self.plane_v_axis

    def world_from_plane_h(self) -> np.ndarray:
        """(4, 3) matrix ``X_h = M @ [u, v, 1]``: homogeneous world point of plane coordinates."""
        M = np.zeros((4, 3))
        M[:3, 0], M[:3, 1], M[:3, 2], M[3, 2] = self.plane_u_axis, self.plane_v_axis, self.plane.point, 1.0
        return M

    def stopwatch_corners_world(self) -> np.ndarray:
        """(4, 3) world corners of the display: top-left, top-right, bottom-right, bottom-left."""
        u0, v0, u1, v1 = self.stopwatch_rect_m
        return self.plane_to_world(np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]]))

    def to_dict(self) -> dict:
        """JSON-friendly description (no textures): the truth's ``scene.json``."""
        return {
            "plane": self.plane.to_dict(),
            "cylinder": self.cylinder.to_dict(),
            "cylinder_capped": True,
            "plane_u_axis": self.plane_u_axis.tolist(),
            "plane_v_axis": self.plane_v_axis.tolist(),
            "plane_extent_m": list(map(float, self.plane_extent_m)),
            "plane_texel_m": self.plane_texel_m,
            "plane_texture_wh": [self.plane_texture.shape[1], self.plane_texture.shape[0]],
            "cylinder_ref_dir": self.cylinder_ref_dir.tolist(),
            "cylinder_texture_wh": [self.cylinder_texture.shape[1], self.cylinder_texture.shape[0]],
            "stopwatch_rect_m": list(map(float, self.stopwatch_rect_m)),
            "stopwatch_corners_world": self.stopwatch_corners_world().tolist(),
            "seed": int(self.seed),
            "subject": self.subject,
            "motion_speed": float(self.motion_speed),
            **({"person": person_description()} if self.subject == "person" else {}),
            "world_frame": "origin at the subject centre; x right (rig left to right), y down, z from the rig to the background; metres",
        }


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n == 0:
        raise ValueError(f"expected a non-zero 3-vector, got {v}")
    return v / n


# --- textures ------------------------------------------------------------------------

def procedural_texture(size_wh: tuple[int, int], seed: int, cell_sizes_texels=(256, 64, 16, 4),
                       blob_radii_texels=(90.0, 36.0, 14.0, 6.0), blob_fill: float = 0.22,
                       blur_sigma_texels: float = 0.8) -> np.ndarray:
    """A rich, non-repetitive, colourful multi-scale texture, periodic in both directions.

    Value noise at several cell sizes (independent per channel: colourful) plus random
    anti-aliased elliptical blobs of saturated colours at several radii, contrast-stretched
    and slightly blurred (band limit). Periodic (seamless) because the noise is upsampled from
    wrapped grids and the blobs are drawn wrapped; this lets a cylinder texture close on itself.

    Args:
        size_wh: (width, height) in texels; both multiples of the largest cell size.
        seed: random seed (the same seed gives the same texture).
        cell_sizes_texels: noise octaves, texels per random value.
        blob_radii_texels: mean blob radius of each blob scale.
        blob_fill: expected fraction of the area each blob scale covers.
        blur_sigma_texels: final Gaussian blur.

    Returns:
        (height, width, 3) uint8 RGB.
    """
    w, h = (int(v) for v in size_wh)
    cells = sorted((int(c) for c in cell_sizes_texels), reverse=True)
    for c in cells:
        if w % c or h % c:
            raise ValueError(f"procedural_texture: size {w}x{h} is not a multiple of cell size {c}")
    rng = np.random.default_rng(seed)
    # Coarse to fine: upsample the running sum (wrapped, cubic) and add the next octave's noise;
    # the last (noise-free) upsampling to full size runs on the 8-bit image.
    acc = rng.random((h // cells[0], w // cells[0], 3), dtype=np.float32) - 0.5
    for c in cells[1:]:
        factor = (w // c) // acc.shape[1]
        acc = _wrapped_upsample(acc, factor)
        acc = cv2.addWeighted(acc, 1.0, rng.random(acc.shape, dtype=np.float32) - 0.5, 0.8, 0.0)
    flat = acc.reshape(-1, 3)
    mean, std = flat.mean(axis=0), flat.std(axis=0) + 1e-6
    tex = np.clip(128.0 + (acc - mean) * (60.0 / std), 0, 255).astype(np.uint8)
    tex = _wrapped_upsample(tex, w // tex.shape[1])
    for r_mean in blob_radii_texels:
        count = int(blob_fill * w * h / (math.pi * r_mean * r_mean))
        cx = rng.uniform(0, w, count)
        cy = rng.uniform(0, h, count)
        ra = r_mean * rng.uniform(0.5, 1.5, count)
        rb = ra * rng.uniform(0.3, 1.0, count)
        ang = rng.uniform(0, 180, count)
        cols = rng.integers(0, 256, (count, 3))
        cols[np.arange(count), rng.integers(0, 3, count)] = rng.choice([0, 255], count)  # saturate one channel
        shift = 4  # sub-pixel precision bits for cv2 drawing
        for k in range(count):
            col = tuple(int(v) for v in cols[k])
            axes = (int(ra[k] * (1 << shift)), int(rb[k] * (1 << shift)))
            for dx in (-w, 0, w) if (cx[k] < ra[k] or cx[k] > w - ra[k]) else (0,):
                for dy in (-h, 0, h) if (cy[k] < ra[k] or cy[k] > h - ra[k]) else (0,):
                    center = (int((cx[k] + dx) * (1 << shift)), int((cy[k] + dy) * (1 << shift)))
                    cv2.ellipse(tex, center, axes, float(ang[k]), 0, 360, col, -1, cv2.LINE_AA, shift)
    if blur_sigma_texels > 0:
        pad = int(math.ceil(4 * blur_sigma_texels))
        padded = np.pad(tex, ((pad, pad), (pad, pad), (0, 0)), mode="wrap")       # keep it periodic
        tex = np.ascontiguousarray(cv2.GaussianBlur(padded, (0, 0), blur_sigma_texels)[pad:pad + h, pad:pad + w])
    return tex


def _wrapped_upsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Cubic upsampling by an integer factor of an image that is periodic in both directions."""
    if factor == 1:
        return img
    h, w = img.shape[:2]
    padded = np.pad(img, ((2, 2), (2, 2), (0, 0)), mode="wrap")
    big = cv2.resize(padded, (padded.shape[1] * factor, padded.shape[0] * factor), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(big[2 * factor:2 * factor + h * factor, 2 * factor:2 * factor + w * factor])


# Palettes that keep each texture's luminance contrast (what SIFT and the renderer need) but tell
# the subject from the background at a glance: a muted blue-grey wall, a warm orange subject.
PLANE_TINT_RGB = (0.72, 0.82, 1.0)
CYLINDER_TINT_RGB = (1.0, 0.62, 0.28)


def tint(texture: np.ndarray, tint_rgb: tuple[float, float, float], colour_share: float) -> np.ndarray:
    """Blend a texture's luminance, tinted, with ``colour_share`` of its own colours. (H, W, 3) uint8."""
    t = texture.astype(np.float32)
    luma = t @ np.array([0.299, 0.587, 0.114], np.float32)
    tinted = luma[..., None] * np.asarray(tint_rgb, np.float32)
    return np.clip((1 - colour_share) * tinted + colour_share * t, 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=4)
def _plane_texture(seed: int, size_wh: tuple[int, int]) -> np.ndarray:
    tex = tint(procedural_texture(size_wh, seed * 2 + 1), PLANE_TINT_RGB, 0.2)
    tex.setflags(write=False)
    return tex


@functools.lru_cache(maxsize=4)
def _cylinder_texture(seed: int) -> np.ndarray:
    cw, ch = CYLINDER_TEXTURE_WH
    tex = procedural_texture((cw, -(-ch // 128) * 128), seed * 2 + 2, cell_sizes_texels=(128, 32, 8, 4),
                             blob_radii_texels=(40.0, 16.0, 7.0, 4.0))
    tex = tint(np.ascontiguousarray(tex[:ch]), CYLINDER_TINT_RGB, 0.3)
    tex.setflags(write=False)
    return tex


def person_description() -> dict:
    """The person subject for ``scene.json``: model, scale, floor, path and speed (sim frame, metres)."""
    model = person_mod.load_person()
    path = person_mod.WalkPath()
    return {"model": person_mod.PERSON_GLB.name, "height_m": person_mod.PERSON_HEIGHT_M, "scale": model.scale,
            "floor_y_m": person_mod.FLOOR_Y_M, "cycle_s": person_mod.CYCLE_S,
            "ground_speed_mps": model.ground_speed_mps,
            "path": {"shape": "stadium", "half_length_m": path.half_length_m, "turn_radius_m": path.turn_radius_m,
                     "length_m": path.length_m}}


def default_scene(seed: int = 0, plane_extent_m: tuple[float, float, float, float] | None = None,
                  subject: str = "cylinder", motion_speed: float = 1.0) -> SimScene:
    """The default scene (metres, world frame in the module docstring).

    A 1.7 m tall, 0.3 m radius cylinder centred at the origin (axis up = world -y), a plane
    2 m behind it (``z = 2``, normal towards the rig) textured over 20.0 m x 12.3 m (6 mm
    texels; enough for ``arc_rig`` arcs up to 60 degrees with 4:3 landscape frames), and a
    2.4 m x 0.45 m stopwatch on the plane above the subject, where no camera of a 60-degree
    arc sees it occluded. Textures are generated from ``seed`` (cached per process, read-only).

    Args:
        seed: texture seed.
        plane_extent_m: (u_min, u_max, v_min, v_max) of the textured plane, metres, for rigs
            that see more of it (wide or portrait frames look far along the plane); rounded out
            to whole 256-texel blocks. None = the default. Beyond the textured rectangle the
            texture repeats mirrored (``SceneRenderer.plane_covers_view`` is then False).
        subject: ``"cylinder"`` (today's paper-check scene, unchanged) or ``"person"`` (the
            walking figure, ``sim.person``, and the stopwatch raised to
            ``PERSON_STOPWATCH_RECT_M``); the rig aims at the same centre either way.
        motion_speed: the person's walk speed factor (1 = real time).
    """
    if plane_extent_m is None:
        w, h = PLANE_TEXTURE_WH
        u_half = w * PLANE_TEXEL_M / 2
        extent = (-u_half, u_half, PLANE_V_MIN_M, PLANE_V_MIN_M + h * PLANE_TEXEL_M)
    else:
        u0, u1, v0, v1 = (float(v) for v in plane_extent_m)
        if not (u1 > u0 and v1 > v0):
            raise ValueError(f"default_scene: plane_extent_m must be (u_min, u_max, v_min, v_max), got {plane_extent_m}")
        block = 256
        w = block * math.ceil((u1 - u0) / PLANE_TEXEL_M / block)
        h = block * math.ceil((v1 - v0) / PLANE_TEXEL_M / block)
        uc = (u0 + u1) / 2
        vc = (v0 + v1) / 2
        extent = (uc - w * PLANE_TEXEL_M / 2, uc + w * PLANE_TEXEL_M / 2, vc - h * PLANE_TEXEL_M / 2, vc + h * PLANE_TEXEL_M / 2)
    plane_tex = _plane_texture(int(seed), (w, h))
    cyl_tex = _cylinder_texture(int(seed))
    return SimScene(
        plane=Plane([0.0, 0.0, PLANE_BEHIND_SUBJECT_M], [0.0, 0.0, -1.0]),
        plane_u_axis=np.array([1.0, 0.0, 0.0]),
        plane_v_axis=np.array([0.0, 1.0, 0.0]),
        plane_extent_m=extent,
        plane_texture=plane_tex,
        cylinder=Cylinder([0.0, 0.0, 0.0], [0.0, -1.0, 0.0], SUBJECT_RADIUS_M, SUBJECT_HEIGHT_M / 2),
        cylinder_ref_dir=np.array([0.0, 0.0, -1.0]),
        cylinder_texture=cyl_tex,
        stopwatch_rect_m=PERSON_STOPWATCH_RECT_M if subject == "person" else STOPWATCH_RECT_M,
        seed=int(seed),
        subject=subject,
        motion_speed=float(motion_speed),
    )


# --- rig layouts ---------------------------------------------------------------------

def look_at_pose(center_world: np.ndarray, target_world: np.ndarray,
                 down_world: np.ndarray = (0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of a camera at ``center_world`` looking at ``target_world``, no roll.

    Convention: camera z towards the target, camera x horizontal (perpendicular to
    ``down_world``), camera y as close to ``down_world`` as possible.

    Returns:
        R (3, 3), t (3,).
    """
    C = np.asarray(center_world, dtype=np.float64).reshape(3)
    z = _unit(np.asarray(target_world, dtype=np.float64) - C)
    x = np.cross(np.asarray(down_world, dtype=np.float64), z)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at_pose: the viewing direction is parallel to down")
    x = _unit(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ C


def arc_rig(n_cameras: int = 8, image_size_wh=(800, 600), arc_deg: float = 60.0, radius_m: float = ARC_RADIUS_M,
            focal_px: float | None = None, scene: SimScene | None = None,
            height_m: float = CAMERA_HEIGHT_M) -> dict[str, CameraModel]:
    """An arc of cameras around the subject, ids ``cam00``.. left to right along +x.

    The cameras sit at azimuths evenly spread over ``arc_deg`` (centred on the -z axis, the
    front of the subject) at ``radius_m`` from the subject's axis, ``height_m`` above its
    centre, all looking at the subject centre with no roll; pinhole, no lens distortion,
    principal point at the image centre ``((w - 1) / 2, (h - 1) / 2)`` in OpenCV's pixel-centre
    convention (= ``(w / 2, h / 2)`` in COLMAP's, whose default it then matches).

    Args:
        n_cameras: number of cameras (>= 1).
        image_size_wh: (width, height), pixels.
        arc_deg: angle between the first and the last camera, degrees.
        radius_m: horizontal distance from the subject axis, metres.
        focal_px: focal length in pixels; None = ``0.8 * min(w, 4 h / 3)``: 64 degrees across a
            4:3 frame, the same vertical field for wider frames, so the stopwatch stays in view.
        scene: the scene to look at (its cylinder centre); None = the default scene's.
        height_m: camera centres above the subject centre, metres (world y = -height_m).

    Returns:
        {cam id: CameraModel} in left-to-right order.
    """
    if n_cameras < 1:
        raise ValueError(f"arc_rig: n_cameras must be >= 1, got {n_cameras}")
    w, h = (int(v) for v in image_size_wh)
    f = FOCAL_FRACTION_OF_WIDTH * min(w, 4.0 * h / 3.0) if focal_px is None else float(focal_px)
    K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    target = np.zeros(3) if scene is None else scene.cylinder.center
    down = np.array([0.0, 1.0, 0.0]) if scene is None else -scene.cylinder.axis
    # Horizontal frame around the target: `front` from the subject towards the rig.
    front = np.array([0.0, 0.0, -1.0]) if scene is None else scene.cylinder_ref_dir
    right = _unit(np.cross(down, -front))   # world +x for the default scene
    cams = {}
    angles = [0.0] if n_cameras == 1 else np.linspace(-arc_deg / 2, arc_deg / 2, n_cameras)
    for i, a in enumerate(angles):
        th = math.radians(a)
        C = target + radius_m * (math.sin(th) * right + math.cos(th) * front) - height_m * down
        R, t = look_at_pose(C, target, down)
        name = f"cam{i:02d}"
        cams[name] = CameraModel(name, (w, h), K.copy(), np.zeros(5), R, t)
    return cams


#: The default error of a simulated camera's focal-length guess: EXIF-like, +-5 %.
FOCAL_GUESS_REL_ERROR = 0.05


def focal_guess_px(true_fx: float, seed: int, index: int, rel_error: float = FOCAL_GUESS_REL_ERROR) -> float:
    """A simulated camera's focal-length guess, pixels: the truth times ``1 + e``, never the truth.

    Real frames carry a focal length from EXIF (the lens' nominal focal and the sensor's nominal
    width), a few percent off the calibrated one. ``e`` is uniform in ``[-rel_error, rel_error)``,
    drawn from a generator seeded by (scene seed, camera index) only: the same camera gets the
    same guess in every frame, process and shot of that rig; different cameras differ.

    Args:
        true_fx: the true focal length, pixels (> 0).
        seed: the scene's seed; index: the camera's index in the arc (>= 0).
        rel_error: the error's bound, a fraction (0 < rel_error < 1).
    """
    if not 0.0 < rel_error < 1.0:
        raise ValueError(f"focal_guess_px: rel_error must be in (0, 1), got {rel_error}")
    if not true_fx > 0:
        raise ValueError(f"focal_guess_px: true_fx must be > 0, got {true_fx}")
    # A fixed tag keeps this stream apart from the other per-camera draws (the frame train's phase).
    e = float(np.random.default_rng([int(seed), int(index), 0xF0CA1]).uniform(-rel_error, rel_error))
    if e == 0.0:                        # probability ~2**-53; still never the truth
        e = rel_error / 2.0
    return float(true_fx) * (1.0 + e)


# --- rendering -----------------------------------------------------------------------

def _ss_pixel_grid(x0: int, y0: int, x1: int, y1: int, s: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates of the s x s subsamples of pixels [x0, x1) x [y0, y1): (h*s,), (w*s,)."""
    xs = x0 - 0.5 + (np.arange((x1 - x0) * s) + 0.5) / s
    ys = y0 - 0.5 + (np.arange((y1 - y0) * s) + 0.5) / s
    return xs, ys


def _ss_from_px(s: int) -> np.ndarray:
    """(3, 3) subsample-grid coordinates from pixel coordinates: ``p = s * x + (s - 1) / 2``."""
    return np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1.0]])


def _box_down(img: np.ndarray, s: int) -> np.ndarray:
    """Mean over s x s blocks (exact box filter), float32 in, float32 out."""
    if s == 1:
        return img
    h, w = img.shape[0] // s, img.shape[1] // s
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def _require_instant(true_time_ns: int | None, what: str) -> None:
    if true_time_ns is None:
        raise ValueError(f"SceneRenderer.{what}: the person moves, pass the true instant (ns)")


class SceneRenderer:
    """Renders one camera's view of a ``SimScene``: static part once, stopwatch per capture.

    ``__init__`` ray-casts every subsample (plane by its homography, the cylinder by a per-ray
    quadratic inside the subject's bounding box), keeps the downsampled static image, the
    subject coverage, the background without the subject, and the subsamples of the stopwatch's
    bounding box; ``render(t)`` only redraws the stopwatch there. With the person subject the
    static part is the wall alone and ``render(t)`` also poses and rasterises the figure at ``t``
    (``sim.person.rasterize_mesh`` on the same subsamples, about 0.2 s at 800 x 600).

    Args:
        scene: the scene.
        camera: the camera; with lens distortion (``dist``) every subsample's ray is undistorted
            (``cv2.undistortPoints`` iterated to convergence), slower (about 3x) than the pinhole path.
        supersample: subsamples per pixel side (3 = 3 x 3), on a regular grid, box-averaged.
    """

    def __init__(self, scene: SimScene, camera: CameraModel, supersample: int = 3):
        if supersample < 1:
            raise ValueError(f"SceneRenderer: supersample must be >= 1, got {supersample}")
        self.scene, self.camera, self.supersample = scene, camera, int(supersample)
        s = self.supersample
        w, h = camera.image_size_wh
        self.image_size_wh = (w, h)
        self._distorted = bool(np.any(camera.dist != 0))
        C = camera.center
        n, p0 = scene.plane.normal, scene.plane.point

        # Plane: a homography from plane coordinates to normalised (and, for a pinhole, pixel)
        # camera coordinates; texture (col, row) -> plane (u, v).
        u_min, u_max, v_min, v_max = scene.plane_extent_m
        texel = scene.plane_texel_m
        plane_from_tex = np.array([[texel, 0, u_min + 0.5 * texel], [0, texel, v_min + 0.5 * texel], [0, 0, 1.0]])
        H_norm_from_plane = np.hstack([camera.R, camera.t[:, None]]) @ scene.world_from_plane_h()
        self._H_plane_from_norm = np.linalg.inv(H_norm_from_plane)
        #: (3, 3) plane (u, v, 1) -> pixel homography (the pinhole part; ignores lens distortion).
        self.H_px_from_plane = camera.K @ H_norm_from_plane
        n_dot_d = n @ camera.R.T                                      # n . d is linear in (xn, yn, 1)
        num = n @ (p0 - C)
        if not self._distorted:
            plane_ss = cv2.warpPerspective(scene.plane_texture, _ss_from_px(s) @ self.H_px_from_plane @ plane_from_tex,
                                           (w * s, h * s), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
            a_px = n_dot_d @ np.linalg.inv(camera.K)
            xs, ys = _ss_pixel_grid(0, 0, w, h, s)
            plane_hit = np.add.outer(a_px[1] * ys, a_px[0] * xs + a_px[2]) * num > 0
        else:
            Xn, Yn = self._norm_grid(0, 0, w, h)
            H_tex_from_norm = np.linalg.inv(plane_from_tex) @ self._H_plane_from_norm
            Xn, Yn = Xn.astype(np.float32), Yn.astype(np.float32)
            hm = H_tex_from_norm.astype(np.float32)
            q = [hm[i, 0] * Xn + hm[i, 1] * Yn + hm[i, 2] for i in range(3)]
            with np.errstate(divide="ignore", invalid="ignore"):
                map_x, map_y = q[0] / q[2], q[1] / q[2]
            plane_ss = cv2.remap(scene.plane_texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
            plane_hit = (n_dot_d[0] * Xn + n_dot_d[1] * Yn + n_dot_d[2]) * num > 0
            del Xn, Yn, q, map_x, map_y
        # Rays that do not meet the plane in front of the camera see black.
        if not plane_hit.all():
            plane_ss[~plane_hit] = 0
        # Whether every pixel's rays meet the textured rectangle (True for the default rigs).
        edge = np.linspace(0.0, 1.0, 65)
        ex, ey = -0.5 + edge * w, -0.5 + edge * h
        border_px = np.concatenate([np.stack([ex, np.full_like(ex, -0.5)], 1), np.stack([ex, np.full_like(ex, h - 0.5)], 1),
                                    np.stack([np.full_like(ey, -0.5), ey], 1), np.stack([np.full_like(ey, w - 0.5), ey], 1)])
        border_norm = self._norm_points(border_px)
        uvw = np.hstack([border_norm, np.ones((len(border_norm), 1))]) @ self._H_plane_from_norm.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        self.plane_covers_view = bool(plane_hit.all() and uv[:, 0].min() >= u_min and uv[:, 0].max() <= u_max
                                      and uv[:, 1].min() >= v_min and uv[:, 1].max() <= v_max)

        # Cylinder: per-subsample ray casting inside its bounding box. The person is drawn per
        # instant (render): keep the plane's subsamples for it.
        full_ss = plane_ss.copy()
        hit_ss = np.zeros((h * s, w * s), np.float32)
        self._person = scene.subject == "person"
        self._plane_ss = plane_ss if self._person else None
        self._person_cache: tuple[int, np.ndarray, person_mod.MeshRaster | None] | None = None
        self._subject_box = None if self._person else self._cylinder_box()
        if self._subject_box is not None:
            bx0, by0, bx1, by1 = self._subject_box
            col_ss, hit = self._cast_cylinder(bx0, by0, bx1, by1)
            sl = np.s_[by0 * s:by1 * s, bx0 * s:bx1 * s]
            region = full_ss[sl]
            region[hit] = col_ss[hit]
            hit_ss[sl] = hit

        self._static = np.clip(np.rint(_box_down(full_ss.astype(np.float32), s)), 0, 255).astype(np.uint8)
        self._background_static = np.clip(np.rint(_box_down(plane_ss.astype(np.float32), s)), 0, 255).astype(np.uint8)
        self._mask = np.clip(np.rint(_box_down(hit_ss, s) * 255), 0, 255).astype(np.uint8)

        # Stopwatch: the display's quad and the subsamples of its bounding box.
        corners = scene.stopwatch_corners_world()
        self._quad, quad_z = camera.project(corners)
        u0, v0, u1, v1 = scene.stopwatch_rect_m
        self._face_wh = (max(8, round((u1 - u0) / STOPWATCH_TEXEL_M)), max(8, round((v1 - v0) / STOPWATCH_TEXEL_M)))
        self._sw_box = None
        if np.all(quad_z > 0):
            # With lens distortion the display's edges bow: bound points along them too.
            tt = np.linspace(0, 1, 17)[:, None]
            outline = np.concatenate([corners[i] + tt * (corners[(i + 1) % 4] - corners[i]) for i in range(4)])
            ol = camera.project(outline)[0] if self._distorted else self._quad
            qx0 = max(0, int(math.floor(ol[:, 0].min())) - 1)
            qy0 = max(0, int(math.floor(ol[:, 1].min())) - 1)
            qx1 = min(w, int(math.ceil(ol[:, 0].max())) + 2)
            qy1 = min(h, int(math.ceil(ol[:, 1].max())) + 2)
            if qx1 > qx0 and qy1 > qy0:
                self._sw_box = (qx0, qy0, qx1, qy1)
                sl = np.s_[qy0 * s:qy1 * s, qx0 * s:qx1 * s]
                fw, fh = self._face_wh
                face_from_plane = np.array([[fw / (u1 - u0), 0, -0.5 - u0 * fw / (u1 - u0)],
                                            [0, fh / (v1 - v0), -0.5 - v0 * fh / (v1 - v0)], [0, 0, 1.0]])
                H_face_from_norm = face_from_plane @ self._H_plane_from_norm
                Xn, Yn = self._norm_grid(qx0, qy0, qx1, qy1)
                q = H_face_from_norm @ np.stack([Xn.ravel(), Yn.ravel(), np.ones(Xn.size)])
                self._sw_map_x = (q[0] / q[2]).reshape(Xn.shape).astype(np.float32)
                self._sw_map_y = (q[1] / q[2]).reshape(Xn.shape).astype(np.float32)
                # Per subsample: how much of it the face covers (bilinear edge coverage), times
                # its visibility (plane hit, and not behind the subject for render()).
                inside = cv2.remap(np.ones((fh, fw), np.float32), self._sw_map_x, self._sw_map_y, cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
                w_bg = inside * plane_hit[sl]
                w_full = w_bg * (1.0 - hit_ss[sl])
                self._sw_layers = {
                    True: (full_ss[sl].copy(), w_full, 1.0 - w_full),
                    False: (plane_ss[sl].copy(), w_bg, 1.0 - w_bg),
                }

    # -- setup helpers --
    def _norm_points(self, px: np.ndarray) -> np.ndarray:
        """(N, 2) pixel positions -> (N, 2) undistorted normalised camera coordinates."""
        px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        if not self._distorted:
            K_inv = np.linalg.inv(self.camera.K)
            return px @ K_inv[:2, :2].T + K_inv[:2, 2]
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        return cv2.undistortPoints(px.reshape(-1, 1, 2), self.camera.K, self.camera.dist, None, None, None,
                                   criteria).reshape(-1, 2)

    def _norm_grid(self, x0: int, y0: int, x1: int, y1: int, s: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Normalised coordinates (xn, yn) of the s x s subsamples of pixels [x0, x1) x [y0, y1) (s: default supersample).

        Returns:
            two (h * s, w * s) float arrays (float64 pinhole, float32 distorted). With lens distortion the undistortion is solved
            exactly on a grid of every 4th subsample and bilinearly interpolated in between
            (the map is smooth: the interpolation error is far below 1e-3 px for moderate
            distortion).
        """
        s = self.supersample if s is None else int(s)
        xs, ys = _ss_pixel_grid(x0, y0, x1, y1, s)
        if not self._distorted:
            K_inv = np.linalg.inv(self.camera.K)
            X, Y = np.meshgrid(xs, ys)
            return K_inv[0, 0] * X + K_inv[0, 1] * Y + K_inv[0, 2], K_inv[1, 1] * Y + K_inv[1, 2]
        step = 4
        gx = xs[0] + np.arange(len(xs) // step + 2) * (step / s)       # nodes at subsamples 0, step, 2 step, ...
        gy = ys[0] + np.arange(len(ys) // step + 2) * (step / s)
        GX, GY = np.meshgrid(gx, gy)
        g = self._norm_points(np.stack([GX.ravel(), GY.ravel()], 1)).reshape(len(gy), len(gx), 2).astype(np.float32)
        # Subsample i lies between grid nodes i // step and i // step + 1 (exact bilinear
        # weights), separably: along x on the grid rows, then along y.
        ix, iy = np.arange(len(xs)) // step, np.arange(len(ys)) // step
        fx = ((np.arange(len(xs)) % step) / step).astype(np.float32)
        fy = ((np.arange(len(ys)) % step) / step).astype(np.float32)
        out = []
        for c in range(2):
            gc = g[..., c]
            rows = gc[:, ix] * (1 - fx) + gc[:, ix + 1] * fx                  # (grid rows, w * s)
            out.append(rows[iy] * (1 - fy)[:, None] + rows[iy + 1] * fy[:, None])
        return out[0], out[1]

    def _cylinder_box(self) -> tuple[int, int, int, int] | None:
        """Pixel bounding box [x0, x1) x [y0, y1) of the cylinder, None when it is not in view."""
        cyl = self.scene.cylinder
        e1 = self.scene.cylinder_ref_dir
        e2 = np.cross(cyl.axis, e1)
        ang = np.linspace(0, 2 * np.pi, 181)[:-1]
        ring = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2
        # The rims' polygons circumscribe the circles (radius / cos(half step)).
        r_out = cyl.radius / math.cos(math.pi / len(ang)) * 1.001
        pts = np.concatenate([cyl.center + sgn * cyl.half_height * cyl.axis + r_out * ring for sgn in (-1, 1)])
        margin_px = 3 if self._distorted else 1       # distortion bends the outline slightly off the rims' hull
        return person_mod.mesh_box(self.camera, pts, margin_px=margin_px)

    def _cast_cylinder(self, x0: int, y0: int, x1: int, y1: int, s: int | None = None,
                       depth: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Colours (h*s, w*s, 3) uint8 and hits (h*s, w*s) bool of the cylinder in a pixel box.

        With ``depth``: (camera z of the hit (h*s, w*s) float, metres; inf where none, hits) instead.
        """
        scene, cyl = self.scene, self.scene.cylinder
        Xn, Yn = self._norm_grid(x0, y0, x1, y1, s)
        d = np.stack([Xn, Yn, np.ones_like(Xn)], axis=-1) @ self.camera.R   # (h, w, 3) world ray directions
        C = self.camera.center
        a = cyl.axis
        m = C - cyl.center
        m_a = m @ a
        d_a = d @ a
        d_perp = d - d_a[..., None] * a
        m_perp = m - m_a * a
        A = np.einsum("...i,...i->...", d_perp, d_perp)
        B = 2.0 * (d_perp @ m_perp)
        Cq = m_perp @ m_perp - cyl.radius ** 2
        if Cq <= 0 and abs(m_a) <= cyl.half_height:
            raise ValueError(f"SceneRenderer: camera {self.camera.name} is inside the subject cylinder")
        disc = B * B - 4 * A * Cq
        with np.errstate(invalid="ignore", divide="ignore"):
            lam_side = (-B - np.sqrt(disc)) / (2 * A)
            h_side = m_a + lam_side * d_a
            side = (disc >= 0) & (A > 0) & (lam_side > 0) & (np.abs(h_side) <= cyl.half_height)
            lam = np.where(side, lam_side, np.inf)
            cap_row = np.zeros(lam.shape)
            tex_h, tex_w = scene.cylinder_texture.shape[:2]
            for sgn, row in ((1.0, -0.5), (-1.0, tex_h - 0.5)):   # top cap, bottom cap
                lam_cap = (sgn * cyl.half_height - m_a) / d_a
                p_perp = m_perp + lam_cap[..., None] * d_perp
                on_cap = (lam_cap > 0) & (np.einsum("...i,...i->...", p_perp, p_perp) <= cyl.radius ** 2) & (lam_cap < lam)
                lam = np.where(on_cap, lam_cap, lam)
                cap_row = np.where(on_cap, row, cap_row)
                side &= ~on_cap
            hit = np.isfinite(lam)
            # In front of the plane only.
            n, p0 = scene.plane.normal, scene.plane.point
            lam_plane = (n @ (p0 - C)) / (d @ n)
            hit &= ~((lam_plane > 0) & (lam_plane < lam))
        if depth:                                # d has camera z 1: the ray parameter is the depth
            return np.where(hit, lam, np.inf), hit
        lam_f = np.where(hit, lam, 0.0)
        P = m + lam_f[..., None] * d                               # hit point relative to the centre
        e1 = scene.cylinder_ref_dir
        e2 = np.cross(a, e1)
        phi = np.arctan2(P @ e2, P @ e1)
        col = (phi + np.pi) / (2 * np.pi) * tex_w - 0.5
        texel_v = 2 * cyl.half_height / tex_h
        row = np.where(side, (cyl.half_height - P @ a) / texel_v - 0.5, cap_row)
        pad = 2
        tex = np.concatenate([scene.cylinder_texture[:, -pad:], scene.cylinder_texture, scene.cylinder_texture[:, :pad]], axis=1)
        colours = cv2.remap(tex, (col + pad).astype(np.float32), row.astype(np.float32),
                            interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return colours, hit

    # -- API --
    def render(self, true_time_ns: int | None) -> np.ndarray:
        """The camera's image at a true instant.

        Args:
            true_time_ns: the time the stopwatch shows (ns since the epoch, 1 ms resolution);
                None = the stopwatch switched off.

        With the person the figure is posed at ``true_time_ns`` (``sim.person``; None poses it
        at walk time 0 with the stopwatch off) and rasterised over the wall and the stopwatch.

        Returns:
            (H, W, 3) uint8 RGB.
        """
        if not self._person:
            return self._with_stopwatch(self._static, true_time_ns, with_subject=True)
        out = self._with_stopwatch(self._background_static, true_time_ns, with_subject=False)
        raster = self._person_at(true_time_ns)[1]
        if raster is None:
            return out
        s = self.supersample
        x0, y0, x1, y1 = raster.box
        base = self._plane_ss[y0 * s:y1 * s, x0 * s:x1 * s].copy()
        if self._sw_box is not None:
            # Where the figure's box meets the display's, its subsamples show the display.
            sx0, sy0, sx1, sy1 = self._sw_box
            ix0, iy0, ix1, iy1 = max(x0, sx0), max(y0, sy0), min(x1, sx1), min(y1, sy1)
            if ix1 > ix0 and iy1 > iy0:
                comp = self._stopwatch_ss(true_time_ns, with_subject=False)
                base[(iy0 - y0) * s:(iy1 - y0) * s, (ix0 - x0) * s:(ix1 - x0) * s] = \
                    comp[(iy0 - sy0) * s:(iy1 - sy0) * s, (ix0 - sx0) * s:(ix1 - sx0) * s]
        cv2.copyTo(raster.colour, raster.hit.view(np.uint8), base)          # in place; 2x faster than base[hit] = ...
        out[y0:y1, x0:x1] = np.clip(np.rint(_box_down(base.astype(np.float32), s)), 0, 255).astype(np.uint8)
        return out

    def background(self, true_time_ns: int | None = None) -> np.ndarray:
        """The view without the subject (plane and stopwatch), (H, W, 3) uint8 RGB."""
        return self._with_stopwatch(self._background_static, true_time_ns, with_subject=False)

    def subject_mask(self, true_time_ns: int | None = None) -> np.ndarray:
        """(H, W) uint8 anti-aliased coverage of the subject, 0..255 (255 = all subsamples hit it).

        ``true_time_ns`` poses the person (required: it moves); the cylinder ignores it.
        """
        if not self._person:
            return self._mask.copy()
        _require_instant(true_time_ns, "subject_mask")
        w, h = self.image_size_wh
        mask = np.zeros((h, w), np.uint8)
        raster = self._person_at(true_time_ns)[1]
        if raster is not None:
            x0, y0, x1, y1 = raster.box
            cover = _box_down(raster.hit.astype(np.float32), self.supersample)
            mask[y0:y1, x0:x1] = np.clip(np.rint(cover * 255), 0, 255).astype(np.uint8)
        return mask

    def depth(self, true_time_ns: int | None = None) -> np.ndarray:
        """(H, W) float32 depth at the pixel centres: camera z (metres) of the nearest surface, inf where none.

        The subject (the person posed at ``true_time_ns``, required; or the cylinder) where it
        covers the pixel centre, else the wall (the stopwatch lies on it).
        """
        w, h = self.image_size_wh
        scene, C = self.scene, self.camera.center
        Xn, Yn = self._norm_grid(0, 0, w, h, 1)
        d = np.stack([Xn, Yn, np.ones_like(Xn)], axis=-1) @ self.camera.R     # camera z of d is 1
        n, p0 = scene.plane.normal, scene.plane.point
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (n @ (p0 - C)) / (d @ n)
        out = np.where(lam > 0, lam, np.inf).astype(np.float32)
        if self._person:
            _require_instant(true_time_ns, "depth")
            verts = self._person_at(true_time_ns)[0]
            box = person_mod.mesh_box(self.camera, verts)
            if box is not None:
                model = person_mod.load_person()
                r = person_mod.rasterize_mesh(self.camera, verts, model.triangles, model.uv, model.texture, box, 1)
                x0, y0, x1, y1 = box
                out[y0:y1, x0:x1] = np.minimum(out[y0:y1, x0:x1], r.depth_m)
        elif self._subject_box is not None:
            x0, y0, x1, y1 = self._subject_box
            z, _ = self._cast_cylinder(x0, y0, x1, y1, 1, depth=True)
            out[y0:y1, x0:x1] = np.minimum(out[y0:y1, x0:x1], z.astype(np.float32))
        return out

    def subject_vertices(self, true_time_ns: int | None = None) -> np.ndarray | None:
        """(V, 3) world vertices (metres) of the person posed at ``true_time_ns``; None for the cylinder."""
        if not self._person:
            return None
        _require_instant(true_time_ns, "subject_vertices")
        return self._person_at(true_time_ns)[0].copy()

    def _person_at(self, true_time_ns: int | None) -> tuple[np.ndarray, person_mod.MeshRaster | None]:
        """The person's world vertices and raster at an instant (the last instant is cached)."""
        t = 0 if true_time_ns is None else int(true_time_ns)
        if self._person_cache is None or self._person_cache[0] != t:
            model = person_mod.load_person()
            verts = person_mod.person_vertices(t, self.scene.motion_speed, model)
            box = person_mod.mesh_box(self.camera, verts)
            raster = None if box is None else person_mod.rasterize_mesh(
                self.camera, verts, model.triangles, model.uv, model.texture, box, self.supersample)
            self._person_cache = (t, verts, raster)
        return self._person_cache[1], self._person_cache[2]

    def stopwatch_quad(self) -> np.ndarray:
        """(4, 2) float pixel corners of the stopwatch: top-left, top-right, bottom-right, bottom-left."""
        return self._quad.copy()

    def _stopwatch_ss(self, true_time_ns: int | None, with_subject: bool) -> np.ndarray:
        """The subsamples of the stopwatch's bounding box, display composited: (h*s, w*s, 3) uint8."""
        base_ss, w_face, w_base = self._sw_layers[with_subject]
        face = draw_stopwatch(true_time_ns, self._face_wh)
        # Straight (not premultiplied) face colours; the coverage is in w_face.
        warped = cv2.remap(face, self._sw_map_x, self._sw_map_y, interpolation=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
        return cv2.blendLinear(warped, base_ss, w_face, w_base)

    def _with_stopwatch(self, static: np.ndarray, true_time_ns: int | None, with_subject: bool) -> np.ndarray:
        """``static`` with the stopwatch's bounding box re-rendered from its subsamples."""
        out = static.copy()
        if self._sw_box is None:
            return out
        comp = self._stopwatch_ss(true_time_ns, with_subject)
        x0, y0, x1, y1 = self._sw_box
        out[y0:y1, x0:x1] = cv2.resize(comp, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        return out
