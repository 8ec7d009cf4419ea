"""Test helpers: the independent numpy reference of the TFLite graph, and a once-per-session
model install into a temporary cache.

The interpreter itself is ``viewsynth.tflite_reference`` (numpy only, float64, no code shared
with the converter ``viewsynth.tflite_onnx``): it lives in the package because
``freezeframe models install`` checks every conversion against it on the user's machine.
"""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

from viewsynth.tflite_reference import (  # noqa: F401  (re-exported for the tests)
    ReferenceError,
    TFLiteReference,
    average_pool,
    conv2d,
    depthwise_conv2d,
    pad,
    resize_bilinear,
    transpose_conv_bias,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@functools.lru_cache(maxsize=1)
def installed_models() -> tuple[Path | None, Path | None, str]:
    """Download the pinned mediapipe wheel once and install the models into a temporary cache.

    Returns:
        (models dir, wheel path, "") or (None, None, the reason it could not be done).
    """
    from nodes.models import InstallError, download_wheel, install

    root = Path(tempfile.mkdtemp(prefix="ff-test-models-"))
    try:
        wheel = download_wheel(root)
    except InstallError as exc:
        return None, None, f"the mediapipe wheel cannot be downloaded here: {exc}"
    install(dest=root / "models", wheel=wheel)
    return root / "models", wheel, ""
