"""Foreground and background textures (paper, section 3.3): T_F = I o M_F, T_B = I o M_B.

Convention:
    ``foreground``: RGBA uint8 (H, W, 4), straight (not premultiplied) alpha = the feathered
    subject alpha; RGB is zero where alpha is zero (so it is literally I o M_F there).
    ``background``: RGB uint8 (H, W, 3), the image with the subject's hole inpainted
    (I o M_B, completed). ``mask``: uint8 (H, W) 0..255, the soft subject mask.
    Files: ``encode_textures`` gives an RGBA PNG, a JPEG and a grey PNG; their names in a shot
    folder are ``pipeline.shotdir.ShotDir.texture_paths``'s.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from viewsynth.imageio import ImageReadError, decode_image, encode_image

BG_JPEG_QUALITY = 92


@dataclass
class Textures:
    foreground: np.ndarray  # (H, W, 4) uint8 RGBA
    background: np.ndarray  # (H, W, 3) uint8 RGB
    mask: np.ndarray  # (H, W) uint8


def to_u8(m: np.ndarray) -> np.ndarray:
    """(H, W) uint8 0..255 of a mask or alpha, float 0..1 or uint8 (as the textures store it)."""
    m = np.asarray(m)
    if m.dtype == np.uint8:
        return m
    return np.clip(np.rint(m.astype(np.float32) * 255), 0, 255).astype(np.uint8)


def make_textures(image: np.ndarray, mask: np.ndarray, alpha: np.ndarray, background: np.ndarray) -> Textures:
    """Assemble the textures of one camera.

    Args:
        image: RGB uint8 (H, W, 3).
        mask: (H, W) soft subject mask, float 0..1 or uint8.
        alpha: (H, W) feathered alpha, float 0..1 or uint8.
        background: RGB uint8 (H, W, 3), the inpainted background.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3), got {image.shape}")
    hw = image.shape[:2]
    for name, arr in (("mask", mask), ("alpha", alpha)):
        if np.asarray(arr).shape != hw:
            raise ValueError(f"{name} shape {np.asarray(arr).shape} does not match the image {hw}")
    if background.shape != image.shape:
        raise ValueError(f"background shape {background.shape} does not match the image {image.shape}")
    a = to_u8(alpha)
    fg = cv2.merge([cv2.copyTo(np.ascontiguousarray(image), a), a])  # RGB kept where alpha > 0, zero elsewhere
    return Textures(foreground=fg, background=np.ascontiguousarray(background, dtype=np.uint8), mask=to_u8(mask))


def encode_textures(t: Textures, jpeg_quality: int = BG_JPEG_QUALITY) -> dict[str, bytes]:
    """The three files' bytes: ``fg`` (PNG RGBA), ``bg`` (JPEG), ``mask`` (PNG)."""
    return {"fg": encode_image(t.foreground, ".png"), "bg": encode_image(t.background, ".jpg", jpeg_quality),
            "mask": encode_image(t.mask, ".png")}


def as_stored(t: Textures, encoded: dict[str, bytes]) -> Textures:
    """``t`` as a reader of its files (``encoded = encode_textures(t)``) gets it: the JPEG
    background decoded, the lossless PNGs' images as they are. A render from these arrays is the
    render from the files, without decoding the PNGs again."""
    return Textures(t.foreground, decode_image(encoded["bg"], cv2.IMREAD_COLOR), t.mask)


def decode_textures(fg_png: bytes, bg_jpg: bytes, mask_png: bytes) -> Textures:
    """Inverse of ``encode_textures`` (RGB/RGBA in memory)."""
    try:
        fg = decode_image(fg_png, cv2.IMREAD_UNCHANGED)
        bg = decode_image(bg_jpg, cv2.IMREAD_COLOR)
        mk = decode_image(mask_png, cv2.IMREAD_GRAYSCALE)
    except ImageReadError:
        fg = None
    if fg is None or fg.ndim != 3 or fg.shape[2] != 4:
        raise ValueError("texture files are not an RGBA PNG, a JPEG and a grey PNG")
    return Textures(fg, bg, mk)
