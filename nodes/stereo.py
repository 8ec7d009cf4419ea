"""Two-view commands: ``calibrate``, ``stereo`` and ``bench stereo``.

Thin shells around ``viewsynth.chessboard`` and ``viewsynth.stereo``: read files, check
them, call the pure functions, write the outputs atomically, optionally log to Rerun.
Rerun is imported only when ``--rerun`` asks for it.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from nodes.errors import UserError
from nodes.runtime import open_rerun_stream, parse_rerun_option
from viewsynth import chessboard, imageio, stereo
from viewsynth.camera import CalibrationError, CameraModel, save_calibration, write_atomic
from viewsynth.importers import load_calibration
from viewsynth.metrics import psnr, ssim
from viewsynth.scene import write_ply

log = logging.getLogger("freezeframe.stereo")

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}
DEFAULT_DATA_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data"

#: The benchmark's scenes: (left, right, ground truth or None, ground-truth scale).
BENCH_SCENES = {
    "tsukuba": ("stereo/tsukuba/im3.png", "stereo/tsukuba/im4.png", "stereo/tsukuba/disp3.pgm", 16.0),
    "venus": ("stereo/venus/im2.png", "stereo/venus/im6.png", "stereo/venus/disp2.pgm", 8.0),
    "aloe": ("stereo/aloe/aloeL.jpg", "stereo/aloe/aloeR.jpg", "stereo/aloe/aloeGT.png", 1.0),
}


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an image as RGB; a missing or unreadable file is a ``UserError`` naming it."""
    try:
        return imageio.read_rgb(path)
    except imageio.ImageReadError as exc:
        raise UserError(str(exc)) from None


def parse_rerun(values: list[str] | None) -> tuple[str, str | None]:
    """``--rerun off | save PATH | connect [URL] | spawn`` -> (mode, argument)."""
    try:
        return parse_rerun_option(values or ["off"])
    except ValueError as exc:
        raise UserError(str(exc)) from None


def open_rerun(mode: str, path: str | None, recording_id: str = "freezeframe-stereo"):
    """A Rerun recording stream (``None`` when ``mode`` is ``off``)."""
    return open_rerun_stream(mode, path, recording_id)


def log_to_rerun(rec, left: np.ndarray, right: np.ndarray, disparity_rgb: np.ndarray, novel: np.ndarray,
                 holes: np.ndarray, points: np.ndarray, colors: np.ndarray) -> None:
    """``stereo/{left,right,disparity,novel,mask,points}``, all static."""
    import rerun as rr

    for path, img in (("stereo/left", left), ("stereo/right", right), ("stereo/disparity", disparity_rgb),
                      ("stereo/novel", novel), ("stereo/mask", holes)):
        rec.log(path, rr.Image(img), static=True)
    rec.log("stereo/points", rr.Points3D(points, colors=colors), static=True)
    rec.flush()


# ---------------------------------------------------------------------------------------------
# calibrate
# ---------------------------------------------------------------------------------------------


def _list_images(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _detect(folder: Path, names: list[str], board: tuple[int, int]
            ) -> tuple[dict[str, np.ndarray], tuple[int, int], list[str]]:
    """Corners per image name; the common size; the names where the board was not found."""
    corners, missing, size = {}, [], None
    for name in names:
        img = cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE)
        if img is None:
            log.warning("%s: not readable as an image, skipped", name)
            missing.append(name)
            continue
        wh = (img.shape[1], img.shape[0])
        if size is None:
            size = wh
        elif wh != size:
            raise UserError(f"{folder / name} is {wh[0]}x{wh[1]} but the other images are {size[0]}x{size[1]}; "
                            "calibrate one camera size at a time")
        c = chessboard.find_corners(img, board)
        if c is None:
            log.warning("%s: no %dx%d chessboard found, skipped", name, *board)
            missing.append(name)
        else:
            corners[name] = c
    return corners, size, missing


def calibrate(folder: str | Path, board: tuple[int, int], square_m: float, out_dir: str | Path,
              name: str | None = None) -> dict:
    """Calibrate from a folder of chessboard images; write ``out_dir/calibration.json``.

    Stereo when the folder holds ``left*`` and ``right*`` images paired by number (cameras
    ``left`` and ``right``, world = the left camera), mono otherwise (one camera, named
    ``name`` or after the images' common prefix). Also writes ``calibration_report.json``
    (RMS, per-view errors, skipped images).

    Returns:
        The report dict.
    """
    folder, out_dir = Path(folder), Path(out_dir)
    if not folder.is_dir():
        raise UserError(f"calibration folder {folder} does not exist")
    names = _list_images(folder)
    if not names:
        raise UserError(f"{folder} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
    pairs, lonely_l, lonely_r = chessboard.pair_by_number(names)
    report: dict = {"board_cols_rows": list(board), "square_m": square_m}
    if pairs:
        stereo_names = {n for pair in pairs for n in pair} | set(lonely_l) | set(lonely_r)
        corners, size, missing = _detect(folder, [n for n in names if n in stereo_names], board)
        left_names = [n for n in [p[0] for p in pairs] + lonely_l if n in corners]
        right_names = [n for n in [p[1] for p in pairs] + lonely_r if n in corners]
        both = [(a, b) for a, b in pairs if a in corners and b in corners]
        if len(both) < 3:
            raise UserError(f"the board ({board[0]}x{board[1]} inner corners) was found in only {len(both)} pairs in "
                            f"{folder}; need 3 or more (check --board)")
        try:
            mono_l = chessboard.calibrate_mono([corners[n] for n in left_names], size, board, square_m)
            mono_r = chessboard.calibrate_mono([corners[n] for n in right_names], size, board, square_m)
            st = chessboard.calibrate_stereo([corners[a] for a, _ in both], [corners[b] for _, b in both], size, board,
                                             square_m, mono_l, mono_r)
        except (cv2.error, ValueError) as exc:
            raise UserError(f"calibration failed: {exc}") from exc
        cameras = st.cameras("left", "right")
        report.update({
            "mode": "stereo", "image_size_wh": list(size), "skipped": missing,
            "unpaired": lonely_l + lonely_r,
            "stereo_rms_px": st.rms_px, "baseline_m": st.baseline,
            "cameras": {
                "left": _mono_report(mono_l, left_names),
                "right": _mono_report(mono_r, right_names),
            },
            "pairs": [{"left": a, "right": b, "rms_px": [float(e[0]), float(e[1])]}
                      for (a, b), e in zip(both, st.per_view_rms_px)],
        })
    else:
        corners, size, missing = _detect(folder, names, board)
        used = [n for n in names if n in corners]
        if len(used) < 3:
            raise UserError(f"the board ({board[0]}x{board[1]} inner corners) was found in only {len(used)} images in "
                            f"{folder}; need 3 or more (check --board)")
        cam_name = name or _common_prefix(used)
        if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", cam_name):
            raise UserError(f"camera name {cam_name!r} must match [A-Za-z0-9_-]{{1,64}}")
        try:
            mono = chessboard.calibrate_mono([corners[n] for n in used], size, board, square_m)
        except (cv2.error, ValueError) as exc:
            raise UserError(f"calibration failed: {exc}") from exc
        cameras = {cam_name: mono.camera(cam_name)}
        report.update({"mode": "mono", "image_size_wh": list(size), "skipped": missing,
                       "cameras": {cam_name: _mono_report(mono, used)}})
    save_calibration(out_dir / "calibration.json", cameras, units="m")
    write_atomic(out_dir / "calibration_report.json", json.dumps(report, indent=2).encode())
    return report


def _mono_report(m: chessboard.MonoCalibration, names: list[str]) -> dict:
    return {
        "fx": float(m.K[0, 0]), "fy": float(m.K[1, 1]), "cx": float(m.K[0, 2]), "cy": float(m.K[1, 2]),
        "dist": [float(v) for v in m.dist], "rms_px": m.rms_px,
        "views": {n: float(e) for n, e in zip(names, m.per_view_rms_px)},
    }


def _common_prefix(names: list[str]) -> str:
    prefix = re.sub(r"[^A-Za-z0-9_-]", "", re.sub(r"\d+$", "", os.path.commonprefix([Path(n).stem for n in names])))
    return prefix[:64] or "cam"


def print_calibration(report: dict) -> None:
    for cam, c in report["cameras"].items():
        print(f"{cam}: fx {c['fx']:.2f} fy {c['fy']:.2f} cx {c['cx']:.2f} cy {c['cy']:.2f} RMS {c['rms_px']:.3f} px "
              f"({len(c['views'])} views)")
        for view, e in c["views"].items():
            print(f"  {view}: {e:.3f} px")
    if report["mode"] == "stereo":
        print(f"stereo RMS {report['stereo_rms_px']:.3f} px, baseline {report['baseline_m']:.4f} m")
    for name in report["skipped"]:
        print(f"skipped (no board found): {name}")


# ---------------------------------------------------------------------------------------------
# stereo
# ---------------------------------------------------------------------------------------------


@dataclass
class StereoConfig:
    """What ``freezeframe stereo`` does.

    Attributes:
        left, right: image files.
        out_dir: output folder.
        calib: calibration file (``calibration.json``, ``*_par.txt``, ``.qca.txt``) or ``None``.
        left_cam, right_cam: camera names in the calibration (default ``left``/``right``).
        focal_px, baseline: for an already rectified pair (``calib`` is ``None``); the
            principal point is the image centre.
        pose: ``(rx, ry, rz, tx, ty, tz)``: the new camera's pose in the left camera's frame
            (``x_left = R x_new + t``; t = the new camera's centre, the baseline's units), or
            ``None`` with ``to_right``.
        to_right: render the right camera (the pose is the baseline itself).
        inpaint: ``"telea"`` or ``"ns"``.
        max_disparity_px: ``None`` = estimated from the pair.
        block_size: SGBM window, pixels.
        points: ``"measured"`` or ``"all"`` (see ``synthesize``).
        rerun: ``(mode, path)`` from ``parse_rerun``.
    """

    left: Path
    right: Path
    out_dir: Path
    calib: Path | None = None
    left_cam: str | None = None
    right_cam: str | None = None
    focal_px: float | None = None
    baseline: float | None = None
    pose: tuple[float, ...] | None = None
    to_right: bool = False
    inpaint: str = "telea"
    max_disparity_px: int | None = None
    block_size: int = 5
    points: str = "measured"
    rerun: tuple[str, str | None] = ("off", None)


def _pick_camera(cams: dict[str, CameraModel], wanted: str | None, default: str, calib: Path) -> CameraModel:
    name = wanted or default
    if name not in cams:
        raise UserError(f"calibration {calib} has no camera {name!r} (it has {', '.join(sorted(cams))}); "
                        f"choose with --left/--right")
    return cams[name]


def _fit_camera(cam: CameraModel, size_wh: tuple[int, int], image: Path) -> CameraModel:
    if tuple(cam.image_size_wh) == tuple(size_wh):
        return cam
    sx, sy = size_wh[0] / cam.image_size_wh[0], size_wh[1] / cam.image_size_wh[1]
    if abs(sx - sy) > 0.01 * max(sx, sy):
        raise UserError(f"{image} is {size_wh[0]}x{size_wh[1]} but camera {cam.name!r} was calibrated at "
                        f"{cam.image_size_wh[0]}x{cam.image_size_wh[1]} (another aspect ratio)")
    return cam.scaled(sx, sy)


def prepare_pair(cfg: StereoConfig, left: np.ndarray, right: np.ndarray) -> dict:
    """Rectify (when calibrated) and return the rectified geometry.

    Returns:
        dict with ``left``, ``right`` (rectified RGB), ``K_rect``, ``baseline``,
        ``R_rect_from_left`` (3, 3), ``K_novel_left``, ``K_novel_right``, ``dist_novel_*``,
        ``left_from_right`` (R, t of the right camera in the left frame), ``units``.
    """
    h, w = left.shape[:2]
    if cfg.calib is not None:
        try:
            cams = load_calibration(cfg.calib)
        except CalibrationError as exc:
            raise UserError(f"cannot use calibration {cfg.calib}: {exc}; give a calibration.json written by "
                            "'freezeframe calibrate' (or --rectified --focal F --baseline B)") from exc
        cl = _fit_camera(_pick_camera(cams, cfg.left_cam, "left", cfg.calib), (w, h), cfg.left)
        cr = _fit_camera(_pick_camera(cams, cfg.right_cam, "right", cfg.calib), (w, h), cfg.right)
        R_rl = cr.R @ cl.R.T
        t_rl = cr.t - R_rl @ cl.t
        try:
            rect = stereo.stereo_rectification(cl.K, cl.dist, cr.K, cr.dist, R_rl, t_rl, (w, h))
        except ValueError as exc:
            raise UserError(f"{cfg.calib}: {exc}") from exc
        return {
            "left": stereo.remap(left, rect.maps_left), "right": stereo.remap(right, rect.maps_right),
            "K_rect": rect.K_rect, "baseline": rect.baseline,
            "R_rect_from_left": rect.R_rect_from_left,
            "K_novel_left": cl.K, "K_novel_right": cr.K, "left_from_right": stereo.invert_pose(R_rl, t_rl),
            "dist_novel_left": cl.dist, "dist_novel_right": cr.dist, "valid_left": rect.valid_left,
        }
    if cfg.focal_px is None or cfg.baseline is None:
        raise UserError("give --calib FILE, or --rectified --focal F --baseline B")
    if not (cfg.focal_px > 0 and cfg.baseline > 0):
        raise UserError(f"--focal and --baseline must be positive, got {cfg.focal_px} and {cfg.baseline}")
    K = np.array([[cfg.focal_px, 0, (w - 1) / 2.0], [0, cfg.focal_px, (h - 1) / 2.0], [0, 0, 1]])
    return {
        "left": left, "right": right, "K_rect": K, "baseline": float(cfg.baseline),
        "R_rect_from_left": np.eye(3), "K_novel_left": K, "K_novel_right": K,
        "left_from_right": (np.eye(3), np.array([cfg.baseline, 0.0, 0.0])),
    }


def disparity_range_for(left: np.ndarray, right: np.ndarray, max_disparity_px: int | None) -> stereo.DisparityRange:
    if max_disparity_px is not None:
        try:
            return stereo.range_from_max(max_disparity_px)
        except ValueError as exc:
            raise UserError(f"--max-disparity: {exc}") from exc
    try:
        return stereo.estimate_disparity_range(left, right)
    except ValueError as exc:
        raise UserError(f"cannot estimate the disparity range: {exc}") from exc


def synthesize(left_rect: np.ndarray, right_rect: np.ndarray, geo: dict, R_left_from_new: np.ndarray,
               t_left_from_new: np.ndarray, K_novel: np.ndarray, drange: stereo.DisparityRange,
               inpaint_method: str = "telea", block_size: int = 5, dist_novel: np.ndarray | None = None,
               points: str = "measured") -> dict:
    """Disparity + point cloud + novel view of a rectified pair (pure, no files).

    With ``dist_novel`` (non-zero), the view is rendered on a pinhole canvas that covers the
    distorted camera's field of view, then resampled through that lens (so it lines up with
    a real photo of that camera). ``points``: ``"measured"`` builds the view from the pixels
    SGBM matched (the rest are holes, inpainted), ``"all"`` from the dense, filled disparity
    (fewer holes on textureless or repetitive surfaces, more wrong colours at thin objects).

    Returns:
        dict with ``disp_left``, ``disp_right`` (H, W) float32 dense disparities (rectified),
        ``view`` (NovelView), ``points`` (N, 3) in the left camera's frame (from the dense
        left disparity), ``colors`` (N, 3) uint8.
    """
    h, w = left_rect.shape[:2]
    K, B = geo["K_rect"], geo["baseline"]
    disp = stereo.compute_disparity(left_rect, right_rect, drange, block_size=block_size)
    valid = geo.get("valid_left")
    R_rl = geo["R_rect_from_left"]
    # Novel camera relative to the rectified left (the source): x_rect = R_rl x_left
    # = R_rl (R_ln x_new + t_ln)  ->  rect_from_new = (R_rl R_ln, R_rl t_ln).
    R_new_from_src, t_new_from_src = stereo.invert_pose(R_rl @ R_left_from_new, R_rl @ t_left_from_new)
    distorted = dist_novel is not None and np.any(np.asarray(dist_novel) != 0)
    K_render, size_render, maps = K_novel, (w, h), None
    if distorted:
        lens_maps = stereo.distortion_maps(K_novel, dist_novel, (w, h))
        K_render, size_render, maps = stereo.pinhole_canvas(K_novel, lens_maps)
    if points not in ("measured", "all"):
        raise ValueError(f"points must be 'measured' or 'all', got {points!r}")
    chosen = disp.left_measured if points == "measured" else disp.left
    point_disp = chosen if valid is None else np.where(valid, chosen, np.nan)
    view = stereo.render_novel_view(left_rect, disp.left, K, B, R_new_from_src, t_new_from_src, K_render,
                                    size_render, disp_points=point_disp,
                                    inpaint_method=None if distorted else inpaint_method, valid_src=valid)
    if distorted:
        view = stereo.distort_view(view, maps, inpaint_method)
    disp_left = disp.left
    disp_points = disp_left if valid is None else np.where(valid, disp_left, np.nan)
    pts, cols = stereo.disparity_to_points(disp_points, K, B, left_rect)
    return {"disp_left": disp_left, "disp_right": disp.right, "view": view,
            "points": stereo.rigid_transform(pts, R_rl.T, np.zeros(3)), "colors": cols}


def run_stereo(cfg: StereoConfig) -> dict:
    """``freezeframe stereo``: read, rectify, synthesize, write ``novel.png``, ``mask.png``,
    ``disparity.npy``, ``disparity.png``, ``points.ply`` and ``stereo.json`` under ``cfg.out_dir``."""
    t_start = time.perf_counter()
    left, right = read_rgb(cfg.left), read_rgb(cfg.right)
    if left.shape != right.shape:
        raise UserError(f"{cfg.left} is {left.shape[1]}x{left.shape[0]} but {cfg.right} is "
                        f"{right.shape[1]}x{right.shape[0]}; a stereo pair needs images of the same size")
    if cfg.inpaint not in ("telea", "ns"):
        raise UserError(f"--inpaint must be telea or ns, got {cfg.inpaint!r}")
    if cfg.points not in ("measured", "all"):
        raise UserError(f"--points must be measured or all, got {cfg.points!r}")
    geo = prepare_pair(cfg, left, right)
    if cfg.to_right:
        R_ln, t_ln = geo["left_from_right"]
        K_novel, dist_novel = geo["K_novel_right"], geo.get("dist_novel_right")
    elif cfg.pose is not None:
        try:
            R_ln, t_ln = stereo.pose_from_vector(np.array(cfg.pose))
        except ValueError as exc:
            raise UserError(f"--pose: {exc}") from exc
        K_novel, dist_novel = geo["K_novel_left"], geo.get("dist_novel_left")
    else:
        raise UserError("give --pose rx,ry,rz,tx,ty,tz or --to-right")
    drange = disparity_range_for(geo["left"], geo["right"], cfg.max_disparity_px)
    log.info("disparity range %d..%d px", drange.min_px, drange.max_px)
    res = synthesize(geo["left"], geo["right"], geo, R_ln, t_ln, K_novel, drange, cfg.inpaint,
                     cfg.block_size, dist_novel, cfg.points)
    view = res["view"]
    out = Path(cfg.out_dir)
    imageio.write_image(out / "novel.png", view.image)
    imageio.write_image(out / "mask.png", view.holes)
    imageio.write_npy(out / "disparity.npy", res["disp_left"].astype(np.float32))
    imageio.write_image(out / "disparity.png", stereo.disparity_preview(res["disp_left"], drange))
    write_ply(out / "points.ply", res["points"], res["colors"])
    summary = {
        "left": str(cfg.left), "right": str(cfg.right), "rectified_by": "calibration" if cfg.calib else "input",
        "disparity_range_px": [drange.min_px, drange.max_px], "baseline": geo["baseline"],
        "focal_px": float(geo["K_rect"][0, 0]),
        "pose_left_from_new": {"R": R_ln.tolist(), "t": np.asarray(t_ln).tolist()},
        "holes_pct": float(100.0 * np.mean(view.holes > 0)), "points": int(len(res["points"])),
        "inpaint": cfg.inpaint, "points_used": cfg.points, "seconds": time.perf_counter() - t_start,
    }
    write_atomic(out / "stereo.json", json.dumps(summary, indent=2).encode())
    rec = open_rerun(*cfg.rerun)
    if rec is not None:
        log_to_rerun(rec, geo["left"], geo["right"], stereo.disparity_preview(res["disp_left"], drange), view.image,
                     view.holes, res["points"], res["colors"])
        rec.disconnect()
    return summary


# ---------------------------------------------------------------------------------------------
# bench stereo
# ---------------------------------------------------------------------------------------------


def _nan_to_none(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def bench_scene(left: np.ndarray, right: np.ndarray, disp_true: np.ndarray | None, block_size: int = 5) -> dict:
    """Synthesize the right view of a rectified pair from the left colours; compare with the real one.

    The focal length and baseline cancel for ``--to-right`` on a rectified pair, so unit
    values are used. ``psnr_seen_db`` leaves out the right view's rightmost strip as wide as
    the largest ground-truth disparity (the largest estimated one when there is no truth).
    """
    h, w = left.shape[:2]
    K = np.array([[1.0, 0, (w - 1) / 2.0], [0, 1.0, (h - 1) / 2.0], [0, 0, 1]])
    geo = {"K_rect": K, "baseline": 1.0, "R_rect_from_left": np.eye(3)}
    R_ln, t_ln = np.eye(3), np.array([1.0, 0, 0])
    t0 = time.perf_counter()
    drange = disparity_range_for(left, right, None)
    res = synthesize(left, right, geo, R_ln, t_ln, K, drange, "telea", block_size)
    seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    raw = stereo.sgbm_disparity(left, right, drange, block_size=block_size, pad_left=False)
    base = stereo.forward_warp_baseline(left, raw, K, 1.0, np.eye(3), -t_ln, K, (w, h), "telea")
    base_seconds = time.perf_counter() - t0  # the range estimate is shared, counted above
    if disp_true is not None and (disp_true > 0).any():
        strip = int(math.ceil(float(disp_true.max())))
        bad1 = stereo.bad_pixel_rate(res["disp_left"], disp_true, 1.0)
        bad2 = stereo.bad_pixel_rate(res["disp_left"], disp_true, 2.0)
    else:
        strip = int(math.ceil(float(np.percentile(res["disp_left"], 99.9))))
        bad1 = bad2 = float("nan")
    seen = np.ones((h, w), bool)
    seen[:, max(0, w - strip):] = False
    novel = res["view"].image
    return {
        "psnr_db": psnr(novel, right), "psnr_seen_db": psnr(novel, right, seen), "ssim": ssim(novel, right),
        "bad1_pct": _nan_to_none(bad1), "bad2_pct": _nan_to_none(bad2), "seconds": seconds,
        "baseline": {"psnr_db": psnr(base.image, right), "psnr_seen_db": psnr(base.image, right, seen),
                     "ssim": ssim(base.image, right), "seconds": base_seconds},
        "disparity_range_px": [drange.min_px, drange.max_px], "seen_strip_px": strip,
        "holes_pct": float(100.0 * np.mean(res["view"].holes > 0)),
    }


def run_bench(data_dir: str | Path | None = None, scenes: list[str] | None = None) -> dict:
    """``freezeframe bench stereo``: every shared scene that is present, keyed by name."""
    data = Path(data_dir) if data_dir else DEFAULT_DATA_DIR
    results = {}
    for name in scenes or list(BENCH_SCENES):
        if name not in BENCH_SCENES:
            raise UserError(f"unknown scene {name!r}; known: {', '.join(BENCH_SCENES)}")
        l_rel, r_rel, gt_rel, scale = BENCH_SCENES[name]
        if not (data / l_rel).is_file() or not (data / r_rel).is_file():
            log.warning("scene %s: %s or %s missing under %s, skipped", name, l_rel, r_rel, data)
            continue
        left, right = read_rgb(data / l_rel), read_rgb(data / r_rel)
        gt = None
        if gt_rel and (data / gt_rel).is_file():
            raw = cv2.imread(str(data / gt_rel), cv2.IMREAD_UNCHANGED)
            if raw is not None:
                gt = raw.astype(np.float32) / scale
        results[name] = _finite_or_none(bench_scene(left, right, gt))
    if not results:
        raise UserError(f"no stereo scene found under {data}/stereo; give --data-dir")
    return results


def _finite_or_none(obj):
    """The same structure with NaN / inf floats as ``None`` (valid JSON)."""
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_none(v) for v in obj]
    if isinstance(obj, float):
        return _nan_to_none(obj)
    return obj


def print_bench(results: dict) -> None:
    def f(v, fmt=".2f"):
        return "-" if v is None else format(v, fmt)

    print(f"{'scene':10} {'PSNR':>7} {'seen':>7} {'SSIM':>6} {'bad1%':>6} {'bad2%':>6} {'s':>6} | "
          f"{'base PSNR':>9} {'seen':>7} {'SSIM':>6}")
    for name, r in results.items():
        b = r["baseline"]
        print(f"{name:10} {f(r['psnr_db']):>7} {f(r['psnr_seen_db']):>7} {f(r['ssim'], '.3f'):>6} "
              f"{f(r['bad1_pct'], '.1f'):>6} {f(r['bad2_pct'], '.1f'):>6} {f(r['seconds']):>6} | "
              f"{f(b['psnr_db']):>9} {f(b['psnr_seen_db']):>7} {f(b['ssim'], '.3f'):>6}")
