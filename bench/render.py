"""``freezeframe bench render``: renderer speed on the simulated rig or a shot folder (``--shot``:
frames per second without encoding, encode time), the render stage's peak memory (``peak_rss_mb``:
``freezeframe render`` in a child process of its own, so the figure is that case's alone) and the
colour-match check (brightness steps at camera switches)."""

from __future__ import annotations

import json
import os
import resource
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bench.common import run_measured
from nodes.runtime.procs import freezeframe_cmd
from pipeline.options import SubjectOptions
from pipeline.render import (
    RenderInputError,
    build_sources,
    colour_gains,
    iter_frames,
    load_textures,
)
from pipeline.shotdir import ShotDir
from viewsynth.colormatch import brightness_jumps, mean_luma
from viewsynth.imageio import read_rgb
from viewsynth.path import VirtualPath, make_path
from viewsynth.render import Renderer, plan_path
from viewsynth.scene import ShotGeometry


def geometry_from_truth(truth: dict) -> ShotGeometry:
    """A ``ShotGeometry`` of a simulated shot from its truth (exact proxies; arc, left to right)."""
    cams = truth["cameras"]
    order = sorted(cams, key=lambda c: cams[c].center[0])
    up = np.array([0.0, -1.0, 0.0])  # the simulator's world has y down
    rig = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    return ShotGeometry(cameras=dict(cams), order=order, layout="arc", points=np.zeros((0, 3)),
                        colors=np.zeros((0, 3), np.uint8), labels=np.zeros(0, np.int8), cylinder=truth["cylinder"],
                        plane=truth["plane"], up=up, rig_from_world=rig, rig_origin=np.zeros(3), source="truth")


def write_truth_textures(shot_dir: Path, truth: dict, gains: dict[str, np.ndarray] | None = None) -> None:
    """``textures/`` of a simulated shot from its photos and true masks and backgrounds
    (optionally with per-camera exposure gains, as phones metering differently)."""
    from viewsynth.render import apply_gain
    from viewsynth.textures import encode_textures, make_textures

    shot = ShotDir(shot_dir)
    for c in truth["cameras"]:
        img = read_rgb(shot.frame_jpg(c), error=RenderInputError)
        bg = truth["backgrounds"][c]
        if gains is not None:
            img, bg = apply_gain(img, gains[c]), apply_gain(bg, gains[c])
        m = truth["masks"][c]
        shot.write_textures(c, encode_textures(make_textures(img, m, m, bg)))


def _luma_run(renderer: Renderer, path: VirtualPath) -> tuple[np.ndarray, list[np.ndarray]]:
    lum, keep = [], []
    for k, frame in enumerate(iter_frames(renderer, path, {})):
        lum.append(mean_luma(frame[::2, ::2]))
        if k in (0, len(path) // 2):
            keep.append(frame)
    return np.array(lum), keep


def render_peak_rss(shot: Path, output: Path, n_frames: int, proxies: str = "depth") -> dict:
    """The render stage as ``freezeframe render`` runs it (depth stage, planning threads, encoder),
    in a child process of its own, and that child's peak resident memory (``bench.common.run_measured``).

    Returns:
        ``{"peak_rss_mb", "process", "proxies", "engine", "wall_s", "cpu_s", "fps_render", "stages_s",
        "size_wh", "frame_count"}``.

    Raises:
        RuntimeError: the render failed (its last output lines in the message).
    """
    cmd = freezeframe_cmd("render", str(shot), "--output", str(output), "--frames", str(n_frames), "--proxies", proxies,
                          "--json")
    run = run_measured(cmd)
    if run["returncode"] != 0:
        raise RuntimeError(f"freezeframe render {shot} failed ({run['returncode']}): {run['stderr'][-2000:]}")
    res = json.loads(run["stdout"])
    peak = run["peak_rss_mb"]
    return {"peak_rss_mb": round(peak, 1) if peak is not None else None,
            "process": f"child: freezeframe render SHOT --frames {n_frames} --proxies {proxies}",
            "proxies": res.get("proxies", proxies), "engine": res.get("engine"), "wall_s": round(run["wall_s"], 2), "cpu_s": round(run["cpu_s"], 2),
            "fps_render": res.get("fps_render"), "stages_s": res.get("stages_s"), "size_wh": res.get("size_wh"),
            "frame_count": res.get("frame_count")}


def bench_render(size_wh=(800, 600), n_cameras: int = 8, n_frames: int = 120, threads: int = 1,
                 exposure_spread: float = 0.15, out: str | Path | None = None, subject: str = "person",
                 motion_speed: float = 1.0, shot_dir: str | Path | None = None, rss_proxies: str = "depth") -> dict:
    """Renderer speed on the simulated rig (or a shot folder), its peak memory and the colour-match check.

    Args:
        size_wh, n_cameras, subject, motion_speed: the simulated rig's shot (true geometry and textures).
        shot_dir: a shot folder instead (``geometry.json``, ``textures/``: e.g. ``freezeframe process``'s):
            copied first (the render writes into it; its ``depth/`` left out, so that the render
            stage computes the depth as on a new shot), frames of the render stage's size (its
            textures' most common), and the colour
            check on its own exposures (no gains applied: ``applied_gains`` and
            ``residual_gain_error`` are None).
        rss_proxies: the proxies of the child render that ``peak_rss_mb`` measures.

    Returns:
        ``{"fps", "encode_ms_per_frame", "plan_ms_per_frame", "size_wh", "frames", "threads",
        "peak_rss_mb" (the child render's), "peak_rss" (its details), "bench_peak_rss_mb" (this
        process, simulator included), "colour_match": {...brightness steps per variant...},
        "video", "shot", ...}``.
    """
    import shutil
    import tempfile

    from viewsynth.video import H264Writer

    prev_threads = cv2.getNumThreads()
    cv2.setNumThreads(int(threads))
    td = None
    try:
        if out is None:
            td = tempfile.mkdtemp(prefix="ff-bench-render-")
            root = Path(td)
        else:
            root = Path(out)
        t0 = time.perf_counter()
        if shot_dir is None:
            from sim.shot import make_sim_shot
            from sim.truth import load_truth

            shot = root / "sim_shot"
            make_sim_shot(shot, n_cameras=n_cameras, image_size_wh=tuple(size_wh), seed=0, subject=subject,
                          motion_speed=motion_speed)
            truth = load_truth(shot)
            geo = geometry_from_truth(truth)
            geo.save(shot)
            write_truth_textures(shot, truth)
        else:
            shot, truth = root / "shot", None
            src, depth_dir = Path(shot_dir), ShotDir(shot_dir).depth("_").parent
            # without its depth files: the render stage computes them, as on a new shot (the figure is the whole stage's)
            shutil.copytree(src, shot, dirs_exist_ok=True,
                            ignore=lambda d, names: [depth_dir.name] if Path(d) == src and depth_dir.name in names else [])
            geo = ShotGeometry.load(shot)
        sim_s = time.perf_counter() - t0
        # --- memory: the render stage alone, in a child process (before the colour check rewrites textures/)
        rss = render_peak_rss(shot, root / f"render_{rss_proxies}.mp4", n_frames, rss_proxies)
        if shot_dir is not None:
            size_wh = tuple(rss["size_wh"])  # the frames of the render stage: the textures' most common size
        tex = load_textures(shot, geo.order)

        # --- speed: plan once, then render all frames (no encoding), then encode them
        views = build_sources(geo, tex, colour_gains(geo, tex, geo.order, False)[0])
        path = make_path(geo, n_frames=n_frames, image_size_wh=tuple(size_wh))
        renderer = Renderer(views, geo.cylinder)
        t0 = time.perf_counter()
        plans = plan_path(renderer, path)
        plan_s = time.perf_counter() - t0
        renderer.render(plans[0])  # warm-up
        passes, cpu_passes = [], []
        for _ in range(3):  # the machine is shared: the best of three passes, all three reported
            frames = []
            t0, c0 = time.perf_counter(), time.thread_time()
            for p in plans:
                frames.append(renderer.render(p))
            passes.append(time.perf_counter() - t0)
            cpu_passes.append(time.thread_time() - c0)
        render_s = min(passes)
        render_cpu_s = min(cpu_passes)
        plan_mb = sum(p.nbytes for p in plans) / 1e6
        del plans
        video = ShotDir(shot).video
        with H264Writer(video, fps=30) as w:
            for f in frames:
                w.write(f)
        encode_s = w.encode_s
        del frames

        # --- colour match: cameras with different exposures (phones meter each shot differently)
        cam_gain = None
        if truth is not None:
            rng = np.random.default_rng(7)
            cam_gain = {c: np.full(3, 1.0 + rng.uniform(-exposure_spread, exposure_spread)) * rng.uniform(0.97, 1.03, 3)
                        for c in geo.order}
            write_truth_textures(shot, truth, cam_gain)
            tex_g = load_textures(shot, geo.order)
        else:  # a real shot: its cameras' own exposures
            tex_g = tex
        fitted, _ = colour_gains(geo, tex_g, geo.order, False)
        variants = {}
        for name, blend, match in (("nearest_no_match", "nearest", False), ("two_no_match", "two", False),
                                   ("nearest_match", "nearest", True), ("two_match", "two", True)):
            v = build_sources(geo, tex_g, fitted if match else None)
            lum, _ = _luma_run(Renderer(v, geo.cylinder, blend=blend), path)
            variants[name] = {k: round(x, 3) for k, x in brightness_jumps(lum, path.switch_frames()).items()}
        # how well the fitted gains undo the applied exposures (up to a common factor)
        spread = None
        if cam_gain is not None:
            ratio = np.array([fitted[c] * cam_gain[c] for c in geo.order])
            spread = round(float(np.max(np.abs(ratio / np.exp(np.log(ratio).mean(axis=0)) - 1.0))), 4)
        res = {
            "fps": round(len(path) / render_s, 1),
            "encode_ms_per_frame": round(1000 * encode_s / len(path), 2),
            "render_ms_per_frame": round(1000 * render_s / len(path), 2),
            "fps_passes": [round(len(path) / t, 1) for t in passes],
            # CPU seconds of this thread: what one core does when the machine is busy with others
            "fps_cpu": round(len(path) / render_cpu_s, 1) if render_cpu_s > 0 else None,
            "load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
            "plan_ms_per_frame": round(1000 * plan_s / len(path), 2),
            "plan_mb": round(plan_mb, 1),
            "size_wh": list(size_wh), "frames": len(path), "cameras": len(geo.order), "threads": int(threads),
            # MiB: the child render's peak (the figure of this case); this process's includes the simulator
            "peak_rss_mb": rss["peak_rss_mb"], "peak_rss": rss,
            "bench_peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),  # KiB on Linux
            "shot": str(shot_dir) if shot_dir is not None else None,
            "encoder": "libx264 yuv420p crf 20 preset superfast (PyAV)",
            "sim_shot_s": round(sim_s, 2),
            "colour_match": {
                "exposure_spread": exposure_spread if cam_gain is not None else None,
                "applied_gains": {c: np.round(g, 4).tolist() for c, g in cam_gain.items()} if cam_gain is not None else None,
                "residual_gain_error": spread,
                "switch_frames": path.switch_frames().tolist(),
                "brightness_steps": variants,
            },
            "video": str(video) if out is not None else None,
        }
        return res
    finally:
        cv2.setNumThreads(prev_threads)
        if td is not None:
            shutil.rmtree(td, ignore_errors=True)


@dataclass(frozen=True, kw_only=True)
class BenchRenderConfig(SubjectOptions):
    """``freezeframe bench render``."""

    size: tuple[int, int] = (800, 600)  # frame (W, H)
    cameras: int = 8  # simulated cameras
    frames: int = 120  # virtual cameras rendered
    threads: int = 1  # OpenCV threads (1: one core)
    exposure_spread: float = 0.15  # per-camera exposure gains drawn in 1 +- this
    out: str | None = None  # keep the simulated shot and videos here
    shot: str | None = None  # a shot folder instead of the simulated rig (frames of its textures' size)
    json: bool = False


def main(args: BenchRenderConfig) -> int:
    res = bench_render(tuple(args.size), args.cameras, args.frames, args.threads, args.exposure_spread, args.out,
                       args.subject, args.motion_speed, shot_dir=args.shot)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        st = res["colour_match"]["brightness_steps"]
        print(f"render {res['size_wh'][0]}x{res['size_wh'][1]}: {res['fps']} fps on {res['threads']} thread(s) ({res['fps_cpu']} per CPU second) "
              f"(planning {res['plan_ms_per_frame']} ms/frame once per path), encoding {res['encode_ms_per_frame']} ms/frame")
        rss = res["peak_rss"]
        print(f"peak memory of the render stage ({rss['process']}): {res['peak_rss_mb']} MiB; "
              f"{rss['fps_render']} fps, {rss['wall_s']} s wall")
        for k, v in st.items():
            print(f"  {k:18s} brightness step at switches: mean {v['switch_mean']:.2f}, max {v['switch_max']:.2f}; "
                  f"largest step anywhere {v['overall_max']:.2f} (luma 0..255)")
    return 0
