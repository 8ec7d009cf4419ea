"""A simulated camera's exposure and white balance: seeded per-camera auto values, and a lock.

Real cameras of a casual rig each run their own auto-exposure and auto white balance, so the
same scene comes out brighter or warmer from one camera than from its neighbour, and the sweep
flickers at every camera switch. The simulator gives each camera such an offset (``--sim-exposure-spread``;
0 = none, the rig's photos then are the scene's exact radiance) and applies what a
``cmd/camera-settings`` lock sets instead.

Convention: the scene is rendered at the reference settings (``REFERENCE``); a camera's image is
that rendering times ``exposure_us * iso / (REFERENCE exposure_us * iso)`` (linear in light, applied
to the 8-bit values: the renderer has no gamma), and its red and blue channels times
``white_balance_gains_rgb(wb_kelvin)`` (a camera set to a warmer colour temperature than the light
makes the picture warmer).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

REFERENCE = {"exposure_us": 8000.0, "iso": 100.0, "wb_kelvin": 5500.0}   # the scene's own light
SPREAD_EV = 0.35          # 1-sigma of a camera's auto exposure at spread 1, EV (stops)
SPREAD_KELVIN = 500.0     # 1-sigma of its auto white balance at spread 1, kelvin
WB_EXPONENT = 0.6         # how strongly a colour-temperature error tints red and blue


def auto_settings(seed: int, index: int, spread: float) -> dict[str, float]:
    """The auto exposure and white balance camera ``index`` of a simulated rig settles on.

    Args:
        seed: the rig's simulation seed; index: the camera's place in the arc.
        spread: 0 = every camera at ``REFERENCE``; 1 = SPREAD_EV and SPREAD_KELVIN of 1-sigma spread.

    Returns:
        ``{"exposure_us", "iso", "wb_kelvin"}`` (microseconds, ISO, kelvin); the ISO stays at the
        reference (the simulated auto-exposure changes the exposure time only).
    """
    if spread <= 0:
        return dict(REFERENCE)
    rng = np.random.default_rng([int(seed), int(index), 0xE790])
    ev = float(np.clip(rng.normal(0.0, SPREAD_EV * spread), -1.5, 1.5))
    kelvin = float(np.clip(rng.normal(0.0, SPREAD_KELVIN * spread), -2000, 2000))
    return {"exposure_us": round(REFERENCE["exposure_us"] * 2.0 ** ev, 1), "iso": REFERENCE["iso"],
            "wb_kelvin": round(REFERENCE["wb_kelvin"] + kelvin, 1)}


def white_balance_gains_rgb(wb_kelvin: float) -> np.ndarray:
    """(3,) float32 channel gains of a camera whose white balance is set to ``wb_kelvin`` (green 1)."""
    ratio = float(wb_kelvin) / REFERENCE["wb_kelvin"]
    return np.array([ratio ** WB_EXPONENT, 1.0, ratio ** -WB_EXPONENT], np.float32)


def apply_settings(image_rgb: np.ndarray, settings: dict | None) -> np.ndarray:
    """The scene's rendering ``(H, W, 3)`` uint8 RGB as a camera with ``settings`` records it.

    ``settings``: ``{"exposure_us", "iso", "wb_kelvin"}`` (missing = the reference); None or the
    reference itself returns ``image_rgb`` unchanged.
    """
    if not settings:
        return image_rgb
    s = {**REFERENCE, **{k: float(v) for k, v in settings.items() if k in REFERENCE}}
    if s == REFERENCE:
        return image_rgb
    gain = (s["exposure_us"] * s["iso"]) / (REFERENCE["exposure_us"] * REFERENCE["iso"])
    gains = gain * white_balance_gains_rgb(s["wb_kelvin"])
    out = image_rgb.astype(np.float32) * gains[None, None, :]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


@dataclass
class SimExposure:
    """One simulated camera's exposure state: its auto values, and locked values while locked."""

    auto: dict
    locked: dict | None = None

    def __post_init__(self):
        self._lock = threading.Lock()

    def current(self) -> dict[str, float]:
        """The values in use now: the locked ones over the auto ones."""
        with self._lock:
            return {**self.auto, **(self.locked or {})}

    def lock(self, values: dict[str, float]) -> dict[str, float]:
        """Use ``values`` (any of exposure_us, iso, wb_kelvin; > 0) until ``unlock``; returns what was applied."""
        applied = {k: float(v) for k, v in values.items() if k in REFERENCE and v > 0}
        with self._lock:
            self.locked = {**(self.locked or {}), **applied}
        return applied

    def unlock(self) -> None:
        with self._lock:
            self.locked = None

    def is_locked(self) -> bool:
        with self._lock:
            return bool(self.locked)

    def apply(self, image_rgb: np.ndarray) -> np.ndarray:
        return apply_settings(image_rgb, self.current())
