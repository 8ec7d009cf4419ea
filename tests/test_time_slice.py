"""Clip shots rendered at other instants, end to end on files (docs/clips.md), on a simulated
3-camera clip shot of the walking figure at 320x240 (true geometry). The time slice, the instant
moving over 0.2 s in two key instants: each key instant staged and textured in its own folder and
drawn with the depth proxies and its own colour gains; the video has every frame; the frames'
sources come from their own key instant. A render request at an instant (the renderer node's
path): a camera half a period off its frames blended."""

from __future__ import annotations

import cv2
import pytest

from bench.texture import truth_geometry
from pipeline.instant import render_time_slice
from pipeline.options import SegmenterOptions
from pipeline.shotdir import ShotDir
from pipeline.texture import make_segmenter_from
from protocol.constants import NS_PER_S
from sim.scene import SceneRenderer, default_scene
from sim.shot import make_sim_shot
from sim.truth import load_truth
from viewsynth.imageio import encode_image

pytestmark = pytest.mark.unit

T = 1_800_000_000 * NS_PER_S  # the trigger, host (= true) clock
PERIOD_NS = 33_366_700        # 29.97 fps
FRAMES = 11                   # per camera: 5 periods either side of the trigger


def clip_shot(root) -> ShotDir:
    """A clip shot: the simulator's frames of each camera's train (a phase of its own) as
    ``clips/<cam>/`` and ``clips/<cam>.json``, the true geometry as ``geometry.json``."""
    cams = make_sim_shot(root, n_cameras=3, image_size_wh=(320, 240), time_ns=T, supersample=1, subject="person")
    shot = ShotDir(root)
    truth_geometry(load_truth(root)).save(root)
    scene = default_scene(0, subject="person")
    for i, (cam_id, cam) in enumerate(cams.items()):
        render = SceneRenderer(scene, cam, supersample=1)
        times = [T + (k - FRAMES // 2) * PERIOD_NS + i * PERIOD_NS // 3 for k in range(FRAMES)]
        jpegs = [encode_image(render.render(t), ".jpg", 92) for t in times]
        shot.write_clip(cam_id, jpegs, {
            "cam": cam_id, "shot": shot.shot, "capture_at_ns": T, "window_start_ns": times[0],
            "window_end_ns": times[-1], "image_size_wh": [320, 240], "focal_px_guess": 0.0,
            "clip_extra": {"frame_period_ns": PERIOD_NS},
            "frames": [{"n": n, "frame_host_ns": t, "uncertainty_ns": 100, "extra": {"sim": {"true_exposure_ns": t}}}
                       for n, t in enumerate(times)]})
    return shot


def test_a_time_slice_renders_each_key_instant_with_its_own_depth_and_gains(tmp_path):
    shot = clip_shot(tmp_path / "slice")
    segmenter = make_segmenter_from(SegmenterOptions(segmenter="geometry"))
    res = render_time_slice(shot.root, segmenter, -0.1, 0.1, n_frames=8, key_instants=2)
    cap = cv2.VideoCapture(res["video"])
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 8 == res["frame_count"]
    keys = res["keys"]
    assert [k["first_frame"] for k in keys] == [0, 4] and keys[0]["at_s"] < 0 < keys[1]["at_s"]
    assert [k["proxies"] for k in keys] == ["depth", "depth"]
    assert all(sorted(k["gains"]) == ["cam00", "cam01", "cam02"] for k in keys)  # each key's own colour match
    for k in keys:
        folder = ShotDir(shot.at("-0.100_+0.100").root / "key" / k["label"])
        info = folder.read_shot({})["instant"]
        assert sorted(info["frames"]) == ["cam00", "cam01", "cam02"]
        for cam in info["frames"]:
            assert all(p.exists() for p in folder.texture_paths(cam).values())
            assert folder.depth_json(cam).exists()  # the depth stage ran on this instant's masks
        # every frame of the key's run takes its sources' frames of that key instant
        for f in range(k["first_frame"], k["first_frame"] + 4):
            assert all(n == info["frames"][c]["n"] for c, n in res["schedule"][f].items())
    # the two key instants are 0.1 s apart: different clip frames, by about three periods
    first, second = (ShotDir(shot.at("-0.100_+0.100").root / "key" / k["label"]).read_shot({})["instant"]
                     for k in keys)
    assert all(second["frames"][c]["n"] - first["frames"][c]["n"] in (2, 3, 4) for c in first["frames"])
    assert len(res["per_frame_spread_ms"]) == 8 and all(s is not None for s in res["per_frame_spread_ms"])
    assert set(res["stages_s"]) >= {"segmentation", "depth", "rendering", "encoding"}
    frame = cap.read()[1]
    assert frame is not None and frame.shape == (240, 320, 3) and float(frame.std()) > 10


def test_a_render_request_at_an_instant_renders_the_clip_frames_of_that_instant(tmp_path):
    """The renderer node's path for the console's "render at this instant" (``nodes.rerender`` ->
    ``render_clip_instant`` -> ``render_at``): an instant half a period off two cameras' frames is
    blended there, the video written beside the shot's, the instant's folder a shot of its own."""
    from nodes.clip_render import render_clip_instant
    from nodes.rerender import rerender_kwargs
    from pipeline.options import PathOptions
    from protocol.messages import RenderRequest

    shot = clip_shot(tmp_path / "at")
    at_s = (PERIOD_NS // 2) / NS_PER_S  # cam00 half a period from its frames; cam01 1/6, cam02 1/6 of one
    msg = RenderRequest("console", "r1", shot.shot, duration_s=0.2, at_s=at_s)
    done = []
    res = render_clip_instant(shot, rerender_kwargs(PathOptions().render_kwargs(), msg), at_s,
                              lambda k, n: done.append((k, n)))
    inst = res["instant"]
    assert res["video"] == str(shot.at_video(inst["label"])) and res["variants"] == {}
    assert int(cv2.VideoCapture(res["video"]).get(cv2.CAP_PROP_FRAME_COUNT)) == res["frame_count"] == 6
    assert done[-1] == (6, 6)
    assert inst["blended"] == ["cam00"] and [p["n"] for p in inst["frames"]["cam00"]["blend"]] == [5, 6]
    folder = shot.at(inst["label"])
    assert folder.read_frame_evidence("cam00")["blend"] == inst["frames"]["cam00"]["blend"]
    assert inst["true_spread_ms"] < inst["nearest_true_spread_ms"]  # the blend's time is the instant's
    assert not (shot.root / "textures").exists()  # the trigger's folder is not written
