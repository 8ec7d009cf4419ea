"""viewsynth.render.apply_gain: the colour gains as a LUT, clipped white kept."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.unit


def test_a_gain_under_one_keeps_clipped_white_white_and_scales_below_the_knee():
    from viewsynth.render import GAIN_KNEE, apply_gain

    img = np.array([[[255, 255, 255], [100, 100, 100], [GAIN_KNEE, GAIN_KNEE, GAIN_KNEE]]], np.uint8)
    out = apply_gain(img, np.array([0.926, 0.864, 0.816]))  # a sim camera's gains (a pink cast on white)
    assert out[0, 0].tolist() == [255, 255, 255]
    assert out[0, 1].tolist() == [93, 86, 82]
    assert out[0, 2].tolist() == [round(GAIN_KNEE * 0.926), round(GAIN_KNEE * 0.864), round(GAIN_KNEE * 0.816)]
    # monotonic: no value overtakes a brighter one
    ramp = np.arange(256, dtype=np.uint8).reshape(1, 256, 1).repeat(3, axis=2)
    assert np.all(np.diff(apply_gain(ramp, np.array([0.8, 1.0, 1.2]))[0].astype(int), axis=0) >= 0)
    # gains over 1 saturate as before
    assert apply_gain(img, np.array([1.2, 1.2, 1.2]))[0, 1].tolist() == [120, 120, 120]
