"""``freezeframe texture``: the texture worker (segmentation, textures, background inpainting).

Subscribes ``work/texture/<worker>`` (jobs from the host) and ``shot/*/geometry``; publishes
``shot/<s>/texture/<cam>`` and ``shot/<s>/status``; declares ``alive/texture/<worker>``.
The host hands each (shot, camera) to one live worker and to another when that worker's
liveliness goes; a worker that finds the textures already complete on disk publishes them
again instead of recomputing, so each (shot, camera) is stored once.

The stage function ``texture_camera`` is shared with the offline commands and the benchmark.
"""

from __future__ import annotations

import argparse
import json
import logging
import queue
import threading
import time
from pathlib import Path

import cv2
import numpy as np

from nodes import viz
from nodes.commands.texture import DEFAULT_HOLE_DILATE_PX, DEFAULT_NEIGHBOURS
from nodes.runtime import Node, ensure_local_frames, geometry_from_msg, shot_dir_for
from protocol.messages import GeometryMsg, TextureJob, TextureMsg
from viewsynth import imageio
from viewsynth.camera import write_atomic
from viewsynth.inpaint import METHODS, SourceView, hole_from_mask, inpaint_background
from viewsynth.scene import ShotGeometry
from viewsynth.segment import SELFIE_SPEC, AutoSegmenter, ModelError, OnnxSpec, cylinder_outline, make_segmenter, segment_image
from viewsynth.textures import Textures, decode_textures, encode_textures, make_textures, texture_paths

log = logging.getLogger("freezeframe.texture")


# --- the stage function ----------------------------------------------------------------

read_rgb = imageio.read_rgb  # raises ImageReadError (a ValueError) naming the file


def load_geometry(shot_dir: str | Path) -> ShotGeometry | None:
    """The shot's ``geometry.json`` + ``points.ply`` if the geometry worker wrote them, else None."""
    shot_dir = Path(shot_dir)
    if not (shot_dir / "geometry.json").is_file() or not (shot_dir / "points.ply").is_file():
        return None
    try:
        return ShotGeometry.load(shot_dir)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        log.warning("%s: geometry unreadable (%s); going on without it", shot_dir, exc)
        return None


def textures_complete(shot_dir: str | Path, cam: str) -> bool:
    return all(p.is_file() for p in texture_paths(Path(shot_dir) / "textures", cam).values())


def neighbour_cameras(geometry: ShotGeometry, cam: str, frames_dir: Path, k: int) -> list[str]:
    """Up to ``k`` other cameras of the geometry with a stored frame, nearest centre first."""
    if cam not in geometry.cameras:
        return []
    c0 = geometry.cameras[cam].center
    others = [n for n in geometry.cameras if n != cam and (frames_dir / f"{n}.jpg").is_file()]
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
    return cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))


class _MaskCache:
    """Subject masks of neighbouring views: the stored ``textures/<cam>_mask.png`` when there is
    one, else segmented here (and kept for the next job of the same shot)."""

    def __init__(self, max_items: int = 64):
        self.items: dict[tuple[str, str], np.ndarray] = {}
        self.max_items = max_items
        self.lock = threading.Lock()

    def get(self, shot_dir: Path, cam: str, image: np.ndarray, segmenter, geometry) -> np.ndarray:
        key = (str(shot_dir), cam)
        with self.lock:
            if key in self.items:
                return self.items[key]
        path = texture_paths(shot_dir / "textures", cam)["mask"]
        m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.is_file() else None
        if m is None or m.shape != image.shape[:2]:
            # Not segmented yet (another worker has it, or it comes later): the foreground proxy's
            # outline, grown, is a cheap conservative stand-in (those pixels are never copied).
            m = proxy_mask(geometry, cam, image.shape[1::-1])
            if m is None:
                m = segment_image(image, segmenter, geometry, cam).mask
        with self.lock:
            if len(self.items) >= self.max_items:
                self.items.pop(next(iter(self.items)))
            self.items[key] = m
        return m


_MASKS = _MaskCache()


def texture_camera(shot_dir: str | Path, cam: str, geometry_or_None: ShotGeometry | None, segmenter,
                   inpaint: str = "multiview", neighbours: int = DEFAULT_NEIGHBOURS,
                   hole_dilate_px: int = DEFAULT_HOLE_DILATE_PX, feather_px: float | None = None,
                   write: bool = True) -> dict:
    """Segment one camera's frame, build its textures, inpaint its background, write the files.

    Reads ``frames/<cam>.jpg``; writes ``textures/<cam>_fg.png`` (RGBA), ``<cam>_bg.jpg`` and
    ``<cam>_mask.png`` atomically. With geometry, the segmenter crops around the subject (or
    seeds GrabCut) and ``multiview`` first copies the background from the ``neighbours``
    nearest cameras through the background plane; without geometry it falls back to Telea.

    Returns:
        ``{"cam", "files": {fg, bg, mask}, "encoded": {fg, bg, mask} bytes, "textures":
        Textures, "segmenter", "box", "inpaint": info, "stages_s": {"segmentation",
        "inpainting"}, "geometry": bool, "image_size_wh"}``.
    """
    if inpaint not in METHODS:
        raise ValueError(f"unknown inpainting method {inpaint!r}; one of {', '.join(METHODS)}")
    shot_dir = Path(shot_dir)
    image = read_rgb(shot_dir / "frames" / f"{cam}.jpg")
    geometry = geometry_or_None
    if geometry is not None and cam not in geometry.cameras:
        log.info("camera %s is not registered in the geometry; texturing it without", cam)
        geometry = None
    seg = segment_image(image, segmenter, geometry, cam, feather_px=feather_px)
    t0 = time.perf_counter()
    hole = hole_from_mask(seg.mask, hole_dilate_px)
    sources, plane, camera = [], None, None
    if inpaint == "multiview" and geometry is not None:
        camera = geometry.cameras[cam]
        plane = geometry.planes.get(cam, geometry.plane)
        for n in neighbour_cameras(geometry, cam, shot_dir / "frames", neighbours):
            try:
                img_n = read_rgb(shot_dir / "frames" / f"{n}.jpg")
            except (FileNotFoundError, ValueError) as exc:
                log.warning("neighbour %s skipped: %s", n, exc)
                continue
            sources.append(SourceView(img_n, _MASKS.get(shot_dir, n, img_n, segmenter, geometry), geometry.cameras[n]))
    background, info = inpaint_background(image, hole, inpaint, camera=camera, sources=sources, plane=plane)
    inpaint_s = time.perf_counter() - t0
    tex = make_textures(image, seg.mask, seg.alpha, background)
    encoded = encode_textures(tex)
    paths = texture_paths(shot_dir / "textures", cam)
    if write:
        for k in ("mask", "bg", "fg"):  # fg last: a complete set means all three are there
            write_atomic(paths[k], encoded[k])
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


def texture_shot(shot_dir: str | Path, segmenter, geometry: ShotGeometry | None = None, cams: list[str] | None = None,
                 **options) -> dict[str, dict]:
    """``texture_camera`` for every camera of a shot folder (``frames/*.jpg``), in place.

    Args:
        geometry: the shot's geometry; None = ``geometry.json`` of the folder if there is one.
        cams: cameras to do (default: every frame).

    Returns:
        {cam: texture_camera result}.
    """
    shot_dir = Path(shot_dir)
    if geometry is None:
        geometry = load_geometry(shot_dir)
    cams = cams or sorted(p.stem for p in (shot_dir / "frames").glob("*.jpg"))
    return {cam: texture_camera(shot_dir, cam, geometry, segmenter, **options) for cam in cams}


# --- segmenter from the command line ---------------------------------------------------

def segmenter_from_args(args: argparse.Namespace):
    """Build the segmenter the options describe (raises ModelError / ValueError)."""
    kind = args.segmenter or "auto"  # auto: the person model (--seg-model or selfie), GrabCut where it finds none
    size = None
    if args.seg_input_size:
        try:
            w, h = (int(v) for v in args.seg_input_size.lower().split("x"))
            size = (w, h)
        except ValueError:
            raise ValueError(f"--seg-input-size {args.seg_input_size!r}: expected WxH, e.g. 512x512") from None
    if kind == "selfie":
        spec = OnnxSpec(**{**SELFIE_SPEC.__dict__, "crop": not args.seg_no_crop, "refine": args.seg_refine})
        return make_segmenter("selfie", args.seg_model, spec, threads=args.seg_threads)
    if kind == "onnx":
        spec = OnnxSpec(input_size_wh=size, layout=args.seg_layout, input_range=args.seg_range,
                        mean=tuple(args.seg_mean), std=tuple(args.seg_std), bgr=args.seg_bgr, output=args.seg_output,
                        channel=args.seg_channel, crop=not args.seg_no_crop, refine=args.seg_refine)
        return make_segmenter("onnx", args.seg_model, spec, threads=args.seg_threads)
    if kind == "auto":
        person_kind = "onnx" if args.seg_model else "selfie"
        person = segmenter_from_args(argparse.Namespace(**{**vars(args), "segmenter": person_kind}))
        return AutoSegmenter(person, make_segmenter("geometry"))
    return make_segmenter("geometry")


# --- the node --------------------------------------------------------------------------

class TextureWorker:
    """Jobs in (Zenoh callback thread), processed one at a time on the worker thread."""

    def __init__(self, node: Node, args: argparse.Namespace, segmenter):
        self.node = node
        self.args = args
        self.segmenter = segmenter
        self.jobs: queue.Queue[TextureJob] = queue.Queue()
        self.geometries: dict[str, ShotGeometry] = {}
        self.geometry_deadline: dict[str, float] = {}
        self.lock = threading.Lock()
        self.geometry_arrived = threading.Condition(self.lock)
        self.done = 0

    def on_job(self, job: TextureJob, key: str) -> None:
        if job.worker != self.node.id:
            self.node.counters["jobs_for_others"] += 1
            return
        self.node.log.info("job %s/%s (attempt %d)", job.shot, job.cam, job.attempt)
        self.jobs.put(job)

    def on_geometry(self, msg: GeometryMsg, key: str) -> None:
        g = geometry_from_msg(self.node, msg)
        if g is None:
            return
        with self.lock:
            self.geometries[msg.shot] = g
            self.geometry_arrived.notify_all()
        self.node.log.info("geometry of shot %s: %d cameras", msg.shot, len(g.cameras))

    def geometry_for(self, shot: str, shot_dir: Path) -> ShotGeometry | None:
        """The shot's geometry, waiting for it at most ``--geometry-wait-s`` per shot.

        Woken by the geometry message; the shot folder is looked at every half second too, for
        a geometry published before this worker subscribed.
        """
        with self.lock:
            deadline = self.geometry_deadline.setdefault(shot, time.monotonic() + self.args.geometry_wait_s)
        while True:
            with self.lock:
                g = self.geometries.get(shot)
            if g is None:
                g = load_geometry(shot_dir)
                if g is not None:
                    with self.lock:
                        self.geometries[shot] = g
            left = deadline - time.monotonic()
            if g is not None or left <= 0 or self.node.stopping.is_set():
                return g
            with self.lock:
                if shot not in self.geometries:
                    self.geometry_arrived.wait(timeout=min(0.5, left))

    def run_job(self, job: TextureJob) -> None:
        node = self.node
        shot_dir = shot_dir_for(node, job.shot, job.shot_dir)
        if not ensure_local_frames(node, job.shot, shot_dir, [job.cam]):
            node.status(job.shot, "texture", self.done, 0, f"frame {job.cam} is not in the store", error=True)
            return
        if textures_complete(shot_dir, job.cam):
            # Stored already (by a worker that died before publishing): publish, do not redo.
            paths = texture_paths(shot_dir / "textures", job.cam)
            enc = {k: p.read_bytes() for k, p in paths.items()}
            node.counters["already_stored"] += 1
            node.publish(node.keys.texture(job.shot, job.cam),
                         TextureMsg(job.shot, job.cam, node.id, enc["fg"], enc["bg"], enc["mask"], "stored", {}))
            return
        geometry = self.geometry_for(job.shot, shot_dir)
        if geometry is not None and self.args.inpaint == "multiview":
            ensure_local_frames(node, job.shot, shot_dir, sorted(geometry.cameras))  # the neighbours' frames
        if self.args.throttle_s > 0:
            time.sleep(self.args.throttle_s)
        try:
            res = texture_camera(shot_dir, job.cam, geometry, self.segmenter, inpaint=self.args.inpaint,
                                 neighbours=self.args.neighbours, hole_dilate_px=self.args.hole_dilate_px)
        except (FileNotFoundError, ValueError, ModelError) as exc:
            node.counters["failed_jobs"] += 1
            node.status(job.shot, "texture", self.done, 0, f"{job.cam}: {exc}", error=True)
            return
        enc = res["encoded"]
        node.publish(node.keys.texture(job.shot, job.cam),
                     TextureMsg(job.shot, job.cam, node.id, enc["fg"], enc["bg"], enc["mask"], res["segmenter"],
                                res["stages_s"]))
        self.done += 1
        node.counters["jobs_done"] += 1
        st = res["stages_s"]
        node.log.info("%s/%s done: %s %.0f ms, %s %.0f ms", job.shot, job.cam, res["segmenter"],
                      st["segmentation"] * 1000, res["inpaint"]["method"], st["inpainting"] * 1000)
        node.status(job.shot, "texture", self.done, 0,
                    f"{job.cam}: {res['segmenter']} {st['segmentation'] * 1000:.0f} ms, "
                    f"{res['inpaint']['method']} {st['inpainting'] * 1000:.0f} ms")
        viz.log_texture(node.rr, job.cam, res["image"], res["textures"])

    def loop(self) -> None:
        while not self.node.stopping.is_set():
            try:
                job = self.jobs.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.run_job(job)
            except Exception as exc:  # keep serving: one bad job must not stop the worker
                self.node.counters["failed_jobs"] += 1
                self.node.log.exception("job %s/%s failed", job.shot, job.cam)
                try:
                    self.node.status(job.shot, "texture", self.done, 0, f"{job.cam}: {type(exc).__name__}: {exc}", error=True)
                except Exception:
                    self.node.log.exception("status publish failed")


def main(args: argparse.Namespace) -> int:
    """Run one texture worker until SIGINT/SIGTERM."""
    segmenter = segmenter_from_args(args)  # fail before joining the rig: a missing model is a user error
    with Node(args, "texture") as node:
        worker = TextureWorker(node, args, segmenter)
        node.subscribe(node.keys.texture_work(node.id), worker.on_job, TextureJob)
        node.subscribe(node.keys.geometry_all, worker.on_geometry, GeometryMsg)
        print(f"freezeframe texture: worker {node.id} on rig {args.rig}, segmenter {segmenter.name}", flush=True)
        node.serve(worker.loop, "texture-jobs", join_timeout_s=10)
    return 0


__all__ = ["texture_camera", "main", "load_geometry", "textures_complete", "decode_textures", "Textures"]
