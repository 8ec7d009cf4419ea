"""Structure from motion on one synchronised shot with pycolmap (paper section 3.2).

SIFT features, exhaustive matching with geometric verification (RANSAC), incremental mapping
with bundle adjustment, tuned for CPU speed on 6-16 images of about 800x600:

- ``sift.first_octave = 0`` (no upsampled octave): 0.34 s instead of 1.8 s per 800x600 image;
- at most ``max_num_features`` (2048) keypoints per image, which keeps exhaustive matching of
  8 images near 1 s;
- one shared camera when the frames say the cameras are alike (same size, same focal guess),
  otherwise one camera per image; a focal prior from the frame metadata either way.

Convention:
    Returned cameras are ``viewsynth.camera.CameraModel`` (cam_from_world, ``x ~ K [R | t] X``),
    COLMAP's ``SIMPLE_RADIAL`` model converted to ``K`` and ``dist = [k, 0, 0, 0, 0]``
    (COLMAP's radial ``k`` is OpenCV's ``k1``). The reconstruction's scale and frame are
    arbitrary (COLMAP's gauge); ``align_similarity`` maps it onto a reference.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from viewsynth.camera import CameraModel, rotation_angle_deg

log = logging.getLogger(__name__)

MIN_REGISTERED = 3


class SfMError(RuntimeError):
    """Structure from motion could not produce a usable reconstruction (the message says why and what to do).

    ``stages_s`` holds the seconds spent per stage before the failure (empty when unknown).
    """

    stages_s: dict = {}


@dataclass
class SfMOptions:
    """Speed/robustness knobs (defaults tuned for 6-16 images at about 800x600 on 2 CPU cores).

    Attributes:
        max_image_size: longer image side used for SIFT, pixels (larger images are downscaled;
            keypoints are scaled back to full resolution).
        max_num_features: SIFT keypoints per image.
        first_octave: SIFT first octave (0 = no upsampling, the fast setting; -1 = COLMAP default).
        shared_camera: True / False to force one shared camera / one per image; None decides
            from the image sizes and focal guesses.
        num_threads: -1 = all cores.
        seed: random seed for RANSAC and the mapper (reproducible runs).
        extractor: ``"opencv"`` (OpenCV's SIFT as RootSIFT written into the COLMAP database:
            about 0.12 s per 800x600 image against 0.34-0.40 s for COLMAP's own) or ``"colmap"``.
    """

    max_image_size: int = 1024
    max_num_features: int = 1024
    first_octave: int = 0
    shared_camera: bool | None = None
    num_threads: int = -1
    seed: int = 0
    extractor: str = "opencv"


@dataclass
class SfMResult:
    """A registered shot.

    Attributes:
        cameras: registered camera id -> CameraModel (full-resolution pixels).
        points: (N, 3) world points (COLMAP's arbitrary frame and scale).
        colors: (N, 3) uint8 RGB.
        errors_px: (N,) reprojection error per point, pixels.
        track_lengths: (N,) number of images seeing each point.
        dropped: camera ids given but not registered.
        reprojection_error_px: mean reprojection error over all observations.
        shared_camera: whether one camera model was shared by all images.
        stages_s: ``features``, ``matching``, ``mapping`` seconds.
    """

    cameras: dict[str, CameraModel]
    points: np.ndarray
    colors: np.ndarray
    errors_px: np.ndarray
    track_lengths: np.ndarray
    dropped: list[str] = field(default_factory=list)
    reprojection_error_px: float = 0.0
    shared_camera: bool = False
    stages_s: dict[str, float] = field(default_factory=dict)


def cameras_alike(sizes_wh: dict[str, tuple[int, int]], focal_px: dict[str, float] | None, rel_tol: float = 0.01) -> bool:
    """True when every image has the same size and the same focal guess (within ``rel_tol``; 0 = unknown counts as equal)."""
    if len({tuple(s) for s in sizes_wh.values()}) != 1:
        return False
    known = [f for f in (focal_px or {}).values() if f and f > 0]
    if not known:
        return True
    if len(known) != len(sizes_wh):
        return False
    return (max(known) - min(known)) <= rel_tol * max(known)


def _camera_from_colmap(name: str, cam, image) -> CameraModel:
    """pycolmap Camera + Image -> CameraModel (cam_from_world)."""
    model = cam.model.name
    p = np.asarray(cam.params, dtype=np.float64)
    dist = np.zeros(5)
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        f, cx, cy = p[:3]
        K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]
        if model == "SIMPLE_RADIAL":
            dist[0] = p[3]
        elif model == "RADIAL":
            dist[0], dist[1] = p[3], p[4]
    elif model in ("PINHOLE", "OPENCV"):
        fx, fy, cx, cy = p[:4]
        K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        if model == "OPENCV":
            dist[:4] = p[4:8]
    else:
        raise SfMError(f"camera model {model} is not supported (use SIMPLE_RADIAL, RADIAL, PINHOLE or OPENCV)")
    pose = image.cam_from_world() if callable(getattr(image, "cam_from_world", None)) else image.cam_from_world
    T = np.asarray(pose.matrix())
    return CameraModel(name, (int(cam.width), int(cam.height)), K, dist, T[:, :3], T[:, 3])


def run_sfm(images: dict[str, str | os.PathLike], focal_px: dict[str, float] | None = None,
            options: SfMOptions | None = None, work_dir: str | os.PathLike | None = None) -> SfMResult:
    """Register one shot's images with pycolmap.

    Args:
        images: camera id -> image file (JPEG/PNG). The id becomes the image's name.
        focal_px: camera id -> focal length guess in pixels of that image (0 or missing = unknown:
            COLMAP then uses the EXIF focal length or 1.2 x the longer side).
        options: SfMOptions.
        work_dir: folder for the COLMAP database (default: a temporary folder, removed after).

    Returns:
        SfMResult with the registered cameras; cameras that did not register are in ``dropped``
        (logged as a warning).

    Raises:
        SfMError: fewer than 3 images, unreadable images, or fewer than 3 cameras registered
            (too little overlap or texture), with what to do about it.
    """
    import pycolmap

    opts = options or SfMOptions()
    focal_px = dict(focal_px or {})
    if len(images) < MIN_REGISTERED:
        raise SfMError(f"structure from motion needs at least {MIN_REGISTERED} images, got {len(images)}; "
                       "add cameras, or give a rig calibration (--calib) to skip pose estimation")
    tmp = Path(tempfile.mkdtemp(prefix="ff-sfm-", dir=work_dir))
    try:
        image_dir = tmp / "images"
        image_dir.mkdir()
        names: dict[str, str] = {}
        sizes: dict[str, tuple[int, int]] = {}
        from viewsynth.importers import image_size_of

        for cam_id, src in sorted(images.items()):
            src = Path(src)
            size = image_size_of(src)
            if size is None:
                raise SfMError(f"image {src} of camera {cam_id} is missing or unreadable")
            sizes[cam_id] = size
            fname = f"{cam_id}{src.suffix.lower()}"
            try:
                os.symlink(src.resolve(), image_dir / fname)
            except OSError:
                shutil.copyfile(src, image_dir / fname)
            names[fname] = cam_id
        shared = opts.shared_camera if opts.shared_camera is not None else cameras_alike(sizes, focal_px)
        db_path = tmp / "database.db"
        mode = pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_RADIAL"
        pycolmap.set_random_seed(opts.seed)

        t0 = time.perf_counter()
        pycolmap.Database.open(db_path).close()  # import_images wants an existing database
        pycolmap.import_images(db_path, image_dir, mode, sorted(names), reader)
        # Focal prior from the frame metadata: written into the database cameras before extraction.
        db = pycolmap.Database.open(db_path)
        try:
            for img in db.read_all_images():
                cam_id = names[img.name]
                f = focal_px.get(cam_id) or 0.0
                if f > 0:
                    cam = db.read_camera(img.camera_id)
                    w, h = sizes[cam_id]
                    cam.params = [f, w / 2.0, h / 2.0, 0.0]
                    cam.has_prior_focal_length = True
                    db.update_camera(cam)
        finally:
            db.close()
        if opts.extractor == "opencv":
            _extract_opencv(db_path, image_dir, names, opts)
        elif opts.extractor == "colmap":
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.max_image_size = opts.max_image_size
            extraction.num_threads = opts.num_threads
            extraction.sift.first_octave = opts.first_octave
            extraction.sift.max_num_features = opts.max_num_features
            pycolmap.extract_features(db_path, image_dir, sorted(names), mode, reader, extraction,
                                      device=pycolmap.Device.cpu)
        else:
            raise ValueError(f"extractor must be 'opencv' or 'colmap', got {opts.extractor!r}")
        t1 = time.perf_counter()

        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = opts.num_threads
        matching.use_gpu = False
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.random_seed = opts.seed
        pycolmap.match_exhaustive(db_path, matching, verification_options=verification, device=pycolmap.Device.cpu)
        t2 = time.perf_counter()

        pipeline = pycolmap.IncrementalPipelineOptions()
        pipeline.min_model_size = MIN_REGISTERED
        pipeline.multiple_models = False
        pipeline.num_threads = opts.num_threads
        pipeline.random_seed = opts.seed
        pipeline.mapper.init_min_tri_angle = 8.0  # small arcs: neighbours are a few degrees apart
        pipeline.mapper.random_seed = opts.seed
        pipeline.triangulation.random_seed = opts.seed
        out_dir = tmp / "sparse"
        out_dir.mkdir()
        recs = pycolmap.incremental_mapping(db_path, image_dir, out_dir, pipeline)
        t3 = time.perf_counter()
        stages = {"features": t1 - t0, "matching": t2 - t1, "mapping": t3 - t2}

        all_ids = sorted(images)
        rec = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
        n_reg = rec.num_reg_images() if rec is not None else 0
        if n_reg < MIN_REGISTERED:
            err = SfMError(_failure_message(db_path, names, n_reg, len(all_ids)))
            err.stages_s = stages
            raise err

        cameras: dict[str, CameraModel] = {}
        for img in rec.images.values():
            if not _is_registered(img):
                continue
            cam_id = names[img.name]
            cameras[cam_id] = _camera_from_colmap(cam_id, rec.cameras[img.camera_id], img)
        dropped = [c for c in all_ids if c not in cameras]
        if dropped:
            log.warning("structure from motion registered %d of %d cameras; dropped %s (too little overlap "
                        "or texture with the others); going on without them", len(cameras), len(all_ids), ", ".join(dropped))
        pts = rec.points3D
        n = len(pts)
        P = np.zeros((n, 3))
        C = np.zeros((n, 3), np.uint8)
        E = np.zeros(n)
        L = np.zeros(n, int)
        for i, p in enumerate(pts.values()):
            P[i] = p.xyz
            C[i] = p.color
            E[i] = p.error
            L[i] = p.track.length()
        return SfMResult(cameras, P, C, E, L, dropped, float(rec.compute_mean_reprojection_error()), bool(shared), stages)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _opencv_sift(path: Path, opts: SfMOptions) -> tuple[np.ndarray, np.ndarray]:
    """One image -> (N, 4) COLMAP keypoints at full resolution, (N, 128) uint8 RootSIFT."""
    import cv2

    from viewsynth.importers import image_size_of

    w, h = image_size_of(path) or (0, 0)
    # decode big photos at 1/2, 1/4 or 1/8 size directly (JPEG DCT scaling): much faster
    r = 1
    if opts.max_image_size > 0:
        for f in (8, 4, 2):
            if max(w, h) / f >= opts.max_image_size:
                r = f
                break
    flags = {1: cv2.IMREAD_GRAYSCALE, 2: cv2.IMREAD_REDUCED_GRAYSCALE_2, 4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
             8: cv2.IMREAD_REDUCED_GRAYSCALE_8}[r]
    gray = cv2.imread(str(path), flags)
    if gray is None:
        raise SfMError(f"cannot read image {path.name}")
    if r == 1:
        h, w = gray.shape
    s_small = min(1.0, opts.max_image_size / max(gray.shape)) if opts.max_image_size > 0 else 1.0
    small = gray if s_small >= 1 else cv2.resize(
        gray, (round(gray.shape[1] * s_small), round(gray.shape[0] * s_small)), interpolation=cv2.INTER_AREA)
    sc = small.shape[1] / w  # full resolution -> SIFT image
    kps, desc = cv2.SIFT_create(nfeatures=opts.max_num_features).detectAndCompute(small, None)
    if desc is None or not kps:
        return np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8)
    kp = np.array([[(k.pt[0] + 0.5) / sc, (k.pt[1] + 0.5) / sc, k.size / 2.0 / sc, -np.radians(k.angle)]
                   for k in kps], np.float32)
    d = np.sqrt(desc / (np.abs(desc).sum(axis=1, keepdims=True) + 1e-12))
    return kp, np.clip(np.round(512.0 * d), 0, 255).astype(np.uint8)


def _extract_opencv(db_path: Path, image_dir: Path, names: dict[str, str], opts: SfMOptions) -> None:
    """OpenCV SIFT -> RootSIFT uint8 (COLMAP's L1_ROOT normalisation and 512x byte scaling) into the database.

    Keypoints are written in COLMAP's pixel convention (pixel centre at +0.5) and at full
    resolution. Two images at a time (OpenCV releases the GIL: 25 % faster on 2 cores).
    """
    import pycolmap

    from viewsynth.parallel import thread_map

    db = pycolmap.Database.open(db_path)
    try:
        imgs = [(img.image_id, img.name) for img in db.read_all_images()]
        feats = thread_map(lambda item: _opencv_sift(image_dir / item[1], opts), imgs,
                           None if opts.num_threads < 0 else opts.num_threads)
        for (image_id, _), (kp, d8) in zip(imgs, feats):
            db.write_keypoints(image_id, kp)
            db.write_descriptors(image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, d8))
    finally:
        db.close()


def _is_registered(img) -> bool:
    reg = getattr(img, "has_pose", None)
    if reg is None:
        reg = getattr(img, "registered", True)
    return bool(reg() if callable(reg) else reg)


def _failure_message(db_path: Path, names: dict[str, str], n_reg: int, n_all: int) -> str:
    """Why SfM failed, with the feature and match counts that show it."""
    import pycolmap

    kp_counts, verified = {}, 0
    try:
        db = pycolmap.Database.open(db_path)
        try:
            for img in db.read_all_images():
                kp_counts[names[img.name]] = db.num_keypoints_for_image(img.image_id)
            verified = db.num_verified_image_pairs()
        finally:
            db.close()
    except Exception as exc:  # diagnostics only: the failure itself is what we report
        log.debug("could not read the COLMAP database for diagnostics: %s", exc)
    few = sorted(c for c, k in kp_counts.items() if k < 200)
    detail = f"keypoints per image: min {min(kp_counts.values(), default=0)}, max {max(kp_counts.values(), default=0)}"
    if few:
        detail += f" (under 200 in {', '.join(few)})"
    detail += f"; {verified} geometrically verified image pairs"
    return (f"structure from motion registered only {n_reg} of {n_all} cameras (need {MIN_REGISTERED}): too little "
            f"overlap or texture between the images ({detail}). Point the cameras at a textured subject and "
            "background with overlapping views (neighbours less than about 30 degrees apart), or give a rig "
            "calibration (--calib calibration.json, *_par.txt or .qca.txt) to skip pose estimation.")


def align_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (Umeyama) with ``dst ~ s * R @ src + t``.

    Args:
        src, dst: (N, 3) corresponding points, N >= 3.

    Returns:
        scale s, (3, 3) rotation R, (3,) translation t.
    """
    src = np.asarray(src, float).reshape(-1, 3)
    dst = np.asarray(dst, float).reshape(-1, 3)
    if len(src) != len(dst) or len(src) < 3:
        raise ValueError(f"need >= 3 corresponding points of shape (N, 3), got {src.shape} and {dst.shape}")
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a ** 2).sum(1).mean())
    return s, R, md - s * R @ ms


def pose_errors(estimated: dict[str, CameraModel], truth: dict[str, CameraModel]) -> dict:
    """Compare estimated cameras with ground truth after a similarity alignment of the centres.

    Returns:
        dict with ``rotation_error_deg`` and ``center_error_pct`` per camera (the centre error in
        % of the rig's extent, the largest distance between two true camera centres), their
        medians, ``registered`` and ``cameras`` counts.
    """
    common = sorted(set(estimated) & set(truth))
    out = {"cameras": len(truth), "registered": len(common)}
    if len(common) < 3:
        out.update(rotation_error_deg_median=None, center_error_pct_median=None)
        return out
    src = np.array([estimated[c].center for c in common])
    dst = np.array([truth[c].center for c in common])
    s, R, t = align_similarity(src, dst)
    all_true = np.array([c.center for c in truth.values()])
    extent = max(np.linalg.norm(all_true[:, None] - all_true[None], axis=2).max(), 1e-12)
    rot, cen = {}, {}
    for c in common:
        # world_est = (R^T (x_true - t)) / s  ->  R_cam_true_est = R_est @ R^T
        R_aligned = estimated[c].R @ R.T
        rot[c] = rotation_angle_deg(R_aligned, truth[c].R)
        cen[c] = float(100 * np.linalg.norm(s * R @ estimated[c].center + t - truth[c].center) / extent)
    out.update(rotation_error_deg=rot, center_error_pct=cen,
               rotation_error_deg_median=float(np.median(list(rot.values()))),
               center_error_pct_median=float(np.median(list(cen.values()))))
    return out
