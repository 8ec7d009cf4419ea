"""``freezeframe bench quality``: render a held-out camera's view from the other cameras, compare it
with the truth (PSNR, SSIM, FLIP over the whole frame, the subject and the background) and with
the nearest photo as it is (the baseline).

Modes (docs/quality.md):

- no ``--dataset``: the simulated person rig end to end (``quality_sim_pipeline``): 8 cameras,
  the held-out camera's photo removed from the shot folder before any stage runs, the real
  stages on the N-1 stored JPEGs (structure from motion, segmentation, inpainting, the
  renderer), the held-out camera's true pose mapped into the SfM frame by the similarity that
  aligns the N-1 SfM cameras to their truth, the reference the simulator's lossless render of
  that camera at its true exposure instant.
- ``--oracle`` (a simulated shot): the renderer alone, from the true proxies, masks, subject-free
  backgrounds and lossless re-renders of the sources (``quality_oracle``).
- a Middlebury folder (``*_par.txt``) or the Pose2Sim videos (``--calib``): the project's own
  stages build the geometry and textures from the other cameras with the known calibration.
- a processed shot folder: its geometry and the other cameras' textures.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.render import (
    DEPTH_REFINE,
    DEPTH_ROOM_MAX_CAMERAS,
    RenderInputError,
    build_sources,
    composite_subject,
    depth_proxies,
    camera_for_image,
    colour_gains,
    cylinder_from_masks,
    load_textures,
    room_for,
    wide_rig_policy,
    with_texture_cameras,
)
from bench.common import finite_or_none
from pipeline.options import PROXY_ALIASES, SubjectOptions
from pipeline.shotdir import ShotDir
from viewsynth.camera import CameraModel
from viewsynth.colormatch import match_colours
from viewsynth.imageio import encode_image, read_rgb
from viewsynth.render import Renderer, enclose_masks, prepare_source
from viewsynth.scene import ShotGeometry
from viewsynth.video import VideoError, read_video_frame

log = __import__("logging").getLogger("freezeframe.bench.quality")


def _nearest_others(cams: dict[str, CameraModel], holdout: str, k: int = 2) -> tuple[list[str], list[float]]:
    """The ``k`` cameras nearest the held-out one (centre distance) and their blending weights."""
    C = cams[holdout].center
    others = sorted((c for c in cams if c != holdout), key=lambda c: float(np.linalg.norm(cams[c].center - C)))
    near = others[:k]
    d = [float(np.linalg.norm(cams[c].center - C)) for c in near]
    if len(near) == 1 or sum(d) == 0:
        return near[:1], [1.0]
    return near, [d[1] / (d[0] + d[1]), d[0] / (d[0] + d[1])]


def _ranked(cams: dict[str, CameraModel], target: CameraModel) -> list[str]:
    return sorted(cams, key=lambda c: float(np.linalg.norm(cams[c].center - target.center)))


def _metrics(img: np.ndarray, ref: np.ndarray, fg_mask: np.ndarray | None) -> dict:
    from viewsynth.metrics import psnr, ssim

    out = {"psnr_db": round(psnr(img, ref), 3), "ssim": round(ssim(img, ref), 4), "fg_psnr_db": None}
    if fg_mask is not None and fg_mask.any():
        out["fg_psnr_db"] = round(psnr(img, ref, fg_mask), 3)
        out["fg_ssim"] = round(ssim(img, ref, fg_mask), 4)
    return out


#: The figures' regions: the subject is where the true (or the dataset's) mask covers >= half a pixel.
SUBJECT_THRESHOLD = 128


def region_figures(img: np.ndarray, ref: np.ndarray, subject_mask: np.ndarray | None) -> dict:
    """PSNR, SSIM and FLIP of ``img`` against ``ref`` over the whole frame, the subject and the background.

    The figures of ``viewsynth.metrics.region_metrics``, rounded (PSNR to 3 digits, SSIM and
    FLIP to 4), a non-finite one as None (valid JSON).

    Args:
        img, ref: (H, W, 3) uint8 RGB.
        subject_mask: (H, W) uint8 0..255; the subject is ``>= SUBJECT_THRESHOLD``, the background
            the rest. None: the whole frame only.

    Returns:
        ``{"whole": {"psnr_db", "ssim", "flip"}, "subject": {...}, "background": {...}}``
        (a region without pixels has ``None`` figures).
    """
    from viewsynth.metrics import region_metrics

    regions = {"whole": None}
    if subject_mask is not None:
        fg = np.asarray(subject_mask) >= SUBJECT_THRESHOLD
        regions.update(subject=fg, background=~fg)
    digits = {"psnr_db": 3, "ssim": 4, "flip": 4}
    figures = region_metrics(img, ref, regions)
    return finite_or_none({name: {k: None if v is None else round(v, digits[k]) for k, v in f.items()}
                           for name, f in figures.items()})


def _regions(img: np.ndarray, base: np.ndarray, ref: np.ndarray, subject_mask: np.ndarray | None, mask_note: str) -> dict:
    """The rendered view's and the nearest photo's region figures against the reference."""
    return {"rendered": region_figures(img, ref, subject_mask), "nearest_photo": region_figures(base, ref, subject_mask),
            "subject_mask": mask_note, "subject_threshold": SUBJECT_THRESHOLD}


def _quad_mask(shape_hw: tuple[int, int], quad: np.ndarray, grow_px: int = 3) -> np.ndarray:
    m = np.zeros(shape_hw, np.uint8)
    cv2.fillConvexPoly(m, np.round(np.asarray(quad)).astype(np.int32), 1)
    if grow_px:
        m = cv2.dilate(m, np.ones((2 * grow_px + 1, 2 * grow_px + 1), np.uint8))
    return m > 0


def _sim_lossless_photos(shot_dir: Path, truth: dict, photos: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """The simulator's lossless renders of the shot's views, if it reproduces the stored photos."""
    from viewsynth.metrics import psnr

    try:
        from sim.scene import SceneRenderer, default_scene
    except ImportError:
        return None
    seed = int(truth["scene"].get("seed", 0))
    scene = default_scene(seed, subject=truth["subject"], motion_speed=float(truth["scene"].get("motion_speed", 1.0)))
    out = {}
    for c, cam in truth["cameras"].items():
        r = SceneRenderer(scene, cam)
        out[c] = r.render(truth["capture_ns"][c])
        if c in photos and psnr(out[c], photos[c]) < 24.0:  # not the scene the photos show
            log.warning("the simulator does not reproduce %s (PSNR %.1f dB); using the JPEG photos", c,
                        psnr(out[c], photos[c]))
            return None
    return out


def quality_oracle(shot_dir: Path, holdout: str, colour_match: bool = False, save: Path | None = None) -> dict:
    """``--oracle``: the held-out view of a simulated shot from the true proxies, masks, subject-free
    backgrounds and lossless re-renders of the sources (truth/): the renderer alone, no geometry,
    segmentation or inpainting stage."""
    from sim.truth import load_truth
    from viewsynth.metrics import psnr, ssim

    truth = load_truth(shot_dir)
    cams = truth["cameras"]
    if holdout not in cams:
        raise RenderInputError(f"camera {holdout!r} is not in {shot_dir} (cameras: {', '.join(sorted(cams))})")
    photos = {c: read_rgb(ShotDir(shot_dir).frame_jpg(c), error=RenderInputError) for c in cams}
    lossless = _sim_lossless_photos(shot_dir, truth, photos)
    images = lossless or photos
    src_names, weights = _nearest_others(cams, holdout)
    srcs = {}
    for c in cams:
        if c == holdout:
            continue
        a = truth["masks"][c]
        bg = truth["backgrounds"][c]
        # un-mix the anti-aliased edges with the known background: premultiplied foreground
        pre = np.clip(images[c] - (1.0 - a[..., None] / 255.0) * bg + 0.5, 0, 255).astype(np.uint8)
        srcs[c] = (cams[c], pre, a, bg)
    gains = None
    if colour_match:
        order = sorted(srcs, key=lambda c: cams[c].center[0])
        gains, _ = match_colours({c: cams[c] for c in srcs}, order, {c: s[3] for c, s in srcs.items()},
                                 {c: s[2] for c, s in srcs.items()}, lambda c: truth["plane"])
    views = {c: prepare_source(cam, pre, a, bg, truth["plane"], None if gains is None else gains[c], premultiplied=True)
             for c, (cam, pre, a, bg) in srcs.items()}
    r = Renderer(views, truth["cylinder"])
    t0 = time.perf_counter()
    plan = r.plan(cams[holdout], src_names, weights, keep_seen=True)
    img, aux = r.render(plan, aux=True)
    render_s = time.perf_counter() - t0
    ref = images[holdout]
    m = truth["masks"][holdout]
    sw = _quad_mask(m.shape, truth["stopwatch"][holdout]) if holdout in truth["stopwatch"] else np.zeros(m.shape, bool)
    seen = np.where(m > 0, aux["fg_seen"], aux["bg_coverage"] == 255) & ~sw
    nearest = src_names[0]
    res = {
        "dataset": str(shot_dir), "kind": "sim", "mode": "oracle", "subject": truth["subject"],
        "holdout": holdout, "sources": src_names,
        "weights": [round(w, 4) for w in weights],
        "reference": "simulator's lossless render of the held-out view" if lossless else "the stored JPEG photo",
        **_metrics(img, ref, m > 127),
        "seen_psnr_db": round(psnr(img, ref, seen), 3),
        "seen_ssim": round(ssim(img, ref, seen), 4),
        "seen_fraction": round(float(seen.mean()), 4),
        "bg_seen_psnr_db": round(psnr(img, ref, seen & (m == 0)), 3),
        "fg_seen_psnr_db": finite_or_none(round(psnr(img, ref, seen & (m > 0)), 3)),
        "vs_photo": {**_metrics(img, photos[holdout], m > 127),
                     "seen_psnr_db": round(psnr(img, photos[holdout], seen), 3),
                     "photo_vs_lossless_psnr_db": round(psnr(photos[holdout], ref), 3) if lossless else None},
        "baseline": {"camera": nearest, **_metrics(photos[nearest], ref, m > 127),
                     "seen_psnr_db": round(psnr(photos[nearest], ref, seen), 3)},
        "regions": _regions(img, photos[nearest], ref, m, "the simulator's true mask of the held-out view"),
        "colour_match": colour_match,
        "render_s": round(render_s, 4),
    }
    _save_quality(save, img, ref, photos[nearest], m)
    return res


#: The files ``--out`` writes (lossless PNG), from which every figure recomputes (``region_figures``).
OUT_FILES = ("rendered.png", "reference.png", "baseline.png", "subject_mask.png")


def _save_quality(save: Path | None, img: np.ndarray, ref: np.ndarray, base: np.ndarray,
                  subject_mask: np.ndarray | None) -> None:
    """``--out``: rendered.png, reference.png, baseline.png (the nearest photo) and subject_mask.png
    (0..255, the subject ``>= SUBJECT_THRESHOLD``; absent when the dataset has none)."""
    if save is None:
        return
    from viewsynth.imageio import write_image

    save = Path(save)
    save.mkdir(parents=True, exist_ok=True)
    for name, im in zip(OUT_FILES, (img, ref, base, subject_mask)):
        if im is not None:
            write_image(save / name, im)


def _staged_shot(tmp: Path, images: dict[str, np.ndarray], cams: dict[str, CameraModel]) -> None:
    """A temporary shot folder with ``frames/<cam>.jpg`` and ``calibration.json`` for the geometry
    and texture stages (the held-out camera is not in it)."""
    frames = {}
    for c, img in images.items():
        try:
            jpeg = encode_image(img, ".jpg", jpeg_quality=98)
        except ValueError as exc:
            raise RenderInputError(f"cannot encode frame {c}") from exc
        frames[c] = (jpeg, {"image_size_wh": [img.shape[1], img.shape[0]],
                                     "focal_px_guess": float(cams[c].K[0, 0])})
    ShotDir(tmp).stage(frames, calibration={c: cams[c] for c in images})


def _pipeline_view(shot: Path, holdout: str, holdout_camera, photos: dict[str, np.ndarray], segmenter_kind: str,
                   calibration: dict[str, CameraModel] | None = None, mask_fn=None, fit_cylinder: bool = True,
                   proxies: str = "depth", colour_match: bool = False) -> dict:
    """The pipeline's stages on a shot folder without the held-out camera, then that camera's view.

    ``pipeline.geometry.process_shot`` (structure from motion, or the known ``calibration``),
    ``pipeline.texture.texture_camera`` per camera (segmentation, multi-view inpainting) and the
    renderer (two nearest sources, the next ones where those saw nothing, the nearest photo as it
    is where no source saw the view).

    Args:
        shot: a shot folder whose ``frames/`` hold the source photos only.
        holdout: the held-out camera's id (its frame must not be in ``shot``).
        holdout_camera: ``f(geometry) -> CameraModel``: the held-out camera in the geometry's frame.
        photos: the source photos by camera id, (H, W, 3) uint8 RGB (the baseline is the nearest).
        segmenter_kind: ``viewsynth.segment.make_segmenter``'s kind (unused with ``mask_fn``).
        mask_fn: ``mask_fn(image) -> (H, W) uint8`` replaces the segmenter when the dataset
            documents its own silhouette recipe; the texture stage's own functions build the
            textures from it.
        proxies: ``"depth"``, ``"cylinder"`` or ``"masks"`` (``pipeline.render.render_shot``):
            with depth the subject is drawn from the sources' depth meshes
            (``pipeline.render.depth_proxies``) over the backgrounds alone; the cylinder when
            no camera has depth.

    Returns:
        ``{"image", "inpainted", "seen", "base", "nearest", "sources", "weights", "ranked",
        "hold_cam", "geometry", "geometry_t", "room", "depth_radius", "proxies", "depth", "stages_s"}``.
    """
    from pipeline.geometry import process_shot
    from pipeline.texture import NeighbourMasks, texture_camera
    from viewsynth.render import render_filled
    from viewsynth.scene import FOREGROUND
    from viewsynth.segment import make_segmenter

    if ShotDir(shot).frame_jpg(holdout).exists():
        raise RenderInputError(f"{shot}: the held-out camera {holdout}'s frame is in the shot the stages read")
    timings = {}
    t0 = time.perf_counter()
    geo = process_shot(shot, calibration=calibration)
    timings["geometry"] = round(time.perf_counter() - t0, 3)
    t0 = time.perf_counter()
    if mask_fn is None:
        seg, masks = make_segmenter(segmenter_kind), NeighbourMasks()
        for c in geo.order:
            texture_camera(shot, c, geo, seg, masks=masks)
    else:
        _recipe_textures(shot, {c: photos[c] for c in geo.order}, mask_fn)
    timings["textures"] = round(time.perf_counter() - t0, 3)
    tex = load_textures(shot, geo.order)
    geo_t = with_texture_cameras(geo, tex)
    room, depth_radius = None, None
    proxies = "depth" if proxies == "auto" else PROXY_ALIASES.get(proxies, proxies)
    if proxies == "masks":  # silhouettes: cylinder from the masks, floor-and-wall background
        masks_t = {c: t["mask"] for c, t in tex.items()}
        geo_t.cylinder = cylinder_from_masks(geo_t.cameras, masks_t, geo_t.up)
        depth_radius = cylinder_from_masks(geo_t.cameras, masks_t, geo_t.up, pct=50.0).radius  # the body
        room = room_for(geo_t.cameras, geo_t.cylinder, masks_t, points=geo_t.points)
    elif fit_cylinder:
        geo_t.cylinder = enclose_masks(geo_t.cylinder, geo_t.cameras, {c: t["mask"] for c, t in tex.items()})
    if proxies == "depth" and geo_t.layout == "ring" and len(tex) < DEPTH_ROOM_MAX_CAMERAS:
        room = room_for(geo_t.cameras, geo_t.cylinder, {c: t["mask"] for c, t in tex.items()},
                        points=geo_t.points)  # as render_shot
    gains = None
    if colour_match:
        gains, _ = colour_gains(geo_t, tex, geo_t.order, geo_t.layout == "ring")
    views = build_sources(geo_t, tex, gains)
    depth_sources, depth_info = None, None
    if proxies == "depth":
        t0 = time.perf_counter()
        depth_sources, depth_info = depth_proxies(shot, views,
                                                  refine=DEPTH_REFINE)
        timings["depth"] = round(time.perf_counter() - t0, 3)
        if depth_sources is None:
            proxies, room = "cylinder", None
    src_cams = {c: geo_t.cameras[c] for c in views}
    hold_cam = holdout_camera(geo)
    src_names, weights = _nearest_others({**src_cams, holdout: hold_cam}, holdout)
    ranked = src_names + [c for c in _ranked(src_cams, hold_cam) if c not in src_names]
    pts_fg = geo.points[geo.labels == FOREGROUND] if len(geo.points) else None
    r = Renderer(views, geo_t.cylinder, room=room, depth_radius=depth_radius, points_fg=pts_fg)
    nearest = src_names[0]
    w, h = hold_cam.image_size_wh
    base = photos[nearest]
    if base.shape[:2] != (h, w):
        base = cv2.resize(base, (w, h), interpolation=cv2.INTER_AREA)
    t0 = time.perf_counter()
    # what no source camera saw shows the nearest photo as it is (the baseline's guess)
    fg = depth_sources is None
    img, seen = render_filled(r, hold_cam, ranked, weights, hole_image=base, foreground=fg)
    inpainted, _ = render_filled(r, hold_cam, ranked, weights, foreground=fg)
    if depth_sources is not None:
        from viewsynth.depthrender import close_tears, render_depth_view

        # the renderer's choice for this rig (its sources; the held-out camera is not one)
        at = np.mean([d.centroid for d in depth_sources.values()], axis=0)
        policy = wide_rig_policy(src_cams, [c for c in geo_t.order if c in src_cams], at, geo_t.layout == "ring")
        n_blend, n_fill = policy["depth_blend"]
        subject = close_tears(hold_cam, render_depth_view(hold_cam, depth_sources, None, n_blend=n_blend, n_fill=n_fill),
                              depth_sources)
        img, inpainted = composite_subject(img, subject), composite_subject(inpainted, subject)
        seen = seen | subject.coverage
    timings["render"] = round(time.perf_counter() - t0, 3)
    return {"image": img, "inpainted": inpainted, "seen": seen, "base": base, "nearest": nearest,
            "sources": src_names, "weights": weights, "ranked": ranked, "hold_cam": hold_cam, "geometry": geo,
            "geometry_t": geo_t, "room": room, "depth_radius": depth_radius, "proxies": proxies, "depth": depth_info,
            "stages_s": timings}


def _geometry_summary(v: dict, proxies: str) -> dict:
    geo, geo_t, room = v["geometry"], v["geometry_t"], v["room"]
    return {"layout": geo.layout, "source": geo.source, "points": int(len(geo.points)),
            "cylinder": geo.cylinder.to_dict(), "cylinder_rendered": geo_t.cylinder.to_dict(),
            "per_camera_planes": len(geo.planes), "proxies": v.get("proxies", proxies), "depth": v.get("depth"),
            "room": room.to_dict() if room is not None else None, "depth_radius": v["depth_radius"]}


def quality_known_rig(kind: str, images: dict[str, np.ndarray], cams: dict[str, CameraModel], holdout: str,
                      segmenter_kind: str, colour_match: bool = False, save: Path | None = None,
                      dataset: str = "", fg_mask: np.ndarray | None = None, mask_fn=None,
                      fit_cylinder: bool = True, proxies: str = "depth", subject_mask: np.ndarray | None = None,
                      mask_note: str = "") -> dict:
    """Held-out view of a calibrated rig: geometry and textures by the project's own stages
    (``pipeline.geometry.process_shot`` with the known cameras, ``pipeline.texture.texture_camera``)
    from the other cameras only, then the renderer.

    ``fg_mask``: (H, W) bool, the foreground of the top-level figures (``fg_psnr_db``), or None.
    ``subject_mask``: the held-out photo's own silhouette, (H, W) uint8 0..255 (evaluation only:
    the ``regions`` figures and ``subject_mask.png``); ``mask_note`` says where it comes from.
    ``mask_fn``: as ``_pipeline_view``."""
    import tempfile

    from viewsynth.metrics import psnr, ssim

    if holdout not in images or holdout not in cams:
        raise RenderInputError(f"camera {holdout!r} not in the dataset (cameras: {', '.join(sorted(images))})")
    others = {c: im for c, im in images.items() if c != holdout and c in cams}
    with tempfile.TemporaryDirectory(prefix="ff-quality-") as td:
        tmp = Path(td) / "shot"
        _staged_shot(tmp, others, cams)
        v = _pipeline_view(tmp, holdout, lambda geo: cams[holdout], others, segmenter_kind,
                           calibration={c: cams[c] for c in others}, mask_fn=mask_fn, fit_cylinder=fit_cylinder,
                           proxies=proxies, colour_match=colour_match)
    img, seen, base, ref = v["image"], v["seen"], v["base"], images[holdout]
    if img.shape != ref.shape:
        raise RenderInputError(f"rendered {img.shape} but the photo of {holdout} is {ref.shape}")
    fg = fg_mask
    res = {
        "dataset": dataset, "kind": kind, "holdout": holdout, "sources": v["sources"],
        "weights": [round(w, 4) for w in v["weights"]],
        "reference": "the held-out camera's photo (unused for the render)",
        **_metrics(img, ref, fg),
        "seen_fraction": round(float(seen.mean()), 4),
        "filled_from": v["ranked"][2:],
        "holes": "the nearest photo as it is where no source saw the view",
        "holes_inpainted": _metrics(v["inpainted"], ref, fg),
        "over_seen_pixels": {"psnr_db": round(psnr(img, ref, seen), 3), "ssim": round(ssim(img, ref, seen), 4),
                             "baseline_psnr_db": round(psnr(base, ref, seen), 3),
                             "baseline_ssim": round(ssim(base, ref, seen), 4)},
        "baseline": {"camera": v["nearest"], **_metrics(base, ref, fg)},
        "regions": _regions(img, base, ref, subject_mask, mask_note),
        "geometry": _geometry_summary(v, proxies),
        "segmenter": segmenter_kind,
        "colour_match": colour_match,
        "stages_s": v["stages_s"],
    }
    _save_quality(save, img, ref, base, subject_mask)
    return res


def middlebury_mask(image: np.ndarray) -> np.ndarray:
    """The Middlebury objects' silhouette recipe (dataset README): threshold the intensity at
    0.19, dilate by 10 px, erode by 7 px. (H, W) uint8, 255 = object."""
    grey = image.max(axis=2)
    m = (grey > 0.19 * 255).astype(np.uint8) * 255
    m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (21, 21)))
    return cv2.erode(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (15, 15)))


def _recipe_textures(shot_dir: Path, images: dict[str, np.ndarray], mask_fn) -> None:
    """Textures from a given mask recipe, built with the texture stage's functions."""
    from viewsynth.inpaint import hole_from_mask, inpaint_background
    from viewsynth.segment import feather
    from viewsynth.textures import encode_textures, make_textures

    for c, img in images.items():
        m = mask_fn(img)
        bg, _ = inpaint_background(img, hole_from_mask(m), "telea")
        ShotDir(shot_dir).write_textures(c, encode_textures(make_textures(img, m, feather(m, 2.0), bg)))


def _selfie_silhouette(image: np.ndarray | None) -> np.ndarray | None:
    """The selfie model's silhouette of a photo, (H, W) uint8 0..255 (a region for the figures only)."""
    if image is None:
        return None
    from viewsynth.segment import default_model_path, make_segmenter, segment_image

    # the selfie model alone (a model path: no HoleSegmenter), whatever the pipeline's subject mask joins to it
    selfie = make_segmenter("selfie", default_model_path("selfie"))
    return (np.clip(segment_image(image, selfie).mask, 0, 1) * 255 + 0.5).astype(np.uint8)


def _read_video_frame(path: Path, index: int) -> np.ndarray:
    try:
        return read_video_frame(path, index)[0]
    except VideoError as exc:
        raise RenderInputError(str(exc)) from None


#: The simulated rig of the end-to-end mode: 8 cameras, the fourth one held out.
SIM_CAMERAS = 8
SIM_HOLDOUT = "cam03"


def holdout_in_sfm_frame(true_cams: dict[str, CameraModel], sfm_cams: dict[str, CameraModel],
                         holdout: str) -> tuple[CameraModel, dict]:
    """The held-out camera's true K and pose mapped into the SfM frame (evaluation only).

    The similarity ``X_true = s R X_sfm + t`` aligns the other cameras' SfM poses to their true
    poses: ``R`` from their orientations (``R_sfm_c ~ R_true_c R``: the rotation nearest the sum
    of ``R_true_c^T R_sfm_c``), then ``s`` and ``t`` from their centres by least squares. The
    centres alone do not fix the rotation about an arc's chord (a shallow arc is almost a
    line: a pitch error of 1-2 degrees, 10-20 px at 800 x 600, fits them as well). The true
    camera ``x ~ K (R_c X_true + t_c)`` is then ``x ~ K (R_c R X_sfm + (R_c t + t_c) / s)``.

    Args:
        true_cams: the true cameras by id (the held-out one among them).
        sfm_cams: the cameras the pipeline registered (the held-out one is not there).
        holdout: the held-out camera's id.

    Returns:
        (camera, alignment): the held-out camera in the SfM frame, and ``{"cameras", "scale",
        "center_rms_m", "center_rms_pct_of_extent", "rotation_rms_deg"}`` (the fit's residuals).

    Raises:
        RenderInputError: fewer than 3 registered cameras to align.
    """
    from viewsynth.camera import rotation_angle_deg

    common = sorted((set(sfm_cams) & set(true_cams)) - {holdout})
    if len(common) < 3:
        raise RenderInputError(f"only {len(common)} registered cameras ({', '.join(common)}): need 3 to align the SfM frame")
    U, _, Vt = np.linalg.svd(sum(true_cams[c].R.T @ sfm_cams[c].R for c in common))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    src = np.array([sfm_cams[c].center for c in common])
    dst = np.array([true_cams[c].center for c in common])
    a, b = src - src.mean(0), dst - dst.mean(0)
    s = float(np.sum(b * (a @ R.T)) / np.sum(a * a))
    t = dst.mean(0) - s * R @ src.mean(0)
    resid = np.linalg.norm((s * (R @ src.T)).T + t - dst, axis=1)
    extent = max(float(np.linalg.norm(dst[:, None] - dst[None], axis=2).max()), 1e-12)
    rot = [rotation_angle_deg(sfm_cams[c].R @ R.T, true_cams[c].R) for c in common]
    tc = true_cams[holdout]
    cam = CameraModel(holdout, tc.image_size_wh, tc.K.copy(), tc.dist.copy(), tc.R @ R, (tc.R @ t + tc.t) / s)
    rms = float(np.sqrt(np.mean(resid ** 2)))
    return cam, {"cameras": common, "scale": round(s, 6), "center_rms_m": round(rms, 5),
                 "center_rms_pct_of_extent": round(100 * rms / extent, 4),
                 "rotation_rms_deg": round(float(np.sqrt(np.mean(np.square(rot)))), 4)}


def withhold_camera(shot_dir: Path, holdout: str, eval_dir: Path) -> dict:
    """Take the held-out camera out of a simulated shot folder before any stage runs.

    Its photo and evidence (``frames/<holdout>.*``) and ``truth/`` move to ``eval_dir`` (for the
    evaluation only); ``shot.json`` no longer lists the camera. Returns the shot.json as it was.

    Raises:
        RenderInputError: the shot has no photo of ``holdout``.
    """
    import shutil

    shot = ShotDir(shot_dir)
    photo = shot.frame_jpg(holdout)
    if not photo.exists():
        cams = sorted(p.stem for p in shot.frames_dir.glob("*.jpg"))
        raise RenderInputError(f"camera {holdout!r} is not in {shot_dir} (cameras: {', '.join(cams)})")
    eval_dir.mkdir(parents=True, exist_ok=True)
    for path in (photo, shot.frame_json(holdout)):
        if path.exists():
            shutil.move(str(path), str(eval_dir / path.name))
    if shot.truth_dir.is_dir():
        shutil.move(str(shot.truth_dir), str(eval_dir / "truth"))
    info = shot.read_shot({})
    shot.write_shot({k: ([c for c in v if c != holdout] if k in ("expected", "delivered") else v)
                     for k, v in info.items()})
    return info


def quality_sim_pipeline(work: Path, holdout: str = SIM_HOLDOUT, dataset: Path | None = None,
                         n_cameras: int = SIM_CAMERAS, subject: str = "person", motion_speed: float = 1.0,
                         image_size_wh: tuple[int, int] = (800, 600), colour_match: bool = False,
                         save: Path | None = None, proxies: str = "depth") -> dict:
    """The simulated rig end to end: the real pipeline on N-1 stored JPEGs, the held-out view
    against the simulator's lossless render of that camera at its true exposure instant.

    Args:
        work: an empty work folder (the shot ``work/shot``, the withheld material ``work/eval``).
        holdout: the held-out camera's id.
        dataset: a simulated shot folder (frames/, shot.json, truth/: ``make_sim_shot`` or the
            live simulated rig); None = a new ``make_sim_shot`` of ``n_cameras``, ``subject``,
            ``motion_speed`` at ``image_size_wh`` (its JPEG frames are what the cameras store).
        colour_match: match the sources' colours first; save: the ``--out`` folder or None.
        proxies: as ``_pipeline_view``.

    Returns:
        the JSON result (docs/quality.md).
    """
    import shutil

    from pipeline.geometry import frame_files
    from pipeline.options import segmenter_for_subject
    from sim.rigtruth import render_true_view
    from sim.truth import load_truth
    from viewsynth.metrics import psnr

    shot, eval_dir = work / "shot", work / "eval"
    t0 = time.perf_counter()
    if dataset is None:
        from sim.shot import make_sim_shot

        make_sim_shot(shot, n_cameras=n_cameras, image_size_wh=tuple(image_size_wh), seed=0, subject=subject,
                      motion_speed=motion_speed)
    else:  # the stored frames only: no earlier geometry or textures
        src = ShotDir(dataset)
        shutil.copytree(src.frames_dir, ShotDir(shot).frames_dir)
        shutil.copytree(src.truth_dir, ShotDir(shot).truth_dir)
        if src.shot_json.exists():
            shutil.copy2(src.shot_json, ShotDir(shot).shot_json)
    sim_s = time.perf_counter() - t0
    info = withhold_camera(shot, holdout, eval_dir)  # before any stage runs
    truth = load_truth(eval_dir)
    evidence = json.loads((eval_dir / f"{holdout}.json").read_text()) if (eval_dir / f"{holdout}.json").exists() else {}
    params = evidence.get("extra", {}).get("sim")  # a live simulated camera's world
    params = params if isinstance(params, dict) else info.get("sim")
    if not params:
        raise RenderInputError(f"{dataset}: neither shot.json nor {holdout}'s frame names the simulated world")
    # the rig's own description of its subject (shot.json / the frame's extra.sim), not truth/;
    # simulated shots from before the person have no "subject": the cylinder
    segmenter, why = segmenter_for_subject(params.get("subject", "cylinder"))
    stage_inputs = sorted(frame_files(shot))
    photos = {c: read_rgb(p, error=RenderInputError) for c, p in frame_files(shot).items()}
    aligned = {}

    def holdout_camera(geo: ShotGeometry) -> CameraModel:
        cam, aligned["alignment"] = holdout_in_sfm_frame(truth["cameras"], geo.cameras, holdout)
        return cam

    v = _pipeline_view(shot, holdout, holdout_camera, photos, segmenter, colour_match=colour_match, proxies=proxies)
    if ShotDir(shot).frame_jpg(holdout).exists():
        raise RenderInputError(f"the held-out photo {holdout} reappeared in {shot}")
    true_ns = truth["capture_ns"][holdout]
    t0 = time.perf_counter()
    tv = render_true_view(params, holdout, true_ns, image_size_wh=truth["cameras"][holdout].image_size_wh)
    reference_s = time.perf_counter() - t0
    img, base, ref, m = v["image"], v["base"], tv.image, tv.subject_mask
    if img.shape != ref.shape:
        raise RenderInputError(f"rendered {img.shape} but the lossless view of {holdout} is {ref.shape}")
    fg = m >= SUBJECT_THRESHOLD
    photo = read_rgb(eval_dir / f"{holdout}.jpg", error=RenderInputError)  # evaluation only: the JPEG's own loss
    res = {
        "dataset": str(dataset) if dataset is not None else "simulated rig (sim.shot.make_sim_shot)",
        "kind": "sim", "mode": "pipeline", "subject": truth["subject"],
        "motion_speed": float(truth["scene"].get("motion_speed", 1.0)), "cameras": len(truth["cameras"]),
        "holdout": holdout, "sources": v["sources"], "weights": [round(w, 4) for w in v["weights"]],
        "reference": "the simulator's lossless render of the held-out camera at its true exposure instant",
        "true_exposure_ns": int(true_ns),
        **_metrics(img, ref, fg),
        "regions": _regions(img, base, ref, m, "the simulator's true mask of the held-out view at that instant"),
        "baseline": {"camera": v["nearest"], **_metrics(base, ref, fg)},
        "seen_fraction": round(float(v["seen"].mean()), 4),
        "filled_from": v["ranked"][2:],
        "holes": "the nearest photo as it is where no source saw the view",
        "holdout_photo_vs_reference_psnr_db": round(psnr(photo, ref), 3),
        "withheld": {"photo": f"frames/{holdout}.jpg removed from the shot before any stage ran",
                     "stage_inputs": stage_inputs, "registered": sorted(v["geometry"].cameras)},
        "alignment": aligned["alignment"],
        "geometry": _geometry_summary(v, proxies),
        "segmenter": segmenter, "segmenter_why": why,
        "colour_match": colour_match,
        "stages_s": {**v["stages_s"], "simulate": round(sim_s, 3), "reference": round(reference_s, 3)},
    }
    _save_quality(save, img, ref, base, m)
    return res


def bench_quality(dataset: str | Path | None, holdout: str | None, calib: str | None = None, frame: int = 0,
                  colour_match: bool = False, save: str | Path | None = None, proxies: str = "depth",
                  oracle: bool = False, subject: str = "person", motion_speed: float = 1.0,
                  cameras: int = SIM_CAMERAS) -> dict:
    """Dispatch on the dataset: none (the simulated rig), simulated shot, shot folder, Middlebury
    folder or Pose2Sim (videos); ``oracle`` = the true proxies (simulated shots only)."""
    import tempfile

    from viewsynth.importers import load_calibration

    save = Path(save) if save else None
    if dataset is None:
        with tempfile.TemporaryDirectory(prefix="ff-bench-quality-") as td:
            if oracle:
                from sim.shot import make_sim_shot

                make_sim_shot(Path(td) / "shot", n_cameras=cameras, subject=subject, motion_speed=motion_speed)
                return quality_oracle(Path(td) / "shot", holdout or SIM_HOLDOUT, colour_match, save)
            return quality_sim_pipeline(Path(td), holdout or SIM_HOLDOUT, None, cameras, subject, motion_speed,
                                        colour_match=colour_match, save=save, proxies=proxies)
    d = Path(dataset)
    if not d.is_dir():
        raise RenderInputError(f"{d} is not a folder")
    shot = ShotDir(d)
    if shot.truth_dir.is_dir() and shot.frames_dir.is_dir():
        if oracle:
            return quality_oracle(d, holdout or SIM_HOLDOUT, colour_match, save)
        with tempfile.TemporaryDirectory(prefix="ff-bench-quality-") as td:
            return quality_sim_pipeline(Path(td), holdout or SIM_HOLDOUT, d, colour_match=colour_match, save=save,
                                        proxies=proxies)
    if oracle:
        raise RenderInputError(f"{d}: --oracle needs a simulated shot (with truth/)")
    if holdout is None:
        raise RenderInputError(f"{d}: name the held-out camera (--holdout)")
    pars = sorted(d.glob("*_par.txt"))
    if pars and calib is None:
        cams = load_calibration(pars[0])
        images = {c: read_rgb(p, error=RenderInputError) for c in cams for p in [d / f"{c}.png"] if p.exists()}
        recipe = middlebury_mask(images[holdout]) if holdout in images else None
        res = quality_known_rig("middlebury", images, cams, holdout, "README threshold recipe", colour_match, save,
                                str(d), None if recipe is None else recipe > 127, mask_fn=middlebury_mask,
                                subject_mask=recipe, proxies=proxies,
                                mask_note="the held-out photo's silhouette by the dataset README's recipe")
        # no true mask ships with the set: fg_psnr_db stays null; the recipe's silhouette is an estimate
        res["fg_recipe"] = {"psnr_db": res.pop("fg_psnr_db"), "ssim": res.pop("fg_ssim", None),
                            "baseline_psnr_db": res["baseline"].pop("fg_psnr_db"),
                            "baseline_ssim": res["baseline"].pop("fg_ssim", None),
                            "mask": "the held-out photo's silhouette by the dataset README's recipe"}
        res["fg_psnr_db"] = None
        res["baseline"]["fg_psnr_db"] = None
        res["holes_inpainted"].pop("fg_ssim", None)
        res["holes_inpainted"]["fg_psnr_db"] = None
        return res
    videos = sorted((d / "videos").glob("*.mp4")) if (d / "videos").is_dir() else sorted(d.glob("*.mp4"))
    if videos:
        if calib is None:
            qca = sorted(d.glob("calibration/*.qca.txt"))
            if not qca:
                raise RenderInputError(f"{d}: videos but no calibration; pass --calib")
            calib = str(qca[0])
        images = {p.stem: _read_video_frame(p, frame) for p in videos}
        sizes = {c: (im.shape[1], im.shape[0]) for c, im in images.items()}
        cams = load_calibration(calib, image_sizes_wh=sizes) if str(calib).lower().endswith((".qca.txt", ".qca")) \
            else load_calibration(calib)
        res = quality_known_rig("pose2sim", images, cams, holdout, "selfie", colour_match, save, str(d),
                                proxies=proxies, subject_mask=_selfie_silhouette(images.get(holdout)),
                                mask_note="the held-out photo's silhouette by the selfie model (evaluation only)")
        res["frame"] = frame
        return res
    if shot.frames_dir.is_dir() and shot.geometry_json.exists():
        return quality_shot(d, holdout, save)
    raise RenderInputError(f"{d}: not a shot folder, a Middlebury folder (*_par.txt) or a folder of videos")


def quality_shot(shot_dir: Path, holdout: str, save: Path | None = None) -> dict:
    """Held-out view of a processed shot folder (its geometry and the other cameras' textures)."""
    geo = ShotGeometry.load(shot_dir)
    if holdout not in geo.cameras:
        raise RenderInputError(f"camera {holdout!r} is not in the shot's geometry")
    tex = load_textures(shot_dir, [c for c in geo.order if c != holdout])
    if len(tex) < 1:
        raise RenderInputError(f"{shot_dir}: no textures of the cameras other than {holdout}")
    geo_t = with_texture_cameras(geo, tex)
    geo_t.cylinder = enclose_masks(geo_t.cylinder, geo_t.cameras, {c: t["mask"] for c, t in tex.items()})
    views = build_sources(geo_t, tex)
    ref = read_rgb(ShotDir(shot_dir).frame_jpg(holdout), error=RenderInputError)
    hold_cam = camera_for_image(geo.cameras[holdout], (ref.shape[1], ref.shape[0]))
    src_names, weights = _nearest_others({**{c: geo_t.cameras[c] for c in views}, holdout: hold_cam}, holdout)
    r = Renderer(views, geo_t.cylinder)
    img = r.render(r.plan(hold_cam, src_names, weights))
    base = read_rgb(ShotDir(shot_dir).frame_jpg(src_names[0]), error=RenderInputError)
    res = {"dataset": str(shot_dir), "kind": "shot", "holdout": holdout, "sources": src_names,
           "weights": [round(w, 4) for w in weights], **_metrics(img, ref, None),
           "baseline": {"camera": src_names[0], **_metrics(base, ref, None)},
           "regions": _regions(img, base, ref, None, "none (a processed shot folder has no mask of the held-out photo)")}
    _save_quality(save, img, ref, base, None)
    return res


@dataclass(frozen=True, kw_only=True)
class BenchQualityConfig(SubjectOptions):
    """``freezeframe bench quality``."""

    dataset: str | None = None  # None = the simulated rig; a shot folder, a Middlebury folder or the Pose2Sim folder
    holdout: str | None = None  # the held-out camera id; None = cam03 (simulated shots only)
    calib: str | None = None
    frame: int = 0  # video frame index (Pose2Sim videos)
    colour_match: bool = False
    proxies: str = "depth"  # depth | cylinder (alias geometry) | masks | auto (= depth)
    oracle: bool = False  # simulated shots: the true proxies, masks, backgrounds and lossless sources
    cameras: int = SIM_CAMERAS  # the simulated rig's cameras (no --dataset)
    out: str | None = None  # write rendered.png, reference.png, baseline.png, subject_mask.png here (--save)
    json: bool = False


def _figures_line(name: str, r: dict) -> str:
    return "  " + f"{name:14s}" + "   ".join(
        f"{region} " + ("n/a" if f["psnr_db"] is None else f"{f['psnr_db']:.2f} dB / SSIM {f['ssim']:.4f} / FLIP {f['flip']:.4f}")
        for region, f in r.items())


def main(args: BenchQualityConfig) -> int:
    res = bench_quality(args.dataset, args.holdout, args.calib, args.frame, args.colour_match, args.out,
                        args.proxies, args.oracle, args.subject, args.motion_speed, args.cameras)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    b = res["baseline"]
    mode = f" ({res['mode']} mode, subject {res['subject']})" if "mode" in res else ""
    fg = "n/a" if res["fg_psnr_db"] is None else f"{res['fg_psnr_db']:.2f} dB"
    print(f"{res['kind']}{mode} holdout {res['holdout']} from {', '.join(res['sources'])}: PSNR {res['psnr_db']:.2f} dB, "
          f"SSIM {res['ssim']:.4f}, subject PSNR {fg}; nearest photo ({b['camera']}): "
          f"PSNR {b['psnr_db']:.2f} dB, SSIM {b['ssim']:.4f}")
    if "segmenter" in res:
        print(f"  segmenter: {res['segmenter']}" + (f" ({res['segmenter_why']})" if "segmenter_why" in res else ""))
    print(f"  reference: {res['reference']}; regions by {res['regions']['subject_mask']}")
    print(_figures_line("rendered", res["regions"]["rendered"]))
    print(_figures_line("nearest photo", res["regions"]["nearest_photo"]))
    if "seen_psnr_db" in res:
        print(f"  over the pixels a source saw, outside the stopwatch ({res['seen_fraction']:.1%}): "
              f"{res['seen_psnr_db']:.2f} dB ({res['reference']})")
    if args.out:
        print(f"  images: {', '.join(str(Path(args.out) / n) for n in OUT_FILES if (Path(args.out) / n).exists())}")
    return 0
