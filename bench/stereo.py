"""``freezeframe bench stereo``: the right view of the shared Middlebury pairs synthesized from the
left colours (``nodes.stereo.synthesize``), against the real right view and a forward-warp baseline."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bench.common import SHARED_DATA, finite_or_none
from nodes.errors import UserError
from nodes.stereo import disparity_range_for, synthesize
from viewsynth import stereo
from viewsynth.imageio import read_rgb
from viewsynth.metrics import psnr, ssim

log = logging.getLogger("freezeframe.bench.stereo")

#: The benchmark's scenes: (left, right, ground truth or None, ground-truth scale).
BENCH_SCENES = {
    "tsukuba": ("stereo/tsukuba/im3.png", "stereo/tsukuba/im4.png", "stereo/tsukuba/disp3.pgm", 16.0),
    "venus": ("stereo/venus/im2.png", "stereo/venus/im6.png", "stereo/venus/disp2.pgm", 8.0),
    "aloe": ("stereo/aloe/aloeL.jpg", "stereo/aloe/aloeR.jpg", "stereo/aloe/aloeGT.png", 1.0),
}


@dataclass(frozen=True, kw_only=True)
class BenchStereoConfig:
    """``freezeframe bench stereo``."""

    data_dir: Path | None = None  # shared data folder; None = ../shared/data
    scenes: str | None = None  # comma-separated subset of tsukuba, venus, aloe
    json: bool = False  # one JSON object keyed by scene


def main(config: BenchStereoConfig) -> int:
    import json

    results = run_bench(config.data_dir, config.scenes.split(",") if config.scenes else None)
    if config.json:
        print(json.dumps(results, indent=2))
    else:
        print_bench(results)
    return 0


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
        "bad1_pct": finite_or_none(bad1), "bad2_pct": finite_or_none(bad2), "seconds": seconds,
        "baseline": {"psnr_db": psnr(base.image, right), "psnr_seen_db": psnr(base.image, right, seen),
                     "ssim": ssim(base.image, right), "seconds": base_seconds},
        "disparity_range_px": [drange.min_px, drange.max_px], "seen_strip_px": strip,
        "holes_pct": float(100.0 * np.mean(res["view"].holes > 0)),
    }


def run_bench(data_dir: str | Path | None = None, scenes: list[str] | None = None) -> dict:
    """``freezeframe bench stereo``: every shared scene that is present, keyed by name."""
    data = Path(data_dir) if data_dir else SHARED_DATA
    results = {}
    for name in scenes or list(BENCH_SCENES):
        if name not in BENCH_SCENES:
            raise UserError(f"unknown scene {name!r}; known: {', '.join(BENCH_SCENES)}")
        l_rel, r_rel, gt_rel, scale = BENCH_SCENES[name]
        if not (data / l_rel).is_file() or not (data / r_rel).is_file():
            log.warning("scene %s: %s or %s missing under %s, skipped", name, l_rel, r_rel, data)
            continue
        left, right = read_rgb(data / l_rel, error=UserError), read_rgb(data / r_rel, error=UserError)
        gt = None
        if gt_rel and (data / gt_rel).is_file():
            raw = cv2.imread(str(data / gt_rel), cv2.IMREAD_UNCHANGED)
            if raw is not None:
                gt = raw.astype(np.float32) / scale
        results[name] = finite_or_none(bench_scene(left, right, gt))
    if not results:
        raise UserError(f"no stereo scene found under {data}/stereo; give --data-dir")
    return results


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
