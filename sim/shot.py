"""An offline simulated shot folder, without any network or process.

``make_sim_shot`` renders every camera of an arc of the default scene at its true capture
instant and writes what the host would have stored, plus the ground truth::

    shot.json                 {"shot", "capture_at_ns", "deadline_ns", "expected", "delivered",
                               "missing", "status", "source": "sim-offline", "sim": {...}}
    frames/<cam>.jpg          the photo (JPEG, RGB converted at the boundary)
    frames/<cam>.json         the Frame message fields without the JPEG (protocol.messages.Frame):
                              cam, shot, image_size_wh, focal_px_guess, capture_at_ns,
                              frame_host_ns, residual_ns, host_from_local_ns, ...
    truth/                    sim.truth.write_truth
    calibration.json          only with ``write_calibration=True`` (a known-rig shot)

So the geometry, texture and render work can proceed without the rig.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np

from sim.scene import SceneRenderer, arc_rig, default_scene, focal_guess_px
from sim.truth import write_truth
from viewsynth.imageio import encode_image
from viewsynth.camera import CameraModel, save_calibration, write_atomic

NS_PER_S = 1_000_000_000
# 2026-01-01T12:00:00.000 UTC: the default (deterministic) capture instant of an offline shot.
DEFAULT_SHOT_TIME_NS = 1_767_268_800 * NS_PER_S
DEADLINE_AFTER_CAPTURE_NS = 8 * NS_PER_S
_ID_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")


def encode_jpeg(image_rgb: np.ndarray, quality: int = 95) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes (converted to BGR for OpenCV here, at the boundary)."""
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or image_rgb.dtype != np.uint8:
        raise ValueError(f"encode_jpeg: need (H, W, 3) uint8 RGB, got {image_rgb.shape} {image_rgb.dtype}")
    return encode_image(image_rgb, ".jpg", quality)


def make_sim_shot(shot_dir: str | os.PathLike, n_cameras: int = 8, image_size_wh=(800, 600), seed: int = 0,
                  time_ns: int | None = None, jpeg_quality: int = 95, *, arc_deg: float = 60.0,
                  capture_offsets_ns: dict[str, int] | None = None, shot_id: str | None = None,
                  write_calibration: bool = False, supersample: int = 3, subject: str = "cylinder",
                  motion_speed: float = 1.0) -> dict[str, CameraModel]:
    """Write a complete simulated shot folder (frames, shot.json, truth/).

    Args:
        shot_dir: the folder to create (``DATA/shots/<shot>``); existing files are replaced.
        n_cameras: cameras on the arc (``arc_rig``), ids ``cam00``...
        image_size_wh: (width, height) pixels.
        seed: texture seed of ``default_scene``.
        time_ns: the scheduled capture instant (host clock = true clock here), ns since the
            epoch; None = ``DEFAULT_SHOT_TIME_NS`` (deterministic).
        jpeg_quality: JPEG quality of the frames.
        arc_deg: the arc's angle, degrees.
        capture_offsets_ns: per-camera true capture error (true capture = time_ns + offset),
            default 0 for every camera (a perfectly synchronised rig).
        shot_id: the shot id; None = the folder's name when it is a valid id, else ``"sim"``.
        write_calibration: also write the true rig as ``calibration.json`` (known-rig shot).
        supersample: subsamples per pixel side.
        subject: ``"cylinder"`` (the paper-check scene) or ``"person"`` (the walking figure,
            posed at each camera's own true capture instant).
        motion_speed: the person's walk speed factor.

    Returns:
        the true cameras by id (left to right).
    """
    shot_dir = Path(shot_dir)
    if shot_id is None:
        shot_id = shot_dir.name if _ID_RE.fullmatch(shot_dir.name) else "sim"
    elif not _ID_RE.fullmatch(shot_id):
        raise ValueError(f"make_sim_shot: invalid shot id {shot_id!r} (need [A-Za-z0-9_-]{{1,64}})")
    capture_at_ns = DEFAULT_SHOT_TIME_NS if time_ns is None else int(time_ns)
    offsets = dict(capture_offsets_ns or {})
    scene = default_scene(seed, subject=subject, motion_speed=motion_speed)
    cameras = arc_rig(n_cameras, image_size_wh, arc_deg=arc_deg, scene=scene)
    unknown = sorted(set(offsets) - set(cameras))
    if unknown:
        raise ValueError(f"make_sim_shot: capture_offsets_ns names unknown cameras {unknown}")
    renderers, true_ns = {}, {}
    for index, (name, cam) in enumerate(cameras.items()):
        r = SceneRenderer(scene, cam, supersample=supersample)
        renderers[name] = r
        true_ns[name] = capture_at_ns + int(offsets.get(name, 0))
        write_atomic(shot_dir / "frames" / f"{name}.jpg", encode_jpeg(r.render(true_ns[name]), jpeg_quality))
        meta = {
            "cam": name,
            "shot": shot_id,
            "image_size_wh": list(cam.image_size_wh),
            "focal_px_guess": focal_guess_px(float(cam.K[0, 0]), seed, index),  # EXIF-like, never the truth
            "capture_at_ns": capture_at_ns,
            "frame_host_ns": true_ns[name],
            "residual_ns": true_ns[name] - capture_at_ns,
            "host_from_local_ns": 0,
            "offset_uncertainty_ns": 0,
            "wake_late_ns": 0,
            "capture_mode": "still",
            "source": "sim-offline",
            "attempt": 1,
            "extra": {"sim_seed": int(seed), "sim_subject": scene.subject, "sim_motion_speed": scene.motion_speed,
                      "jpeg_quality": int(jpeg_quality)},
        }
        write_atomic(shot_dir / "frames" / f"{name}.json", json.dumps(meta, indent=2).encode())
    write_truth(shot_dir, scene, cameras, true_ns, renderers)
    if write_calibration:
        save_calibration(shot_dir / "calibration.json", cameras)
    names = list(cameras)
    shot = {
        "shot": shot_id,
        "capture_at_ns": capture_at_ns,
        "deadline_ns": capture_at_ns + DEADLINE_AFTER_CAPTURE_NS,
        "expected": names,
        "delivered": names,
        "missing": [],
        "status": "complete",
        "source": "sim-offline",
        "sim": {"seed": int(seed), "n_cameras": int(n_cameras), "arc_deg": float(arc_deg),
                "image_size_wh": list(cameras[names[0]].image_size_wh), "jpeg_quality": int(jpeg_quality),
                "subject": scene.subject, "motion_speed": scene.motion_speed},
    }
    write_atomic(shot_dir / "shot.json", json.dumps(shot, indent=2).encode())
    return cameras
