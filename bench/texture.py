"""``freezeframe bench texture``: segmentation speed and IoU, inpainting speed and hole PSNR.

On a simulated shot (``sim.shot.make_sim_shot``, 800x600, the default 8-camera arc, the
walking person by default, ``--subject cylinder`` for the paper-check scene):

- segmentation time per image of every segmenter the product offers, JPEG decode and pre-
  and post-processing included (stored JPEG bytes -> soft mask + feathered alpha at full
  size): the selfie model with the whole frame and with the crop around the geometry's
  subject, GrabCut seeded from the geometry, and ``auto`` (selfie, GrabCut where it finds no
  person);
- mask IoU (mask >= 0.5 against truth mask >= 128) of each of them. The headline
  (``headline``) is the segmenter the pipeline uses on that subject
  (``pipeline.options.segmenter_for_subject``: auto (the selfie model cropped by the geometry, GrabCut where it finds nobody) on
  the person when it is installed; GrabCut on the cylinder). The bench also runs the selfie
  model on the Pose2Sim frames (a real person) and on ``skimage.data.astronaut()``;
- inpainting time per image and PSNR inside the hole against the simulator's true background
  for Telea, Navier-Stokes, the quarter-size pyramid and the multi-view fill. The hole is the
  pipeline segmenter's mask dilated by 4 px for every method (the same pixels, so the methods
  compare), the multi-view fill reads the 4 nearest cameras with their masks from that segmenter.

The geometry the segmenters and the multi-view fill use is the pipeline's own:
``pipeline.geometry.process_shot`` on the stored JPEGs (structure from motion from the frames'
focal guesses, no calibration), as the texture stage gets it from the geometry worker. The truth
serves only to score (true masks, true backgrounds). ``--oracle`` gives the texture stage the
answer instead: the simulator's true cameras and proxies (foreground points on the posed
person's mesh or the true cylinder, background points on the plane), the true masks as holes and
as the multi-view sources' masks. ``--geometry-worker`` also runs ``process_shot`` with the known
cameras and reports the GrabCut / auto IoU with its output.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bench.common import SHARED_DATA
from pipeline.options import SegmenterOptions, SubjectOptions, segmenter_for_subject
from pipeline.shotdir import ShotDir
from viewsynth import imageio
from viewsynth.inpaint import SourceView, hole_from_mask, inpaint_background
from viewsynth.metrics import psnr
from viewsynth.scene import BACKGROUND, FOREGROUND, Cylinder, ShotGeometry
from viewsynth.segment import OnnxSpec, make_segmenter, segment_image
from viewsynth.video import VideoError, read_video_frame

POSE2SIM_VIDEOS = SHARED_DATA / "person" / "pose2sim_4cam" / "videos"
# A box around the astronaut (Eileen Collins) in skimage.data.astronaut() (512x512), drawn by
# eye: her head, suit and the helmet she holds; (x0, y0, x1, y1), x1/y1 exclusive.
ASTRONAUT_BOX = (15, 10, 505, 512)


def iou(mask: np.ndarray, truth: np.ndarray) -> float:
    a = mask >= 0.5
    b = truth >= 128 if truth.dtype == np.uint8 else truth >= 0.5
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def truth_geometry(truth: dict, n_fg: int = 3000, n_bg: int = 6000, seed: int = 0) -> ShotGeometry:
    """A ShotGeometry from the simulator's truth: true cameras, cylinder and plane, and points
    sampled on the subject (the posed person's mesh vertices, else the cylinder's side facing
    the rig: foreground) and on the plane (background)."""
    rng = np.random.default_rng(seed)
    cams = truth["cameras"]
    cyl, plane = truth["cylinder"], truth["plane"]
    centers = np.array([c.center for c in cams.values()])
    front = centers.mean(0) - cyl.center
    front -= (front @ cyl.axis) * cyl.axis
    front /= np.linalg.norm(front)
    side = np.cross(cyl.axis, front)
    phi = rng.uniform(-np.pi * 0.6, np.pi * 0.6, n_fg)
    hgt = rng.uniform(-cyl.half_height, cyl.half_height, n_fg)
    fg = cyl.center + cyl.radius * (np.cos(phi)[:, None] * front + np.sin(phi)[:, None] * side) + hgt[:, None] * cyl.axis
    if truth.get("meshes"):  # the person, posed at the shot's instant (every camera shares it here)
        verts = next(iter(truth["meshes"].values()))[0]
        fg = verts[rng.choice(len(verts), size=min(n_fg, len(verts)), replace=False)]
        n_fg = len(fg)
        # the cylinder that holds the posed figure (the scene's cylinder is where the person is not)
        along = (verts - cyl.center) @ cyl.axis
        mid = cyl.center + 0.5 * (along.min() + along.max()) * cyl.axis
        radial = verts - mid - np.outer((verts - mid) @ cyl.axis, cyl.axis)
        centre = mid + 0.5 * (radial.min(0) + radial.max(0))
        radius = float(np.linalg.norm(verts - centre - np.outer((verts - centre) @ cyl.axis, cyl.axis), axis=1).max())
        cyl = Cylinder(centre, cyl.axis, radius, 0.5 * float(along.max() - along.min()))
    u = np.cross(plane.normal, cyl.axis)
    u /= np.linalg.norm(u)
    v = np.cross(plane.normal, u)
    uv = rng.uniform(-4.0, 4.0, (n_bg, 2))
    bg = plane.point + uv[:, :1] * u + uv[:, 1:] * v
    pts = np.concatenate([fg, bg])
    labels = np.concatenate([np.full(n_fg, FOREGROUND, np.int8), np.full(n_bg, BACKGROUND, np.int8)])
    order = sorted(cams, key=lambda n: float(cams[n].center @ side))
    return ShotGeometry(cameras=dict(cams), order=order, layout="arc", points=pts, colors=np.zeros((len(pts), 3), np.uint8),
                        labels=labels, cylinder=cyl, plane=plane, up=cyl.axis, rig_from_world=np.eye(3),
                        rig_origin=cyl.center.copy(), source="calibration")


def _timed(fn, repeats: int):
    """(result, median seconds of ``repeats`` runs after a warm-up); the fastest run is kept in
    ``_timed.last_min`` too (the machine is shared: the fastest run is the least disturbed)."""
    out = fn()  # warm-up (and the result)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    _timed.last_min = min(times)
    return out, statistics.median(times)




def _overlay(image: np.ndarray, mask: np.ndarray, box=None) -> np.ndarray:
    out = image.copy()
    m = mask >= 0.5
    out[m] = (0.5 * out[m] + np.array([0, 127, 0])).astype(np.uint8)
    if box is not None:
        cv2.rectangle(out, (int(box[0]), int(box[1])), (int(box[2]) - 1, int(box[3]) - 1), (255, 0, 0), 2)
    return out


def _save(out_dir: Path | None, name: str, image: np.ndarray) -> None:
    if out_dir is not None:
        imageio.write_image(out_dir / name, image)


def pose2sim_frames(frame_index: int = 30) -> dict[str, np.ndarray]:
    frames = {}
    for path in sorted(POSE2SIM_VIDEOS.glob("cam0*.mp4")):
        try:
            frames[path.stem] = read_video_frame(path, frame_index)[0]
        except VideoError:  # a camera without that frame is left out, as the bench always did
            continue
    return frames


def run(cameras: int = 8, seed: int = 0, repeats: int = 3, out_dir: str | None = None, segmenter=None,
        geometry_worker: bool = False, subject: str = "person", motion_speed: float = 1.0,
        oracle: bool = False) -> dict:
    from sim.shot import make_sim_shot
    from sim.truth import load_truth

    out = Path(out_dir) if out_dir else None
    selfie = segmenter or make_segmenter("selfie")
    selfie_whole = make_segmenter("selfie", selfie.path, OnnxSpec(**{**selfie.spec.__dict__, "crop": False}))
    grabcut = make_segmenter("geometry")
    from viewsynth.segment import AutoSegmenter

    auto = AutoSegmenter(selfie, grabcut)
    result: dict = {"machine": {"python": platform.python_version(), "cpu_count": os.cpu_count(),
                                "load_average_1min": round(os.getloadavg()[0], 2)},
                    "sim": {"cameras": cameras, "image_size_wh": [800, 600], "seed": seed, "subject": subject,
                            "motion_speed": motion_speed},
                    "mode": "oracle: true geometry and masks" if oracle else "pipeline: SfM geometry, segmented masks"}
    with tempfile.TemporaryDirectory(prefix="ff-bench-texture-") as tmp:
        shot = Path(tmp) / "sim"
        make_sim_shot(shot, n_cameras=cameras, image_size_wh=(800, 600), seed=seed, subject=subject,
                      motion_speed=motion_speed)
        truth = load_truth(shot)
        jpegs = {c: ShotDir(shot).frame_jpg(c).read_bytes() for c in truth["cameras"]}
        images = {c: imageio.decode_image(b) for c, b in jpegs.items()}
        worker_geometry = None
        if geometry_worker:
            from pipeline.geometry import process_shot

            t0 = time.perf_counter()
            worker_geometry = process_shot(shot, calibration=truth["cameras"], save=False)
            result["geometry_worker_s"] = round(time.perf_counter() - t0, 2)
        if oracle:
            geometry = truth_geometry(truth, seed=seed)
        else:
            from pipeline.geometry import process_shot

            t0 = time.perf_counter()
            geometry = process_shot(shot, save=False)
            result["geometry_s"] = round(time.perf_counter() - t0, 2)
    names = [c for c in truth["cameras"] if c in geometry.cameras]  # SfM may leave a camera out
    result["cameras_in_geometry"] = len(names)
    kind, why = segmenter_for_subject(subject)
    # the texture stage crops to the geometry
    head = {"selfie": "selfie_crop", "auto": "auto"}.get(kind, "geometry_grabcut")
    pipeline_masks: dict[str, np.ndarray] = {}

    # --- segmentation: time and IoU -----------------------------------------------------
    seg_ms = {"selfie_whole_frame": [], "selfie_crop": [], "geometry_grabcut": [], "auto": []}
    seg_min_ms = {k: [] for k in seg_ms}
    ious = {k: [] for k in seg_ms}
    for cam in names:
        img, tm, jpeg = images[cam], truth["masks"][cam], jpegs[cam]
        for key, seg, geo in (("selfie_whole_frame", selfie_whole, None), ("selfie_crop", selfie, geometry),
                              ("geometry_grabcut", grabcut, geometry), ("auto", auto, geometry)):
            reps = repeats if key in ("selfie_whole_frame", "selfie_crop") else 1
            # from the stored JPEG, as the texture stage reads it
            r, dt = _timed(lambda: segment_image(imageio.decode_image(jpeg), seg, geo, cam), reps)
            seg_ms[key].append(dt * 1000)
            seg_min_ms[key].append(_timed.last_min * 1000)
            ious[key].append(iou(r.mask, tm))
            if key == head:
                pipeline_masks[cam] = r.mask
            if cam == names[len(names) // 2]:
                _save(out, f"sim_{cam}_{key}.png", _overlay(img, r.mask, r.box))
    if worker_geometry is not None:
        # The same GrabCut and auto segmenters with the geometry worker's output (known cameras).
        for key, seg in (("geometry_grabcut_worker_geometry", grabcut), ("auto_worker_geometry", auto)):
            ious[key] = [iou(segment_image(images[c], seg, worker_geometry, c).mask, truth["masks"][c]) for c in names]
    result["segmentation_ms_per_image"] = round(statistics.median(seg_ms["selfie_whole_frame"]), 2)
    result["segmentation"] = {
        "note": "median ms per 800x600 image, JPEG bytes in (decode included) -> soft mask and feathered alpha "
                "at full size out",
        **{k: {"ms_per_image": round(statistics.median(v), 2), "fastest_run_ms": round(min(seg_min_ms[k]), 2)}
           for k, v in seg_ms.items()},
    }
    result["iou"] = {k: round(float(np.mean(v)), 4) for k, v in ious.items()}
    result["headline"] = {"segmenter": kind, "measured_as": head, "why": why, "iou": result["iou"][head],
                          "ms_per_image": result["segmentation"][head]["ms_per_image"]}
    result["iou_note"] = ("mean over the cameras, mask >= 0.5 vs truth >= 128, on the simulated " + subject
                          + (" (a textured cylinder, not a person: the selfie model finds little there)"
                             if subject == "cylinder" else " (a walking person)")
                          + "; auto = the texture worker's default (selfie, GrabCut where it finds no person)")

    # --- inpainting ---------------------------------------------------------------------
    inp: dict = {}
    masks = truth["masks"] if oracle else pipeline_masks
    for method in ("telea", "ns", "pyramid", "multiview"):
        ms, db, filled = [], [], []
        for cam in names:
            img, bg = images[cam], truth["backgrounds"][cam]
            hole = hole_from_mask(masks[cam], 4, threshold=0.02)
            sources = []
            if method == "multiview":
                c0 = geometry.cameras[cam].center
                near = sorted((n for n in names if n != cam),
                              key=lambda n: float(np.linalg.norm(geometry.cameras[n].center - c0)))[:4]
                sources = [SourceView(images[n], masks[n], geometry.cameras[n]) for n in near]
            (filled_img, info), dt = _timed(
                lambda: inpaint_background(img, hole, method, camera=geometry.cameras[cam], sources=sources,
                                           plane=geometry.plane), repeats)
            ms.append(dt * 1000)
            db.append(psnr(filled_img, bg, hole > 0))
            filled.append(info.get("multiview_filled_fraction", 0.0))
            if cam == names[len(names) // 2]:
                _save(out, f"sim_{cam}_inpaint_{method}.png", filled_img)
        inp[method] = {"ms_per_image": round(statistics.median(ms), 2), "hole_psnr_db": round(float(np.mean(db)), 2)}
        if method == "multiview":
            inp[method]["filled_from_views_fraction"] = round(float(np.mean(filled)), 4)
            inp[method]["neighbours"] = 4
    inp["note"] = (("hole = truth mask" if oracle else f"hole = the {kind} segmenter's mask")
                   + " dilated 4 px; PSNR over the hole against truth/background; mean over cameras")
    inp["multiview_minus_telea_db"] = round(inp["multiview"]["hole_psnr_db"] - inp["telea"]["hole_psnr_db"], 2)
    result["inpaint"] = inp

    # --- real people --------------------------------------------------------------------
    try:
        from skimage import data

        astro = data.astronaut()
        r = segment_image(astro, selfie)
        m = r.mask >= 0.5
        x0, y0, x1, y1 = ASTRONAUT_BOX
        inside = m[y0:y1, x0:x1].sum()
        result["astronaut"] = {
            "box_xyxy": list(ASTRONAUT_BOX),
            "mask_fraction_inside_box": round(float(inside / max(m.sum(), 1)), 4),
            "box_fraction_covered": round(float(inside / ((x1 - x0) * (y1 - y0))), 4),
            "mask_fraction_of_image": round(float(m.mean()), 4),
        }
        _save(out, "astronaut_selfie.png", _overlay(astro, r.mask, ASTRONAUT_BOX))
    except ImportError:
        result["astronaut"] = {"skipped": "scikit-image is not installed"}
    frames = pose2sim_frames()
    if frames:
        refined = make_segmenter("selfie", selfie.path, OnnxSpec(**{**selfie.spec.__dict__, "refine": True}))
        p2s = {}
        for name, f in frames.items():
            entry = {"image_size_wh": [f.shape[1], f.shape[0]]}
            for tag, seg in (("whole_frame", selfie), ("refined", refined)):
                r, dt = _timed(lambda: segment_image(f, seg), 1)
                m = r.mask >= 0.5
                entry[tag] = {"ms": round(dt * 1000, 1), "mask_fraction": round(float(m.mean()), 4),
                              "mask_box": _box(m), "crop_box": list(r.box)}
                _save(out, f"pose2sim_{name}_selfie_{tag}.png", cv2.resize(_overlay(f, r.mask, r.box), None, fx=0.4, fy=0.4))
            p2s[name] = entry
        result["pose2sim_frame30"] = p2s
        result["pose2sim_note"] = ("no ground truth: look at the overlays (--out). whole_frame = the default; "
                                   "refined = --seg-refine (second pass on a crop around the first mask)")
    else:
        result["pose2sim_frame30"] = {"skipped": f"{POSE2SIM_VIDEOS} is absent"}
    return result


def _box(m: np.ndarray):
    ys, xs = np.nonzero(m)
    return [int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1] if len(xs) else None


@dataclass(frozen=True, kw_only=True)
class BenchTextureConfig(SegmenterOptions, SubjectOptions):
    """``freezeframe bench texture``."""

    cameras: int = 8  # simulated cameras
    seed: int = 0
    repeats: int = 5  # timed runs per image (after one warm-up)
    out: str | None = None  # write mask overlays and inpainted backgrounds here (PNG)
    geometry_worker: bool = False  # also segment with the geometry stage's output (~15 s more)
    oracle: bool = False  # give the texture stage the true geometry and masks (the renderer's --oracle kin)
    json: bool = False  # print one JSON object


def main(args: BenchTextureConfig) -> int:
    from pipeline.texture import make_segmenter_from

    # The person model measured: --seg-model (an ONNX file) or the installed selfie model.
    kind = args.segmenter if args.segmenter in ("selfie", "onnx") else ("onnx" if args.seg_model else None)
    seg = make_segmenter_from(dataclasses.replace(args, segmenter=kind)) if kind else None
    res = run(cameras=args.cameras, seed=args.seed, repeats=args.repeats, out_dir=args.out, segmenter=seg,
              geometry_worker=args.geometry_worker, subject=args.subject, motion_speed=args.motion_speed,
              oracle=args.oracle)
    if args.json:
        print(json.dumps(res))
        return 0
    h = res["headline"]
    print(f"segmentation on the simulated {args.subject}, the pipeline's segmenter ({h['segmenter']}: {h['why']}): "
          f"IoU {h['iou']:.3f}, {h['ms_per_image']:.1f} ms/image with JPEG decode")
    print(f"segmentation (selfie, 800x600, whole frame): {res['segmentation_ms_per_image']:.1f} ms/image "
          f"(load average {res['machine']['load_average_1min']})")
    for k, v in res["segmentation"].items():
        if isinstance(v, dict):
            print(f"  {k:22s} {v['ms_per_image']:8.1f} ms (fastest {v['fastest_run_ms']:.1f})   IoU {res['iou'][k]:.3f}")
    for k in ("geometry_grabcut_worker_geometry", "auto_worker_geometry"):
        if k in res["iou"]:
            print(f"  {k:34s} IoU {res['iou'][k]:.3f}")
    print("inpainting (hole PSNR vs true background):")
    for k in ("telea", "ns", "pyramid", "multiview"):
        v = res["inpaint"][k]
        print(f"  {k:10s} {v['ms_per_image']:8.1f} ms  {v['hole_psnr_db']:6.2f} dB")
    print(f"  multiview - telea: {res['inpaint']['multiview_minus_telea_db']:+.2f} dB")
    a = res.get("astronaut", {})
    if "box_xyxy" in a:
        print(f"astronaut: box {a['box_xyxy']}: {a['mask_fraction_inside_box']:.1%} of the mask inside, "
              f"{a['box_fraction_covered']:.1%} of the box covered")
    return 0
