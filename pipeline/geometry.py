"""The geometry stage: shot folder in, ``geometry.json`` + ``points.ply`` out (paper section 3.2).

Three paths, the one taken is ``ShotGeometry.source``:

- ``"reuse"``: a previous shot of the same rig is given and no camera moved since
  (``viewsynth.reuse``): its poses are kept; the new foreground comes from low-resolution ORB
  triangulated with those poses, joined to the previous background points.
- ``"calibration"``: a rig calibration is known: no pose estimation, SIFT matched along the
  epipolar lines of the known cameras and triangulated.
- ``"sfm"``: structure from motion with pycolmap (``viewsynth.sfm``).

Then the proxies (``viewsynth.proxies.build_geometry``): rig frame, order, k-means F/B,
cylinder, background planes.
"""

from __future__ import annotations

import json
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.shotdir import CALIBRATION_JSON, GEOMETRY_JSON, ShotDir
from viewsynth import imageio
from viewsynth.camera import CameraModel, save_calibration
from viewsynth.importers import load_calibration
from viewsynth.parallel import thread_map
from viewsynth.scene import BACKGROUND, ShotGeometry

log = logging.getLogger("freezeframe.geometry")
MIN_SFM_IMAGES = 3  # freezeframe sfm goes on without unreadable photos while this many remain

IMAGE_EXTS = (".jpg", ".jpeg", ".png")
# Cheap foreground evidence of a reused calibration: ORB, longer side at most this (measured on
# the simulated rig: 400 px gives a cylinder 23 % too narrow, 800 px 7 %).
REUSE_ORB_FEATURES = 1500
REUSE_ORB_SIDE_PX = 800


class GeometryError(ValueError):
    """The shot's geometry could not be computed (the message says why and what to do)."""


# --- reading a shot ------------------------------------------------------------------------

def frame_files(shot_dir: str | os.PathLike) -> dict[str, Path]:
    """camera id -> image file in ``shot_dir/frames/``."""
    frames = ShotDir(shot_dir).frames_dir
    if not frames.is_dir():
        raise GeometryError(f"{shot_dir} has no frames/ folder (not a shot folder?)")
    out = {}
    for p in sorted(frames.iterdir()):
        if p.suffix.lower() in IMAGE_EXTS and not p.name.startswith("."):
            out[p.stem] = p
    if not out:
        raise GeometryError(f"{frames} holds no frames (*.jpg, *.png)")
    return out


def frame_meta(shot_dir: str | os.PathLike, cam: str) -> dict:
    """``frames/<cam>.json`` (image_size_wh, focal_px_guess, timing), {} when absent."""
    p = ShotDir(shot_dir).frame_json(cam)
    if not p.is_file():
        return {}
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        log.warning("ignoring unreadable %s: %s", p, exc)
        return {}


def focal_guesses(shot_dir: str | os.PathLike, cams: list[str]) -> dict[str, float]:
    """camera id -> focal length guess in pixels from the frame metadata (0 = unknown)."""
    out = {}
    for c in cams:
        m = frame_meta(shot_dir, c)
        f = m.get("focal_px_guess") or (m.get("intrinsics") or {}).get("focal_px_guess") or 0.0
        try:
            out[c] = float(f)
        except (TypeError, ValueError):
            out[c] = 0.0
    return out


def _resolve_calibration(calibration, shot_dir: Path, sizes: dict[str, tuple[int, int]]) -> dict[str, CameraModel] | None:
    if calibration is None:
        return None
    if isinstance(calibration, dict):
        return calibration
    path = Path(calibration)
    opts = {"image_sizes_wh": sizes} if path.name.lower().endswith((".qca.txt", ".qca")) else {}
    return load_calibration(path, **opts)


def _fit_cameras_to_images(cams: dict[str, CameraModel], sizes: dict[str, tuple[int, int]]) -> dict[str, CameraModel]:
    """The calibrated cameras that have a frame, adapted to the frame's size.

    A proportional resize (``sx == sy`` within 1 %) rescales K. A frame that differs in one
    dimension only by at most 16 px (the Qualisys 1088 declared vs 1080 decoded width) is taken
    as the same sensor cropped on the right/bottom: K is kept (see docs/geometry.md), with a
    warning. Anything else is an error.
    """
    out = {}
    for name, size in sizes.items():
        cam = cams.get(name)
        if cam is None:
            continue
        cw, ch = cam.image_size_wh
        if (cw, ch) != tuple(size):
            sx, sy = size[0] / cw, size[1] / ch
            cropped = (size[0] == cw and abs(size[1] - ch) <= 16) or (size[1] == ch and abs(size[0] - cw) <= 16)
            if cropped:
                log.warning("camera %s: frame is %dx%d, calibration %dx%d: taken as a crop, K unchanged",
                            name, size[0], size[1], cw, ch)
                cam = CameraModel(name, tuple(size), cam.K, cam.dist, cam.R, cam.t)
            elif abs(sx - sy) <= 0.01:
                cam = cam.scaled(sx, sy)
            else:
                raise GeometryError(f"camera {name}: frame is {size[0]}x{size[1]} but the calibration is "
                                    f"{cw}x{ch} (not a proportional resize); recalibrate or drop --calib to "
                                    "run structure from motion")
        out[name] = cam
    return out


# --- the stage function --------------------------------------------------------------------

_POOL = ThreadPoolExecutor(1, thread_name_prefix="geometry-masks")


def _timed(fn, *args):
    """(fn(*args), its wall seconds)."""
    t0 = time.perf_counter()
    return fn(*args), time.perf_counter() - t0


def subject_masks(images: dict[str, np.ndarray], segmenter) -> dict[str, np.ndarray]:
    """camera id -> (H, W) float32 subject mask from a ``viewsynth.segment`` backend."""
    from viewsynth.segment import segment_image

    return {c: segment_image(im, segmenter).mask for c, im in images.items()}


def process_shot(shot_dir: str | os.PathLike, calibration=None, previous=None, save: bool = True,
                 sfm_options=None, seed: int = 0, segmenter=None) -> ShotGeometry:
    """Compute a shot's geometry from its folder and write ``geometry.json``, ``points.ply`` and
    ``calibration.json`` (the cameras used) into it.

    Args:
        shot_dir: ``DATA/shots/<shot>/`` with ``frames/<cam>.jpg`` (+ ``.json``).
        calibration: None (structure from motion), a path (``calibration.json``, ``*_par.txt``,
            ``.qca.txt``) or ``dict[str, CameraModel]``: known poses, no pose estimation.
        previous: the folder of the rig's previous shot (with ``frames/`` and ``geometry.json``)
            or None. When no camera moved since, its poses are reused.
        save: write the files.
        sfm_options: ``viewsynth.sfm.SfMOptions``.
        segmenter: a ``viewsynth.segment`` backend or None. With known poses (calibration or
            reuse) the subject's silhouettes then add the visual hull to the points and steer
            the foreground split (needed when the cameras are too far apart for features to
            match on the subject, as on the Pose2Sim set).

    Returns:
        ShotGeometry (``source`` says which path was taken, ``stages_s`` the seconds per stage).

    Raises:
        GeometryError, viewsynth.sfm.SfMError, CalibrationError: with what to do.
    """
    from viewsynth.triangulate import order_pairs, triangulate_known

    shot_dir = Path(shot_dir)
    t_start = time.perf_counter()
    files = frame_files(shot_dir)
    images = dict(zip(files, thread_map(lambda p: imageio.read_rgb(p, error=GeometryError), files.values())))
    sizes = {c: (im.shape[1], im.shape[0]) for c, im in images.items()}
    t_read = time.perf_counter() - t_start
    stages: dict[str, float] = {}
    dropped: list[str] = []
    reproj = 0.0
    extra_points = extra_colors = None

    masking = None
    if segmenter is not None and calibration is not None:  # known poses use the masks: segment during the features
        masking = _POOL.submit(_timed, subject_masks, images, segmenter)
    reused = None
    if previous is not None:
        t0 = time.perf_counter()
        reused = _try_reuse(Path(previous), images)
        t_read += time.perf_counter() - t0  # the rig-moved check counts as feature work
    if reused is not None:
        from viewsynth.triangulate import detect

        cams, prev_geo, checks = reused
        t0 = time.perf_counter()
        feats = dict(zip(cams, thread_map(lambda c: detect(images[c], cams[c], "orb", REUSE_ORB_FEATURES,
                                                           REUSE_ORB_SIDE_PX), cams)))
        t1 = time.perf_counter()
        order = [c for c in prev_geo.order if c in cams]
        pairs = order_pairs(order, loop=prev_geo.layout == "ring")
        tri = triangulate_known(images, cams, kind="orb", max_features=REUSE_ORB_FEATURES,
                                max_side_px=REUSE_ORB_SIDE_PX, pairs=pairs, features=feats)
        t2 = time.perf_counter()
        stages.update(features=t1 - t0, matching=t2 - t1, mapping=0.0)
        points, colors = tri.points, tri.colors
        bg = prev_geo.labels == BACKGROUND
        extra_points, extra_colors = prev_geo.points[bg], prev_geo.colors[bg]
        reproj = tri.mean_error_px
        source = "reuse"
        dropped = [c for c in prev_geo.cameras if c not in images]
        log.info("calibration reused (no camera moved: %s); %d new ORB points + %d previous background points",
                 ", ".join(f"{c} {m.shift_px:.2f}px" for c, m in checks.items()), len(points), len(extra_points))
    else:
        known = _resolve_calibration(calibration, shot_dir, sizes)
        if known is not None:
            cams = _fit_cameras_to_images(known, sizes)
            dropped = sorted(c for c in images if c not in cams)
            if dropped:
                log.warning("no calibration for cameras %s: they are left out", ", ".join(dropped))
            if len(cams) < 2:
                raise GeometryError(f"the calibration covers {len(cams)} of the shot's cameras ({', '.join(sorted(images))}); "
                                    "need at least 2: check the camera ids (file stems) against the calibration")
            from viewsynth.triangulate import detect

            t0 = time.perf_counter()
            feats = dict(zip(cams, thread_map(lambda c: detect(images[c], cams[c], "sift"), cams)))
            t1 = time.perf_counter()
            tri = triangulate_known({c: images[c] for c in cams}, cams, kind="sift", features=feats)
            t2 = time.perf_counter()
            stages.update(features=t1 - t0, matching=t2 - t1, mapping=0.0)
            points, colors, reproj = tri.points, tri.colors, tri.mean_error_px
            source = "calibration"
            log.info("known calibration: %d points triangulated, mean error %.2f px", len(points), reproj)
        else:
            from viewsynth.sfm import SfMOptions, run_sfm

            res = run_sfm(files, focal_guesses(shot_dir, list(files)), sfm_options or SfMOptions(seed=seed))
            cams, points, colors = res.cameras, res.points, res.colors
            stages.update(res.stages_s)
            dropped, reproj = res.dropped, res.reprojection_error_px
            source = "sfm"
            log.info("structure from motion: %d/%d cameras, %d points, mean reprojection error %.2f px",
                     len(cams), len(files), len(points), reproj)
    stages["features"] = stages.get("features", 0.0) + t_read

    masks = None
    if masking is not None:
        masks, stages["segmentation"] = masking.result()
        masks = {c: masks[c] for c in cams}
    elif segmenter is not None and source != "sfm":
        masks, stages["segmentation"] = _timed(subject_masks, {c: images[c] for c in cams}, segmenter)
    t0 = time.perf_counter()
    if extra_points is not None and len(extra_points):
        points = np.vstack([points, extra_points])
        colors = np.vstack([colors, extra_colors])
    try:
        geo = _build_proxies(shot_dir.name, cams, points, colors, {c: images[c] for c in cams}, source, seed=seed,
                             dropped=dropped, reprojection_error_px=reproj, masks=masks)
    except ValueError as exc:
        raise GeometryError(f"cannot build the proxies for {shot_dir.name}: {exc}") from exc
    stages["proxies"] = time.perf_counter() - t0
    geo.stages_s = {k: round(float(v), 4) for k, v in stages.items()}
    if save:
        geo.save(shot_dir)
        save_calibration(ShotDir(shot_dir).calibration_json, cams, units="m" if source != "sfm" else "arbitrary")
    return geo


def _build_proxies(shot: str, cams: dict[str, CameraModel], points: np.ndarray, colors: np.ndarray,
                   images: dict[str, np.ndarray], source: str, **kwargs) -> ShotGeometry:
    """``build_geometry``, with two fallbacks when the split leaves too few foreground points.

    A weakly textured subject (the simulated person seen by 4 cameras) gets one or two points
    from structure from motion or ORB against hundreds on the wall. Then: SIFT matched along the
    epipolar lines of the solved cameras joins the points (tens of points on the figure); if
    still too few, the cylinder stands on the cameras' common aim. Each fallback logs a warning.
    """
    from viewsynth.proxies import ThinForeground, build_geometry
    from viewsynth.triangulate import triangulate_known

    try:
        return build_geometry(cams, points, colors, images=images, source=source, **kwargs)
    except ThinForeground as exc:
        thin = exc
    if source != "calibration":  # the calibration path already matched SIFT along the epipolar lines
        tri = triangulate_known(images, cams, kind="sift")
        log.warning("shot %s: only %d foreground points from %s; adding %d SIFT points matched along the "
                    "epipolar lines of the solved cameras", shot, thin.n_foreground, source, len(tri.points))
        points, colors = np.vstack([points, tri.points]), np.vstack([colors, tri.colors])
        try:
            return build_geometry(cams, points, colors, images=images, source=source, **kwargs)
        except ThinForeground as exc:
            thin = exc
    log.warning("shot %s: only %d foreground points: the subject's cylinder stands on the cameras' common aim, "
                "sized by their view (viewsynth.proxies.aim_cylinder)", shot, thin.n_foreground)
    return build_geometry(cams, points, colors, images=images, source=source, aim_fallback=True, **kwargs)


def _try_reuse(prev_dir: Path, images: dict[str, np.ndarray]):
    """(cameras, previous ShotGeometry, checks) when the previous shot's poses can be reused, else None."""
    from viewsynth.reuse import rig_unchanged

    try:
        prev_geo = ShotGeometry.load(prev_dir)
    except (OSError, ValueError, KeyError) as exc:
        log.info("no reusable geometry in %s (%s): computing everything", prev_dir, exc)
        return None
    try:
        prev_files = frame_files(prev_dir)
    except GeometryError as exc:
        log.info("previous shot %s: %s; computing everything", prev_dir, exc)
        return None
    current = {c: im for c, im in images.items() if c in prev_geo.cameras}
    if len(current) < max(2, len(prev_geo.cameras) - len(prev_geo.dropped)) or set(images) - set(prev_geo.cameras):
        log.info("camera set changed since %s: computing everything", prev_dir.name)
        return None
    have = [c for c in current if c in prev_files]
    prev_images = dict(zip(have, thread_map(lambda c: imageio.read_rgb(prev_files[c], error=GeometryError), have)))
    ok, checks = rig_unchanged(prev_images, current)
    if not ok:
        moved = {c: m.reason for c, m in checks.items() if m.moved}
        log.info("rig changed since %s (%s): computing everything", prev_dir.name,
                 "; ".join(f"{c}: {r}" for c, r in moved.items()))
        return None
    return {c: prev_geo.cameras[c] for c in current}, prev_geo, checks


# --- offline command -----------------------------------------------------------------------

def sfm_folder(images_dir: str | os.PathLike, out_dir: str | os.PathLike, focal_px: float = 0.0,
               max_image_size: int = 1024, shared_camera: bool | None = None, max_features: int = 4096) -> ShotGeometry:
    """``freezeframe sfm``: photos a user already has -> ``out/calibration.json`` + ``out/points.ply``
    (+ ``out/geometry.json``). Camera ids are the file stems.

    Raises:
        GeometryError, viewsynth.sfm.SfMError.
    """
    from viewsynth.proxies import build_geometry
    from viewsynth.sfm import SfMOptions, run_sfm

    images_dir, out_dir = Path(images_dir), Path(out_dir)
    if not images_dir.is_dir():
        raise GeometryError(f"{images_dir} is not a folder of images")
    files = {p.stem: p for p in sorted(images_dir.iterdir()) if p.suffix.lower() in IMAGE_EXTS}
    if not files:
        raise GeometryError(f"{images_dir} holds no *.jpg or *.png images")
    from protocol.ids import check_id  # ids become file names and key chunks

    for c in files:
        check_id(c, "camera")
    bad = imageio.unreadable_images(files)
    for c, why in bad.items():  # one bad photo among several must not stop the others
        log.warning("sfm: skipping %s: %s", files[c].name, why)
    files = {c: p for c, p in files.items() if c not in bad}
    if len(files) < MIN_SFM_IMAGES:
        raise GeometryError(f"{images_dir}: {len(files)} readable images (skipped {', '.join(sorted(bad)) or 'none'}); "
                            f"structure from motion needs at least {MIN_SFM_IMAGES}")
    focal = {c: focal_px for c in files} if focal_px > 0 else {}
    res = run_sfm(files, focal, SfMOptions(max_image_size=max_image_size, shared_camera=shared_camera,
                                           max_num_features=max_features))
    t0 = time.perf_counter()
    images = {c: _read_small(files[c], res.cameras[c].image_size_wh) for c in res.cameras}
    geo = build_geometry(res.cameras, res.points, res.colors, images=images, source="sfm", dropped=res.dropped,
                         reprojection_error_px=res.reprojection_error_px)
    geo.stages_s = {**{k: round(v, 4) for k, v in res.stages_s.items()}, "proxies": round(time.perf_counter() - t0, 4)}
    out_dir.mkdir(parents=True, exist_ok=True)
    save_calibration(out_dir / CALIBRATION_JSON, res.cameras, units="arbitrary")
    geo.save(out_dir)
    return geo


def _read_small(path: Path, size_wh: tuple[int, int]) -> np.ndarray:
    img = imageio.read_rgb(path, error=GeometryError)
    if (img.shape[1], img.shape[0]) != tuple(size_wh):
        img = cv2.resize(img, tuple(size_wh), interpolation=cv2.INTER_AREA)
    return img


# --- inputs of a shot -----------------------------------------------------------------------

def shot_calibration(shot: ShotDir, calib: str | None, ignore_shot_calibration: bool = False) -> str | Path | None:
    """``calib`` when given, else the ``calibration.json`` the host copied into the shot, else None (SfM)."""
    if calib:
        return calib
    if shot.calibration_json.is_file() and not ignore_shot_calibration:
        return shot.calibration_json
    return None


def make_silhouette_segmenter(kind: str):
    """The ``--silhouettes`` segmenter, or None for ``"off"``."""
    if kind in (None, "off"):
        return None
    from viewsynth.segment import ModelError, make_segmenter

    try:
        return make_segmenter(kind)
    except ModelError as exc:
        raise GeometryError(f"--silhouettes {kind}: {exc}") from exc


def latest_geometry_shot(shots_root: Path, exclude: Path | None = None) -> Path | None:
    """The shot folder under ``shots_root`` whose ``geometry.json`` is newest (a restarted worker's
    candidate for calibration reuse), or None."""
    best, best_t = None, -1.0
    if not shots_root.is_dir():
        return None
    for g in shots_root.glob(f"*/{GEOMETRY_JSON}"):
        if exclude is not None and g.parent.resolve() == exclude.resolve():
            continue
        t = g.stat().st_mtime
        if t > best_t:
            best, best_t = g.parent, t
    return best


def summary(geo: ShotGeometry) -> dict:
    """The JSON line ``geometry --once`` prints."""
    return {"source": geo.source, "cameras": len(geo.cameras), "dropped": geo.dropped,
            "points": int(len(geo.points)), "foreground": int((geo.labels == 1).sum()),
            "layout": geo.layout, "order": geo.order, "plane_kind": geo.plane_kind,
            "reprojection_error_px": round(geo.reprojection_error_px, 3), "stages_s": geo.stages_s}


# --- ``freezeframe sfm`` ----------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class SfmConfig:
    """``freezeframe sfm``: photos a user already has -> calibration and points."""

    images_dir: str
    out: str
    focal_px: float = 0.0  # guess in pixels of the full-size photos; 0 = EXIF, else 1.2 x the longer side
    max_image_size: int = 1024  # longer side used for SIFT, px
    max_features: int = 4096  # SIFT keypoints per image
    camera_mode: str = "auto"  # auto | shared | per-image


def sfm_main(config: SfmConfig) -> int:
    """Run ``sfm_folder`` and print its JSON summary."""
    shared = {"auto": None, "shared": True, "per-image": False}[config.camera_mode]
    geo = sfm_folder(config.images_dir, config.out, focal_px=config.focal_px, max_image_size=config.max_image_size,
                     shared_camera=shared, max_features=config.max_features)
    print(json.dumps({"out": str(config.out), "registered": sorted(geo.cameras), "dropped": geo.dropped,
                      "points": int(len(geo.points)), "reprojection_error_px": round(geo.reprojection_error_px, 3),
                      "layout": geo.layout, "order": geo.order, "stages_s": geo.stages_s}))
    return 0
