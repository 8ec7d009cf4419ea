"""``freezeframe bench quality``: render a held-out real view from the other cameras, compare it
with its photo (PSNR, SSIM) and with the nearest photo as it is (the baseline).

Datasets: a simulated shot (truth/: the true proxies, masks and backgrounds), a processed shot
folder, a Middlebury folder (``*_par.txt``) or the Pose2Sim videos (``--calib``). For the real
sets the project's own stages build the geometry and textures from the other cameras only.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.render import (
    RenderInputError,
    build_sources,
    camera_for_image,
    colour_gains,
    cylinder_from_masks,
    load_textures,
    room_for,
    with_texture_cameras,
)
from bench.common import finite_or_none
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
    scene = default_scene(seed)
    out = {}
    for c, cam in truth["cameras"].items():
        r = SceneRenderer(scene, cam)
        out[c] = r.render(truth["capture_ns"][c])
        if c in photos and psnr(out[c], photos[c]) < 24.0:  # not the scene the photos show
            log.warning("the simulator does not reproduce %s (PSNR %.1f dB); using the JPEG photos", c,
                        psnr(out[c], photos[c]))
            return None
    return out


def quality_sim(shot_dir: Path, holdout: str, colour_match: bool = False, save: Path | None = None) -> dict:
    """Held-out view of a simulated shot from the true proxies, masks and backgrounds (truth/)."""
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
        "dataset": str(shot_dir), "kind": "sim", "holdout": holdout, "sources": src_names,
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
        "colour_match": colour_match,
        "render_s": round(render_s, 4),
    }
    _save_quality(save, img, ref, photos[nearest])
    return res


def _save_quality(save: Path | None, img: np.ndarray, ref: np.ndarray, base: np.ndarray) -> None:
    if save is None:
        return
    from viewsynth.video import write_frames

    save = Path(save)
    for name, im in (("rendered", img), ("real", ref), ("baseline", base)):
        write_frames(save, [im], prefix=name)
    diff = np.clip(np.abs(img.astype(np.int16) - ref.astype(np.int16)).max(axis=2) * 4, 0, 255).astype(np.uint8)
    write_frames(save, [np.dstack([diff] * 3)], prefix="absdiff_x4")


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


def quality_known_rig(kind: str, images: dict[str, np.ndarray], cams: dict[str, CameraModel], holdout: str,
                      segmenter_kind: str, colour_match: bool = False, save: Path | None = None,
                      dataset: str = "", fg_mask: np.ndarray | None = None, mask_fn=None,
                      fit_cylinder: bool = True, proxies: str = "geometry") -> dict:
    """Held-out view of a calibrated rig: geometry and textures by the project's own stages
    (``pipeline.geometry.process_shot`` with the known cameras, ``pipeline.texture.texture_camera``)
    from the other cameras only, then the renderer.

    ``mask_fn(image) -> (H, W) uint8`` replaces the segmenter when the dataset documents its own
    silhouette recipe (the Middlebury objects on black); the texture stage's own functions then
    build the textures from it."""
    import tempfile

    from pipeline.geometry import process_shot
    from pipeline.texture import texture_camera
    from viewsynth.segment import make_segmenter

    if holdout not in images or holdout not in cams:
        raise RenderInputError(f"camera {holdout!r} not in the dataset (cameras: {', '.join(sorted(images))})")
    others = {c: im for c, im in images.items() if c != holdout and c in cams}
    timings = {}
    with tempfile.TemporaryDirectory(prefix="ff-quality-") as td:
        tmp = Path(td) / "shot"
        _staged_shot(tmp, others, cams)
        t0 = time.perf_counter()
        geo = process_shot(tmp, calibration={c: cams[c] for c in others})
        timings["geometry"] = round(time.perf_counter() - t0, 3)
        t0 = time.perf_counter()
        if mask_fn is None:
            seg = make_segmenter(segmenter_kind)
            for c in geo.order:
                texture_camera(tmp, c, geo, seg)
        else:
            _recipe_textures(tmp, {c: others[c] for c in geo.order}, mask_fn)
        timings["textures"] = round(time.perf_counter() - t0, 3)
        tex = load_textures(tmp, geo.order)
    geo_t = with_texture_cameras(geo, tex)
    room, depth_radius = None, None
    if proxies == "masks":  # silhouettes: cylinder from the masks, floor-and-wall background
        masks = {c: t["mask"] for c, t in tex.items()}
        geo_t.cylinder = cylinder_from_masks(geo_t.cameras, masks, geo_t.up)
        depth_radius = cylinder_from_masks(geo_t.cameras, masks, geo_t.up, pct=50.0).radius  # the body
        room = room_for(geo_t.cameras, geo_t.cylinder, masks)
    elif fit_cylinder:
        geo_t.cylinder = enclose_masks(geo_t.cylinder, geo_t.cameras, {c: t["mask"] for c, t in tex.items()})
    gains = None
    if colour_match:
        gains, _ = colour_gains(geo_t, tex, geo_t.order, geo_t.layout == "ring")
    views = build_sources(geo_t, tex, gains)
    src_cams = {c: geo_t.cameras[c] for c in views}
    hold_cam = cams[holdout]
    from viewsynth.metrics import psnr, ssim
    from viewsynth.render import render_filled

    src_names, weights = _nearest_others({**src_cams, holdout: hold_cam}, holdout)
    ranked = src_names + [c for c in _ranked(src_cams, hold_cam) if c not in src_names]
    from viewsynth.scene import FOREGROUND

    pts_fg = geo.points[geo.labels == FOREGROUND] if len(geo.points) else None
    r = Renderer(views, geo_t.cylinder, room=room, depth_radius=depth_radius, points_fg=pts_fg)
    ref = images[holdout]
    nearest = src_names[0]
    base = images[nearest]
    if base.shape != ref.shape:
        base = cv2.resize(base, (ref.shape[1], ref.shape[0]), interpolation=cv2.INTER_AREA)
    t0 = time.perf_counter()
    # what no source camera saw shows the nearest photo as it is (the baseline's guess)
    img, seen = render_filled(r, hold_cam, ranked, weights, hole_image=base)
    timings["render"] = round(time.perf_counter() - t0, 3)
    if img.shape != ref.shape:
        raise RenderInputError(f"rendered {img.shape} but the photo of {holdout} is {ref.shape}")
    inpainted, _ = render_filled(r, hold_cam, ranked, weights)
    res = {
        "dataset": dataset, "kind": kind, "holdout": holdout, "sources": src_names,
        "weights": [round(w, 4) for w in weights], "reference": "the held-out camera's photo (unused for the render)",
        **_metrics(img, ref, fg_mask),
        "seen_fraction": round(float(seen.mean()), 4),
        "filled_from": ranked[2:],
        "holes": "the nearest photo as it is where no source saw the view",
        "holes_inpainted": _metrics(inpainted, ref, fg_mask),
        "over_seen_pixels": {"psnr_db": round(psnr(img, ref, seen), 3), "ssim": round(ssim(img, ref, seen), 4),
                             "baseline_psnr_db": round(psnr(base, ref, seen), 3),
                             "baseline_ssim": round(ssim(base, ref, seen), 4)},
        "baseline": {"camera": nearest, **_metrics(base, ref, fg_mask)},
        "geometry": {"layout": geo.layout, "source": geo.source, "points": int(len(geo.points)),
                     "cylinder": geo.cylinder.to_dict(), "cylinder_rendered": geo_t.cylinder.to_dict(),
                     "per_camera_planes": len(geo.planes), "proxies": proxies,
                     "room": room.to_dict() if room is not None else None, "depth_radius": depth_radius},
        "segmenter": segmenter_kind,
        "colour_match": colour_match,
        "stages_s": timings,
    }
    _save_quality(save, img, ref, base)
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


def _read_video_frame(path: Path, index: int) -> np.ndarray:
    try:
        return read_video_frame(path, index)[0]
    except VideoError as exc:
        raise RenderInputError(str(exc)) from None


def bench_quality(dataset: str | Path, holdout: str, calib: str | None = None, frame: int = 0,
                  colour_match: bool = False, save: str | Path | None = None, proxies: str = "auto") -> dict:
    """Dispatch on the dataset: simulated shot, shot folder, Middlebury folder or Pose2Sim (videos)."""
    from viewsynth.importers import load_calibration

    d = Path(dataset)
    save = Path(save) if save else None
    if proxies == "auto":  # four cameras 90 degrees apart triangulate too few points for the proxies
        proxies = "masks" if (d / "videos").is_dir() else "geometry"
    if not d.is_dir():
        raise RenderInputError(f"{d} is not a folder")
    shot = ShotDir(d)
    if shot.truth_dir.is_dir() and shot.frames_dir.is_dir():
        return quality_sim(d, holdout, colour_match, save)
    pars = sorted(d.glob("*_par.txt"))
    if pars and calib is None:
        cams = load_calibration(pars[0])
        images = {c: read_rgb(p, error=RenderInputError) for c in cams for p in [d / f"{c}.png"] if p.exists()}
        fg = middlebury_mask(images[holdout]) > 127 if holdout in images else None
        res = quality_known_rig("middlebury", images, cams, holdout, "README threshold recipe", colour_match, save,
                                str(d), fg, mask_fn=middlebury_mask)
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
                                proxies=proxies)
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
           "baseline": {"camera": src_names[0], **_metrics(base, ref, None)}}
    _save_quality(save, img, ref, base)
    return res


@dataclass(frozen=True, kw_only=True)
class BenchQualityConfig:
    """``freezeframe bench quality``."""

    dataset: str  # a shot folder, a Middlebury folder with *_par.txt, or the Pose2Sim folder
    holdout: str  # the held-out camera id
    calib: str | None = None
    frame: int = 0  # video frame index (Pose2Sim videos)
    colour_match: bool = False
    proxies: str = "auto"  # auto | geometry | masks
    save: str | None = None  # write rendered, real and baseline images here
    json: bool = False


def main(args: BenchQualityConfig) -> int:
    res = bench_quality(args.dataset, args.holdout, args.calib, args.frame, args.colour_match, args.save,
                        args.proxies)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        b = res["baseline"]
        fg = "n/a" if res["fg_psnr_db"] is None else f"{res['fg_psnr_db']:.2f} dB"
        print(f"{res['kind']} holdout {res['holdout']} from {', '.join(res['sources'])}: PSNR {res['psnr_db']:.2f} dB, "
              f"SSIM {res['ssim']:.4f}, foreground PSNR {fg}; nearest photo ({b['camera']}): "
              f"PSNR {b['psnr_db']:.2f} dB, SSIM {b['ssim']:.4f}")
        if "seen_psnr_db" in res:
            print(f"  over the pixels a source saw, outside the stopwatch ({res['seen_fraction']:.1%}): "
                  f"{res['seen_psnr_db']:.2f} dB ({res['reference']})")
    return 0
