"""``freezeframe stereo``: two-view novel view synthesis from a stereo pair.

A thin shell around ``viewsynth.stereo``: read files, check
them, call the pure functions, write the outputs atomically, optionally log to Rerun.
Rerun is imported only when ``--rerun`` asks for it.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nodes.errors import UserError
from nodes.runtime import open_rerun_stream, parse_rerun_option
from viewsynth import imageio, stereo
from viewsynth.camera import CalibrationError, CameraModel, write_atomic
from viewsynth.importers import load_calibration
from viewsynth.scene import write_ply

log = logging.getLogger("freezeframe.stereo")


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


@dataclass(frozen=True, kw_only=True)
class StereoConfig:
    """``freezeframe stereo`` (field names are the CLI's dests).

    Attributes:
        left, right: image files.
        out: output folder.
        calib: calibration file (``calibration.json``, ``*_par.txt``, ``.qca.txt``) or ``None``.
        rectified: the pair is already rectified (``focal``, ``baseline`` given, ``calib`` None).
        left_cam, right_cam: camera names in the calibration (default ``left``/``right``).
        focal, baseline: for an already rectified pair: focal length in pixels, baseline in the
            units of the pose's translation; the principal point is the image centre.
        pose: ``(rx, ry, rz, tx, ty, tz)``: the new camera's pose in the left camera's frame
            (``x_left = R x_new + t``; t = the new camera's centre, the baseline's units), or
            ``None`` with ``to_right``.
        to_right: render the right camera (the pose is the baseline itself).
        inpaint: ``"telea"`` or ``"ns"``.
        max_disparity: largest disparity in pixels; ``None`` = estimated from the pair.
        block_size: SGBM window, pixels (odd).
        points: ``"measured"`` or ``"all"`` (see ``synthesize``).
        rerun: ``off | save PATH | connect [URL] | spawn``.
    """

    left: Path
    right: Path
    out: Path
    calib: Path | None = None
    rectified: bool = False
    left_cam: str | None = None
    right_cam: str | None = None
    focal: float | None = None
    baseline: float | None = None
    pose: tuple[float, ...] | None = None
    to_right: bool = False
    inpaint: str = "telea"
    max_disparity: int | None = None
    block_size: int = 5
    points: str = "measured"
    rerun: tuple[str, ...] = ("off",)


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
    if cfg.focal is None or cfg.baseline is None:
        raise UserError("give --calib FILE, or --rectified --focal F --baseline B")
    if not (cfg.focal > 0 and cfg.baseline > 0):
        raise UserError(f"--focal and --baseline must be positive, got {cfg.focal} and {cfg.baseline}")
    K = np.array([[cfg.focal, 0, (w - 1) / 2.0], [0, cfg.focal, (h - 1) / 2.0], [0, 0, 1]])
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


def main(cfg: StereoConfig) -> int:
    """``freezeframe stereo``: check the options, run, print what was written."""
    if cfg.rectified and (cfg.focal is None or cfg.baseline is None):
        raise UserError("--rectified needs --focal F (pixels) and --baseline B")
    if cfg.block_size < 1 or cfg.block_size % 2 == 0:
        raise UserError(f"--block-size must be a positive odd number, got {cfg.block_size}")
    summary = run_stereo(cfg)
    print(f"wrote {cfg.out}/novel.png, mask.png, disparity.npy, disparity.png, points.ply "
          f"(disparity {summary['disparity_range_px'][0]}..{summary['disparity_range_px'][1]} px, "
          f"holes {summary['holes_pct']:.1f} %, {summary['seconds']:.1f} s)")
    return 0


def run_stereo(cfg: StereoConfig) -> dict:
    """``freezeframe stereo``: read, rectify, synthesize, write ``novel.png``, ``mask.png``,
    ``disparity.npy``, ``disparity.png``, ``points.ply`` and ``stereo.json`` under ``cfg.out``."""
    t_start = time.perf_counter()
    left, right = imageio.read_rgb(cfg.left, error=UserError), imageio.read_rgb(cfg.right, error=UserError)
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
    drange = disparity_range_for(geo["left"], geo["right"], cfg.max_disparity)
    log.info("disparity range %d..%d px", drange.min_px, drange.max_px)
    res = synthesize(geo["left"], geo["right"], geo, R_ln, t_ln, K_novel, drange, cfg.inpaint,
                     cfg.block_size, dist_novel, cfg.points)
    view = res["view"]
    out = Path(cfg.out)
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
    rec = open_rerun(*parse_rerun(cfg.rerun))
    if rec is not None:
        log_to_rerun(rec, geo["left"], geo["right"], stereo.disparity_preview(res["disp_left"], drange), view.image,
                     view.holes, res["points"], res["colors"])
        rec.disconnect()
    return summary
