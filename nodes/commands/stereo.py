"""CLI for the two-view method: ``calibrate``, ``stereo`` and ``bench stereo``.

Only argparse here; each handler imports its module (OpenCV, scikit-image, ...) when it runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from nodes.commands import command


def _floats(n: int, what: str):
    def parse(text: str) -> tuple[float, ...]:
        try:
            vals = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers, got {text!r}") from None
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers, got {len(vals)}")
        return vals

    return parse


def _board(text: str) -> tuple[int, int]:
    from viewsynth.chessboard import parse_board

    try:
        return parse_board(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_rerun(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rerun", nargs="+", metavar="MODE", default=["off"],
                   help="Rerun logging: off (default), spawn (a viewer), or save PATH (an .rrd file)")


def register(sub, bench_sub) -> None:
    p = sub.add_parser("calibrate", help="chessboard calibration (mono, or stereo from left*/right* pairs)",
                       description="Calibrate one camera from chessboard images, or a stereo pair when the folder "
                                   "holds left<N> and right<N> images; writes OUT/calibration.json and "
                                   "OUT/calibration_report.json (per-view errors, skipped images).")
    p.add_argument("folder", type=Path, help="folder of chessboard images")
    p.add_argument("--board", type=_board, default=(9, 6), help="inner corners COLSxROWS (default 9x6)")
    p.add_argument("--square", type=float, default=0.025, help="square size in metres (default 0.025)")
    p.add_argument("--name", default=None, help="camera name for a mono calibration (default: the images' prefix)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=command("nodes.calibrate", "CalibrateConfig"))

    p = sub.add_parser("stereo",
                       help="two-view novel view synthesis (disparity, point cloud, reprojection, inpainting)",
                       description="Synthesize a new view from a stereo pair. Writes novel.png, mask.png (255 = hole), "
                                   "disparity.npy (float32 px, rectified left view), disparity.png, points.ply (left "
                                   "camera frame) and stereo.json. Give negative pose values as --pose=-0.1,...")
    p.add_argument("left", type=Path, help="left image")
    p.add_argument("right", type=Path, help="right image")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--calib", type=Path, help="calibration.json (or Middlebury *_par.txt / Qualisys .qca.txt)")
    src.add_argument("--rectified", action="store_true",
                     help="the pair is already rectified (give --focal, --baseline)")
    p.add_argument("--left", dest="left_cam", default=None, help="left camera name in --calib (default left)")
    p.add_argument("--right", dest="right_cam", default=None, help="right camera name in --calib (default right)")
    p.add_argument("--focal", type=float, help="focal length in pixels (--rectified)")
    p.add_argument("--baseline", type=float, help="baseline, in the units of the pose's translation (--rectified)")
    pose = p.add_mutually_exclusive_group(required=True)
    pose.add_argument("--pose", type=_floats(6, "--pose"), metavar="rx,ry,rz,tx,ty,tz",
                      help="the new camera's pose in the left camera's frame: rotation vector (radians) and its "
                           "centre (baseline units); 0,0,0,B,0,0 is the right camera of a rectified pair")
    pose.add_argument("--to-right", action="store_true", help="render the right camera (the pose is the baseline)")
    p.add_argument("--inpaint", choices=["telea", "ns"], default="telea", help="hole filling (default telea)")
    p.add_argument("--max-disparity", type=int, default=None, help="largest disparity in pixels (default: estimated)")
    p.add_argument("--block-size", type=int, default=5, help="SGBM window, odd pixels (default 5)")
    p.add_argument("--points", choices=["measured", "all"], default="measured",
                   help="build the view from the pixels SGBM matched (default; the rest is inpainted) or from "
                        "all pixels of the filled disparity (fewer holes on textureless or repetitive surfaces)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    _add_rerun(p)
    p.set_defaults(func=command("nodes.stereo", "StereoConfig"))

    p = bench_sub.add_parser("stereo", help="right view from the left colours on the shared Middlebury pairs")
    p.add_argument("--data-dir", type=Path, default=None, help="shared data folder (default ../shared/data)")
    p.add_argument("--scenes", default=None, help="comma-separated subset of tsukuba,venus,aloe")
    p.add_argument("--json", action="store_true", help="print one JSON object keyed by scene")
    p.set_defaults(func=command("bench.stereo", "BenchStereoConfig"))
