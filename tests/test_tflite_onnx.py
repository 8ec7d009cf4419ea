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
    d, _ = models
    manifest = json.loads((d / "manifest.json").read_text())
    for key in ("selfie", "selfie_landscape"):
        onnx_path = d / {"selfie": "selfie_segmentation.onnx", "selfie_landscape": "selfie_segmentation_landscape.onnx"}[key]
        assert hashlib.sha256(onnx_path.read_bytes()).hexdigest() == manifest["onnx_sha256"][key]
        assert manifest["max_abs_diff"][key] <= 1e-4
    assert hashlib.sha256((d / "selfie.tflite").read_bytes()).hexdigest() == \
        "9ee168ec7c8f2a16c56fe8e1cfbc514974cbbb7e434051b455635f1bd1462f5c"


@pytest.mark.parametrize("name", ["selfie", "selfie_landscape"])
def test_onnx_agrees_with_reference_on_random_inputs(models, name):
    import onnxruntime as ort

    d, _ = models
    onnx_file = {"selfie": "selfie_segmentation.onnx", "selfie_landscape": "selfie_segmentation_landscape.onnx"}[name]
    sess = ort.InferenceSession(str(d / onnx_file), providers=["CPUExecutionProvider"])
    ref = TFLiteReference((d / f"{name}.tflite").read_bytes())
    shape = ref.input_shapes[0]
    assert list(sess.get_inputs()[0].shape) == list(shape)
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
        want = ref.run(x)[0]
        assert got.shape == want.shape == (1, h, w, 1)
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
    assert "selfie_segmentation.onnx" in out and "max |ONNX - reference|" in out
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
