"""Foreground and background textures (paper, section 3.3): T_F = I o M_F, T_B = I o M_B.

Convention:
    ``foreground``: RGBA uint8 (H, W, 4), straight (not premultiplied) alpha = the feathered
    subject alpha; RGB is zero where alpha is zero (so it is literally I o M_F there).
    ``background``: RGB uint8 (H, W, 3), the image with the subject's hole inpainted
    (I o M_B, completed). ``mask``: uint8 (H, W) 0..255, the soft subject mask.
    Files: ``<cam>_fg.png`` (RGBA PNG), ``<cam>_bg.jpg`` (JPEG), ``<cam>_mask.png`` (grey PNG).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

BG_JPEG_QUALITY = 92


@dataclass
class Textures:
    foreground: np.ndarray  # (H, W, 4) uint8 RGBA
    background: np.ndarray  # (H, W, 3) uint8 RGB
    mask: np.ndarray  # (H, W) uint8


def _to_u8(m: np.ndarray) -> np.ndarray:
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
    a = _to_u8(alpha)
    fg = cv2.merge([cv2.copyTo(np.ascontiguousarray(image), a), a])  # RGB kept where alpha > 0, zero elsewhere
    return Textures(foreground=fg, background=np.ascontiguousarray(background, dtype=np.uint8), mask=_to_u8(mask))


def encode_textures(t: Textures, jpeg_quality: int = BG_JPEG_QUALITY) -> dict[str, bytes]:
    """The three files' bytes: ``fg`` (PNG RGBA), ``bg`` (JPEG), ``mask`` (PNG)."""
    ok1, fg = cv2.imencode(".png", cv2.cvtColor(t.foreground, cv2.COLOR_RGBA2BGRA))
    ok2, bg = cv2.imencode(".jpg", cv2.cvtColor(t.background, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    ok3, mk = cv2.imencode(".png", t.mask)
    if not (ok1 and ok2 and ok3):
        raise ValueError("could not encode the textures")
    return {"fg": fg.tobytes(), "bg": bg.tobytes(), "mask": mk.tobytes()}


def decode_textures(fg_png: bytes, bg_jpg: bytes, mask_png: bytes) -> Textures:
    """Inverse of ``encode_textures`` (RGB/RGBA in memory)."""
    fg = cv2.imdecode(np.frombuffer(fg_png, np.uint8), cv2.IMREAD_UNCHANGED)
    bg = cv2.imdecode(np.frombuffer(bg_jpg, np.uint8), cv2.IMREAD_COLOR)
    mk = cv2.imdecode(np.frombuffer(mask_png, np.uint8), cv2.IMREAD_GRAYSCALE)
    if fg is None or bg is None or mk is None or fg.ndim != 3 or fg.shape[2] != 4:
        raise ValueError("texture files are not an RGBA PNG, a JPEG and a grey PNG")
    return Textures(cv2.cvtColor(fg, cv2.COLOR_BGRA2RGBA), cv2.cvtColor(bg, cv2.COLOR_BGR2RGB), mk)


def texture_paths(textures_dir, cam: str) -> dict[str, object]:
    """``{"fg": .../<cam>_fg.png, "bg": .../<cam>_bg.jpg, "mask": .../<cam>_mask.png}``."""
    from pathlib import Path

    d = Path(textures_dir)
    return {"fg": d / f"{cam}_fg.png", "bg": d / f"{cam}_bg.jpg", "mask": d / f"{cam}_mask.png"}
