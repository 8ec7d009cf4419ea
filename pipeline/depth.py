"""The depth stage: the subject's depth and confidence per camera from every camera's soft mask
(issue 15; the algorithms are ``viewsynth.hull`` and ``viewsynth.planesweep``, docs/depth.md).

It needs every mask, so it runs after the last one, where all textures are collected: in the
renderer (``pipeline.render.render_shot`` with ``proxies="depth"`` calls ``shot_depth``), before
the path. Its files are ``depth/<cam>.png`` (uint16, metres = value x ``depth_unit_m``, 0 =
none), ``depth/<cam>_conf.png`` (uint8, confidence x 255) and ``depth/<cam>.json`` (the unit
and the stage's facts), all through ``ShotDir``. Its time is ``stages_s.depth``.

A camera left out (empty or full mask, inconsistent with the hull, no depth, the subject
outside the box) is a warning naming it and the reason; the others go on.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.shotdir import ShotDir, read_json
from viewsynth import imageio
from viewsynth.camera import CameraModel, vector_angle_deg
from viewsynth.hull import (
    CameraIssue,
    auto_k,
    hull_confidence,
    hull_consistency,
    hull_depth,
    screen_masks,
    silhouette_distance_px,
    visual_hull,
)
from viewsynth.parallel import default_threads, thread_map

log = logging.getLogger("freezeframe.depth")

HULL_VOXELS = 128  # along the subject box's longest side (1 % of the subject)
SCREEN_VOXELS = 64  # the first, tolerant carve that finds the inconsistent cameras
UNIT_PARALLAX_PX = 0.05  # one depth unit moves a point by at most this much in the nearest neighbour
CONF_STRIDE_PX = 4  # the confidence's agreement term every 4 px (the render's mesh step)
CONF_SCALE = 255  # depth/<cam>_conf.png = confidence x this
MIN_MASK_COVER = 0.75  # a k = 0 hull covering less of the median mask is carved again with k = 1
REFINE_NEIGHBOURS = 2
REFINE_CPU_S_PER_MPX = 5.0  # sweep CPU seconds per megapixel of a depth map's box (27 offsets, 2 neighbours; 4.3 s/Mpx measured with 26 on the test sphere, ec8033a)
REFINE_MIN_SHIFT_PX = 7.0  # the NCC window: a sweep moving the neighbours' samples less than this is not run
REFINE_MAX_DEG = 50.0  # a neighbour farther than this (at the subject) sees another side: no NCC match (a ring's second neighbour, ~46 deg, still matches: docs/depth.md section 2)


class DepthError(ValueError):
    """The depth stage has too few usable cameras (the renderer falls back to the cylinder)."""


@dataclass
class ShotDepth:
    """The depth stage's result.

    Attributes:
        cameras: camera id -> the camera at its depth map's size.
        depths: camera id -> (H, W) float32 camera z, metres (world units), 0 = none.
        confs: camera id -> (H, W) float32 confidence 0..1.
        unit_m: metres per unit of ``depth/<cam>.png``.
        issues: the cameras left out, with the reason.
        k: cameras a hull voxel may be outside of (the final carve).
        refined: cameras whose depth was refined by photo-consistency.
        timings_s: ``{"hull", "depth", "refine", "write"}`` seconds.
    """

    cameras: dict[str, CameraModel]
    depths: dict[str, np.ndarray]
    confs: dict[str, np.ndarray]
    unit_m: float
    issues: list[CameraIssue] = field(default_factory=list)
    k: int = 0
    refined: tuple[str, ...] = ()
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def total_s(self) -> float:
        return float(sum(self.timings_s.values()))


def depth_unit_m(cameras: dict[str, CameraModel], depths: dict[str, np.ndarray],
                 parallax_px: float = UNIT_PARALLAX_PX) -> float:
    """Metres per uint16 unit for a shot: a depth step of one unit moves a point by at most
    ``parallax_px`` in the nearest other camera (``f * B * dz / z^2``, B the baseline, z the
    nearest depth), and the farthest depth still fits in 65535 units.

    Args:
        cameras: every camera of the shot (the baselines).
        depths: camera id -> (H, W) depth, metres, 0 = none.

    Returns:
        The unit, rounded down to 3 significant digits.
    """
    zs = [d[d > 0] for d in depths.values() if (d > 0).any()]
    if not zs:
        raise DepthError("no depth map has a valid pixel")
    units, z_max = [], max(float(z.max()) for z in zs)
    centres = {c: cam.center for c, cam in cameras.items()}
    for c, d in depths.items():
        if not (d > 0).any():
            continue
        others = [np.linalg.norm(centres[c] - centres[o]) for o in centres if o != c]
        baseline = min(others) if others else 1.0
        z_min = float(d[d > 0].min())
        f_px = float(cameras[c].K[0, 0])
        units.append(parallax_px * z_min ** 2 / max(f_px * baseline, 1e-12))
    unit = max(min(units), z_max / 65000.0)
    exp = np.floor(np.log10(unit)) - 2
    return float(np.floor(unit / 10 ** exp) * 10 ** exp)


def compute_depth(cameras: dict[str, CameraModel], masks: dict[str, np.ndarray],
                  images: dict[str, np.ndarray] | None = None, refine: bool = False,
                  budget_s: float | None = None, voxels: int = HULL_VOXELS,
                  draw_cameras: dict[str, CameraModel] | None = None) -> ShotDepth:
    """The hull and per-camera depth and confidence (pure: no files).

    The hull is carved first with k = 1 (a voxel may be outside one camera's mask) at
    ``SCREEN_VOXELS`` to find the cameras inconsistent with the others (most of the mask
    outside that hull: a mask of something else, or shifted; not the hull's projection
    outside the mask, which a fat k = 1 hull of few cameras gives good masks too), then with
    k = 0 at ``voxels`` without them (docs/depth.md: on clean masks k = 0 is 2.6 dB better), or
    k = 1 when the k = 0 hull covers under ``MIN_MASK_COVER`` of the median mask (masks that
    each lack a part of the subject: a weak segmenter). Under 4 cameras k = 0 from the start
    (``auto_k``).

    Args:
        cameras: camera id -> camera at its mask's size (with its lens distortion: the carve
            honours it).
        masks: camera id -> (H, W) uint8 soft mask (subject high).
        images: camera id -> (H, W, 3) uint8 RGB of ``draw_cameras``, for ``refine``.
        draw_cameras: the cameras the depth maps are drawn in (default ``cameras``); the
            renderer passes the undistorted pinhole ones its textures were remapped to.
        refine: refine each depth by a plane sweep with its ``REFINE_NEIGHBOURS`` nearest
            cameras within ``REFINE_MAX_DEG`` at the subject (a camera without one is not
            refined); skipped (with a log line) when ``budget_s`` is below its estimated wall
            time (``REFINE_CPU_S_PER_MPX`` x the depth boxes' megapixels, over the threads).
        budget_s: seconds the refinement may take (None: no limit).

    Raises:
        DepthError: fewer than 2 cameras usable for the hull, or none with depth.
    """
    t0 = time.perf_counter()
    named = {c: cameras[c] for c in cameras if c in masks}
    issues = [CameraIssue(c, "missing_mask", f"camera {c}: no mask") for c in cameras if c not in masks]
    sdf: dict[str, np.ndarray] = {}  # the masks' distance transforms, once for every carve below
    drawn: dict[str, np.ndarray] = {}  # the final hull's depth in ``named``'s cameras, where drawn already
    screened = screen_masks(named, masks)[0]
    sdf.update(zip(screened, thread_map(lambda c: silhouette_distance_px(masks[c]), screened)))
    try:
        if auto_k(len(named)) > 0:
            # the final carve of every usable camera starts beside the screening, which most often
            # leaves none out (the carves are numpy and OpenCV: the GIL is free for the other)
            every = {c: named[c] for c in screened}
            with ThreadPoolExecutor(1, thread_name_prefix="hull") as ahead:
                final = ahead.submit(visual_hull, every, masks, voxels=voxels, k=0, check_consistency=False, sdf_px=sdf)
                screen = visual_hull(named, masks, voxels=SCREEN_VOXELS, k=1, check_consistency=False, sdf_px=sdf)
                usable = {c: named[c] for c in screen.cameras}
                bad = hull_consistency(screen, usable, masks, check_miss=False)
                issues += list(screen.issues) + bad
                keep = {c: cam for c, cam in usable.items() if c not in {b.camera for b in bad}}
                hull = (final.result() if list(keep) == list(every)
                        else visual_hull(keep, masks, voxels=voxels, k=0, check_consistency=False, sdf_px=sdf))
            drawn = dict(zip(keep, thread_map(lambda c: hull_depth(hull, keep[c]), list(keep))))  # once: the pins are often these
            cover = median_mask_cover(hull, keep, masks, drawn)
            if cover < MIN_MASK_COVER:
                # masks that each miss a part of the subject (a weak segmenter): the k = 0
                # intersection keeps only what all agree on; k = 1 lets each one be outvoted
                tolerant = visual_hull(keep, masks, voxels=voxels, k=1, check_consistency=False, sdf_px=sdf)
                log.info("depth: k = 0 hull covers %.0f %% of the median mask, k = 1 %.0f %%: using k = 1",
                         100 * cover, 100 * median_mask_cover(tolerant, keep, masks))
                hull, drawn = tolerant, {}
        else:
            hull = visual_hull(named, masks, voxels=voxels, k=0, sdf_px=sdf)
        issues += [i for i in hull.issues if i not in issues]
    except ValueError as exc:
        raise DepthError(f"no visual hull: {exc}") from exc
    t1 = time.perf_counter()
    left_out = {i.camera for i in issues}
    draw = [c for c in named if c not in left_out]
    pins = {c: (draw_cameras or named).get(c, named[c]) for c in draw}
    voters = {c: named[c] for c in hull.cameras}
    sdf = {c: sdf[c] if c in sdf else silhouette_distance_px(masks[c]) for c in voters}
    def depth_and_confidence(c: str):
        d = drawn[c] if c in drawn and pins[c].same_as(named[c]) else hull_depth(hull, pins[c])
        if not (d > 0).any():
            return None
        return d, hull_confidence(d, pins[c], voters, masks, sdf_px=sdf, stride_px=CONF_STRIDE_PX)

    depths, confs = {}, {}
    for c, got in zip(draw, thread_map(depth_and_confidence, draw)):  # per camera: the cores are free here
        if got is None:
            issues.append(CameraIssue(c, "no_depth", f"camera {c}: the hull does not project into its image"))
        else:
            depths[c], confs[c] = got
    if not depths:
        raise DepthError("the hull reaches no camera's image: " + "; ".join(i.detail for i in issues))
    t2 = time.perf_counter()
    refined = []
    if refine and images:
        plan = refine_plan(pins, depths, images)
        cost = REFINE_CPU_S_PER_MPX * sum(box_mpx(depths[c]) for c in plan) / max(1, min(len(plan), default_threads()))
        if not plan:
            log.info("depth refinement skipped: no camera has a neighbour within %.0f deg whose samples the "
                     "sweep moves by %.0f px or more", REFINE_MAX_DEG, REFINE_MIN_SHIFT_PX)
        elif budget_s is not None and cost > budget_s:
            log.info("depth refinement skipped: about %.0f s for %d cameras, over the %.0f s budget",
                     cost, len(plan), budget_s)
        else:
            refined = _refine(pins, depths, confs, images, plan)
    t3 = time.perf_counter()
    unit = depth_unit_m(pins, depths)
    return ShotDepth(pins, depths, confs, unit, issues, hull.k, tuple(refined),
                     {"hull": t1 - t0, "depth": t2 - t1, "refine": t3 - t2})


def median_mask_cover(hull, cameras: dict[str, CameraModel], masks: dict[str, np.ndarray],
                      drawn: dict[str, np.ndarray] | None = None) -> float:
    """The median over cameras of the share of the mask (>= half) inside the hull's projection
    (``drawn``: the hull's ``hull_depth`` in these cameras, when already drawn)."""
    cover = []
    for c, cam in cameras.items():
        on = masks[c] >= 128 if masks[c].dtype == np.uint8 else masks[c] >= 0.5
        d = drawn[c] if drawn is not None and c in drawn else hull_depth(hull, cam)
        cover.append(float((on & (d > 0)).sum()) / max(int(on.sum()), 1))
    return float(np.median(cover)) if cover else 0.0


def box_mpx(depth: np.ndarray) -> float:
    """Megapixels of the bounding box of a depth map's valid pixels (what the sweep works on)."""
    ys, xs = np.nonzero(depth > 0)
    return 0.0 if len(xs) == 0 else float((xs.max() - xs.min() + 1) * (ys.max() - ys.min() + 1)) / 1e6


def refine_plan(cameras: dict[str, CameraModel], depths: dict[str, np.ndarray],
                images: dict[str, np.ndarray]) -> dict[str, list[str]]:
    """camera id -> its ``REFINE_NEIGHBOURS`` nearest cameras by angle at its subject (the
    depth's centroid pixel at its median depth), within ``REFINE_MAX_DEG``; a camera with none
    is left out, and so is one whose neighbours see the sweep's whole range move their samples
    by under ``REFINE_MIN_SHIFT_PX`` (median over them): there the sweep cannot tell its
    hypotheses apart (the sim's arc, 7 degrees apart: 2-5 px, and its refined subject was 0.2 dB
    worse than the hull's; dinoSparseRing: 32-59 px)."""
    from viewsynth.planesweep import DEFAULT_SWEEP, shift_px

    plan = {}
    for c, d in depths.items():
        ys, xs = np.nonzero(d > 0)
        if c not in images or len(xs) == 0:
            continue
        cam = cameras[c]
        z = float(np.median(d[ys, xs]))
        ray = np.linalg.inv(cam.K) @ np.array([xs.mean(), ys.mean(), 1.0]) * z
        at = cam.R.T @ (ray - cam.t)
        ang = {o: vector_angle_deg(cam.center - at, cameras[o].center - at)
               for o in cameras if o != c and o in images}
        near = [o for o in sorted(ang, key=ang.get) if ang[o] <= REFINE_MAX_DEG][:REFINE_NEIGHBOURS]
        if not near:
            continue
        moves = [shift_px(cam, cameras[o], float(xs.mean()), float(ys.mean()), z * (1 + DEFAULT_SWEEP[0]),
                          z * (1 + DEFAULT_SWEEP[-1])) for o in near]
        if float(np.median(moves)) >= REFINE_MIN_SHIFT_PX:
            plan[c] = near
    return plan


def _refine(cameras, depths, confs, images, plan: dict[str, list[str]]) -> list[str]:
    from viewsynth.planesweep import refine_depth_photo

    names = list(plan)

    def one(c: str):
        return refine_depth_photo(depths[c], cameras[c], images[c], [(cameras[o], images[o]) for o in plan[c]])

    for c, (d2, c2) in zip(names, thread_map(one, names)):
        depths[c] = d2
        confs[c] = np.maximum(confs[c] * 0.5, c2) * (d2 > 0)  # the hull's where the sweep kept nothing
    return names


def fused_points(result: ShotDepth, images: dict[str, np.ndarray] | None = None,
                 stride_px: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Every camera's depth back-projected into one cloud (for the viewer), every ``stride_px``.

    Returns:
        ((N, 3) float32 world points, (N, 3) uint8 RGB colours from ``images``, grey without).
    """
    from viewsynth.hull import backproject

    pts, cols = [], []
    for c, d in result.depths.items():
        sub = np.zeros_like(d)
        sub[::stride_px, ::stride_px] = d[::stride_px, ::stride_px]
        X, pix = backproject(sub, result.cameras[c])
        pts.append(X.astype(np.float32))
        img = (images or {}).get(c)
        cols.append(img[pix[:, 1], pix[:, 0]] if img is not None else np.full((len(X), 3), 180, np.uint8))
    if not pts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    return np.concatenate(pts), np.concatenate(cols)


def write_depth(shot: ShotDir, result: ShotDepth) -> list[Path]:
    """``depth/<cam>.png``, ``depth/<cam>_conf.png`` and ``depth/<cam>.json`` for every camera
    with depth (the JSON last: a reader that finds it finds both images)."""
    written = []
    for c, d in result.depths.items():
        conf = np.clip(np.round(result.confs[c] * CONF_SCALE), 0, 255).astype(np.uint8)
        w, h = result.cameras[c].image_size_wh
        written += shot.write_depth(c, imageio.encode_image(quantised(d, result.unit_m), ".png"),
                                    imageio.encode_image(conf, ".png"),
                                    {"depth_unit_m": result.unit_m, "conf_scale": CONF_SCALE,
                                     "size_wh": [w, h], "source": "hull+photo" if c in result.refined else "hull",
                                     "k": result.k, "hull_cameras": sorted(result.depths),
                                     "left_out": {i.camera: i.reason for i in result.issues}})
    return written


def quantised(depth: np.ndarray, unit_m: float) -> np.ndarray:
    """(H, W) uint16 depth in units of ``unit_m``, 0 = none (the file's content)."""
    q = np.clip(np.round(depth.astype(np.float64) / unit_m), 0, 65535).astype(np.uint16)
    q[depth <= 0] = 0
    return q


def read_depth(shot: ShotDir, cameras: dict[str, CameraModel]) -> ShotDepth | None:
    """The depth files of ``cameras`` (those with a ``depth/<cam>.json``), or None when none has."""
    depths, confs, unit, left_out = {}, {}, None, {}
    for c in cameras:
        meta = read_json(shot.depth_json(c))
        if meta is None:
            continue
        left_out.update(meta.get("left_out", {}))
        q = imageio.read_image(shot.depth(c), cv2.IMREAD_UNCHANGED)
        unit = float(meta["depth_unit_m"])
        depths[c] = (q.astype(np.float64) * unit).astype(np.float32)
        confs[c] = imageio.read_gray(shot.depth_conf(c)).astype(np.float32) / float(meta.get("conf_scale", CONF_SCALE))
    if not depths:
        return None
    issues = [CameraIssue(c, r, f"camera {c}: left out ({r}) when the depth files were written") for c, r in left_out.items()]
    return ShotDepth({c: cameras[c] for c in depths}, depths, confs, unit, issues)


def shot_depth(shot_dir: str | Path, cameras: dict[str, CameraModel], masks: dict[str, np.ndarray],
               images: dict[str, np.ndarray] | None = None, refine: bool = False,
               budget_s: float | None = None, reuse: bool = True,
               draw_cameras: dict[str, CameraModel] | None = None, writer: Executor | None = None) -> ShotDepth:
    """The stage on a shot folder: the depth files when every camera of ``masks`` has them or
    was left out when they were written (``reuse``), else ``compute_depth`` and ``write_depth``; each camera left out is logged
    as a warning naming it.

    ``writer``: the files are written there (its future logs a failure as a warning) and the
    result is returned at once: the render needs the arrays, a later re-render the files.

    Raises:
        DepthError: as ``compute_depth``.
    """
    shot = ShotDir(shot_dir)
    t0 = time.perf_counter()
    if reuse:
        have = read_depth(shot, {c: (draw_cameras or cameras).get(c, cameras[c]) for c in masks})
        if have is not None and set(have.depths) | {i.camera for i in have.issues} >= set(masks):
            have.timings_s = {"read": time.perf_counter() - t0}
            return have
    result = compute_depth(cameras, masks, images, refine=refine, budget_s=budget_s, draw_cameras=draw_cameras)
    for issue in result.issues:
        log.warning("depth: camera %s left out (%s): %s", issue.camera, issue.reason, issue.detail)
    if writer is not None:
        writer.submit(_write_or_warn, shot, result)
        return result
    t1 = time.perf_counter()
    write_depth(shot, result)
    result.timings_s["write"] = time.perf_counter() - t1
    return result


def _write_or_warn(shot: ShotDir, result: ShotDepth) -> None:
    try:
        write_depth(shot, result)
    except OSError as exc:
        log.warning("depth: the depth files of %s were not written (%s); a re-render computes them again",
                    shot.root, exc)
