"""Subject segmentation: one function from an image (and optional geometry) to a soft mask.

Backends (``make_segmenter``):
    ``selfie``    MediaPipe's selfie segmenter converted to ONNX by ``freezeframe models
                  install`` (256x256, NHWC RGB in 0..1, sigmoid output), run with onnxruntime.
                  It is made for a person filling the frame, so the image is cropped around
                  the projection of the geometry's foreground (or the whole frame without
                  geometry, optionally refined by a second pass around the first mask) and the
                  mask is pasted back at full size.
    ``pose``      the segmentation output of MediaPipe's BlazePose GHUM full landmark model
                  (installed with the selfie models; 256x256 square ROI of one person, NHWC RGB
                  in 0..1, logits), with the same crop, grown crops and paste: a full-body mask.
    ``onnx``      any ONNX model (MODNet, PP-HumanSeg, ...) described by an ``OnnxSpec``:
                  input size, layout, normalisation, output kind.
    ``geometry``  model-free: GrabCut seeded from the projected foreground and background
                  points and the cylinder proxy, for subjects that are not people.
    ``auto``      the person model (pose if installed, else selfie: ``installed_person_model``),
                  and GrabCut from the geometry where it finds no person.

Convention:
    Images are RGB ``uint8 (H, W, 3)``. Masks are float32 ``(H, W)`` in 0..1, 1 = subject.
    Crop boxes are ``(x0, y0, x1, y1)`` integer pixels, x1/y1 exclusive, and may reach outside
    the image (the outside is padded by edge replication).
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from viewsynth.imageio import bgr_from_rgb
from viewsynth.scene import FOREGROUND, ShotGeometry

MODEL_FILES = {"selfie": "selfie_segmentation.onnx", "selfie_landscape": "selfie_segmentation_landscape.onnx",
               "pose": "pose_segmentation.onnx"}
INSTALL_HINT = "run `freezeframe models install`"


class ModelError(RuntimeError):
    """A segmentation model is missing, unreadable or does not fit its description."""


def models_dir() -> Path:
    """The model cache: ``$FREEZEFRAME_MODELS``, else ``$XDG_CACHE_HOME/freezeframe/models``,
    else ``~/.cache/freezeframe/models``."""
    env = os.environ.get("FREEZEFRAME_MODELS")
    if env:
        return Path(env).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache).expanduser() / "freezeframe" / "models"


def default_model_path(name: str = "selfie") -> Path:
    return models_dir() / MODEL_FILES[name]


#: The person models in order of preference. Measured (docs/texture.md, "Pose against selfie"):
#: on Pose2Sim the pose model's mask holds the head, cap and raised hands the selfie model cuts
#: off, and on the simulated figure its IoU is 0.55 against the selfie model's 0.44.
# selfie first: on Pose2Sim end to end (issue 15) the pose masks gave 47/120 frames one region
# (worst area 0.56x) against the selfie masks' 67/120 (0.66x), and a double figure in 4 of 8
# frames looked at; the pose model stays a choice (--segmenter pose), docs/texture.md
# `person` (the selfie mask with the pose mask's touching parts: the cap and raised arms in) was
# worse still end to end: 32/120 frames one region, worst 0.48x, doubles in 3 of 8 frames: four
# cameras 90 degrees apart carve phantom volumes where thin raised arms' cones cross
PERSON_MODELS = ("selfie", "person", "pose")
#: ``person``: the selfie mask with the pose mask's parts that touch it (``join_touching_parts``)
PERSON_PARTS = {"person": ("selfie", "pose")}
#: the selfie segmenter's background hole is its mask united with this model's (``HoleSegmenter``),
#: when installed; None: the mask alone
HOLE_MODEL: str | None = "pose"
#: ``HoleSegmenter``'s subject mask takes the second model's parts that touch it, with their centre
#: in this top share of that model's mask and at least ``HOLE_JOIN_MIN_ROUNDNESS`` round: the
#: head and cap the selfie model misses in all four Pose2Sim views (not a raised arm); None: the
#: selfie mask alone. On (the lead's call, docs/depth.md section 7, "The head"): on Pose2Sim 0.3
#: puts the head and cap back in every frame of the video, at a cost in two figures: the frames of
#: one region go from 112 to 106 of 120 (the head above a thin gap at the neck in 5 frames) and
#: cam02's subject from 15.08 to 14.84 dB (the drawn head misplaced 90 degrees from every source);
#: the whole frame goes 13.005 -> 13.02. A person without a head is the worse picture.
HOLE_JOIN_TOP: float | None = 0.3
HOLE_JOIN_MIN_ROUNDNESS = 0.5


def installed_person_model() -> str | None:
    """The best person model installed in ``models_dir()`` (``PERSON_MODELS``), or None."""
    def installed(kind: str) -> bool:
        return all(default_model_path(k).is_file() for k in PERSON_PARTS.get(kind, (kind,)))

    return next((k for k in PERSON_MODELS if installed(k)), None)


def join_touching_parts(primary: np.ndarray, secondary: np.ndarray, max_share: float = 0.5,
                        touch_px: int = 2, threshold: float = 0.5, top_share: float | None = None,
                        min_roundness: float = 0.0) -> np.ndarray:
    """``primary`` (H, W) float 0..1 with the parts of ``secondary`` it lacks that touch it.

    A part is a connected region of ``secondary >= threshold`` outside ``primary >= threshold``;
    it is taken (its ``secondary`` values) when it comes within ``touch_px`` of the primary mask
    and is under ``max_share`` of its area: a head or a raised arm one model cut off, not a
    patch of background the other took far from the person. ``top_share``: only the parts whose
    centre lies in that top share of the secondary mask's rows (0 its top row, 1 its bottom: the
    head and what is raised beside it, on an upright camera). ``min_roundness``: only the parts
    whose minor over major axis (the square root of its pixels' covariance eigenvalues' ratio) is
    at least this: a head, not an arm (Pose2Sim frame 30: heads 0.70-0.89, arms 0.13-0.36).

    Returns:
        (H, W) float32 mask.
    """
    on = primary >= threshold
    extra = ((secondary >= threshold) & ~on).astype(np.uint8)
    n, lab, stats, centres = cv2.connectedComponentsWithStats(extra, connectivity=8)
    out = primary.astype(np.float32).copy()
    if n <= 1 or not on.any():
        return out
    near = cv2.dilate(on.astype(np.uint8), np.ones((2 * touch_px + 1, 2 * touch_px + 1), np.uint8)) > 0
    touching = np.unique(lab[near & (extra > 0)])
    small = np.nonzero(stats[:, cv2.CC_STAT_AREA] < max_share * on.sum())[0]
    keep = np.intersect1d(touching[touching > 0], small)
    if top_share is not None and len(keep):
        # measured on the secondary's own rows: the primary's may hold a stray blob above the person
        rows = np.nonzero((secondary >= threshold).any(axis=1))[0]
        keep = keep[(centres[keep, 1] - rows[0]) / max(rows[-1] - rows[0], 1) <= top_share]
    if min_roundness > 0 and len(keep):
        keep = keep[[part_roundness(lab == p) >= min_roundness for p in keep]]
    if len(keep):
        take = np.isin(lab, keep)
        out[take] = np.maximum(out[take], secondary[take])
    return out


def part_roundness(part: np.ndarray) -> float:
    """Minor over major axis of a (H, W) bool region: 1 for a disc, about 0.1 for a limb ten
    times as long as it is wide (the square root of the ratio of its pixels' covariance eigenvalues)."""
    m = cv2.moments(part.astype(np.uint8), binaryImage=True)
    if m["m00"] == 0:
        return 0.0
    a, b, c = m["mu20"] / m["m00"] + 1 / 12, m["mu02"] / m["m00"] + 1 / 12, m["mu11"] / m["m00"]  # + a pixel's own extent
    root = np.sqrt(0.25 * (a - b) ** 2 + c * c)
    return float(np.sqrt(max(0.5 * (a + b) - root, 0.0) / (0.5 * (a + b) + root)))


class PersonSegmenter:
    """The selfie model's mask with the pose model's parts that touch it (``join_touching_parts``):
    on Pose2Sim the pose model has the cyan cap and the raised arms the selfie model cuts off, and
    the selfie model the tighter body (docs/texture.md)."""

    name = "person"

    def __init__(self, primary: "OnnxSegmenter", secondary: "OnnxSegmenter"):
        self.primary, self.secondary = primary, secondary

    def segment(self, image: np.ndarray, geometry: ShotGeometry | None = None, cam: str | None = None) -> tuple[np.ndarray, tuple]:
        mask, box = self.primary.segment(image, geometry, cam)[:2]  # a HoleSegmenter adds its hole
        other = self.secondary.segment(image, geometry, cam)[0]
        return join_touching_parts(mask, other), box


class HoleSegmenter:
    """A segmenter's mask for the subject, and for the background's hole its union with a second
    model's mask (``segment`` returns ``(mask, box, hole)``). On Pose2Sim the selfie mask, the
    better one end to end, lacks the cyan cap and parts of the raised arms in 3 of 4 views; left
    in the background they showed as a second, floating cap and arm behind the person. The pose
    model has them in most views; its mask is worse for the hull (docs/texture.md), but as a hole
    a part too many only costs some inpainting. The second model runs on the whole frame.
    ``join_top``, ``join_min_roundness`` (``make_segmenter`` passes ``HOLE_JOIN_TOP`` and
    ``HOLE_JOIN_MIN_ROUNDNESS``): the subject mask takes the second model's touching parts in that
    top share of its mask and that round (``join_touching_parts``), so that the textures and the
    hull have the head; ``join_top`` None: the first model's mask alone."""

    def __init__(self, primary, secondary, join_top: float | None = None, join_min_roundness: float = 0.0):
        self.primary, self.secondary = primary, secondary
        self.name = primary.name
        self.join_top, self.join_min_roundness = join_top, join_min_roundness

    def segment(self, image: np.ndarray, geometry: ShotGeometry | None = None,
                cam: str | None = None) -> tuple[np.ndarray, tuple, np.ndarray]:
        mask, box = self.primary.segment(image, geometry, cam)[:2]
        # the second model on the whole frame (its own second pass around its first mask): with
        # the geometry's crop the pose model missed the cap in Pose2Sim cam01 and cam04 (8 and 4 %
        # of it; 75 and 100 % on the whole frame)
        other = self.secondary.segment(image, None, cam)[0]
        subject = mask if self.join_top is None else join_touching_parts(mask, other, top_share=self.join_top,
                                                                          min_roundness=self.join_min_roundness)
        return subject, box, np.maximum(mask, other)


# --- results -------------------------------------------------------------------------------

@dataclass
class Segmentation:
    """A segmenter's answer for one image.

    Attributes:
        mask: float32 (H, W) soft mask in 0..1 (the model's probability, or a smoothed binary
            mask for GrabCut).
        alpha: float32 (H, W) feathered alpha in 0..1 for blending (``feather``).
        box: (x0, y0, x1, y1) crop the model saw (the whole frame when not cropped).
        backend: ``selfie``, ``pose``, ``onnx`` or ``geometry``.
        seconds: wall time including pre- and post-processing.
        hole: float32 (H, W) soft mask of what the background fill must remove, when it is more
            than ``mask`` (``HoleSegmenter``: another model's mask where it found more of the
            person); None: ``mask``.
    """

    mask: np.ndarray
    alpha: np.ndarray
    box: tuple[int, int, int, int]
    backend: str
    seconds: float = 0.0
    hole: np.ndarray | None = None


def feather(mask: np.ndarray, radius_px: float = 3.0, threshold: float = 0.5) -> np.ndarray:
    """Feathered alpha: the thresholded mask blurred by a Gaussian of sigma ``radius_px / 2``.

    Args:
        mask: (H, W) float 0..1 or uint8 0..255.
        radius_px: half-width of the soft edge in pixels (0 = hard edge).

    Returns:
        float32 (H, W) in 0..1; the 0.5 level lies on the thresholded mask's border.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W), got {m.shape}")
    m = m.astype(np.float32) / (255.0 if m.dtype == np.uint8 else 1.0)
    hard = (m >= threshold).astype(np.float32)
    if radius_px <= 0:
        return hard
    return np.clip(cv2.GaussianBlur(hard, (0, 0), radius_px / 2.0), 0.0, 1.0)


# --- crop boxes ----------------------------------------------------------------------------

def _camera(geometry: ShotGeometry, cam: str):
    if cam not in geometry.cameras:
        raise ValueError(f"camera {cam!r} is not in the geometry (has {sorted(geometry.cameras)})")
    return geometry.cameras[cam]


def cylinder_outline(geometry: ShotGeometry, cam: str, n: int = 48) -> np.ndarray | None:
    """(M, 2) convex hull (pixels) of the cylinder proxy's projection into ``cam``, or None if
    the cylinder is not in front of the camera."""
    c = geometry.cylinder
    axis = c.axis
    a = np.cross(axis, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(axis, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(axis, a)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = c.radius * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b)
    pts = np.concatenate([c.center + ring + s * c.half_height * axis for s in (-1.0, 1.0)])
    uv, z = _camera(geometry, cam).project(pts, distort=False)
    if not np.all(z > 0):
        return None
    return cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2)


def foreground_pixels(geometry: ShotGeometry, cam: str) -> np.ndarray:
    """(M, 2) pixel positions of the geometry's foreground points that land in ``cam``'s image."""
    camera = _camera(geometry, cam)
    pts = geometry.points[np.asarray(geometry.labels) == FOREGROUND] if len(geometry.points) else np.zeros((0, 3))
    if len(pts) == 0:
        return np.zeros((0, 2))
    uv, z = camera.project(pts)
    w, h = camera.image_size_wh
    ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return uv[ok]


def subject_box(geometry: ShotGeometry | None, cam: str | None, image_size_wh: tuple[int, int],
                margin: float = 0.2, aspect_wh: float | None = None,
                max_area_fraction: float = 0.8) -> tuple[int, int, int, int]:
    """Crop box around the projection of the geometry's foreground into ``cam``.

    Uses the foreground points' 2nd-98th percentile box when at least 8 points land in the
    image, else the cylinder proxy's outline; grows it by ``margin`` of its size on each side,
    widens its short side towards the aspect ratio ``aspect_wh`` (width / height) of the model
    input, and keeps it inside the image (shifted, or clipped where it is larger than the
    image: the model then sees a stretched crop, as it does the whole frame). Without geometry,
    when nothing projects into the image, or when the box would cover more than
    ``max_area_fraction`` of the image, the box is the whole frame.
    """
    w, h = image_size_wh
    full = (0, 0, w, h)
    if geometry is None or cam is None or cam not in geometry.cameras:
        return full
    scale = np.array([w, h], float) / np.array(geometry.cameras[cam].image_size_wh, float)
    uv = foreground_pixels(geometry, cam)
    if len(uv) >= 8:
        lo, hi = np.percentile(uv, 2, axis=0), np.percentile(uv, 98, axis=0)
    else:
        outline = cylinder_outline(geometry, cam)
        if outline is None:
            return full
        lo, hi = outline.min(0), outline.max(0)
    x0, y0 = lo * scale
    x1, y1 = hi * scale
    x0, x1 = max(x0, 0.0), min(x1, float(w))
    y0, y1 = max(y0, 0.0), min(y1, float(h))
    if x1 - x0 < 4 or y1 - y0 < 4:
        return full
    bx0, by0, bx1, by1 = _grow_box((x0, y0, x1, y1), margin, aspect_wh)
    bx0, bx1 = _fit_span(bx0, bx1, w)
    by0, by1 = _fit_span(by0, by1, h)
    if (bx1 - bx0) * (by1 - by0) > max_area_fraction * w * h:
        return full
    return bx0, by0, bx1, by1


def _fit_span(a: int, b: int, size: int) -> tuple[int, int]:
    """Shift [a, b) inside [0, size), or clip it to [0, size) when it is longer."""
    if b - a >= size:
        return 0, size
    if a < 0:
        return 0, b - a
    if b > size:
        return size - (b - a), size
    return a, b


def _grow_box(box, margin: float, aspect_wh: float | None) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = box
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    bw, bh = (x1 - x0) * (1 + 2 * margin), (y1 - y0) * (1 + 2 * margin)
    if aspect_wh:
        if bw / bh < aspect_wh:
            bw = bh * aspect_wh
        else:
            bh = bw / aspect_wh
    return (int(np.floor(cx - bw / 2)), int(np.floor(cy - bh / 2)), int(np.ceil(cx + bw / 2)), int(np.ceil(cy + bh / 2)))


def drop_small_components(mask: np.ndarray, min_fraction: float, threshold: float = 0.5) -> np.ndarray:
    """Zero the connected parts of ``mask >= threshold`` smaller than ``min_fraction`` of the
    largest part (and the soft values around them)."""
    if min_fraction <= 0:
        return mask
    hard = (mask >= threshold).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(hard, connectivity=8)
    if n <= 2:
        return mask
    areas = stats[1:, cv2.CC_STAT_AREA]
    is_small = np.concatenate([[False], areas < min_fraction * areas.max()])
    if not is_small.any():
        return mask
    keep = np.concatenate([[False], ~is_small[1:]])
    drop = cv2.dilate(is_small[lab].astype(np.uint8), np.ones((5, 5), np.uint8))  # and their soft rim
    out = mask.copy()
    out[(drop > 0) & ~keep[lab]] = 0
    return out


CROP_GROW_ROUNDS = 2  # Pose2Sim: the head and a raised hand were outside the points' box in 2 of 4 views
CROP_CUT_FRACTION = 0.02  # of a crop side's length on the subject: the subject goes on past the crop
CROP_GROW = 0.35  # of the box's size, added on each side that cuts the subject


def cut_sides(mask: np.ndarray, box: tuple[int, int, int, int], threshold: float = 0.5,
              min_fraction: float = CROP_CUT_FRACTION) -> list[str]:
    """The sides of the crop ``box`` (x0, y0, x1, y1, pixels) that cut through the subject.

    A side cuts it when it lies inside the image and over ``min_fraction`` of its length is on
    ``mask >= threshold`` (H, W): the subject goes on past the crop, where the model did not look.

    Returns:
        a subset of ``["left", "top", "right", "bottom"]``.
    """
    h, w = mask.shape[:2]
    x0, y0, x1, y1 = box
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if cx1 <= cx0 or cy1 <= cy0:
        return []
    inner = mask[cy0:cy1, cx0:cx1] >= threshold
    edges = {"left": (x0 > 0, inner[:, 0]), "top": (y0 > 0, inner[0, :]),
             "right": (x1 < w, inner[:, -1]), "bottom": (y1 < h, inner[-1, :])}
    return [side for side, (inside, line) in edges.items() if inside and line.mean() > min_fraction]


def grow_cut_box(mask: np.ndarray, box: tuple[int, int, int, int], image_size_wh: tuple[int, int],
                 aspect_wh: float | None = None, grow: float = CROP_GROW) -> tuple[int, int, int, int] | None:
    """``box`` grown by ``grow`` of its size past each side that cuts the subject (``cut_sides``),
    widened to ``aspect_wh`` and kept inside the image; None when no side cuts it or the box
    cannot grow (it already spans the image there)."""
    sides = cut_sides(mask, box)
    if not sides:
        return None
    w, h = image_size_wh
    x0, y0, x1, y1 = box
    dx, dy = grow * (x1 - x0), grow * (y1 - y0)
    x0 -= dx if "left" in sides else 0
    y0 -= dy if "top" in sides else 0
    x1 += dx if "right" in sides else 0
    y1 += dy if "bottom" in sides else 0
    gx0, gy0, gx1, gy1 = _grow_box((max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)), 0.0, aspect_wh)
    (gx0, gx1), (gy0, gy1) = _fit_span(gx0, gx1, w), _fit_span(gy0, gy1, h)
    grown = (gx0, gy0, gx1, gy1)
    return None if grown == tuple(box) else grown


def mask_box(mask: np.ndarray, threshold: float = 0.5) -> tuple[int, int, int, int] | None:
    """Bounding box of ``mask >= threshold``, or None when empty."""
    ys, xs = np.nonzero(mask >= threshold)
    if len(xs) == 0:
        return None
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def crop(image: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """The ``box`` region of ``image``; parts outside the image are edge-replicated."""
    h, w = image.shape[:2]
    x0, y0, x1, y1 = box
    if x1 <= x0 or y1 <= y0:
        raise ValueError(f"empty crop box {box}")
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if cx1 <= cx0 or cy1 <= cy0:
        raise ValueError(f"crop box {box} does not overlap the {w}x{h} image")
    part = image[cy0:cy1, cx0:cx1]
    pads = (cy0 - y0, y1 - cy1, cx0 - x0, x1 - cx1)
    if any(pads):
        part = cv2.copyMakeBorder(part, *pads, cv2.BORDER_REPLICATE)
    return part


def paste(mask_crop: np.ndarray, box: tuple[int, int, int, int], image_size_wh: tuple[int, int]) -> np.ndarray:
    """Resize a crop's mask to the box and paste it into a zero (H, W) float32 mask."""
    w, h = image_size_wh
    x0, y0, x1, y1 = box
    full = np.zeros((h, w), np.float32)
    m = cv2.resize(mask_crop.astype(np.float32), (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if cx1 > cx0 and cy1 > cy0:
        full[cy0:cy1, cx0:cx1] = m[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]
    return full


# --- ONNX models ---------------------------------------------------------------------------

@dataclass
class OnnxSpec:
    """How to feed an ONNX segmentation model and read its answer.

    Attributes:
        input_size_wh: model input (width, height); None = read it from the model (fixed dims).
        layout: ``nhwc`` or ``nchw``.
        input_range: pixel values are scaled to 0..input_range (1 or 255) before mean/std.
        mean, std: per-channel normalisation ``(x - mean) / std`` after scaling (RGB order).
        bgr: feed channels as BGR.
        output: ``prob`` (already 0..1), ``logit`` (apply a sigmoid) or ``softmax`` (C-channel
            scores; the softmax's ``channel`` is the subject).
        channel: output channel that is the subject (for ``softmax`` and multi-channel outputs).
        crop: crop around the subject (geometry) before running the model.
        refine: without geometry, run a second pass on a crop around the first pass's mask.
        min_component_fraction: drop connected parts of the mask (>= 0.5) smaller than this
            fraction of the largest part (stray blobs on the background); 0 keeps everything.
    """

    input_size_wh: tuple[int, int] | None = None
    layout: str = "nhwc"
    input_range: float = 1.0
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    bgr: bool = False
    output: str = "prob"
    channel: int = 0
    crop: bool = True
    refine: bool = False
    min_component_fraction: float = 0.1

    def __post_init__(self) -> None:
        if self.layout not in ("nhwc", "nchw"):
            raise ValueError(f"layout must be nhwc or nchw, got {self.layout!r}")
        if self.output not in ("prob", "logit", "softmax"):
            raise ValueError(f"output must be prob, logit or softmax, got {self.output!r}")


SELFIE_SPEC = OnnxSpec(input_size_wh=(256, 256), layout="nhwc", input_range=1.0, output="prob")
#: BlazePose GHUM full's segmentation output (``freezeframe models install`` keeps it as the
#: first output): the ROI is one person, upright, in a square (MediaPipe's: the body's enclosing
#: circle x 1.25; ours: ``subject_box``, square), RGB in 0..1, (1, 256, 256, 1) logits. Without
#: a localising geometry a second pass runs around the first mask (``refine``): the whole
#: portrait frame squeezed into the square is no ROI (Pose2Sim frame 30: the cap in 1 of 4
#: views from the whole frame, in 3 of 4 with the second pass).
POSE_SPEC = OnnxSpec(input_size_wh=(256, 256), layout="nhwc", input_range=1.0, output="logit", refine=True)


def load_onnx_session(path: str | os.PathLike, threads: int = 0):
    """An onnxruntime session for ``path`` with a clear error when it is missing or corrupt."""
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise ModelError(f"segmentation model {path} is missing; {INSTALL_HINT} (or pass --seg-model PATH)")
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = threads
    # No busy-waiting between operators: on a machine shared with other workers, spinning
    # threads fight for the cores (measured here under load: median 25 ms -> 13 ms per image).
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own Fail/InvalidProtobuf/... types
        raise ModelError(f"segmentation model {path} is unreadable ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0][:200]}); {INSTALL_HINT} to reinstall it") from exc


class OnnxSegmenter:
    """An ONNX segmentation model with crop-and-paste.

    Args:
        model_path: the ``.onnx`` file.
        spec: how to feed it (``OnnxSpec``).
        name: the backend name reported in ``Segmentation.backend``.
        threads: onnxruntime intra-op threads (0 = its default).
    """

    def __init__(self, model_path: str | os.PathLike, spec: OnnxSpec = SELFIE_SPEC, name: str = "onnx",
                 threads: int = 0):
        self.path = Path(model_path)
        self.spec = spec
        self.name = name
        self.session = load_onnx_session(self.path, threads)
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        shape = list(inp.shape)
        if len(shape) != 4:
            raise ModelError(f"{self.path}: input {inp.name} has shape {shape}; a (1, H, W, 3) or (1, 3, H, W) image is expected")
        if spec.input_size_wh is not None:
            self.size_wh = tuple(int(v) for v in spec.input_size_wh)
        else:
            hw = shape[1:3] if spec.layout == "nhwc" else shape[2:4]
            if not all(isinstance(v, int) and v > 0 for v in hw):
                raise ModelError(f"{self.path}: input size is dynamic ({shape}); give it with --seg-input-size WxH")
            self.size_wh = (int(hw[1]), int(hw[0]))
        ch = shape[3] if spec.layout == "nhwc" else shape[1]
        if isinstance(ch, int) and ch != 3:
            raise ModelError(f"{self.path}: input has {ch} channels in layout {spec.layout}; check --seg-layout")
        self.input_dtype = np.float16 if "float16" in inp.type else np.float32

    @property
    def aspect_wh(self) -> float:
        return self.size_wh[0] / self.size_wh[1]

    def predict(self, image: np.ndarray) -> np.ndarray:
        """Run the model on a whole RGB image (resized to the input); float32 mask at the model size."""
        s = self.spec
        x = cv2.resize(image, self.size_wh, interpolation=cv2.INTER_AREA).astype(np.float32)
        if s.bgr:  # a model trained on OpenCV-decoded images
            x = bgr_from_rgb(x)
        x *= s.input_range / 255.0
        if any(s.mean) or any(v != 1 for v in s.std):
            x = (x - np.asarray(s.mean, np.float32)) / np.asarray(s.std, np.float32)
        x = x[None] if s.layout == "nhwc" else x.transpose(2, 0, 1)[None]
        y = self.session.run(None, {self.input_name: np.ascontiguousarray(x, dtype=self.input_dtype)})[0]
        y = np.asarray(y, np.float32)
        y = self._to_mask(y)
        if y.shape != (self.size_wh[1], self.size_wh[0]):
            y = cv2.resize(y, self.size_wh, interpolation=cv2.INTER_LINEAR)
        return y

    def _to_mask(self, y: np.ndarray) -> np.ndarray:
        s = self.spec
        if y.ndim == 4:
            y = y[0]
        if y.ndim == 3:
            # channel axis: the small one (1..8) at either end.
            c_last = y.shape[-1] <= 8 and not (y.shape[0] <= 8 and s.layout == "nchw")
            y = y if c_last else np.moveaxis(y, 0, -1)
            if s.output == "softmax":
                e = np.exp(y - y.max(axis=-1, keepdims=True))
                return (e[..., s.channel] / e.sum(axis=-1)).astype(np.float32)
            y = y[..., min(s.channel, y.shape[-1] - 1)]
        if y.ndim != 2:
            raise ModelError(f"{self.path}: output of shape {y.shape} is not a mask")
        if s.output == "logit":
            y = 1.0 / (1.0 + np.exp(-np.clip(y, -80.0, 80.0)))  # the pose model's logits reach +-1700
        return np.clip(y, 0.0, 1.0).astype(np.float32)

    def segment(self, image: np.ndarray, geometry: ShotGeometry | None = None, cam: str | None = None) -> tuple[np.ndarray, tuple]:
        h, w = image.shape[:2]
        box = (0, 0, w, h)
        if self.spec.crop and geometry is not None:
            box = subject_box(geometry, cam, (w, h), aspect_wh=self.aspect_wh)
        mask = drop_small_components(paste(self.predict(crop(image, box)), box, (w, h)), self.spec.min_component_fraction)
        for _ in range(CROP_GROW_ROUNDS):  # the geometry's box cut the subject (a raised arm, the head): grow it
            grown = grow_cut_box(mask, box, (w, h), self.aspect_wh)
            if grown is None:
                break
            box = grown
            mask = drop_small_components(paste(self.predict(crop(image, box)), box, (w, h)), self.spec.min_component_fraction)
        if self.spec.refine and box == (0, 0, w, h):
            found = mask_box(mask)
            if found is not None:
                box2 = _grow_box(found, 0.15, self.aspect_wh)
                (bx0, bx1), (by0, by1) = _fit_span(box2[0], box2[2], w), _fit_span(box2[1], box2[3], h)
                box2 = (bx0, by0, bx1, by1)
                bw, bh = box2[2] - box2[0], box2[3] - box2[1]
                if bw * bh < 0.6 * w * h:  # only worth it when the subject is clearly smaller
                    box = box2
                    mask = drop_small_components(paste(self.predict(crop(image, box)), box, (w, h)),
                                                 self.spec.min_component_fraction)
        return mask, box


# --- GrabCut from geometry -----------------------------------------------------------------

COLUMN_BAND = 0.3  # of the outline's height: no sure-background seeds there (measured on the sim rig)
GRABCUT_BOX_MARGIN = 0.3  # of the proxy box: room for a proxy that came out short (measured: reuse IoU 0.93 -> 0.97)


class GrabCutSegmenter:
    """Model-free segmentation: GrabCut seeded from the geometry.

    Seeds: outside the (grown) subject box is background; inside the cylinder proxy's outline
    is probably foreground; projected foreground points inside the outline are foreground;
    projected background points outside it are background. GrabCut runs on a copy scaled to
    ``work_px`` on its long side; the result is scaled back and smoothed.
    """

    name = "geometry"

    def __init__(self, iterations: int = 2, work_px: int = 400, seed_radius_px: int = 2):
        self.iterations = iterations
        self.work_px = work_px
        self.seed_radius_px = seed_radius_px

    def segment(self, image: np.ndarray, geometry: ShotGeometry | None = None, cam: str | None = None) -> tuple[np.ndarray, tuple]:
        if geometry is None or cam is None:
            raise ValueError("the geometry segmenter needs the shot's geometry (points and cylinder) for its seeds")
        camera = _camera(geometry, cam)
        h, w = image.shape[:2]
        s = min(1.0, self.work_px / max(w, h))
        sw, sh = max(1, round(w * s)), max(1, round(h * s))
        small = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA)
        k = np.array([sw, sh], float) / np.array(camera.image_size_wh, float)
        box = subject_box(geometry, cam, (w, h), margin=GRABCUT_BOX_MARGIN)
        gc = np.full((sh, sw), cv2.GC_BGD, np.uint8)
        bx = np.round(np.array(box) * s).astype(int)
        gc[max(bx[1], 0):max(bx[3], 0), max(bx[0], 0):max(bx[2], 0)] = cv2.GC_PR_BGD
        inside = np.zeros((sh, sw), np.uint8)
        outline = cylinder_outline(geometry, cam)
        if outline is not None:
            cv2.fillPoly(inside, [np.round(outline * k).astype(np.int32)], 1)
            gc[inside > 0] = cv2.GC_PR_FGD
        r = max(1, round(self.seed_radius_px))
        disc = cv2.circle(np.zeros((2 * r + 1, 2 * r + 1), np.uint8), (r, r), r, 1, -1)  # cv2.circle's own footprint

        def seed(uv: np.ndarray, keep: np.ndarray, label: int) -> None:
            """Discs of radius r around the points ``uv`` (N, 2) where ``keep`` (N,) holds."""
            dots = np.zeros((sh, sw), np.uint8)
            iu, iv = uv[keep, 0], uv[keep, 1]
            dots[iv, iu] = 1
            gc[cv2.dilate(dots, disc) > 0] = label

        def in_image(uv: np.ndarray) -> np.ndarray:
            return (uv[:, 0] >= 0) & (uv[:, 0] < sw) & (uv[:, 1] >= 0) & (uv[:, 1] < sh)

        fg_uv = np.round(foreground_pixels(geometry, cam) * k).astype(int).reshape(-1, 2)
        ok = in_image(fg_uv)
        if outline is not None:
            ok[ok] = inside[fg_uv[ok, 1], fg_uv[ok, 0]] > 0
        seed(fg_uv, ok, cv2.GC_FGD)
        labels = np.asarray(geometry.labels)
        if len(geometry.points):
            bg = geometry.points[labels != FOREGROUND]
            if len(bg):
                uv, z = camera.project(bg)
                uv = uv * k
                # A background point seen through the subject's column (above or below a proxy that
                # came out short) may be hidden by the subject: it cannot be a sure-background seed.
                band = None  # (u0, u1, v0, v1): the column's stretch just above and below the outline
                if outline is not None:
                    ox, oy = outline[:, 0] * k[0], outline[:, 1] * k[1]
                    grow = COLUMN_BAND * float(oy.max() - oy.min())
                    band = (float(ox.min()) - r, float(ox.max()) + r, float(oy.min()) - grow, float(oy.max()) + grow)
                iuv = np.round(uv).astype(int).reshape(-1, 2)
                ok = (np.asarray(z) > 0) & in_image(iuv)
                ok[ok] = inside[iuv[ok, 1], iuv[ok, 0]] == 0
                if band is not None:
                    u, v = iuv[:, 0], iuv[:, 1]
                    ok &= ~((band[0] <= u) & (u <= band[1]) & (band[2] <= v) & (v <= band[3]))
                seed(iuv, ok, cv2.GC_BGD)
        if not np.any((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)):
            return np.zeros((h, w), np.float32), box
        bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
        bgr = bgr_from_rgb(small)
        # Outside the grown subject box every pixel is certain background: run GrabCut on the box
        # and a ring of background around it (its colour model still sees the background).
        ring = max(8, round(0.1 * max(sw, sh)))
        cx0, cy0 = max(0, bx[0] - ring), max(0, bx[1] - ring)
        cx1, cy1 = min(sw, bx[2] + ring), min(sh, bx[3] + ring)
        sub = np.ascontiguousarray(gc[cy0:cy1, cx0:cx1])
        if sub.size and (sub == cv2.GC_BGD).any():
            cv2.grabCut(np.ascontiguousarray(bgr[cy0:cy1, cx0:cx1]), sub, None, bgd, fgd, self.iterations,
                        cv2.GC_INIT_WITH_MASK)
            gc[cy0:cy1, cx0:cx1] = sub
        else:
            cv2.grabCut(bgr, gc, None, bgd, fgd, self.iterations, cv2.GC_INIT_WITH_MASK)
        fg = ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)).astype(np.float32)
        fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
        mask = cv2.resize(fg, (w, h), interpolation=cv2.INTER_LINEAR)
        mask = cv2.GaussianBlur(mask, (0, 0), max(0.5, 0.5 / s))
        return np.clip(mask, 0, 1).astype(np.float32), box


class AutoSegmenter:
    """The person model first; GrabCut from the geometry where it finds no person.

    For rigs whose subject may not be a person (the simulated cylinder, objects): when the
    geometry localises the subject (``subject_box`` is not the whole frame) and the person
    model's mask covers less than ``min_box_coverage`` of that box, the GrabCut answer is used
    instead. Where the geometry does not localise the subject, the person model's answer stands
    (GrabCut would have no usable seeds). ``Segmentation.backend`` says which one ran.
    """

    name = "auto"

    def __init__(self, person: OnnxSegmenter, fallback: GrabCutSegmenter | None = None, min_box_coverage: float = 0.15):
        self.person = person
        self.fallback = fallback or GrabCutSegmenter()
        self.min_box_coverage = min_box_coverage
        self._backend = threading.local()  # cameras are segmented on several threads at once

    @property
    def last_backend(self) -> str:
        """The backend of the calling thread's last ``segment`` (the person model's before one)."""
        return getattr(self._backend, "name", self.person.name)

    def segment(self, image: np.ndarray, geometry: ShotGeometry | None = None, cam: str | None = None) -> tuple[np.ndarray, tuple]:
        mask, box, *hole = self.person.segment(image, geometry, cam)
        self._backend.name = self.person.name
        if geometry is None or cam not in geometry.cameras:
            return (mask, box, *hole)
        h, w = image.shape[:2]
        x0, y0, x1, y1 = subject_box(geometry, cam, (w, h), margin=0.0)
        if (x0, y0, x1, y1) == (0, 0, w, h):
            return (mask, box, *hole)
        if float((mask[y0:y1, x0:x1] >= 0.5).mean()) < self.min_box_coverage:
            mask, box = self.fallback.segment(image, geometry, cam)
            self._backend.name = self.fallback.name
            return mask, box
        return (mask, box, *hole)


# --- the entry points ----------------------------------------------------------------------

def make_segmenter(kind: str = "selfie", model_path: str | os.PathLike | None = None,
                   spec: OnnxSpec | None = None, threads: int = 0, **grabcut_options):
    """Build a segmenter backend.

    Args:
        kind: ``selfie``, ``pose``, ``onnx``, ``geometry`` or ``auto`` (the person model: the
            ``onnx`` one when ``model_path`` and ``spec`` are given, a selfie model at
            ``model_path`` without ``spec``, else the installed pose model, else selfie; GrabCut
            from the geometry where it finds no person).
        model_path: the ONNX file (``selfie``/``pose``: default the installed model; ``onnx``:
            required).
        spec: the ``OnnxSpec`` of an ``onnx`` model.

    Raises:
        ModelError: the model is missing or unreadable (the message says how to install it).
    """
    if kind == "person":
        return PersonSegmenter(*(make_segmenter(k, None, None, threads) for k in PERSON_PARTS["person"]))
    if kind in ("selfie", "pose"):
        default_spec = SELFIE_SPEC if kind == "selfie" else POSE_SPEC
        seg = OnnxSegmenter(model_path or default_model_path(kind), default_spec if spec is None else spec,
                            name=kind, threads=threads)
        if kind == "selfie" and model_path is None and HOLE_MODEL and default_model_path(HOLE_MODEL).is_file():
            return HoleSegmenter(seg, OnnxSegmenter(default_model_path(HOLE_MODEL), POSE_SPEC, name=HOLE_MODEL,
                                                    threads=threads),
                                 join_top=HOLE_JOIN_TOP, join_min_roundness=HOLE_JOIN_MIN_ROUNDNESS)
        return seg
    if kind == "onnx":
        if model_path is None:
            raise ModelError("the onnx segmenter needs a model file (--seg-model PATH)")
        return OnnxSegmenter(model_path, spec or OnnxSpec(), name="onnx", threads=threads)
    if kind == "geometry":
        return GrabCutSegmenter(**grabcut_options)
    if kind == "auto":
        if model_path:  # a given file is an onnx model with its spec, else a selfie model (as before pose)
            person_kind = "onnx" if spec else "selfie"
        else:
            person_kind = installed_person_model() or "selfie"
        person = make_segmenter(person_kind, model_path, spec, threads)
        return AutoSegmenter(person, GrabCutSegmenter(**grabcut_options))
    raise ValueError(f"unknown segmenter {kind!r}; choose person, selfie, pose, onnx, geometry or auto")


def segment_image(image: np.ndarray, segmenter, geometry: ShotGeometry | None = None, cam: str | None = None,
                  feather_px: float | None = None) -> Segmentation:
    """Segment the subject of one image.

    Args:
        image: RGB uint8 (H, W, 3).
        segmenter: a backend from ``make_segmenter``.
        geometry: the shot's geometry, if it has arrived (crop box, seeds); None otherwise.
        cam: this image's camera id in ``geometry``.
        feather_px: soft-edge half-width of the alpha (default 0.5 % of the image diagonal).

    Returns:
        ``Segmentation`` with the soft mask and the feathered alpha, both (H, W) float32.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be RGB uint8 (H, W, 3), got {image.dtype} {image.shape}")
    t0 = time.perf_counter()
    mask, box, *hole = segmenter.segment(image, geometry, cam)
    h, w = image.shape[:2]
    if feather_px is None:
        feather_px = max(1.0, 0.005 * float(np.hypot(w, h)))
    alpha = feather(mask, feather_px)
    return Segmentation(mask=mask, alpha=alpha, box=tuple(int(v) for v in box),
                        backend=getattr(segmenter, "last_backend", segmenter.name),
                        seconds=time.perf_counter() - t0, hole=hole[0] if hole else None)
