"""The TFLite -> ONNX converter, its numpy reference, and ``freezeframe models install``."""

from __future__ import annotations

import ast
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.tflite_reference import (
    TFLiteReference,
    conv2d,
    depthwise_conv2d,
    installed_models,
    pad,
    resize_bilinear,
    transpose_conv_bias,
)

pytestmark = pytest.mark.unit


@pytest.fixture(scope="session")
def models():
    d, wheel, reason = installed_models()
    if d is None:
        pytest.skip(reason)
    return d, wheel


# --- the reference's operators against independent implementations ------------------------

def test_reference_resize_half_pixel_matches_opencv():
    rng = np.random.default_rng(1)
    x = rng.random((1, 16, 16, 3))
    got = resize_bilinear(x, (32, 32), align_corners=False, half_pixel=True)[0]
    want = cv2.resize(x[0].astype(np.float32), (32, 32), interpolation=cv2.INTER_LINEAR)
    assert np.abs(got - want).max() < 1e-5


def test_reference_conv_same_padding_matches_filter2d():
    rng = np.random.default_rng(2)
    x = rng.random((1, 9, 11, 1))
    w = rng.random((1, 3, 3, 1))
    got = conv2d(x, w, None, (1, 1), (1, 1), padding=0)[0, :, :, 0]
    want = cv2.filter2D(x[0, :, :, 0], cv2.CV_64F, w[0, :, :, 0], borderType=cv2.BORDER_CONSTANT)
    assert np.abs(got - want).max() < 1e-9
    # stride 2 SAME: TensorFlow puts the extra padding at the end, so output[i] = full[2 i].
    got2 = conv2d(x, w, None, (2, 2), (1, 1), padding=0)[0, :, :, 0]
    assert got2.shape == (5, 6)
    # 9 and 11 rows/cols: the total pad is 2 (1 before), so output i is centred on input 2 i.
    assert np.abs(got2 - want[0::2, 0::2]).max() < 1e-9


def test_reference_depthwise_is_per_channel_conv():
    rng = np.random.default_rng(3)
    x = rng.random((1, 8, 8, 2))
    w = rng.random((1, 3, 3, 2))
    got = depthwise_conv2d(x, w, None, (1, 1), (1, 1), padding=0, multiplier=1)
    for c in range(2):
        want = cv2.filter2D(x[0, :, :, c], cv2.CV_64F, w[0, :, :, c], borderType=cv2.BORDER_CONSTANT)
        assert np.abs(got[0, :, :, c] - want).max() < 1e-9


def test_reference_transpose_conv_kernel_equal_stride_tiles_the_kernel():
    x = np.zeros((1, 2, 2, 1))
    x[0, 1, 0, 0] = 2.0
    w = np.arange(4, dtype=float).reshape(1, 2, 2, 1)
    y = transpose_conv_bias(x, w, np.array([0.5]), (2, 2), padding_c_enum=1)
    assert y.shape == (1, 4, 4, 1)
    assert np.allclose(y[0, 2:4, 0:2, 0], 2.0 * w[0, :, :, 0] + 0.5)
    assert np.allclose(y[0, 0:2, :, 0], 0.5)


def test_reference_pad_matches_copymakeborder():
    rng = np.random.default_rng(4)
    x = rng.random((1, 5, 7, 3))
    got = pad(x, np.array([[0, 0], [1, 2], [3, 0], [0, 0]], np.int32))
    want = cv2.copyMakeBorder(x[0], 1, 2, 3, 0, cv2.BORDER_CONSTANT, value=(0, 0, 0))
    assert got.shape == (1, 8, 10, 3)
    assert np.array_equal(got[0], want)


def test_reference_strided_dilated_conv_matches_filter2d():
    # The taps' slicing: stride 2 and dilation 2 are sub-samplings of the full stride-1 result.
    rng = np.random.default_rng(5)
    x = rng.random((1, 13, 12, 1))
    w = rng.random((1, 3, 3, 1))
    full = cv2.filter2D(x[0, :, :, 0], cv2.CV_64F, w[0, :, :, 0], borderType=cv2.BORDER_CONSTANT)
    assert np.abs(conv2d(x, w, None, (2, 2), (1, 1), padding=1)[0, :, :, 0] - full[1:-1:2, 1:-1:2]).max() < 1e-9
    wd = np.zeros((1, 5, 5, 1))
    wd[0, ::2, ::2] = w[0]  # a 3x3 kernel at dilation 2 is the 5x5 kernel with zeros between
    want = cv2.filter2D(x[0, :, :, 0], cv2.CV_64F, wd[0, :, :, 0], borderType=cv2.BORDER_CONSTANT)
    assert np.abs(conv2d(x, w, None, (1, 1), (2, 2), padding=0)[0, :, :, 0] - want).max() < 1e-9
    dw = depthwise_conv2d(x, w, None, (1, 1), (2, 2), padding=0, multiplier=1)
    assert np.abs(dw[0, :, :, 0] - want).max() < 1e-9


def _tiny_tflite(pads, shapes) -> bytes:
    """A TFLite model: input x (1, 5, 4, 3) -> PAD(pads) -> p, then one RESHAPE of p per entry of
    ``shapes``, each a graph output named ``r0``, ``r1``, ... (flatbuffers built by hand)."""
    from importlib import import_module

    import flatbuffers

    # the modules (tflite's __init__ binds each name to its class)
    B, M, O, OC, SG, T = (import_module(f"tflite.{n}") for n in ("Buffer", "Model", "Operator", "OperatorCode",
                                                                 "SubGraph", "Tensor"))

    b = flatbuffers.Builder(1024)

    def ivec(start, vals):
        start(b, len(vals))
        for v in reversed(vals):
            b.PrependInt32(int(v))
        return b.EndVector()

    pads = np.asarray(pads, np.int32)
    p_shape = [1 + pads[0].sum(), 5 + pads[1].sum(), 4 + pads[2].sum(), 3 + pads[3].sum()]
    consts = [pads.tobytes()] + [np.asarray(sh, np.int32).tobytes() for sh in shapes]
    # tensors: 0 x, 1 pads, 2 p, then per reshape: its shape constant and its output
    specs = [("x", [1, 5, 4, 3], 0, 0), ("pads", [4, 2], 2, 1), ("p", p_shape, 0, 0)]
    for k, sh in enumerate(shapes):
        specs += [(f"s{k}", [len(sh)], 2, 2 + k), (f"r{k}", list(sh), 0, 0)]
    buffers = []
    for data in [b""] + consts:  # buffer 0 is the empty one, by TFLite convention
        vec = b.CreateNumpyVector(np.frombuffer(data, np.uint8)) if data else None
        B.BufferStart(b)
        if vec is not None:
            B.BufferAddData(b, vec)
        buffers.append(B.BufferEnd(b))
    tensors = []
    for name, shape, ttype, buf in specs:
        nm, shp = b.CreateString(name), ivec(T.TensorStartShapeVector, shape)
        T.TensorStart(b)
        T.TensorAddName(b, nm)
        T.TensorAddShape(b, shp)
        T.TensorAddType(b, ttype)
        T.TensorAddBuffer(b, buf)
        tensors.append(T.TensorEnd(b))
    codes = []
    for code in (34, 22):  # PAD, RESHAPE
        OC.OperatorCodeStart(b)
        OC.OperatorCodeAddDeprecatedBuiltinCode(b, code)
        OC.OperatorCodeAddBuiltinCode(b, code)
        codes.append(OC.OperatorCodeEnd(b))
    ops = []
    for opcode, ins, outs in [(0, [0, 1], [2])] + [(1, [2, 3 + 2 * k], [4 + 2 * k]) for k in range(len(shapes))]:
        iv, ov = ivec(O.OperatorStartInputsVector, ins), ivec(O.OperatorStartOutputsVector, outs)
        O.OperatorStart(b)
        O.OperatorAddOpcodeIndex(b, opcode)
        O.OperatorAddInputs(b, iv)
        O.OperatorAddOutputs(b, ov)
        ops.append(O.OperatorEnd(b))

    def tvec(start, items):
        start(b, len(items))
        for it in reversed(items):
            b.PrependUOffsetTRelative(it)
        return b.EndVector()

    tv, opv = tvec(SG.SubGraphStartTensorsVector, tensors), tvec(SG.SubGraphStartOperatorsVector, ops)
    inv = ivec(SG.SubGraphStartInputsVector, [0])
    outv = ivec(SG.SubGraphStartOutputsVector, [4 + 2 * k for k in range(len(shapes))])
    SG.SubGraphStart(b)
    SG.SubGraphAddTensors(b, tv)
    SG.SubGraphAddInputs(b, inv)
    SG.SubGraphAddOutputs(b, outv)
    SG.SubGraphAddOperators(b, opv)
    sg = SG.SubGraphEnd(b)
    cv_, sgv, bv = tvec(M.ModelStartOperatorCodesVector, codes), tvec(M.ModelStartSubgraphsVector, [sg]), \
        tvec(M.ModelStartBuffersVector, buffers)
    M.ModelStart(b)
    M.ModelAddVersion(b, 3)
    M.ModelAddOperatorCodes(b, cv_)
    M.ModelAddSubgraphs(b, sgv)
    M.ModelAddBuffers(b, bv)
    b.Finish(M.ModelEnd(b), file_identifier=b"TFL3")
    return bytes(b.Output())


def test_pad_and_reshape_convert_as_the_reference_computes():
    import onnxruntime as ort

    from viewsynth.tflite_onnx import convert_tflite

    pads = [[0, 0], [1, 2], [2, 0], [0, 1]]  # padded (1, 8, 6, 4): rows, columns and a channel
    shapes = [(1, 192), (1, 4, 12, 4), (1, 6, 8, 4)]  # flattening, and two rank-4 regroupings
    data = _tiny_tflite(pads, shapes)
    x = np.random.default_rng(6).random((1, 5, 4, 3), dtype=np.float32)
    ref = TFLiteReference(data)
    want = ref.run(x, tensors=("p",))
    assert np.array_equal(want[-1][0, 1:6, 2:6, :3], x[0]) and want[-1][0, 0].max() == 0 and want[-1][..., 3].max() == 0
    assert np.array_equal(want[0].ravel(), want[-1].ravel())  # RESHAPE keeps TFLite's (NHWC) element order
    model, report = convert_tflite(data)
    assert report.op_counts == {"PAD": 1, "RESHAPE": 3}
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"x": x})
    for w, g in zip(want[:3], got):
        assert w.shape == g.shape and np.array_equal(w, g)  # padding and reordering are exact
    # Only the outputs asked for, in that order, and only the operators they need.
    model, report = convert_tflite(data, outputs=("r2",))
    assert report.op_counts == {"PAD": 1, "RESHAPE": 1} and report.output_shapes == [[1, 6, 8, 4]]
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    assert [o.name for o in sess.get_outputs()] == ["r2"]
    assert np.array_equal(sess.run(None, {"x": x})[0], want[2])


def test_converter_refuses_an_output_the_graph_does_not_have():
    from viewsynth.tflite_onnx import ConversionError, convert_tflite

    with pytest.raises(ConversionError, match="not among the graph's outputs"):
        convert_tflite(_tiny_tflite([[0, 0]] * 4, [(1, 60)]), outputs=("p",))


def test_reference_shares_no_code_with_the_converter():
    import viewsynth.tflite_reference as ref

    tree = ast.parse(Path(ref.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            imported.add(node.module or "")
    assert not any("tflite_onnx" in m or m.startswith("onnx") for m in imported), imported


# --- conversion end to end ---------------------------------------------------------------

def test_converter_rejects_garbage():
    from viewsynth.tflite_onnx import ConversionError, convert_tflite

    with pytest.raises(ConversionError):
        convert_tflite(b"\x00" * 64)


def test_install_writes_verified_models(models):
    from nodes.models import CONVERSIONS, TFLITE_SOURCES
    from viewsynth.segment import MODEL_FILES

    d, _ = models
    manifest = json.loads((d / "manifest.json").read_text())
    assert set(manifest["onnx_sha256"]) == {"selfie", "selfie_landscape", "pose"}
    for key in manifest["onnx_sha256"]:
        onnx_path = d / MODEL_FILES[key]
        assert hashlib.sha256(onnx_path.read_bytes()).hexdigest() == manifest["onnx_sha256"][key]
        assert manifest["max_abs_diff"][key] <= 1e-4
        assert manifest["max_logit_rel_diff"][key] <= CONVERSIONS[key].logit_rtol
        assert hashlib.sha256((d / f"{key}.tflite").read_bytes()).hexdigest() == TFLITE_SOURCES[key][2]
    assert hashlib.sha256((d / "selfie.tflite").read_bytes()).hexdigest() == \
        "9ee168ec7c8f2a16c56fe8e1cfbc514974cbbb7e434051b455635f1bd1462f5c"


def test_pose_model_keeps_only_the_mask_and_the_presence_flag(models):
    import onnx

    d, _ = models
    m = onnx.load(str(d / "pose_segmentation.onnx"))
    outs = [(o.name, [v.dim_value for v in o.type.tensor_type.shape.dim]) for o in m.graph.output]
    assert outs == [("Identity_2", [1, 256, 256, 1]), ("Identity_1", [1, 1])]  # the landmark heads are left out


@pytest.mark.parametrize("name", ["selfie", "selfie_landscape", "pose"])
def test_onnx_agrees_with_reference_on_random_inputs(models, name):
    import onnxruntime as ort

    from nodes.models import CONVERSIONS
    from viewsynth.segment import MODEL_FILES

    d, _ = models
    sess = ort.InferenceSession(str(d / MODEL_FILES[name]), providers=["CPUExecutionProvider"])
    ref = TFLiteReference((d / f"{name}.tflite").read_bytes())
    shape = ref.input_shapes[0]
    assert list(sess.get_inputs()[0].shape) == list(shape)
    mask_name = sess.get_outputs()[0].name
    n_graph = len(ref.g.OutputsAsNumpy())
    rng = np.random.default_rng(7)
    _, h, w, _ = shape
    inputs = [
        rng.random(shape, dtype=np.float32),  # uniform noise
        # smooth random images: blobs of colour at several scales (outputs away from 0 and 1)
        np.clip(cv2.resize(rng.random((h // 16, w // 16, 3), dtype=np.float32), (w, h), interpolation=cv2.INTER_CUBIC),
                0, 1)[None],
    ]
    for x in inputs:
        got = sess.run(None, {sess.get_inputs()[0].name: x})[0]
        want = ref.run(x, tensors=(mask_name,))[n_graph]
        assert got.shape == want.shape == (1, h, w, 1)
        if CONVERSIONS[name].logit_outputs:  # the pose model's mask is logits (up to ~1700)
            assert float(np.abs(got - want).max()) <= CONVERSIONS[name].logit_rtol * float(np.abs(want).max())
        else:
            assert float(np.abs(got - want).max()) <= 1e-4


def test_converted_model_finds_the_astronaut(models):
    from skimage import data

    from viewsynth.segment import make_segmenter, segment_image

    d, _ = models
    seg = make_segmenter("selfie", d / "selfie_segmentation.onnx")
    img = data.astronaut()
    m = segment_image(img, seg).mask >= 0.5
    x0, y0, x1, y1 = 15, 10, 505, 512  # the person with the helmet she holds (bench_texture.ASTRONAUT_BOX)
    inside = m[y0:y1, x0:x1].sum()
    assert inside / m.sum() > 0.95
    assert inside / ((x1 - x0) * (y1 - y0)) > 0.4
    # the sky-blue top-right corner (shuttle backdrop) is background
    assert m[:60, 440:].mean() < 0.1


def test_models_install_command_reports_and_is_idempotent(models, tmp_path, capsys):
    from nodes.cli import main

    _, wheel = models
    assert main(["models", "install", "--dest", str(tmp_path), "--wheel", str(wheel)]) == 0
    out = capsys.readouterr().out
    assert "selfie_segmentation.onnx" in out and "pose_segmentation.onnx" in out and "max |ONNX - reference|" in out
    before = (tmp_path / "selfie_segmentation.onnx").stat().st_mtime_ns
    assert main(["models", "install", "--dest", str(tmp_path), "--wheel", str(wheel)]) == 0
    assert (tmp_path / "selfie_segmentation.onnx").stat().st_mtime_ns == before


def test_models_install_rejects_a_wheel_without_the_model(tmp_path, capsys):
    import zipfile

    from nodes.cli import main

    bad = tmp_path / "mediapipe-0.10.21-cp311-cp311-manylinux_2_28_x86_64.whl"
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr("mediapipe/__init__.py", "")
    assert main(["models", "install", "--dest", str(tmp_path / "m"), "--wheel", str(bad)]) == 1
    assert "selfie_segmentation.tflite" in capsys.readouterr().err
