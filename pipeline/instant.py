"""Renders at another instant of a clip shot (docs/clips.md; no Zenoh).

``render_at``: per camera the clip frame nearest the instant, staged as ``at/<T>/`` (its own shot
folder: the trigger's ``geometry.json`` and ``textures/`` stay as they are), geometry with the
trigger's calibration (poses reused, ``process_shot(previous=)``), textures, and
``bullet_time@<T>.mp4``. ``render_time_slice``: the instant moves from T0 to T1 during the sweep;
each rendered frame blends the textures of its two source cameras' frames nearest its own
instant, on the trigger's poses and background, with the subject's cylinder of that instant
(``MovingSubject``: the silhouettes of what moved in the clips).
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import numpy as np

from pipeline.clips import (
    clip_times_ns,
    read_clips,
    slice_label,
    stage_frames,
    stage_instant,
    time_slice_instants_ns,
    time_slice_schedule,
)
from pipeline.render import (
    RenderInputError,
    build_sources,
    colour_gains,
    load_textures,
    render_shot,
    with_texture_cameras,
)
from pipeline.shotdir import ShotDir, write_json
from pipeline.texture import NeighbourMasks, texture_camera
from protocol.clock import nearest_frame_ns
from protocol.constants import NS_PER_MS, NS_PER_S
from viewsynth.scene import ShotGeometry

BACKGROUND_SAMPLES = 15      # clip frames whose median is a camera's background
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


def render_time_slice(shot_dir: str | Path, segmenter, t0_s: float, t1_s: float, fps: float = 30.0,
                      duration_s: float = 4.0, n_frames: int | None = None, size_wh=None, orientation="gaussian",
                      sigma=None, easing="none", cameras=None, full_loop=None, colour_match=True, blend="two",
                      crf: int = 20, **ignored) -> dict:
    """A sweep during which the instant moves from ``t0_s`` to ``t1_s`` (seconds from the trigger).

    Each clip frame a rendered frame needs is textured once, in a folder of the frames nearest its
    own instant (``at/<T0_T1>/src/<cam>-<n>/``: the neighbours its inpainting borrows from are of
    the same moment); colour gains come from the trigger's textures (one set: no flicker).

    Returns:
        ``{"video", "frame_count", "fps", "instants_s" (first, last), "schedule" (per frame {cam: n}),
        "per_frame_spread_ms" (true exposure spread of each frame's sources, simulated clips),
        "textured", "stages_s"}``.
    """
    from viewsynth.path import make_path
    from viewsynth.render import Renderer, enclose_masks, plan_frame
    from viewsynth.video import H264Writer

    shot = ShotDir(shot_dir)
    records = read_clips(shot)
    if not records or not shot.has_geometry():
        raise RenderInputError(f"{shot.root}: a time slice needs the shot's clips and its geometry.json")
    t_start = time.perf_counter()
    geometry = ShotGeometry.load(shot.root)
    order = [c for c in (cameras or geometry.order) if c in records and c in geometry.cameras]
    trigger_tex = load_textures(shot.root, order)
    order = [c for c in order if c in trigger_tex]
    if len(order) < 2:
        raise RenderInputError(f"{shot.root}: textures and clips for {len(order)} cameras; a time slice needs 2")
    if size_wh is None:
        size_wh = trigger_tex[order[0]]["bg"].shape[1::-1]
    geo = with_texture_cameras(geometry, trigger_tex)
    geo.cylinder = enclose_masks(geo.cylinder, geo.cameras, {c: t["mask"] for c, t in trigger_tex.items()})
    closed = full_loop if full_loop is not None else (geo.layout == "ring" and not cameras and len(order) >= 3)
    path = make_path(geo, n_frames=n_frames, duration_s=duration_s, fps=fps, sigma=sigma, orientation=orientation,
                     easing=easing, image_size_wh=tuple(size_wh), cameras=order,
                     full_loop=bool(closed) and geo.layout == "ring")
    trigger_ns = next(iter(records.values()))["capture_at_ns"]
    instants = time_slice_instants_ns(trigger_ns + int(t0_s * NS_PER_S), trigger_ns + int(t1_s * NS_PER_S), len(path))
    schedule = time_slice_schedule(path.sources, path.order, records, instants)
    gains = colour_gains(geo, trigger_tex, order, bool(closed) and geo.layout == "ring")[0] if colour_match else None

    label = slice_label(t0_s, t1_s)
    base = shot.at(label)
    times = {c: clip_times_ns(records[c]) for c in order}
    views: dict[tuple[str, int], object] = {}
    tex_s = 0.0
    subject = MovingSubject(shot, records)

    def cylinder_at(t_ns: int):
        """The subject's cylinder of every camera's frame nearest ``t_ns`` (cached by those frames)."""
        return subject.cylinder(geo, {c: nearest_frame_ns(times[c], t_ns)[0] for c in order}, geo.cylinder)

    def view(cam: str, n: int):
        nonlocal tex_s
        if (cam, n) not in views:
            # The frames of every camera nearest this frame's instant: the inpainting's neighbours agree.
            t_n = int(times[cam][n])
            folder = ShotDir(base.root / "src" / f"{cam}-{n:04d}")
            chosen = {c: nearest_frame_ns(times[c], t_n)[0] for c in order}
            stage_frames(shot, folder, records, chosen, {"shot": f"{shot.shot}@{label}", "parent": shot.shot})
            t0 = time.perf_counter()
            seg_geo = copy.copy(geometry)
            seg_geo.cylinder = cylinder_at(t_n)  # the segmenter's crop: where the subject is then
            texture_camera(folder.root, cam, seg_geo, segmenter)
            tex_s += time.perf_counter() - t0
            tex = load_textures(folder.root, [cam])
            views[(cam, n)] = build_sources(geo, tex, gains)[cam]
        return views[(cam, n)]

    renderer = Renderer({c: view(c, s) for c, s in schedule[0].items()}, geo.cylinder, blend=blend)
    out_path = shot.at_video(label)
    writer = H264Writer(out_path, fps=fps, crf=crf, background=True)
    spreads = []
    t_render = 0.0
    try:
        for k, chosen in enumerate(schedule):
            renderer.sources = {**renderer.sources, **{c: view(c, n) for c, n in chosen.items()}}
            renderer.cylinder = cylinder_at(int(instants[k]))  # the subject's proxy at this frame's instant
            t0 = time.perf_counter()
            writer.write(renderer.render(plan_frame(renderer, path, k)))
            t_render += time.perf_counter() - t0
            true = [records[c]["frames"][n].get("extra", {}).get("sim", {}).get("true_exposure_ns")
                    for c, n in chosen.items()]
            spreads.append(None if None in true else (max(true) - min(true)) / NS_PER_MS)
        writer.close()
    except BaseException:
        writer.abort()
        raise
    result = {"video": str(out_path), "frame_count": len(path), "fps": fps, "instants_s": [t0_s, t1_s],
              "schedule": schedule, "per_frame_spread_ms": spreads, "textured": len(views),
              "stages_s": {"texturing": round(tex_s, 3), "rendering": round(t_render, 3),
                           "encoding": round(writer.encode_s, 3), "total": round(time.perf_counter() - t_start, 3)}}
    write_json(base.root / "render.json", result)
    return result


def spread_summary(spreads: list) -> dict:
    """Mean and max of a list of ms values (None entries left out)."""
    vals = np.array([v for v in spreads if v is not None], float)
    return {"mean_ms": round(float(vals.mean()), 3), "max_ms": round(float(vals.max()), 3)} if len(vals) else {}
