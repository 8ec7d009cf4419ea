"""Renders at another instant of a clip shot (docs/clips.md; no Zenoh).

``render_at``: per camera the clip frame nearest the instant, or the blend of the two around it
when both are over a quarter period away (``pipeline.clips.instant_clip_frames``), staged as
``at/<T>/`` (its own shot folder: the trigger's ``geometry.json`` and ``textures/`` stay as they
are), geometry with the trigger's calibration (poses reused, ``process_shot(previous=)``),
textures, and ``bullet_time@<T>.mp4``. ``render_time_slice``: the instant moves from T0 to T1
during the sweep, in steps of key instants, each staged and textured like ``render_at``'s and
drawn with the shot's proxies (``instant_scene``: depth by default) and its own colour gains, on
the trigger's poses and background; the subject's cylinder of an instant comes from the
silhouettes of what moved in the clips (``MovingSubject``).
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.clips import (
    instant_label,
    read_clips,
    slice_label,
    stage_instant,
    time_slice_instants_ns,
    time_slice_keys,
)
from pipeline.options import PROXY_ALIASES
from pipeline.render import (
    DEPTH_REFINE,
    DEPTH_REFINE_BUDGET_S,
    DEPTH_ROOM_MAX_CAMERAS,
    RenderInputError,
    build_sources,
    camera_for_image,
    colour_gains,
    composite_subject,
    depth_proxies,
    load_textures,
    plan_depth_frame,
    render_shot,
    room_for,
    unpremultiply,
    with_texture_cameras,
)
from pipeline.shotdir import ShotDir, write_json
from pipeline.texture import NeighbourMasks, texture_camera
from protocol.constants import NS_PER_MS, NS_PER_S
from viewsynth.scene import ShotGeometry

BACKGROUND_SAMPLES = 15      # clip frames whose median is a camera's background
SLICE_HULL_VOXELS = 64       # a time slice's hull per key instant (render --at: 128; docs/clips.md: 2.5x faster)
MOTION_THRESHOLD = 40        # a pixel differing from it by this much (max over RGB, 0..255) moved


def clip_background(frames: list[np.ndarray]) -> np.ndarray:
    """int16 (H, W, 3): the median of a static camera's clip frames (the background once the subject has moved on)."""
    return np.median(np.stack(frames), axis=0).astype(np.int16)


def motion_mask(frames: list[np.ndarray] | np.ndarray, image: np.ndarray) -> np.ndarray:
    """uint8 (H, W) 0/255: where ``image`` (RGB) differs from the background (``clip_background``
    of ``frames``, or that array itself), cleaned, its largest region."""
    import cv2

    background = frames if isinstance(frames, np.ndarray) else clip_background(frames)
    moved = (np.abs(image.astype(np.int16) - background).max(axis=2) > MOTION_THRESHOLD).astype(np.uint8) * 255
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    moved = cv2.morphologyEx(cv2.morphologyEx(moved, cv2.MORPH_OPEN, k), cv2.MORPH_CLOSE, k, iterations=3)
    # The largest moving region is the subject (a stopwatch's digits change too, elsewhere).
    count, labels, stats, _ = cv2.connectedComponentsWithStats(moved)
    if count <= 1:
        return moved
    return np.where(labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA])), 255, 0).astype(np.uint8)


class MovingSubject:
    """The subject's silhouettes and cylinder at any instant of a clip shot, from what moved.

    Each camera's background is the median of ``BACKGROUND_SAMPLES`` of its clip frames (a static
    camera; computed once); a frame's silhouette is ``motion_mask``; the cylinder at an instant
    is ``pipeline.render.cylinder_from_masks`` of the silhouettes of the frames nearest it.
    """

    def __init__(self, shot: ShotDir, records: dict[str, dict]):
        self.shot, self.records = shot, records
        self._backgrounds: dict[str, np.ndarray] = {}
        self._masks: dict[tuple[str, int], np.ndarray] = {}
        self._cylinders: dict[tuple, object] = {}

    def mask(self, cam: str, n: int) -> np.ndarray:
        from viewsynth.imageio import read_rgb

        if cam not in self._backgrounds:
            count = len(self.records[cam]["frames"])
            picks = sorted(set(np.linspace(0, count - 1, min(BACKGROUND_SAMPLES, count)).round().astype(int).tolist()))
            self._backgrounds[cam] = clip_background([read_rgb(self.shot.clip_frame(cam, k)) for k in picks])
        if (cam, n) not in self._masks:
            self._masks[(cam, n)] = motion_mask(self._backgrounds[cam], read_rgb(self.shot.clip_frame(cam, n)))
        return self._masks[(cam, n)]

    def cylinder(self, geometry: ShotGeometry, chosen: dict[str, int], fallback):
        """The cylinder of the frames ``{cam: n}``; ``fallback`` when their silhouettes do not fix it."""
        from pipeline.render import cylinder_from_masks

        key = tuple(sorted(chosen.items()))
        if key not in self._cylinders:
            masks = {c: self.mask(c, n) for c, n in chosen.items() if c in geometry.cameras}
            try:
                self._cylinders[key] = cylinder_from_masks(geometry.cameras, masks, geometry.up)
            except RenderInputError:
                self._cylinders[key] = fallback
        return self._cylinders[key]


def _texture_all(folder: ShotDir, geometry: ShotGeometry, segmenter) -> dict:
    masks = NeighbourMasks()
    seconds = {"segmentation": 0.0, "inpainting": 0.0}
    for cam in folder.frame_cams():
        res = texture_camera(folder.root, cam, geometry, segmenter, masks=masks)
        for k in seconds:
            seconds[k] += res["stages_s"][k]
    return seconds


def render_at(shot_dir: str | Path, segmenter, at_s: float | None = None, at_ns: int | None = None,
              **render) -> dict:
    """The video frozen at one instant of the clips.

    Args:
        shot_dir: a clip shot (``clips/``, ``geometry.json`` of the trigger for the calibration).
        segmenter: the texture stage's segmenter (``pipeline.texture.make_segmenter_from``).
        at_s / at_ns: seconds from the trigger, or host time.
        render: ``render_shot``'s keyword arguments (path, blend, ...).

    Returns:
        ``render_shot``'s result plus ``instant`` (``stage_instant``'s), ``geometry_source``, ``stages_s``.
    """
    from pipeline.geometry import process_shot

    shot = ShotDir(shot_dir)
    if not shot.has_geometry():
        raise RenderInputError(f"{shot.root} has no geometry.json: the trigger's geometry gives the calibration "
                               "(let the rig finish the shot, or run `freezeframe process`)")
    t0 = time.perf_counter()
    folder, instant = stage_instant(shot, at_ns=at_ns, at_s=at_s)
    trigger_geo = ShotGeometry.load(shot.root)
    geometry = process_shot(folder.root, calibration=dict(trigger_geo.cameras), previous=shot.root)
    # The points are this instant's; the subject's cylinder comes from the silhouettes of what moved
    # (the reuse path's foreground split on a walking figure can miss it: a 1.3 m cylinder beside
    # the person crops the whole frame and the person model then finds nobody; the trigger's
    # cylinder is where the figure was, not where it is).
    geometry.cylinder = MovingSubject(shot, read_clips(shot)).cylinder(
        geometry, {c: s["n"] for c, s in instant["frames"].items()}, trigger_geo.cylinder)
    geometry.save(folder.root)
    t_geometry = time.perf_counter() - t0
    tex_s = _texture_all(folder, geometry, segmenter)
    result = render_shot(folder.root, output=shot.at_video(instant["label"]), **render)
    result.update(instant=instant, geometry_source=geometry.source,
                  stages_s={**result["stages_s"], "geometry": round(t_geometry, 3),
                            **{k: round(v, 3) for k, v in tex_s.items()}})
    write_json(folder.root / "render.json", {k: v for k, v in result.items() if k != "gains"})
    return result


@dataclass
class InstantScene:
    """What one instant of a clip shot renders from: its textures' cameras, sources with the
    instant's own colour gains, and its subject proxy (depth sources, or the cylinder)."""

    geometry: ShotGeometry                  # the instant's geometry, cameras at the textures' sizes
    sources: dict[str, object]              # camera id -> viewsynth.render.SourceView
    depth_sources: dict[str, object] | None  # camera id -> DepthSource, None = the cylinder
    proxies: str                            # "depth" or "cylinder": what is drawn
    depth_info: dict | None
    gains: dict[str, np.ndarray]


def instant_scene(folder: ShotDir, geometry: ShotGeometry, order: list[str], proxies: str = "depth",
                  closed: bool = False, colour_match: bool = True, fit_cylinder: bool = True,
                  depth_refine: bool = DEPTH_REFINE, hull_voxels: int | None = None) -> InstantScene:
    """An instant folder's textures made into what ``viewsynth.render.Renderer`` draws, with
    ``pipeline.render``'s own steps (``with_texture_cameras``, ``enclose_masks``, ``colour_gains``
    of these textures, ``build_sources``, ``depth_proxies``; the cylinder when depth has no usable
    camera). ``proxies``: ``depth`` (alias ``auto``) or ``cylinder`` (alias ``geometry``).
    ``hull_voxels``: carve the depth stage's hull at this many voxels (its files written first, so
    ``depth_proxies`` reads them) instead of ``pipeline.depth.HULL_VOXELS``."""
    from pipeline.depth import DepthError, compute_depth, read_depth, write_depth
    from viewsynth.render import enclose_masks

    proxies = {"auto": "depth", **PROXY_ALIASES}.get(proxies, proxies)
    if proxies not in ("depth", "cylinder"):
        raise RenderInputError(f"a time slice renders with proxies depth or cylinder, got {proxies!r}")
    tex = load_textures(folder.root, order)
    missing = [c for c in order if c not in tex]
    if missing:
        raise RenderInputError(f"{folder.root}: no textures for {', '.join(missing)}")
    geo = with_texture_cameras(geometry, tex)
    masks = {c: t["mask"] for c, t in tex.items()}
    if fit_cylinder:
        geo.cylinder = enclose_masks(geo.cylinder, geo.cameras, masks)
    gains = colour_gains(geo, tex, order, closed)[0] if colour_match else {}
    sources = build_sources(geo, tex, gains if colour_match else None)
    depth_sources, depth_info = None, None
    if proxies == "depth":
        pins = {c: src.cam for c, src in sources.items()}
        if hull_voxels and read_depth(folder, pins) is None:
            images = {c: unpremultiply(src.fg4) for c, src in sources.items()}  # as depth_proxies gives them
            try:
                write_depth(folder, compute_depth({c: geo.cameras[c] for c in sources}, masks, images=images,
                                                  refine=depth_refine, budget_s=DEPTH_REFINE_BUDGET_S,
                                                  voxels=hull_voxels, draw_cameras=pins))
            except DepthError:
                pass  # depth_proxies carves again, fails the same way and says so (the cylinder then)
        depth_sources, depth_info = depth_proxies(folder.root, sources, depth_refine)
        proxies = "depth" if depth_sources is not None else "cylinder"
    return InstantScene(geo, sources, depth_sources, proxies, depth_info, gains)


def render_time_slice(shot_dir: str | Path, segmenter, t0_s: float, t1_s: float, fps: float = 30.0,
                      duration_s: float = 4.0, n_frames: int | None = None, size_wh=None, orientation="gaussian",
                      sigma=None, easing="none", cameras=None, full_loop=None, colour_match=True, blend="two",
                      proxies: str = "depth", fit_cylinder: bool = True, depth_refine: bool = DEPTH_REFINE, crf: int = 20,
                      key_instants: int | None = None, progress=None, **ignored) -> dict:
    """A sweep during which the instant moves from ``t0_s`` to ``t1_s`` (seconds from the trigger).

    The instant moves in ``key_instants`` steps (default one per camera of the path): each key
    instant is staged as ``render --at`` stages one (``at/<T0_T1>/key/<T>/``: every camera's clip
    frame nearest it, the subject's cylinder from the clips' silhouettes, every camera textured),
    and the frames of its segment of the sweep render from it with the shot's proxies (``depth``
    by default: the depth stage needs every camera's mask of one instant, 15-60 s a key on this
    machine, so not one per rendered frame; docs/clips.md) and the colour gains of its own
    textures. The trigger's geometry gives the poses and the background planes.

    Returns:
        ``{"video", "frame_count", "fps", "instants_s" (first, last), "keys" (per key instant its
        ``at_s``, label, first frame, frames' true spread, largest frame error, blended cameras,
        proxies drawn, colour gains), "schedule" (per frame {cam: n} of its
        sources), "per_frame_spread_ms" (true exposure spread of each frame's sources, simulated
        clips), "textured", "stages_s"}``.
    """
    from viewsynth.path import make_path
    from viewsynth.render import Renderer, plan_frame
    from viewsynth.video import H264Writer

    shot = ShotDir(shot_dir)
    records = read_clips(shot)
    if not records or not shot.has_geometry():
        raise RenderInputError(f"{shot.root}: a time slice needs the shot's clips and its geometry.json")
    t_start = time.perf_counter()
    geometry = ShotGeometry.load(shot.root)
    order = [c for c in (cameras or geometry.order) if c in records and c in geometry.cameras]
    if len(order) < 2:
        raise RenderInputError(f"{shot.root}: clips for {len(order)} cameras of the geometry; a time slice needs 2")
    closed = full_loop if full_loop is not None else (geometry.layout == "ring" and not cameras and len(order) >= 3)
    closed = bool(closed) and geometry.layout == "ring"
    if size_wh is None:
        size_wh = tuple(records[order[0]]["image_size_wh"])
    sized = copy.copy(geometry)
    sized.cameras = {**geometry.cameras, **{c: camera_for_image(geometry.cameras[c], tuple(size_wh)) for c in order}}
    path = make_path(sized, n_frames=n_frames, duration_s=duration_s, fps=fps, sigma=sigma, orientation=orientation,
                     easing=easing, image_size_wh=tuple(size_wh), cameras=order, full_loop=closed)
    trigger_ns = next(iter(records.values()))["capture_at_ns"]
    instants = time_slice_instants_ns(trigger_ns + int(t0_s * NS_PER_S), trigger_ns + int(t1_s * NS_PER_S), len(path))
    keys_ns, frame_key = time_slice_keys(instants, key_instants or len(order))
    label = slice_label(t0_s, t1_s)
    base = shot.at(label)
    subject = MovingSubject(shot, records)
    room = None
    out_path = shot.at_video(label)
    schedule, spreads, keys = [], [], []
    seconds = {"geometry": 0.0, "segmentation": 0.0, "inpainting": 0.0, "depth": 0.0, "path": 0.0, "rendering": 0.0}
    renderer = None
    with H264Writer(out_path, fps=fps, crf=crf, background=True) as writer:  # aborts on an error
        for j, key_ns in enumerate(keys_ns.tolist()):
            frames_j = np.nonzero(frame_key == j)[0]
            if not len(frames_j):
                continue
            t0 = time.perf_counter()
            key_label = instant_label((key_ns - trigger_ns) / NS_PER_S)
            folder, instant = stage_instant(shot, at_ns=key_ns, dest=ShotDir(base.root / "key" / key_label))
            chosen = {c: instant["frames"][c]["n"] for c in order}
            geo_j = copy.copy(geometry)
            geo_j.cylinder = subject.cylinder(geometry, chosen, geometry.cylinder)  # where the subject is then
            geo_j.save(folder.root)
            seconds["geometry"] += time.perf_counter() - t0
            for k, v in _texture_all(folder, geo_j, segmenter).items():
                seconds[k] += v
            t0 = time.perf_counter()
            scene = instant_scene(folder, geo_j, order, proxies, closed, colour_match, fit_cylinder, depth_refine,
                                  hull_voxels=SLICE_HULL_VOXELS)
            seconds["depth"] += time.perf_counter() - t0
            if scene.depth_sources is not None and room is None and geometry.layout == "ring" \
                    and len(order) < DEPTH_ROOM_MAX_CAMERAS:
                room = room_for(scene.geometry.cameras, scene.geometry.cylinder, None)
            if renderer is None:
                renderer = Renderer(scene.sources, scene.geometry.cylinder, blend=blend, room=room)
            renderer.sources, renderer.cylinder = scene.sources, scene.geometry.cylinder
            keys.append({"at_s": round(instant["at_s"], 4), "label": key_label, "first_frame": int(frames_j[0]),
                         "true_spread_ms": instant["true_spread_ms"], "proxies": scene.proxies,
                         "max_error_ms": round(instant["max_error_ms"], 3), "blended": instant["blended"],
                         "gains": {c: np.round(g, 4).tolist() for c, g in scene.gains.items()}})
            for k in frames_j.tolist():
                t0 = time.perf_counter()
                if scene.depth_sources is not None:
                    plan, drawn = plan_depth_frame(renderer, scene.depth_sources, path, k)
                else:
                    plan, drawn = plan_frame(renderer, path, k), None
                t1 = time.perf_counter()
                frame = renderer.render(plan)
                writer.write(composite_subject(frame, drawn) if drawn is not None else frame)
                seconds["path"] += t1 - t0
                seconds["rendering"] += time.perf_counter() - t1
                used = {path.order[int(i)]: chosen[path.order[int(i)]] for i in dict.fromkeys(path.sources[k].tolist())}
                schedule.append(used)
                true = [records[c]["frames"][n].get("extra", {}).get("sim", {}).get("true_exposure_ns")
                        for c, n in used.items()]
                spreads.append(None if None in true else (max(true) - min(true)) / NS_PER_MS)
                if progress is not None:
                    progress(k + 1, len(path))
    result = {"video": str(out_path), "frame_count": len(path), "fps": fps, "instants_s": [t0_s, t1_s],
              "keys": keys, "schedule": schedule, "per_frame_spread_ms": spreads, "textured": len(keys) * len(order),
              "stages_s": {**{k: round(v, 3) for k, v in seconds.items()}, "encoding": round(writer.encode_s, 3),
                           "total": round(time.perf_counter() - t_start, 3)}}
    write_json(base.root / "render.json", result)
    return result


def spread_summary(spreads: list) -> dict:
    """Mean and max of a list of ms values (None entries left out)."""
    vals = np.array([v for v in spreads if v is not None], float)
    return {"mean_ms": round(float(vals.mean()), 3), "max_ms": round(float(vals.max()), 3)} if len(vals) else {}
