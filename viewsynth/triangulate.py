"""Points from images with known cameras: features, epipolar-guided matching, triangulation.

Used when the rig calibration is known (no pose estimation) and, with ORB at low resolution,
for the cheap foreground evidence of a reused calibration.

Convention:
    Cameras are ``viewsynth.camera.CameraModel`` (cam_from_world, ``x ~ K [R | t] X``).
    Lens distortion is removed from keypoints before any epipolar test or triangulation
    (``undistort_pixels``) and applied again when reprojecting (``CameraModel.project``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from viewsynth.camera import CameraModel, vector_angle_deg
from viewsynth.parallel import thread_map


@dataclass
class Features:
    """Keypoints of one image.

    Attributes:
        uv: (N, 2) float64 pixel positions in the full-resolution image (distorted, as observed).
        uv_undist: (N, 2) float64 positions with the lens distortion removed (same K).
        desc: (N, D) descriptors (float32 for SIFT, uint8 for ORB).
        kind: ``"sift"`` or ``"orb"``.
    """

    uv: np.ndarray
    uv_undist: np.ndarray
    desc: np.ndarray
    kind: str


@dataclass
class TriangulatedPoints:
    """Result of ``triangulate_known``.

    Attributes:
        points: (N, 3) world points.
        colors: (N, 3) uint8 RGB, sampled in the first view of each pair.
        errors_px: (N,) mean reprojection error over the two views, pixels (full resolution).
        pairs: number of matches kept per camera pair ``"a-b"``.
    """

    points: np.ndarray
    colors: np.ndarray
    errors_px: np.ndarray
    pairs: dict[str, int] = field(default_factory=dict)

    @property
    def mean_error_px(self) -> float:
        return float(self.errors_px.mean()) if len(self.errors_px) else 0.0


def undistort_pixels(cam: CameraModel, uv: np.ndarray) -> np.ndarray:
    """(N, 2) observed pixels -> (N, 2) pixels of the ideal pinhole camera with the same K."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if len(uv) == 0 or not np.any(cam.dist):
        return uv.copy()
    out = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, P=cam.K)
    return out.reshape(-1, 2)


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB or (H, W) grey uint8 -> (H, W) grey uint8."""
    if image.ndim == 2:
        return image
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise ValueError(f"image must be (H, W), (H, W, 3) or (H, W, 4), got shape {image.shape}")
    return cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2GRAY)


def detect(image: np.ndarray, cam: CameraModel, kind: str = "sift", max_features: int = 4000,
           max_side_px: int = 1200) -> Features:
    """Detect keypoints in an RGB image of camera ``cam`` (downscaled to ``max_side_px`` for speed).

    Args:
        image: (H, W, 3) RGB uint8 at the camera's resolution.
        cam: the camera (for undistortion and the image size check).
        kind: ``"sift"`` (OpenCV SIFT) or ``"orb"``.
        max_features: keypoint budget.
        max_side_px: the image is resized so its longer side is at most this.

    Returns:
        Features with positions in the camera's full-resolution pixels.
    """
    gray = to_gray(image)
    h, w = gray.shape
    if (w, h) != tuple(cam.image_size_wh):
        raise ValueError(f"camera {cam.name}: image is {w}x{h} but the calibration says {cam.image_size_wh}")
    s = min(1.0, max_side_px / max(w, h))
    small = cv2.resize(gray, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA) if s < 1 else gray
    if kind == "sift":
        det = cv2.SIFT_create(nfeatures=max_features)
    elif kind == "orb":
        det = cv2.ORB_create(nfeatures=max_features, fastThreshold=10)
    else:
        raise ValueError(f"kind must be 'sift' or 'orb', got {kind!r}")
    kps, desc = det.detectAndCompute(small, None)
    if desc is None or not kps:
        dim, dt = (128, np.float32) if kind == "sift" else (32, np.uint8)
        return Features(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, dim), dt), kind)
    uv = (np.array([k.pt for k in kps], dtype=np.float64) + 0.5) / s - 0.5
    if kind == "sift":  # RootSIFT: better matching for the same cost
        desc = desc / (np.abs(desc).sum(axis=1, keepdims=True) + 1e-9)
        desc = np.sqrt(desc).astype(np.float32)
    return Features(uv, undistort_pixels(cam, uv), desc, kind)


def fundamental_from_cameras(cam_a: CameraModel, cam_b: CameraModel) -> np.ndarray:
    """(3, 3) F with ``x_b^T F x_a = 0`` for undistorted pixels of a and b."""
    R = cam_b.R @ cam_a.R.T
    t = cam_b.t - R @ cam_a.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    return np.linalg.inv(cam_b.K).T @ E @ np.linalg.inv(cam_a.K)


def epipolar_distance(F: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """(Na, Nb) distance in pixels of each b point to the epipolar line of each a point."""
    ha = np.hstack([uv_a, np.ones((len(uv_a), 1))])
    lines = ha @ F.T  # (Na, 3): lines in image b
    norm = np.hypot(lines[:, 0], lines[:, 1])[:, None] + 1e-12
    hb = np.hstack([uv_b, np.ones((len(uv_b), 1))])
    return np.abs(lines @ hb.T) / norm


def match_guided(fa: Features, fb: Features, F: np.ndarray, max_epipolar_px: float = 3.0,
                 ratio: float = 0.85, max_distance: float | None = None) -> np.ndarray:
    """Mutual nearest-neighbour matches restricted to the epipolar band.

    The ratio test is taken among the candidates inside the band only, which is what lets
    wide baselines (cameras 90 degrees apart) keep their matches.

    Args:
        max_distance: absolute descriptor distance limit (RootSIFT L2 on unit vectors, or ORB
            Hamming bits); None = ratio test only.

    Returns:
        (M, 2) int indices into ``fa`` and ``fb``.
    """
    if len(fa.uv) < 2 or len(fb.uv) < 2:
        return np.zeros((0, 2), int)
    epi = epipolar_distance(F, fa.uv_undist, fb.uv_undist)
    if fa.kind == "orb":  # OpenCV's brute-force Hamming matcher with the band as its mask: fast
        band = (epi <= max_epipolar_px).astype(np.uint8)
        bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        fwd = bf.knnMatch(fa.desc, fb.desc, k=2, mask=band)
        back = bf.knnMatch(fb.desc, fa.desc, k=1, mask=np.ascontiguousarray(band.T))
        best_back = {m[0].queryIdx: m[0].trainIdx for m in back if m}
        out = []
        for ms in fwd:
            if not ms:
                continue
            m = ms[0]
            if len(ms) > 1 and not m.distance < ratio * ms[1].distance:
                continue
            if max_distance is not None and m.distance > max_distance:
                continue
            if best_back.get(m.trainIdx) == m.queryIdx:
                out.append((m.queryIdx, m.trainIdx))
        return np.array(out, int).reshape(-1, 2)
    d = np.sqrt(np.maximum(2.0 - 2.0 * (fa.desc @ fb.desc.T), 0.0))  # L2 on unit RootSIFT
    d = np.where(epi <= max_epipolar_px, d, np.inf)
    ia = np.arange(len(fa.uv))
    part = np.argpartition(d, 1, axis=1)[:, :2]
    first = np.where(d[ia, part[:, 0]] <= d[ia, part[:, 1]], part[:, 0], part[:, 1])
    second = np.where(first == part[:, 0], part[:, 1], part[:, 0])
    d1, d2 = d[ia, first], d[ia, second]
    ok = np.isfinite(d1) & ((d1 < ratio * d2) | ~np.isfinite(d2))
    if max_distance is not None:
        ok &= d1 <= max_distance
    back = np.argmin(d, axis=0)
    ok &= back[first] == ia
    return np.stack([ia[ok], first[ok]], axis=1)


def triangulate_pair(cam_a: CameraModel, cam_b: CameraModel, uv_a: np.ndarray, uv_b: np.ndarray,
                     max_error_px: float = 2.0, min_angle_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate observed (distorted) pixel pairs with two known cameras.

    Returns:
        (N, 3) points, (N,) mean reprojection error in pixels and the (M,) bool mask of the
        input pairs that were kept (in front of both cameras, error <= ``max_error_px``,
        triangulation angle >= ``min_angle_deg``).
    """
    uv_a = np.asarray(uv_a, np.float64).reshape(-1, 2)
    uv_b = np.asarray(uv_b, np.float64).reshape(-1, 2)
    if len(uv_a) == 0:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, bool)
    na = undistort_pixels(cam_a, uv_a)
    nb = undistort_pixels(cam_b, uv_b)
    Xh = cv2.triangulatePoints(cam_a.P, cam_b.P, na.T, nb.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (Xh[:3] / Xh[3]).T
    pa, za = cam_a.project(X)
    pb, zb = cam_b.project(X)
    err = 0.5 * (np.linalg.norm(pa - uv_a, axis=1) + np.linalg.norm(pb - uv_b, axis=1))
    ra = X - cam_a.center
    rb = X - cam_b.center
    angle = vector_angle_deg(ra, rb)
    keep = np.isfinite(X).all(1) & (za > 0) & (zb > 0) & (err <= max_error_px) & (angle >= min_angle_deg)
    return X[keep], err[keep], keep


def order_pairs(order: list[str], loop: bool = False) -> list[tuple[str, str]]:
    """Consecutive cameras of a rig order (and last-first when ``loop``, for a closed ring)."""
    pairs = list(zip(order[:-1], order[1:]))
    if loop and len(order) > 2:
        pairs.append((order[-1], order[0]))
    return pairs


def camera_pairs(cameras: dict[str, CameraModel], max_axis_angle_deg: float = 120.0,
                 max_neighbors: int = 2) -> list[tuple[str, str]]:
    """Pairs to match: each camera with its ``max_neighbors`` nearest cameras by optical-axis
    angle, keeping pairs within ``max_axis_angle_deg`` (wider pairs match badly and cost time)."""
    names = sorted(cameras)
    axes = np.array([cameras[n].R[2] for n in names])
    ang = vector_angle_deg(axes[:, None], axes[None])
    out = set()
    for i in range(len(names)):
        for j in np.argsort(ang[i])[1:max_neighbors + 1]:
            if ang[i, j] <= max_axis_angle_deg:
                out.add((names[min(i, j)], names[max(i, j)]))
    return sorted(out)


def triangulate_known(images: dict[str, np.ndarray], cameras: dict[str, CameraModel], kind: str = "sift",
                      max_features: int = 4000, max_side_px: int = 1200, max_epipolar_px: float | None = None,
                      max_error_px: float | None = None, pairs: list[tuple[str, str]] | None = None,
                      features: dict[str, Features] | None = None, ratio: float = 0.85,
                      max_distance: float | None = -1.0, confirm_views: bool = False) -> TriangulatedPoints:
    """Sparse points of a shot whose cameras are known: detect, match along epipolar lines, triangulate.

    Args:
        images: camera id -> (H, W, 3) RGB uint8 at that camera's resolution.
        cameras: camera id -> CameraModel (ids missing from ``images`` are ignored).
        kind: ``"sift"`` or ``"orb"``.
        max_epipolar_px, max_error_px: thresholds in full-resolution pixels; by default 2.5 px
            and 2 px scaled by the detection downscale factor.
        pairs: camera pairs to match (default ``camera_pairs``).
        features: precomputed features to reuse.
        ratio: ratio test among the candidates in the epipolar band.
        max_distance: absolute descriptor limit; -1 = the default for ``kind`` (0.42 for RootSIFT,
            64 bits for ORB: on the Pose2Sim cameras, 90 degrees apart, the median guided match
            is at 0.57 and mostly wrong, the few true unguided matches at 0.28-0.38); None = none.
        confirm_views: keep only points seen through one feature in two pairs (three views) whose
            two-view triangulations agree within 1 % of the range: far fewer, much cleaner points.

    Returns:
        TriangulatedPoints (one point per kept two-view match).
    """
    names = [n for n in sorted(images) if n in cameras]
    feats = dict(features or {})
    todo = [n for n in names if n not in feats]
    feats.update(zip(todo, thread_map(lambda n: detect(images[n], cameras[n], kind, max_features, max_side_px), todo)))
    scale = max(max(cameras[n].image_size_wh) / max_side_px for n in names) if names else 1.0
    scale = max(scale, 1.0)
    epi_px = max_epipolar_px if max_epipolar_px is not None else 2.5 * scale
    err_px = max_error_px if max_error_px is not None else 2.0 * scale
    if max_distance is not None and max_distance < 0:
        max_distance = 0.42 if kind == "sift" else 64.0
    pts, cols, errs, stats = [], [], [], {}
    # per camera: feature index -> [(point index in the concatenated output)], for confirm_views
    owners: dict[str, dict[int, list[int]]] = {n: {} for n in names}
    count = 0
    pair_list = list(pairs if pairs is not None else camera_pairs({n: cameras[n] for n in names}))

    def match_pair(ab: tuple[str, str]):
        a, b = ab
        F = fundamental_from_cameras(cameras[a], cameras[b])
        m = match_guided(feats[a], feats[b], F, epi_px, ratio, max_distance)
        return (m,) + tuple(triangulate_pair(cameras[a], cameras[b], feats[a].uv[m[:, 0]], feats[b].uv[m[:, 1]], err_px))

    for (a, b), (m, X, e, keep) in zip(pair_list, thread_map(match_pair, pair_list)):
        stats[f"{a}-{b}"] = int(len(X))
        if len(X):
            uv = feats[a].uv[m[keep, 0]]
            img = images[a]
            xi = np.clip(np.round(uv[:, 0]).astype(int), 0, img.shape[1] - 1)
            yi = np.clip(np.round(uv[:, 1]).astype(int), 0, img.shape[0] - 1)
            c = img[yi, xi, :3] if img.ndim == 3 else np.repeat(img[yi, xi, None], 3, axis=1)
            pts.append(X)
            cols.append(c.astype(np.uint8))
            errs.append(e)
            for k, (ia, ib) in enumerate(m[keep]):
                owners[a].setdefault(int(ia), []).append(count + k)
                owners[b].setdefault(int(ib), []).append(count + k)
            count += len(X)
    if not pts:
        return TriangulatedPoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), stats)
    P, Cc, E = np.vstack(pts), np.vstack(cols), np.concatenate(errs)
    if not confirm_views:
        return TriangulatedPoints(P, Cc, E, stats)
    # Keep only points confirmed by a second pair through a shared feature (a three-view track):
    # the two two-view points must agree within 1 % of their distance to the shared camera.
    out_p, out_c, out_e = [], [], []
    used = np.zeros(len(P), bool)
    for n in names:
        C = cameras[n].center
        for idxs in owners[n].values():
            if len(idxs) < 2:
                continue
            Q = P[idxs]
            mid = np.median(Q, axis=0)
            tol = 0.01 * np.linalg.norm(mid - C)
            if np.all(np.linalg.norm(Q - mid, axis=1) <= tol) and not used[idxs].all():
                used[idxs] = True
                out_p.append(Q.mean(0))
                out_c.append(Cc[idxs[0]])
                out_e.append(E[idxs].mean())
    stats["confirmed"] = len(out_p)
    if not out_p:
        return TriangulatedPoints(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), stats)
    return TriangulatedPoints(np.array(out_p), np.array(out_c, np.uint8), np.array(out_e), stats)
