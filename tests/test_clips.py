"""Clips, the pure parts: the repair and reject rules, the frame nearest an instant, the time
slice's schedule, chunking, the clip message's validation, the instant's folder (docs/clips.md)."""

from __future__ import annotations

import numpy as np
import pytest

from nodes.clip import clip_window_s, split_chunks
from nodes.host.clips import assemble, clip_deadline_extra_ns
from pipeline.clips import (
    ClipRejected,
    blend_weights,
    check_clip,
    instant_label,
    nearest_clip_frames,
    slice_label,
    stage_instant,
    time_slice_instants_ns,
    time_slice_keys,
)
from pipeline.shotdir import ShotDir, StoreError, safe_relpath
from protocol.constants import NS_PER_MS, NS_PER_S
from protocol.errors import ProtocolError
from protocol.messages import ClipChunk, decode, encode
from sim.network import NetworkModel
from viewsynth.imageio import encode_image, read_rgb

pytestmark = pytest.mark.unit

P = 33_366_700  # 29.97 fps, ns
T = 10**18      # the trigger, host ns


def train(n: int, start: int = T - 30 * P) -> list[int]:
    return [start + k * P for k in range(n)]


def test_a_clean_clip_is_kept_whole():
    c = check_clip(train(60), T - NS_PER_S, T + NS_PER_S)
    assert c.order == list(range(60)) and not c.dropped and not c.repairs and not c.gaps


def test_frames_out_of_order_are_sorted_with_a_reason():
    t = train(10)
    t[3], t[7] = t[7], t[3]
    c = check_clip(t, T - NS_PER_S, T + NS_PER_S)
    assert [t[i] for i in c.order] == sorted(t)
    assert c.repairs and "out of order" in c.repairs[0] and not c.dropped


def test_a_gap_is_kept_and_named():
    t = train(20)
    del t[8:13]  # five frames lost
    c = check_clip(t, T - NS_PER_S, T + NS_PER_S, period_ns=P)
    assert len(c.order) == 15 and c.gaps == [{"after_n": 7, "gap_ms": pytest.approx(6 * P / NS_PER_MS, abs=1e-3),
                                              "missing_frames": 5}]
    assert any("gap" in r for r in c.repairs)


def test_frames_outside_the_window_are_dropped_the_rest_kept():
    t = train(10) + [T + 3 * NS_PER_S, T - 2 * NS_PER_S]
    c = check_clip(t, T - NS_PER_S, T + NS_PER_S)
    assert set(c.dropped) == {10, 11} and all("outside the window" in r for r in c.dropped.values())
    assert c.order == list(range(10))


def test_a_repeated_frame_is_dropped():
    t = train(5)
    t.insert(2, t[1])
    c = check_clip(t, T - NS_PER_S, T + NS_PER_S)
    assert len(c.order) == 5 and list(c.dropped) == [2] and "repeated" in c.dropped[2]


def test_a_clip_with_no_frame_in_its_window_is_rejected():
    with pytest.raises(ClipRejected, match="none of the clip's 3 frames"):
        check_clip([T + 5 * NS_PER_S + k for k in range(3)], T - NS_PER_S, T + NS_PER_S)


def record(cam: str, times: list[int], true_offset_ns: int = 0) -> dict:
    return {"cam": cam, "shot": "s1", "capture_at_ns": T, "image_size_wh": [32, 24],
            "frames": [{"n": n, "frame_host_ns": t, "uncertainty_ns": 100,
                        "extra": {"sim": {"true_exposure_ns": t + true_offset_ns}}} for n, t in enumerate(times)]}


def test_nearest_frame_per_camera():
    recs = {"a": record("a", train(60)), "b": record("b", train(60, T - 30 * P + P // 3))}
    got = nearest_clip_frames(recs, T + 10 * NS_PER_MS)
    assert got["a"]["n"] == 30 and got["a"]["error_ns"] == -10 * NS_PER_MS
    assert got["b"]["n"] == 30 and abs(got["b"]["error_ns"]) <= P // 2


def test_time_slice_instants():
    inst = time_slice_instants_ns(T - 400 * NS_PER_MS, T + 400 * NS_PER_MS, 5)
    assert inst.tolist() == [T - 400 * NS_PER_MS, T - 200 * NS_PER_MS, T, T + 200 * NS_PER_MS, T + 400 * NS_PER_MS]


def test_instant_labels_are_file_names():
    assert instant_label(-0.4) == "-0.400" and instant_label(0.4) == "+0.400"
    assert slice_label(-0.5, 0.5) == "-0.500_+0.500"
    assert safe_relpath("bullet_time@-0.400.mp4") == "bullet_time@-0.400.mp4"
    with pytest.raises(StoreError):
        ShotDir("/x").at("../evil")
    with pytest.raises(StoreError):
        safe_relpath("bullet_time@../x.mp4")


def test_stage_instant_takes_the_nearest_frames_and_reports_the_true_spread(tmp_path):
    shot = ShotDir(tmp_path / "s1")
    for cam, off in (("a", 0), ("b", P // 4)):
        times = train(60, T - 30 * P + off)
        shot.write_clip(cam, [b"\xff\xd8" + bytes([n]) for n in range(60)], record(cam, times, true_offset_ns=7))
    shot.write_shot({"shot": "s1", "trigger": {"capture_at_ns": T}})
    folder, inst = stage_instant(shot, at_s=-0.4)
    assert folder.root == tmp_path / "s1" / "at" / "-0.400" and inst["label"] == "-0.400"
    n_a = round((-0.4 * NS_PER_S + 30 * P) / P)
    assert inst["frames"]["a"]["n"] == n_a
    assert folder.frame_jpg("a").read_bytes() == b"\xff\xd8" + bytes([n_a])
    ev = folder.read_frame_evidence("b")
    assert ev["capture_mode"] == "clip" and ev["frame_host_ns"] == inst["frames"]["b"]["frame_host_ns"]
    assert inst["true_spread_ms"] == pytest.approx(abs(inst["frames"]["a"]["frame_host_ns"]
                                                       - inst["frames"]["b"]["frame_host_ns"]) / NS_PER_MS)
    assert not (tmp_path / "s1" / "geometry.json").exists()
    with pytest.raises(StoreError, match="no clips"):
        stage_instant(ShotDir(tmp_path / "empty"), at_s=0.0)


def test_an_instant_far_from_both_frames_takes_their_blend_by_time_distance():
    t = np.array(train(60))
    (n0, w0), (n1, w1) = blend_weights(t, int(t[20]) + round(0.4 * P))
    assert (n0, n1) == (20, 21) and w1 == pytest.approx(0.4, abs=1e-6) and w0 + w1 == pytest.approx(1.0)
    assert blend_weights(t, int(t[20]) + round(0.2 * P)) is None  # within a quarter period: the nearest frame
    assert blend_weights(t, int(t[20]) + round(0.8 * P)) is None
    assert blend_weights(t, int(t[0]) - P // 2) is None and blend_weights(t, int(t[-1]) + P // 2) is None
    gap = np.delete(t, [21, 22])  # a gap: nearest frame, its error reported
    assert blend_weights(gap, int(t[21])) is None


def test_stage_instant_blends_the_two_frames_around_the_instant(tmp_path):
    shot = ShotDir(tmp_path / "s1")
    grey = [encode_image(np.full((24, 32, 3), 10 * n, np.uint8), ".png") for n in range(20)]  # lossless frames
    ta, tb = train(20, T - 10 * P), train(20, T - 10 * P + P // 2)
    shot.write_clip("a", grey, record("a", ta))
    shot.write_clip("b", grey, record("b", tb, true_offset_ns=3 * NS_PER_MS))
    shot.write_shot({"shot": "s1", "trigger": {"capture_at_ns": T}})
    at_ns = tb[10] + int(0.3 * P)  # b: 0.3 of a period past its frame 10; a: 0.2 before its frame 11
    folder, inst = stage_instant(shot, at_ns=at_ns)
    assert inst["blended"] == ["b"] and "blend" not in inst["frames"]["a"]
    parts = inst["frames"]["b"]["blend"]
    assert [q["n"] for q in parts] == [10, 11] and parts[1]["weight"] == pytest.approx(0.3, abs=1e-4)
    img = read_rgb(folder.frame_jpg("b"))
    assert abs(float(img.mean()) - (0.7 * 100 + 0.3 * 110)) < 1.5  # the mix (JPEG q95 of a flat image)
    ev = folder.read_frame_evidence("b")
    assert ev["blend"] == parts and abs(ev["frame_host_ns"] - at_ns) <= 1
    # the true spread takes the blend's weighted exposure: b's is at the instant + 3 ms, a's its frame 11
    assert inst["true_spread_ms"] == pytest.approx(abs(at_ns + 3 * NS_PER_MS - ta[11]) / NS_PER_MS, abs=1e-3)
    assert inst["nearest_true_spread_ms"] == pytest.approx(abs(tb[10] + 3 * NS_PER_MS - ta[11]) / NS_PER_MS)
    folder.depth_json("b").parent.mkdir(exist_ok=True)
    folder.depth_json("b").write_text("{}")  # the depth stage's files of this staging
    _, inst_nearest = stage_instant(shot, at_ns=at_ns, blend=False)
    assert inst_nearest["blended"] == [] and folder.frame_jpg("b").read_bytes() == grey[10]
    assert not folder.depth_json("b").exists()  # of other masks: carved again, not reused


def test_time_slice_key_instants_cut_the_sweep_into_equal_runs():
    inst = np.arange(120, dtype=np.int64) * 1000
    keys, frame_key = time_slice_keys(inst, 8)
    assert np.bincount(frame_key).tolist() == [15] * 8 and np.all(np.diff(frame_key) >= 0)
    assert keys.tolist() == [inst[15 * j + 7] for j in range(8)]
    keys, frame_key = time_slice_keys(inst[:3], 8)  # never more keys than frames
    assert keys.tolist() == inst[:3].tolist() and frame_key.tolist() == [0, 1, 2]
    with pytest.raises(ValueError):
        time_slice_keys(inst, 0)


def chunk(k: int, n_chunks: int, first: int, n: int, total: int, **kw) -> ClipChunk:
    times = [T - 100 * NS_PER_MS + (first + j) * P for j in range(n)]
    base = {"shot": "s1", "cam": "cam00", "capture_at_ns": T, "window_start_ns": T - 200 * NS_PER_MS,
                "window_end_ns": T + 200 * NS_PER_MS, "chunk": k, "n_chunks": n_chunks, "n_frames": total, "first_index": first,
                "jpegs": [b"j%d" % (first + j) for j in range(n)], "frame_host_ns": times, "uncertainty_ns": [100] * n,
                "image_size_wh": [320, 240]}
    return ClipChunk(**{**base, **kw})


def test_clip_chunk_round_trip_and_validation():
    c = chunk(0, 2, 0, 3, 6)
    assert decode(encode(c), ClipChunk).frame_host_ns == c.frame_host_ns
    for bad in ({"uncertainty_ns": [100, -1, 100]}, {"chunk": 2}, {"first_index": 4},
                {"frame_host_ns": [T]}, {"window_end_ns": T - 1}, {"window_end_ns": T + 11 * NS_PER_S},
                {"jpegs": [b"", b"x", b"y"]}):
        with pytest.raises(ProtocolError):
            decode(encode(chunk(0, 2, 0, 3, 6, **bad)), ClipChunk)


def test_chunks_assemble_in_clip_order_and_overlaps_are_refused():
    clip = assemble({1: chunk(1, 2, 3, 3, 6), 0: chunk(0, 2, 0, 3, 6)})
    assert clip["index"] == list(range(6)) and clip["jpegs"][4] == b"j4"
    with pytest.raises(ClipRejected):
        assemble({0: chunk(0, 2, 0, 3, 6), 1: chunk(1, 2, 2, 3, 6)})


def test_chunk_budget_window_and_deadline():
    assert split_chunks([3, 3, 3, 3, 3], 7) == [(0, 2), (2, 4), (4, 5)]
    assert split_chunks([10, 1], 5) == [(0, 1), (1, 2)]  # a frame over the budget travels alone
    assert clip_window_s({"clip_before_s": 0.3}, 1.0, 1.0) == (0.3, 1.0)
    assert clip_window_s({"clip_after_s": -1}, 1.0, 0.5) == (1.0, 0.5)
    assert clip_deadline_extra_ns({"capture_mode": "clip", "clip_after_s": 0.5}) == NS_PER_S // 2
    assert clip_deadline_extra_ns({"capture_mode": "stream"}) == 0


def test_uplink_rates_of_the_profiles():
    # 2 s at 30 fps of 800x600 JPEG (~110 kB a frame) over wifi's 20 Mbit/s: about 2.6 s on the wire.
    assert NetworkModel("wifi").upload_ns(60 * 110_000) == pytest.approx(2.64e9, rel=1e-6)
    assert NetworkModel("lan").upload_ns(1_000_000) == 80 * NS_PER_MS
    assert NetworkModel("none").upload_ns(10**9) == 0


def test_motion_mask_finds_the_moving_subject_not_the_small_changes():
    from pipeline.instant import motion_mask

    rng = np.random.default_rng(0)
    background = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    frames = []
    for x in range(0, 140, 10):  # a 20x40 block walking across
        f = background.copy()
        f[40:80, x:x + 20] = 250
        f[5:9, 150:156] = rng.integers(0, 255, (4, 6, 3))  # a stopwatch's digits change every frame
        frames.append(f)
    mask = motion_mask(frames, frames[7])
    ys, xs = np.nonzero(mask)
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (40, 79, 70, 89)
    assert mask[5:9, 150:156].max() == 0


def test_render_requests_carry_an_instant():
    from protocol.messages import ConsoleRender, RenderRequest, decode_json

    msg = decode(encode(RenderRequest("console", "r1", "s1", at_s=-0.4)), RenderRequest)
    assert msg.at_s == -0.4 and decode(encode(RenderRequest("console", "r1", "s1")), RenderRequest).at_s is None
    with pytest.raises(ProtocolError, match="at_s"):
        decode(encode(RenderRequest("console", "r1", "s1", at_s=60.0)), RenderRequest)
    page = decode_json('{"v": 1, "type": "console_render", "shot": "s1", "at_s": 0.25}', ConsoleRender)
    assert page.at_s == 0.25
