"""The benches' own measuring parts: a child process's peak memory, the encoding floor, the order of
the pipeline bench's rigs and ``bench render`` on a shot folder (issue 15's speed and memory figures)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from bench.common import run_measured
from bench.pipeline import encode_floor_s, rig_order

pytestmark = pytest.mark.process


def test_a_child_s_peak_memory_is_its_own_not_the_parent_s():
    held = np.ones(300 * 2**20 // 8)  # this process holds 300 MiB when it starts the child
    child = "import numpy as np, time; a = np.ones(100 * 2**20 // 8); time.sleep(0.3); print('done'); raise SystemExit(3)"
    run = run_measured([sys.executable, "-c", child])
    assert run["returncode"] == 3 and run["stdout"].strip() == "done"
    # numpy and the 100 MiB array, not the parent's 300 MiB carried over the fork
    assert 100 <= run["peak_rss_mb"] < 100 + held.nbytes / 2**20 / 2
    assert run["wall_s"] >= 0.3 and run["cpu_s"] > 0


def test_the_floor_encodes_the_video_s_own_frames_again(tmp_path):
    from viewsynth.video import H264Writer

    rng = np.random.default_rng(0)
    with H264Writer(tmp_path / "v.mp4", fps=30) as w:
        for _ in range(12):
            w.write(rng.integers(0, 255, (120, 160, 3), np.uint8))
    seconds, cpu_s, frames = encode_floor_s(tmp_path / "v.mp4")
    assert frames == 12 and seconds > 0 and cpu_s > 0


def test_each_proxies_value_goes_first_in_turn():
    assert [rig_order(["depth", "cylinder"], r) for r in range(3)] == [
        ["depth", "cylinder"], ["cylinder", "depth"], ["depth", "cylinder"]]
    assert rig_order(["depth"], 5) == ["depth"]


def test_bench_render_on_a_shot_folder_measures_it_at_its_size_and_leaves_it_alone(tmp_path):
    from bench.render import bench_render

    first = bench_render((240, 180), n_cameras=5, n_frames=8, subject="cylinder", out=tmp_path / "sim")
    assert first["peak_rss_mb"] > 0 and first["peak_rss"]["frame_count"] == 8
    assert first["colour_match"]["residual_gain_error"] is not None
    shot = tmp_path / "sim" / "sim_shot"
    before = sorted(p.relative_to(shot) for p in shot.rglob("*"))
    res = bench_render((800, 600), n_frames=8, shot_dir=shot)
    assert res["size_wh"] == [240, 180] and res["cameras"] == 5 and res["shot"] == str(shot)
    assert res["peak_rss_mb"] > 0 and res["peak_rss"]["size_wh"] == [240, 180]
    assert res["colour_match"]["applied_gains"] is None and res["colour_match"]["residual_gain_error"] is None
    assert set(res["colour_match"]["brightness_steps"]) == {"nearest_no_match", "two_no_match", "nearest_match",
                                                             "two_match"}
    assert sorted(p.relative_to(shot) for p in shot.rglob("*")) == before
