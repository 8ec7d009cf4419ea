"""CLI of the renderer: ``render <shot-dir>``, the ``renderer`` node, ``bench render``, ``bench quality``.

Only argparse here; each handler imports its module (OpenCV, SciPy, PyAV, ...) when it runs.
"""

from __future__ import annotations

import argparse

from nodes.commands import command
from nodes.commands.rig import add_subject_args
from pipeline.options import PROXIES, PROXIES_HELP, PROXY_ALIASES, PathOptions


ENGINES = ("auto", "gl", "cpu")  # viewsynth.gldepth.ENGINES (not imported here: it loads OpenCV)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, such as 800x600, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return w, h


def _time_slice(text: str) -> tuple[float, float]:
    try:
        t0, t1 = (float(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected T0:T1 in seconds from the trigger, such as -0.5:0.5, got {text!r}") from None
    return t0, t1


def add_path_args(p: argparse.ArgumentParser) -> None:
    """Options of the virtual camera path and the blending (shared by ``render`` and ``renderer``)."""
    g = p.add_argument_group("virtual camera path")
    g.add_argument("--fps", type=float, default=PathOptions.fps, help="video frame rate (default 30)")
    g.add_argument("--duration", type=float, default=PathOptions.duration, help="video length in seconds (default 4)")
    g.add_argument("--frames", type=int, default=None, help="number of virtual cameras (overrides --duration)")
    g.add_argument("--size", type=_size, default=None, help="output size WxH (default: the images' size)")
    g.add_argument("--orientation", choices=["gaussian", "look-at"], default=PathOptions.orientation,
                   help="Gaussian-weighted real rotations (paper) or aimed at the subject's centre")
    g.add_argument("--sigma", type=float, default=None,
                   help="Gaussian width for the orientations, world units (default: half the camera spacing)")
    g.add_argument("--loop", action="store_true", help="there and back")
    g.add_argument("--easing", choices=["none", "smoothstep", "sine"], default=PathOptions.easing, help="ease in and out")
    g.add_argument("--cameras", default=None, help="comma-separated cameras to fly through, in order (default: all)")
    g.add_argument("--ring-path", choices=["auto", "loop", "arc"], default=PathOptions.ring_path,
                   help="on a ring: full loop around the subject or an arc from the first to the last camera "
                        "(auto: loop unless --cameras is given)")
    g.add_argument("--blend", choices=["two", "nearest"], default=PathOptions.blend,
                   help="blend the two nearest cameras (default) or show the nearest only (paper)")
    g.add_argument("--no-colour-match", action="store_true", help="do not match colours across cameras")
    g.add_argument("--proxies", choices=[*PROXIES, *PROXY_ALIASES], default=PathOptions.proxies, help=PROXIES_HELP)
    g.add_argument("--fg-depth", choices=["cylinder", "points"], default=PathOptions.fg_depth,
                   help="foreground depth: the cylinder (paper) or, per frame, the plane of the foreground points "
                        "the two source cameras see where it is flat enough")
    g.add_argument("--crf", type=int, default=PathOptions.crf, help="x264 quality, lower is better (default 20)")


def add_variant_args(p: argparse.ArgumentParser) -> None:
    """The video's shareable variants beside --gif (pipeline.variants)."""
    p.add_argument("--webp", action="store_true", help="also write bullet_time.webp (animated WebP)")
    p.add_argument("--boomerang", action="store_true",
                   help="also write the boomerang (forth and back) of the video and of each animation asked")


def register(sub, bench_sub) -> None:
    from nodes.runtime import add_node_args, add_rerun_args

    p = sub.add_parser("render", help="render a shot folder's bullet-time video offline (bullet_time.mp4)",
                       description="Reads geometry.json and textures/ of a shot folder and writes bullet_time.mp4 "
                                   "(H.264, yuv420p).")
    p.add_argument("shot_dir", help="the shot folder")
    add_path_args(p)
    p.add_argument("--output", default=None, help="video path (default <shot-dir>/bullet_time.mp4)")
    p.add_argument("--gif", action="store_true", help="also write bullet_time.gif")
    add_variant_args(p)
    p.add_argument("--save-frames", default=None, metavar="DIR", help="also write the frames as PNG into DIR")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--engine", choices=ENGINES, default="auto",
                   help="what draws the depth proxies' subject: auto (OpenGL when a context can be created, "
                        "else the CPU; FREEZEFRAME_GL=0 forces the CPU), gl or cpu (the same image; docs/depth.md)")
    g = p.add_argument_group("clip shots (--capture clip; docs/clips.md)")
    g.add_argument("--at", dest="at_s", type=float, default=None, metavar="SECONDS",
                   help="render at this instant, seconds from the trigger (may be negative: --at=-0.4), into "
                        "at/<T>/ and bullet_time@<T>.mp4")
    g.add_argument("--at-ns", type=int, default=None, metavar="HOST_NS", help="render at this host time instead")
    g.add_argument("--time-slice", type=_time_slice, default=None, metavar="T0:T1",
                   help="the instant moves from T0 to T1 (seconds from the trigger) during the sweep")
    g.add_argument("--slice-keys", type=int, default=None, metavar="N",
                   help="the time slice's key instants, each staged, textured and given depth (default: one per "
                        "camera of the path; the frame count: every frame its own instant, a hull and textures each)")
    add_rerun_args(p)
    p.set_defaults(func=command("nodes.renderer", "RenderConfig", entry="render_main", errors=(
        "pipeline.render:RenderInputError", "pipeline.shotdir:StoreError", "viewsynth.path:PathError", "viewsynth.render:RenderError",
        "viewsynth.video:VideoError", "builtins:ValueError")))

    p = sub.add_parser("renderer", help="run the renderer node: render each shot once its geometry and textures are in")
    add_node_args(p)
    add_path_args(p)
    p.add_argument("--gif", action="store_true", help="also write bullet_time.gif")
    add_variant_args(p)
    p.add_argument("--wait-s", type=float, default=120.0,
                   help="after the geometry, wait this long for missing textures before rendering with what is in")
    p.set_defaults(func=command("nodes.renderer", "RendererConfig", errors=("nodes.runtime:NodeStartError",)))

    p = bench_sub.add_parser("render", help="renderer speed: frames per second at 800x600 without encoding, encode time")
    p.add_argument("--size", type=_size, default=(800, 600), help="frame size (default 800x600)")
    p.add_argument("--cameras", type=int, default=8, help="simulated cameras (default 8)")
    p.add_argument("--frames", type=int, default=120, help="virtual cameras rendered (default 120)")
    p.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1: one core)")
    p.add_argument("--exposure-spread", type=float, default=0.15,
                   help="for the colour-match check: per-camera exposure gains drawn in 1 +- this (default 0.15)")
    p.add_argument("--out", default=None, help="keep the simulated shot and videos in this folder")
    p.add_argument("--shot", default=None, metavar="DIR",
                   help="a shot folder (geometry.json, textures/; e.g. freezeframe process's) instead of the "
                        "simulated rig: copied, frames of its textures' size, the colour check on its own exposures")
    add_subject_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=command("bench.render", "BenchRenderConfig"))

    p = bench_sub.add_parser("quality", help="render a held-out view from the others; PSNR/SSIM/FLIP vs nearest photo",
                             description="Renders the view of one camera from the other cameras (its photo unused "
                                         "by every stage) and compares it with the truth and with the nearest photo. "
                                         "Without --dataset: the simulated person rig end to end (docs/quality.md).")
    p.add_argument("--dataset", default=None,
                   help="default: a new simulated rig; a shot folder (with truth/ for simulated shots), a Middlebury "
                        "folder with *_par.txt, or the Pose2Sim folder (with --calib)")
    p.add_argument("--holdout", default=None,
                   help="the held-out camera id (the image's file stem, e.g. dinoSR0008; simulated shots: cam03)")
    p.add_argument("--calib", default=None, help="calibration file (calibration.json, *_par.txt, .qca.txt)")
    p.add_argument("--frame", type=int, default=0, help="video frame index (Pose2Sim videos)")
    p.add_argument("--colour-match", action="store_true", help="match the source cameras' colours first")
    p.add_argument("--proxies", choices=[*PROXIES, *PROXY_ALIASES], default="depth", help=PROXIES_HELP)
    p.add_argument("--oracle", action="store_true",
                   help="simulated shots: render from the true proxies, masks, backgrounds and lossless sources "
                        "(the renderer alone; no geometry, segmentation or inpainting stage)")
    p.add_argument("--cameras", type=int, default=8, help="cameras of the simulated rig (without --dataset)")
    add_subject_args(p)
    p.add_argument("--out", "--save", dest="out", default=None, metavar="DIR",
                   help="write rendered.png, reference.png, baseline.png and subject_mask.png here")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=command("bench.quality", "BenchQualityConfig", errors=(
        "pipeline.render:RenderInputError", "viewsynth.camera:CalibrationError", "builtins:FileNotFoundError")))
