"""The render stage: virtual camera path, two-pass proxy rendering, ``bullet_time.mp4`` (no Zenoh).

``render_shot(shot_dir, ...)`` reads ``geometry.json`` and the textures of a shot folder
(``ShotDir.texture_paths``), matches colours across cameras, builds the path, plans the maps,
renders every frame and encodes H.264. ``render_and_report`` is the offline ``freezeframe
render`` and the renderer node's work: the video, then ``report.json`` (``pipeline.report``).
"""

from __future__ import annotations

import copy
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from pipeline.options import PROXIES, PROXY_ALIASES
from pipeline.report import write_report
from pipeline.shotdir import ShotDir
from pipeline.variants import write_variants
from viewsynth import imageio
from viewsynth.camera import CameraModel, vector_angle_deg
from viewsynth.colormatch import brightness_jumps, match_colours, mean_luma
from viewsynth.hull import CameraIssue
from viewsynth.parallel import thread_map
from viewsynth.path import VirtualPath, make_path
from viewsynth.render import (FramePlan, Renderer, SourceView, enclose_masks, pinhole, plan_frame, prepare_source,
                              undistort_foreground, undistortion_maps)
from viewsynth.scene import ShotGeometry
from viewsynth.textures import Textures

log = logging.getLogger("freezeframe.renderer")

PLAN_THREADS = 2
PLAN_LOOKAHEAD_FRAMES = 24  # frames planned ahead of rendering, to bound the maps in memory
DEPTH_LOOKAHEAD_FRAMES = 8  # with depth proxies a planned frame holds its subject image (H, W, 4 floats)
DEPTH_STEP_PX = 4  # the depth meshes' grid (docs/depth.md: PSNR against CPU time per frame)
DEPTH_BLEND, DEPTH_FILL = 2, 2  # sources blended per frame, then sources filling what they missed
DEPTH_ROOM_MAX_CAMERAS = 6  # depth proxies on a ring of fewer cameras: the floor-and-wall background
DEPTH_REFINE_BUDGET_S = 20.0  # the photo refinement is skipped when it would take longer
WIDE_RIG_DEG = 40.0  # neighbours farther apart (median, at the subject) than this: the wide-rig path
WIDE_RIG_DEPTH_BLEND = (1, 1)  # on a wide rig: one source paints the subject (two disagree: a double), one fills
DEPTH_REFINE = True  # the depth stage's photo refinement, within DEPTH_REFINE_BUDGET_S (docs/depth.md)
ROOM_FROM_POINTS = True  # the room's floor and wall planes fitted to the shot's points where they support them


class RenderObserver(Protocol):
    """What watches a render (the nodes' Rerun logging): the depth (with depth proxies) and the
    path once, then every frame."""

    def path(self, geometry: ShotGeometry, path: VirtualPath) -> None: ...

    def frame(self, k: int, frame: np.ndarray, cam: CameraModel | None) -> None: ...

    def depth_maps(self, depth, images: dict[str, np.ndarray]) -> None:
        """The depth stage's ``pipeline.depth.ShotDepth`` and the sources' colour images."""


class RenderInputError(ValueError):
    """The shot folder lacks what the renderer needs."""


def texture_arrays(t: Textures) -> dict[str, np.ndarray]:
    """``{"fg": RGB, "alpha": (H, W), "bg": RGB, "mask": (H, W)}`` of one camera's decoded textures."""
    return {"fg": np.ascontiguousarray(t.foreground[..., :3]), "alpha": np.ascontiguousarray(t.foreground[..., 3]),
            "bg": t.background, "mask": t.mask}


def load_textures(shot_dir: Path, cams: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """``{cam: texture_arrays}`` for cameras with all three files (read on a few threads).

    The alpha matte is the foreground PNG's alpha (the feathered subject mask); the soft mask
    stands in where the PNG has no alpha channel.
    """
    shot = ShotDir(shot_dir)

    def load(cam: str) -> dict[str, np.ndarray] | None:
        paths = shot.texture_paths(cam)
        fg_p, bg_p, mk_p = paths["fg"], paths["bg"], paths["mask"]
        if not (fg_p.exists() and bg_p.exists() and mk_p.exists()):
            return None
        fg = imageio.read_image(fg_p, error=RenderInputError)  # RGBA, or RGB / grey without alpha
        mask = imageio.read_gray(mk_p, error=RenderInputError)
        if fg.ndim == 3 and fg.shape[2] == 4:
            rgb, alpha = np.ascontiguousarray(fg[..., :3]), np.ascontiguousarray(fg[..., 3])
        else:
            rgb, alpha = (fg if fg.ndim == 3 else np.dstack([fg] * 3)), mask
        return {"fg": rgb, "alpha": alpha, "bg": imageio.read_rgb(bg_p, error=RenderInputError), "mask": mask}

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


def plan_depth_frame(renderer: Renderer, depth_sources: dict, path: VirtualPath, k: int,
                     depth_blend: tuple[int, int] = (DEPTH_BLEND, DEPTH_FILL), gl=None):
    """Frame ``k`` with depth proxies: the background pass's plan and the subject drawn from the
    sources' depth meshes over black (``viewsynth.depthrender.render_depth_view``), blending
    ``depth_blend[0]`` sources and filling from ``depth_blend[1]`` more.

    With ``gl`` (a ``viewsynth.gldepth.GlDepthWorker``) the subject is drawn on the GL thread,
    asked for before the background is planned. Either way its tears are closed here, on the
    planning thread (``viewsynth.depthrender.close_tears``)."""
    from viewsynth.depthrender import close_tears, render_depth_view

    cam, (n_blend, n_fill) = path.cameras[k], depth_blend
    drawing = gl.render(cam, n_blend=n_blend, n_fill=n_fill) if gl is not None else None
    names = [path.order[int(i)] for i in path.sources[k]]
    plan = renderer.plan(cam, names, list(path.weights[k]), foreground=False)
    subject = drawing.result() if gl is not None else render_depth_view(cam, depth_sources, None, n_blend=n_blend, n_fill=n_fill)
    return plan, close_tears(cam, subject, depth_sources)


def neighbour_angles_deg(cameras: dict[str, CameraModel], order: list[str], at: np.ndarray, closed: bool) -> np.ndarray:
    """(N-1,) or, ``closed``, (N,) angles in degrees at the point ``at`` (3,) between adjacent
    cameras of ``order``."""
    d = np.array([cameras[c].center for c in order]) - np.asarray(at, float)[None]
    nxt = np.roll(d, -1, axis=0)[: len(d) if closed else len(d) - 1]
    return np.atleast_1d(vector_angle_deg(d[: len(nxt)], nxt))


def wide_rig_policy(cameras: dict[str, CameraModel], order: list[str], subject_at: np.ndarray, closed: bool,
                    mode: str = "auto") -> dict:
    """Whether the rig is wide (its neighbours' median angle at ``subject_at`` over
    ``WIDE_RIG_DEG``; ``mode`` ``"off"``: never) and the depth sources to blend and fill with.

    Returns:
        ``{"wide", "median_neighbour_deg", "threshold_deg", "depth_blend": (n_blend, n_fill)}``.
    """
    if mode not in ("auto", "off"):
        raise RenderInputError(f"wide_rig must be 'auto' or 'off', got {mode!r}")
    spans = neighbour_angles_deg(cameras, order, subject_at, closed)
    median = float(np.median(spans)) if len(spans) else None
    wide = mode == "auto" and median is not None and median > WIDE_RIG_DEG
    return {"wide": bool(wide), "median_neighbour_deg": None if median is None else round(median, 1),
            "threshold_deg": WIDE_RIG_DEG, "depth_blend": WIDE_RIG_DEPTH_BLEND if wide else (DEPTH_BLEND, DEPTH_FILL)}


SUBJECT_AREA_BOUNDS = (0.8, 1.25)  # a frame's subject area over the one interpolated from its two nearest cameras


def subject_checker(path: VirtualPath, cameras: dict[str, CameraModel], masks: dict[str, np.ndarray],
                    subject_at: np.ndarray, out: list[dict]):
    """``on_subject(k, DepthRender)`` for ``iter_frames`` that appends frame ``k``'s check to
    ``out``: the subject layer's parts (``viewsynth.metrics.subject_parts``) and its area over
    the area interpolated from the path's two nearest cameras' masks
    (``expected_subject_area_px``, with the path's weights)."""
    from viewsynth.metrics import expected_subject_area_px, subject_parts

    area = {c: float((m >= 128).sum()) for c, m in masks.items()}
    at = np.asarray(subject_at, float)

    def check(k: int, subject) -> None:
        v = path.cameras[k]
        names = [path.order[int(i)] for i in path.sources[k]]
        parts = subject_parts(subject.alpha)
        expect = expected_subject_area_px(float(v.K[0, 0]), float(np.linalg.norm(v.center - at)),
                                          [area[c] for c in names], [float(cameras[c].K[0, 0]) for c in names],
                                          [float(np.linalg.norm(cameras[c].center - at)) for c in names],
                                          list(path.weights[k]))
        out.append({"frame": k, **parts, "expected_area_px": round(expect, 1),
                    "area_ratio": round(parts["area_px"] / expect, 4) if expect > 0 else None})

    return check


def summarise_subject_checks(checks: list[dict]) -> dict | None:
    """The worst frames of ``subject_checker``'s list: ``{"frames", "max_parts", "frames_not_one_part",
    "min_area_ratio", "max_area_ratio", "worst_frame", "frames_outside_bounds", "bounds"}``, None without checks."""
    if not checks:
        return None
    lo, hi = SUBJECT_AREA_BOUNDS
    ratios = [c for c in checks if c["area_ratio"] is not None]
    worst = max(ratios, key=lambda c: max(c["area_ratio"] / hi, lo / max(c["area_ratio"], 1e-9)), default=None)
    return {"frames": len(checks), "max_parts": max(c["parts"] for c in checks),
            "frames_not_one_part": [c["frame"] for c in checks if c["parts"] != 1],
            "min_area_ratio": min((c["area_ratio"] for c in ratios), default=None),
            "max_area_ratio": max((c["area_ratio"] for c in ratios), default=None),
            "worst_frame": worst,
            "frames_outside_bounds": [c["frame"] for c in ratios if not lo <= c["area_ratio"] <= hi],
            "bounds": list(SUBJECT_AREA_BOUNDS)}


def composite_subject(background: np.ndarray, subject) -> np.ndarray:
    """The ``DepthRender`` (colour premultiplied by its alpha, over black) over the background
    (in place: the background is this frame's own)."""
    x0, y0, bw, bh = cv2.boundingRect((subject.alpha > 0).view(np.uint8))
    if bw == 0 or bh == 0:
        return background
    y1, x1 = y0 + bh, x0 + bw
    keep = cv2.merge([1.0 - subject.alpha[y0:y1, x0:x1]] * 3)  # (1 - alpha) per channel
    roi = background[y0:y1, x0:x1]
    # OpenCV's saturating arithmetic rounds as the float expression + 0.5 did
    under = cv2.multiply(roi, keep, dtype=cv2.CV_32F)
    roi[...] = cv2.add(under, subject.rgb[y0:y1, x0:x1], dtype=cv2.CV_8U)  # uint8 or float colour alike
    return background


def iter_frames(renderer: Renderer, path: VirtualPath, timings: dict, lookahead: int = PLAN_LOOKAHEAD_FRAMES,
                depth_sources: dict | None = None, depth_blend: tuple[int, int] = (DEPTH_BLEND, DEPTH_FILL),
                engine: str = "cpu", on_subject=None):
    """Yield rendered frames in path order while the next ones are planned on other threads.

    Planning (numpy and OpenCV on whole arrays, which release the GIL) runs on
    ``PLAN_THREADS`` threads at most ``lookahead`` frames ahead of rendering, which bounds the
    maps held in memory. With ``depth_sources`` (camera id -> ``DepthSource``) the subject is
    drawn from the depth meshes, by the planning threads (``engine="cpu"``) or by OpenGL on
    the process's GL thread (``"gl"``: ``viewsynth.gldepth.GlDepthWorker``; one context: a second
    paid only while a wait held the GIL, docs/depth.md section 11), and
    rendering is the background pass with the subject over it. ``timings["path"]`` accumulates
    planning seconds summed over those threads (the GL thread's included), ``timings["rendering"]``
    rendering seconds. ``on_subject(k, DepthRender)``, if given, sees each frame's subject layer
    on the planning thread that made it (frames in any order; planning time).
    """
    if renderer.room is not None:  # full-frame ray maps per frame: plan few at a time
        lookahead = min(lookahead, 8)
    if depth_sources:
        lookahead = min(lookahead, DEPTH_LOOKAHEAD_FRAMES)
    gl = None
    if depth_sources and engine == "gl":
        from viewsynth.gldepth import GlDepthWorker

        gl = GlDepthWorker(depth_sources)

    def plan(k: int) -> tuple[FramePlan, float]:
        t0 = time.perf_counter()
        p = (plan_depth_frame(renderer, depth_sources, path, k, depth_blend, gl) if depth_sources
             else plan_frame(renderer, path, k))
        if on_subject is not None and depth_sources:  # a check of the subject layer, not rendering
            on_subject(k, p[1])
        return p, time.perf_counter() - t0

    try:
        with ThreadPoolExecutor(max_workers=PLAN_THREADS) as pool:
            pending: deque = deque()
            submitted = 0
            for k in range(len(path)):
                while submitted < len(path) and submitted < k + lookahead:
                    pending.append(pool.submit(plan, submitted))
                    submitted += 1
                p, plan_s = pending.popleft().result()
                timings["path"] = timings.get("path", 0.0) + plan_s
                subject = p[1] if depth_sources else None
                t1 = time.perf_counter()
                frame = composite_subject(renderer.render(p[0]), subject) if depth_sources else renderer.render(p)
                timings["rendering"] = timings.get("rendering", 0.0) + time.perf_counter() - t1
                yield frame
    finally:
        if gl is not None:
            gl.close()
            timings["path"] = timings.get("path", 0.0) + gl.busy_s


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
    wide_rig: str = "auto",
    proxies: str = "depth",
    fg_depth: str = "cylinder",
    depth_refine: bool = DEPTH_REFINE,
    engine: str = "auto",
    gif: bool = False,
    webp: bool = False,
    boomerang: bool = False,
    render_id: str | None = None,
    frames_dir: str | Path | None = None,
    output: str | Path | None = None,
    crf: int = 20,
    observer: RenderObserver | None = None,
    progress=None,
    textures: dict[str, dict[str, np.ndarray]] | None = None,
    depth: Future | None = None,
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
        wide_rig: ``"auto"``: when adjacent cameras are more than ``WIDE_RIG_DEG`` apart at the
            subject (median), the path aims at the subject (orientation ``"subject"`` unless
            ``"look-at"`` was asked), dwells at the real cameras (pace ``"dwell"``), the background
            comes from the nearest camera and the subject from one source (``WIDE_RIG_DEPTH_BLEND``):
            two views 90 degrees apart disagree and their blend shows the subject twice;
            ``"off"``: never.
        proxies: ``"depth"`` (default: the subject from every camera's depth, ``pipeline.depth``,
            drawn as meshes over the background of the shot's planes, or of the room built from
            the masks on a ring of fewer than ``DEPTH_ROOM_MAX_CAMERAS``; the cylinder when the
            depth stage has no usable camera), ``"cylinder"`` (alias ``"geometry"``: the shot's
            cylinder and planes), ``"masks"`` (a cylinder from the silhouettes, with a slim
            depth core, and a floor-and-wall background: rings of few cameras far apart) or
            ``"auto"`` (depth).
        depth_refine: refine the depth by photo-consistency (``pipeline.depth.compute_depth``;
            skipped over ``DEPTH_REFINE_BUDGET_S``).
        engine: what draws the depth proxies' subject: ``"auto"`` (OpenGL when a context can be
            created, else the CPU; ``viewsynth.gldepth.choose_engine``, ``FREEZEFRAME_GL=0`` forces
            the CPU), ``"gl"`` (an error without GL) or ``"cpu"``; the same image within
            rounding (docs/depth.md). The other proxies are drawn on the CPU.
        fg_depth: ``"cylinder"`` (paper) or ``"points"``: per frame, the plane of the foreground
            points both source cameras see, where they are flat enough (``subject_plane``).
        gif, webp, boomerang: also write ``bullet_time.gif`` / ``.webp`` / the boomerang (forth and
            back) of each (``pipeline.variants``); frames_dir: also write the frames as PNG there.
        render_id: a re-render: its files go to ``renders/<render_id>/`` (``ShotDir.videos``).
        output: the video path (default ``<shot_dir>/bullet_time.mp4``).
        observer: told the path and each frame (the nodes' Rerun logging), or None.
        progress: callable ``(done, total)`` or None.
        textures: cameras' textures already decoded (``texture_arrays``), e.g. from the texture
            messages as they came in; the others are read from ``textures/``.
        depth: the depth stage already started on the cameras' foregrounds (``start_depth``,
            while their backgrounds were inpainted), a future of ``pipeline.depth.ShotDepth``;
            None: computed here. Used when it has every camera rendered.

    Returns:
        ``{"shot", "video", "frame_count", "fps", "size_wh", "cameras", "stages_s": {"depth", "path",
        "rendering", "encoding"}, "fps_render", "proxies" (what was used), "engine" ("gl" or "cpu":
        what drew the subject), "depth" (the stage's
        cameras, issues, unit), "gains", "switch_frames", "gif", "variants", "frames_dir"}``.
    """
    from viewsynth.video import H264Writer, write_frames

    shot_dir = Path(shot_dir)
    t_start = time.perf_counter()
    threading.Thread(target=warm_render_imports, name="imports", daemon=True).start()  # while the textures load
    if geometry is None:
        if not ShotDir(shot_dir).geometry_json.exists():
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
    geo = with_texture_cameras(geometry, tex)
    cylinder_in = geo.cylinder
    masks = {c: t["mask"] for c, t in tex.items()}
    room, depth_radius = None, None
    proxies = PROXY_ALIASES.get(proxies, proxies)
    if proxies not in PROXIES:
        raise RenderInputError(f"proxies must be one of {', '.join(PROXIES)} (or 'geometry'), got {proxies!r}")
    if proxies == "auto":
        proxies = "depth"
    if proxies == "masks":
        geo.cylinder = cylinder_from_masks(geo.cameras, masks, geo.up)
        depth_radius = cylinder_from_masks(geo.cameras, masks, geo.up, pct=50.0).radius
        room = room_for(geo.cameras, geo.cylinder, masks, points=geo.points)
    elif fit_cylinder:
        geo.cylinder = enclose_masks(geo.cylinder, geo.cameras, masks)
    if proxies == "depth" and geo.layout == "ring" and len(order) < DEPTH_ROOM_MAX_CAMERAS:
        room = room_for(geo.cameras, geo.cylinder, masks, points=geo.points)
    if fg_depth not in ("cylinder", "points"):
        raise RenderInputError(f"fg_depth must be 'cylinder' or 'points', got {fg_depth!r}")
    from viewsynth.scene import FOREGROUND

    pts_fg = geometry.points[geometry.labels == FOREGROUND] if fg_depth == "points" and len(geometry.points) else None

    early_pool = None
    if proxies == "depth" and depth is None:  # the hull needs the masks alone: carved while the sources are made
        early_pool = ThreadPoolExecutor(1, thread_name_prefix="depth")
        depth = start_depth(early_pool, shot_dir, geo, {c: (tex[c]["fg"], tex[c]["alpha"]) for c in order},
                            refine=depth_refine)
    try:
        t0 = time.perf_counter()
        closed = (full_loop if full_loop is not None else (geo.layout == "ring" and not cameras and len(order) >= 3))
        gains, gain_report = colour_gains(geo, tex, order, bool(closed) and geo.layout == "ring") if colour_match else ({}, {})
        sources = build_sources(geo, tex, gains if colour_match else None)
        t_prepare = time.perf_counter() - t0
        depth_sources, depth_info, t_depth = None, None, 0.0
        if proxies == "depth":
            t0 = time.perf_counter()
            depth_sources, depth_info = depth_proxies(shot_dir, sources, depth_refine, observer, early=depth)
            t_depth = time.perf_counter() - t0
    finally:
        if early_pool is not None:
            early_pool.shutdown(wait=False)  # the depth files are still being written: joined at the end
    if proxies == "depth" and depth_sources is None:
        proxies = "cylinder"
        room = None  # the cylinder path's background, as with --proxies cylinder
    engine_used = subject_engine(engine, depth_sources is not None)

    subject_at = (np.mean([d.centroid for d in depth_sources.values()], axis=0) if depth_sources
                  else np.asarray(geo.cylinder.center, float))
    closed_ring = bool(closed) and geo.layout == "ring"
    policy = wide_rig_policy(geo.cameras, order, subject_at, closed_ring, wide_rig)
    pace, depth_blend = "uniform", policy["depth_blend"]
    if policy["wide"]:
        orientation = "look-at" if orientation == "look-at" else "subject"
        pace, blend = "dwell", "nearest"
        log.info("wide rig (median %.0f deg between neighbours): aim at the subject, dwell at the cameras, "
                 "one source at a time", policy["median_neighbour_deg"])
    t0 = time.perf_counter()
    path = make_path(geo, n_frames=n_frames, duration_s=duration_s, fps=fps, sigma=sigma, orientation=orientation,
                     loop=loop, easing=easing, image_size_wh=size_wh, cameras=order,
                     full_loop=closed_ring, target=subject_at, pace=pace)
    timings = {"path": time.perf_counter() - t0}
    renderer = Renderer(sources, geo.cylinder, blend=blend, room=room, depth_radius=depth_radius, points_fg=pts_fg)
    if observer is not None:
        observer.path(geo, path)

    videos = ShotDir(shot_dir).videos(render_id)
    out_path = Path(output) if output else videos["mp4"]
    keep = gif or webp or boomerang or frames_dir is not None
    kept: list[np.ndarray] = []
    lumas = []
    checks: list[dict] = []
    on_subject = (subject_checker(path, geo.cameras, masks, subject_at, checks) if depth_sources else None)
    with H264Writer(out_path, fps=fps, crf=crf, background=True) as writer:  # aborts on an error
        for k, frame in enumerate(iter_frames(renderer, path, timings, depth_sources=depth_sources, depth_blend=depth_blend,
                                                  engine=engine_used, on_subject=on_subject)):
            writer.write(frame)
            lumas.append(mean_luma(frame))
            if keep:
                kept.append(frame)
            if observer is not None:
                observer.frame(k, frame, path.cameras[k])
            if progress is not None:
                progress(k + 1, len(path))
    timings["encoding"] = writer.encode_s
    variants = write_variants(videos, kept, fps, gif, webp, boomerang, crf) if gif or webp or boomerang else {}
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
        "orientation": path.orientation,
        "wide_rig": {**policy, "depth_blend": list(depth_blend), "pace": pace},
        "colour_match": colour_match,
        "cylinder": {"geometry": cylinder_in.to_dict(), "rendered": geo.cylinder.to_dict()},
        "proxies": proxies, "engine": engine_used, "depth": depth_info, "fg_depth": fg_depth, "room": room.to_dict() if room is not None else None,
        "subject_check": summarise_subject_checks(checks),
        "gains": {c: np.round(g, 4).tolist() for c, g in gains.items()},
        "gain_pairs": gain_report.get("pairs", []),
        "switch_frames": path.switch_frames().tolist(),
        "brightness_steps": brightness_jumps(np.array(lumas), path.switch_frames()),
        "stages_s": {"depth": round(t_depth, 4), "path": round(timings["path"], 4), "rendering": round(timings.get("rendering", 0.0), 4),
                     "encoding": round(timings["encoding"], 4)},
        "prepare_s": round(t_prepare, 4),
        "fps_render": round(n / timings["rendering"], 1) if timings.get("rendering") else None,
        "total_s": round(time.perf_counter() - t_start, 4),
        "gif": variants.get("gif"),
        "variants": variants,
        "frames_dir": str(frames_dir) if frames_dir is not None else None,
        "frames_written": len(frame_paths),
    }
    if early_pool is not None:
        early_pool.shutdown(wait=True)  # the depth files: a re-render reads them
    return result


def subject_engine(engine: str, depth: bool) -> str:
    """``"gl"`` or ``"cpu"``: what draws the subject for ``render_shot(engine=...)`` (the CPU
    without depth proxies, which have no GL engine).

    Raises:
        RenderInputError: an unknown engine, or ``"gl"`` where no GL context can be created.
    """
    from viewsynth.gldepth import ENGINES, GlUnavailable, choose_engine

    if engine not in ENGINES:
        raise RenderInputError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if not depth:
        return "cpu"
    try:
        return choose_engine(engine)[0]
    except GlUnavailable as exc:
        raise RenderInputError(str(exc)) from exc


def depth_proxies(shot_dir: Path, sources: dict[str, SourceView], refine: bool = False,
                  observer: RenderObserver | None = None, early: Future | None = None) -> tuple[dict | None, dict]:
    """The depth stage (``pipeline.depth.shot_depth``) and a ``DepthSource`` per camera with depth.

    The hull is carved from the sources' masks (the textures' alpha remapped into their
    undistorted pinhole cameras) in those cameras, and the depth maps are drawn there: the
    meshes carry the sources' colour-matched textures. ``early`` (``start_depth``'s future) is
    the stage already run on the same cameras; it is used when its cameras are the sources'.

    Returns:
        (camera id -> ``DepthSource``, or None when no camera is usable: the caller falls back to
        the cylinder, with a warning; ``{"cameras", "issues", "depth_unit_m", "refined",
        "timings_s"}`` or ``{"error"}``).
    """
    from pipeline.depth import DepthError, shot_depth
    from viewsynth.depthrender import prepare_depth_source

    pins = {c: s.cam for c, s in sources.items()}
    images = {c: unpremultiply(s.fg4) for c, s in sources.items()}
    try:
        sd = early.result() if early is not None else None
        if sd is not None and not same_cameras(sd, pins):
            log.info("depth: the stage started early has other cameras; computing it again")
            sd = None
        if sd is None:
            # carved in the sources' undistorted pinhole cameras, with their remapped masks: the
            # carve's projection is then separable (a lens model sent every voxel through
            # cv2.projectPoints: 16 of 31 s on Pose2Sim)
            sd = shot_depth(shot_dir, pins, {c: s.fg4[..., 3] for c, s in sources.items()}, images=images,
                            refine=refine, budget_s=DEPTH_REFINE_BUDGET_S, draw_cameras=pins)
    except DepthError as exc:
        log.warning("depth proxies unusable, rendering with the cylinder: %s", exc)
        return None, {"error": str(exc)}
    issues = [{"camera": i.camera, "reason": i.reason, "detail": i.detail} for i in sd.issues]
    if observer is not None:
        observer.depth_maps(sd, images)

    def prepare(c: str):  # the other cameras' masks bound its subject past the hull
        return prepare_depth_source(pins[c], images[c], sd.depths[c], sources[c].fg4[..., 3], sd.confs[c],
                                    step_px=DEPTH_STEP_PX,
                                    others={o: (pins[o], sources[o].fg4[..., 3]) for o in sd.depths if o != c})

    out = {}
    for c, src in zip(sd.depths, thread_map(prepare, list(sd.depths))):
        if isinstance(src, CameraIssue):
            log.warning("depth: camera %s left out of the blend (%s): %s", c, src.reason, src.detail)
            issues.append({"camera": c, "reason": src.reason, "detail": src.detail})
        else:
            out[c] = src
    info = {"cameras": sorted(out), "issues": issues, "depth_unit_m": sd.unit_m, "refined": list(sd.refined),
            "timings_s": {k: round(v, 4) for k, v in sd.timings_s.items()}}
    if not out:
        log.warning("depth proxies unusable (no camera with depth), rendering with the cylinder")
        return None, {**info, "error": "no camera with depth"}
    return out, info


def start_depth(pool: Executor, shot_dir: str | Path, geometry: ShotGeometry,
                foregrounds: dict[str, tuple[np.ndarray, np.ndarray]], refine: bool = DEPTH_REFINE) -> Future:
    """Start the depth stage on ``pool`` from the cameras' segmentation alone, for
    ``render_shot(depth=...)``: the hull needs the masks, not the inpainted backgrounds, so it
    can be carved while those are made.

    Args:
        foregrounds: camera id -> ((H, W, 3) uint8 photo, (H, W) uint8 alpha 0..255), the same
            alpha the camera's foreground texture will carry (``viewsynth.textures.make_textures``).

    Returns:
        a future of ``pipeline.depth.ShotDepth`` (raising ``DepthError`` as ``shot_depth``) in
        the cameras and masks ``render_shot`` would use: the textures' undistorted pinhole cameras.
        Its images are not colour-matched (only the refinement's NCC sees them, and NCC is
        insensitive to a gain). The depth files are written on ``pool`` after it resolves:
        they are on disk once ``pool`` is shut down with ``wait=True``.
    """
    from pipeline.depth import shot_depth

    def run():
        cams = {c: camera_for_image(geometry.cameras[c], alpha.shape[::-1]) for c, (_, alpha) in foregrounds.items()}
        pins, alphas = {}, {}
        for c, (_, alpha) in foregrounds.items():  # the alpha alone: the carve's input
            if np.any(cams[c].dist != 0):
                pins[c] = pinhole(cams[c])
                alphas[c] = cv2.remap(alpha, *undistortion_maps(cams[c]), cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            else:
                pins[c], alphas[c] = cams[c], alpha
        # the colours only when the refinement runs (most rigs have no near neighbours)
        images = LazyImages(lambda c: unpremultiply(undistort_foreground(cams[c], *foregrounds[c])[1]), foregrounds)
        return shot_depth(shot_dir, pins, alphas, images=images, refine=refine, budget_s=DEPTH_REFINE_BUDGET_S,
                          draw_cameras=pins, writer=pool)  # the files after the future: off the critical path

    return pool.submit(run)


class LazyImages(Mapping):
    """camera id -> image, each made by ``make(camera id)`` on its first reading (and kept)."""

    def __init__(self, make: Callable[[str], np.ndarray], cameras: Iterable[str]):
        self._make, self._cameras, self._made = make, list(cameras), {}

    def __getitem__(self, cam: str) -> np.ndarray:
        if cam not in self._made:
            if cam not in self._cameras:
                raise KeyError(cam)
            self._made[cam] = self._make(cam)
        return self._made[cam]

    def __contains__(self, cam) -> bool:  # without making it (Mapping's would)
        return cam in self._cameras

    def __iter__(self) -> Iterator[str]:
        return iter(self._cameras)

    def __len__(self) -> int:
        return len(self._cameras)


def warm_render_imports() -> None:
    """Import what the depth stage and the path need, for a thread started early (while inputs
    decode or a node waits for its first shot): scipy.ndimage alone takes 0.3-0.6 s (its
    array-API shims walk numpy's namespace) and the path's splines and rotations 0.4-0.8 s more,
    which the first shot otherwise pays on its critical path."""
    import scipy.ndimage  # noqa: F401
    from scipy.interpolate import CubicSpline  # noqa: F401
    from scipy.spatial.transform import Rotation  # noqa: F401
    from skimage.measure import marching_cubes  # noqa: F401


def same_cameras(sd, pins: dict[str, CameraModel]) -> bool:
    """The depth stage's result covers exactly these cameras, with their intrinsics and poses."""
    have = set(sd.depths) | {i.camera for i in sd.issues}
    return have == set(pins) and all(cam.same_as(pins[c]) for c, cam in sd.cameras.items() if c in pins)


def unpremultiply(fg4: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 colour of a premultiplied RGBA texture (black where alpha is 0)."""
    out = np.zeros((*fg4.shape[:2], 3), np.uint8)
    on = fg4[..., 3] > 0
    rows, cols = np.nonzero(on.any(axis=1))[0], np.nonzero(on.any(axis=0))[0]
    if len(rows) == 0:
        return out
    box = fg4[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]  # the subject's box: a rig's frame is mostly empty
    a = box[..., 3:4].astype(np.float32)
    rgb = box[..., :3].astype(np.float32) * (255.0 / np.maximum(a, 1.0))
    out[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] = np.clip(rgb + 0.5, 0, 255).astype(np.uint8)
    return out


def with_texture_cameras(geometry: ShotGeometry, tex: dict) -> ShotGeometry:
    """A copy of the geometry whose cameras match the textures' sizes."""
    geo = copy.copy(geometry)
    geo.cameras = dict(geometry.cameras)
    for c, t in tex.items():
        geo.cameras[c] = camera_for_image(geometry.cameras[c], t["bg"].shape[1::-1])
    return geo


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


def room_for(cams: dict[str, CameraModel], cyl, masks: dict[str, np.ndarray] | None = None, margin: float = 1.05,
             points: np.ndarray | None = None):
    """A floor-and-wall background for a ring: the floor under the subject's feet, the wall
    ``margin`` times the farthest camera's distance from the subject's axis, and, with
    ``points`` (the shot's 3-D points) and ``ROOM_FROM_POINTS``, the floor and wall planes they
    support (``viewsynth.roomfit.fit_room_planes``; docs/depth.md, "Background planes from
    points").

    The floor's height is the median, over cameras, of the height at which the ray through the
    lowest mask pixel passes closest to the subject's axis (the feet stand on the floor); the
    cylinder's bottom without masks. A fitted floor replaces it; fitted walls come before the
    cylinder wall. What the points do not support is logged with the reason."""
    from viewsynth.render import Room
    from viewsynth.roomfit import fit_room_planes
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
    centres = np.array([c.center for c in cams.values()])
    rel = centres - cyl.center
    dist = np.linalg.norm(rel - (rel @ a)[:, None] * a, axis=1)
    walls, reasons = [], []
    if points is not None and ROOM_FROM_POINTS:
        fit = fit_room_planes(points, a, cyl, centres)
        if fit.floor is not None:
            floor = fit.floor
        walls, reasons = list(fit.walls), list(fit.reasons)
        log.info("room from %d points: %s, %d wall plane(s) %s%s", fit.points_used,
                 f"floor fitted ({fit.floor_inliers} inliers)" if fit.floor is not None else "floor from the feet",
                 len(walls), list(fit.wall_inliers), "; " + "; ".join(fit.reasons) if fit.reasons else "")
    return Room(floor, cyl.center.copy(), margin * float(dist.max()), walls, reasons)


def render_and_report(shot_dir: str | Path, total_s: float | None = None, **render) -> dict:
    """``render_shot``, then the shot's ``report.json`` with the render's figures.

    Args:
        total_s: trigger to video in seconds (the renderer node's wall time); None = sum of the stages.
        render: ``render_shot``'s keyword arguments.

    Returns:
        ``render_shot``'s result.
    """
    result = render_shot(shot_dir, **render)
    try:
        write_report(shot_dir, render=result, total_s=total_s)
    except (OSError, ValueError) as exc:  # the video is there: a bad report.json must not undo it
        log.warning("%s: report.json not written: %s", shot_dir, exc)
    return result
