"""Writing the bullet-time video: H.264 yuv420p MP4 (PyAV, libx264), optional GIF and animated WebP (Pillow), frames;
reading one frame of a video (OpenCV, which the light install has too).

opencv-python-headless cannot write H.264 (only mp4v, which browsers do not play); PyAV's
wheels bundle libx264. yuv420p needs even dimensions: an odd width or height is padded by one
pixel (edge replicated). Every file is written to a temporary name and renamed.
"""

from __future__ import annotations

import os
import queue
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from viewsynth.imageio import encode_image, rgb_from_bgr


class VideoError(RuntimeError):
    """The video cannot be written."""


def _tmp_in(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp creates 0600; the video is for everyone who reads the shot
    return Path(tmp)


def _even(frame: np.ndarray) -> np.ndarray:
    h, w = frame.shape[:2]
    if h % 2 or w % 2:
        frame = cv2.copyMakeBorder(frame, 0, h % 2, 0, w % 2, cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(frame)


class H264Writer:
    """Streaming H.264 (yuv420p) MP4 writer.

    Args:
        path: output ``.mp4``; written to a temporary name and renamed on ``close``.
        fps: frames per second (integer or float).
        crf: x264 constant rate factor (lower = better; 18-23 is visually good).
        preset: x264 preset (``ultrafast`` .. ``veryslow``).

        background: encode on a thread of its own (x264 releases the GIL), so the caller can
            render the next frame meanwhile; ``write`` then only converts the frame to I420 and
            queues it (at most ``queue_frames``), and errors surface at the next ``write`` or at
            ``close``.

    Use as a context manager; ``write(rgb)`` takes (H, W, 3) uint8 RGB frames of one size.
    ``encode_s`` accumulates the seconds spent converting and encoding.
    """

    def __init__(self, path: str | os.PathLike, fps: float = 30.0, crf: int = 20, preset: str = "superfast",
                 background: bool = False, queue_frames: int = 8):
        import av
        from fractions import Fraction

        self.path = Path(path)
        self._tmp = _tmp_in(self.path)
        self.fps = fps
        self.frames = 0
        self._convert_s = 0.0  # caller's thread
        self._x264_s = 0.0  # encoder's thread (the caller's without ``background``)
        self._size = None
        try:
            self._container = av.open(str(self._tmp), mode="w", format="mp4", options={"movflags": "+faststart"})
            rate = Fraction(fps).limit_denominator(1001)
            self._stream = self._container.add_stream("libx264", rate=rate)
        except Exception as exc:  # PyAV raises its own error types per codec and format
            self._tmp.unlink(missing_ok=True)
            raise VideoError(f"cannot open an H.264 writer for {self.path}: {exc}") from exc
        self._stream.pix_fmt = "yuv420p"
        # On its own thread x264 runs single-threaded: the other cores are rendering, and its
        # frame threads would cost 15 % more CPU per frame (measured at 800x600, superfast).
        self._stream.options = {"crf": str(int(crf)), "preset": preset, **({"threads": "1"} if background else {})}
        self._av = av
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        if background:
            self._queue = queue.Queue(maxsize=max(1, int(queue_frames)))
            self._thread = threading.Thread(target=self._encode_loop, name="h264-encoder", daemon=True)
            self._thread.start()

    def write(self, rgb: np.ndarray) -> None:
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise VideoError(f"frames must be (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
        self._raise_encoder_error()
        t0 = time.perf_counter()
        frame = _even(rgb)
        if self._size is None:
            self._size = frame.shape[:2]
            self._stream.height, self._stream.width = self._size
        elif frame.shape[:2] != self._size:
            raise VideoError(f"frame {self.frames} is {frame.shape[:2]}, earlier frames {self._size}")
        # OpenCV's I420 (BT.601, limited range, like swscale's) averages the chroma; it is faster too.
        vf = self._av.VideoFrame.from_ndarray(cv2.cvtColor(frame, cv2.COLOR_RGB2YUV_I420), format="yuv420p")
        self.frames += 1
        self._convert_s += time.perf_counter() - t0
        if self._queue is not None:
            self._queue.put(vf)
        else:
            self._encode(vf)

    def _encode(self, vf) -> None:
        t0 = time.perf_counter()
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self._x264_s += time.perf_counter() - t0

    def _encode_loop(self) -> None:
        while True:
            vf = self._queue.get()
            if vf is None:
                return
            if self._error is None:
                try:
                    self._encode(vf)
                except BaseException as exc:  # handed to the caller's thread
                    self._error = exc

    @property
    def encode_s(self) -> float:
        """Seconds spent converting and encoding (summed over both threads)."""
        return self._convert_s + self._x264_s

    def _raise_encoder_error(self) -> None:
        if self._error is not None:
            raise VideoError(f"encoding {self.path} failed: {self._error}") from self._error

    def _stop_thread(self) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None

    def close(self) -> Path:
        self._stop_thread()
        t0 = time.perf_counter()
        try:
            self._raise_encoder_error()
            if self.frames:
                for packet in self._stream.encode():
                    self._container.mux(packet)
            self._container.close()
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise
        self._x264_s += time.perf_counter() - t0
        if not self.frames:
            self._tmp.unlink(missing_ok=True)
            raise VideoError(f"no frames were written to {self.path}")
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        try:
            self._stop_thread()
            self._container.close()
        finally:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "H264Writer":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _pil_frames(frames: list[np.ndarray], width_px: int) -> list:
    """PIL images of RGB frames, downscaled to ``width_px`` wide (narrower frames keep their size)."""
    from PIL import Image

    if not frames:
        raise VideoError("no frames for the animation")
    imgs = []
    for f in frames:
        h, w = f.shape[:2]
        if w > width_px:
            f = cv2.resize(f, (width_px, max(1, round(h * width_px / w))), interpolation=cv2.INTER_AREA)
        imgs.append(Image.fromarray(f))
    return imgs


def _save_animation(path: Path, imgs: list, fmt: str, fps: float, **options) -> Path:
    tmp = _tmp_in(path)
    try:
        imgs[0].save(tmp, format=fmt, save_all=True, append_images=imgs[1:], duration=round(1000 / fps), loop=0,
                     **options)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_gif(path: str | os.PathLike, frames: list[np.ndarray], fps: float = 15.0, width_px: int = 480) -> Path:
    """Write an animated GIF (palette per frame, looping), downscaled to ``width_px`` wide."""
    from PIL import Image

    # Fast octree: a hundred times faster than the adaptive (median cut) palette, as good on video frames.
    imgs = [im.quantize(colors=256, method=Image.Quantize.FASTOCTREE) for im in _pil_frames(frames, width_px)]
    return _save_animation(Path(path), imgs, "GIF", fps)


def write_webp(path: str | os.PathLike, frames: list[np.ndarray], fps: float = 15.0, width_px: int = 480,
               quality: int = 80) -> Path:
    """Write an animated WebP (lossy, ``quality`` 0..100, looping), downscaled to ``width_px`` wide."""
    return _save_animation(Path(path), _pil_frames(frames, width_px), "WEBP", fps, quality=quality, method=4)


def write_frames(folder: str | os.PathLike, frames, prefix: str = "frame", ext: str = "png") -> list[Path]:
    """Write frames as ``<folder>/<prefix>_0000.<ext>`` (RGB in, converted for OpenCV)."""
    from viewsynth.camera import write_atomic

    folder = Path(folder)
    out = []
    for k, f in enumerate(frames):
        try:
            data = encode_image(f, f".{ext}")
        except ValueError as exc:
            raise VideoError(f"cannot encode frame {k} as {ext}") from exc
        p = folder / f"{prefix}_{k:04d}.{ext}"
        write_atomic(p, data)
        out.append(p)
    return out


def probe(path: str | os.PathLike) -> dict:
    """Codec, pixel format, size, frame count and rate of a video (PyAV)."""
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        n = sum(1 for _ in c.decode(s))
        return {"codec": s.codec_context.name, "pix_fmt": s.codec_context.pix_fmt, "width": s.codec_context.width,
                "height": s.codec_context.height, "frames": n, "fps": float(s.average_rate or 0)}


def read_frames(path: str | os.PathLike, indices: list[int] | None = None) -> list[np.ndarray]:
    """Decode frames of a video as RGB (all, or those at ``indices``)."""
    import av

    want = None if indices is None else set(int(i) for i in indices)
    out = []
    with av.open(str(path)) as c:
        for k, fr in enumerate(c.decode(video=0)):
            if want is None or k in want:
                out.append(fr.to_ndarray(format="rgb24"))
    return out


def read_video_frame(path: str | os.PathLike, frame_index: int | None = None,
                     time_s: float | None = None) -> tuple[np.ndarray, int]:
    """One frame of a video file as (H, W, 3) uint8 RGB, by index or by time (OpenCV's decoder).

    Args:
        path: the video file.
        frame_index: 0-based frame number (default 0).
        time_s: seconds from the start instead, rounded to the nearest frame at the file's rate
            (30 fps when the file does not say); wins over ``frame_index``.

    Returns:
        (RGB image, the frame index read).

    Raises:
        VideoError: the file cannot be opened, has no such frame, or the frame does not decode.
    """
    path = Path(path)
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise VideoError(f"video {path} cannot be read by OpenCV")
        fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        index = int(round(time_s * fps)) if time_s is not None else int(frame_index or 0)
        if not 0 <= index < max(count, 1):
            raise VideoError(f"video {path.name} has {count} frames; frame {index} does not exist")
        cap.set(cv2.CAP_PROP_POS_FRAMES, index)
        ok, img = cap.read()
    finally:
        cap.release()
    if not ok:
        raise VideoError(f"cannot read frame {index} of {path}")
    return rgb_from_bgr(img), index
