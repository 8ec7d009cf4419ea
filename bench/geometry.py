"""``freezeframe bench geometry``: pose errors and seconds per stage, simulated rig and shared real sets.

Entries (each a JSON object; a set whose data is absent is reported as skipped):

- ``sim``: an 8-camera simulated arc at 800x600 (``sim.shot.make_sim_shot``). Cold shot by
  structure from motion, pose errors after a similarity alignment to the true cameras, proxy
  errors against the true cylinder and plane, the foreground labels checked against the true
  masks; then a second shot of the same rig (calibration reused: ``warm_total_s``) and a shot
  of a moved rig (the check must notice it and recompute).
- ``sceaux_castle``: the 11 photos (downscaled to 1024 px for SIFT), focal compared with K.txt.
- ``dino_sparse_ring``: 16 Middlebury views, SfM compared with the ``par`` cameras, and the
  known-calibration path.
- ``pose2sim``: frame 30 of the 4 videos; the known-calibration path (Qualisys file), with and
  without the subject's silhouettes, and an SfM attempt compared with the Qualisys cameras.
- ``machine``: core count and the 1-minute load average before and after (seconds measured on a
  shared machine mean little without it).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bench.common import SHARED_DATA, map_floats
from nodes.errors import UserError
from pipeline.options import SubjectOptions
from pipeline.shotdir import ShotDir
from viewsynth.imageio import encode_image, read_rgb
from viewsynth.video import read_video_frame

log = logging.getLogger("freezeframe.bench.geometry")

SIM_T0_NS = 1_767_268_800_000_000_000
POSE2SIM_FRAME = 30


def _quiet_colmap() -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 2  # warnings and errors only


def _stages(geo_stages: dict) -> dict:
    return {k: float(geo_stages.get(k, 0.0)) for k in ("features", "matching", "mapping", "proxies")}


def _proxy_errors(geo, truth: dict) -> dict:
    """Proxies and labels against the simulated truth, after aligning the SfM frame to the true one."""
    from viewsynth.camera import vector_angle_deg
    from viewsynth.scene import FOREGROUND
    from viewsynth.sfm import align_similarity

    def undirected_deg(a, b):  # axes and normals have no sign
        deg = vector_angle_deg(a, b)
        return min(deg, 180.0 - deg)

    common = sorted(set(geo.cameras) & set(truth["cameras"]))
    s, R, t = align_similarity(np.array([geo.cameras[c].center for c in common]),
                               np.array([truth["cameras"][c].center for c in common]))
    cyl, tc = geo.cylinder, truth["cylinder"]
    c_true = s * R @ cyl.center + t
    axis = R @ cyl.axis
    out = {
        "cylinder_center_error_m": float(np.linalg.norm(c_true - tc.center)),
        "cylinder_radius_error_pct": float(100 * (s * cyl.radius - tc.radius) / tc.radius),
        "cylinder_height_error_pct": float(100 * (s * cyl.half_height - tc.half_height) / tc.half_height),
        "cylinder_axis_error_deg": undirected_deg(axis, tc.axis),
    }
    tp = truth["plane"]
    for kind, pl in {**geo.plane_candidates}.items():
        n = R @ pl.normal
        p = s * R @ pl.point + t
        out[f"plane_{kind}_normal_error_deg"] = undirected_deg(n, tp.normal)
        out[f"plane_{kind}_offset_error_m"] = float(abs((p - tp.point) @ tp.normal))
    # labels: a foreground point should project inside the true subject mask of the cameras that see it
    pts_true = (s * (R @ geo.points.T)).T + t
    inside = np.zeros(len(pts_true), int)
    seen = np.zeros(len(pts_true), int)
    for c, cam in truth["cameras"].items():
        uv, z = cam.project(pts_true, distort=False)
        m = truth["masks"][c]
        h, w = m.shape
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w - 0.5) & (uv[:, 1] >= 0) & (uv[:, 1] < h - 0.5)
        ui = np.round(uv[ok]).astype(int)
        seen[ok] += 1
        inside[np.flatnonzero(ok)[m[ui[:, 1], ui[:, 0]] > 127]] += 1
    on_subject = (inside * 2 > seen) & (seen > 0)
    fg = geo.labels == FOREGROUND
    out["foreground_precision"] = float(on_subject[fg].mean()) if fg.any() else 0.0
    out["foreground_recall"] = float(fg[on_subject].mean()) if on_subject.any() else 0.0
    return out


def bench_sim(work: Path, n_cameras: int, warm_repeat: int = 3, subject: str = "person",
              motion_speed: float = 1.0) -> dict:
    from pipeline.geometry import process_shot
    from sim.shot import make_sim_shot
    from sim.truth import load_truth
    from viewsynth.sfm import pose_errors

    shot1, shot2, shot3 = work / "sim-1", work / "sim-2", work / "sim-moved"
    world = {"subject": subject, "motion_speed": motion_speed}
    make_sim_shot(shot1, n_cameras=n_cameras, image_size_wh=(800, 600), seed=0, time_ns=SIM_T0_NS, **world)
    truth = load_truth(shot1)
    t0 = time.perf_counter()
    geo = process_shot(shot1)
    total = time.perf_counter() - t0
    err = pose_errors(geo.cameras, truth["cameras"])
    out = {
        "subject": subject, "motion_speed": motion_speed,
        "cameras": n_cameras, "registered": err["registered"], "dropped": geo.dropped,
        "rotation_error_deg_median": err["rotation_error_deg_median"],
        "center_error_pct_median": err["center_error_pct_median"],
        "rotation_error_deg_max": max(err["rotation_error_deg"].values()),
        "center_error_pct_max": max(err["center_error_pct"].values()),
        "reprojection_error_px": geo.reprojection_error_px, "points": int(len(geo.points)),
        "foreground_points": int((geo.labels == 1).sum()), "layout": geo.layout, "order": geo.order,
        "order_matches_truth": geo.order == sorted(truth["cameras"]),
        "source": geo.source, "stages_s": _stages(geo.stages_s), "total_s": total,
        "plane_kind": geo.plane_kind, "plane_scores": geo.plane_scores,
    }
    out.update(_proxy_errors(geo, truth))
    # warm: a second shot of the same rig, one second later
    make_sim_shot(shot2, n_cameras=n_cameras, image_size_wh=(800, 600), seed=0, time_ns=SIM_T0_NS + 1_000_000_000,
                  **world)
    runs = []
    for _ in range(max(1, warm_repeat)):  # cheap: repeat, report the median (the machine is shared)
        t0 = time.perf_counter()
        warm = process_shot(shot2, previous=shot1)
        runs.append(time.perf_counter() - t0)
    out["warm_total_s"] = float(np.median(runs))
    out["warm_total_s_runs"] = runs
    out["warm_source"] = warm.source
    out["warm_stages_s"] = _stages(warm.stages_s)
    werr = pose_errors(warm.cameras, load_truth(shot2)["cameras"])
    out["warm_rotation_error_deg_median"] = werr["rotation_error_deg_median"]
    out["warm_foreground_points"] = int((warm.labels == 1).sum())
    out.update({f"warm_{k}": v for k, v in _proxy_errors(warm, load_truth(shot2)).items() if k.startswith(("cylinder", "foreground"))})
    # moved: the same cameras on a narrower arc: the check must refuse the old poses
    make_sim_shot(shot3, n_cameras=n_cameras, image_size_wh=(800, 600), seed=0, time_ns=SIM_T0_NS + 2_000_000_000,
                  arc_deg=54.0, **world)
    t0 = time.perf_counter()
    moved = process_shot(shot3, previous=shot2)
    out["moved_total_s"] = time.perf_counter() - t0
    out["moved_source"] = moved.source
    out["moved_detected"] = moved.source != "reuse"
    merr = pose_errors(moved.cameras, load_truth(shot3)["cameras"])
    out["moved_rotation_error_deg_median"] = merr["rotation_error_deg_median"]
    return out


def bench_sceaux(work: Path, root: Path) -> dict:
    from viewsynth.proxies import build_geometry
    from viewsynth.sfm import SfMOptions, run_sfm

    d = root / "multiview" / "sceaux_castle"
    files = {p.stem: p for p in sorted(d.glob("*.JPG"))}
    if not files:
        return {"skipped": f"{d} not found"}
    K = np.loadtxt(d / "K.txt")
    f_true = float(K[0, 0])
    t0 = time.perf_counter()
    res = run_sfm(files, {c: f_true for c in files}, SfMOptions(max_image_size=1024, max_num_features=4096))
    t1 = time.perf_counter()
    images = {}
    for c in res.cameras:
        img = read_rgb(files[c], cv2.IMREAD_REDUCED_COLOR_4)
        images[c] = cv2.resize(img, res.cameras[c].image_size_wh, interpolation=cv2.INTER_LINEAR)
    t2 = time.perf_counter()
    geo = build_geometry(res.cameras, res.points, res.colors, images=images, source="sfm")
    t3 = time.perf_counter()
    focal = [c.K[0, 0] for c in res.cameras.values()]
    return {
        "cameras": len(files), "registered": len(res.cameras), "dropped": res.dropped,
        "image_size_wh": list(next(iter(res.cameras.values())).image_size_wh), "sift_max_image_size": 1024,
        "shared_camera": res.shared_camera, "reprojection_error_px": res.reprojection_error_px,
        "points": int(len(res.points)), "focal_error_pct_vs_K_txt": float(100 * (np.median(focal) - f_true) / f_true),
        "rotation_error_deg_median": None, "center_error_pct_median": None,  # K.txt only: no true poses
        "layout": geo.layout, "order": geo.order,
        "stages_s": {**_stages(res.stages_s), "proxies": t3 - t2}, "total_s": (t1 - t0) + (t3 - t2),
    }


def bench_dino(work: Path, root: Path) -> dict:
    from pipeline.geometry import process_shot
    from viewsynth.importers import read_middlebury_par
    from viewsynth.sfm import SfMError, SfMOptions, pose_errors, run_sfm

    d = root / "multiview" / "dinoSparseRing"
    par = d / "dinoSR_par.txt"
    if not par.is_file():
        return {"skipped": f"{par} not found"}
    truth = read_middlebury_par(par)
    files = {c: d / f"{c}.png" for c in truth}
    out: dict = {"cameras": len(files)}
    t0 = time.perf_counter()
    try:
        res = run_sfm(files, {c: truth[c].K[0, 0] for c in files}, SfMOptions(max_num_features=2048))
        err = pose_errors(res.cameras, truth)
        out.update(registered=err["registered"], dropped=res.dropped,
                   rotation_error_deg_median=err["rotation_error_deg_median"],
                   center_error_pct_median=err["center_error_pct_median"],
                   reprojection_error_px=res.reprojection_error_px, stages_s=_stages(res.stages_s))
    except SfMError as exc:
        out.update(registered=0, sfm_error=str(exc), rotation_error_deg_median=None, center_error_pct_median=None,
                   stages_s={**_stages(exc.stages_s), "proxies": 0.0})
    out["total_s"] = time.perf_counter() - t0
    # the known-calibration path on the same views
    shot = work / "dino-shot"
    ShotDir(shot).stage({c: (p.read_bytes(), {}) for c, p in files.items()}, suffix=".png")
    t0 = time.perf_counter()
    geo = process_shot(shot, calibration=par)
    out["calibration_path"] = {"points": int(len(geo.points)), "foreground_points": int((geo.labels == 1).sum()),
                               "reprojection_error_px": geo.reprojection_error_px, "layout": geo.layout,
                               "order": geo.order, "stages_s": _stages(geo.stages_s),
                               "total_s": time.perf_counter() - t0, "source": geo.source}
    return out


def pose2sim_shot(root: Path, shot: Path, frame: int = POSE2SIM_FRAME) -> dict[str, tuple[int, int]]:
    """Frame ``frame`` of each Pose2Sim video into ``shot/frames/<cam>.jpg`` (+ .json); returns the sizes."""
    vids = sorted((root / "person" / "pose2sim_4cam" / "videos").glob("cam*.mp4"))
    sizes, frames = {}, {}
    for v in vids:
        img, _ = read_video_frame(v, frame)
        jpeg = encode_image(img, ".jpg", jpeg_quality=95)
        sizes[v.stem] = (img.shape[1], img.shape[0])
        frames[v.stem] = (jpeg, {"image_size_wh": list(sizes[v.stem]), "focal_px_guess": 0.0})
    ShotDir(shot).stage(frames)
    return sizes


def overlay(geo, shot: Path, path: Path, height_px: int = 480) -> None:
    """Foreground (red) and background (blue) points and the cylinder outline drawn on each frame, side by side."""
    from pipeline.geometry import frame_files
    from viewsynth.proxies import cylinder_mask

    files = frame_files(shot)
    tiles = []
    for c in geo.order:
        img = cv2.imread(str(files[c]))
        cam = geo.cameras[c]
        uv, z = cam.project(geo.points)
        r = max(3, img.shape[0] // 200)
        for (u, v), zz, lab in zip(uv, z, geo.labels):
            if zz > 0 and 0 <= u < img.shape[1] and 0 <= v < img.shape[0]:
                cv2.circle(img, (int(u), int(v)), r, (0, 0, 255) if lab == 1 else (255, 128, 0), -1)
        m = cylinder_mask(geo.cylinder, cam, 0)
        cnts, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, cnts, -1, (0, 255, 0), max(2, r // 2))
        s = height_px / img.shape[0]
        tiles.append(cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA))
    cv2.imwrite(str(path), np.hstack(tiles))


def bench_pose2sim(work: Path, root: Path, keep: bool) -> dict:
    from pipeline.geometry import process_shot
    from viewsynth.importers import read_qualisys_qca
    from viewsynth.sfm import SfMError, SfMOptions, pose_errors, run_sfm

    qca = root / "person" / "pose2sim_4cam" / "calibration" / "Calib.qca.txt"
    if not qca.is_file():
        return {"skipped": f"{qca} not found"}
    shot = work / "pose2sim-shot"
    sizes = pose2sim_shot(root, shot)
    truth = read_qualisys_qca(qca, image_sizes_wh=sizes)
    out: dict = {"cameras": len(sizes), "frame": POSE2SIM_FRAME}
    masks = None
    try:
        from viewsynth.segment import ModelError, make_segmenter

        seg = make_segmenter("selfie")
    except ModelError as exc:
        seg = None
        out["silhouettes_skipped"] = str(exc)
    for key, segmenter in (("calibration_path", None), ("calibration_silhouettes_path", seg)):
        if key != "calibration_path" and segmenter is None:
            continue
        t0 = time.perf_counter()
        geo = process_shot(shot, calibration=qca, segmenter=segmenter)
        total = time.perf_counter() - t0
        entry = {"points": int(len(geo.points)), "foreground_points": int((geo.labels == 1).sum()),
                 "reprojection_error_px": geo.reprojection_error_px, "layout": geo.layout,
                 "order": geo.order, "cylinder": geo.cylinder.to_dict(), "up": geo.up.tolist(),
                 "stages_s": {**_stages(geo.stages_s), "segmentation": float(geo.stages_s.get("segmentation", 0.0))},
                 "total_s": total}
        if seg is not None:
            from pipeline.geometry import GeometryError, subject_masks
            from viewsynth.reuse import silhouette_evidence

            if masks is None:
                masks = subject_masks({c: read_rgb(ShotDir(shot).frame_jpg(c), error=GeometryError) for c in sizes}, seg)
            ev = silhouette_evidence(geo.points, masks, geo.cameras)
            fg = geo.labels == 1
            # how much of F falls on the person's (selfie) silhouettes in most views that see it
            entry["foreground_on_person"] = float((ev[fg] >= 0.5).mean()) if fg.any() else 0.0
            entry["background_on_person"] = float((ev[~fg] >= 0.5).mean()) if (~fg).any() else 0.0
        if keep:
            path = work / f"pose2sim_{key}.jpg"
            overlay(geo, shot, path)
            entry["overlay"] = str(path)
        out[key] = entry
    files = {c: ShotDir(shot).frame_jpg(c) for c in sizes}
    t0 = time.perf_counter()
    try:
        res = run_sfm(files, {c: truth[c].K[0, 0] for c in files}, SfMOptions(max_image_size=1280, max_num_features=4096))
        err = pose_errors(res.cameras, truth)
        out.update(registered=err["registered"], dropped=res.dropped,
                   rotation_error_deg_median=err["rotation_error_deg_median"],
                   center_error_pct_median=err["center_error_pct_median"], stages_s=_stages(res.stages_s))
    except SfMError as exc:
        out.update(registered=0, sfm_error=str(exc), rotation_error_deg_median=None, center_error_pct_median=None,
                   stages_s={**_stages(exc.stages_s), "proxies": 0.0})
    out["total_s"] = time.perf_counter() - t0
    return out


@dataclass(frozen=True, kw_only=True)
class BenchGeometryConfig(SubjectOptions):
    """``freezeframe bench geometry``."""

    json: bool = False
    sets: str = "sim,sceaux_castle,dino_sparse_ring,pose2sim"  # comma-separated
    cameras: int = 8  # simulated cameras
    warm_repeat: int = 3  # runs of the warm (reused calibration) shot; the median is reported
    data_root: str | None = None  # the shared real data; None = ../shared/data next to the project
    out: str | None = None  # keep the work folders and overlay images here


def main(args: BenchGeometryConfig) -> int:
    _quiet_colmap()
    logging.getLogger("viewsynth.importers").setLevel(logging.ERROR)  # the 1088/1080 warning, expected here
    root = Path(args.data_root) if args.data_root else SHARED_DATA
    sets = [s.strip() for s in args.sets.split(",") if s.strip()]
    keep = args.out is not None
    base = Path(args.out) if keep else Path(tempfile.mkdtemp(prefix="ff-bench-geometry-"))
    base.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    load_before = os.getloadavg()[0]
    try:
        for name in sets:
            work = base / name
            if work.exists():
                shutil.rmtree(work)
            work.mkdir(parents=True)
            log.info("bench geometry: %s", name)
            if name == "sim":
                results[name] = bench_sim(work, args.cameras, args.warm_repeat, args.subject, args.motion_speed)
            elif name == "sceaux_castle":
                results[name] = bench_sceaux(work, root)
            elif name == "dino_sparse_ring":
                results[name] = bench_dino(work, root)
            elif name == "pose2sim":
                results[name] = bench_pose2sim(work, root, keep)
            else:
                raise UserError(f"unknown set {name!r}: choose from sim, sceaux_castle, dino_sparse_ring, pose2sim")
    finally:
        if not keep:
            shutil.rmtree(base, ignore_errors=True)
    results["machine"] = {"cpu_count": os.cpu_count(), "load_avg_1m_before": load_before,
                          "load_avg_1m_after": os.getloadavg()[0]}
    results = map_floats(results, lambda x: round(x, 4))
    if args.json:
        print(json.dumps(results))
    else:
        for name, r in results.items():
            print(f"== {name}")
            for k, v in r.items():
                print(f"  {k}: {v}")
    return 0
