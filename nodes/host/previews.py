"""The host's aiming thumbnails: each camera's preview labelled with its id, for Rerun's grid."""

from __future__ import annotations

import cv2
import numpy as np

from viewsynth.imageio import ImageReadError, decode_image


def label_thumbnail(jpeg: bytes, label: str) -> np.ndarray | None:
    """An aiming thumbnail as RGB ``(H, W, 3)`` uint8 with ``label`` (the camera id) in its top-left corner.

    White text on a black box, sized to the thumbnail's width; None when ``jpeg`` does not decode.
    """
    try:
        rgb = decode_image(jpeg)
    except ImageReadError:
        return None
    scale = max(0.4, rgb.shape[1] / 480)
    thickness = max(1, round(1.5 * scale))
    pad = max(2, round(4 * scale))
    (text_w, text_h), baseline = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    cv2.rectangle(rgb, (0, 0), (text_w + 2 * pad, text_h + baseline + 2 * pad), (0, 0, 0), -1)
    cv2.putText(rgb, label, (pad, pad + text_h), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness,
                cv2.LINE_AA)
    return rgb
