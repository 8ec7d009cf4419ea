"""The shot folder of DESIGN.md ("Files"): the one owner of its paths, its JSON I/O and its staging.

::

    DIR/shots/<shot>/
        shot.json  calibration.json  geometry.json  points.ply  bullet_time.mp4 (.gif)  report.json
        frames/<cam>.jpg  frames/<cam>.json          (timing evidence)
        textures/<cam>_fg.png (RGBA)  <cam>_bg.jpg  <cam>_mask.png
        depth/<cam>.png (uint16 x depth_unit_m)  depth/<cam>_conf.png  depth/<cam>.json
        clips/<cam>/<n>.jpg  clips/<cam>.json       (clip mode: frames, per-frame host times)
        at/<T>/  bullet_time@<T>.mp4                (a render at another instant of the clips)
        truth/                                      (simulated shots)

Every file is written to a temporary name and renamed (``write_atomic``). Nothing here talks to
Zenoh; the host, the workers, the offline commands and the benches all name files through this.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from protocol.ids import check_id
from viewsynth.camera import CameraModel, save_calibration, write_atomic

SHOTS = "shots"
FRAMES, TEXTURES, DEPTH, CLIPS, TRUTH = "frames", "textures", "depth", "clips", "truth"
SHOT_JSON, CALIBRATION_JSON, REPORT_JSON = "shot.json", "calibration.json", "report.json"
GEOMETRY_JSON, POINTS_PLY, VIDEO, VIDEO_GIF = "geometry.json", "points.ply", "bullet_time.mp4", "bullet_time.gif"
VIDEO_WEBP, RENDERS, RENDER_JSON = "bullet_time.webp", "renders", "render.json"
AT = "at"
# An instant of the clips, seconds from the trigger (``+0.400``), or a time slice's two (``-0.400_+0.400``).
INSTANT_LABEL_RE = re.compile(r"[+-]\d{1,3}\.\d{3}(_[+-]\d{1,3}\.\d{3})?")
# A render's video files by kind: the mp4, its GIF and animated WebP, and the boomerang (forth and back) of each.
VIDEO_FILES = {"mp4": VIDEO, "gif": VIDEO_GIF, "webp": VIDEO_WEBP, "boomerang_mp4": "bullet_time_boomerang.mp4",
               "boomerang_gif": "bullet_time_boomerang.gif", "boomerang_webp": "bullet_time_boomerang.webp"}
TEXTURE_KINDS = ("fg", "bg", "mask")
TEXTURE_SUFFIX = {"fg": "_fg.png", "bg": "_bg.jpg", "mask": "_mask.png"}

# What the host's store serves (``store/<shot>/**``): these top-level files, and files under these folders.
STORE_ALLOWED_TOP = (FRAMES, TEXTURES, DEPTH, TRUTH, RENDERS, CLIPS)
STORE_ALLOWED_FILES = (SHOT_JSON, CALIBRATION_JSON, GEOMETRY_JSON, POINTS_PLY, REPORT_JSON, *VIDEO_FILES.values())


class StoreError(ValueError):
    """A request would read or write outside the store, or the disk refused."""


def write_json(path: Path, obj) -> None:
    """``obj`` as indented, key-sorted JSON, written atomically."""
    write_atomic(Path(path), json.dumps(obj, indent=2, sort_keys=True).encode())


def read_json(path: Path, default=None):
    """The JSON at ``path``, or ``default`` when there is no such file (a bad file raises)."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        return default


def shots_root(data_dir: Path) -> Path:
    """``DIR/shots``: every shot folder of a data folder."""
    return Path(data_dir) / SHOTS


def shot_path(data_dir: Path, shot: str) -> Path:
    """``DIR/shots/<shot>``; the shot id is checked (it becomes a file name)."""
    return shots_root(data_dir) / check_id(shot, "shot id")


def safe_relpath(relpath: str) -> str:
    """Accept only ``<file>`` of STORE_ALLOWED_FILES or ``<top>/<name>[/<name>]`` with plain names."""
    parts = relpath.split("/")
    if any(p in ("", ".", "..") or "\\" in p or "\x00" in p for p in parts):
        raise StoreError(f"unsafe store path {relpath!r}")
    if len(parts) == 1 and (parts[0] in STORE_ALLOWED_FILES or _is_instant_video(parts[0])):
        return relpath
    if parts[0] in STORE_ALLOWED_TOP and 2 <= len(parts) <= 3:
        return relpath
    raise StoreError(f"store path {relpath!r} is not part of a shot folder")


def check_instant_label(label: str) -> str:
    """``label`` if it names an instant of the clips (``INSTANT_LABEL_RE``), else StoreError."""
    if not isinstance(label, str) or not INSTANT_LABEL_RE.fullmatch(label):
        raise StoreError(f"invalid instant label {label!r}: seconds from the trigger as +0.400, or two as -0.400_+0.400")
    return label


def _is_instant_video(name: str) -> bool:
    stem = name.removeprefix("bullet_time@").removesuffix(".mp4")
    return name != stem and bool(INSTANT_LABEL_RE.fullmatch(stem))


@dataclass(frozen=True)
class ShotDir:
    """One shot folder. ``ShotDir(path)`` for any folder (offline commands, benches);
    ``ShotDir.of(data_dir, shot)`` for ``DIR/shots/<shot>``."""

    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    @classmethod
    def of(cls, data_dir: Path, shot: str) -> ShotDir:
        return cls(shot_path(data_dir, shot))

    @property
    def shot(self) -> str:
        return self.root.name

    # -- paths ------------------------------------------------------------------------------
    @property
    def frames_dir(self) -> Path:
        return self.root / FRAMES

    def frame_jpg(self, cam: str) -> Path:
        return self.root / FRAMES / f"{cam}.jpg"

    def frame_image(self, cam: str, suffix: str = ".jpg") -> Path:
        """``frames/<cam><suffix>``: offline material may stage PNG frames as they are."""
        return self.root / FRAMES / f"{cam}{suffix}"

    def frame_json(self, cam: str) -> Path:
        """The frame's timing evidence (``FrameMsg`` fields the host keeps)."""
        return self.root / FRAMES / f"{cam}.json"

    def frame_cams(self) -> list[str]:
        """The cameras with a ``frames/<cam>.jpg``, sorted."""
        return sorted(p.stem for p in self.frames_dir.glob("*.jpg"))

    @property
    def shot_json(self) -> Path:
        return self.root / SHOT_JSON

    @property
    def calibration_json(self) -> Path:
        return self.root / CALIBRATION_JSON

    @property
    def geometry_json(self) -> Path:
        return self.root / GEOMETRY_JSON

    @property
    def points_ply(self) -> Path:
        return self.root / POINTS_PLY

    @property
    def video(self) -> Path:
        return self.root / VIDEO

    @property
    def gif(self) -> Path:
        """The video as a GIF (on request)."""
        return self.root / VIDEO_GIF

    def videos(self, render_id: str | None = None) -> dict[str, Path]:
        """The video files of the shot's render (``VIDEO_FILES`` kinds), or of the re-render
        ``render_id`` (``renders/<render_id>/``); which exist depends on what was asked."""
        base = self.root if render_id is None else self.render_dir(render_id)
        return {kind: base / name for kind, name in VIDEO_FILES.items()}

    def render_dir(self, render_id: str) -> Path:
        """``renders/<render_id>/``: one re-render (other duration, speed or easing) of the shot."""
        return self.root / RENDERS / check_id(render_id, "render id")

    def render_json(self, render_id: str) -> Path:
        """``renders/<render_id>/render.json``: the options and result of that re-render."""
        return self.render_dir(render_id) / RENDER_JSON

    def render_ids(self) -> list[str]:
        """The shot's re-renders that finished (their render.json exists), oldest first."""
        d = self.root / RENDERS
        return sorted(p.name for p in d.iterdir() if (p / RENDER_JSON).is_file()) if d.is_dir() else []

    def store_files(self) -> list[str]:
        """The store relpaths of every file the host's store would serve for this shot."""
        out = []
        for p in sorted(self.root.rglob("*")):
            if p.is_file() and not p.name.startswith("."):
                rel = p.relative_to(self.root).as_posix()
                try:
                    out.append(safe_relpath(rel))
                except StoreError:
                    continue
        return out

    @property
    def report_json(self) -> Path:
        return self.root / REPORT_JSON

    @property
    def textures_dir(self) -> Path:
        return self.root / TEXTURES

    def texture_paths(self, cam: str) -> dict[str, Path]:
        """``{"fg": textures/<cam>_fg.png, "bg": textures/<cam>_bg.jpg, "mask": textures/<cam>_mask.png}``."""
        return {k: self.root / TEXTURES / f"{cam}{TEXTURE_SUFFIX[k]}" for k in TEXTURE_KINDS}

    def has_textures(self, cam: str) -> bool:
        """All three texture files of ``cam`` are on disk."""
        return all(p.is_file() for p in self.texture_paths(cam).values())

    def has_geometry(self) -> bool:
        return self.geometry_json.is_file() and self.points_ply.is_file()

    def depth(self, cam: str) -> Path:
        """``depth/<cam>.png``: uint16 subject depth, metres = value x ``depth_unit_m`` of
        ``depth_json``, 0 = none (``pipeline.depth``)."""
        return self.root / DEPTH / f"{cam}.png"

    def depth_conf(self, cam: str) -> Path:
        """``depth/<cam>_conf.png``: uint8 confidence x ``conf_scale`` of ``depth_json``."""
        return self.root / DEPTH / f"{cam}_conf.png"

    def depth_json(self, cam: str) -> Path:
        """``depth/<cam>.json``: ``depth_unit_m``, ``conf_scale``, ``size_wh``, ``source``, ``k``."""
        return self.root / DEPTH / f"{cam}.json"

    def clip(self, cam: str) -> Path:
        """``clips/<cam>.mp4``: a clip a camera sent as H.264 (none does yet: JPEG frames, ``clip_frame``)."""
        return self.root / CLIPS / f"{cam}.mp4"

    def clip_json(self, cam: str) -> Path:
        """``clips/<cam>.json``: the clip's frames with their host times and uncertainty (``pipeline.clips``)."""
        return self.root / CLIPS / f"{cam}.json"

    def clip_frame(self, cam: str, n: int) -> Path:
        """``clips/<cam>/<n>.jpg``: frame ``n`` (0 = earliest kept) of the camera's clip."""
        return self.root / CLIPS / check_id(cam, "camera id") / f"{int(n):04d}.jpg"

    def clip_cams(self) -> list[str]:
        """The cameras with a ``clips/<cam>.json``, sorted."""
        d = self.root / CLIPS
        return sorted(p.stem for p in d.glob("*.json")) if d.is_dir() else []

    def read_clip(self, cam: str, default=None):
        return read_json(self.clip_json(cam), default)

    def write_clip(self, cam: str, jpegs: list[bytes], record: dict) -> None:
        """The clip's frames, then ``clips/<cam>.json`` (a reader that finds the JSON finds every frame)."""
        for n, jpeg in enumerate(jpegs):
            write_atomic(self.clip_frame(cam, n), jpeg)
        write_json(self.clip_json(cam), record)

    def at(self, label: str) -> ShotDir:
        """``at/<label>/``: a shot folder of its own for the instant ``label`` (``pipeline.clips.instant_label``)."""
        return ShotDir(self.root / AT / check_instant_label(label))

    def at_video(self, label: str) -> Path:
        """``bullet_time@<label>.mp4``: the video frozen at that instant (or a time slice's)."""
        return self.root / f"bullet_time@{check_instant_label(label)}.mp4"

    @property
    def truth_dir(self) -> Path:
        return self.root / TRUTH

    def store_path(self, relpath: str) -> Path:
        """The file a ``store/<shot>/<relpath>`` query names (checked by ``safe_relpath``)."""
        return self.root / safe_relpath(relpath)

    # -- JSON -------------------------------------------------------------------------------
    def read_shot(self, default=None):
        return read_json(self.shot_json, default)

    def write_shot(self, info: dict) -> None:
        write_json(self.shot_json, info)

    def read_frame_evidence(self, cam: str, default=None):
        """``frames/<cam>.json``, or ``default`` when the frame has none."""
        return read_json(self.frame_json(cam), default)

    def read_report(self, default=None):
        return read_json(self.report_json, default)

    def write_report(self, report: dict) -> None:
        """Only ``pipeline.report`` calls this: it is the one writer of ``report.json``."""
        write_json(self.report_json, report)

    # -- writing ----------------------------------------------------------------------------
    def write_frame(self, cam: str, jpeg: bytes, evidence: dict, suffix: str = ".jpg") -> None:
        """``frames/<cam>.jpg`` and its evidence, each atomically (the image first: a reader that
        sees the evidence finds the image)."""
        write_atomic(self.frame_image(cam, suffix), jpeg)
        write_json(self.frame_json(cam), evidence)

    def write_textures(self, cam: str, encoded: dict[str, bytes]) -> dict[str, Path]:
        """Write ``{"fg": png, "bg": jpg, "mask": png}`` bytes to ``textures/``; returns the paths.

        The foreground goes last: a reader that finds ``<cam>_fg.png`` finds all three.
        """
        paths = self.texture_paths(cam)
        for k in ("mask", "bg", "fg"):
            write_atomic(paths[k], encoded[k])
        return paths

    def write_depth(self, cam: str, depth_png: bytes, conf_png: bytes, meta: dict) -> list[Path]:
        """One camera's depth files as received (``protocol.messages.Depth``); returns the paths.

        The JSON goes last, as ``pipeline.depth.write_depth`` writes it: a reader that finds
        ``depth/<cam>.json`` finds both images.
        """
        write_atomic(self.depth(cam), depth_png)
        write_atomic(self.depth_conf(cam), conf_png)
        write_json(self.depth_json(cam), meta)
        return [self.depth(cam), self.depth_conf(cam), self.depth_json(cam)]

    def stage(self, frames: dict[str, tuple[bytes, dict]], shot_info: dict | None = None,
              calibration: dict[str, CameraModel] | None = None, suffix: str = ".jpg") -> None:
        """Lay out a shot folder as the host would, for the offline command, benches and tools.

        Args:
            frames: ``{cam: (image bytes, evidence)}``; evidence gets ``cam`` and ``shot`` if absent.
            shot_info: ``shot.json`` (None: none written).
            calibration: the cameras for ``calibration.json`` (None: none written).
            suffix: the frames' file suffix (``.jpg``; ``.png`` for PNG material kept as it is).
        """
        for cam, (image, evidence) in frames.items():
            self.write_frame(cam, image, {"cam": cam, "shot": self.shot, **evidence}, suffix)
        if calibration is not None:
            save_calibration(self.calibration_json, calibration)
        if shot_info is not None:
            self.write_shot(shot_info)


def check_free_space(path: Path, need_bytes: int, reserve_bytes: int) -> None:
    """Raise StoreError when writing ``need_bytes`` would leave less than ``reserve_bytes`` free."""
    path.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(path).free
    if free - need_bytes < reserve_bytes:
        raise StoreError(
            f"disk nearly full at {path}: {free // 2**20} MiB free, {reserve_bytes // 2**20} MiB reserve; "
            "free space or lower --keep"
        )


def prune_shots(data_dir: Path, keep: int, protect: set[str] = frozenset()) -> list[str]:
    """Delete all but the newest ``keep`` shot folders (name order = time order); returns removed ids.

    ``keep`` 0 removes every shot not in ``protect`` (the host calls it with ``--keep`` - 1 before
    a new shot); protected shots are neither removed nor counted.
    """
    root = shots_root(data_dir)
    if keep < 0 or not root.is_dir():
        return []
    shots = sorted(p for p in root.iterdir() if p.is_dir() and p.name not in protect)
    removed = []
    for p in shots[:max(0, len(shots) - keep)]:
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p.name)
    return removed


def remove_partial_files(data_dir: Path) -> list[Path]:
    """Remove the temporary files a killed writer left (``write_atomic``'s ``.<name>.*.tmp``)."""
    root = shots_root(data_dir)
    removed = []
    if root.is_dir():
        for p in root.rglob(".*.tmp"):
            try:
                p.unlink()
                removed.append(p)
            except OSError:
                pass
    return removed
