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
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from viewsynth.camera import CameraModel, write_atomic
from viewsynth.colormatch import brightness_jumps, match_colours, mean_luma
from viewsynth.path import VirtualPath, make_path
from viewsynth.render import FramePlan, Renderer, SourceView, prepare_source
from viewsynth.scene import ShotGeometry

log = logging.getLogger("renderer")

VIDEO_NAME = "bullet_time.mp4"
GIF_NAME = "bullet_time.gif"
PLAN_CHUNK_FRAMES = 48  # frames planned (maps precomputed) at a time, to bound memory


class RenderInputError(ValueError):
    """The shot folder lacks what the renderer needs."""


# --------------------------------------------------------------------------- inputs


def read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise RenderInputError(f"cannot read image {path}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise RenderInputError(f"cannot read mask {path}")
    return img


def load_textures(shot_dir: Path, cams: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """``{cam: {"fg": RGB, "alpha": (H, W), "bg": RGB, "mask": (H, W)}}`` for cameras with all three files.

    The alpha matte is the foreground PNG's alpha (the feathered subject mask); the soft mask
    stands in where the PNG has no alpha channel.
    """
    out = {}
    tdir = shot_dir / "textures"
    for cam in cams:
        fg_p, bg_p, mk_p = tdir / f"{cam}_fg.png", tdir / f"{cam}_bg.jpg", tdir / f"{cam}_mask.png"
        if not (fg_p.exists() and bg_p.exists() and mk_p.exists()):
            continue
        fg = cv2.imread(str(fg_p), cv2.IMREAD_UNCHANGED)
        if fg is None:
            raise RenderInputError(f"cannot read {fg_p}")
        mask = read_gray(mk_p)
        if fg.ndim == 3 and fg.shape[2] == 4:
            rgb, alpha = cv2.cvtColor(fg[..., :3], cv2.COLOR_BGR2RGB), np.ascontiguousarray(fg[..., 3])
        else:
            rgb, alpha = cv2.cvtColor(fg if fg.ndim == 3 else cv2.cvtColor(fg, cv2.COLOR_GRAY2BGR), cv2.COLOR_BGR2RGB), mask
        out[cam] = {"fg": rgb, "alpha": alpha, "bg": read_rgb(bg_p), "mask": mask}
    return out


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
    out = {}
    for cam, t in tex.items():
        h, w = t["bg"].shape[:2]
        c = camera_for_image(geometry.cameras[cam], (w, h))
        out[cam] = prepare_source(c, t["fg"], t["alpha"], t["bg"], planes(cam), None if gains is None else gains.get(cam))
    return out


def colour_gains(geometry: ShotGeometry, tex: dict[str, dict[str, np.ndarray]], order: list[str],
                 closed: bool) -> tuple[dict[str, np.ndarray], dict]:
    cams = {c: camera_for_image(geometry.cameras[c], tex[c]["bg"].shape[1::-1]) for c in tex}
    return match_colours(cams, [c for c in order if c in tex], {c: t["bg"] for c, t in tex.items()},
                         {c: t["mask"] for c, t in tex.items()}, plane_for(geometry), closed=closed)


# --------------------------------------------------------------------------- rendering


def iter_frames(renderer: Renderer, path: VirtualPath, timings: dict, chunk: int = PLAN_CHUNK_FRAMES):
    """Yield rendered frames in path order; plans are computed a chunk at a time.

    ``timings["path"]`` accumulates planning seconds, ``timings["rendering"]`` rendering seconds.
    """
    for start in range(0, len(path), chunk):
        t0 = time.perf_counter()
        plans: list[FramePlan] = []
        for k in range(start, min(start + chunk, len(path))):
            names = [path.order[int(i)] for i in path.sources[k]]
            plans.append(renderer.plan(path.cameras[k], names, list(path.weights[k])))
        timings["path"] = timings.get("path", 0.0) + time.perf_counter() - t0
        for p in plans:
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
    gif: bool = False,
    frames_dir: str | Path | None = None,
    output: str | Path | None = None,
    crf: int = 20,
    rec=None,
    progress=None,
) -> dict:
    """Render the shot's bullet-time video.

    Args:
        shot_dir: the shot folder (``geometry.json`` unless ``geometry`` is given, ``textures/``).
        fps, duration_s, n_frames: the video's rate and length (``n_frames`` wins).
        size_wh: output size (default: the textures' most common size).
        orientation, sigma, loop, easing, cameras, full_loop: the path (``viewsynth.path.make_path``).
        colour_match: per-channel gains across cameras before blending.
        blend: ``"two"`` nearest cameras (default) or ``"nearest"`` (the paper's one camera).
        gif: also write ``bullet_time.gif``; frames_dir: also write the frames as PNG there.
        output: the video path (default ``<shot_dir>/bullet_time.mp4``).
        rec: a rerun RecordingStream or None; progress: callable ``(done, total)`` or None.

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
    tex = load_textures(shot_dir, order)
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

    t0 = time.perf_counter()
    closed = (full_loop if full_loop is not None else (geo.layout == "ring" and not cameras and len(order) >= 3))
    gains, gain_report = colour_gains(geo, tex, order, bool(closed) and geo.layout == "ring") if colour_match else ({}, {})
    sources = build_sources(geo, tex, gains if colour_match else None)
    t_prepare = time.perf_counter() - t0

    t0 = time.perf_counter()
    path = make_path(geo, n_frames=n_frames, duration_s=duration_s, fps=fps, sigma=sigma, orientation=orientation,
                     loop=loop, easing=easing, image_size_wh=size_wh, cameras=order, full_loop=full_loop)
    timings = {"path": time.perf_counter() - t0}
    renderer = Renderer(sources, geo.cylinder, blend=blend)
    _log_path(rec, geo, path)

    out_path = Path(output) if output else shot_dir / VIDEO_NAME
    keep = gif or frames_dir is not None
    kept: list[np.ndarray] = []
    lumas = []
    writer = H264Writer(out_path, fps=fps, crf=crf)
    try:
        for k, frame in enumerate(iter_frames(renderer, path, timings)):
            writer.write(frame)
            lumas.append(mean_luma(frame[::4, ::4]))
            if keep:
                kept.append(frame)
            _log_frame(rec, k, frame)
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


def _log_path(rec, geometry: ShotGeometry, path: VirtualPath) -> None:
    if rec is None:
        return
    from nodes import viz

    fn = getattr(viz, "log_virtual_path", None)
    if fn is not None:
        fn(rec, path)


def _log_frame(rec, k: int, frame: np.ndarray) -> None:
    if rec is None:
        return
    from nodes import viz

    fn = getattr(viz, "log_render_frame", None)
    if fn is not None:
        fn(rec, k, frame)


# --------------------------------------------------------------------------- CLI handlers


def _path_kwargs(args: argparse.Namespace) -> dict:
    size = tuple(args.size) if getattr(args, "size", None) else None
    cams = [c for c in args.cameras.split(",") if c] if getattr(args, "cameras", None) else None
    return dict(fps=args.fps, duration_s=args.duration, n_frames=args.frames, size_wh=size,
                orientation=args.orientation, sigma=args.sigma, loop=args.loop, easing=args.easing,
                cameras=cams, full_loop=(None if args.ring_path == "auto" else args.ring_path == "loop"),
                colour_match=not args.no_colour_match, blend=args.blend)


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
