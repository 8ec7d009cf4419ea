"""Camera sources: ``sim``, ``opencv:<index-or-url>``, ``video:<file>``, ``folder:<dir>``.

Each source gives RGB frames with their exposure instant on the camera's own clock
(``local_ns``). ``capture(target_local_ns, mode)`` returns the frame for a trigger:
in ``still`` mode exposed at the instant where the source can do that, in ``stream`` mode the
frame of the running stream nearest the instant.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from protocol.clock import nearest_frame_ns, phase_shift_ns, sleep_until
from viewsynth.imageio import ImageReadError, read_rgb, rgb_from_bgr

FPS_SPREAD = 1e-3  # a simulated sensor's frame rate lies within +-0.1 % of --fps
IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}


class SourceError(RuntimeError):
    """The source cannot be opened or read; the message says which and why."""


@dataclass
class Captured:
    image: np.ndarray            # (H, W, 3) uint8 RGB
    exposure_local_ns: int       # camera clock
    extra: dict = field(default_factory=dict)
    focal_px_guess: float = 0.0


class Source(ABC):
    """A camera source. ``can_still``: it can expose at a chosen instant (else stream frames only)."""

    id_hint: str | None = None
    can_still = False

    @abstractmethod
    def capture(self, target_local_ns: int, mode: str) -> Captured:
        """The frame for an instant on the camera's clock, ``mode`` ``still`` or ``stream``."""

    def prepare(self, target_local_ns: int, phase_align: bool) -> None:
        """Called when a trigger arrives, before the instant (stream phase alignment)."""

    def preview(self) -> np.ndarray | None:
        return None

    def clip(self, start_local_ns: int, end_local_ns: int) -> list[Captured]:
        """The stream's frames exposed in ``[start, end]`` (camera clock), earliest first, once
        the window has closed (``--capture clip``)."""
        raise SourceError(f"the {type(self).__name__} cannot record clips (sim and opencv sources can)")

    def close(self) -> None:
        pass


class SimSource(Source):
    """A simulated camera of the default arc rig; knows only its own skewed clock.

    ``subject`` ``person`` (walking, ``motion_speed`` times real time) or ``cylinder`` (still).
    Its frames carry a focal guess with the scene's seeded error (``sim.scene.focal_guess_px``),
    never the true focal length, and in ``extra.sim`` what ``sim.rigtruth`` needs to render the
    same world.
    """

    can_still = True

    def __init__(self, clock, index: int, n_cameras: int, seed: int, image_size_wh=(800, 600),
                 fps: float = 30.0, supersample: int = 3, subject: str = "cylinder", motion_speed: float = 1.0):
        from sim.scene import SceneRenderer, arc_rig, default_scene, focal_guess_px

        self.clock = clock
        self.index, self.n_cameras, self.seed = index, n_cameras, seed
        try:
            scene = default_scene(seed, subject=subject, motion_speed=motion_speed)
        except ValueError as exc:
            raise SourceError(f"simulated camera: {exc}") from None
        self.subject, self.motion_speed = scene.subject, scene.motion_speed
        if scene.subject == "person":
            # Parsing the GLB takes 1-2.5 s: here, not in the first capture (that frame would be late).
            from sim.person import load_person

            load_person()
        cams = arc_rig(n_cameras, image_size_wh=tuple(image_size_wh), scene=scene)
        self.cam = list(cams.values())[index]
        self.id_hint = self.cam.name
        self.renderer = SceneRenderer(scene, self.cam, supersample=supersample)
        if self.subject == "person":
            self.renderer.render(clock.to_true_ns(clock.now_ns()))  # the first render's set-up (~0.3 s) too
        self.focal_px_guess = focal_guess_px(float(self.cam.K[0, 0]), seed, index)
        rng = np.random.default_rng(seed * 1000 + index)
        phase = rng.uniform(0, 1)
        # Each sensor runs at its own rate (phones differ: 29.97 vs 30.00 fps), seeded within 0.1 %.
        self.fps = fps * (1.0 + rng.uniform(-FPS_SPREAD, FPS_SPREAD))
        self.frame_period_ns = int(1e9 / self.fps)
        # The sensor's free-running frame train: a random phase on the camera's clock.
        self.phase_local_ns = clock.now_ns() + int(phase * self.frame_period_ns)
        self.phase_before: tuple[int, int] | None = None  # (local ns of the last alignment, the phase before it)

    def _extra(self, exposure_local_ns: int, true_ns: int) -> dict:
        return {"sim": {"index": self.index, "n_cameras": self.n_cameras, "seed": self.seed,
                        "image_size_wh": list(self.cam.image_size_wh), "true_exposure_ns": int(true_ns),
                        "exposure_local_ns": int(exposure_local_ns), "subject": self.subject,
                        "motion_speed": float(self.motion_speed)}}

    def prepare(self, target_local_ns: int, phase_align: bool) -> None:
        if phase_align:
            # Frames exposed before now keep the old phase (a clip's early frames are in the ring already).
            self.phase_before = (self.clock.now_ns(), self.phase_local_ns)
            self.phase_local_ns += phase_shift_ns(self.frame_period_ns, self.phase_local_ns, target_local_ns)

    def _train(self, phase_local_ns: int, start_local_ns: int, end_local_ns: int) -> list[int]:
        """Exposures of the frame train of ``phase_local_ns`` in ``[start, end]`` (camera clock)."""
        k0 = -(-(start_local_ns - phase_local_ns) // self.frame_period_ns)
        k1 = (end_local_ns - phase_local_ns) // self.frame_period_ns
        return [phase_local_ns + k * self.frame_period_ns for k in range(k0, k1 + 1)]

    def capture(self, target_local_ns: int, mode: str) -> Captured:
        if mode == "still":
            exposure = target_local_ns
        else:
            k = round((target_local_ns - self.phase_local_ns) / self.frame_period_ns)
            exposure = self.phase_local_ns + k * self.frame_period_ns
            sleep_until(self.clock, exposure)  # that frame must have been exposed
        true_ns = self.clock.to_true_ns(exposure)
        image = self.renderer.render(true_ns)
        return Captured(image, exposure, self._extra(exposure, true_ns), self.focal_px_guess)

    def preview(self) -> np.ndarray | None:
        return self.renderer.render(self.clock.to_true_ns(self.clock.now_ns()))

    def clip(self, start_local_ns: int, end_local_ns: int) -> list[Captured]:
        # The frames of the window on the sensor's train, rendered once it has closed (a real
        # camera would have them in its ring buffer), each at its own true exposure instant.
        shifted_at, old_phase = self.phase_before or (start_local_ns, self.phase_local_ns)
        exposures = self._train(self.phase_local_ns, max(start_local_ns, shifted_at), end_local_ns)
        if shifted_at > start_local_ns:  # the frames before a phase alignment ran on the old phase
            exposures = [e for e in self._train(old_phase, start_local_ns, shifted_at) if e < shifted_at] \
                + [e for e in exposures if e >= shifted_at]
        sleep_until(self.clock, end_local_ns)
        out = []
        for exposure in exposures:
            true_ns = self.clock.to_true_ns(exposure)
            extra = self._extra(exposure, true_ns)
            out.append(Captured(self.renderer.render(true_ns), exposure, extra, self.focal_px_guess))
        return out


class OpenCVSource(Source):
    """A webcam or stream (RTSP/MJPEG/HTTP) read by a thread into a ring buffer of timestamped frames."""

    def __init__(self, clock, spec: str, fps: float | None = None, ring: int = 64):
        self.clock = clock
        target = int(spec) if spec.isdigit() else spec
        self.cap = cv2.VideoCapture(target)
        if not self.cap.isOpened():
            raise SourceError(f"cannot open OpenCV source {spec!r}: no such device or the stream does not answer")
        if fps:
            self.cap.set(cv2.CAP_PROP_FPS, fps)
        self.ring: deque[tuple[int, np.ndarray]] = deque(maxlen=ring)
        self.lock = threading.Lock()
        self.running = True
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while self.running:
            ok, frame = self.cap.read()
            stamp = self.clock.now_ns()
            if not ok:
                time.sleep(0.01)
                continue
            with self.lock:
                self.ring.append((stamp, frame))

    def capture(self, target_local_ns: int, mode: str) -> Captured:
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            with self.lock:
                items = list(self.ring)
            if items and items[-1][0] >= target_local_ns:
                break
            time.sleep(0.002)
        if not items:
            raise SourceError("the OpenCV source delivered no frame")
        if mode == "still":
            # The first frame read after the instant is the closest a UVC device gets to a still.
            stamp, frame = next(((s, f) for s, f in items if s >= target_local_ns), items[-1])
        else:
            i, _ = nearest_frame_ns(np.array([s for s, _ in items]), target_local_ns)
            stamp, frame = items[i]
        return Captured(rgb_from_bgr(frame), stamp, {"ring": len(items)})

    def preview(self) -> np.ndarray | None:
        with self.lock:
            return rgb_from_bgr(self.ring[-1][1]) if self.ring else None

    def clip(self, start_local_ns: int, end_local_ns: int) -> list[Captured]:
        # The ring holds the last ``ring`` frames: a longer window keeps what is still in it.
        sleep_until(self.clock, end_local_ns)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            with self.lock:
                items = list(self.ring)
            if items and items[-1][0] >= end_local_ns:
                break
            time.sleep(0.005)
        frames = [Captured(rgb_from_bgr(f), s, {"ring": len(items)}) for s, f in items if start_local_ns <= s <= end_local_ns]
        if not frames:
            raise SourceError("the OpenCV source delivered no frame in the clip's window")
        return frames

    def close(self) -> None:
        self.running = False
        self.thread.join(timeout=1.0)
        self.cap.release()


class VideoSource(Source):
    """Replays a video file at its own frame rate, starting when the camera starts."""

    def __init__(self, clock, path: str):
        self.clock = clock
        p = Path(path)
        if not p.is_file():
            raise SourceError(f"video file {path} does not exist")
        self.cap = cv2.VideoCapture(str(p))
        self.count = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = self.cap.get(cv2.CAP_PROP_FPS) or 30.0
        if not self.cap.isOpened() or self.count <= 0:
            raise SourceError(f"video file {path} cannot be read by OpenCV")
        self.period_ns = int(1e9 / fps)
        self.start_ns = clock.now_ns()
        self.id_hint = p.stem
        self.lock = threading.Lock()

    def _read(self, index: int) -> np.ndarray:
        with self.lock:
            self.cap.set(cv2.CAP_PROP_POS_FRAMES, index)
            ok, frame = self.cap.read()
        if not ok:
            raise SourceError(f"cannot read frame {index} of the video")
        return rgb_from_bgr(frame)

    def capture(self, target_local_ns: int, mode: str) -> Captured:
        k = round((target_local_ns - self.start_ns) / self.period_ns)
        index = k % self.count
        return Captured(self._read(index), self.start_ns + k * self.period_ns, {"video_frame": int(index)})

    def preview(self) -> np.ndarray | None:
        k = (self.clock.now_ns() - self.start_ns) // self.period_ns
        return self._read(int(k % self.count))


class FolderSource(Source):
    """One still per shot from a folder of images, in name order (EXIF orientation honoured)."""

    can_still = True

    def __init__(self, clock, path: str):
        self.clock = clock
        p = Path(path)
        if not p.is_dir():
            raise SourceError(f"image folder {path} does not exist")
        self.files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise SourceError(f"image folder {path} holds no images ({', '.join(sorted(IMAGE_SUFFIXES))})")
        self.next = 0
        self.id_hint = p.name

    def capture(self, target_local_ns: int, mode: str) -> Captured:
        f = self.files[self.next % len(self.files)]
        self.next += 1
        try:
            img = read_rgb(f)  # applies the EXIF orientation
        except ImageReadError:
            raise SourceError(f"image {f} is not readable") from None
        return Captured(img, target_local_ns, {"file": f.name})


def open_source(spec: str, clock, fps: float | None = None, sim_index: int = 0, sim_cameras: int = 8,
                sim_seed: int = 0, sim_size_wh: tuple[int, int] = (800, 600), sim_subject: str = "cylinder",
                motion_speed: float = 1.0) -> Source:
    """Parse ``--source`` and open it (``fps``: stream rate, sim default 30; ``sim_*``, ``motion_speed``:
    the simulated arc and its subject)."""
    kind, _, rest = spec.partition(":")
    if kind == "sim":
        return SimSource(clock, sim_index, sim_cameras, sim_seed, tuple(sim_size_wh), fps or 30.0,
                         subject=sim_subject, motion_speed=motion_speed)
    if kind == "opencv" and rest:
        return OpenCVSource(clock, rest, fps)
    if kind == "video" and rest:
        return VideoSource(clock, rest)
    if kind == "folder" and rest:
        return FolderSource(clock, rest)
    raise SourceError(
        f"unknown camera source {spec!r}: use sim, opencv:<index-or-url>, video:<file> or folder:<dir>"
    )
