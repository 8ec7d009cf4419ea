"""The simulated stopwatch: a display on the background plane that shows the true time.

The paper checks synchronisation by photographing a stopwatch; Google's libsoftwaresync uses an
LED array. This display does both: a row of human-readable digits (UTC ``HH:MM:SS.mmm``) and a
grid of large black/white cells that code can read back from the pixels.

Convention:
    Display coordinates ``(a, b)`` are in units of the display: ``a`` in [0, 1] from its left
    edge to its right edge, ``b`` in [0, 1] from its top to its bottom. A quad is the display's
    four corners in pixels, ``(4, 2)`` float, order top-left, top-right, bottom-right,
    bottom-left (the display's own orientation), pixel centres at integer coordinates
    (OpenCV).

The cell code (``GRID_ROWS`` x ``GRID_COLS`` cells under the digits):
    - columns 0 and ``GRID_COLS - 1`` are guards: the left one black over white, the right
      one white over black. They give the black and white levels and the
      orientation (a mirrored or upside-down read fails the guard check).
    - the other ``DATA_BITS`` = 40 cells (2 rows of 20), row-major, left to right then top to bottom, hold the
      shown count ``ms = (true_time_ns // 1_000_000) mod 2**VALUE_BITS`` (36 bits, about
      795 days) as a Gray code, most significant bit first, followed by ``CHECK_BITS`` = 4
      parity bits: check bit ``k`` is the XOR of the Gray-code bits ``i`` with ``i % 4 == k``.
      White = 1.
    - a blank display (``None``) is uniformly dark: guards have no contrast, the read is None.
"""

from __future__ import annotations

import datetime as _dt

import cv2
import numpy as np

NS_PER_MS = 1_000_000
VALUE_BITS = 36
CHECK_BITS = 4
DATA_BITS = VALUE_BITS + CHECK_BITS
VALUE_MODULUS_MS = 1 << VALUE_BITS
GRID_ROWS = 2
GRID_COLS = 22
assert GRID_ROWS * (GRID_COLS - 2) == DATA_BITS

# Layout in display units (fractions of the display width / height).
MARGIN_A = 0.02                       # left/right margin of the grid
DIGITS_TOP_B = 0.05                   # the digits' band
DIGITS_BOTTOM_B = 0.36
GRID_TOP_B = 0.40                     # the cell grid
GRID_BOTTOM_B = 0.95

# Colours (RGB).
PANEL_RGB = (70, 70, 78)              # the display's frame around the cells
BLANK_RGB = (28, 28, 32)              # the display switched off
BLACK_RGB = (0, 0, 0)
WHITE_RGB = (255, 255, 255)
DIGITS_RGB = (255, 230, 40)

# Reading thresholds.
MIN_CONTRAST = 40.0                   # white guard level - black guard level, grey levels
MIN_MARGIN_FRACTION = 0.2             # a cell nearer than this x contrast to the threshold is unreadable
_SAMPLE_OFFSETS = (-0.25, 0.0, 0.25)  # sample points inside a cell, in cell units


def shown_ms(true_time_ns: int) -> int:
    """The count the stopwatch shows at ``true_time_ns``: ``floor(ns / 1e6) mod 2**36``."""
    return (int(true_time_ns) // NS_PER_MS) % VALUE_MODULUS_MS


def unwrap_ms(shown: int, reference_ns: int) -> int:
    """The absolute time in ms nearest to ``reference_ns`` whose shown count is ``shown``.

    Args:
        shown: a count read by ``read_stopwatch`` (0 <= shown < 2**36).
        reference_ns: any time within about +-397 days of the true one (e.g. capture_at_ns).

    Returns:
        milliseconds since the epoch.
    """
    ref_ms = int(reference_ns) // NS_PER_MS
    k = round((ref_ms - int(shown)) / VALUE_MODULUS_MS)
    return int(shown) + k * VALUE_MODULUS_MS


def _gray(n: int) -> int:
    return n ^ (n >> 1)


def _from_gray(g: int) -> int:
    n = 0
    while g:
        n ^= g
        g >>= 1
    return n


def encode_bits(ms: int) -> np.ndarray:
    """The ``DATA_BITS`` cell values for a shown count.

    Returns:
        (40,) uint8 0/1: 36 Gray-code bits (MSB first) then 4 parity bits.
    """
    g = _gray(int(ms) % VALUE_MODULUS_MS)
    bits = np.array([(g >> (VALUE_BITS - 1 - i)) & 1 for i in range(VALUE_BITS)], dtype=np.uint8)
    checks = np.array([np.bitwise_xor.reduce(bits[k::CHECK_BITS]) for k in range(CHECK_BITS)], dtype=np.uint8)
    return np.concatenate([bits, checks])


def decode_bits(bits: np.ndarray) -> int | None:
    """Inverse of ``encode_bits``; None when a parity check fails."""
    bits = np.asarray(bits, dtype=np.uint8).ravel()
    if bits.shape != (DATA_BITS,):
        raise ValueError(f"decode_bits: need ({DATA_BITS},) bits, got {bits.shape}")
    value, checks = bits[:VALUE_BITS], bits[VALUE_BITS:]
    for k in range(CHECK_BITS):
        if np.bitwise_xor.reduce(value[k::CHECK_BITS]) != checks[k]:
            return None
    g = 0
    for b in value:
        g = (g << 1) | int(b)
    return _from_gray(g)


def guard_pattern() -> tuple[np.ndarray, np.ndarray]:
    """(GRID_ROWS,) 0/1 values of the left and right guard columns (top to bottom)."""
    left = (np.arange(GRID_ROWS) % 2).astype(np.uint8)       # black over white
    return left, 1 - left


def cell_grid(ms: int) -> np.ndarray:
    """(GRID_ROWS, GRID_COLS) uint8 0/1 cell values (guards included) for a shown count."""
    grid = np.zeros((GRID_ROWS, GRID_COLS), dtype=np.uint8)
    left, right = guard_pattern()
    grid[:, 0], grid[:, -1] = left, right
    grid[:, 1:-1] = encode_bits(ms).reshape(GRID_ROWS, GRID_COLS - 2)
    return grid


def cell_centers_ab() -> np.ndarray:
    """(GRID_ROWS, GRID_COLS, 2) display coordinates (a, b) of every cell centre."""
    cw = (1.0 - 2 * MARGIN_A) / GRID_COLS
    ch = (GRID_BOTTOM_B - GRID_TOP_B) / GRID_ROWS
    a = MARGIN_A + (np.arange(GRID_COLS) + 0.5) * cw
    b = GRID_TOP_B + (np.arange(GRID_ROWS) + 0.5) * ch
    return np.stack(np.meshgrid(a, b), axis=-1)


def time_text(true_time_ns: int) -> str:
    """UTC ``HH:MM:SS.mmm`` of a time in ns since the epoch (what the digits show)."""
    ms = int(true_time_ns) // NS_PER_MS
    t = _dt.datetime.fromtimestamp((ms // 1000), tz=_dt.timezone.utc)
    return f"{t:%H:%M:%S}.{ms % 1000:03d}"


def draw_stopwatch(true_time_ns: int | None, size_wh: tuple[int, int]) -> np.ndarray:
    """The display's face as an image.

    Args:
        true_time_ns: the time to show, ns since the epoch; None = the display switched off.
        size_wh: (width, height) of the face image in texels.

    Returns:
        (h, w, 3) uint8 RGB.
    """
    w, h = (int(v) for v in size_wh)
    if true_time_ns is None:
        return np.full((h, w, 3), BLANK_RGB, dtype=np.uint8)
    face = np.full((h, w, 3), PANEL_RGB, dtype=np.uint8)
    # The cells: nearest-neighbour blow-up of the grid into its rectangle.
    x0, x1 = round(MARGIN_A * w), round((1 - MARGIN_A) * w)
    y0, y1 = round(GRID_TOP_B * h), round(GRID_BOTTOM_B * h)
    grid = cell_grid(shown_ms(true_time_ns)) * np.uint8(255)
    cells = cv2.resize(grid, (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
    face[y0:y1, x0:x1] = cells[:, :, None]
    # The digits, for people.
    text = time_text(true_time_ns)
    band_h = (DIGITS_BOTTOM_B - DIGITS_TOP_B) * h
    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, th), _ = cv2.getTextSize(text, font, 1.0, 2)
    scale = min(0.95 * w / tw, 0.8 * band_h / th)
    thick = max(1, round(2 * scale))
    (tw, th), _ = cv2.getTextSize(text, font, scale, thick)
    org = (round((w - tw) / 2), round(DIGITS_TOP_B * h + (band_h + th) / 2))
    cv2.putText(face, text, org, font, scale, DIGITS_RGB, thick, cv2.LINE_AA)
    return face


def _bilinear_gray(gray: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of a (H, W) float image at (N, 2) pixel positions (clamped to the image)."""
    h, w = gray.shape
    x = np.clip(xy[:, 0], 0, w - 1)
    y = np.clip(xy[:, 1], 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(int), w - 2 if w > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(int), h - 2 if h > 1 else 0)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    return ((gray[y0, x0] * (1 - fx) + gray[y0, x1] * fx) * (1 - fy)
            + (gray[y1, x0] * (1 - fx) + gray[y1, x1] * fx) * fy)


def read_stopwatch(image: np.ndarray, quad: np.ndarray) -> int | None:
    """Read the shown count back from an image of the display.

    Samples a 3 x 3 pattern inside every cell through the homography from the display's unit
    square to ``quad``, takes the black and white levels from the guard columns and thresholds
    halfway. Pure.

    Args:
        image: (H, W, 3) uint8 RGB or (H, W) grey.
        quad: (4, 2) pixel corners of the display, top-left, top-right, bottom-right,
            bottom-left.

    Returns:
        the shown count in ms (``shown_ms``; see ``unwrap_ms`` for the absolute time), or None
        when the display is blank, out of the image, mirrored, too low in contrast, a cell is
        ambiguous or a parity check fails.
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3:
        gray = img.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    elif img.ndim == 2:
        gray = img.astype(np.float32)
    else:
        raise ValueError(f"read_stopwatch: image must be (H, W, 3) or (H, W), got {img.shape}")
    quad = np.asarray(quad, dtype=np.float64)
    if quad.shape != (4, 2) or not np.all(np.isfinite(quad)):
        raise ValueError(f"read_stopwatch: quad must be finite (4, 2), got {quad.shape}")
    h, w = gray.shape
    if quad[:, 0].min() < 0 or quad[:, 1].min() < 0 or quad[:, 0].max() > w - 1 or quad[:, 1].max() > h - 1:
        return None
    unit = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float32)
    H_px_from_ab = cv2.getPerspectiveTransform(unit, quad.astype(np.float32)).astype(np.float64)
    centers = cell_centers_ab()                                   # (R, C, 2)
    cw = (1.0 - 2 * MARGIN_A) / GRID_COLS
    ch = (GRID_BOTTOM_B - GRID_TOP_B) / GRID_ROWS
    offs = np.array([(dx * cw, dy * ch) for dy in _SAMPLE_OFFSETS for dx in _SAMPLE_OFFSETS])  # (S, 2)
    ab = (centers[:, :, None, :] + offs[None, None]).reshape(-1, 2)
    p = np.hstack([ab, np.ones((len(ab), 1))]) @ H_px_from_ab.T
    xy = p[:, :2] / p[:, 2:3]
    values = _bilinear_gray(gray, xy).reshape(GRID_ROWS, GRID_COLS, len(offs)).mean(axis=2)
    left, right = guard_pattern()
    guards = np.concatenate([values[:, 0], values[:, -1]])
    guard_bits = np.concatenate([left, right]).astype(bool)
    white, black = np.median(guards[guard_bits]), np.median(guards[~guard_bits])
    contrast = white - black
    if contrast < MIN_CONTRAST:
        return None
    threshold = 0.5 * (white + black)
    if np.any(np.abs(guards - threshold) < MIN_MARGIN_FRACTION * contrast) or np.any((guards > threshold) != guard_bits):
        return None
    data = values[:, 1:-1].ravel()
    if np.any(np.abs(data - threshold) < MIN_MARGIN_FRACTION * contrast):
        return None
    return decode_bits((data > threshold).astype(np.uint8))
