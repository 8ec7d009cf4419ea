"""The virtual camera path of the bullet-time video (paper, section 3.4).

Positions: on an arc rig (``layout == "arc"``), uniform along the rig's x axis from the
leftmost to the rightmost camera, with the rig-frame y and z given by cubic splines through
the real camera centres. On a rig that surrounds the subject (``layout == "ring"``), uniform
in azimuth around the subject's vertical axis (through the cylinder proxy's centre), along an
arc of adjacent cameras or a full loop, with the radius and the height given by cubic splines
of the azimuth (periodic for the loop).

Orientations: the paper's Gaussian weights on the distance from the virtual centre to each
real camera centre, ``w_i = exp(-d_i^2 / (2 sigma^2))``; the weighted sum of rotation matrices
is projected back onto SO(3) (SVD, the nearest rotation in the Frobenius norm). With the
default ``exact=True`` the small residual between that average and the real rotation at each
real camera is interpolated along the path and applied, so a virtual camera placed at a real
camera's position reproduces that camera exactly. ``orientation="look-at"`` aims every virtual
camera at the foreground centre instead, with the image's y axis down the world's ``up``.
``orientation="subject"`` aims at ``target`` (the subject's centre) with the same residual
correction as ``exact``: it passes through the real rotations and, between cameras far apart
(a Gaussian average of rotations 90 degrees apart looks past the subject), keeps the subject
where the neighbouring cameras have it.

Pace: ``"uniform"`` in the path coordinate, or ``"dwell"``: within each span between two real
cameras the coordinate goes ``t - DWELL_STRENGTH sin(2 pi t) / (2 pi)``, slow (0.15x) at the
real cameras, where the views are photographs, and fast (1.85x) half-way, where no camera
supports the view (a wide rig).

Intrinsics: the real cameras' intrinsics, normalised by their image sizes, blended with the
same two-nearest-camera weights the renderer uses, and scaled to the output size.

Convention:
    Virtual cameras are ``viewsynth.camera.CameraModel`` with cam_from_world ``R``, ``t`` and
    no lens distortion. ``sources[k]`` are indices into ``order`` of the two real cameras
    nearest to virtual camera ``k`` (nearest first) and ``weights[k]`` their blending weights
    (sum 1, ``d_other / (d_near + d_other)``: 1 for a camera at the virtual camera's position).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from viewsynth.camera import CameraModel
from viewsynth.scene import ShotGeometry

EASINGS = ("none", "smoothstep", "sine")
ORIENTATIONS = ("gaussian", "look-at", "subject")
PACES = ("uniform", "dwell")
DWELL_STRENGTH = 0.85  # speed 1 - 0.85 at a real camera, 1 + 0.85 half-way between two


class PathError(ValueError):
    """The path cannot be built from the given cameras or options."""


@dataclass
class VirtualPath:
    """A sequence of virtual cameras and the real cameras each one is rendered from.

    Attributes:
        cameras: (l,) virtual cameras, names ``v0000``, ``v0001``, ...
        order: real camera ids the path runs through, in path order.
        sources: (l, 2) int, indices into ``order`` of the nearest and second-nearest real camera.
        weights: (l, 2) float, their blending weights (rows sum to 1).
        s: (l,) path parameter in [0, 1] after loop and easing (0 = first camera of ``order``).
        sigma: the Gaussian width used for the orientations, world units.
        layout: ``"arc"`` or ``"ring"``; ``closed`` is True for a full loop around a ring.
    """

    cameras: list[CameraModel]
    order: list[str]
    sources: np.ndarray
    weights: np.ndarray
    s: np.ndarray
    sigma: float
    layout: str
    closed: bool = False
    orientation: str = "gaussian"
    options: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def centers(self) -> np.ndarray:
        """(l, 3) virtual camera centres, world coordinates."""
        return np.array([c.center for c in self.cameras])

    def switch_frames(self) -> np.ndarray:
        """Indices k where the nearest real camera of frame k differs from frame k - 1."""
        near = self.sources[:, 0]
        return np.nonzero(near[1:] != near[:-1])[0] + 1


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to ``M`` in the Frobenius norm (SVD, determinant forced to +1).

    Args:
        M: (3, 3) matrix, e.g. a weighted sum of rotation matrices.

    Returns:
        (3, 3) orthonormal matrix with determinant 1.
    """
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (3, 3):
        raise ValueError(f"project_to_so3 expects a (3, 3) matrix, got {M.shape}")
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def gaussian_rotation(center: np.ndarray, real_centers: np.ndarray, real_R: np.ndarray, sigma: float) -> np.ndarray:
    """The paper's orientation: Gaussian-weighted sum of the real rotations, projected onto SO(3).

    Args:
        center: (3,) virtual camera centre.
        real_centers: (N, 3) real camera centres.
        real_R: (N, 3, 3) real cam_from_world rotations.
        sigma: Gaussian width, world units (> 0).

    Returns:
        (3, 3) cam_from_world rotation.
    """
    d2 = np.sum((np.asarray(real_centers) - np.asarray(center)[None]) ** 2, axis=1)
    # Subtract the smallest exponent so a far-away virtual camera does not underflow to 0 weights.
    w = np.exp(-(d2 - d2.min()) / (2.0 * sigma**2))
    return project_to_so3(np.tensordot(w / w.sum(), real_R, axes=1))


def look_at_rotation(center: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """cam_from_world rotation of a camera at ``center`` looking at ``target``, image y along -up."""
    z = np.asarray(target, float) - np.asarray(center, float)
    z /= np.linalg.norm(z)
    y = -np.asarray(up, float)
    y = y - (y @ z) * z
    if np.linalg.norm(y) < 1e-9:
        raise PathError("look-at: the view direction is parallel to the up vector")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z])


def _ease(u: np.ndarray, easing: str) -> np.ndarray:
    if easing == "none":
        return u
    if easing == "smoothstep":
        return u * u * (3.0 - 2.0 * u)
    if easing == "sine":
        return 0.5 - 0.5 * np.cos(np.pi * u)
    raise PathError(f"unknown easing {easing!r}; choose one of {', '.join(EASINGS)}")


def path_parameter(n_frames: int, loop: bool = False, easing: str = "none") -> np.ndarray:
    """(n_frames,) parameter in [0, 1]: 0 -> 1, or 0 -> 1 -> 0 with ``loop``, eased."""
    if n_frames < 1:
        raise PathError(f"the path needs at least one frame, got {n_frames}")
    if n_frames == 1:
        return np.zeros(1)
    u = np.linspace(0.0, 1.0, n_frames)
    if loop:
        u = 1.0 - np.abs(2.0 * u - 1.0)
    return _ease(u, easing)


def dwell_coordinate(coord: np.ndarray, knots: np.ndarray, strength: float = DWELL_STRENGTH) -> np.ndarray:
    """The path coordinate re-paced to dwell at the real cameras.

    Args:
        coord: (N,) path coordinates (rig x or azimuth, radians), uniform in time.
        knots: (M,) the real cameras' coordinates, in either order.
        strength: 0 (uniform) .. <1; the speed is ``1 - strength`` at a knot and ``1 + strength``
            half-way between two.

    Returns:
        (N,) coordinates with the same ends and knots, ``t - strength sin(2 pi t) / (2 pi)``
        within each span (t in [0, 1] from one knot to the next).
    """
    ks = np.sort(np.asarray(knots, float))
    j = np.clip(np.searchsorted(ks, coord, side="right") - 1, 0, len(ks) - 2)
    span = ks[j + 1] - ks[j]
    t = np.clip((coord - ks[j]) / np.where(span == 0, 1.0, span), 0.0, 1.0)
    t = t - strength * np.sin(2.0 * np.pi * t) / (2.0 * np.pi)
    return ks[j] + t * span


def _blend_sources(center: np.ndarray, real_centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(real_centers - center[None], axis=1)
    if len(d) == 1:
        return np.array([0, 0]), np.array([1.0, 0.0])
    i0, i1 = np.argsort(d, kind="stable")[:2]
    tot = d[i0] + d[i1]
    w0 = 1.0 if tot == 0 else d[i1] / tot
    return np.array([i0, i1]), np.array([w0, 1.0 - w0])


def _normalised_intrinsics(cam: CameraModel) -> np.ndarray:
    w, h = cam.image_size_wh
    K = cam.K
    return np.array([K[0, 0] / w, K[1, 1] / h, K[0, 2] / w, K[1, 2] / h, K[0, 1] / w])


def _intrinsics_from(norm: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    w, h = size_wh
    return np.array([[norm[0] * w, norm[4] * w, norm[2] * w], [0.0, norm[1] * h, norm[3] * h], [0.0, 0.0, 1.0]])


def _ring_frame(geometry: ShotGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) and rows (e1, e2, up) of the frame the ring's azimuth is measured in."""
    a = np.asarray(geometry.up, float)
    a = a / np.linalg.norm(a)
    ref = np.asarray(geometry.rig_from_world, float)[0]
    e1 = ref - (ref @ a) * a
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.eye(3)[np.argmin(np.abs(a))]
        e1 = e1 - (e1 @ a) * a
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    return geometry.cylinder.center.copy(), np.stack([e1, e2, a])


def make_path(
    geometry: ShotGeometry,
    n_frames: int | None = None,
    duration_s: float | None = None,
    fps: float = 30.0,
    sigma: float | None = None,
    orientation: str = "gaussian",
    loop: bool = False,
    easing: str = "none",
    image_size_wh: tuple[int, int] | None = None,
    cameras: list[str] | None = None,
    full_loop: bool | None = None,
    exact: bool = True,
    target: np.ndarray | None = None,
    pace: str = "uniform",
) -> VirtualPath:
    """Build the virtual camera path.

    Args:
        geometry: the shot's cameras, order, layout, proxies and rig frame.
        n_frames: number of virtual cameras l; or give ``duration_s`` (l = round(duration_s * fps)).
        sigma: Gaussian width for the orientations, world units; default half the median
            distance between adjacent cameras.
        orientation: ``"gaussian"`` (paper) or ``"look-at"`` (aim at the cylinder centre).
        loop: go there and back (the parameter runs 0 -> 1 -> 0).
        easing: ``"none"``, ``"smoothstep"`` or ``"sine"`` (ease in and out).
        image_size_wh: output size; default the most common real image size.
        cameras: the real cameras to fly through, in path order; default ``geometry.order``.
            On a ring they must be adjacent in the ring order.
        full_loop: on a ring, go all the way round (back to the first camera); default True
            when ``cameras`` is not given and the ring has at least 3 cameras.
        exact: correct the Gaussian average so the path passes through the real rotations.
        target: (3,) world point ``"subject"`` aims at; default the cylinder's centre.
        pace: ``"uniform"`` or ``"dwell"`` (slow at the real cameras, fast between them).

    Returns:
        The ``VirtualPath``.
    """
    if orientation not in ORIENTATIONS:
        raise PathError(f"unknown orientation {orientation!r}; choose one of {', '.join(ORIENTATIONS)}")
    if pace not in PACES:
        raise PathError(f"unknown pace {pace!r}; choose one of {', '.join(PACES)}")
    if n_frames is None:
        if duration_s is None:
            raise PathError("give the number of frames or a duration")
        n_frames = int(round(float(duration_s) * float(fps)))
    n_frames = int(n_frames)
    order = list(cameras) if cameras else list(geometry.order)
    missing = [c for c in order if c not in geometry.cameras]
    if missing:
        raise PathError(f"cameras not in the geometry: {', '.join(missing)}")
    if len(order) < 2:
        raise PathError(f"a path needs at least 2 cameras, got {len(order)}")
    layout = geometry.layout
    if layout not in ("arc", "ring"):
        raise PathError(f"unknown layout {layout!r} (expected 'arc' or 'ring')")
    if full_loop is None:
        full_loop = layout == "ring" and not cameras and len(order) >= 3
    if full_loop and layout != "ring":
        raise PathError("a full loop needs a ring layout")
    real = [geometry.cameras[c] for c in order]
    C = np.array([c.center for c in real])
    Rs = np.array([c.R for c in real])
    u = path_parameter(n_frames, loop, easing)

    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation

    if layout == "arc":
        rig = np.asarray(geometry.rig_from_world, float)
        P = (C - np.asarray(geometry.rig_origin, float)[None]) @ rig.T
        x = P[:, 0]
        if np.any(np.diff(x) <= 0):
            raise PathError("arc cameras must be strictly left to right along the rig's x axis: "
                            f"x = {np.round(x, 4).tolist()} for {order}")
        bc = "natural" if len(x) >= 3 else "not-a-knot"
        sy, sz = CubicSpline(x, P[:, 1], bc_type=bc), CubicSpline(x, P[:, 2], bc_type=bc)
        knots = x  # path coordinate of each real camera
        coord = x[0] + u * (x[-1] - x[0])

        def position(q: np.ndarray) -> np.ndarray:
            Pq = np.stack([q, sy(q), sz(q)], axis=-1)
            return Pq @ rig + np.asarray(geometry.rig_origin, float)[None]
    else:
        origin, F = _ring_frame(geometry)
        L = (C - origin[None]) @ F.T
        phi = np.unwrap(np.arctan2(L[:, 1], L[:, 0]))
        steps = np.diff(phi)
        if np.any(steps == 0) or not (np.all(steps > 0) or np.all(steps < 0)):
            raise PathError(f"ring cameras {order} are not in azimuth order (steps {np.degrees(steps).round(1).tolist()} deg)")
        if np.any(np.abs(steps) > np.pi):
            raise PathError("adjacent ring cameras are more than 180 degrees apart")
        rho, hgt = np.hypot(L[:, 0], L[:, 1]), L[:, 2]
        if full_loop:
            sgn = np.sign(steps[0])
            if abs(phi[-1] - phi[0]) >= 2 * np.pi:
                raise PathError("ring cameras wrap more than once")
            knots = np.append(phi, phi[0] + sgn * 2 * np.pi)
            rho_k, h_k = np.append(rho, rho[0]), np.append(hgt, hgt[0])
            if sgn < 0:
                knots, rho_k, h_k = knots[::-1], rho_k[::-1], h_k[::-1]
            sr, sh = CubicSpline(knots, rho_k, bc_type="periodic"), CubicSpline(knots, h_k, bc_type="periodic")
            if sgn < 0:
                knots = knots[::-1]
            coord = phi[0] + u * (knots[-1] - phi[0])
        else:
            kx, ry, hy = (phi, rho, hgt) if steps[0] > 0 else (phi[::-1], rho[::-1], hgt[::-1])
            bc = "natural" if len(kx) >= 3 else "not-a-knot"
            sr, sh = CubicSpline(kx, ry, bc_type=bc), CubicSpline(kx, hy, bc_type=bc)
            knots = phi
            coord = phi[0] + u * (phi[-1] - phi[0])

        def position(q: np.ndarray) -> np.ndarray:
            Lq = np.stack([sr(q) * np.cos(q), sr(q) * np.sin(q), sh(q)], axis=-1)
            return Lq @ F + origin[None]

    spacing = np.linalg.norm(np.diff(np.vstack([C, C[:1]]) if full_loop else C, axis=0), axis=1)
    if sigma is None:
        sigma = 0.5 * float(np.median(spacing))
    sigma = float(sigma)
    if not sigma > 0:
        raise PathError(f"sigma must be positive, got {sigma}")

    if pace == "dwell":
        coord = dwell_coordinate(np.asarray(coord, float), np.asarray(knots, float))
    centers = position(np.asarray(coord, float))
    aim = geometry.cylinder.center if target is None else np.asarray(target, float)
    if orientation == "look-at":
        rots = np.array([look_at_rotation(c, aim, geometry.up) for c in centers])
    else:
        if orientation == "subject":
            def base(c: np.ndarray) -> np.ndarray:
                return look_at_rotation(c, aim, geometry.up)
        else:
            def base(c: np.ndarray) -> np.ndarray:
                return gaussian_rotation(c, C, Rs, sigma)
        rots = np.array([base(c) for c in centers])
        if exact or orientation == "subject":
            # Residual E_i = R_i G_i^T at each real camera, interpolated along the path coordinate.
            G = np.array([base(C[i]) for i in range(len(C))])
            rv = Rotation.from_matrix(Rs @ np.transpose(G, (0, 2, 1))).as_rotvec()
            kq, kr = np.asarray(knots, float), rv
            if full_loop:
                kr = np.vstack([rv, rv[:1]])
            if kq[0] > kq[-1]:
                kq, kr = kq[::-1], kr[::-1]
            if len(kq) >= 3:
                spl = CubicSpline(kq, kr, axis=0, bc_type="periodic" if full_loop else "natural")
                corr = spl(coord)
            else:
                corr = np.stack([np.interp(coord, kq, kr[:, j]) for j in range(3)], axis=1)
            rots = Rotation.from_rotvec(corr).as_matrix() @ rots
            rots = np.array([project_to_so3(R) for R in rots])

    sizes = [c.image_size_wh for c in real]
    if image_size_wh is None:
        image_size_wh = max(set(sizes), key=sizes.count)
    image_size_wh = (int(image_size_wh[0]), int(image_size_wh[1]))
    norm_k = np.array([_normalised_intrinsics(c) for c in real])

    vcams, sources, weights = [], [], []
    for k, (c, R) in enumerate(zip(centers, rots)):
        src, w = _blend_sources(c, C)
        nk = w[0] * norm_k[src[0]] + w[1] * norm_k[src[1]]
        K = _intrinsics_from(nk, image_size_wh)
        vcams.append(CameraModel(f"v{k:04d}", image_size_wh, K, np.zeros(5), R, -R @ c))
        sources.append(src)
        weights.append(w)
    return VirtualPath(
        cameras=vcams, order=order, sources=np.array(sources, dtype=int), weights=np.array(weights),
        s=u, sigma=sigma, layout=layout, closed=bool(full_loop), orientation=orientation,
        options={"loop": loop, "easing": easing, "exact": exact, "n_frames": n_frames, "pace": pace},
    )
