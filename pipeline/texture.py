"""The texture stage: one camera's segmentation, textures and background inpainting (no Zenoh).

``texture_camera`` reads ``frames/<cam>.jpg`` of a shot folder and writes the camera's three
texture files (``ShotDir.texture_paths``); the texture worker, ``freezeframe process`` and the
benchmarks call it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from pipeline.options import SegmenterOptions, TextureOptions
from pipeline.shotdir import ShotDir
from viewsynth import imageio
from viewsynth.inpaint import METHODS, SourceView, hole_from_mask, inpaint_background
from viewsynth.scene import ShotGeometry
from viewsynth.segment import (
    PERSON_PARTS,
    POSE_SPEC,
    SELFIE_SPEC,
    AutoSegmenter,
    OnnxSpec,
    PersonSegmenter,
    Segmentation,
    cylinder_outline,
    installed_person_model,
    make_segmenter,
    segment_image,
)
from viewsynth.textures import encode_textures, make_textures, to_u8

log = logging.getLogger("freezeframe.texture")

DEFAULT_NEIGHBOURS = TextureOptions.neighbours
DEFAULT_HOLE_DILATE_PX = TextureOptions.hole_dilate_px


# --- the stage function ----------------------------------------------------------------

read_rgb = imageio.read_rgb  # raises ImageReadError (a ValueError) naming the file


def load_geometry(shot_dir: str | Path) -> ShotGeometry | None:
    """The shot's ``geometry.json`` + ``points.ply`` if the geometry worker wrote them, else None."""
    shot_dir = Path(shot_dir)
    if not ShotDir(shot_dir).has_geometry():
        return None
    try:
        return ShotGeometry.load(shot_dir)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        log.warning("%s: geometry unreadable (%s); going on without it", shot_dir, exc)
        return None


def neighbour_cameras(geometry: ShotGeometry, cam: str, shot: ShotDir, k: int) -> list[str]:
    """Up to ``k`` other cameras of the geometry with a stored frame, nearest centre first."""
    if cam not in geometry.cameras:
        return []
    c0 = geometry.cameras[cam].center
    others = [n for n in geometry.cameras if n != cam and shot.frame_jpg(n).is_file()]
    return sorted(others, key=lambda n: float(np.linalg.norm(geometry.cameras[n].center - c0)))[:k]


def proxy_mask(geometry, cam: str, size_wh: tuple[int, int], grow: float = 0.25) -> np.ndarray | None:
    """(H, W) uint8 0/255: the cylinder proxy's outline in ``cam``, grown by ``grow`` of its width; None without one."""
    outline = cylinder_outline(geometry, cam)
    if outline is None:
        return None
    w, h = size_wh
    k = np.array([w, h], float) / np.array(geometry.cameras[cam].image_size_wh, float)
    m = np.zeros((h, w), np.uint8)
    cv2.fillPoly(m, [np.round(outline * k).astype(np.int32)], 255)
    width = float(np.ptp(outline[:, 0]) * k[0])
    r = max(3, int(round(grow * width)))
    # grown by a disc of radius r: the distance to the outline (a 2r+1 elliptic kernel took ~2 s
    # a camera at 800x1422, the distance transform ~10 ms)
    dist = cv2.distanceTransform(255 - m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(dist <= r, np.uint8(255), np.uint8(0))


class NeighbourMasks:
    """Subject masks of neighbouring views: the stored ``textures/<cam>_mask.png`` when there is
    one, else a stand-in made here (and kept for the next camera of the same shot).

    Its owner (the texture worker, or one offline run) drops a shot's masks with ``drop`` once the
    shot needs no more textures; ``max_items`` bounds it for shots never dropped.
    """

    def __init__(self, max_items: int = 64):
        self.items: dict[tuple[str, str], np.ndarray] = {}
        self.max_items = max_items
        self.lock = threading.Lock()

    def drop(self, shot_dir: str | Path) -> None:
        """Forget every mask of one shot folder."""
        with self.lock:
            for key in [k for k in self.items if k[0] == str(shot_dir)]:
                del self.items[key]

    def put(self, shot_dir: Path, cam: str, mask: np.ndarray) -> None:
        """Keep one camera's mask of what its neighbours must not copy (its background hole)."""
        with self.lock:
            if len(self.items) >= self.max_items:
                self.items.pop(next(iter(self.items)))
            self.items[(str(shot_dir), cam)] = mask

    def get(self, shot_dir: Path, cam: str, image: np.ndarray, segmenter, geometry) -> np.ndarray:
        key = (str(shot_dir), cam)
        with self.lock:
            if key in self.items:
                return self.items[key]
        path = ShotDir(shot_dir).texture_paths(cam)["mask"]
        m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
        if m is None or m.shape != image.shape[:2]:
            # Not segmented yet (another worker has it, or it comes later): the foreground proxy's
            # outline, grown, is a cheap conservative stand-in (those pixels are never copied).
            m = proxy_mask(geometry, cam, image.shape[1::-1])
            if m is None:
                m = segment_image(image, segmenter, geometry, cam).mask
        self.put(shot_dir, cam, m)
        return m


def texture_camera(shot_dir: str | Path, cam: str, geometry_or_None: ShotGeometry | None, segmenter,
                   inpaint: str = "multiview", neighbours: int = DEFAULT_NEIGHBOURS,
                   hole_dilate_px: int = DEFAULT_HOLE_DILATE_PX, feather_px: float | None = None,
                   write: bool = True, masks: NeighbourMasks | None = None) -> dict:
    """Segment one camera's frame, build its textures, inpaint its background, write the files.

    Reads ``frames/<cam>.jpg``; writes ``textures/<cam>_fg.png`` (RGBA), ``<cam>_bg.jpg`` and
    ``<cam>_mask.png`` atomically. With geometry, the segmenter crops around the subject (or
    seeds GrabCut) and ``multiview`` first copies the background from the ``neighbours``
    nearest cameras through the background plane; without geometry it falls back to Telea.
    ``masks`` keeps the neighbours' masks across the cameras of a shot (None: this call only).

    Returns:
        ``{"cam", "files": {fg, bg, mask}, "encoded": {fg, bg, mask} bytes, "textures":
        Textures, "segmenter", "box", "inpaint": info, "stages_s": {"segmentation",
        "inpainting"}, "geometry": bool, "image_size_wh"}``.
    """
    if inpaint not in METHODS:
        raise ValueError(f"unknown inpainting method {inpaint!r}; one of {', '.join(METHODS)}")
    masks = masks if masks is not None else NeighbourMasks()
    segmented = segment_camera(shot_dir, cam, geometry_or_None, segmenter, feather_px=feather_px, masks=masks)
    return finish_textures(shot_dir, segmented, segmenter, inpaint=inpaint, neighbours=neighbours,
                           hole_dilate_px=hole_dilate_px, write=write, masks=masks)


@dataclasses.dataclass
class SegmentedCamera:
    """One camera's photo and segmentation, before its background is inpainted.

    Attributes:
        cam: the camera id; image: (H, W, 3) uint8 RGB, its ``frames/<cam>.jpg``.
        seg: the segmenter's ``viewsynth.segment.Segmentation``.
        geometry: the shot's geometry, or None when there is none or it lacks this camera.
    """

    cam: str
    image: np.ndarray
    seg: Segmentation
    geometry: ShotGeometry | None

    @property
    def alpha_u8(self) -> np.ndarray:
        """(H, W) uint8: the alpha the camera's foreground texture carries."""
        return to_u8(self.seg.alpha)


def segment_camera(shot_dir: str | Path, cam: str, geometry_or_None: ShotGeometry | None, segmenter,
                   feather_px: float | None = None, masks: NeighbourMasks | None = None) -> SegmentedCamera:
    """The first half of ``texture_camera``: read and segment one camera's frame, and keep what its
    neighbours must not copy in ``masks`` (its background hole, when it is more than the mask).

    The hull needs only this of every camera (``pipeline.render.start_depth``)."""
    shot = ShotDir(shot_dir)
    image = read_rgb(shot.frame_jpg(cam))
    geometry = geometry_or_None
    if geometry is not None and cam not in geometry.cameras:
        log.info("camera %s is not registered in the geometry; texturing it without", cam)
        geometry = None
    seg = segment_image(image, segmenter, geometry, cam, feather_px=feather_px)
    if seg.hole is not None and masks is not None:  # the neighbours copy nothing of it either (the stored mask is the subject's)
        masks.put(Path(shot_dir), cam, np.clip(seg.hole * 255 + 0.5, 0, 255).astype(np.uint8))
    return SegmentedCamera(cam, image, seg, geometry)


def finish_textures(shot_dir: str | Path, segmented: SegmentedCamera, segmenter, inpaint: str = "multiview",
                    neighbours: int = DEFAULT_NEIGHBOURS, hole_dilate_px: int = DEFAULT_HOLE_DILATE_PX,
                    write: bool = True, masks: NeighbourMasks | None = None) -> dict:
    """The second half of ``texture_camera``: inpaint the segmented camera's background, make and
    write its textures; returns what ``texture_camera`` does."""
    if inpaint not in METHODS:
        raise ValueError(f"unknown inpainting method {inpaint!r}; one of {', '.join(METHODS)}")
    shot_dir = Path(shot_dir)
    shot = ShotDir(shot_dir)
    masks = masks if masks is not None else NeighbourMasks()
    cam, image, seg, geometry = segmented.cam, segmented.image, segmented.seg, segmented.geometry
    t0 = time.perf_counter()
    hole = hole_from_mask(seg.mask if seg.hole is None else seg.hole, hole_dilate_px)
    sources, plane, camera = [], None, None
    if inpaint == "multiview" and geometry is not None:
        camera = geometry.cameras[cam]
        plane = geometry.planes.get(cam, geometry.plane)
        for n in neighbour_cameras(geometry, cam, shot, neighbours):
            try:
                img_n = read_rgb(shot.frame_jpg(n))
            except (FileNotFoundError, ValueError) as exc:
                log.warning("neighbour %s skipped: %s", n, exc)
                continue
            sources.append(SourceView(img_n, masks.get(shot_dir, n, img_n, segmenter, geometry), geometry.cameras[n]))
    background, info = inpaint_background(image, hole, inpaint, camera=camera, sources=sources, plane=plane)
    inpaint_s = time.perf_counter() - t0
    tex = make_textures(image, seg.mask, seg.alpha, background)
    encoded = encode_textures(tex)
    paths = shot.write_textures(cam, encoded) if write else shot.texture_paths(cam)
    h, w = image.shape[:2]
    return {
        "cam": cam,
        "files": {k: str(p) for k, p in paths.items()},
        "encoded": encoded,
        "textures": tex,
        "image": image,
        "segmenter": seg.backend,
        "box": list(seg.box),
        "inpaint": info,
        "stages_s": {"segmentation": seg.seconds, "inpainting": inpaint_s},
        "geometry": geometry is not None,
        "image_size_wh": [w, h],
    }


# --- the segmenter the options name ---------------------------------------------------

def make_segmenter_from(args: SegmenterOptions):
    """Build the segmenter the options describe (raises ModelError / ValueError)."""
    kind = args.segmenter or "auto"  # auto: the person model (--seg-model, pose or selfie), GrabCut where it finds none
    size = None
    if args.seg_input_size:
        try:
            w, h = (int(v) for v in args.seg_input_size.lower().split("x"))
            size = (w, h)
        except ValueError:
            raise ValueError(f"--seg-input-size {args.seg_input_size!r}: expected WxH, e.g. 512x512") from None
    if kind in ("selfie", "pose"):
        base = SELFIE_SPEC if kind == "selfie" else POSE_SPEC
        spec = OnnxSpec(**{**base.__dict__, "crop": not args.seg_no_crop, "refine": args.seg_refine or base.refine})
        return make_segmenter(kind, args.seg_model, spec, threads=args.seg_threads)
    if kind == "person":  # the selfie mask with the pose mask's touching parts (viewsynth.segment.PersonSegmenter)
        return PersonSegmenter(*(make_segmenter_from(dataclasses.replace(args, segmenter=k, seg_model=None))
                                 for k in PERSON_PARTS["person"]))
    if kind == "onnx":
        spec = OnnxSpec(input_size_wh=size, layout=args.seg_layout, input_range=args.seg_range,
                        mean=tuple(args.seg_mean), std=tuple(args.seg_std), bgr=args.seg_bgr, output=args.seg_output,
                        channel=args.seg_channel, crop=not args.seg_no_crop, refine=args.seg_refine)
        return make_segmenter("onnx", args.seg_model, spec, threads=args.seg_threads)
    if kind == "auto":
        person_kind = "onnx" if args.seg_model else (installed_person_model() or "selfie")
        person = make_segmenter_from(dataclasses.replace(args, segmenter=person_kind))
        return AutoSegmenter(person, make_segmenter("geometry"))
    return make_segmenter("geometry")
