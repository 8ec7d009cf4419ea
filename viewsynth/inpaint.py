"""Background inpainting: fill the subject's hole in each camera's background texture.

Methods:
    ``telea``      Telea's fast marching method (the paper's choice), ``cv2.INPAINT_TELEA``.
    ``ns``         Navier-Stokes (Bertalmio et al.), ``cv2.INPAINT_NS``.
    ``pyramid``    Telea at a reduced scale, upscaled and pasted into the hole only: several
                   times faster, blurrier.
    ``multiview``  first copy what a neighbouring camera saw, each hole pixel back-projected
                   onto the background plane and looked up in that camera, then inpaint (Telea)
                   only what no camera saw.

Convention:
    Images are RGB uint8 (H, W, 3). A hole mask is uint8 (H, W), 255 = to fill (bool and
    0..1 float masks are accepted: non-zero = hole).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from viewsynth.camera import CameraModel
from viewsynth.scene import Plane

METHODS = ("telea", "ns", "pyramid", "multiview")
# A neighbour whose plane warp disagrees with this view by more than this around the hole
# (mean absolute error, 0..255) is not used; see fill_from_views.
MAX_RING_ERROR = 30.0


def _hole_u8(hole: np.ndarray, shape_hw: tuple[int, int]) -> np.ndarray:
    h = np.asarray(hole)
    if h.shape != tuple(shape_hw):
        raise ValueError(f"hole mask shape {h.shape} does not match the image {tuple(shape_hw)}")
    if h.dtype == np.uint8:
        return np.where(h > 0, 255, 0).astype(np.uint8)
    return np.where(h > 0.5 if h.dtype.kind == "f" else h, 255, 0).astype(np.uint8)


def _check_image(image: np.ndarray) -> None:
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be RGB uint8 (H, W, 3), got {image.dtype} {image.shape}")


def hole_from_mask(mask: np.ndarray, dilate_px: int = 4, threshold: float = 0.1) -> np.ndarray:
    """The hole to fill: the subject mask thresholded low (keeps the soft edge) and dilated.

    Args:
        mask: (H, W) float 0..1 or uint8 0..255 subject mask.
        dilate_px: grow the hole by this many pixels, so the subject's halo is filled too.

    Returns:
        uint8 (H, W), 255 = hole.
    """
    m = np.asarray(mask).astype(np.float32)
    if np.asarray(mask).dtype == np.uint8:
        m /= 255.0
    hole = (m > threshold).astype(np.uint8) * 255
    if dilate_px > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate_px + 1, 2 * dilate_px + 1))
        hole = cv2.dilate(hole, k)
    return hole


def inpaint_telea(image: np.ndarray, hole: np.ndarray, radius: float = 3.0) -> np.ndarray:
    """Telea fast marching inpainting (OpenCV) of the RGB ``image`` inside ``hole``."""
    _check_image(image)
    return cv2.inpaint(image, _hole_u8(hole, image.shape[:2]), radius, cv2.INPAINT_TELEA)


def inpaint_ns(image: np.ndarray, hole: np.ndarray, radius: float = 3.0) -> np.ndarray:
    """Navier-Stokes inpainting (OpenCV) of the RGB ``image`` inside ``hole``."""
    _check_image(image)
    return cv2.inpaint(image, _hole_u8(hole, image.shape[:2]), radius, cv2.INPAINT_NS)


def inpaint_pyramid(image: np.ndarray, hole: np.ndarray, scale: float = 0.25, radius: float = 3.0) -> np.ndarray:
    """Telea at ``scale`` of the size, upscaled (bicubic) and pasted into the hole only."""
    _check_image(image)
    hole = _hole_u8(hole, image.shape[:2])
    if not hole.any():
        return image.copy()
    h, w = image.shape[:2]
    sw, sh = max(1, round(w * scale)), max(1, round(h * scale))
    small = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA)
    # A small pixel is a hole when any of its full-size pixels is (area > 0).
    small_hole = (cv2.resize(hole.astype(np.float32) / 255, (sw, sh), interpolation=cv2.INTER_AREA) > 0).astype(np.uint8) * 255
    filled = cv2.inpaint(small, small_hole, radius, cv2.INPAINT_TELEA)
    up = cv2.resize(filled, (w, h), interpolation=cv2.INTER_CUBIC)
    out = image.copy()
    sel = hole > 0
    out[sel] = up[sel]
    return out


@dataclass
class SourceView:
    """A neighbouring camera's image for the multi-view fill.

    Attributes:
        image: RGB uint8 (H, W, 3).
        subject_mask: (H, W) float 0..1 or uint8; where the subject hides the background
            in this view (those pixels are never copied).
        camera: its ``CameraModel`` (cam_from_world, image size matching ``image``).
    """

    image: np.ndarray
    subject_mask: np.ndarray
    camera: CameraModel


@dataclass
class FillReport:
    """What the multi-view fill did: fraction of the hole filled per source and in all."""

    hole_px: int = 0
    filled_px: int = 0
    per_source: dict[str, float] = field(default_factory=dict)
    gains: dict[str, list[float]] = field(default_factory=dict)
    ring_errors: dict[str, float] = field(default_factory=dict)
    rejected: list[str] = field(default_factory=list)

    @property
    def filled_fraction(self) -> float:
        return self.filled_px / self.hole_px if self.hole_px else 1.0


def _scaled_camera(cam: CameraModel, w: int, h: int) -> CameraModel:
    cw, ch = cam.image_size_wh
    return cam if (cw, ch) == (w, h) else cam.scaled(w / cw, h / ch)


def _sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear colours of ``image`` at (N, 2) pixel positions (cv2.remap on blocks of 1024)."""
    n = len(uv)
    cols = 1024
    rows = max(1, -(-n // cols))
    mp = np.full((rows * cols, 2), -1.0, np.float32)
    mp[:n] = uv
    mp = mp.reshape(rows, cols, 2)
    out = cv2.remap(image, mp[..., 0].copy(), mp[..., 1].copy(), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(rows * cols, -1)[:n]


def fill_from_views(image: np.ndarray, hole: np.ndarray, camera: CameraModel, sources: list[SourceView],
                    plane: Plane, subject_dilate_px: int = 6, gain: bool = True, ring_px: int = 16,
                    max_ring_error: float | None = MAX_RING_ERROR) -> tuple[np.ndarray, np.ndarray, FillReport]:
    """Copy background pixels seen by other cameras into ``image``'s hole.

    Each hole pixel is back-projected onto ``plane`` and looked up in the sources in the
    given order (nearest camera first); a source pixel counts only when it is inside that image,
    outside its (dilated) subject mask, and the plane point lies in front of both cameras.
    Only the hole's pixels are mapped (``cv2.remap`` on a 1 x N map), so the cost grows with
    the hole, not the image.

    Args:
        image: RGB uint8 (H, W, 3), this camera's photo.
        hole: (H, W) hole mask (255 = fill).
        camera: this camera (``image_size_wh`` may differ from the image: K is rescaled).
        sources: neighbouring views, nearest first.
        plane: the background plane (world).
        subject_dilate_px: grow each source's subject mask by this much before trusting it.
        gain: match each source's per-channel brightness to this image on the overlap
            (sampled outside the hole), for rigs whose cameras expose differently.
        ring_px, max_ring_error: a source is used only if, warped through the plane, it agrees
            with this image on the ``ring_px`` wide ring around the hole: mean absolute error
            (0..255, after the gain) at most ``max_ring_error`` (None = no check). Where the
            background is not the plane (a room seen from 90 degrees apart) the warp is wrong
            and the source is skipped rather than pasted.

    Returns:
        (filled image, remaining hole uint8 (H, W) 255 = nobody saw it, FillReport).
    """
    _check_image(image)
    h, w = image.shape[:2]
    hole = _hole_u8(hole, (h, w))
    out = image.copy()
    remaining = hole > 0
    report = FillReport(hole_px=int(remaining.sum()))
    if not remaining.any() or not sources:
        return out, hole, report
    cam_d = _scaled_camera(camera, w, h)
    n_d = cam_d.R @ plane.normal
    d_d = float(plane.normal @ plane.point) + float(n_d @ cam_d.t)
    K_inv = np.linalg.inv(cam_d.K)
    # The hole's pixels and, for the gain, a sparse grid of pixels outside it.
    hy, hx = np.nonzero(remaining)
    gy, gx = np.mgrid[4:h:8, 4:w:8]
    keep = ~remaining[gy, gx]
    gy, gx = gy[keep], gx[keep]
    ring = cv2.dilate(hole, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ring_px + 1,) * 2)) > 0
    ring &= ~remaining
    ry, rx = np.nonzero(ring[::2, ::2])
    ry, rx = ry * 2, rx * 2
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * subject_dilate_px + 1,) * 2) if subject_dilate_px > 0 else None

    # Points and rotations by components: numpy's (N, 3) @ (3, 3) goes to a threaded BLAS,
    # several times slower in wall time on a loaded machine.
    def plane_points(xs, ys):
        xs, ys = xs.astype(np.float64), ys.astype(np.float64)
        rays = [K_inv[j, 0] * xs + K_inv[j, 1] * ys + K_inv[j, 2] for j in range(3)]
        denom = rays[0] * n_d[0] + rays[1] * n_d[1] + rays[2] * n_d[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(np.abs(denom) > 1e-12, d_d / denom, -1.0)
        return [r * depth for r in rays], depth > 0

    Xh, front_h = plane_points(hx, hy)
    Xg, front_g = plane_points(gx, gy)
    Xr, front_r = plane_points(rx, ry)
    todo = np.ones(len(hx), bool)
    for src in sources:
        if not todo.any():
            break
        _check_image(src.image)
        sh, sw = src.image.shape[:2]
        cam_s = _scaled_camera(src.camera, sw, sh)
        sm = np.asarray(src.subject_mask)
        if sm.shape != (sh, sw):
            raise ValueError(f"source {cam_s.name}: subject mask {sm.shape} does not match its image {(sh, sw)}")
        sm = (sm > (127 if sm.dtype == np.uint8 else 0.1)).astype(np.uint8) * 255
        if k is not None:
            sm = cv2.dilate(sm, k)
        R_rel = cam_s.R @ cam_d.R.T
        t_rel = cam_s.t - R_rel @ cam_d.t

        def lookup(X, front):
            x, y, z = (R_rel[i, 0] * X[0] + R_rel[i, 1] * X[1] + R_rel[i, 2] * X[2] + t_rel[i] for i in range(3))
            K = cam_s.K
            with np.errstate(divide="ignore", invalid="ignore"):
                x, y = x / z, y / z
                uv = np.stack([K[0, 0] * x + K[0, 1] * y + K[0, 2], K[1, 0] * x + K[1, 1] * y + K[1, 2]], axis=1)
            ok = front & (z > 0) & np.all(np.isfinite(uv), axis=1)
            ok &= (uv[:, 0] >= 0.5) & (uv[:, 0] <= sw - 1.5) & (uv[:, 1] >= 0.5) & (uv[:, 1] <= sh - 1.5)
            iu = np.clip(np.rint(uv[:, 0]), 0, sw - 1).astype(int)
            iv = np.clip(np.rint(uv[:, 1]), 0, sh - 1).astype(int)
            ok &= sm[iv, iu] == 0
            return ok, _sample(src.image, np.where(ok[:, None], uv, -1.0))

        g = np.ones(3)
        if gain:
            ok_g, col_g = lookup(Xg, front_g)
            if ok_g.sum() > 200:
                a = image[gy[ok_g], gx[ok_g]].astype(np.float64).mean(0)
                b = col_g[ok_g].astype(np.float64).mean(0)
                g = np.clip(a / np.maximum(b, 1.0), 0.5, 2.0)
            report.gains[cam_s.name] = [float(v) for v in g]
        if max_ring_error is not None:
            ok_r, col_r = lookup(Xr, front_r)
            if ok_r.sum() >= 50:
                err = float(np.abs(image[ry[ok_r], rx[ok_r]].astype(np.float64) - col_r[ok_r] * g).mean())
                report.ring_errors[cam_s.name] = err
                if err > max_ring_error:
                    report.rejected.append(cam_s.name)
                    continue
        ok_h, col_h = lookup(Xh, front_h & todo)
        vals = col_h[ok_h].astype(np.float32)
        if not np.allclose(g, 1.0, atol=2e-3):
            vals = vals * g.astype(np.float32)
        out[hy[ok_h], hx[ok_h]] = np.clip(np.rint(vals), 0, 255).astype(np.uint8)
        report.per_source[cam_s.name] = float(ok_h.sum()) / max(report.hole_px, 1)
        report.filled_px += int(ok_h.sum())
        todo &= ~ok_h
    rem = np.zeros((h, w), np.uint8)
    rem[hy[todo], hx[todo]] = 255
    return out, rem, report


def inpaint_background(image: np.ndarray, hole: np.ndarray, method: str = "telea", radius: float = 3.0,
                       camera: CameraModel | None = None, sources: list[SourceView] | None = None,
                       plane: Plane | None = None, fallback: str = "telea") -> tuple[np.ndarray, dict]:
    """Fill ``hole`` in ``image`` with one of ``METHODS``.

    ``multiview`` needs ``camera``, ``sources`` and ``plane``; without them (no geometry yet)
    it falls back to ``fallback``. What the views did not cover is filled by ``fallback``.

    Returns:
        (RGB uint8 background, info dict: ``method`` used, ``hole_px``, ``multiview_filled_fraction``).
    """
    if method not in METHODS:
        raise ValueError(f"unknown inpainting method {method!r}; choose one of {', '.join(METHODS)}")
    _check_image(image)
    hole = _hole_u8(hole, image.shape[:2])
    info: dict = {"method": method, "hole_px": int((hole > 0).sum())}
    simple = {"telea": lambda im, ho: inpaint_telea(im, ho, radius), "ns": lambda im, ho: inpaint_ns(im, ho, radius),
              "pyramid": lambda im, ho: inpaint_pyramid(im, ho, radius=radius)}
    if method == "multiview":
        if camera is None or plane is None or not sources:
            info["method"] = fallback
            info["multiview_filled_fraction"] = 0.0
            return simple[fallback](image, hole), info
        filled, remaining, rep = fill_from_views(image, hole, camera, sources, plane)
        info["multiview_filled_fraction"] = rep.filled_fraction
        info["per_source"] = rep.per_source
        info["ring_errors"] = rep.ring_errors
        info["rejected_sources"] = rep.rejected
        if remaining.any():
            filled = simple[fallback](filled, remaining)
        return filled, info
    return simple[method](image, hole), info
