"""Tier 3: the README's main command (`freezeframe demo`) and the offline pipeline (`process`)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import av
import pytest

from nodes.runtime.procs import freezeframe_cmd
from sim.shot import make_sim_shot

pytestmark = pytest.mark.process


def video_frames(path: Path) -> tuple[int, str, str]:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        n = sum(1 for _ in c.decode(video=0))
        return n, s.codec_context.name, s.codec_context.pix_fmt


def test_demo_ends_with_a_video_and_stops_every_process(tmp_path):
    data = tmp_path / "data"
    out = subprocess.run(freezeframe_cmd("demo", "--cameras", "4", "--data", str(data), "--rerun", "off"),
                         capture_output=True, text=True, timeout=400)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    # it says which segmenter it picked, and why: the one the pipeline uses on the default subject here
    from pipeline.options import segmenter_for_subject

    assert f"segmenter: {segmenter_for_subject('person')[0]} (" in out.stdout
    shot_dir = next((data / "shots").iterdir())
    n, codec, pix = video_frames(shot_dir / "bullet_time.mp4")
    assert n >= 30 and codec == "h264" and pix == "yuv420p"
    assert f"video: {shot_dir / 'bullet_time.mp4'}" in out.stdout
    report = json.loads((shot_dir / "report.json").read_text())
    assert report["cameras"] == ["cam00", "cam01", "cam02", "cam03"]
    assert set(report["stages_s"]) >= {"capture_transfer", "features", "matching", "mapping", "proxies",
                                        "segmentation", "inpainting", "path", "rendering", "encoding"}
    assert report["total_s"] > 0
    for stage in ("[capture", "[geometry", "[texture", "[render"):
        assert stage in out.stdout  # progress per stage
    # every process the demo started stopped cleanly: host, 4 cameras, geometry, 2 texture workers, renderer
    logs = sorted((data / "runs").glob("*/logs/*.log"))
    assert len(logs) == 9
    for log in logs:
        assert " stopped" in log.read_text().strip().splitlines()[-1], log.name
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert str(data) not in ps


def test_process_a_folder_of_photos(tmp_path):
    shot = tmp_path / "sim"
    make_sim_shot(shot, n_cameras=5, seed=3)
    photos = tmp_path / "photos"
    shutil.copytree(shot / "frames", photos, ignore=shutil.ignore_patterns("*.json"))
    data = tmp_path / "data"
    out = subprocess.run(freezeframe_cmd("process", str(photos), "--data", str(data), "--name", "mine",
                                         "--segmenter", "geometry", "--duration-s", "1.5"),
                         capture_output=True, text=True, timeout=400)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    shot_dir = data / "shots" / "mine"
    n, codec, _ = video_frames(shot_dir / "bullet_time.mp4")
    assert n == 45 and codec == "h264"
    geometry = json.loads((shot_dir / "geometry.json").read_text())
    assert geometry["order"] == [f"cam{i:02d}" for i in range(5)]  # left to right
    assert len(list((shot_dir / "textures").glob("*_fg.png"))) == 5


def test_process_too_few_photos_is_a_clear_error(tmp_path):
    shot = tmp_path / "sim"
    make_sim_shot(shot, n_cameras=2, seed=1, supersample=1)
    out = subprocess.run(freezeframe_cmd("process", str(shot / "frames"), "--data", str(tmp_path / "d")),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "holds 2 usable photos" in out.stderr and "at least 3" in out.stderr
    assert "Traceback" not in out.stderr
