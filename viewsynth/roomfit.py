"""A room's floor and walls fitted to the shot's 3-D points (issue 15, background depth).

The background proxy of a rig that surrounds the subject is ``viewsynth.render.Room``: a floor,
optional wall planes and a cylinder wall where no plane is hit. ``fit_room_planes`` finds the
planes: a floor (normal within ``max_tilt_deg`` of the rig's up) and up to ``max_walls``
vertical walls, each by RANSAC on the points left once the subject's neighbourhood is dropped,
refined by least squares on its inliers. What the points do not support is said as a reason
(``RoomPlanes.reasons``), never raised: the caller keeps its floor and cylinder wall there.

Convention:
    World coordinates as in ``viewsynth.scene``; units are the calibration's (metres on a rig).
    ``up`` is the rig's vertical (``ShotGeometry.up``). A floor's normal points up (into the
    room); a wall's normal is horizontal and points into the room, towards the subject, so a
    point X is inside every wall when ``(X - wall.point) . wall.normal > 0``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viewsynth.scene import Cylinder, Plane

SUBJECT_MARGIN = 1.5  # points within this many subject radii of its axis (and its height + margin) are dropped
THRESHOLD_SHARE = 0.015  # default inlier distance: this share of the cameras' median distance from the axis
MIN_INLIERS = 15
MIN_INLIER_SHARE = 0.05  # ... and at least this share of the points left
MIN_SPAN_THRESHOLDS = 8.0  # a plane's inliers spread over at least this many thresholds (not one blob)
FLOOR_MAX_OFFSET = 0.35  # the floor within this share of the subject's height of its cylinder's bottom
FLOOR_MAX_NORMAL_ERROR_DEG = 0.5  # a fitted floor normal less certain than this: the rig's up instead
MAX_SCORED_POINTS = 4000  # RANSAC scores its samples on at most this many points (memory: samples x points)


@dataclass(frozen=True)
class RoomPlanes:
    """The planes the points support.

    Attributes:
        floor: the floor (normal up), or None.
        walls: vertical walls (normals into the room), nearest the subject first.
        floor_inliers: the floor's inlier count (0 without a floor).
        wall_inliers: each wall's inlier count.
        points_used: the points left after the subject's neighbourhood was dropped.
        threshold: the inlier distance used, world units.
        reasons: why the floor or a further wall was not kept (empty when nothing is missing);
            each names the count or the check that failed.
    """

    floor: Plane | None
    walls: tuple[Plane, ...]
    floor_inliers: int
    wall_inliers: tuple[int, ...]
    points_used: int
    threshold: float
    reasons: tuple[str, ...]

    @property
    def supported(self) -> bool:
        """True when the points support at least one plane."""
        return self.floor is not None or bool(self.walls)

    def to_dict(self) -> dict:
        return {"floor": None if self.floor is None else self.floor.to_dict(),
                "walls": [w.to_dict() for w in self.walls], "floor_inliers": int(self.floor_inliers),
                "wall_inliers": [int(n) for n in self.wall_inliers], "points_used": int(self.points_used),
                "threshold": float(self.threshold), "reasons": list(self.reasons)}


def _basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane orthogonal to unit ``up``."""
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def ring_samples(camera_centres: np.ndarray, up: np.ndarray, center: np.ndarray, per_gap: int = 16) -> np.ndarray:
    """(M * per_gap, 3) points on the closed ring through the camera centres: between cameras
    adjacent in azimuth around the axis (``center``, ``up``), the azimuth, the distance from the
    axis and the height interpolated linearly. A virtual path between two cameras stays near it,
    so a wall must leave all of it inside."""
    c = np.asarray(camera_centres, float).reshape(-1, 3)
    e1, e2 = _basis(up)
    rel = c - center
    az = np.arctan2(rel @ e2, rel @ e1)
    r = np.hypot(rel @ e1, rel @ e2)
    h = rel @ up
    o = np.argsort(az)
    az, r, h = az[o], r[o], h[o]
    nxt = np.roll(np.arange(len(az)), -1)
    gap = np.mod(az[nxt] - az, 2 * np.pi)
    if len(az) == 1:
        gap[:] = 2 * np.pi
    s = np.arange(per_gap) / per_gap
    a = az[:, None] + s * gap[:, None]
    rr = r[:, None] + s * (r[nxt] - r)[:, None]
    hh = h[:, None] + s * (h[nxt] - h)[:, None]
    pts = center + (rr * np.cos(a))[..., None] * e1 + (rr * np.sin(a))[..., None] * e2 + hh[..., None] * up
    return pts.reshape(-1, 3)


def _refit(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares plane (mean, unit normal) of (N, 3) points."""
    m = q.mean(0)
    _, _, Vt = np.linalg.svd(q - m, full_matrices=False)
    return m, Vt[2]


def _normal_error_deg(q: np.ndarray) -> float:
    """The standard error, degrees, of the least-squares normal of (N, 3) centred points: the
    residuals' rms over sqrt(N) times the spread along the weaker in-plane direction."""
    if len(q) < 4:
        return 90.0
    s = np.linalg.svd(q, compute_uv=False)
    return float(np.degrees(np.arctan2(s[2], s[1] * np.sqrt(len(q)))))


def _scored(p: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """At most ``MAX_SCORED_POINTS`` of (N, D) points, drawn at random, to score samples on."""
    return p if len(p) <= MAX_SCORED_POINTS else p[rng.choice(len(p), MAX_SCORED_POINTS, replace=False)]


def _span(x: np.ndarray) -> float:
    """The 5-95 percentile range of (N,) values."""
    return float(np.percentile(x, 95) - np.percentile(x, 5)) if len(x) else 0.0


def _fit_floor(p: np.ndarray, up: np.ndarray, subject: Cylinder, thr: float, min_in: int, max_tilt_deg: float,
               iters: int, rng: np.random.Generator, inside_pts: np.ndarray) -> tuple[Plane | None, np.ndarray, str]:
    """The floor by RANSAC on 3-point samples whose normal is within ``max_tilt_deg`` of up."""
    h_bottom = -subject.half_height  # the cylinder's bottom, from its centre along up
    tol = FLOOR_MAX_OFFSET * 2.0 * subject.half_height
    h = (p - subject.center) @ up
    cand = np.nonzero(np.abs(h - h_bottom) <= tol + thr)[0]  # the subject stands on the floor
    none = np.zeros(len(p), bool)
    if len(cand) < min_in:
        return None, none, (f"floor: {len(cand)} points within {tol:.3g} of the subject's feet "
                            f"(height {h_bottom:+.3g} from its centre), need {min_in}")
    cos_tilt = np.cos(np.deg2rad(max_tilt_deg))
    q = p[cand]
    idx = rng.integers(0, len(q), size=(iters, 3))
    a, b, c = q[idx[:, 0]], q[idx[:, 1]], q[idx[:, 2]]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1)
    good = norm > 1e-12
    n = n[good] / norm[good, None]
    a = a[good]
    n *= np.sign(n @ up)[:, None]
    keep = (n @ up) >= cos_tilt
    n, a = n[keep], a[keep]
    # the rig's up itself through candidate points: a floor whose points lie near a line still fits
    q_up = q[rng.choice(len(q), min(len(q), iters), replace=False)]
    n = np.vstack([n, np.broadcast_to(up, q_up.shape)])
    a = np.vstack([a, q_up])
    ps = _scored(p, rng)
    counts = (np.abs(np.einsum("kj,nj->kn", n, ps) - np.einsum("kj,kj->k", n, a)[:, None]) <= thr).sum(1)
    best = int(np.argmax(counts))
    inl = np.abs((p - a[best]) @ n[best]) <= thr
    m, nn = _refit(p[inl]) if inl.sum() >= 3 else (a[best], n[best])
    nn = nn * np.sign(nn @ up) if nn @ up != 0 else up
    if nn @ up < cos_tilt:  # the inliers lie on a line: keep the sample's normal
        nn = n[best]
    if _normal_error_deg(p[inl] - m) > FLOOR_MAX_NORMAL_ERROR_DEG:  # a few points: the rig's up knows better
        nn, m = up, m - ((m - a[best]) @ up) * up + float(np.median((p[inl] - a[best]) @ up)) * up
    inl = np.abs((p - m) @ nn) <= thr
    if inl.sum() < min_in:
        return None, none, f"floor: best horizontal plane has {int(inl.sum())} inliers within {thr:.3g}, need {min_in}"
    e1, e2 = _basis(nn)
    span = min(_span(p[inl] @ e1), _span(p[inl] @ e2))
    if span < MIN_SPAN_THRESHOLDS * thr:
        return None, none, f"floor: its {int(inl.sum())} inliers span {span:.3g}, under {MIN_SPAN_THRESHOLDS:g} x {thr:.3g}"
    above = (inside_pts - m) @ nn
    if above.min() <= thr:
        return None, none, f"floor: at height {float((m - subject.center) @ up):+.3g} a camera is not above it"
    return Plane(m, nn), inl, ""


def _fit_wall(p: np.ndarray, up: np.ndarray, subject: Cylinder, thr: float, min_in: int, iters: int,
              rng: np.random.Generator, inside_pts: np.ndarray) -> tuple[Plane | None, np.ndarray, str]:
    """One vertical wall by RANSAC on 2-point samples of the points' horizontal projection,
    among the lines that leave ``inside_pts`` (the cameras' ring) inside by over ``thr``."""
    none = np.zeros(len(p), bool)
    if len(p) < min_in:
        return None, none, f"wall: {len(p)} points left, need {min_in}"
    e1, e2 = _basis(up)
    xy = np.stack([(p - subject.center) @ e1, (p - subject.center) @ e2], 1)
    ring = np.stack([(inside_pts - subject.center) @ e1, (inside_pts - subject.center) @ e2], 1)
    idx = rng.integers(0, len(p), size=(iters, 2))
    d = xy[idx[:, 1]] - xy[idx[:, 0]]
    norm = np.linalg.norm(d, axis=1)
    good = norm > 1e-12
    n = np.stack([-d[good, 1], d[good, 0]], 1) / norm[good, None]
    off = np.einsum("kj,kj->k", n, xy[idx[good, 0]])  # line: n . x = off
    n *= np.where(off > 0, -1.0, 1.0)[:, None]  # normal towards the axis (the subject)
    off = np.einsum("kj,kj->k", n, xy[idx[good, 0]])
    inside = (ring @ n.T - off).min(0) > thr  # every ring point on the subject's side
    if not inside.any():
        return None, none, "wall: every line through two points cuts the cameras' ring"
    n, off = n[inside], off[inside]
    counts = (np.abs(_scored(xy, rng) @ n.T - off) <= thr).sum(0)
    best = int(np.argmax(counts))
    inl = np.abs(xy @ n[best] - off[best]) <= thr
    if inl.sum() < min_in:
        return None, none, f"wall: best vertical plane has {int(inl.sum())} inliers within {thr:.3g}, need {min_in}"
    # least squares on the inliers' horizontal projection (the wall stays vertical)
    m2 = xy[inl].mean(0)
    _, _, Vt = np.linalg.svd(xy[inl] - m2, full_matrices=False)
    n2 = Vt[1] if n[best] @ Vt[1] >= 0 else -Vt[1]
    o2 = float(n2 @ m2)
    if (ring @ n2 - o2).min() <= thr:
        n2, o2 = n[best], float(off[best])
    inl = np.abs(xy @ n2 - o2) <= thr
    along = np.array([-n2[1], n2[0]])
    span_along, span_up = _span(xy[inl] @ along), _span((p[inl] - subject.center) @ up)
    if inl.sum() < min_in:
        return None, none, f"wall: the refined plane has {int(inl.sum())} inliers within {thr:.3g}, need {min_in}"
    if span_along < MIN_SPAN_THRESHOLDS * thr or span_up < 0.5 * MIN_SPAN_THRESHOLDS * thr:
        return None, none, (f"wall: its {int(inl.sum())} inliers span {span_along:.3g} along and {span_up:.3g} up, "
                            f"under {MIN_SPAN_THRESHOLDS:g} and {0.5 * MIN_SPAN_THRESHOLDS:g} x {thr:.3g}")
    normal = n2[0] * e1 + n2[1] * e2
    point = subject.center + o2 * normal + float(np.median((p[inl] - subject.center) @ up)) * up
    return Plane(point, normal), inl, ""


def fit_room_planes(points: np.ndarray, up: np.ndarray, subject: Cylinder, camera_centres: np.ndarray,
                    threshold: float | None = None, min_inliers: int = MIN_INLIERS, max_walls: int = 4,
                    max_tilt_deg: float = 10.0, iters: int = 500, seed: int = 0) -> RoomPlanes:
    """Fit a floor and up to ``max_walls`` vertical walls to a room's points.

    The points within ``SUBJECT_MARGIN`` subject radii of the subject's axis, from its
    cylinder's bottom minus a threshold to a quarter of its height above its top, are dropped
    (the subject must not become a wall; the floor under its feet goes with it). The floor:
    RANSAC over 3-point samples with a normal within ``max_tilt_deg`` of ``up`` (and ``up``
    through each point), among the points within ``FLOOR_MAX_OFFSET`` of the subject's height
    of its cylinder's bottom (the subject stands on the floor); every camera must be above it; a
    fitted normal less certain than ``FLOOR_MAX_NORMAL_ERROR_DEG`` gives way to ``up``.
    Then, on the points not on the floor, walls one at a time: RANSAC over 2-point samples of
    the horizontal projection (a wall is vertical), among the lines that leave the cameras'
    ring (``ring_samples``) on the subject's side by more than the threshold; its inliers taken
    out before the next. A plane is kept with at least ``max(min_inliers, MIN_INLIER_SHARE x
    points used)`` inliers spread over ``MIN_SPAN_THRESHOLDS`` thresholds (not one blob), and
    refined by least squares on them.

    Args:
        points: (N, 3) world points (structure from motion, triangulated, stereo), any labels.
        up: (3,) the rig's up (normalised here).
        subject: the subject's cylinder (axis along ``up``).
        camera_centres: (M, 3) the cameras' centres, M >= 1.
        threshold: inlier distance, world units; default ``THRESHOLD_SHARE`` of the cameras'
            median distance from the subject's axis.
        min_inliers: fewest inliers of a plane.
        max_walls: most walls.
        max_tilt_deg: the floor normal's largest angle to ``up``.
        iters: RANSAC samples per plane.
        seed: the samples' random seed (reproducible fits).

    Returns:
        ``RoomPlanes``; ``reasons`` says what the points did not support (never an exception for
        that).

    Raises:
        ValueError: a bad shape (points not (N, 3), no camera centre, a zero ``up``).
    """
    p = np.asarray(points, float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {p.shape}")
    cams = np.asarray(camera_centres, float)
    if cams.ndim != 2 or cams.shape[1] != 3 or len(cams) < 1:
        raise ValueError(f"camera_centres must be (M, 3) with M >= 1, got {cams.shape}")
    u = np.asarray(up, float).reshape(3)
    if not np.linalg.norm(u) > 0:
        raise ValueError(f"up must be a non-zero vector, got {u}")
    u = u / np.linalg.norm(u)
    p = p[np.all(np.isfinite(p), axis=1)]
    rel = p - subject.center
    h = rel @ u
    r = np.linalg.norm(rel - h[:, None] * u, axis=1)
    rel_c = cams - subject.center
    cam_r = np.linalg.norm(rel_c - (rel_c @ u)[:, None] * u, axis=1)
    thr = float(threshold) if threshold is not None else THRESHOLD_SHARE * float(np.median(cam_r))
    on_subject = (r < SUBJECT_MARGIN * subject.radius) & (h > -subject.half_height - thr) \
        & (h < 1.5 * subject.half_height)
    p = p[~on_subject]
    min_in = max(int(min_inliers), int(np.ceil(MIN_INLIER_SHARE * len(p))))
    rng = np.random.default_rng(seed)
    ring = ring_samples(cams, u, subject.center)
    reasons = []
    floor, on_floor, why = _fit_floor(p, u, subject, thr, min_in, max_tilt_deg, iters, rng, ring)
    if why:
        reasons.append(why)
    rest = p[~on_floor]
    if floor is not None:  # walls stand on the floor: points under it are noise
        rest = rest[(rest - floor.point) @ floor.normal > thr]
    walls, wall_in = [], []
    while len(walls) < max_walls:
        wall, inl, why = _fit_wall(rest, u, subject, thr, min_in, iters, rng, ring)
        if wall is None:
            if not walls or len(rest) >= min_in:  # "no more points" after the walls found is not news
                reasons.append(why)
            break
        walls.append(wall)
        wall_in.append(int(inl.sum()))
        rest = rest[~inl]
    order = np.argsort([float((subject.center - w.point) @ w.normal) for w in walls])
    return RoomPlanes(floor, tuple(walls[i] for i in order), int(on_floor.sum()), tuple(wall_in[i] for i in order),
                      len(p), thr, tuple(reasons))
