"""Image files in and out: RGB in memory, atomic writes. The one place that converts BGR."""

from __future__ import annotations

import io
import os
from pathlib import Path

import cv2
import numpy as np

from viewsynth.camera import write_atomic


class ImageReadError(ValueError):
    """An image file is missing or unreadable; the message names it."""


class ImageMissingError(ImageReadError, FileNotFoundError):
    """The image file does not exist."""


def _imread(path: str | os.PathLike, flags: int) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise ImageMissingError(f"image {path} does not exist; check the path")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise ImageReadError(f"image {path} cannot be decoded (corrupt, or not PNG/JPEG/...)")
    return img


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB (EXIF orientation applied)."""
    return cv2.cvtColor(_imread(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def read_gray(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as (H, W) uint8."""
    return _imread(path, cv2.IMREAD_GRAYSCALE)


def encode_image(image: np.ndarray, ext: str = ".png", jpeg_quality: int = 92) -> bytes:
    """Encode RGB (H, W, 3), RGBA (H, W, 4) or grey (H, W) uint8 as PNG or JPEG bytes."""
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_RGBA2BGRA)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, image, params)
    if not ok:
        raise ValueError(f"cannot encode a {image.shape} {image.dtype} image as {ext}")
    return buf.tobytes()


def write_image(path: str | os.PathLike, image: np.ndarray, jpeg_quality: int = 92) -> None:
    """Write an image atomically; the format follows the file's suffix."""
    path = Path(path)
    write_atomic(path, encode_image(image, path.suffix.lower(), jpeg_quality))


def write_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write a ``.npy`` file atomically."""
    bio = io.BytesIO()
    np.save(bio, array)
    write_atomic(path, bio.getvalue())
