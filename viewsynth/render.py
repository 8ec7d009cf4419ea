"""Two-pass proxy rendering of a virtual view (paper, section 3.4), blended from two real cameras.

Background pass: the inpainted background texture of a real camera mapped into the virtual view
through the plane proxy (a homography, ``cv2.warpPerspective``; a ray map and ``cv2.remap``
through the floor-and-wall room or when the virtual camera has lens distortion, computed on a
coarse grid and exact only near its creases, ``coarse_maps``). Foreground pass: the virtual camera's rays are
intersected with the cylinder proxy (the surface nearest the virtual camera), the hits are
projected into the real camera, and its foreground texture and mask (the alpha matte) are
sampled there (``cv2.remap``, bilinear). The foreground is alpha-blended over the background.

Beyond the paper, each virtual view is rendered from its two nearest real cameras with
weights that fall off with distance (``viewsynth.path``), so the video does not jump where the
nearest camera changes. Per pixel, a real camera that cannot see a cylinder point (it faces
away from that camera) or that does not see a background pixel (outside its image) hands its
weight to the other one.

Everything that depends only on the path (homographies, foreground ray maps in the cylinder's
bounding box, per-pixel foreground weights) is computed once by ``Renderer.plan``; rendering a
frame is then two ``warpPerspective``, two ``remap`` and a few blends.

Convention:
    Images are RGB ``uint8``. Real textures are undistorted once (``cv2.initUndistortRectifyMap``
    with the same K) when the camera has distortion, so all later mappings are pinhole.
    ``H_src_from_virtual`` maps virtual pixels to source pixels (``WARP_INVERSE_MAP``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from viewsynth.camera import CameraModel
from viewsynth.scene import Cylinder, Plane, homography_dst_from_src

INVALID_COORD = -16.0  # map value outside every image: BORDER_CONSTANT gives 0 there
BG_MAP_STEP_PX = 8  # the background's ray maps: exact on this grid, bilinear between (``coarse_maps``)
BG_MAP_TOL_PX = 1.0 / 32.0  # largest interpolation error kept: one step of the fixed-point maps remap uses


class RenderError(ValueError):
    """The renderer's inputs are inconsistent."""


# --------------------------------------------------------------------------- sources


@dataclass
class SourceView:
    """One real camera's textures, prepared once for rendering.

    Attributes:
        cam: the camera, pinhole (distortion already removed from the textures).
        bg: (H, W, 3) uint8 background RGB.
        valid: (H, W) uint8, 255 where the textures are valid (less than the frame after undistortion).
        fg4: (H, W, 4) uint8, foreground RGB premultiplied by alpha, and alpha (the mask).
        plane: the background plane used for this camera.
    """

    cam: CameraModel
    bg: np.ndarray
    valid: np.ndarray
    fg4: np.ndarray
    plane: Plane


def _check_image(name: str, img: np.ndarray, wh: tuple[int, int], channels: int | None) -> None:
    w, h = wh
    if img.shape[:2] != (h, w) or (channels is not None and (img.ndim != 3 or img.shape[2] != channels)) \
            or (channels is None and img.ndim != 2) or img.dtype != np.uint8:
        want = f"({h}, {w}{', ' + str(channels) if channels else ''}) uint8"
        raise RenderError(f"{name}: expected {want}, got {img.shape} {img.dtype}")


GAIN_KNEE = 224  # a gain under 1 rolls off from here so that the sensor's clipped 255 stays 255


def apply_gain(rgb: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """Multiply each channel of an RGB uint8 image by ``gain`` (3,), saturating (a LUT).

    A channel whose gain is under 1 is scaled up to ``GAIN_KNEE`` and then ramps linearly to
    255 at 255: a clipped white (its true value unknown, at or over 255) stays white instead of
    turning the gains' tint (a white figure pink in the sim's views), and values below the knee
    are scaled as before.
    """
    g = np.asarray(gain, dtype=np.float64).reshape(3)
    v = np.arange(256, dtype=np.float64)[:, None]
    scaled = v * g[None, :]
    knee = GAIN_KNEE * g[None, :]
    roll = knee + (v - GAIN_KNEE) * (255.0 - knee) / (255.0 - GAIN_KNEE)
    out = np.where((g[None, :] < 1.0) & (v > GAIN_KNEE), roll, scaled)
    lut = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    return cv2.LUT(rgb, lut.reshape(256, 1, 3))


def prepare_source(cam: CameraModel, fg_rgb: np.ndarray, alpha: np.ndarray, bg_rgb: np.ndarray,
                   plane: Plane, gain: np.ndarray | None = None, premultiplied: bool = False) -> SourceView:
    """Undistort, colour-correct and premultiply one real camera's textures.

    Args:
        cam: the real camera (its image size must match the textures).
        fg_rgb: (H, W, 3) uint8 foreground colours (the photo, or the RGB of ``<cam>_fg.png``).
        alpha: (H, W) uint8 soft mask 0..255 (255 = subject).
        bg_rgb: (H, W, 3) uint8 inpainted background.
        plane: this camera's background plane.
        gain: optional (3,) per-channel colour gain (``viewsynth.colormatch``).
        premultiplied: ``fg_rgb`` is already multiplied by alpha (e.g. ``photo - (1 - alpha) *
            background`` when the true background is known, which un-mixes anti-aliased edges).
    """
    wh = cam.image_size_wh
    _check_image(f"camera {cam.name} foreground", fg_rgb, wh, 3)
    _check_image(f"camera {cam.name} background", bg_rgb, wh, 3)
    _check_image(f"camera {cam.name} mask", alpha, wh, None)
    if gain is not None:
        fg_rgb, bg_rgb = apply_gain(fg_rgb, gain), apply_gain(bg_rgb, gain)
    bg3 = bg_rgb
    valid = np.full(alpha.shape, 255, np.uint8)
    pin, fg4, maps = undistort_foreground(cam, fg_rgb, alpha, premultiplied)
    if maps is not None:
        bg3 = cv2.remap(bg3, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        valid = cv2.remap(valid, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return SourceView(pin, np.ascontiguousarray(bg3), valid, fg4, plane)


def undistort_foreground(cam: CameraModel, fg_rgb: np.ndarray, alpha: np.ndarray, premultiplied: bool = False):
    """One camera's premultiplied RGBA foreground in its undistorted pinhole camera.

    Args:
        cam: the real camera (its image size must match).
        fg_rgb: (H, W, 3) uint8 colours; alpha: (H, W) uint8 0..255 (255 = subject).
        premultiplied: ``fg_rgb`` is already multiplied by alpha.

    Returns:
        (the pinhole camera (``cam`` itself without distortion), (H, W, 4) uint8 premultiplied
        RGBA, the ``cv2.remap`` maps from the pinhole to the real image or None without distortion).
    """
    if premultiplied:
        fg4 = np.dstack([fg_rgb, alpha])
    else:
        a = alpha.astype(np.uint16)
        fg4 = np.dstack([((fg_rgb.astype(np.uint16) * a[..., None] + 127) // 255).astype(np.uint8), alpha])
    if not np.any(cam.dist != 0):
        return cam, np.ascontiguousarray(fg4), None
    maps = undistortion_maps(cam)
    fg4 = cv2.remap(fg4, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return pinhole(cam), np.ascontiguousarray(fg4), maps


def undistortion_maps(cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps (CV_16SC2) from ``cam``'s undistorted pinhole image (same K, same size)
    to its real image: ``cv2.remap(image, *maps, ...)`` undistorts an image of ``cam``."""
    return cv2.initUndistortRectifyMap(cam.K, cam.dist, None, cam.K, cam.image_size_wh, cv2.CV_16SC2)


def pinhole(cam: CameraModel) -> CameraModel:
    """``cam`` without its lens distortion (the camera of an image undistorted by ``undistortion_maps``)."""
    return CameraModel(cam.name, cam.image_size_wh, cam.K, np.zeros(5), cam.R, cam.t)


# --------------------------------------------------------------------------- geometry


def pixel_rays(cam: CameraModel, roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """World directions (h, w, 3) of the rays through pixel centres of ``roi`` = (x0, y0, x1, y1).

    Lens distortion is honoured (``cv2.undistortPoints``).
    """
    w, h = cam.image_size_wh
    x0, y0, x1, y1 = roi if roi is not None else (0, 0, w, h)
    xs, ys = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
    return pixel_dirs(cam, xs, ys)


def pixel_dirs(cam: CameraModel, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """World directions (..., 3) (not normalised) of the rays through pixels ``(xs, ys)`` (...,)
    float64, any shape; lens distortion honoured (``cv2.undistortPoints``)."""
    if np.any(cam.dist != 0):
        pts = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
        n = cv2.undistortPoints(pts, cam.K, cam.dist).reshape(xs.shape + (2,))
        nx, ny = n[..., 0], n[..., 1]
    else:
        Ki = np.linalg.inv(cam.K)
        nx = Ki[0, 0] * xs + Ki[0, 1] * ys + Ki[0, 2]
        ny = Ki[1, 1] * ys + Ki[1, 2]
    # R^T (nx, ny, 1) by components: numpy's (N, 3) @ (3, 3) goes to a threaded BLAS gemm, many
    # times slower in wall time on a loaded machine
    R = cam.R
    return np.stack([R[0, j] * nx + R[1, j] * ny + R[2, j] for j in range(3)], axis=-1)


def intersect_cylinder(origin: np.ndarray, dirs: np.ndarray, cyl: Cylinder) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First intersection of rays with a closed cylinder (side and caps).

    Args:
        origin: (3,) ray origin.
        dirs: (..., 3) ray directions (any length).

    Returns:
        points (..., 3), outward normals (..., 3), hit (...,) bool.
    """
    a, c, r, hh = cyl.axis, cyl.center, cyl.radius, cyl.half_height
    w = np.asarray(origin, float) - c
    w_par = float(w @ a)
    w_perp = w - w_par * a
    d_par = dirs @ a
    d_perp = dirs - d_par[..., None] * a
    A = np.einsum("...i,...i->...", d_perp, d_perp)
    B = 2.0 * (d_perp @ w_perp)
    C = float(w_perp @ w_perp) - r * r
    disc = B * B - 4.0 * A * C
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = np.sqrt(np.maximum(disc, 0.0))
        best = np.full(A.shape, np.inf)
        for lam in ((-B - sq) / (2.0 * A), (-B + sq) / (2.0 * A)):
            ok = (disc >= 0) & (A > 1e-18) & (lam > 1e-9) & (np.abs(w_par + lam * d_par) <= hh)
            best = np.where(ok & (lam < best), lam, best)
        cap_sign = np.zeros(A.shape)
        for s in (1.0, -1.0):
            lam = (s * hh - w_par) / d_par
            q = w_perp + lam[..., None] * d_perp
            ok = (np.abs(d_par) > 1e-18) & (lam > 1e-9) & (np.einsum("...i,...i->...", q, q) <= r * r)
            take = ok & (lam < best)
            best = np.where(take, lam, best)
            cap_sign = np.where(take, s, cap_sign)
    hit = np.isfinite(best)
    lam = np.where(hit, best, 0.0)
    X = origin + lam[..., None] * dirs
    rel = X - c
    radial = rel - (rel @ a)[..., None] * a
    normal = np.where((cap_sign != 0)[..., None], cap_sign[..., None] * a, radial / r)
    return X, normal, hit


@dataclass
class PinholeCylinderHits:
    """First hits of a pinhole camera's pixel rays with a closed cylinder, over a ROI.

    For a pinhole camera the ray through pixel (x, y) is ``d = D @ (x, y, 1)`` with ``D =
    R^T K^-1``, so every dot product of ``d`` with a fixed vector is an affine function of the
    pixel, and ``|d|^2`` a quadratic one. The hits are kept as the ray parameter ``lam`` (the
    point is ``origin + lam * d``) on (h, w) float32 grids, never as (h, w, 3) point arrays:
    planning a frame this way is several times faster than ``intersect_cylinder`` on
    ``pixel_rays`` (same results to float32 precision; the tests compare them).

    Attributes:
        origin: (3,) the camera centre, world units.
        D: (3, 3) ``R^T K^-1`` (float64).
        xs: (1, w) float32 pixel x of the ROI's columns; ys: (h, 1) float32 pixel y of its rows.
        lam: (h, w) float32 ray parameter of the hit (0 where there is none).
        hit: (h, w) bool.
        cap_sign: (h, w) float32: 0 on the side, +1 / -1 on the top / bottom cap.
        A, B: (h, w) float32 ``|d_perp|^2`` and ``2 d_perp . w_perp`` (reused by ``faces``).
        cyl: the cylinder.
    """

    origin: np.ndarray
    D: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    lam: np.ndarray
    hit: np.ndarray
    cap_sign: np.ndarray
    A: np.ndarray
    B: np.ndarray
    cyl: Cylinder

    def field(self, v: np.ndarray) -> np.ndarray:
        """(h, w) float32 ``v . d`` for a fixed (3,) vector ``v``."""
        return _ray_field(self.D, v, self.xs, self.ys)

    def project(self, src: CameraModel) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Source pixel maps of the hits in pinhole camera ``src``.

        Returns:
            mx, my (h, w) float32 source pixel coordinates (``INVALID_COORD`` where the hit is
            missing or outside ``src``), inside (h, w) bool, faces (h, w) bool: the surface at
            the hit faces ``src`` (its outward normal points towards the source's centre).
        """
        lam = self.lam
        G = src.K @ src.R @ self.D  # homogeneous source pixel of d, per unit of lam
        c = src.K @ (src.R @ self.origin + src.t)
        p = [np.float32(c[i]) + lam * (np.float32(G[i, 0]) * self.xs + (np.float32(G[i, 1]) * self.ys + np.float32(G[i, 2])))
             for i in range(3)]
        z = p[2]
        ok = self.hit & (z > 1e-9)
        zi = np.float32(1.0) / np.where(ok, z, np.float32(1.0))
        u, v = p[0] * zi, p[1] * zi
        w, h = src.image_size_wh
        inside = ok & (u > -1) & (u < w) & (v > -1) & (v < h)
        bad = np.float32(INVALID_COORD)
        mx = np.where(inside, u, bad)
        my = np.where(inside, v, bad)
        # faces: outward normal . (src centre - X) > 0, with X = origin + lam d
        cyl, a = self.cyl, self.cyl.axis
        e = src.center - self.origin
        w_perp = (self.origin - cyl.center) - ((self.origin - cyl.center) @ a) * a
        e_perp = e - (e @ a) * a
        side = np.float32(w_perp @ e) + lam * (self.field(e_perp) - np.float32(0.5) * self.B) - lam * lam * self.A
        cap = self.cap_sign * (np.float32(a @ e) - lam * self.field(a))
        faces = np.where(self.cap_sign == 0, side > 0, cap > 0)
        return mx, my, inside, faces


def _ray_field(D: np.ndarray, v: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """(h, w) float32 ``v . (D @ (x, y, 1))`` over the grid of columns ``xs`` (1, w), rows ``ys`` (h, 1)."""
    c = np.asarray(v, float) @ D  # coefficients of x, y, 1
    return (np.float32(c[0]) * xs + (np.float32(c[1]) * ys + np.float32(c[2]))).astype(np.float32, copy=False)


def intersect_cylinder_pinhole(cam: CameraModel, cyl: Cylinder, roi: tuple[int, int, int, int]) -> PinholeCylinderHits:
    """``intersect_cylinder`` for the rays of a pinhole camera's pixels in ``roi`` = (x0, y0, x1, y1).

    Args:
        cam: a camera without lens distortion.
        cyl: the closed cylinder (side and caps).

    Returns:
        The hits as affine fields (``PinholeCylinderHits``).
    """
    if np.any(cam.dist != 0):
        raise RenderError(f"intersect_cylinder_pinhole needs a pinhole camera; {cam.name} has distortion")
    x0, y0, x1, y1 = roi
    xs = np.arange(x0, x1, dtype=np.float32)[None, :]
    ys = np.arange(y0, y1, dtype=np.float32)[:, None]
    D = cam.R.T @ np.linalg.inv(cam.K)
    o = np.asarray(cam.center, float)
    a, r, hh = cyl.axis, cyl.radius, cyl.half_height
    w = o - cyl.center
    w_par = float(w @ a)
    w_perp = w - w_par * a
    f32 = np.float32
    Dx, Dy, D0 = D[:, 0], D[:, 1], D[:, 2]
    # |d|^2 = |D0 + x Dx + y Dy|^2, separable apart from the xy term
    dd = ((f32(Dx @ Dx) * xs + f32(2 * Dx @ D0)) * xs + ((f32(Dy @ Dy) * ys + f32(2 * Dy @ D0)) * ys + f32(D0 @ D0))
          + f32(2 * Dx @ Dy) * (xs * ys))
    d_par = _ray_field(D, a, xs, ys)
    A = dd - d_par * d_par
    B = f32(2.0) * _ray_field(D, w_perp, xs, ys)
    C = f32(w_perp @ w_perp - r * r)
    disc = B * B - f32(4.0) * A * C
    inf = f32(np.inf)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        sq = np.sqrt(np.maximum(disc, f32(0.0)))
        inv2a = f32(0.5) / A
        usable = (disc >= 0) & (A > 1e-18)
        best = np.full(A.shape, inf, np.float32)
        for lam in ((-B - sq) * inv2a, (-B + sq) * inv2a):
            ok = usable & (lam > 1e-9) & (np.abs(f32(w_par) + lam * d_par) <= hh) & (lam < best)
            best = np.where(ok, lam, best)
        cap_sign = np.zeros(A.shape, np.float32)
        for s in (1.0, -1.0):
            lam = f32(s * hh - w_par) / d_par
            ok = (np.abs(d_par) > 1e-18) & (lam > 1e-9) & (C + lam * (B + lam * A) <= 0) & (lam < best)
            best = np.where(ok, lam, best)
            cap_sign = np.where(ok, f32(s), cap_sign)
    hit = np.isfinite(best)
    return PinholeCylinderHits(o, D, xs, ys, np.where(hit, best, f32(0.0)), hit, cap_sign, A, B, cyl)


def intersect_proxy(origin: np.ndarray, dirs: np.ndarray, cyl: Cylinder, depth_radius: float | None = None,
                    depth_plane: Plane | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The foreground proxy: the cylinder, or a slimmer depth surface inside its outline.

    With ``depth_radius`` < ``cyl.radius`` the cylinder only says which rays see the subject
    (its outline must hold the whole silhouette, arms out); the depth comes from a coaxial
    cylinder of ``depth_radius`` (the body), and rays that pass it inside the outer one take the
    point of their closest approach to the axis (a billboard through the axis, facing the ray),
    which joins the slim cylinder's outline continuously. A fat cylinder in front of a slim
    subject displaces it by (radius - true depth) x sin(angle between the cameras).

    With ``depth_plane`` the depth of every ray inside the cylinder's outline comes from that
    plane instead (``subject_plane``: a flat subject).

    Returns:
        points (..., 3), normals (..., 3), hit (...,) bool (as ``intersect_cylinder``).
    """
    if depth_plane is not None:
        _, _, hit_out = intersect_cylinder(origin, dirs, cyl)
        n, p0 = depth_plane.normal, depth_plane.point
        denom = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = ((p0 - origin) @ n) / denom
        ok = hit_out & np.isfinite(lam) & (lam > 0)
        X = origin + np.where(ok, lam, 0.0)[..., None] * dirs
        side = np.where((n @ (np.asarray(origin, float) - p0)) >= 0, 1.0, -1.0)
        normal = np.broadcast_to(side * n, X.shape)
        return X, normal, ok
    if depth_radius is None or depth_radius >= cyl.radius:
        return intersect_cylinder(origin, dirs, cyl)
    X_out, _, hit_out = intersect_cylinder(origin, dirs, cyl)
    slim = Cylinder(cyl.center, cyl.axis, max(float(depth_radius), 1e-9), cyl.half_height)
    X, normal, hit = intersect_cylinder(origin, dirs, slim)
    a = cyl.axis
    w = np.asarray(origin, float) - cyl.center
    w_perp = w - (w @ a) * a
    d_perp = dirs - (dirs @ a)[..., None] * a
    dd = np.maximum(np.einsum("...i,...i->...", d_perp, d_perp), 1e-18)
    lam = -(d_perp @ w_perp) / dd
    skirt = hit_out & ~hit & (lam > 0)
    Xs = origin + lam[..., None] * dirs
    ns = -d_perp / np.sqrt(dd)[..., None]
    X = np.where(skirt[..., None], Xs, X)
    normal = np.where(skirt[..., None], ns, normal)
    return X, normal, hit | skirt


def visible_points(points: np.ndarray, cam: CameraModel, cell_px: int | None = None, tol: float = 0.02) -> np.ndarray:
    """(N,) bool: points not hidden behind nearer points in ``cam`` (a coarse z-buffer).

    A point is kept when its depth is within ``tol`` (relative) of the nearest point that falls
    into the same image cell; by default the cells hold about six points each on average.
    """
    uv, z = cam.project(points, distort=False)
    w, h = cam.image_size_wh
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    if cell_px is None:
        if ok.sum() < 2:
            return ok
        span = np.ptp(uv[ok], axis=0) + 1.0
        cell_px = int(max(4, np.sqrt(span[0] * span[1] * 6.0 / ok.sum())))
    cells = np.full(len(points), -1, np.int64)
    gw = w // cell_px + 1
    cells[ok] = (uv[ok, 1] // cell_px).astype(np.int64) * gw + (uv[ok, 0] // cell_px).astype(np.int64)
    nearest = np.full((h // cell_px + 1) * gw, np.inf)
    np.minimum.at(nearest, cells[ok], z[ok])
    vis = np.zeros(len(points), bool)
    vis[ok] = z[ok] <= nearest[cells[ok]] * (1.0 + tol)
    return vis


def subject_plane(points_fg: np.ndarray, cams: list[CameraModel], cyl: Cylinder, max_thickness: float = 0.6,
                  min_points: int = 30) -> Plane | None:
    """A plane through the foreground points that ``cams`` all see, if they are flat enough.

    Some subjects (a figurine's flat side, a relief) are far better described, as the cameras
    near a view see them, by a plane than by the cylinder's front surface. The plane is fitted
    (SVD) to the points inside the cylinder visible in every camera of ``cams``; it is returned
    only when their thickness (third singular value over the second) is below ``max_thickness``.

    Returns:
        The plane (normal towards the first camera) or None.
    """
    P = np.asarray(points_fg, float).reshape(-1, 3)
    if len(P) < min_points:
        return None
    rel = P - cyl.center
    along = rel @ cyl.axis
    radial = np.linalg.norm(rel - along[:, None] * cyl.axis, axis=1)
    P = P[(radial <= cyl.radius) & (np.abs(along) <= cyl.half_height)]
    if len(P) < min_points:
        return None
    vis = np.ones(len(P), bool)
    for cam in cams:
        vis &= visible_points(P, cam)
    P = P[vis]
    if len(P) < min_points:
        return None
    c = P.mean(axis=0)
    _, sv, vt = np.linalg.svd(P - c, full_matrices=False)
    if sv[2] > max_thickness * sv[1]:
        return None
    n = vt[2]
    if n @ (cams[0].center - c) < 0:
        n = -n
    return Plane(c, n)


def cylinder_roi(cam: CameraModel, cyl: Cylinder, margin_px: int = 2) -> tuple[int, int, int, int] | None:
    """Bounding box (x0, y0, x1, y1) of the cylinder in ``cam``'s image; the full image if it
    reaches behind the camera; None if it is entirely outside the image."""
    w, h = cam.image_size_wh
    a = cyl.axis
    e1 = np.cross(a, np.eye(3)[np.argmin(np.abs(a))])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    t = np.linspace(0, 2 * np.pi, 96, endpoint=False)
    ring = cyl.radius * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
    pts = np.vstack([cyl.center + ring + s * cyl.half_height * a for s in (-1.0, 0.0, 1.0)])
    uv, z = cam.project(pts, distort=False)
    if np.any(z <= 1e-9):
        return (0, 0, w, h)
    if np.any(cam.dist != 0):  # distortion can move the outline; be generous
        margin_px += int(0.05 * max(w, h))
    x0 = int(np.floor(uv[:, 0].min())) - margin_px
    y0 = int(np.floor(uv[:, 1].min())) - margin_px
    x1 = int(np.ceil(uv[:, 0].max())) + margin_px + 1
    y1 = int(np.ceil(uv[:, 1].max())) + margin_px + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 <= x0 or y1 <= y0:
        return None
    return (x0, y0, x1, y1)


def _project_map(src: CameraModel, X: np.ndarray, valid: np.ndarray,
                 in_frame: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source pixel coordinates (float32 maps) of world points X (h, w, 3) and where they are
    valid: in front of ``src`` and, with ``in_frame``, inside its frame (else the maps keep the
    coordinates outside it, which ``cv2.remap``'s constant border turns into nothing); not valid
    -> ``INVALID_COORD``."""
    R, t = src.R, src.t  # by components, as in ``pixel_dirs``
    x, y, z = (R[i, 0] * X[..., 0] + R[i, 1] * X[..., 1] + R[i, 2] * X[..., 2] + t[i] for i in range(3))
    ok = valid & (z > 1e-9)
    zi = 1.0 / np.where(ok, z, 1.0)
    K = src.K
    u = (K[0, 0] * x + K[0, 1] * y) * zi + K[0, 2]
    v = K[1, 1] * y * zi + K[1, 2]
    w, h = src.image_size_wh
    inside = ok & (u > -1) & (u < w) & (v > -1) & (v < h) if in_frame else ok
    mx = np.where(inside, u, INVALID_COORD).astype(np.float32)
    my = np.where(inside, v, INVALID_COORD).astype(np.float32)
    return mx, my, inside


_CROSS_3X3 = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)


def _second_difference(f: np.ndarray, label: np.ndarray) -> np.ndarray:
    """(K, h, w) ``|f(x+1) - 2 f(x) + f(x-1)| + |f(y+1) - 2 f(y) + f(y-1)|`` on a node grid
    (K, h, w), each term 0 where its three nodes do not share one valid label; the edge nodes
    take their neighbour's."""
    def term(f0, f1, f2, l0, l1, l2):
        return np.where((l0 == l1) & (l2 == l1) & (l1 > 0), np.abs(f2 - 2 * f1 + f0), np.float32(0))

    dx = term(f[:, :, :-2], f[:, :, 1:-1], f[:, :, 2:], label[:, :, :-2], label[:, :, 1:-1], label[:, :, 2:])
    dy = term(f[:, :-2], f[:, 1:-1], f[:, 2:], label[:, :-2], label[:, 1:-1], label[:, 2:])
    return np.pad(dx, ((0, 0), (0, 0), (1, 1)), mode="edge") + np.pad(dy, ((0, 0), (1, 1), (0, 0)), mode="edge")


def _cell_corners(a: np.ndarray, op) -> np.ndarray:
    """(..., h - 1, w - 1): ``op`` (a binary ufunc) folded over each cell's four corner nodes of (..., h, w)."""
    return op(op(a[..., :-1, :-1], a[..., 1:, :-1]), op(a[..., :-1, 1:], a[..., 1:, 1:]))


def coarse_maps(exact, size_wh: tuple[int, int], step_px: int = BG_MAP_STEP_PX,
                tol_px: float = BG_MAP_TOL_PX, frames_wh: list[tuple[int, int]] | None = None) -> np.ndarray:
    """Remap maps of a mapping that is smooth between creases, from a coarse grid.

    The grid's nodes are the pixel corners ``(j * step_px - 0.5, i * step_px - 0.5)``, so the
    frame's edges are nodes. A cell (``step_px`` square) is interpolated bilinearly from its
    four nodes (``cv2.resize`` INTER_LINEAR: exactly bilinear in float32, its half-pixel centres
    matching these nodes) when, for every map, its nodes share one label, none of its four edge
    neighbours has mixed labels (the tip of a region may lie between nodes), and the bilinear
    bound ``step^2 / 8 (max |f_xx| + max |f_yy|)``, with the second derivatives read off the
    nodes' second differences, is under ``tol_px``; the other cells' pixels are computed exactly.
    With ``frames_wh`` the bound is not asked of a map in a cell whose four nodes all lie
    ``step_px`` or more outside that map's image on one side: bilinear values stay there (a convex
    combination), where a remap with a constant border takes nothing whatever their error.

    Args:
        exact: ``(xs, ys) -> (mx, my, label)``: for pixel coordinates (S) float64 of any shape
            S, the maps (K, *S) float32 into K images (``INVALID_COORD`` where invalid) and
            (K, *S) uint8 labels: 0 = invalid, else the smooth piece (e.g. floor or wall).
        size_wh: (W, H) of the maps.
        step_px: the grid's spacing, even.
        tol_px: the largest interpolation error accepted, pixels of the maps' values.
        frames_wh: the K images' (W, H), or None (the bound everywhere).

    Returns:
        K (H, W, 2) float32 maps (x, y), for ``cv2.convertMaps`` or ``cv2.remap`` (views into
        the upsampled grids: a copy to one array was a tenth of the time).
    """
    w, h = size_wh
    s = int(step_px)
    if s < 2 or s % 2:
        raise RenderError(f"step_px must be even and >= 2, got {step_px}")
    gcw, gch = -(-w // s), -(-h // s)  # cells
    gx, gy = np.meshgrid(np.arange(gcw + 1) * float(s) - 0.5, np.arange(gch + 1) * float(s) - 0.5)
    mx, my, lab = exact(gx, gy)
    n_maps = len(lab)
    # cells whose nodes disagree, and their edge neighbours (a region's tip inside a cell leaves
    # it through an edge)
    c = lab[:, :-1, :-1]
    mixed = np.any((c != lab[:, 1:, :-1]) | (c != lab[:, :-1, 1:]) | (c != lab[:, 1:, 1:]), axis=0)
    exact_cell = cv2.dilate(mixed.view(np.uint8), _CROSS_3X3).view(bool)
    # the bilinear bound, the second derivatives from the nodes' second differences
    est = np.maximum(_second_difference(mx, lab), _second_difference(my, lab)) * np.float32(1.0 / 8.0)
    est_cell = _cell_corners(est, np.maximum)
    if frames_wh is not None:
        for k, (fw, fh) in enumerate(frames_wh):
            valid = lab[k] > 0
            away = np.zeros(est_cell.shape[1:], bool)
            for side in (mx[k] < -s, mx[k] > fw + s, my[k] < -s, my[k] > fh + s):
                away |= _cell_corners(side & valid, np.logical_and)
            est_cell[k][away] = 0
    exact_cell |= est_cell.max(axis=0) > tol_px
    # upsample: node j sits at resize's source pixel j when the output is shifted by s / 2
    o = s // 2
    out = [cv2.resize(np.dstack([mx[k], my[k]]), ((gcw + 1) * s, (gch + 1) * s),
                      interpolation=cv2.INTER_LINEAR)[o:o + h, o:o + w] for k in range(n_maps)]
    cy, cx = np.nonzero(exact_cell)
    if len(cy):
        oy, ox = np.divmod(np.arange(s * s), s)
        ys, xs = (cy[:, None] * s + oy).ravel(), (cx[:, None] * s + ox).ravel()
        keep = (ys < h) & (xs < w)
        ys, xs = ys[keep], xs[keep]
        ex, ey, _ = exact(xs.astype(np.float64), ys.astype(np.float64))
        for k in range(n_maps):
            out[k][ys, xs] = np.stack([ex[k], ey[k]], axis=-1)
    return out


def _first_source_weight_u8(w0: float, first: tuple[np.ndarray, np.ndarray],
                            second: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(h, w) uint8 per-pixel weight (255 = all) of the first of two sources with frame weights
    ``w0`` and ``1 - w0`` (both > 0).

    ``first`` and ``second`` are each ``(covers, sees)`` (h, w) bool: the hit projects into the
    source, and (with visibility) also faces it. A source that does not see a point hands its
    weight to the other; where neither sees it, the same rule applies to coverage; where neither
    covers it, the frame weights stay.
    """
    q0 = int(np.clip(round(w0 * 255.0), 0, 255))
    # code = sees0 + 2 sees1 + 4 covers0 + 8 covers1 -> weight
    lut = np.empty(16, np.uint8)
    for code in range(16):
        s0, s1, c0, c1 = code & 1, code & 2, code & 4, code & 8
        if s0 or s1:
            lut[code] = q0 if (s0 and s1) else (255 if s0 else 0)
        elif c0 or c1:
            lut[code] = q0 if (c0 and c1) else (255 if c0 else 0)
        else:
            lut[code] = q0
    code = first[1].view(np.uint8) | (second[1].view(np.uint8) << 1) | (first[0].view(np.uint8) << 2) \
        | (second[0].view(np.uint8) << 3)
    return lut[code]


def enclose_masks(cyl: Cylinder, cameras: dict[str, CameraModel], masks: dict[str, np.ndarray], pct: float = 98.0,
                  max_growth: float = 1.6, step_px: int = 4) -> Cylinder:
    """Grow the cylinder proxy so that the rays of (almost) every subject pixel meet it.

    A proxy smaller than the subject cuts the subject off at its outline (the alpha matte is
    sampled only where virtual rays hit the cylinder). For each camera, the rays through the
    mask's pixels are intersected with the axis's closest approach; the radius becomes the
    ``pct`` percentile of their distance to the axis and the height range the ``pct`` range of
    the heights there, never smaller than the given cylinder nor larger than ``max_growth``
    times it.

    Args:
        cyl: the geometry's cylinder (axis kept).
        cameras: cameras by id; masks: (H, W) uint8 subject masks by id at those cameras' sizes.

    Returns:
        The grown cylinder (the same one when nothing sticks out).
    """
    a, c = cyl.axis, cyl.center
    r_need, lo, hi = cyl.radius, -cyl.half_height, cyl.half_height
    rays = []
    for name, m in masks.items():
        cam = cameras.get(name)
        if cam is None:
            continue
        ys, xs = np.nonzero(m[::step_px, ::step_px] > 127)
        if len(xs) < 20:
            continue
        d = pixel_dirs(cam, (xs * step_px).astype(np.float64), (ys * step_px).astype(np.float64))
        w = cam.center - c
        d_par = d @ a
        d_perp = d - d_par[:, None] * a
        w_perp = w - (w @ a) * a
        lam = -(d_perp @ w_perp) / np.maximum(np.einsum("ij,ij->i", d_perp, d_perp), 1e-18)
        dist = np.linalg.norm(w_perp + lam[:, None] * d_perp, axis=1)
        r_need = max(r_need, float(np.percentile(dist, pct)))
        rays.append((cam.center, d))
    r = min(r_need, max_growth * cyl.radius)
    for o, d in rays:  # heights where the rays enter the (infinite) cylinder of the new radius
        w = o - c
        d_par = d @ a
        d_perp = d - d_par[:, None] * a
        w_perp = w - (w @ a) * a
        A = np.einsum("ij,ij->i", d_perp, d_perp)
        B = 2.0 * (d_perp @ w_perp)
        C = float(w_perp @ w_perp) - r * r
        disc = B * B - 4 * A * C
        lam = np.where(disc >= 0, (-B - np.sqrt(np.maximum(disc, 0))) / (2 * np.maximum(A, 1e-18)),
                       -B / (2 * np.maximum(A, 1e-18)))  # a miss: its closest approach
        hgt = (w @ a) + lam * d_par
        lo = min(lo, float(np.percentile(hgt, 100.0 - pct)))
        hi = max(hi, float(np.percentile(hgt, pct)))
    lo = max(lo, -cyl.half_height - (max_growth - 1.0) * 2.0 * cyl.half_height)
    hi = min(hi, cyl.half_height + (max_growth - 1.0) * 2.0 * cyl.half_height)
    return Cylinder(c + 0.5 * (lo + hi) * a, a, r, 0.5 * (hi - lo))


ROOM_FLOOR, ROOM_CYLINDER, ROOM_WALL0 = 1, 2, 3  # ``intersect_room``'s pieces: wall plane k is ROOM_WALL0 + k


@dataclass
class Room:
    """Background proxy for a rig that surrounds the subject: a floor, wall planes and a
    vertical cylinder wall.

    The cylinder wall has ``radius`` around the vertical axis through ``center``, outside every
    camera. A ray sees the floor where it meets the floor before any wall; else the nearest wall
    plane it meets in front (``walls``, fitted to the shot's points by
    ``viewsynth.roomfit.fit_room_planes``); else the cylinder wall (above the floor). Where no
    single plane faces all cameras of a ring, the cylinder does.

    Attributes:
        floor: the floor plane (normal = ``up``).
        center: (3,) a point on the cylinder wall's axis.
        radius: the cylinder wall's radius, world units.
        walls: vertical wall planes, normals into the room (a point X is inside a wall when
            ``(X - point) . normal > 0``); empty: the cylinder alone.
        reasons: why the shot's points gave no floor or no (further) wall plane
            (``viewsynth.roomfit.RoomPlanes.reasons``; empty when no fit was asked for).
    """

    floor: Plane
    center: np.ndarray
    radius: float
    walls: list[Plane] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"floor": self.floor.to_dict(), "center": np.asarray(self.center).tolist(), "radius": float(self.radius),
                "walls": [w.to_dict() for w in self.walls], "reasons": list(self.reasons)}


def intersect_room(origin: np.ndarray, dirs: np.ndarray, room: Room) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where rays from ``origin`` (inside the room) meet it.

    Args:
        origin: (3,) the rays' origin, world coordinates, inside the cylinder wall. A wall
            plane the origin stands behind is not seen from it.
        dirs: (..., 3) ray directions (any length).
        room: the room.

    Returns:
        X (..., 3) world points; ok (...,) bool, the ray meets the room in front of the
        origin; piece (...,) uint8, the surface met: ``ROOM_FLOOR``, ``ROOM_CYLINDER`` or
        ``ROOM_WALL0 + k`` for ``room.walls[k]`` (meaningful where ok).
    """
    up = room.floor.normal
    o = np.asarray(origin, float)
    h0 = float((o - room.floor.point) @ up)  # height of the origin above the floor
    d_up = dirs @ up
    with np.errstate(divide="ignore", invalid="ignore"):
        lam_floor = np.where(d_up < -1e-12, -h0 / d_up, np.inf)
    w = o - room.center
    w_perp = w - (w @ up) * up
    d_perp = dirs - d_up[..., None] * up
    A = np.einsum("...i,...i->...", d_perp, d_perp)
    B = 2.0 * (d_perp @ w_perp)
    C = float(w_perp @ w_perp) - room.radius**2  # < 0 inside the wall
    disc = np.maximum(B * B - 4.0 * A * C, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam_side = np.where(A > 1e-18, (-B + np.sqrt(disc)) / (2.0 * A), np.inf)  # the far root: we are inside
    piece = np.full(lam_side.shape, ROOM_CYLINDER, np.uint8)
    lam_plane = np.full(lam_side.shape, np.inf)
    for k, wall in enumerate(room.walls):
        h = float((o - wall.point) @ wall.normal)
        if h <= 0:
            continue
        d_n = dirs @ wall.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            lam_k = np.where(d_n < -1e-12, -h / d_n, np.inf)
        nearer = lam_k < lam_plane
        lam_plane = np.where(nearer, lam_k, lam_plane)
        piece[nearer] = ROOM_WALL0 + k
    # the nearest wall plane in front, else the cylinder: a plane wall reaches past the cylinder
    lam_side = np.where(np.isfinite(lam_plane), lam_plane, lam_side)
    on_floor = lam_floor <= lam_side
    lam = np.where(on_floor, lam_floor, lam_side)
    piece[on_floor] = ROOM_FLOOR
    ok = np.isfinite(lam) & (lam > 0)
    X = o + np.where(ok, lam, 0.0)[..., None] * dirs
    return X, ok, piece


# --------------------------------------------------------------------------- plans


def background_ray_maps(virtual: CameraModel, cams: list[CameraModel], planes: list[Plane], room: Room | None,
                        xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The background's ray maps: where virtual pixels land in each source camera, through the
    room, or else through each source's plane; the ``exact`` of ``coarse_maps``.

    Args:
        virtual: the virtual camera (lens distortion honoured).
        cams: K pinhole source cameras; planes: their K background planes (unused with a room).
        room: the floor-and-wall proxy, or None.
        xs, ys: (S) float64 virtual pixel coordinates, any shape.

    Returns:
        mx, my (K, *S) float32 source pixel coordinates (``INVALID_COORD`` where the ray misses
        the proxy or meets it behind the source; outside the source's frame they go on, and the
        remap's constant border leaves nothing there) and (K, *S) uint8 labels: 0 where
        invalid, else the smooth piece (room: ``intersect_room``'s piece, each wall plane its
        own; plane: 1).
    """
    rays = pixel_dirs(virtual, xs, ys)
    shape = (len(cams),) + xs.shape
    mx, my, label = np.empty(shape, np.float32), np.empty(shape, np.float32), np.zeros(shape, np.uint8)
    if room is not None:
        X, ok, piece = intersect_room(virtual.center, rays, room)
    for k, (cam, plane) in enumerate(zip(cams, planes)):
        if room is None:
            n, p0 = plane.normal, plane.point
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = ((p0 - virtual.center) @ n) / (rays @ n)
            ok = np.isfinite(lam) & (lam > 0)
            X = virtual.center + np.where(ok, lam, 0.0)[..., None] * rays
            piece = np.uint8(1)
        # the source's frame edge is left to the remap's border: only the proxy's creases and
        # the camera's horizon cut the maps' smooth pieces, so fewer cells are computed exactly
        mx[k], my[k], front = _project_map(cam, X, ok, in_frame=False)
        label[k] = np.where(front, piece, np.uint8(0))
    return mx, my, label


@dataclass
class FramePlan:
    """What rendering one virtual view needs, computed once per path.

    Attributes:
        size_wh: output size.
        sources: names of the (one or two) real cameras blended, nearest first.
        weights: their frame weights (sum 1).
        bg: per source, ``("H", H_src_from_virtual)`` or ``("map", map1, map2)`` (full frame).
        bg_fix: with two sources, where one source's background does not cover the virtual
            view (frame borders), the other one is copied: a list of ``(k, (x0, y0, x1, y1),
            mask)`` taking source ``k`` inside the box where the (h, w) uint8 mask is set;
            elsewhere the plain weighted sum.
        bg_coverage: (H, W) uint8, 255 where some source sees the background (``keep_seen``).
        roi: (x0, y0, x1, y1) of the foreground maps, or None when the cylinder is not in view.
        fg_maps: per source, fixed-point ``(map1, map2)`` over the ROI.
        fg_w0: (h, w) uint8 per-pixel weight of the first source in the ROI (255 = all), or None
            when it equals ``weights[0]`` everywhere.
        fg_seen: (h, w) bool, some source faces the cylinder point (for quality masks).
    """

    size_wh: tuple[int, int]
    sources: list[str]
    weights: list[float]
    bg: list[tuple]
    roi: tuple[int, int, int, int] | None
    fg_maps: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    fg_w0: np.ndarray | None = None
    fg_seen: np.ndarray | None = None
    bg_fix: list = field(default_factory=list)
    bg_coverage: np.ndarray | None = None
    fg_plane: Plane | None = None

    @property
    def nbytes(self) -> int:
        n = sum(m.nbytes for pair in self.fg_maps for m in pair)
        n += sum(m.nbytes for _, _, m in self.bg_fix)
        n += sum(x.nbytes for b in self.bg if b[0] == "map" for x in b[1:])
        return n + (self.fg_w0.nbytes if self.fg_w0 is not None else 0)


class Renderer:
    """Renders virtual views of one shot from prepared real-camera textures.

    Args:
        sources: prepared textures by camera id (``prepare_source``).
        cylinder: the foreground proxy.
        visibility: hand a source's foreground weight to the other source where the cylinder
            point faces away from it.
        blend: ``"two"`` (two nearest cameras, the default) or ``"nearest"`` (the paper: one).
        room: map the background through this floor-and-wall proxy instead of the planes
            (ray maps and ``remap`` rather than homographies).
        depth_radius: a slimmer depth surface inside the cylinder (``intersect_proxy``).
        points_fg: (N, 3) foreground points; per view, where the points both source cameras
            see are flat, their plane gives the foreground depth (``subject_plane``).
    """

    def __init__(self, sources: dict[str, SourceView], cylinder: Cylinder, visibility: bool = True,
                 blend: str = "two", room: Room | None = None, depth_radius: float | None = None,
                 points_fg: np.ndarray | None = None, plane_max_thickness: float = 0.6):
        if not sources:
            raise RenderError("the renderer needs at least one real camera's textures")
        if blend not in ("two", "nearest"):
            raise RenderError(f"blend must be 'two' or 'nearest', got {blend!r}")
        self.sources = sources
        self.cylinder = cylinder
        self.visibility = visibility
        self.blend = blend
        self.room = room
        self.depth_radius = depth_radius
        self.points_fg = None if points_fg is None or len(points_fg) == 0 else np.asarray(points_fg, float)
        self.plane_max_thickness = float(plane_max_thickness)

    # ----- planning
    def plan(self, virtual: CameraModel, source_names: list[str], weights: list[float],
             keep_seen: bool = False, foreground: bool = True) -> FramePlan:
        """Precompute the maps of one virtual view rendered from ``source_names`` (nearest first).

        ``foreground`` False: the background pass alone (another renderer draws the subject
        over it, ``pipeline.render``'s depth proxies)."""
        names, ws = list(source_names), [float(x) for x in weights]
        missing = [n for n in names if n not in self.sources]
        if missing:
            raise RenderError(f"no textures for camera(s) {', '.join(missing)}")
        if self.blend == "nearest" or len(names) == 1:
            names, ws = names[:1], [1.0]
        if len(names) == 2 and (ws[1] <= 1e-6 or names[0] == names[1]):
            names, ws = names[:1], [1.0]
        tot = sum(ws)
        ws = [x / tot for x in ws]
        srcs = [self.sources[n] for n in names]
        wh = virtual.image_size_wh
        distorted = bool(np.any(virtual.dist != 0))

        by_rays = distorted or self.room is not None
        if by_rays:
            cams, planes = [x.cam for x in srcs], [x.plane for x in srcs]
            maps = coarse_maps(lambda xs, ys: background_ray_maps(virtual, cams, planes, self.room, xs, ys), wh,
                               frames_wh=[c.image_size_wh for c in cams])
            bg = [("map",) + cv2.convertMaps(m, None, cv2.CV_16SC2) for m in maps]
        else:
            bg = []
            for s in srcs:
                # H_src_from_virtual, not rescaled: ``_covers`` reads the sign of its depth ratio
                try:
                    H = homography_dst_from_src(s.cam, virtual, s.plane)
                except ValueError as exc:
                    raise RenderError(f"background plane: {exc}") from exc
                bg.append(("H", H))

        roi = cylinder_roi(virtual, self.cylinder) if foreground else None
        plan = FramePlan(wh, names, ws, bg, roi)
        self._plan_bg_validity(plan, srcs, keep_seen)
        if roi is None:
            return plan
        plane = None
        if self.points_fg is not None:
            plane = subject_plane(self.points_fg, [s.cam for s in srcs], self.cylinder, self.plane_max_thickness)
        if by_rays or plane is not None or self.depth_radius is not None:
            rays = pixel_rays(virtual, roi)
        else:
            rays = None
        plan.fg_plane = plane
        if rays is None:  # the plain cylinder seen by a pinhole camera: affine fields, no point arrays
            hits = intersect_cylinder_pinhole(virtual, self.cylinder, roi)
            project = hits.project
            seen = np.zeros(hits.hit.shape, bool)
        else:
            X, normal, hit = intersect_proxy(virtual.center, rays, self.cylinder, self.depth_radius, plane)
            seen = np.zeros(hit.shape, bool)

            def project(cam: CameraModel):
                mx, my, inside = _project_map(cam, X, hit)
                return mx, my, inside, np.einsum("...i,...i->...", normal, cam.center - X) > 0
        inside_faces = []
        for s in srcs:
            mx, my, inside, faces = project(s.cam)
            seen |= inside & faces
            plan.fg_maps.append(cv2.convertMaps(mx, my, cv2.CV_16SC2))
            inside_faces.append((inside, inside & faces if self.visibility else inside))
        if keep_seen:
            plan.fg_seen = seen
        if len(srcs) == 2:
            q = _first_source_weight_u8(ws[0], inside_faces[0], inside_faces[1])
            if np.any(np.abs(q.astype(np.int16) - int(round(ws[0] * 255))) > 1):
                plan.fg_w0 = q
        return plan

    @staticmethod
    def _warp_bg(img: np.ndarray, b: tuple, wh: tuple[int, int]) -> np.ndarray:
        if b[0] == "H":
            return cv2.warpPerspective(img, b[1], wh, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                       borderMode=cv2.BORDER_CONSTANT)
        return cv2.remap(img, b[1], b[2], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def _plan_bg_validity(self, plan: FramePlan, srcs: list[SourceView], keep_seen: bool) -> None:
        """Where a source's background does not reach: the sparse fix-up of the blend."""
        if len(srcs) < 2 and not keep_seen:  # one source: nothing to fix up (the wide rig's every frame)
            return
        vs = [self._warp_bg(s.valid, b, plan.size_wh) for s, b in zip(srcs, plan.bg)]
        if keep_seen:
            plan.bg_coverage = np.max(vs, axis=0) if len(vs) > 1 else vs[0]
        if len(vs) < 2:
            return
        for k in (0, 1):
            take = ((vs[1 - k] < 255) & (vs[k] == 255)).view(np.uint8)  # the other source misses these pixels
            x0, y0, bw, bh = cv2.boundingRect(take)
            if bw and bh:
                plan.bg_fix.append((k, (x0, y0, x0 + bw, y0 + bh), take[y0:y0 + bh, x0:x0 + bw].copy()))

    # ----- rendering
    def render(self, plan: FramePlan, aux: bool = False):
        """Render one planned view.

        Returns:
            (H, W, 3) uint8 RGB; with ``aux`` also a dict ``alpha`` (H, W) uint8 foreground
            alpha, ``bg_coverage`` (H, W) uint8 (255 = some source sees the background there),
            ``fg_seen`` (H, W) bool (a source faces the cylinder point; needs ``keep_seen``).
        """
        w, h = plan.size_wh
        srcs = [self.sources[n] for n in plan.sources]
        warped = [self._warp_bg(s.bg, b, (w, h)) for s, b in zip(srcs, plan.bg)]
        if len(warped) == 1:
            out = warped[0]
        else:
            out = cv2.addWeighted(warped[0], plan.weights[0], warped[1], plan.weights[1], 0.0)
            for k, (x0, y0, x1, y1), take in plan.bg_fix:
                cv2.copyTo(warped[k][y0:y1, x0:x1], take, out[y0:y1, x0:x1])  # in place into the view
        alpha_full = np.zeros((h, w), np.uint8) if aux else None
        if plan.roi is not None and plan.fg_maps:
            x0, y0, x1, y1 = plan.roi
            fg = [cv2.remap(s.fg4, m[0], m[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                  for s, m in zip(srcs, plan.fg_maps)]
            if len(fg) == 1:
                P = fg[0]
            elif plan.fg_w0 is None:
                P = cv2.addWeighted(fg[0], plan.weights[0], fg[1], plan.weights[1], 0.0)
            else:
                w0 = plan.fg_w0.astype(np.float32) * np.float32(1.0 / 255.0)
                P = cv2.blendLinear(fg[0], fg[1], w0, np.float32(1.0) - w0)
            a = cv2.extractChannel(P, 3)
            inv = cv2.merge([255 - a] * 3)
            roi_bg = out[y0:y1, x0:x1]
            comp = cv2.add(cv2.cvtColor(P, cv2.COLOR_RGBA2RGB), cv2.multiply(roi_bg, inv, scale=1.0 / 255.0))
            out[y0:y1, x0:x1] = comp
            if aux:
                alpha_full[y0:y1, x0:x1] = a
        if not aux:
            return out
        seen = np.zeros((h, w), bool)
        if plan.fg_seen is not None and plan.roi is not None:
            x0, y0, x1, y1 = plan.roi
            seen[y0:y1, x0:x1] = plan.fg_seen
        return out, {"alpha": alpha_full, "bg_coverage": plan.bg_coverage, "fg_seen": seen}


def render_filled(renderer: Renderer, virtual: CameraModel, ranked: list[str], weights: list[float],
                  inpaint_holes: bool = True, hole_image: np.ndarray | None = None,
                  foreground: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Render from the two nearest sources, then fill what neither saw from the next sources in
    ``ranked`` (nearest first), and what no source saw from ``hole_image`` (e.g. the nearest
    photo as it is) or else by inpainting (Telea at 1/4 size).

    For single views (a held-out camera), where the video's two-source frame would leave the
    background black wherever two cameras far apart do not overlap.

    ``foreground`` False: the backgrounds alone (``Renderer.plan``).

    Returns:
        (H, W, 3) uint8 RGB and (H, W) bool: pixels some source saw.
    """
    plan = renderer.plan(virtual, ranked[:2], weights[:2], keep_seen=True, foreground=foreground)
    img, aux = renderer.render(plan, aux=True)
    seen = (aux["bg_coverage"] == 255) | (aux["alpha"] > 0)
    for name in ranked[2:]:
        if seen.all():
            break
        extra, ax = renderer.render(renderer.plan(virtual, [name], [1.0], keep_seen=True, foreground=foreground), aux=True)
        take = ~seen & (ax["bg_coverage"] == 255)
        img[take] = extra[take]
        seen |= take
    if hole_image is not None and not seen.all():
        if hole_image.shape != img.shape:
            raise RenderError(f"hole_image is {hole_image.shape}, the view {img.shape}")
        img[~seen] = hole_image[~seen]
    elif inpaint_holes and not seen.all():
        h, w = seen.shape
        small = cv2.resize(img, (max(1, w // 4), max(1, h // 4)), interpolation=cv2.INTER_AREA)
        hole = cv2.resize((~seen).astype(np.uint8) * 255, small.shape[1::-1], interpolation=cv2.INTER_NEAREST)
        hole = cv2.dilate(hole, np.ones((3, 3), np.uint8))
        filled = cv2.resize(cv2.inpaint(small, hole, 5, cv2.INPAINT_TELEA), (w, h), interpolation=cv2.INTER_LINEAR)
        img[~seen] = filled[~seen]
    return img, seen


def plan_frame(renderer: Renderer, path, k: int) -> FramePlan:
    """The plan of frame ``k`` of a ``viewsynth.path.VirtualPath``: its virtual camera, blended
    from the path's source cameras with the path's weights."""
    names = [path.order[int(i)] for i in path.sources[k]]
    return renderer.plan(path.cameras[k], names, list(path.weights[k]))


def plan_path(renderer: Renderer, path) -> list[FramePlan]:
    """Plans for every virtual camera of a ``viewsynth.path.VirtualPath`` (computed once per path)."""
    return [plan_frame(renderer, path, k) for k in range(len(path))]
