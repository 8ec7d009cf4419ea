"""``freezeframe calibrate``: chessboard calibration, mono or stereo from ``left*``/``right*`` pairs.

A thin shell around ``viewsynth.chessboard``: read the images, find the boards, calibrate, write
``calibration.json`` and ``calibration_report.json`` atomically.
"""

from __future__ import annotations

import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from nodes.errors import UserError
from viewsynth import chessboard
from viewsynth.camera import save_calibration, write_atomic

log = logging.getLogger("freezeframe.calibrate")

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"}


@dataclass(frozen=True, kw_only=True)
class CalibrateConfig:
    """``freezeframe calibrate``."""

    folder: Path  # chessboard images
    out: Path  # output folder
    board: tuple[int, int] = (9, 6)  # inner corners (cols, rows)
    square: float = 0.025  # square size, metres
    name: str | None = None  # camera name for a mono calibration; None = the images' prefix
    json: bool = False  # print the report as JSON


def main(config: CalibrateConfig) -> int:
    """Calibrate, write the files, print the report."""
    if not config.square > 0:
        raise UserError(f"--square must be positive (metres), got {config.square}")
    report = calibrate(config.folder, config.board, config.square, config.out, name=config.name)
    if config.json:
        print(json.dumps(report, indent=2))
    else:
        print_calibration(report)
        print(f"wrote {Path(config.out) / 'calibration.json'}")
    return 0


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
