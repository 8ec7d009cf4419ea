"""``freezeframe models install``: fetch, verify, convert and cache the segmentation models.

The person-segmentation networks found in a registry package are MediaPipe's, shipped inside
the ``mediapipe==0.10.21`` wheels (Apache-2.0): the selfie segmenter (two variants) and the
BlazePose GHUM "full" landmark model, whose third output is a full-body segmentation mask.
The installer downloads that one wheel without its dependencies (``pip download --no-deps``,
pinned to one version, Python version and platform, so it works from any host), reads the
``.tflite`` files out of it as a zip (mediapipe is never installed or imported), checks their
sha256, converts them to ONNX (``viewsynth.tflite_onnx``; of the pose model only the mask and
the pose-presence flag are kept), checks the ONNX against the independent numpy interpreter of
the TFLite graph (``viewsynth.tflite_reference``) on fixed inputs, and writes the files into
the model cache with a ``manifest.json``.

Cache folder: ``$FREEZEFRAME_MODELS`` if set, else ``$XDG_CACHE_HOME/freezeframe/models``,
else ``~/.cache/freezeframe/models`` (``viewsynth.segment.models_dir``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from viewsynth.camera import write_atomic
from viewsynth.segment import MODEL_FILES, models_dir

log = logging.getLogger("freezeframe.models")

MEDIAPIPE_VERSION = "0.10.21"
# pip download tags: the wheel is read as a zip only, so any platform's wheel would do; this
# one exists for 0.10.21 (manylinux_2_17 does not: the newest there is 0.10.18).
WHEEL_PLATFORM = "manylinux_2_28_x86_64"
WHEEL_PYTHON = "3.11"
WHEEL_NAME = f"mediapipe-{MEDIAPIPE_VERSION}-cp311-cp311-{WHEEL_PLATFORM}.whl"

# name -> (path inside the wheel, size in bytes, sha256)
TFLITE_SOURCES = {
    "selfie": ("mediapipe/modules/selfie_segmentation/selfie_segmentation.tflite", 249_505,
               "9ee168ec7c8f2a16c56fe8e1cfbc514974cbbb7e434051b455635f1bd1462f5c"),
    "selfie_landscape": ("mediapipe/modules/selfie_segmentation/selfie_segmentation_landscape.tflite", 250_145,
                         "a77d03f4659b9f6b6c1f5106947bf40e99d7655094b6527f214ea7d451106edd"),
    "pose": ("mediapipe/modules/pose_landmark/pose_landmark_full.tflite", 6_440_512,
             "e9a5c5cb17f736fafd4c2ec1da3b3d331d6edbe8a0d32395855aeb2cdfd64b9f"),
}
LICENSE_IN_WHEEL = f"mediapipe-{MEDIAPIPE_VERSION}.dist-info/LICENSE"

# The converted model must agree with the reference within this on every check input.
VERIFY_ATOL = 1e-4
# ... and its logits (pre-sigmoid, up to ~800 in magnitude) within this relative error.
VERIFY_LOGIT_RTOL = 1e-5
# The pose model's mask logits reach ~1700 and the graph is ill-conditioned there: changing the
# input by 1e-7 relative (float32 rounding) moves the float64 reference's logits by 3e-5 of their
# largest magnitude, and onnxruntime rounds to float32 in each of its ~130 layers; measured
# 1.3e-4 (noise) and 9.5e-5 (photo). A layout, padding or weight-order mistake gives O(1).
POSE_LOGIT_RTOL = 1e-3


@dataclass(frozen=True)
class Conversion:
    """What of a TFLite model is converted, and how its outputs are checked.

    Attributes:
        outputs: the TFLite graph outputs kept, in this order (None = all); the first is the mask.
        logit_outputs: kept outputs that are logits, checked relative to their largest magnitude
            (``logit_rtol``); the others are checked absolutely (``VERIFY_ATOL``). A model whose
            output is a final LOGISTIC also has the logits fed to it checked (an extra output of
            the converted copy used for the check only).
    """

    outputs: tuple[str, ...] | None = None
    logit_outputs: tuple[str, ...] = ()
    logit_rtol: float = VERIFY_LOGIT_RTOL


# BlazePose full: Identity_2 is the (1, 256, 256, 1) segmentation logits, Identity_1 the (1, 1)
# pose-presence probability; the landmarks (Identity, Identity_3, Identity_4) are left out.
CONVERSIONS = {
    "selfie": Conversion(),
    "selfie_landscape": Conversion(),
    "pose": Conversion(outputs=("Identity_2", "Identity_1"), logit_outputs=("Identity_2",), logit_rtol=POSE_LOGIT_RTOL),
}


class InstallError(RuntimeError):
    """The model could not be fetched, verified or converted."""


@dataclass
class InstallResult:
    models_dir: Path
    files: dict[str, str]
    max_abs_diff: dict[str, float]
    max_logit_rel_diff: dict[str, float]
    seconds: float


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def download_wheel(dest: Path, pip: list[str] | None = None) -> Path:
    """``pip download`` the pinned mediapipe wheel (no dependencies) into ``dest``."""
    cmd = (pip or [sys.executable, "-m", "pip"]) + [
        "download", "--no-deps", "--only-binary=:all:", "--platform", WHEEL_PLATFORM,
        "--python-version", WHEEL_PYTHON, f"mediapipe=={MEDIAPIPE_VERSION}", "-d", str(dest),
        "--disable-pip-version-check", "-q",
    ]
    log.info("downloading %s (no dependencies): %s", WHEEL_NAME, " ".join(cmd))
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wheel = dest / WHEEL_NAME
    if proc.returncode != 0 or not wheel.is_file():
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise InstallError(f"pip could not download {WHEEL_NAME}: {' | '.join(tail) or 'no output'}")
    return wheel


def extract_tflite(wheel: Path) -> tuple[dict[str, bytes], bytes]:
    """Read the models of ``TFLITE_SOURCES`` (sha256-checked) and the licence out of the wheel."""
    try:
        zf = zipfile.ZipFile(wheel)
    except zipfile.BadZipFile as exc:
        raise InstallError(f"{wheel} is not a wheel (zip): {exc}") from exc
    out = {}
    with zf:
        names = set(zf.namelist())
        for key, (inner, size, digest) in TFLITE_SOURCES.items():
            if inner not in names:
                raise InstallError(f"{wheel.name} has no {inner}")
            data = zf.read(inner)
            if len(data) != size or sha256(data) != digest:
                raise InstallError(f"{inner}: size {len(data)} / sha256 {sha256(data)} do not match the pinned "
                                   f"{size} / {digest}")
            out[key] = data
        licence = zf.read(LICENSE_IN_WHEEL) if LICENSE_IN_WHEEL in names else b""
    return out, licence


def check_inputs(shape: tuple[int, ...], seed: int = 0) -> list[np.ndarray]:
    """Fixed check inputs: uniform noise, a photo of a person (skimage astronaut, if present)
    and that photo with noise, resized to the model's input."""
    import cv2

    rng = np.random.default_rng(seed)
    _, h, w, _ = shape
    xs = [rng.random(shape, dtype=np.float32)]
    try:
        from skimage import data

        photo = cv2.resize(data.astronaut(), (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)[None] / 255
    except ImportError:  # scikit-image is part of the server extra; fall back to smooth noise
        photo = cv2.GaussianBlur(rng.random((h, w, 3), dtype=np.float32), (0, 0), 8)[None]
    xs.append(photo)
    xs.append(np.clip(photo + 0.1 * rng.standard_normal(shape).astype(np.float32), 0, 1))
    return xs


def logits_tensor(tflite_bytes: bytes) -> str | None:
    """Name of the tensor fed to the graph's final LOGISTIC (the logits), if there is one."""
    from viewsynth.tflite_reference import TFLiteReference

    ref = TFLiteReference(tflite_bytes)
    g = ref.g
    out = int(g.OutputsAsNumpy()[0])
    for k in range(g.OperatorsLength()):
        op = g.Operators(k)
        if int(op.OutputsAsNumpy()[0]) == out and ref.codes[op.OpcodeIndex()] == "LOGISTIC":
            return g.Tensors(int(op.InputsAsNumpy()[0])).Name().decode()
    return None


def verify_onnx(onnx_bytes: bytes, tflite_bytes: bytes, logits_names: tuple[str, ...] = (),
                logit_rtol: float = VERIFY_LOGIT_RTOL) -> tuple[float, float]:
    """Run the ONNX model (onnxruntime) and the numpy TFLite reference on the check inputs.

    Every ONNX output is compared with the reference's tensor of the same name: the ones in
    ``logits_names`` relative to their largest magnitude, the others absolutely.

    Returns:
        (max absolute difference of the other outputs, max relative logit difference; 0 when
        there are none of that kind).

    Raises:
        InstallError: a difference is above ``VERIFY_ATOL`` / ``logit_rtol``.
    """
    import onnxruntime as ort

    from viewsynth.tflite_reference import TFLiteReference

    ref = TFLiteReference(tflite_bytes)
    sess = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    in_name = sess.get_inputs()[0].name
    out_names = tuple(o.name for o in sess.get_outputs())
    n_graph = len(ref.g.OutputsAsNumpy())
    max_abs, max_rel = 0.0, 0.0
    for x in check_inputs(ref.input_shapes[0]):
        want = ref.run(x, tensors=out_names)[n_graph:]
        got = sess.run(None, {in_name: x})
        for name, w, g in zip(out_names, want, got):
            diff = float(np.abs(w - g).max())
            if name in logits_names:
                max_rel = max(max_rel, diff / max(float(np.abs(w).max()), 1e-6))
            else:
                max_abs = max(max_abs, diff)
    if not (max_abs <= VERIFY_ATOL and max_rel <= logit_rtol):
        raise InstallError(f"the converted model disagrees with the numpy reference: max |diff| {max_abs:.3g} "
                           f"(limit {VERIFY_ATOL}), logits relative {max_rel:.3g} (limit {logit_rtol})")
    return max_abs, max_rel


def install(dest: str | os.PathLike | None = None, wheel: str | os.PathLike | None = None,
            force: bool = False) -> InstallResult:
    """Fetch, verify, convert, check and cache the segmentation models (``TFLITE_SOURCES``).

    Args:
        dest: cache folder (default ``viewsynth.segment.models_dir()``).
        wheel: an already downloaded mediapipe wheel (skips the download).
        force: reinstall even if the manifest says the models are there.
    """
    from viewsynth.tflite_onnx import convert_tflite

    t0 = time.perf_counter()
    dest = Path(dest) if dest else models_dir()
    dest.mkdir(parents=True, exist_ok=True)
    manifest_path = dest / "manifest.json"
    if not force and manifest_path.is_file():
        try:
            manifest = json.loads(manifest_path.read_text())
            if all((dest / MODEL_FILES[k]).is_file() and sha256((dest / MODEL_FILES[k]).read_bytes()) == manifest["onnx_sha256"][k]
                   for k in TFLITE_SOURCES):
                log.info("models already installed in %s (use --force to redo)", dest)
                return InstallResult(dest, {k: str(dest / MODEL_FILES[k]) for k in TFLITE_SOURCES},
                                     manifest.get("max_abs_diff", {}), manifest.get("max_logit_rel_diff", {}),
                                     time.perf_counter() - t0)
        except (OSError, ValueError, KeyError):
            pass  # a broken manifest means: install again
    with tempfile.TemporaryDirectory(prefix="freezeframe-models-") as tmp:
        wheel_path = Path(wheel) if wheel else download_wheel(Path(tmp))
        tflites, licence = extract_tflite(wheel_path)
    files, diffs, rels, onnx_sha = {}, {}, {}, {}
    for key, data in tflites.items():
        log.info("converting %s (%d bytes) to ONNX", key, len(data))
        conv = CONVERSIONS[key]
        # Convert once with the logits before a final sigmoid exposed (for the check) and once
        # without (the cached model).
        logits = logits_tensor(data) if conv.outputs is None else None
        extra = (logits,) if logits else ()
        checked, _ = convert_tflite(data, extra_outputs=extra, outputs=conv.outputs)
        diffs[key], rels[key] = verify_onnx(checked.SerializeToString(), data, logits_names=conv.logit_outputs + extra,
                                            logit_rtol=conv.logit_rtol)
        log.info("%s: ONNX agrees with the numpy reference, max |diff| %.2e, logits relative %.2e",
                 key, diffs[key], rels[key])
        model = convert_tflite(data, outputs=conv.outputs)[0] if extra else checked
        blob = model.SerializeToString()
        write_atomic(dest / (key + ".tflite"), data)
        write_atomic(dest / MODEL_FILES[key], blob)
        files[key] = str(dest / MODEL_FILES[key])
        onnx_sha[key] = sha256(blob)
    if licence:
        write_atomic(dest / "LICENSE.mediapipe", licence)
    manifest = {
        "source": f"pip download mediapipe=={MEDIAPIPE_VERSION} ({WHEEL_NAME}), Apache-2.0",
        "tflite_sha256": {k: v[2] for k, v in TFLITE_SOURCES.items()},
        "onnx_sha256": onnx_sha,
        "max_abs_diff": diffs,
        "max_logit_rel_diff": rels,
        "verify_atol": VERIFY_ATOL,
        "verify_logit_rtol": {k: CONVERSIONS[k].logit_rtol for k in TFLITE_SOURCES},
        "converter": "viewsynth.tflite_onnx",
        "reference": "viewsynth.tflite_reference (numpy, float64)",
    }
    write_atomic(manifest_path, json.dumps(manifest, indent=2).encode())
    return InstallResult(dest, files, diffs, rels, time.perf_counter() - t0)


@dataclass(frozen=True, kw_only=True)
class ModelsInstallConfig:
    """``freezeframe models install``."""

    dest: str | None = None  # cache folder (default ``models_dir()``)
    wheel: str | None = None  # an already downloaded mediapipe wheel
    force: bool = False  # reinstall even when the models are there


def main(config: ModelsInstallConfig) -> int:
    """Install the models and print where they are."""
    logging.getLogger("freezeframe.models").setLevel(logging.INFO)
    try:
        res = install(dest=config.dest, wheel=config.wheel, force=config.force)
    except ImportError as exc:
        raise InstallError(f"{exc}; install the server extra: pip install 'freezeframe[server]'") from None
    for name, path in res.files.items():
        diff, rel = res.max_abs_diff.get(name), res.max_logit_rel_diff.get(name)
        extra = f" (max |ONNX - reference| {diff:.1e}, logits relative {rel:.1e})" if diff is not None else ""
        print(f"{name}: {path}{extra}")
    print(f"models in {res.models_dir} ({res.seconds:.1f} s)")
    return 0
