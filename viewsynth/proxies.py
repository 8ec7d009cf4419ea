"""Rig frame, camera order, foreground/background split and the proxies (paper section 3.2).

Convention:
    World coordinates and cam_from_world cameras as in ``viewsynth.camera``.
    ``up`` is the rig's vertical (``rig_up``): the normal of the camera centres' plane, or the
    direction orthogonal to the cameras' image x axes, or ``-mean(R[1])``.
    The rig frame (``viewsynth.scene``): x along the camera baseline from left to right
    (agreeing with the cameras' image x), y up, z towards the subject;
    ``X_rig = rig_from_world @ (X_world - rig_origin)``. x right, y up, z forward is a
    left-handed frame, so ``rig_from_world`` is orthonormal with determinant -1 (a rotation
    composed with the y flip of the camera convention); use it to express coordinates, not as a
    quaternion.

Layouts:
    ``"arc"``: cameras spread over less than 180 degrees around the subject; ordered by rig x.
    ``"ring"``: the cameras surround the subject (Pose2Sim, Middlebury rings); ordered by
    azimuth around the subject's vertical axis, going the way each camera's image x points,
    starting after the largest angular gap (so an open ring is a path of adjacent cameras).
"""

from __future__ import annotations

import numpy as np

from viewsynth.camera import CameraModel
from viewsynth.scene import BACKGROUND, FOREGROUND, Cylinder, Plane, homography_dst_from_src

RING_COVERAGE_DEG = 180.0
# Fewer foreground points than this cannot place a cylinder (robust spreads need a few).
MIN_FOREGROUND_POINTS = 3


class ThinForeground(ValueError):
    """The split left fewer than ``MIN_FOREGROUND_POINTS`` foreground points (a weakly textured
    subject: the simulated person seen by 4 cameras gets 1 or 2 structure-from-motion points
    against 300 on the wall)."""

    def __init__(self, n_foreground: int, n_background: int):
        super().__init__(f"k-means left {n_foreground} foreground and {n_background} background points; "
                         f"need {MIN_FOREGROUND_POINTS} of each")
        self.n_foreground, self.n_background = n_foreground, n_background


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"cannot normalise a zero vector {v}")
    return v / n


def _check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    return p


def world_up(cameras: dict[str, CameraModel]) -> np.ndarray:
    """(3,) world up: opposite to the mean of the cameras' image-y axes (``-mean(R[1])``)."""
    if not cameras:
        raise ValueError("world_up needs at least one camera")
    return _unit(-np.mean([c.R[1] for c in cameras.values()], axis=0))


def rig_up(cameras: dict[str, CameraModel], center: np.ndarray | None = None) -> np.ndarray:
    """(3,) the vertical of the rig, sign agreeing with ``world_up``.

    ``-mean(R[1])`` is only the vertical when the cameras look level: a rig looking down at
    15 degrees tilts it by 15 degrees (measured on the simulated arc), which tilts the cylinder.
    In order of preference:

    1. the normal of the plane of the camera centres when they span a plane (rings, curved
       arcs): a rig is levelled more precisely than its cameras' tilts and rolls (Pose2Sim:
       2 degrees from the true vertical, against 9 for the mean image y; on the Middlebury
       ring, with upside-down views, the mean image y is near zero);
    2. the direction orthogonal to every camera's image x axis (``R[0]``, horizontal for a
       camera without roll however much it tilts), when those span the horizontal plane;
    3. ``-mean(R[1])``.

    ``center`` is unused (kept for symmetry with the other rig functions).
    """
    minus_y = -np.mean([c.R[1] for c in cameras.values()], axis=0)
    up = _unit(minus_y) if np.linalg.norm(minus_y) > 1e-9 else np.array([0.0, 0.0, 1.0])
    if len(cameras) < 3:
        return up

    def signed(n: np.ndarray) -> np.ndarray:
        return _unit(n if n @ up >= 0 else -n)

    C = np.array([c.center for c in cameras.values()])
    _, S, Vt = np.linalg.svd(C - C.mean(0), full_matrices=False)
    if len(S) == 3 and S[0] > 0 and S[1] > 0.3 * S[0] and S[2] < 0.3 * S[1]:
        return signed(Vt[2])
    X = np.array([c.R[0] for c in cameras.values()])
    _, S, Vt = np.linalg.svd(X, full_matrices=False)
    if len(S) == 3 and S[1] > 0.1 * S[0]:
        return signed(Vt[2])
    return up


def look_at_point(cameras: dict[str, CameraModel]) -> np.ndarray:
    """(3,) least-squares point closest to every camera's optical axis (where the rig aims).

    Falls back to the point one mean camera spacing in front of the mean centre when the axes
    are nearly parallel.
    """
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cameras.values():
        d = c.R[2]
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ c.center
    centers = np.array([c.center for c in cameras.values()])
    if np.linalg.cond(A) > 1e6:
        spread = np.linalg.norm(centers - centers.mean(0), axis=1).mean() if len(centers) > 1 else 1.0
        return centers.mean(0) + np.mean([c.R[2] for c in cameras.values()], axis=0) * max(spread, 1e-6) * 4
    return np.linalg.solve(A, b)


def azimuths_deg(cameras: dict[str, CameraModel], up: np.ndarray, center: np.ndarray) -> dict[str, float]:
    """Azimuth of each camera centre around the vertical axis through ``center``, degrees in [0, 360)."""
    up = _unit(np.asarray(up, float))
    ref = None
    out = {}
    for name, c in cameras.items():
        h = c.center - center
        h = h - (h @ up) * up
        if ref is None:
            ref = _unit(h)
            ref2 = np.cross(up, ref)
        out[name] = float(np.degrees(np.arctan2(h @ ref2, h @ ref)) % 360.0)
    return out


def _largest_gap(az: dict[str, float]) -> tuple[float, str]:
    """(largest angular gap in degrees, camera right after it going counter-clockwise)."""
    names = sorted(az, key=az.get)
    vals = [az[n] for n in names]
    gaps = [(vals[(i + 1) % len(vals)] - vals[i]) % 360.0 for i in range(len(vals))]
    if len(vals) == 1:
        return 360.0, names[0]
    i = int(np.argmax(gaps))
    return gaps[i], names[(i + 1) % len(names)]


def rig_layout(cameras: dict[str, CameraModel], up: np.ndarray, center: np.ndarray) -> str:
    """``"ring"`` when the cameras cover at least 180 degrees of azimuth around the subject, else ``"arc"``."""
    if len(cameras) < 3:
        return "arc"
    gap, _ = _largest_gap(azimuths_deg(cameras, up, center))
    return "ring" if 360.0 - gap >= RING_COVERAGE_DEG else "arc"


def rig_frame(cameras: dict[str, CameraModel], up: np.ndarray | None = None, center: np.ndarray | None = None,
              layout: str | None = None) -> tuple[np.ndarray, np.ndarray, str, list[str]]:
    """The rig frame, the layout and the camera order.

    Args:
        cameras: registered cameras.
        up: world up (default ``world_up``).
        center: the subject's centre (default ``look_at_point``).
        layout: force ``"arc"`` or ``"ring"`` (default ``rig_layout``).

    Returns:
        rig_from_world (3, 3) with rows x, y, z; rig_origin (3,) (the mean camera centre);
        layout; camera ids in order (left to right for an arc, by azimuth for a ring).
    """
    if len(cameras) < 2:
        raise ValueError(f"a rig frame needs at least 2 cameras, got {len(cameras)}")
    center = look_at_point(cameras) if center is None else np.asarray(center, float)
    up = rig_up(cameras, center) if up is None else _unit(np.asarray(up, float))
    layout = layout or rig_layout(cameras, up, center)
    names = sorted(cameras)
    centers = np.array([cameras[n].center for n in names])
    origin = centers.mean(0)
    mean_x = np.mean([cameras[n].R[0] for n in names], axis=0)
    mean_z = np.mean([cameras[n].R[2] for n in names], axis=0)

    if layout == "arc":
        h = centers - origin
        h = h - np.outer(h @ up, up)
        _, _, Vt = np.linalg.svd(h, full_matrices=False)
        x = Vt[0] - (Vt[0] @ up) * up
        if np.linalg.norm(x) < 1e-9:
            x = mean_x - (mean_x @ up) * up
        x = _unit(x)
        if x @ mean_x < 0:
            x = -x
        z = np.cross(x, up)
        if z @ mean_z < 0:
            z = -z
        R = np.stack([x, up, z])
        order = sorted(names, key=lambda n: float((cameras[n].center - origin) @ x))
        return R, origin, layout, order

    if layout != "ring":
        raise ValueError(f"layout must be 'arc' or 'ring', got {layout!r}")
    az = azimuths_deg(cameras, up, center)
    # Which way of increasing azimuth moves a camera towards its own image right?
    ref_name = names[0]
    href = cameras[ref_name].center - center
    href = _unit(href - (href @ up) * up)
    ref2 = np.cross(up, href)
    sign = 0.0
    for n in names:
        a = np.radians(az[n])
        radial = np.cos(a) * href + np.sin(a) * ref2
        tangent = np.cross(up, radial)  # direction of increasing azimuth
        sign += float(tangent @ cameras[n].R[0])
    if sign < 0:
        az = {n: (360.0 - v) % 360.0 for n, v in az.items()}
    _, start = _largest_gap(az)
    a0 = az[start]
    order = sorted(names, key=lambda n: (az[n] - a0) % 360.0)
    mid = order[len(order) // 2]
    zh = mean_z - (mean_z @ up) * up
    if np.linalg.norm(zh) < 0.3:
        zh = cameras[mid].R[2] - (cameras[mid].R[2] @ up) * up
    z = _unit(zh)
    x = np.cross(up, z)
    if x @ cameras[mid].R[0] < 0:
        x = -x
    return np.stack([x, up, z]), origin, layout, order


# --- foreground / background ---------------------------------------------------------------

def robust_inliers(points: np.ndarray, k: float = 8.0) -> np.ndarray:
    """(N,) bool: points within ``median + k * MAD`` of the median distance to the median point.

    Drops the gross outliers (mismatches triangulated far away) that would otherwise take a
    k-means cluster of their own.
    """
    p = _check_points(points)
    if len(p) < 5:
        return np.ones(len(p), bool)
    d = np.linalg.norm(p - np.median(p, axis=0), axis=1)
    med = np.median(d)
    mad = np.median(np.abs(d - med)) + 1e-12
    return d <= med + k * 1.4826 * mad


def kmeans(features: np.ndarray, k: int = 2, seed: int = 0, iters: int = 50, restarts: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """k-means with k-means++ seeding and restarts: ``cv2.kmeans`` (deterministic for a seed).

    Args:
        features: (N, D) or (N,) float (clustered in float32, as cv2 requires).
        k: clusters.
        seed: OpenCV's RNG seed, set before clustering (``cv2.setRNGSeed``: its RNG is per thread).
        iters: Lloyd iterations per restart at most.
        restarts: k-means++ seedings tried; the least compact result is kept.

    Returns:
        (N,) int labels in [0, k) and (k, D) float64 centres (the mean of each cluster).
    """
    import cv2

    X = np.asarray(features, dtype=np.float64)
    if X.ndim == 1:
        X = X[:, None]
    if X.ndim != 2 or len(X) < k:
        raise ValueError(f"k-means needs (N, D) features with N >= k = {k}, got shape {X.shape}")
    cv2.setRNGSeed(int(seed))
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, int(iters), 1e-6)
    _, lab, _ = cv2.kmeans(X.astype(np.float32), k, None, criteria, int(restarts), cv2.KMEANS_PP_CENTERS)
    lab = lab.ravel().astype(np.int64)
    centers = np.array([X[lab == j].mean(0) if np.any(lab == j) else np.full(X.shape[1], np.nan) for j in range(k)])
    return lab, centers


def split_foreground(points: np.ndarray, rig_from_world: np.ndarray, up: np.ndarray, subject: np.ndarray,
                     layout: str = "arc", seed: int = 0, features: str = "depth",
                     evidence: np.ndarray | None = None) -> np.ndarray:
    """k-means (k = 2, the paper) into foreground F (the subject) and background B.

    Features: ``"depth"`` (default for arcs), the rig-frame z (depth along the rig's viewing
    direction); ``"distance"``, each point's distance to the subject point (always used for
    rings, where the background surrounds the subject and its 3D centroid sits on the
    subject); ``"xyz"``, the rig-frame coordinates (the paper's 3D clustering). Measured on the
    simulated rig (a 0.6 m wide subject 2 m in front of a 16 m wide textured wall): ``"xyz"``
    cuts the wall into left and right halves and ``"distance"`` puts the wall near the subject
    in F (half the points each time, cylinder radius ~20x too big); ``"depth"`` separates them.

    Rule for which cluster is the subject: the one whose median lies nearer ``subject``
    (the optical axes' least-squares meeting point: a bullet-time rig aims at its subject).

    With ``evidence`` ((N,) in [0, 1], e.g. ``viewsynth.reuse.silhouette_evidence``: how often
    a point falls on the subject's silhouettes), k-means runs on (geometric feature scaled to
    about 0..1, evidence) and the subject is the cluster with the higher mean evidence: things
    near the subject that are not the subject (the Pose2Sim treadmill) go to B.

    Args:
        points: (N, 3) world points, N >= 4.
        rig_from_world: (3, 3) rig axes (rows), for ``"xyz"``.
        up: (3,) world up.
        subject: (3,) the point the rig aims at.
        layout: ``"arc"`` or ``"ring"`` (a ring always uses ``"distance"``).

    Returns:
        (N,) int8 labels, ``FOREGROUND`` or ``BACKGROUND``.
    """
    p = _check_points(points)
    if len(p) < 4:
        raise ValueError(f"need at least 4 points to split foreground and background, got {len(p)}")
    if features not in ("depth", "distance", "xyz"):
        raise ValueError(f"features must be 'depth', 'distance' or 'xyz', got {features!r}")
    if features == "distance" or layout == "ring":
        feats = np.linalg.norm(p - subject, axis=1)[:, None]
    elif features == "depth":
        feats = ((p - subject) @ np.asarray(rig_from_world)[2])[:, None]
    else:
        feats = (p - subject) @ np.asarray(rig_from_world).T
    if evidence is not None:
        ev = np.asarray(evidence, float).reshape(-1)
        if ev.shape[0] != len(p):
            raise ValueError(f"evidence must have shape ({len(p)},), got {np.shape(evidence)}")
        f = feats - np.median(feats, axis=0)
        scale = np.percentile(np.abs(f), 90, axis=0) + 1e-12
        lab, _ = kmeans(np.hstack([f / scale * 0.5, ev[:, None]]), 2, seed=seed)
        means = [ev[lab == j].mean() if np.any(lab == j) else -1.0 for j in (0, 1)]
        return np.where(lab == int(np.argmax(means)), FOREGROUND, BACKGROUND).astype(np.int8)
    lab, _ = kmeans(feats, 2, seed=seed)
    dist = [np.linalg.norm(np.median(p[lab == j], axis=0) - subject) if np.any(lab == j) else np.inf for j in (0, 1)]
    fg = int(np.argmin(dist))
    return np.where(lab == fg, FOREGROUND, BACKGROUND).astype(np.int8)


# --- proxies ---------------------------------------------------------------------------------

def _fit_circle(q: np.ndarray, iters: int = 3) -> tuple[np.ndarray, float] | None:
    """Robust algebraic (Kasa) circle fit to (N, 2) points: (centre (2,), radius) or None."""
    keep = np.ones(len(q), bool)
    for _ in range(iters):
        if keep.sum() < 5:
            return None
        A = np.hstack([2 * q[keep], np.ones((keep.sum(), 1))])
        b = (q[keep] ** 2).sum(1)
        sol, *_ = np.linalg.lstsq(A, b, rcond=None)
        c = sol[:2]
        r2 = sol[2] + c @ c
        if not np.isfinite(r2) or r2 <= 0:
            return None
        r = float(np.sqrt(r2))
        res = np.abs(np.linalg.norm(q - c, axis=1) - r)
        mad = np.median(res[keep]) + 1e-12
        keep = res <= 3.0 * 1.4826 * mad + 1e-9
    return c, r


def fit_cylinder(points_fg: np.ndarray, up: np.ndarray, radius_pct: float = 90.0, height_pct: tuple[float, float] = (1.0, 99.0),
                 min_size: float = 1e-3, toward: np.ndarray | None = None) -> Cylinder:
    """Vertical cylinder around the foreground points, from robust spreads (outliers do not inflate it).

    The points are the subject's visible surface, its front half for an arc: their median lies
    about a radius in front of the axis (0.26 m on the simulated 0.3 m subject). So the axis is
    a robust circle fit to the points' horizontal positions when that fit is plausible (radius
    at most twice the points' own spread and the centre behind the points as seen from
    ``toward``), else the median horizontal position. Radius: the ``radius_pct`` percentile of
    horizontal distances to the axis; height: between the ``height_pct`` percentiles along
    ``up``; gross outliers (``robust_inliers``) are ignored first.

    Args:
        points_fg: (N, 3) foreground points, N >= 3.
        up: (3,) axis direction.
        toward: (3,) the rig's centre (the mean camera centre), or None.
    """
    p = _check_points(points_fg, "points_fg")
    if len(p) < 3:
        raise ValueError(f"a cylinder needs at least 3 foreground points, got {len(p)}")
    up = _unit(np.asarray(up, float))
    p = p[robust_inliers(p, k=4.0)]
    # Again on the horizontal distance alone: a tall subject's height inflates the 3D spread, so
    # a few mismatches far in front of a thin (weakly textured) subject pass the 3D test.
    flat0 = p - np.outer(p @ up, up)
    d = np.linalg.norm(flat0 - np.median(flat0, axis=0), axis=1)
    near = d <= np.median(d) + 4.0 * 1.4826 * np.median(np.abs(d - np.median(d))) + 1e-12
    if near.sum() >= 3:
        p = p[near]
    hgt = p @ up
    lo, hi = np.percentile(hgt, height_pct)
    flat = p - np.outer(hgt, up)
    base = np.median(flat, axis=0)  # median horizontal position (on the plane through 0)
    e1 = _unit(np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0]))
    e2 = np.cross(up, e1)
    q = np.stack([(flat - base) @ e1, (flat - base) @ e2], axis=1)
    spread = float(np.percentile(np.linalg.norm(q, axis=1), radius_pct))
    fit = _fit_circle(q) if len(q) >= 10 else None
    if fit is not None:
        c2, r_fit = fit
        center_h = base + c2[0] * e1 + c2[1] * e2
        ok = r_fit <= 2.0 * max(spread, 1e-12) and np.linalg.norm(c2) <= 2.0 * max(spread, 1e-12)
        if ok and toward is not None:
            v = np.asarray(toward, float) - base
            v = v - (v @ up) * up
            ok = float((center_h - base) @ v) <= 0  # the axis is behind the visible surface
        if ok:
            base = center_h
    horiz = flat - base
    r = float(np.percentile(np.linalg.norm(horiz, axis=1), radius_pct))
    half = 0.5 * float(hi - lo)
    scale = max(r, half, min_size)
    return Cylinder(base + 0.5 * (lo + hi) * up, up, max(r, 0.05 * scale), max(half, 0.05 * scale))


def aim_cylinder(cameras: dict[str, CameraModel], up: np.ndarray, subject: np.ndarray,
                 height_fraction: float = 0.9, radius_per_height: float = 0.15) -> Cylinder:
    """A vertical cylinder on the rig's aim, for when the points say nothing of the subject.

    A bullet-time rig aims at its subject and frames it: the axis goes through ``subject`` along
    ``up``, the height is ``height_fraction`` of the median vertical extent of the cameras' views
    at the aim's depth, the radius ``radius_per_height`` of that height (a standing person).

    Args:
        cameras: registered cameras (pinhole K, cam_from_world).
        up: (3,) the rig's vertical.
        subject: (3,) the aim point (``look_at_point``), world units.

    Returns:
        Cylinder in world units.
    """
    up = _unit(np.asarray(up, float))
    subject = np.asarray(subject, float)
    spans = []
    for cam in cameras.values():
        depth = float((subject - cam.center) @ cam.R[2])
        if depth > 0:
            spans.append(cam.image_size_wh[1] / float(cam.K[1, 1]) * depth)
    if not spans:
        raise ValueError("the rig's aim point is behind every camera: no cylinder can stand there")
    height = height_fraction * float(np.median(spans))
    return Cylinder(subject, up, radius_per_height * height, 0.5 * height)


def robust_mean(points: np.ndarray, trim_pct: float = 10.0) -> np.ndarray:
    """(3,) mean of the points nearest the median (the farthest ``trim_pct`` % dropped)."""
    p = _check_points(points)
    d = np.linalg.norm(p - np.median(p, axis=0), axis=1)
    keep = d <= np.percentile(d, 100 - trim_pct)
    return p[keep].mean(0)


def paper_plane(points_bg: np.ndarray, rig_from_world: np.ndarray) -> Plane:
    """The paper's background plane: through mu_B with normal (0, 0, 1) in the rig frame (facing the rig)."""
    return Plane(robust_mean(points_bg), np.asarray(rig_from_world)[2])


def ransac_plane(points_bg: np.ndarray, toward: np.ndarray, threshold: float | None = None, iters: int = 300,
                 seed: int = 0) -> Plane:
    """RANSAC plane on the background points, refined by least squares on its inliers.

    Args:
        points_bg: (N, 3), N >= 3.
        toward: (3,) a point (the rig's centre) the normal is turned away from, so the normal
            points like the rig's z (from the cameras into the scene).
        threshold: inlier distance (default 2 % of the points' robust extent).
    """
    p = _check_points(points_bg, "points_bg")
    if len(p) < 3:
        raise ValueError(f"a plane needs at least 3 points, got {len(p)}")
    rng = np.random.default_rng(seed)
    if threshold is None:
        ext = np.percentile(p, 95, axis=0) - np.percentile(p, 5, axis=0)
        threshold = 0.02 * float(np.linalg.norm(ext)) + 1e-12
    best_in, best_count = None, -1
    for _ in range(iters):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n = n / np.linalg.norm(n)
        inl = np.abs((p - a) @ n) <= threshold
        if inl.sum() > best_count:
            best_count, best_in = int(inl.sum()), inl
    q = p[best_in] if best_in is not None and best_count >= 3 else p
    m = q.mean(0)
    _, _, Vt = np.linalg.svd(q - m, full_matrices=False)
    n = Vt[2]
    if n @ (m - np.asarray(toward, float)) < 0:
        n = -n
    return Plane(m, n)


def per_camera_planes(points_bg: np.ndarray, cameras: dict[str, CameraModel], fallback: Plane) -> dict[str, Plane]:
    """One background plane per camera, facing it, at the median depth of the background it sees.

    For rings, where no single plane faces every camera. A camera that sees fewer than 5
    background points gets ``fallback``'s depth along its axis.
    """
    p = _check_points(points_bg, "points_bg")
    out = {}
    for name, cam in cameras.items():
        uv, z = cam.project(p, distort=False) if len(p) else (np.zeros((0, 2)), np.zeros(0))
        w, h = cam.image_size_wh
        vis = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) if len(p) else np.zeros(0, bool)
        axis = cam.R[2]
        if vis.sum() >= 5:
            depth = float(np.median(z[vis]))
        else:
            denom = float(fallback.normal @ axis)
            depth = float(fallback.normal @ (fallback.point - cam.center) / denom) if abs(denom) > 1e-6 else 1.0
            depth = depth if depth > 0 else 1.0
        out[name] = Plane(cam.center + depth * axis, axis)
    return out


def cylinder_mask(cyl: Cylinder, cam: CameraModel, dilate_px: int = 8) -> np.ndarray:
    """(H, W) uint8 mask (255 inside) of the cylinder's image in ``cam``."""
    import cv2

    w, h = cam.image_size_wh
    a = cyl.axis
    e1 = _unit(np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0]))
    e2 = np.cross(a, e1)
    th = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    ring = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2
    pts = np.vstack([cyl.center + s * cyl.half_height * a + cyl.radius * ring for s in (-1, 1)])
    uv, z = cam.project(pts, distort=False)
    mask = np.zeros((h, w), np.uint8)
    if np.all(z > 0):
        hull = cv2.convexHull(uv.astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(mask, hull, 255)
    if dilate_px > 0:
        mask = cv2.dilate(mask, np.ones((2 * dilate_px + 1,) * 2, np.uint8))
    return mask


def score_plane(planes: Plane | dict[str, Plane], cameras: dict[str, CameraModel], order: list[str],
                images: dict[str, np.ndarray], cylinder: Cylinder | None = None, max_side_px: int = 400) -> float:
    """How well a background plane renders: warp each camera's image onto its neighbour through
    the plane and take the mean absolute grey difference (0..255) on the neighbour's background
    pixels (outside the cylinder's image, inside the warped image). Lower is better.

    Args:
        planes: one Plane, or per-camera planes (the source camera's plane is used).
        order: camera ids in rig order; neighbours are consecutive ids.
        images: camera id -> (H, W, 3) RGB uint8.
    """
    import cv2

    errs, weights = [], []
    for a, b in zip(order[:-1], order[1:]):
        if a not in images or b not in images:
            continue
        pl = planes[a] if isinstance(planes, dict) else planes
        ca, cb = cameras[a], cameras[b]
        s = min(1.0, max_side_px / max(cb.image_size_wh))
        try:
            H = homography_dst_from_src(cb, ca, pl)
        except ValueError:
            continue
        S_b = np.diag([s, s, 1.0])
        S_a_inv = np.diag([1 / s, 1 / s, 1.0])
        Hs = S_b @ H @ S_a_inv
        ga = cv2.resize(cv2.cvtColor(images[a][..., :3], cv2.COLOR_RGB2GRAY), None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        gb = cv2.resize(cv2.cvtColor(images[b][..., :3], cv2.COLOR_RGB2GRAY), None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        hb, wb = gb.shape
        warped = cv2.warpPerspective(ga, Hs, (wb, hb), flags=cv2.INTER_LINEAR, borderValue=0)
        valid = cv2.warpPerspective(np.full_like(ga, 255), Hs, (wb, hb), flags=cv2.INTER_NEAREST, borderValue=0) > 0
        if cylinder is not None:
            fg = cv2.resize(cylinder_mask(cylinder, cb), (wb, hb), interpolation=cv2.INTER_NEAREST) > 0
            valid &= ~fg
        n = int(valid.sum())
        if n < 0.05 * valid.size:  # the plane maps almost nothing into the neighbour: as bad as it gets
            errs.append(128.0)
            weights.append(1.0)
            continue
        errs.append(float(np.abs(warped.astype(np.float32) - gb.astype(np.float32))[valid].mean()))
        weights.append(1.0)
    return float(np.average(errs, weights=weights)) if errs else float("nan")


# --- the whole geometry ----------------------------------------------------------------------

def build_geometry(cameras: dict[str, CameraModel], points: np.ndarray, colors: np.ndarray | None = None,
                   images: dict[str, np.ndarray] | None = None, layout: str | None = None, seed: int = 0,
                   masks: dict[str, np.ndarray] | None = None, aim_fallback: bool = False, **meta):
    """Rig frame, order, k-means split, cylinder and background planes -> ``ShotGeometry``.

    Args:
        cameras: registered cameras (>= 2).
        points: (N, 3) world points (N >= 8); gross outliers (``robust_inliers``) are dropped
            from the stored cloud.
        colors: (N, 3) uint8 RGB or None.
        images: camera id -> RGB image; when given, every background candidate (paper plane,
            RANSAC plane, per-camera planes for rings) is scored with ``score_plane`` and the best
            single plane becomes ``plane``.
        layout: force ``"arc"``/``"ring"``.
        masks: camera id -> subject silhouette (H, W) at the camera's resolution, or None: with
            masks, the visual hull's surface joins the points and the split uses the
            silhouette evidence (``split_foreground``).
        aim_fallback: when the split leaves too few foreground points, stand the cylinder on
            the cameras' aim (``aim_cylinder``) instead of raising ``ThinForeground``.
        meta: passed to ShotGeometry (``source``, ``dropped``, ``reprojection_error_px``, ``stages_s``).

    Raises:
        ThinForeground: too few foreground points (without ``aim_fallback``).
        ValueError: too few cameras, points or background points.
    """
    from viewsynth.scene import ShotGeometry

    pts = _check_points(points)
    if len(pts) < 8:
        raise ValueError(f"need at least 8 points to build the proxies, got {len(pts)}: too little texture "
                         "or overlap; check the images or the calibration")
    cols = np.zeros((len(pts), 3), np.uint8) if colors is None else np.asarray(colors, np.uint8).reshape(-1, 3)
    keep = robust_inliers(pts)
    # points behind every camera are not scene points
    in_front = np.zeros(len(pts), bool)
    for cam in cameras.values():
        in_front |= (pts @ cam.R[2] + cam.t[2]) > 0
    keep &= in_front
    pts, cols = pts[keep], cols[keep]
    subject = look_at_point(cameras)
    up = rig_up(cameras, subject)
    R, origin, layout, order = rig_frame(cameras, up, subject, layout)
    evidence = None
    if masks:
        from viewsynth.reuse import silhouette_evidence, visual_hull_points

        reach = float(np.median([np.linalg.norm(c.center - subject) for c in cameras.values()]))
        hull = visual_hull_points(masks, cameras, subject, 0.45 * reach)
        if len(hull):
            pts = np.vstack([pts, hull])
            cols = np.vstack([cols, np.full((len(hull), 3), 255, np.uint8)])
        evidence = silhouette_evidence(pts, masks, cameras)
    labels = split_foreground(pts, R, up, subject, layout, seed=seed, evidence=evidence)
    n_fg, n_bg = int(np.sum(labels == FOREGROUND)), int(np.sum(labels == BACKGROUND))
    if n_bg < 3 <= n_fg and len(pts) >= 20:
        # A background of one or two stray points is an outlier, not the scene's back layer: split the
        # rest again (a thin foreground is ThinForeground's, below).
        rest = labels == FOREGROUND
        pts, cols = pts[rest], cols[rest]
        evidence = evidence[rest] if evidence is not None else None
        labels = split_foreground(pts, R, up, subject, layout, seed=seed, evidence=evidence)
        if np.sum(labels == BACKGROUND) < 3:
            # Still no second layer: the points are the background (a subject with too little texture
            # to triangulate), and the subject's points are too few (ThinForeground, or the aim).
            labels = np.full(len(pts), BACKGROUND, labels.dtype)
    F, B = pts[labels == FOREGROUND], pts[labels == BACKGROUND]
    if len(B) < 3:
        raise ValueError(f"k-means left {len(F)} foreground and {len(B)} background points; need 3 background")
    if len(F) < MIN_FOREGROUND_POINTS and not aim_fallback:
        raise ThinForeground(len(F), len(B))
    cyl = fit_cylinder(F, up, toward=origin) if len(F) >= MIN_FOREGROUND_POINTS else aim_cylinder(cameras, up, subject)
    candidates = {"paper": paper_plane(B, R), "ransac": ransac_plane(B, origin, seed=seed)}
    planes = per_camera_planes(B, cameras, candidates["paper"]) if layout == "ring" else {}
    scores: dict[str, float] = {}
    kind = "paper"
    if images:
        for k, pl in candidates.items():
            scores[k] = score_plane(pl, cameras, order, images, cyl)
        if planes:
            scores["per_camera"] = score_plane(planes, cameras, order, images, cyl)
        finite = {k: v for k, v in scores.items() if np.isfinite(v)}
        if finite:
            kind = min(finite, key=finite.get)
    single = kind if kind in candidates else min((k for k in candidates if np.isfinite(scores.get(k, np.nan))),
                                                  key=lambda k: scores[k], default="paper")
    return ShotGeometry(
        cameras=dict(cameras), order=order, layout=layout, points=pts, colors=cols, labels=labels,
        cylinder=cyl, plane=candidates[single], up=up, rig_from_world=R, rig_origin=origin, planes=planes,
        plane_kind=kind, plane_candidates=candidates, plane_scores=scores, **meta)
