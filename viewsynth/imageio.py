"""Images in and out: RGB in memory, atomic writes. The one place that converts OpenCV's BGR.

Convention:
    Every array the project passes around is RGB (H, W, 3) or RGBA (H, W, 4) uint8, or grey
    (H, W). OpenCV decodes, encodes and draws in BGR(A): whatever crosses into or out of OpenCV
    does it here (files, encoded bytes, frames of ``cv2.VideoCapture``, colour maps).
"""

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


def _imread(path: str | os.PathLike, flags: int, error: type[Exception]) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise (ImageMissingError if error is ImageReadError else error)(f"image {path} does not exist; check the path")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise error(f"image {path} cannot be decoded (corrupt, or not PNG/JPEG/...)")
    return img


def unreadable_images(paths: dict[str, str | os.PathLike]) -> dict[str, str]:
    """``{id: why}`` of the image files that are missing or do not decode (a 1/8-size grey
    decode: a truncated or foreign file fails it, at a fraction of a full read)."""
    bad = {}
    for name, p in paths.items():
        try:
            _imread(p, cv2.IMREAD_REDUCED_GRAYSCALE_8, ImageReadError)
        except ImageReadError as exc:
            bad[name] = str(exc)
    return bad


def _swap_red_blue(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) or (H, W, 4) with channels 0 and 2 swapped (a new array; grey passes through).

    The swap is its own inverse (OpenCV's BGR2RGB and RGB2BGR are the same code), so both
    directions below are this one function."""
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA)
    if image.ndim == 2:
        return image.copy()
    raise ValueError(f"expected an (H, W), (H, W, 3) or (H, W, 4) image, got {image.shape}")


def rgb_from_bgr(image: np.ndarray) -> np.ndarray:
    """OpenCV's (H, W, 3) BGR or (H, W, 4) BGRA -> RGB / RGBA (a new array; grey passes through)."""
    return _swap_red_blue(image)


def bgr_from_rgb(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB or (H, W, 4) RGBA -> OpenCV's BGR / BGRA (a new array; grey passes through)."""
    return _swap_red_blue(image)


def read_image(path: str | os.PathLike, flags: int = cv2.IMREAD_UNCHANGED, *,
               error: type[Exception] = ImageReadError) -> np.ndarray:
    """Read an image file as it is stored: RGB (H, W, 3), RGBA (H, W, 4) or grey (H, W); ``error``
    as for ``read_rgb``."""
    img = _imread(path, flags, error)
    return rgb_from_bgr(img) if img.ndim == 3 else img


def read_rgb(path: str | os.PathLike, flags: int = cv2.IMREAD_COLOR, *,
             error: type[Exception] = ImageReadError) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB (EXIF orientation applied).

    Args:
        flags: ``cv2.IMREAD_COLOR`` or a reduced colour read (``cv2.IMREAD_REDUCED_COLOR_4``).
        error: the exception raised, with a message naming the file, when it is missing or
            unreadable: a stage passes its own (``GeometryError``, ``UserError``...).

    Raises:
        ImageMissingError (a FileNotFoundError), ImageReadError, or ``error``.
    """
    return rgb_from_bgr(_imread(path, flags, error))


def decode_image(data: bytes, flags: int = cv2.IMREAD_COLOR) -> np.ndarray:
    """Encoded image bytes (JPEG, PNG, ...) -> RGB (H, W, 3), RGBA (H, W, 4) or grey (H, W) uint8.

    Args:
        flags: ``cv2.IMREAD_*``: ``COLOR`` (RGB), ``UNCHANGED`` (keeps alpha), ``GRAYSCALE``,
            ``REDUCED_*`` (decoded at 1/2, 1/4, 1/8 size).

    Raises:
        ImageReadError: the bytes are not a decodable image.
    """
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise ImageReadError(f"{len(data)} bytes cannot be decoded as an image (corrupt, or not PNG/JPEG/...)")
    return rgb_from_bgr(img) if img.ndim == 3 else img


def read_gray(path: str | os.PathLike, *, error: type[Exception] = ImageReadError) -> np.ndarray:
    """Read an image file as (H, W) uint8; ``error`` as for ``read_rgb``."""
    return _imread(path, cv2.IMREAD_GRAYSCALE, error)


def encode_image(image: np.ndarray, ext: str = ".png", jpeg_quality: int = 92) -> bytes:
    """Encode RGB (H, W, 3), RGBA (H, W, 4) or grey (H, W) uint8 as PNG or JPEG bytes."""
    image = bgr_from_rgb(image) if image.ndim == 3 and image.shape[2] in (3, 4) else image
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
