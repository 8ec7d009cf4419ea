"""Segmentation backends: crop-and-paste, model errors, generic ONNX options, GrabCut, feathering."""

from __future__ import annotations

import numpy as np
import pytest

from tests.tflite_reference import DATA, installed_models
from viewsynth.imageio import read_rgb
from viewsynth.segment import (
    ModelError,
    OnnxSpec,
    crop,
    feather,
    make_segmenter,
    paste,
    segment_image,
    subject_box,
)
from viewsynth.video import read_video_frame

pytestmark = pytest.mark.unit

POSE2SIM = DATA / "person" / "pose2sim_4cam" / "videos"


@pytest.fixture(scope="session")
def models_dir():
    d, _, reason = installed_models()
    if d is None:
        pytest.skip(reason)
    return d


@pytest.fixture(scope="module")
def sim_small(tmp_path_factory):
    """A 4-camera simulated shot at 400x300 with its truth and a truth geometry."""
    from bench.texture import truth_geometry
    from sim.shot import make_sim_shot
    from sim.truth import load_truth

    d = tmp_path_factory.mktemp("sim") / "s1"
    make_sim_shot(d, n_cameras=4, image_size_wh=(400, 300), seed=1, supersample=1)
    truth = load_truth(d)
    return d, truth, truth_geometry(truth, n_fg=1500, n_bg=3000)


def _read(p):
    return read_rgb(p)


# --- crop and paste ------------------------------------------------------------------------

@pytest.mark.parametrize("box", [(0, 0, 800, 600), (100, 50, 356, 306), (-60, -40, 300, 320), (700, 500, 900, 700)])
def test_crop_and_paste_keep_the_input_size(box):
    img = np.random.default_rng(0).integers(0, 255, (600, 800, 3), dtype=np.uint8)
    c = crop(img, box)
    assert c.shape == (box[3] - box[1], box[2] - box[0], 3)
    full = paste(np.ones((256, 256), np.float32), box, (800, 600))
    assert full.shape == (600, 800)
    x0, y0, x1, y1 = max(box[0], 0), max(box[1], 0), min(box[2], 800), min(box[3], 600)
    assert full[y0:y1, x0:x1].min() == 1.0
    assert full.sum() == pytest.approx((x1 - x0) * (y1 - y0))


def test_crop_outside_the_image_is_refused():
    with pytest.raises(ValueError, match="does not overlap"):
        crop(np.zeros((10, 10, 3), np.uint8), (20, 20, 30, 30))


def test_subject_box_covers_the_true_mask_with_the_model_aspect(sim_small):
    _, truth, geometry = sim_small
    for cam, m in truth["masks"].items():
        x0, y0, x1, y1 = subject_box(geometry, cam, (400, 300), aspect_wh=1.0)
        assert x1 - x0 == pytest.approx(y1 - y0, abs=2)
        ys, xs = np.nonzero(m >= 128)
        assert x0 <= xs.min() and xs.max() < x1 and y0 <= ys.min() and ys.max() < y1
    assert subject_box(None, None, (400, 300)) == (0, 0, 400, 300)


def test_subject_box_stays_inside_and_distrusts_a_huge_subject(sim_small):
    import copy

    from viewsynth.scene import Cylinder

    _, truth, geometry = sim_small
    edge = copy.deepcopy(geometry)
    cam = edge.cameras["cam00"]
    # foreground points only near the left edge of cam00: the square box is shifted, not padded
    uv = np.c_[np.random.default_rng(0).uniform(2, 60, 50), np.random.default_rng(1).uniform(100, 200, 50)]
    rays = np.c_[uv, np.ones(50)] @ np.linalg.inv(cam.K).T
    edge.points = cam.R.T @ (rays * 3.0 - cam.t).T
    edge.points = edge.points.T
    edge.labels = np.ones(50, np.int8)
    x0, y0, x1, y1 = subject_box(edge, "cam00", (400, 300), aspect_wh=1.0)
    assert x0 == 0 and 0 <= y0 and x1 <= 400 and y1 <= 300 and abs((x1 - x0) - (y1 - y0)) <= 2
    # a proxy far larger than the frame (a failed clustering) gives the whole frame
    big = copy.deepcopy(geometry)
    big.points, big.labels = np.zeros((0, 3)), np.zeros(0, np.int8)
    big.cylinder = Cylinder(geometry.cylinder.center, geometry.cylinder.axis, 3.0, 3.0)
    assert subject_box(big, "cam01", (400, 300), aspect_wh=1.0) == (0, 0, 400, 300)


# --- model errors --------------------------------------------------------------------------

def test_missing_model_says_to_install(tmp_path, monkeypatch):
    monkeypatch.setenv("FREEZEFRAME_MODELS", str(tmp_path / "nothing"))
    with pytest.raises(ModelError, match="freezeframe models install"):
        make_segmenter("selfie")


def test_corrupt_model_says_to_install(tmp_path):
    bad = tmp_path / "selfie_segmentation.onnx"
    bad.write_bytes(b"this is not an onnx model")
    with pytest.raises(ModelError, match="freezeframe models install"):
        make_segmenter("selfie", bad)


def test_cli_missing_model_is_a_user_error(tmp_path, monkeypatch, capsys):
    from nodes.cli import main

    monkeypatch.setenv("FREEZEFRAME_MODELS", str(tmp_path / "nothing"))
    code = main(["bench", "texture", "--json"])
    assert code == 1
    err = capsys.readouterr().err
    assert "freezeframe models install" in err and err.count("\n") == 1


# --- the selfie model ----------------------------------------------------------------------

def test_selfie_mask_has_the_input_size_with_and_without_crop(models_dir, sim_small):
    shot, _, geometry = sim_small
    seg = make_segmenter("selfie", models_dir / "selfie_segmentation.onnx")
    img = _read(shot / "frames" / "cam01.jpg")
    for geo in (None, geometry):
        r = segment_image(img, seg, geo, "cam01")
        assert r.mask.shape == r.alpha.shape == img.shape[:2]
        assert r.mask.dtype == np.float32 and 0 <= r.mask.min() and r.mask.max() <= 1
    assert r.box != (0, 0, 400, 300)  # the geometry's crop was used


@pytest.mark.skipif(not POSE2SIM.is_dir(), reason=f"{POSE2SIM} is absent (shared data)")
def test_selfie_finds_the_pose2sim_person(models_dir):
    seg = make_segmenter("selfie", models_dir / "selfie_segmentation.onnx")
    img, _ = read_video_frame(POSE2SIM / "cam03.mp4", 30)
    m = segment_image(img, seg).mask >= 0.5
    assert m.shape == img.shape[:2]
    assert 0.02 < m.mean() < 0.15  # one person, standing, in a 1088x1920 portrait frame
    ys, xs = np.nonzero(m)
    assert ys.max() - ys.min() > 2 * (xs.max() - xs.min()) * 0.8  # taller than wide


def _cyan_cap(img):
    """The Pose2Sim subject's cyan swimming cap: the largest saturated-cyan part of the frame."""
    import cv2

    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    cyan = ((hsv[..., 0] >= 85) & (hsv[..., 0] <= 100) & (hsv[..., 1] >= 150) & (hsv[..., 2] >= 80)).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(cv2.morphologyEx(cyan, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)))
    assert n > 1, "no cyan cap in the frame"
    return lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))


@pytest.mark.skipif(not POSE2SIM.is_dir(), reason=f"{POSE2SIM} is absent (shared data)")
def test_pose_model_keeps_the_pose2sim_head_the_selfie_model_cuts_off(models_dir):
    # Frame 30, no geometry (both models with their second pass around the first mask): in
    # cam02-04 the head with its cyan cap is at the top of the body, and in cam04 a raised fist
    # is above it. The cap (about 60-90 px across in these 1088x1920 frames) must lie in the
    # pose mask (measured: all of it in the 3 views; the selfie model: none of it), and in cam04
    # the pose mask must reach higher than the selfie mask by more than a head (1/8 of the
    # body's height; measured 174 px against a bound of 100).
    from viewsynth.segment import OnnxSpec

    selfie_spec = OnnxSpec(input_size_wh=(256, 256), layout="nhwc", output="prob", refine=True)
    selfie = make_segmenter("selfie", models_dir / "selfie_segmentation.onnx", selfie_spec)
    pose = make_segmenter("pose", models_dir / "pose_segmentation.onnx")
    assert pose.spec.refine and pose.spec.output == "logit"
    for cam in ("cam02", "cam03", "cam04"):
        img, _ = read_video_frame(POSE2SIM / f"{cam}.mp4", 30)
        cap = _cyan_cap(img)
        m_pose, m_selfie = segment_image(img, pose).mask >= 0.5, segment_image(img, selfie).mask >= 0.5
        assert m_pose[cap].mean() > 0.9, cam
        assert m_selfie[cap].mean() < 0.5, cam  # what the pose model is for
        assert 0.02 < m_pose.mean() < 0.15, cam  # one person, not the room
        if cam == "cam04":
            ys_pose, ys_selfie = np.nonzero(m_pose.any(axis=1))[0], np.nonzero(m_selfie.any(axis=1))[0]
            head_px = (ys_pose.max() - ys_pose.min()) / 8
            assert ys_selfie.min() - ys_pose.min() > head_px


@pytest.mark.skipif(not POSE2SIM.is_dir(), reason=f"{POSE2SIM} is absent (shared data)")
def test_the_selfie_segmenter_s_background_hole_holds_the_cap_its_mask_cuts_off(models_dir, monkeypatch, tmp_path):
    # Pose2Sim cam02, frame 30: the selfie mask lacks the cyan cap; the hole the background is
    # inpainted over is its union with the pose mask, so the background keeps no floating cap (it
    # did: a second cap behind the person in the video), and the subject's mask is the selfie
    # model's, to which the head join (``HOLE_JOIN_TOP``) only adds (here, on the whole frame
    # without the geometry's crop, the joined cap stays under one half).
    import cv2

    from pipeline.texture import texture_camera

    monkeypatch.setenv("FREEZEFRAME_MODELS", str(models_dir))
    img, _ = read_video_frame(POSE2SIM / "cam02.mp4", 30)
    cap = _cyan_cap(img)
    seg = segment_image(img, make_segmenter("selfie"))
    plain = segment_image(img, make_segmenter("selfie", models_dir / "selfie_segmentation.onnx"))
    assert plain.hole is None and (plain.mask[cap] >= 0.5).mean() < 0.5
    assert (seg.hole[cap] >= 0.5).mean() > 0.9
    assert np.all(seg.mask >= plain.mask), "the join only adds to the selfie mask"
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "cam02.jpg"), img[:, :, ::-1].copy())
    bg = texture_camera(tmp_path, "cam02", None, make_segmenter("selfie"), inpaint="telea")["textures"].background
    hsv = cv2.cvtColor(bg, cv2.COLOR_RGB2HSV)[cap]
    cyan = (hsv[:, 0] >= 85) & (hsv[:, 0] <= 100) & (hsv[:, 1] >= 150)
    assert cyan.mean() < 0.05, "the cap is inpainted over"


def test_auto_prefers_the_selfie_model_and_takes_pose_where_it_alone_is_installed(models_dir, monkeypatch):
    from viewsynth.segment import installed_person_model

    monkeypatch.setenv("FREEZEFRAME_MODELS", str(models_dir))
    assert installed_person_model() == "selfie"  # PERSON_MODELS: selfie first (measured end to end)
    assert make_segmenter("auto").person.name == "selfie"
    assert make_segmenter("pose").name == "pose"
    (models_dir.parent / "pose_only").mkdir(exist_ok=True)
    (models_dir.parent / "pose_only" / "pose_segmentation.onnx").write_bytes(
        (models_dir / "pose_segmentation.onnx").read_bytes())
    monkeypatch.setenv("FREEZEFRAME_MODELS", str(models_dir.parent / "pose_only"))
    assert installed_person_model() == "pose" and make_segmenter("auto").person.name == "pose"


def test_a_crop_that_cuts_the_subject_is_grown_on_that_side():
    from viewsynth.segment import cut_sides, grow_cut_box

    mask = np.zeros((400, 300), np.float32)
    mask[50:300, 100:160] = 1.0  # a tall subject whose top is above the crop
    box = (60, 120, 220, 360)
    assert cut_sides(mask, box) == ["top"]
    grown = grow_cut_box(mask, box, (300, 400))
    assert grown[1] < 120 and grown[3] >= 360 and grown[0] <= 60 and grown[2] >= 220
    assert cut_sides(mask, grown) == []  # 0.35 of 240 px takes the top up to 36 px, past the subject's 50
    assert grow_cut_box(mask, grown, (300, 400)) is None
    # a side on the image's own edge cuts nothing: the subject leaves the frame there
    leaving = np.zeros_like(mask)
    leaving[0:300, 100:160] = 1.0
    assert cut_sides(leaving, (60, 0, 220, 360)) == []
    # a few stray pixels on an edge (under 2 % of it) are not the subject going on
    stray = np.zeros_like(mask)
    stray[120, 100:102] = 1.0
    assert cut_sides(stray, box) == []


# --- any ONNX model through its options ----------------------------------------------------

def _tiny_model(path, layout: str):
    """An ONNX 'segmenter' whose subject score is (red - 0.5) * 20, as 2-class softmax logits."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    shape = [1, 3, 32, 32] if layout == "nchw" else [1, 32, 32, 3]
    axis = 1 if layout == "nchw" else 3
    nodes = [
        helper.make_node("Split", ["x", "split"], ["r", "g", "b"], axis=axis),
        helper.make_node("Sub", ["r", "half"], ["rc"]),
        helper.make_node("Mul", ["rc", "twenty"], ["fg"]),
        helper.make_node("Mul", ["rc", "zero"], ["bg"]),
        helper.make_node("Concat", ["bg", "fg"], ["y"], axis=axis),
    ]
    inits = [numpy_helper.from_array(np.array([1, 1, 1], np.int64), "split"),
             numpy_helper.from_array(np.array(0.5, np.float32), "half"),
             numpy_helper.from_array(np.array(20.0, np.float32), "twenty"),
             numpy_helper.from_array(np.array(0.0, np.float32), "zero")]
    out_shape = [1, 2, 32, 32] if layout == "nchw" else [1, 32, 32, 2]
    g = helper.make_graph(nodes, "tiny", [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, out_shape)], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))


@pytest.mark.parametrize("layout", ["nchw", "nhwc"])
def test_generic_onnx_model_with_softmax_output(tmp_path, layout):
    path = tmp_path / f"tiny_{layout}.onnx"
    _tiny_model(path, layout)
    seg = make_segmenter("onnx", path, OnnxSpec(layout=layout, output="softmax", channel=1))
    assert seg.size_wh == (32, 32)  # read from the model
    img = np.zeros((120, 160, 3), np.uint8)
    img[:, 80:, 0] = 255  # right half red: the 'subject'
    m = segment_image(img, seg).mask
    assert m.shape == (120, 160)
    assert m[:, :70].max() < 0.05 and m[:, 90:].min() > 0.95


def test_generic_onnx_wrong_layout_is_reported(tmp_path):
    path = tmp_path / "tiny.onnx"
    _tiny_model(path, "nchw")
    with pytest.raises(ModelError, match="channels"):
        make_segmenter("onnx", path, OnnxSpec(layout="nhwc"))


# --- GrabCut from geometry -----------------------------------------------------------------

def test_geometry_grabcut_matches_the_true_mask(sim_small):
    shot, truth, geometry = sim_small
    seg = make_segmenter("geometry")
    ious = []
    for cam in ("cam00", "cam03"):
        m = segment_image(_read(shot / "frames" / f"{cam}.jpg"), seg, geometry, cam).mask >= 0.5
        t = truth["masks"][cam] >= 128
        ious.append((m & t).sum() / (m | t).sum())
    assert min(ious) > 0.8


def test_geometry_segmenter_needs_geometry():
    with pytest.raises(ValueError, match="geometry"):
        segment_image(np.zeros((30, 40, 3), np.uint8), make_segmenter("geometry"))


# --- feathering ----------------------------------------------------------------------------

def test_feather_is_soft_on_the_border_and_hard_without_radius():
    m = np.zeros((50, 50), np.float32)
    m[:, 25:] = 0.9
    a = feather(m, 4.0)
    assert a[:, :15].max() < 0.01 and a[:, 36:].min() > 0.99
    assert 0.3 < a[25, 24] < 0.7 or 0.3 < a[25, 25] < 0.7
    assert set(np.unique(feather(m, 0))) == {0.0, 1.0}


def test_auto_falls_back_to_grabcut_where_the_person_model_sees_no_one(models_dir, sim_small):
    shot, truth, geometry = sim_small
    seg = make_segmenter("auto", models_dir / "selfie_segmentation.onnx")
    img = _read(shot / "frames" / "cam02.jpg")
    r = segment_image(img, seg, geometry, "cam02")
    assert r.backend == "geometry"  # a textured cylinder is not a person
    t = truth["masks"]["cam02"] >= 128
    m = r.mask >= 0.5
    assert (m & t).sum() / (m | t).sum() > 0.8
    assert segment_image(img, seg).backend == "selfie"  # without geometry there is nothing to fall back to


def test_join_touching_parts_takes_a_cut_off_head_not_a_patch_far_away():
    from viewsynth.segment import join_touching_parts

    body = np.zeros((200, 100), np.float32)
    body[60:190, 30:70] = 1.0
    other = np.zeros_like(body)
    other[30:61, 40:60] = 0.9  # the head, touching the body's top
    other[5:15, 80:95] = 1.0  # background far from the person
    other[60:190, 30:70] = 1.0  # the body again
    joined = join_touching_parts(body, other)
    assert (joined[30:60, 40:60] == np.float32(0.9)).all()
    assert (joined[5:15, 80:95] == 0).all()
    # a touching part as large as the body is not a missing limb
    big = other.copy()
    big[60:190, 70:100] = 1.0
    assert (join_touching_parts(body, big)[60:190, 75:100] == 0).all()
    assert (join_touching_parts(np.zeros_like(body), other) == 0).all()


def _body_head_hand():
    """A body (rows 60-190), a head on its top (rows 30-60), a raised arm beside it (rows 25-60)
    and a hand along the body's side (rows 120-160), the last three only in the second mask."""
    body = np.zeros((200, 100), np.float32)
    body[60:190, 30:70] = 1.0
    other = body.copy()
    other[30:61, 40:60] = 0.9  # the head
    other[25:61, 70:76] = 0.7  # a raised arm, touching the body's shoulder
    other[120:160, 70:76] = 0.8  # a hand hanging beside the body
    return body, other


def test_part_roundness_of_a_disc_a_square_and_a_limb():
    import cv2

    from viewsynth.segment import part_roundness

    disc = np.zeros((100, 100), np.uint8)
    cv2.circle(disc, (50, 50), 30, 1, -1)
    assert part_roundness(disc > 0) > 0.98
    square = np.zeros((100, 100), bool)
    square[20:60, 30:70] = True
    assert part_roundness(square) > 0.99
    limb = np.zeros((100, 100), bool)
    limb[10:90, 40:48] = True  # 80 x 8: axes' ratio 0.1
    assert abs(part_roundness(limb) - 0.1) < 0.01
    assert part_roundness(np.zeros((5, 5), bool)) == 0.0


def test_join_touching_parts_top_share_takes_the_head_and_not_a_hand_along_the_body():
    from viewsynth.segment import join_touching_parts

    body, other = _body_head_hand()
    everything = join_touching_parts(body, other)
    assert (everything[120:160, 70:76] == np.float32(0.8)).all()
    # rows 25-189: head centre 0.12, raised arm 0.11, hand 0.70
    top = join_touching_parts(body, other, top_share=0.3)
    assert (top[30:60, 40:60] == np.float32(0.9)).all() and (top[25:60, 70:76] == np.float32(0.7)).all()
    assert (top[120:160, 70:76] == 0).all()
    assert (join_touching_parts(body, other, top_share=0.05)[30:60, 40:60] == 0).all()
    head = join_touching_parts(body, other, top_share=0.3, min_roundness=0.5)  # head 0.65, arm 0.17
    assert (head[30:60, 40:60] == np.float32(0.9)).all()
    assert (head[25:60, 70:76] == 0).all() and (head[120:160, 70:76] == 0).all()


class _Fixed:
    """A segmenter backend that answers a fixed mask (and a hole, like ``HoleSegmenter``)."""

    name = "fixed"

    def __init__(self, *answer):
        self.answer = answer

    def segment(self, image, geometry=None, cam=None):
        return self.answer


def test_hole_segmenter_joins_the_top_parts_into_the_subject_and_person_takes_its_mask():
    from viewsynth.segment import HoleSegmenter, PersonSegmenter

    body, other = _body_head_hand()
    box = (0, 0, 100, 200)
    image = np.zeros((200, 100, 3), np.uint8)
    plain = HoleSegmenter(_Fixed(body, box), _Fixed(other, box))
    mask, _, hole = plain.segment(image)
    assert (mask == body).all() and (hole == np.maximum(body, other)).all()
    mask, _, hole = HoleSegmenter(_Fixed(body, box), _Fixed(other, box), join_top=0.3,
                                  join_min_roundness=0.5).segment(image)
    assert (mask[30:60, 40:60] == np.float32(0.9)).all()
    assert (mask[25:60, 70:76] == 0).all() and (mask[120:160, 70:76] == 0).all()
    assert (hole == np.maximum(body, other)).all()
    # the person segmenter over a primary that also answers its hole (the selfie model's HoleSegmenter)
    mask, got_box = PersonSegmenter(plain, _Fixed(other, box)).segment(image)
    assert got_box == box and (mask[30:60, 40:60] == np.float32(0.9)).all()


def test_bench_quality_s_evaluation_mask_is_the_selfie_model_alone(models_dir):
    """``bench.quality._selfie_silhouette`` names the selfie model's file, so ``make_segmenter``
    builds no ``HoleSegmenter`` and the evaluation region does not follow the pipeline's subject
    mask (``HOLE_JOIN_TOP``)."""
    import viewsynth.segment as S
    from bench.quality import _selfie_silhouette

    if not S.default_model_path(S.HOLE_MODEL).is_file():
        pytest.skip(f"the hole model {S.HOLE_MODEL} is not installed")
    img = read_video_frame(POSE2SIM / "cam02.mp4", 30)[0]
    plain = S.OnnxSegmenter(S.default_model_path("selfie"), S.SELFIE_SPEC, name="selfie")
    want = (np.clip(segment_image(img, plain).mask, 0, 1) * 255 + 0.5).astype(np.uint8)
    before = S.HOLE_JOIN_TOP
    try:
        S.HOLE_JOIN_TOP = 0.3
        assert isinstance(make_segmenter("selfie"), S.HoleSegmenter)
        assert (_selfie_silhouette(img) == want).all()
    finally:
        S.HOLE_JOIN_TOP = before
