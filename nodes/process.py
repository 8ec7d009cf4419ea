"""``freezeframe process``: the pipeline without a network, for material a user already has.

Input: a folder of photos taken at one instant (one camera per photo, its id the file stem), or
a folder of synchronised videos (one per camera; ``--frame N`` or ``--time S`` picks the instant),
optionally with a calibration (``--calib``). Writes a shot folder like the live rig's, with the
geometry, the textures, ``bullet_time.mp4`` and ``report.json``.
"""

from __future__ import annotations

import datetime as dt
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from nodes.camera import encode_jpeg
from nodes.errors import UserError
from nodes.runtime import open_rerun_stream, parse_rerun_option
from nodes.runtime.options import DEFAULT_DATA
from nodes.sources import IMAGE_SUFFIXES
from pipeline.report import format_stages, write_report
from pipeline.shotdir import ShotDir
from protocol.ids import sanitize_id
from viewsynth.imageio import ImageReadError, read_rgb
from viewsynth.parallel import thread_map
from viewsynth.video import VideoError, read_video_frame

VIDEO_SUFFIXES = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v"}
MIN_CAMERAS = 3


def collect_inputs(folder: Path, frame: int | None, time_s: float | None) -> dict[str, tuple[np.ndarray, dict]]:
    """Camera id -> (RGB image, evidence) from a folder of photos or videos."""
    if not folder.is_dir():
        raise UserError(f"input {folder} is not a folder (give a folder of photos or of videos)")
    files = sorted(f for f in folder.iterdir() if f.is_file())
    photos = [f for f in files if f.suffix.lower() in IMAGE_SUFFIXES]
    videos = [f for f in files if f.suffix.lower() in VIDEO_SUFFIXES]
    out: dict[str, tuple[np.ndarray, dict]] = {}
    bad = []

    # decoding releases the GIL: the files are read a few at a time
    def read_video(v: Path):
        try:
            img, index = read_video_frame(v, frame_index=frame, time_s=time_s)
        except VideoError as exc:  # one bad video among several: the others go on (MIN_CAMERAS)
            return None, f"{v.name} ({exc})"
        return (img, {"source": f"video:{v.name}", "video_frame": index}), None

    def read_photo(p: Path):
        try:
            return (read_rgb(p), {"source": f"file:{p.name}"}), None  # honours the EXIF orientation
        except ImageReadError:
            return None, p.name

    use, read = (videos, read_video) if videos and not photos else (photos, read_photo)
    for f, (got, why) in zip(use, thread_map(read, use)):
        if got is None:
            bad.append(why)
        else:
            out[sanitize_id(f.stem, "cam")] = got
    if bad:
        print(f"freezeframe process: skipped unreadable inputs: {', '.join(bad)}", flush=True)
    if len(out) < MIN_CAMERAS:
        raise UserError(f"{folder} holds {len(out)} usable photos or videos; bullet time needs at least "
                        f"{MIN_CAMERAS} views of the subject from different places")
    return out


def stage_shot(shot: ShotDir, inputs: dict[str, tuple[np.ndarray, dict]], max_width: int) -> None:
    """Write ``frames/`` and ``shot.json`` as the host would."""
    now = time.time_ns()
    frames = {}
    for cam, (img, ev) in inputs.items():
        jpeg, size_wh, scale = encode_jpeg(img, 95, max_width)
        frames[cam] = (jpeg, {"image_size_wh": list(size_wh), "focal_px_guess": 0.0, "capture_at_ns": now,
                              "original_size_wh": [img.shape[1], img.shape[0]], "scale": scale, **ev})
    shot.stage(frames, shot_info={"shot": shot.shot, "status": "ready", "expected": sorted(inputs),
                                  "delivered": sorted(inputs), "missing": [], "offline": True,
                                  "trigger": {"triggered_ns": now, "capture_at_ns": now}})


def pick_segmenter(kind: str | None, model: str | None):
    from viewsynth.segment import ModelError, installed_person_model, make_segmenter

    if kind is None:
        kind = "onnx" if model else (installed_person_model() or "geometry")
        why = {"person": "the selfie model with the full-body model's parts that touch it (both installed)",
               "pose": "the full-body person model (installed)", "selfie": "the person model (installed)",
               "onnx": "your ONNX model",
               "geometry": "GrabCut seeded by the point cloud (no person model installed: run `freezeframe models install`)"}
        print(f"segmenter: {kind}: {why[kind]}", flush=True)
    try:
        return make_segmenter(kind, model)
    except ModelError as exc:
        raise UserError(str(exc)) from None


@dataclass(frozen=True, kw_only=True)
class ProcessConfig:
    """``freezeframe process``."""

    input: str  # a folder of photos of one instant, or of synchronised videos
    calib: str | None = None  # calibration.json, Middlebury *_par.txt or Qualisys .qca.txt
    frame: int | None = None  # videos: the frame index (default 0)
    time_s: float | None = None  # videos: the time in seconds
    segmenter: str | None = None  # selfie | geometry | onnx; None = selfie when installed, else geometry
    seg_model: str | None = None
    max_width: int = 800  # downscale wider images to this width (0 = never)
    duration_s: float = 4.0
    proxies: str = "depth"  # depth | cylinder (alias geometry) | masks | auto (= depth)
    fps: float = 30.0
    name: str | None = None  # the shot id; None = the input folder's name + time
    data: str = DEFAULT_DATA
    rerun: tuple[str, ...] = ("off",)


def main(args: ProcessConfig) -> int:
    from nodes.renderer import RerunRenderLog
    from pipeline.geometry import process_shot
    from pipeline.render import PROXY_ALIASES, render_shot, start_depth, texture_arrays, warm_render_imports
    from pipeline.texture import NeighbourMasks, finish_textures, segment_camera
    from viewsynth.camera import CalibrationError
    from viewsynth.importers import load_calibration
    from viewsynth.sfm import SfMError
    from viewsynth.textures import as_stored

    t_start = time.perf_counter()
    folder = Path(args.input)
    threading.Thread(target=warm_render_imports, name="imports", daemon=True).start()  # while the inputs decode
    with ThreadPoolExecutor(1, thread_name_prefix="segmenter") as pool:
        segmenter_loading = pool.submit(pick_segmenter, args.segmenter, args.seg_model)  # the model loads meanwhile
        inputs = collect_inputs(folder, args.frame, args.time_s)
        segmenter = segmenter_loading.result()
    shot = sanitize_id(args.name or f"{folder.name}-{dt.datetime.now().strftime('%Y%m%d-%H%M%S')}", "shot")
    folder = ShotDir.of(Path(args.data).resolve(), shot)
    shot_dir = folder.root
    print(f"shot {shot}: {len(inputs)} cameras ({', '.join(sorted(inputs))}) -> {shot_dir}", flush=True)
    stage_shot(folder, inputs, args.max_width)
    calibration = None
    if args.calib:
        try:
            calibration = load_calibration(args.calib)
        except CalibrationError as exc:
            raise UserError(str(exc)) from None
        unknown = sorted(set(inputs) - set(calibration))
        if unknown:
            raise UserError(f"the calibration {args.calib} has no camera named {', '.join(unknown)} "
                            f"(it has {', '.join(sorted(calibration))}); name the files after its cameras")
    rec = open_rerun_stream(*parse_rerun_option(args.rerun), f"process-{shot}")
    print("geometry: " + ("known calibration, triangulating" if calibration else "structure from motion"), flush=True)
    try:
        # A person model also gives silhouettes: the geometry uses them (visual hull) to place the
        # subject's cylinder, which sparse feature points alone do badly on wide-baseline rigs.
        geometry = process_shot(shot_dir, calibration=calibration,
                                segmenter=None if segmenter.name == "geometry" else segmenter)
    except (SfMError, CalibrationError, ValueError) as exc:
        raise UserError(f"shot {shot}: geometry failed: {exc}", 1) from None
    if geometry.dropped:
        print(f"geometry: cameras not registered, left out: {', '.join(geometry.dropped)}", flush=True)
    texture_seconds = {}
    masks = NeighbourMasks()
    proxies = args.proxies
    with tqdm(total=len(geometry.order), desc="segmentation", unit="camera") as bar:
        def segment(cam: str):  # two cameras at a time: the model's post-processing is OpenCV and numpy
            s = segment_camera(shot_dir, cam, geometry, segmenter, masks=masks)
            bar.update()
            return s

        segmented = thread_map(segment, geometry.order, threads=2)
    with ThreadPoolExecutor(1, thread_name_prefix="depth") as pool:
        # the hull needs the masks, not the backgrounds: it is carved while they are inpainted
        depth = (start_depth(pool, shot_dir, geometry, {s.cam: (s.image, s.alpha_u8) for s in segmented})
                 if PROXY_ALIASES.get(proxies, proxies) in ("depth", "auto") else None)
        textures = {}  # handed to the renderer as it would read them back from their files
        for s in tqdm(segmented, desc="textures", unit="camera"):
            out = finish_textures(shot_dir, s, segmenter, masks=masks)
            texture_seconds[s.cam] = out["stages_s"]
            textures[s.cam] = texture_arrays(as_stored(out["textures"], out["encoded"]))
        # Depth on a ring of few cameras (Pose2Sim, 90 degrees apart) draws over the room built from
        # the masks: one background plane per camera leaves most of an in-between view empty.
        print(f"rendering with {proxies} proxies ({geometry.layout} rig)", flush=True)
        bar = tqdm(desc="rendering", unit="frame")
        result = render_shot(shot_dir, geometry, fps=args.fps, duration_s=args.duration_s, proxies=proxies,
                             observer=RerunRenderLog(rec) if rec is not None else None, depth=depth, textures=textures,
                             progress=lambda done, total: (setattr(bar, "total", total), bar.update(done - bar.n)))
        bar.close()
    if result["proxies"] != PROXY_ALIASES.get(proxies, proxies) and proxies != "auto":
        print(f"rendered with {result['proxies']} proxies instead: {result['depth'].get('error')}", flush=True)
    for issue in (result.get("depth") or {}).get("issues", []):
        print(f"depth: camera {issue['camera']} left out ({issue['reason']}): {issue['detail']}", flush=True)
    if result.get("subject_check"):
        print(subject_check_line(result["subject_check"]), flush=True)
    report = write_report(shot_dir, texture_seconds=texture_seconds, render=result,
                          total_s=time.perf_counter() - t_start)
    print(format_stages(report), flush=True)
    print(f"video: {result['video']}", flush=True)
    return 0


def subject_check_line(check: dict) -> str:
    """One line on the render's ``subject_check``: parts per frame and the area against the cameras'."""
    worst = check["worst_frame"] or {}
    lo, hi = check["bounds"]
    return (f"subject: {check['frames'] - len(check['frames_not_one_part'])}/{check['frames']} frames one region "
            f"(at most {check['max_parts']}); area {check['min_area_ratio']}-{check['max_area_ratio']}x the "
            f"cameras' ({len(check['frames_outside_bounds'])} frames outside {lo}-{hi}x; worst frame "
            f"{worst.get('frame')}: {worst.get('area_ratio')}x, {worst.get('parts')} parts)")
