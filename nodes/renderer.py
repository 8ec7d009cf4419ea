"""The renderer: virtual camera path, two-pass proxy rendering, ``bullet_time.mp4``.

Stage function ``render_shot(shot_dir, ...)`` (shared by the node and ``freezeframe render``)
reads ``geometry.json`` and ``textures/<cam>_{fg.png,bg.jpg,mask.png}``, matches colours across
cameras, builds the path, plans the maps once, renders every frame and encodes H.264.
The Zenoh node (``main``) renders a shot when its geometry and all its textures are in.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from viewsynth import imageio
from viewsynth.camera import CameraModel, write_atomic
from viewsynth.colormatch import brightness_jumps, match_colours, mean_luma
from viewsynth.parallel import thread_map
from viewsynth.path import VirtualPath, make_path
from viewsynth.render import FramePlan, Renderer, SourceView, enclose_masks, prepare_source
from viewsynth.scene import ShotGeometry
from viewsynth.textures import Textures

log = logging.getLogger("renderer")

VIDEO_NAME = "bullet_time.mp4"
GIF_NAME = "bullet_time.gif"
PLAN_THREADS = 2
DECODED_SHOTS_KEPT = 4  # the renderer node holds decoded textures of at most this many shots
PLAN_LOOKAHEAD_FRAMES = 24  # frames planned ahead of rendering, to bound the maps in memory


class RenderInputError(ValueError):
    """The shot folder lacks what the renderer needs."""


# --------------------------------------------------------------------------- inputs


def read_rgb(path: Path) -> np.ndarray:
    try:
        return imageio.read_rgb(path)
    except imageio.ImageReadError as exc:
        raise RenderInputError(str(exc)) from None


def read_gray(path: Path) -> np.ndarray:
    try:
        return imageio.read_gray(path)
    except imageio.ImageReadError as exc:
        raise RenderInputError(str(exc)) from None


def texture_arrays(t: Textures) -> dict[str, np.ndarray]:
    """``{"fg": RGB, "alpha": (H, W), "bg": RGB, "mask": (H, W)}`` of one camera's decoded textures."""
    return {"fg": np.ascontiguousarray(t.foreground[..., :3]), "alpha": np.ascontiguousarray(t.foreground[..., 3]),
            "bg": t.background, "mask": t.mask}


def load_textures(shot_dir: Path, cams: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """``{cam: texture_arrays}`` for cameras with all three files (read on a few threads).

    The alpha matte is the foreground PNG's alpha (the feathered subject mask); the soft mask
    stands in where the PNG has no alpha channel.
    """
    tdir = shot_dir / "textures"

    def load(cam: str) -> dict[str, np.ndarray] | None:
        fg_p, bg_p, mk_p = tdir / f"{cam}_fg.png", tdir / f"{cam}_bg.jpg", tdir / f"{cam}_mask.png"
        if not (fg_p.exists() and bg_p.exists() and mk_p.exists()):
            return None
        fg = cv2.imread(str(fg_p), cv2.IMREAD_UNCHANGED)
        if fg is None:
            raise RenderInputError(f"cannot read {fg_p}")
        mask = read_gray(mk_p)
        if fg.ndim == 3 and fg.shape[2] == 4:
            rgb, alpha = cv2.cvtColor(fg[..., :3], cv2.COLOR_BGR2RGB), np.ascontiguousarray(fg[..., 3])
        else:
            rgb, alpha = cv2.cvtColor(fg if fg.ndim == 3 else cv2.cvtColor(fg, cv2.COLOR_GRAY2BGR), cv2.COLOR_BGR2RGB), mask
        return {"fg": rgb, "alpha": alpha, "bg": read_rgb(bg_p), "mask": mask}

    return {cam: t for cam, t in zip(cams, thread_map(load, cams)) if t is not None}


def camera_for_image(cam: CameraModel, wh: tuple[int, int]) -> CameraModel:
    """The camera for an image of size ``wh`` (scaled intrinsics when the sizes differ)."""
    if tuple(cam.image_size_wh) == tuple(wh):
        return cam
    w0, h0 = cam.image_size_wh
    sc = cam.scaled(wh[0] / w0, wh[1] / h0)
    return CameraModel(cam.name, wh, sc.K, sc.dist, sc.R, sc.t)


def plane_for(geometry: ShotGeometry):
    return lambda cam: geometry.planes.get(cam, geometry.plane)


def build_sources(geometry: ShotGeometry, tex: dict[str, dict[str, np.ndarray]],
                  gains: dict[str, np.ndarray] | None = None) -> dict[str, SourceView]:
    planes = plane_for(geometry)

    def prepare(cam: str) -> SourceView:
        t = tex[cam]
        h, w = t["bg"].shape[:2]
        c = camera_for_image(geometry.cameras[cam], (w, h))
        return prepare_source(c, t["fg"], t["alpha"], t["bg"], planes(cam), None if gains is None else gains.get(cam))

    return dict(zip(tex, thread_map(prepare, list(tex))))


def colour_gains(geometry: ShotGeometry, tex: dict[str, dict[str, np.ndarray]], order: list[str],
                 closed: bool) -> tuple[dict[str, np.ndarray], dict]:
    cams = {c: camera_for_image(geometry.cameras[c], tex[c]["bg"].shape[1::-1]) for c in tex}
    return match_colours(cams, [c for c in order if c in tex], {c: t["bg"] for c, t in tex.items()},
                         {c: t["mask"] for c, t in tex.items()}, plane_for(geometry), closed=closed)


# --------------------------------------------------------------------------- rendering


def iter_frames(renderer: Renderer, path: VirtualPath, timings: dict, lookahead: int = PLAN_LOOKAHEAD_FRAMES):
    """Yield rendered frames in path order while the next ones are planned on other threads.

    Planning (numpy and OpenCV on whole arrays, which release the GIL) runs on
    ``PLAN_THREADS`` threads at most ``lookahead`` frames ahead of rendering, which bounds the
    maps held in memory. ``timings["path"]`` accumulates planning seconds summed over those
    threads, ``timings["rendering"]`` rendering seconds.
    """
    if renderer.room is not None:  # full-frame ray maps per frame: plan few at a time
        lookahead = min(lookahead, 8)

    def plan(k: int) -> tuple[FramePlan, float]:
        t0 = time.perf_counter()
        names = [path.order[int(i)] for i in path.sources[k]]
        return renderer.plan(path.cameras[k], names, list(path.weights[k])), time.perf_counter() - t0

    with ThreadPoolExecutor(max_workers=PLAN_THREADS) as pool:
        pending: deque = deque()
        submitted = 0
        for k in range(len(path)):
            while submitted < len(path) and submitted < k + lookahead:
                pending.append(pool.submit(plan, submitted))
                submitted += 1
            p, plan_s = pending.popleft().result()
            timings["path"] = timings.get("path", 0.0) + plan_s
            t1 = time.perf_counter()
            frame = renderer.render(p)
            timings["rendering"] = timings.get("rendering", 0.0) + time.perf_counter() - t1
            yield frame


def render_shot(
    shot_dir: str | Path,
    geometry: ShotGeometry | None = None,
    fps: float = 30.0,
    duration_s: float = 4.0,
    n_frames: int | None = None,
    size_wh: tuple[int, int] | None = None,
    orientation: str = "gaussian",
    sigma: float | None = None,
    loop: bool = False,
    easing: str = "none",
    cameras: list[str] | None = None,
    full_loop: bool | None = None,
    colour_match: bool = True,
    blend: str = "two",
    fit_cylinder: bool = True,
    proxies: str = "geometry",
    fg_depth: str = "cylinder",
    gif: bool = False,
    frames_dir: str | Path | None = None,
    output: str | Path | None = None,
    crf: int = 20,
    rec=None,
    progress=None,
    textures: dict[str, dict[str, np.ndarray]] | None = None,
) -> dict:
    """Render the shot's bullet-time video.

    Args:
        shot_dir: the shot folder (``geometry.json`` unless ``geometry`` is given, ``textures/``).
        fps, duration_s, n_frames: the video's rate and length (``n_frames`` wins).
        size_wh: output size (default: the textures' most common size).
        orientation, sigma, loop, easing, cameras, full_loop: the path (``viewsynth.path.make_path``).
        colour_match: per-channel gains across cameras before blending.
        blend: ``"two"`` nearest cameras (default) or ``"nearest"`` (the paper's one camera).
        fit_cylinder: grow the cylinder until it holds the subject masks (``enclose_masks``).
        proxies: ``"geometry"`` (the shot's cylinder and planes) or ``"masks"`` (a cylinder from
            the silhouettes, with a slim depth core, and a floor-and-wall background: rings of
            few cameras far apart).
        fg_depth: ``"cylinder"`` (paper) or ``"points"``: per frame, the plane of the foreground
            points both source cameras see, where they are flat enough (``subject_plane``).
        gif: also write ``bullet_time.gif``; frames_dir: also write the frames as PNG there.
        output: the video path (default ``<shot_dir>/bullet_time.mp4``).
        rec: a rerun RecordingStream or None; progress: callable ``(done, total)`` or None.
        textures: cameras' textures already decoded (``texture_arrays``), e.g. from the texture
            messages as they came in; the others are read from ``textures/``.

    Returns:
        ``{"shot", "video", "frame_count", "fps", "size_wh", "cameras", "stages_s": {"path",
        "rendering", "encoding"}, "fps_render", "gains", "switch_frames", "gif", "frames_dir"}``.
    """
    from viewsynth.video import H264Writer, write_frames, write_gif

    shot_dir = Path(shot_dir)
    t_start = time.perf_counter()
    if geometry is None:
        if not (shot_dir / "geometry.json").exists():
            raise RenderInputError(f"{shot_dir} has no geometry.json (run the geometry stage first)")
        geometry = ShotGeometry.load(shot_dir)
    order = list(cameras) if cameras else list(geometry.order)
    given = {c: t for c, t in (textures or {}).items() if c in order}
    tex = {**load_textures(shot_dir, [c for c in order if c not in given]), **given}
    missing = [c for c in order if c not in tex]
    if len(tex) < 2:
        raise RenderInputError(f"{shot_dir}: textures for {len(tex)} of {len(order)} cameras "
                               f"(missing {', '.join(missing)}); the renderer needs at least 2")
    if missing:
        log.warning("rendering without cameras %s (no textures)", ", ".join(missing))
    order = [c for c in order if c in tex]
    if size_wh is None:
        sizes = [t["bg"].shape[1::-1] for t in tex.values()]
        size_wh = max(set(sizes), key=sizes.count)
    geo = _with_texture_cameras(geometry, tex)
    cylinder_in = geo.cylinder
    masks = {c: t["mask"] for c, t in tex.items()}
    room, depth_radius = None, None
    if proxies == "masks":
        geo.cylinder = cylinder_from_masks(geo.cameras, masks, geo.up)
        depth_radius = cylinder_from_masks(geo.cameras, masks, geo.up, pct=50.0).radius
        room = room_for(geo.cameras, geo.cylinder, masks)
    elif proxies != "geometry":
        raise RenderInputError(f"proxies must be 'geometry' or 'masks', got {proxies!r}")
    elif fit_cylinder:
        geo.cylinder = enclose_masks(geo.cylinder, geo.cameras, masks)
    if fg_depth not in ("cylinder", "points"):
        raise RenderInputError(f"fg_depth must be 'cylinder' or 'points', got {fg_depth!r}")
    from viewsynth.scene import FOREGROUND

    pts_fg = geometry.points[geometry.labels == FOREGROUND] if fg_depth == "points" and len(geometry.points) else None

    t0 = time.perf_counter()
    closed = (full_loop if full_loop is not None else (geo.layout == "ring" and not cameras and len(order) >= 3))
    gains, gain_report = colour_gains(geo, tex, order, bool(closed) and geo.layout == "ring") if colour_match else ({}, {})
    sources = build_sources(geo, tex, gains if colour_match else None)
    t_prepare = time.perf_counter() - t0

    t0 = time.perf_counter()
    path = make_path(geo, n_frames=n_frames, duration_s=duration_s, fps=fps, sigma=sigma, orientation=orientation,
                     loop=loop, easing=easing, image_size_wh=size_wh, cameras=order,
                     full_loop=bool(closed) and geo.layout == "ring")
    timings = {"path": time.perf_counter() - t0}
    renderer = Renderer(sources, geo.cylinder, blend=blend, room=room, depth_radius=depth_radius, points_fg=pts_fg)
    frame_depth = _log_path(rec, geo, path)

    out_path = Path(output) if output else shot_dir / VIDEO_NAME
    keep = gif or frames_dir is not None
    kept: list[np.ndarray] = []
    lumas = []
    writer = H264Writer(out_path, fps=fps, crf=crf, background=True)
    try:
        for k, frame in enumerate(iter_frames(renderer, path, timings)):
            writer.write(frame)
            lumas.append(mean_luma(frame))
            if keep:
                kept.append(frame)
            _log_frame(rec, k, frame, path.cameras[k], frame_depth)
            if progress is not None:
                progress(k + 1, len(path))
        writer.close()
    except BaseException:
        writer.abort()
        raise
    timings["encoding"] = writer.encode_s
    gif_path = write_gif(shot_dir / GIF_NAME, kept[:: max(1, round(fps / 15))], fps=min(fps, 15.0)) if gif else None
    frame_paths = write_frames(frames_dir, kept) if frames_dir is not None else []
    n = len(path)
    result = {
        "shot": shot_dir.name,
        "video": str(out_path),
        "frame_count": n,
        "fps": fps,
        "size_wh": list(size_wh),
        "cameras": order,
        "missing_textures": missing,
        "layout": geo.layout,
        "closed_loop": path.closed,
        "sigma": path.sigma,
        "blend": blend,
        "colour_match": colour_match,
        "cylinder": {"geometry": cylinder_in.to_dict(), "rendered": geo.cylinder.to_dict()},
        "proxies": proxies, "fg_depth": fg_depth, "room": room.to_dict() if room is not None else None,
        "gains": {c: np.round(g, 4).tolist() for c, g in gains.items()},
        "gain_pairs": gain_report.get("pairs", []),
        "switch_frames": path.switch_frames().tolist(),
        "brightness_steps": brightness_jumps(np.array(lumas), path.switch_frames()),
        "stages_s": {"path": round(timings["path"], 4), "rendering": round(timings.get("rendering", 0.0), 4),
                     "encoding": round(timings["encoding"], 4)},
        "prepare_s": round(t_prepare, 4),
        "fps_render": round(n / timings["rendering"], 1) if timings.get("rendering") else None,
        "total_s": round(time.perf_counter() - t_start, 4),
        "gif": str(gif_path) if gif_path else None,
        "frames_dir": str(frames_dir) if frames_dir is not None else None,
        "frames_written": len(frame_paths),
    }
    _merge_report(shot_dir, result)
    return result


def _with_texture_cameras(geometry: ShotGeometry, tex: dict) -> ShotGeometry:
    """A copy of the geometry whose cameras match the textures' sizes."""
    import copy

    geo = copy.copy(geometry)
    geo.cameras = dict(geometry.cameras)
    for c, t in tex.items():
        geo.cameras[c] = camera_for_image(geometry.cameras[c], t["bg"].shape[1::-1])
    return geo


def _merge_report(shot_dir: Path, result: dict) -> None:
    """Add the renderer's stage times to ``report.json`` (created if absent)."""
    p = shot_dir / "report.json"
    try:
        rep = json.loads(p.read_text()) if p.exists() else {"shot": shot_dir.name}
    except (OSError, json.JSONDecodeError) as exc:
        log.warning("report.json unreadable (%s); not updating it", exc)
        return
    rep.setdefault("stages_s", {}).update(result["stages_s"])
    rep["render"] = {k: result[k] for k in ("video", "frame_count", "fps", "size_wh", "fps_render")}
    write_atomic(p, json.dumps(rep, indent=2).encode())


# --------------------------------------------------------------------------- rerun


def _log_path(rec, geometry: ShotGeometry, path: VirtualPath) -> float:
    """Rerun: the real cameras and the proxies the render used, and the virtual frustums.

    The photos themselves are logged by the geometry and texture workers (``world/cams/<cam>/image``);
    logging the foreground textures there too would hide them.

    Returns:
        the image-plane distance for the moving virtual camera's frustum.
    """
    if rec is None:
        return 0.0
    from nodes import viz

    viz.log_geometry(rec, geometry)
    depth = viz.frustum_depth(geometry)
    # Fewer, smaller virtual frustums than real ones: the real cameras and their photos stand out.
    viz.log_virtual_path(rec, path, every=max(1, len(path) // 8), image_plane_distance=0.4 * depth)
    return 0.8 * depth


def _log_frame(rec, k: int, frame: np.ndarray, cam: CameraModel | None, depth: float) -> None:
    if rec is None:
        return
    from nodes import viz

    viz.log_render_frame(rec, k, frame, cam, image_plane_distance=depth)


# --------------------------------------------------------------------------- CLI handlers


def _path_kwargs(args: argparse.Namespace) -> dict:
    size = tuple(args.size) if getattr(args, "size", None) else None
    cams = [c for c in args.cameras.split(",") if c] if getattr(args, "cameras", None) else None
    return dict(fps=args.fps, duration_s=args.duration, n_frames=args.frames, size_wh=size,
                orientation=args.orientation, sigma=args.sigma, loop=args.loop, easing=args.easing,
                cameras=cams, full_loop=(None if args.ring_path == "auto" else args.ring_path == "loop"),
                colour_match=not args.no_colour_match, blend=args.blend, proxies=args.proxies, fg_depth=args.fg_depth)


def cmd_render(args: argparse.Namespace) -> int:
    """``freezeframe render <shot-dir>``: the offline renderer."""
    from nodes.cli import UserError
    from viewsynth.path import PathError
    from viewsynth.render import RenderError
    from viewsynth.video import VideoError

    shot_dir = Path(args.shot_dir)
    if not shot_dir.is_dir():
        raise UserError(f"{shot_dir} is not a folder")
    rec = None
    if getattr(args, "rerun", None):
        from nodes.runtime import open_rerun

        rec = open_rerun(args, "render")
    try:
        res = render_shot(shot_dir, gif=args.gif, frames_dir=args.save_frames, output=args.output, crf=args.crf,
                          rec=rec, **_path_kwargs(args))
    except (RenderInputError, PathError, RenderError, VideoError, ValueError) as exc:
        raise UserError(str(exc), 1) from None
    finally:
        if rec is not None:
            rec.flush()
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        st = res["stages_s"]
        print(f"{res['video']}: {res['frame_count']} frames at {res['fps']:g} fps, {res['size_wh'][0]}x{res['size_wh'][1]}; "
              f"path {st['path']:.2f} s, rendering {st['rendering']:.2f} s ({res['fps_render']} fps), "
              f"encoding {st['encoding']:.2f} s")
    return 0


# --------------------------------------------------------------------------- bench quality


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


def _finite(v):
    return None if v is None or not np.isfinite(v) else v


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
    photos = {c: read_rgb(shot_dir / "frames" / f"{c}.jpg") for c in cams}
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
        "fg_seen_psnr_db": _finite(round(psnr(img, ref, seen & (m > 0)), 3)),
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
    from viewsynth.camera import save_calibration

    for c, img in images.items():
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 98])
        if not ok:
            raise RenderInputError(f"cannot encode frame {c}")
        write_atomic(tmp / "frames" / f"{c}.jpg", buf.tobytes())
        w, h = img.shape[1], img.shape[0]
        write_atomic(tmp / "frames" / f"{c}.json",
                     json.dumps({"cam": c, "image_size_wh": [w, h], "focal_px_guess": float(cams[c].K[0, 0])}).encode())
    save_calibration(tmp / "calibration.json", {c: cams[c] for c in images})


def quality_known_rig(kind: str, images: dict[str, np.ndarray], cams: dict[str, CameraModel], holdout: str,
                      segmenter_kind: str, colour_match: bool = False, save: Path | None = None,
                      dataset: str = "", fg_mask: np.ndarray | None = None, mask_fn=None,
                      fit_cylinder: bool = True, proxies: str = "geometry") -> dict:
    """Held-out view of a calibrated rig: geometry and textures by the project's own stages
    (``nodes.geometry.process_shot`` with the known cameras, ``nodes.texture.texture_camera``)
    from the other cameras only, then the renderer.

    ``mask_fn(image) -> (H, W) uint8`` replaces the segmenter when the dataset documents its own
    silhouette recipe (the Middlebury objects on black); the texture stage's own functions then
    build the textures from it."""
    import tempfile

    from nodes.geometry import process_shot
    from nodes.texture import texture_camera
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
    geo_t = _with_texture_cameras(geo, tex)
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
    from viewsynth.textures import encode_textures, make_textures, texture_paths

    for c, img in images.items():
        m = mask_fn(img)
        bg, _ = inpaint_background(img, hole_from_mask(m), "telea")
        enc = encode_textures(make_textures(img, m, feather(m, 2.0), bg))
        paths = texture_paths(shot_dir / "textures", c)
        for k in ("mask", "bg", "fg"):
            write_atomic(paths[k], enc[k])


def cylinder_from_masks(cams: dict[str, CameraModel], masks: dict[str, np.ndarray], up: np.ndarray,
                        pct: float = 95.0):
    """A subject cylinder from the silhouettes alone (for few cameras far apart, where too few
    points triangulate): the axis (along ``up``) through the least-squares meeting point of the
    rays through the masks' centroids, radius and height from the rays of the mask pixels.

    Bench helper (the geometry stage's proxies come from triangulated points)."""
    from viewsynth.scene import Cylinder

    up = np.asarray(up, float) / np.linalg.norm(up)
    A, b = np.zeros((3, 3)), np.zeros(3)
    for c, m in masks.items():
        ys, xs = np.nonzero(m > 127)
        if len(xs) < 50:
            continue
        cam = cams[c]
        n = cv2.undistortPoints(np.array([[[xs.mean(), ys.mean()]]]), cam.K, cam.dist).reshape(2)
        d = cam.R.T @ np.array([n[0], n[1], 1.0])
        d /= np.linalg.norm(d)
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ cam.center
    if np.linalg.matrix_rank(A) < 3:
        raise RenderInputError("the subject's masks do not fix its position (need 2+ cameras that see it)")
    centre = np.linalg.solve(A, b)
    seed = Cylinder(centre, up, 0.05, 0.05)
    return enclose_masks(seed, cams, masks, pct=pct, max_growth=200.0)


def room_for(cams: dict[str, CameraModel], cyl, masks: dict[str, np.ndarray] | None = None, margin: float = 1.05):
    """A floor-and-wall background for a ring: the floor under the subject's feet, the wall
    ``margin`` times the farthest camera's distance from the subject's axis.

    The floor's height is the median, over cameras, of the height at which the ray through the
    lowest mask pixel passes closest to the subject's axis (the feet stand on the floor); the
    cylinder's bottom without masks."""
    from viewsynth.render import Room
    from viewsynth.scene import Plane

    a = cyl.axis
    heights = []
    for c, m in (masks or {}).items():
        ys, xs = np.nonzero(m > 127)
        if len(ys) < 50 or c not in cams:
            continue
        cam = cams[c]
        yb = ys.max()
        xb = xs[ys >= yb - 3].mean()
        n = cv2.undistortPoints(np.array([[[xb, yb]]], float), cam.K, cam.dist).reshape(2)
        d = cam.R.T @ np.array([n[0], n[1], 1.0])
        w = cam.center - cyl.center
        w_perp, d_perp = w - (w @ a) * a, d - (d @ a) * a
        lam = -(d_perp @ w_perp) / max(float(d_perp @ d_perp), 1e-18)
        heights.append(float((w + lam * d) @ a))
    h_floor = float(np.median(heights)) if heights else -cyl.half_height
    floor = Plane(cyl.center + h_floor * a, a)
    rel = np.array([c.center for c in cams.values()]) - cyl.center
    dist = np.linalg.norm(rel - (rel @ a)[:, None] * a, axis=1)
    return Room(floor, cyl.center.copy(), margin * float(dist.max()))


def _read_video_frame(path: Path, index: int) -> np.ndarray:
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise RenderInputError(f"cannot open video {path}")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if n and not 0 <= index < n:
            raise RenderInputError(f"--frame {index}: {path.name} has {n} frames")
        cap.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, frame = cap.read()
        if not ok:
            raise RenderInputError(f"cannot read frame {index} of {path}")
        return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    finally:
        cap.release()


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
    if (d / "truth").is_dir() and (d / "frames").is_dir():
        return quality_sim(d, holdout, colour_match, save)
    pars = sorted(d.glob("*_par.txt"))
    if pars and calib is None:
        cams = load_calibration(pars[0])
        images = {c: read_rgb(p) for c in cams for p in [d / f"{c}.png"] if p.exists()}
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
    if (d / "frames").is_dir() and (d / "geometry.json").exists():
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
    geo_t = _with_texture_cameras(geo, tex)
    geo_t.cylinder = enclose_masks(geo_t.cylinder, geo_t.cameras, {c: t["mask"] for c, t in tex.items()})
    views = build_sources(geo_t, tex)
    ref = read_rgb(shot_dir / "frames" / f"{holdout}.jpg")
    hold_cam = camera_for_image(geo.cameras[holdout], (ref.shape[1], ref.shape[0]))
    src_names, weights = _nearest_others({**{c: geo_t.cameras[c] for c in views}, holdout: hold_cam}, holdout)
    r = Renderer(views, geo_t.cylinder)
    img = r.render(r.plan(hold_cam, src_names, weights))
    base = read_rgb(shot_dir / "frames" / f"{src_names[0]}.jpg")
    res = {"dataset": str(shot_dir), "kind": "shot", "holdout": holdout, "sources": src_names,
           "weights": [round(w, 4) for w in weights], **_metrics(img, ref, None),
           "baseline": {"camera": src_names[0], **_metrics(base, ref, None)}}
    _save_quality(save, img, ref, base)
    return res


def cmd_bench_quality(args: argparse.Namespace) -> int:
    from nodes.cli import UserError
    from viewsynth.camera import CalibrationError

    try:
        res = bench_quality(args.dataset, args.holdout, args.calib, args.frame, args.colour_match, args.save,
                            args.proxies)
    except (RenderInputError, CalibrationError, FileNotFoundError) as exc:
        raise UserError(str(exc), 1) from None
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


# --------------------------------------------------------------------------- bench render


def geometry_from_truth(truth: dict) -> ShotGeometry:
    """A ``ShotGeometry`` of a simulated shot from its truth (exact proxies; arc, left to right)."""
    cams = truth["cameras"]
    order = sorted(cams, key=lambda c: cams[c].center[0])
    up = np.array([0.0, -1.0, 0.0])  # the simulator's world has y down
    rig = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    return ShotGeometry(cameras=dict(cams), order=order, layout="arc", points=np.zeros((0, 3)),
                        colors=np.zeros((0, 3), np.uint8), labels=np.zeros(0, np.int8), cylinder=truth["cylinder"],
                        plane=truth["plane"], up=up, rig_from_world=rig, rig_origin=np.zeros(3), source="truth")


def write_truth_textures(shot_dir: Path, truth: dict, gains: dict[str, np.ndarray] | None = None) -> None:
    """``textures/`` of a simulated shot from its photos and true masks and backgrounds
    (optionally with per-camera exposure gains, as phones metering differently)."""
    from viewsynth.render import apply_gain
    from viewsynth.textures import encode_textures, make_textures, texture_paths

    for c in truth["cameras"]:
        img = read_rgb(shot_dir / "frames" / f"{c}.jpg")
        bg = truth["backgrounds"][c]
        if gains is not None:
            img, bg = apply_gain(img, gains[c]), apply_gain(bg, gains[c])
        m = truth["masks"][c]
        enc = encode_textures(make_textures(img, m, m, bg))
        paths = texture_paths(shot_dir / "textures", c)
        for k in ("mask", "bg", "fg"):
            write_atomic(paths[k], enc[k])


def _luma_run(renderer: Renderer, path: VirtualPath) -> tuple[np.ndarray, list[np.ndarray]]:
    lum, keep = [], []
    for k, frame in enumerate(iter_frames(renderer, path, {})):
        lum.append(mean_luma(frame[::2, ::2]))
        if k in (0, len(path) // 2):
            keep.append(frame)
    return np.array(lum), keep


def bench_render(size_wh=(800, 600), n_cameras: int = 8, n_frames: int = 120, threads: int = 1,
                 exposure_spread: float = 0.15, out: str | Path | None = None) -> dict:
    """Renderer speed on the simulated rig and the colour-match check.

    Returns:
        ``{"fps", "encode_ms_per_frame", "plan_ms_per_frame", "size_wh", "frames", "threads",
        "colour_match": {...brightness steps per variant...}, "video", ...}``.
    """
    import shutil
    import tempfile

    from sim.shot import make_sim_shot
    from sim.truth import load_truth
    from viewsynth.video import H264Writer

    prev_threads = cv2.getNumThreads()
    cv2.setNumThreads(int(threads))
    td = None
    try:
        if out is None:
            td = tempfile.mkdtemp(prefix="ff-bench-render-")
            root = Path(td)
        else:
            root = Path(out)
        shot = root / "sim_shot"
        t0 = time.perf_counter()
        make_sim_shot(shot, n_cameras=n_cameras, image_size_wh=tuple(size_wh), seed=0)
        sim_s = time.perf_counter() - t0
        truth = load_truth(shot)
        geo = geometry_from_truth(truth)
        geo.save(shot)
        write_truth_textures(shot, truth)
        tex = load_textures(shot, geo.order)

        # --- speed: plan once, then render all frames (no encoding), then encode them
        views = build_sources(geo, tex, colour_gains(geo, tex, geo.order, False)[0])
        path = make_path(geo, n_frames=n_frames, image_size_wh=tuple(size_wh))
        renderer = Renderer(views, geo.cylinder)
        t0 = time.perf_counter()
        plans = [renderer.plan(path.cameras[k], [path.order[i] for i in path.sources[k]], list(path.weights[k]))
                 for k in range(len(path))]
        plan_s = time.perf_counter() - t0
        renderer.render(plans[0])  # warm-up
        passes, cpu_passes = [], []
        for _ in range(3):  # the machine is shared: the best of three passes, all three reported
            frames = []
            t0, c0 = time.perf_counter(), time.thread_time()
            for p in plans:
                frames.append(renderer.render(p))
            passes.append(time.perf_counter() - t0)
            cpu_passes.append(time.thread_time() - c0)
        render_s = min(passes)
        render_cpu_s = min(cpu_passes)
        plan_mb = sum(p.nbytes for p in plans) / 1e6
        del plans
        video = shot / VIDEO_NAME
        with H264Writer(video, fps=30) as w:
            for f in frames:
                w.write(f)
        encode_s = w.encode_s
        del frames

        # --- colour match: cameras with different exposures (phones meter each shot differently)
        rng = np.random.default_rng(7)
        cam_gain = {c: np.full(3, 1.0 + rng.uniform(-exposure_spread, exposure_spread)) * rng.uniform(0.97, 1.03, 3)
                    for c in geo.order}
        write_truth_textures(shot, truth, cam_gain)
        tex_g = load_textures(shot, geo.order)
        fitted, _ = colour_gains(geo, tex_g, geo.order, False)
        variants = {}
        for name, blend, match in (("nearest_no_match", "nearest", False), ("two_no_match", "two", False),
                                   ("nearest_match", "nearest", True), ("two_match", "two", True)):
            v = build_sources(geo, tex_g, fitted if match else None)
            lum, _ = _luma_run(Renderer(v, geo.cylinder, blend=blend), path)
            variants[name] = {k: round(x, 3) for k, x in brightness_jumps(lum, path.switch_frames()).items()}
        # how well the fitted gains undo the applied exposures (up to a common factor)
        ratio = np.array([fitted[c] * cam_gain[c] for c in geo.order])
        spread = float(np.max(np.abs(ratio / np.exp(np.log(ratio).mean(axis=0)) - 1.0)))
        res = {
            "fps": round(len(path) / render_s, 1),
            "encode_ms_per_frame": round(1000 * encode_s / len(path), 2),
            "render_ms_per_frame": round(1000 * render_s / len(path), 2),
            "fps_passes": [round(len(path) / t, 1) for t in passes],
            # CPU seconds of this thread: what one core does when the machine is busy with others
            "fps_cpu": round(len(path) / render_cpu_s, 1) if render_cpu_s > 0 else None,
            "load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
            "plan_ms_per_frame": round(1000 * plan_s / len(path), 2),
            "plan_mb": round(plan_mb, 1),
            "size_wh": list(size_wh), "frames": len(path), "cameras": n_cameras, "threads": int(threads),
            "encoder": "libx264 yuv420p crf 20 preset superfast (PyAV)",
            "sim_shot_s": round(sim_s, 2),
            "colour_match": {
                "exposure_spread": exposure_spread,
                "applied_gains": {c: np.round(g, 4).tolist() for c, g in cam_gain.items()},
                "residual_gain_error": round(spread, 4),
                "switch_frames": path.switch_frames().tolist(),
                "brightness_steps": variants,
            },
            "video": str(video) if out is not None else None,
        }
        return res
    finally:
        cv2.setNumThreads(prev_threads)
        if td is not None:
            shutil.rmtree(td, ignore_errors=True)


def cmd_bench_render(args: argparse.Namespace) -> int:
    res = bench_render(tuple(args.size), args.cameras, args.frames, args.threads, args.exposure_spread, args.out)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        st = res["colour_match"]["brightness_steps"]
        print(f"render {res['size_wh'][0]}x{res['size_wh'][1]}: {res['fps']} fps on {res['threads']} thread(s) ({res['fps_cpu']} per CPU second) "
              f"(planning {res['plan_ms_per_frame']} ms/frame once per path), encoding {res['encode_ms_per_frame']} ms/frame")
        for k, v in st.items():
            print(f"  {k:18s} brightness step at switches: mean {v['switch_mean']:.2f}, max {v['switch_max']:.2f}; "
                  f"largest step anywhere {v['overall_max']:.2f} (luma 0..255)")
    return 0


# --------------------------------------------------------------------------- the node


class RendererWorker:
    """Collects each shot's geometry and textures (messages or files) and renders it once.

    A shot is rendered when its geometry and the textures of every camera of the geometry are
    in, or ``--wait-s`` after the geometry with whatever is in (at least 2 cameras).
    Callbacks run on Zenoh's threads; rendering runs on the worker thread.
    """

    def __init__(self, node, args: argparse.Namespace):
        import queue

        self.node = node
        self.args = args
        self.lock = threading.Lock()
        self.shot_dirs: dict[str, Path] = {}
        self.geometry: dict[str, ShotGeometry] = {}
        self.geometry_at: dict[str, float] = {}
        self.done: set[str] = set()
        self.queued: set[str] = set()
        self.jobs: "queue.Queue[str]" = queue.Queue()
        self.decoded: dict[str, dict[str, dict[str, np.ndarray]]] = {}  # shot -> cam -> texture_arrays

    def _dir(self, shot: str) -> Path:
        from nodes.runtime import shot_dir_for

        with self.lock:
            given = self.shot_dirs.get(shot)
        return shot_dir_for(self.node, shot, str(given) if given else None)

    def on_ready(self, msg, key: str) -> None:
        with self.lock:
            self.shot_dirs[msg.shot] = Path(msg.shot_dir)
            known = msg.shot in self.geometry
        shot_dir = self._dir(msg.shot)
        if not known and (shot_dir / "geometry.json").exists():  # stored before we joined
            try:
                g = ShotGeometry.load(shot_dir)
            except (OSError, ValueError, KeyError) as exc:
                self.node.log.warning("geometry.json of shot %s unreadable: %s", msg.shot, exc)
            else:
                with self.lock:
                    self.geometry.setdefault(msg.shot, g)
                    self.geometry_at.setdefault(msg.shot, time.monotonic())
        self._check(msg.shot)

    def on_geometry(self, msg, key: str) -> None:
        from nodes.runtime import geometry_from_msg

        g = geometry_from_msg(self.node, msg)
        if g is None:
            return
        shot_dir = self._dir(msg.shot)
        if not (shot_dir / "geometry.json").exists():
            g.save(shot_dir)  # a renderer on another machine keeps its own copy
        with self.lock:
            self.geometry[msg.shot] = g
            self.geometry_at.setdefault(msg.shot, time.monotonic())
        self.node.log.info("geometry of shot %s: %d cameras", msg.shot, len(g.cameras))
        self._check(msg.shot)

    def on_texture(self, msg, key: str) -> None:
        from viewsynth.textures import decode_textures, texture_paths

        paths = texture_paths(self._dir(msg.shot) / "textures", msg.cam)
        if not paths["fg"].exists():
            for k, data in (("mask", msg.mask_png), ("bg", msg.bg_jpg), ("fg", msg.fg_png)):  # fg last
                write_atomic(paths[k], data)
        try:  # decoded now, while the other cameras are still being textured
            arrays = texture_arrays(decode_textures(msg.fg_png, msg.bg_jpg, msg.mask_png))
        except ValueError as exc:
            self.node.log.warning("shot %s: textures of %s do not decode (%s); reading the files instead",
                                  msg.shot, msg.cam, exc)
        else:
            with self.lock:
                if msg.shot not in self.done:
                    self.decoded.setdefault(msg.shot, {})[msg.cam] = arrays
                    while len(self.decoded) > DECODED_SHOTS_KEPT:  # shots that never render
                        self.decoded.pop(next(iter(self.decoded)))
        self._check(msg.shot)

    def _check(self, shot: str, timed_out: bool = False) -> None:
        with self.lock:
            g = self.geometry.get(shot)
            if g is None or shot in self.done or shot in self.queued:
                return
        shot_dir = self._dir(shot)
        have = [c for c in g.order if (shot_dir / "textures" / f"{c}_fg.png").exists()]
        self.node.status(shot, "render", len(have), len(g.order), f"textures {len(have)}/{len(g.order)}")
        if len(have) == len(g.order) or (timed_out and len(have) >= 2):
            with self.lock:
                self.queued.add(shot)
            self.jobs.put(shot)

    def tick(self) -> None:
        """Render shots whose textures are overdue with what is in."""
        now = time.monotonic()
        with self.lock:
            late = [s for s, t in self.geometry_at.items()
                    if now - t > self.args.wait_s and s not in self.done and s not in self.queued]
        for s in late:
            self._check(s, timed_out=True)

    def run(self, shot: str) -> None:
        from protocol.messages import Result

        node = self.node
        shot_dir = self._dir(shot)
        with self.lock:
            g = self.geometry[shot]
            decoded = self.decoded.pop(shot, {})
        total = 0

        def progress(done: int, n: int) -> None:
            nonlocal total
            total = n
            if done == n or done % 30 == 0:
                node.status(shot, "render", done, n, f"frame {done}/{n}")

        try:
            res = render_shot(shot_dir, geometry=g, gif=self.args.gif, crf=self.args.crf, rec=node.rr,
                              progress=progress, textures=decoded, **_path_kwargs(self.args))
        except (RenderInputError, ValueError, OSError) as exc:
            node.counters["failed_renders"] += 1
            node.status(shot, "render", 0, total, f"{type(exc).__name__}: {exc}", error=True)
            node.publish(node.keys.result(shot), Result(shot, node.id, "", 0, {}, ok=False, error=str(exc)))
            return
        finally:
            with self.lock:
                self.done.add(shot)
                self.queued.discard(shot)
        node.publish(node.keys.result(shot), Result(shot, node.id, res["video"], res["frame_count"], res["stages_s"]))
        st = res["stages_s"]
        node.status(shot, "render", res["frame_count"], res["frame_count"],
                    f"{res['video']}: path {st['path']:.2f} s, rendering {st['rendering']:.2f} s, "
                    f"encoding {st['encoding']:.2f} s")
        node.counters["renders"] += 1
        node.log.info("shot %s rendered: %s", shot, res["video"])

    def loop(self) -> None:
        import queue

        while not self.node.stopping.is_set():
            try:
                shot = self.jobs.get(timeout=0.2)
            except queue.Empty:
                self.tick()
                continue
            try:
                self.run(shot)
            except Exception:  # one bad shot must not stop the node
                self.node.counters["failed_renders"] += 1
                self.node.log.exception("rendering shot %s failed", shot)


def main(args: argparse.Namespace) -> int:
    """Run the renderer node until SIGINT/SIGTERM."""
    from nodes.runtime import Node
    from protocol.messages import GeometryMsg, ShotReady, TextureMsg

    with Node(args, "renderer") as node:
        worker = RendererWorker(node, args)
        node.subscribe(node.keys.ready_all, worker.on_ready, ShotReady)
        node.subscribe(node.keys.geometry_all, worker.on_geometry, GeometryMsg)
        node.subscribe(node.keys.texture_all, worker.on_texture, TextureMsg)
        print(f"freezeframe renderer: {node.id} on rig {args.rig}", flush=True)
        node.serve(worker.loop, "render-jobs", join_timeout_s=30)
    return 0
