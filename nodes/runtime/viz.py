"""Rerun logging, one module for every node (entity paths of DESIGN.md).

Every function takes the node's ``rerun.RecordingStream`` (``rec``) and does nothing when it is
None, so nodes call them unconditionally. Entity tree::

    world/cams/<cam>            Transform3D (cam_from_world) + Pinhole
    world/cams/<cam>/image      the photo      .../mask, .../background
    world/cams/<cam>/depth      the subject's depth (DepthImage, pipeline.depth)
    world/points                points coloured by cluster
    world/points/subject        every camera's depth fused into one cloud
    world/proxies/{cylinder,plane}
    world/virtual/<k>           virtual cameras
    render/frame                rendered frames (timeline ``frame``)
    sync/<cam>/*                clock offset, uncertainty, delay (timeline ``local_s``)
    preview/<cam>               aiming thumbnails
    timing/*                    stage durations
"""

from __future__ import annotations

import numpy as np


def _rr():
    import rerun as rr

    return rr


def log_camera(rec, cam, image: np.ndarray | None = None, path: str | None = None, static: bool = True,
               image_plane_distance: float = 0.3) -> None:
    """A camera frustum (cam_from_world pose, pinhole) and optionally its image.

    ``image_plane_distance`` (world units) is how far in front of the camera its image is drawn
    (``frustum_depth`` gives one that suits the scene's scale)."""
    if rec is None:
        return
    rr = _rr()
    path = path or f"world/cams/{cam.name}"
    # COLMAP/OpenCV poses are cam_from_world: the child (camera) from the parent (world).
    rec.log(path, rr.Transform3D(translation=cam.t, mat3x3=cam.R, relation=rr.TransformRelation.ChildFromParent),
            rr.TransformAxes3D(0.0), static=static)  # the frustum says enough: no axis arrows
    rec.log(path, rr.Pinhole(image_from_camera=cam.K, resolution=list(cam.image_size_wh), camera_xyz=rr.ViewCoordinates.RDF,
                             image_plane_distance=float(image_plane_distance)), static=static)
    if image is not None:
        rec.log(f"{path}/image", rr.Image(image).compress(jpeg_quality=80), static=static)


def log_image(rec, path: str, image: np.ndarray, jpeg: bool = True, static: bool = False) -> None:
    if rec is None:
        return
    rr = _rr()
    img = rr.Image(image)
    rec.log(path, img.compress(jpeg_quality=80) if jpeg and image.ndim == 3 and image.shape[2] == 3 else img, static=static)


def log_encoded_jpeg(rec, path: str, jpeg: bytes, static: bool = False) -> None:
    if rec is None:
        return
    rr = _rr()
    rec.log(path, rr.EncodedImage(contents=jpeg, media_type="image/jpeg"), static=static)


def log_scalar(rec, path: str, value: float) -> None:
    if rec is None:
        return
    rr = _rr()
    rec.log(path, rr.Scalars(float(value)))


def set_time_ns(rec, timeline: str, value_ns: int) -> None:
    if rec is None:
        return
    rec.set_time(timeline, timestamp=np.datetime64(int(value_ns), "ns"))


def set_frame(rec, index: int) -> None:
    if rec is None:
        return
    rec.set_time("frame", sequence=int(index))


# --- texture ---

def log_texture(rec, cam: str, image: np.ndarray, textures, static: bool = False) -> None:
    """A camera's photo with its subject mask over it, and its inpainted background.

    Entities: ``world/cams/<cam>/image`` (photo), ``.../mask`` (SegmentationImage: class 1 =
    subject, drawn over the photo in the 2D view), ``.../background`` (inpainted T_B).
    """
    if rec is None:
        return
    rr = _rr()
    path = f"world/cams/{cam}"
    rec.log(f"{path}/image", rr.Image(image).compress(jpeg_quality=80), static=static)
    rec.log(f"{path}/mask", rr.AnnotationContext([(0, "background", (0, 0, 0, 0)), (1, "subject", (0, 255, 0, 110))]),
            static=True)
    rec.log(f"{path}/mask", rr.SegmentationImage((textures.mask >= 128).astype(np.uint8)), static=static)
    rec.log(f"{path}/background", rr.Image(textures.background).compress(jpeg_quality=80), static=static)


# --- geometry ---

CLUSTER_COLORS = {1: (255, 80, 40), 0: (60, 140, 255)}  # foreground orange-red, background blue


def cylinder_mesh(cyl, segments: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (F, 3) triangles of a closed cylinder proxy."""
    a = np.asarray(cyl.axis, float)
    e1 = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    th = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2
    bottom = cyl.center - cyl.half_height * a + cyl.radius * ring
    top = cyl.center + cyl.half_height * a + cyl.radius * ring
    verts = np.vstack([bottom, top, [cyl.center - cyl.half_height * a], [cyl.center + cyl.half_height * a]])
    n = segments
    tris = []
    for i in range(n):
        j = (i + 1) % n
        tris += [(i, j, n + i), (j, n + j, n + i), (2 * n, j, i), (2 * n + 1, n + i, n + j)]
    return verts, np.array(tris, np.uint32)


def plane_mesh(plane, center: np.ndarray, half_size: float) -> tuple[np.ndarray, np.ndarray]:
    """A square of the plane around the projection of ``center``: (4, 3) vertices, (2, 3) triangles."""
    n = np.asarray(plane.normal, float)
    c = np.asarray(center, float)
    c = c - ((c - plane.point) @ n) * n
    u = np.cross(n, [0, 1.0, 0]) if abs(n[1]) < 0.9 else np.cross(n, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    s = float(half_size)
    verts = np.array([c - s * u - s * v, c + s * u - s * v, c + s * u + s * v, c - s * u + s * v])
    return verts, np.array([(0, 1, 2), (0, 2, 3)], np.uint32)


def level_from_world(geo) -> np.ndarray:
    """(3, 3) rotation taking world directions to a frame with x = the rig's baseline, z = up."""
    up = np.asarray(geo.up, float)
    up = up / np.linalg.norm(up)
    x = np.asarray(geo.rig_from_world, float)[0]
    x = x - (x @ up) * up
    if np.linalg.norm(x) < 1e-9:  # degenerate rig frame: any horizontal direction
        x = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    x = x / np.linalg.norm(x)
    y = np.cross(up, x)
    return np.stack([x, y, up])


def frustum_depth(geo) -> float:
    """Image-plane distance for the real cameras' frustums: an eighth of the median distance from
    the cameras to the subject, so the photos are large enough to see at any scene scale (SfM's
    units are arbitrary) and neighbours' photos barely overlap."""
    d = [float(np.linalg.norm(c.center - geo.cylinder.center)) for c in geo.cameras.values()]
    return 0.125 * float(np.median(d)) if d else 0.3


def rig_eye(geo) -> tuple[list[float], list[float]]:
    """(eye position, look target) for the 3D view, in the levelled frame of ``log_geometry``:
    behind the cameras and above them, looking at the subject, so that the frustums show their
    photos in front of the scene."""
    L = level_from_world(geo)
    target = L @ geo.cylinder.center
    centers = np.array([L @ c.center for c in geo.cameras.values()])
    back = centers.mean(0) - target
    back[2] = 0.0
    dist = float(np.linalg.norm(back))
    if dist < 1e-9:  # cameras all round the subject: look from one side
        back, dist = np.array([0.0, -1.0, 0.0]), float(np.linalg.norm(centers - target, axis=1).mean())
    eye = target + back / np.linalg.norm(back) * 1.7 * dist + np.array([0.0, 0.0, 0.35 * dist])
    return eye.tolist(), target.tolist()


def log_geometry(rec, geo, images: dict[str, np.ndarray] | None = None, static: bool = True) -> None:
    """A shot's geometry the way Rerun's structure_from_motion example shows it: camera frustums with
    their images, the points coloured by cluster, the cylinder and plane proxies as meshes."""
    if rec is None:
        return
    rr = _rr()
    images = images or {}
    # Level the scene for the viewer: "world" is placed under "/" (Z up) rotated so that the
    # rig's up is +Z and its left-to-right baseline +X (a proper rotation; SfM's frame is arbitrary).
    rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world", rr.Transform3D(mat3x3=level_from_world(geo), relation=rr.TransformRelation.ParentFromChild),
            static=True)
    depth = frustum_depth(geo)
    for name, cam in geo.cameras.items():
        img = images.get(name)
        if img is not None and max(img.shape[:2]) > 640:
            import cv2

            s = 640 / max(img.shape[:2])
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
            cam = cam.scaled(img.shape[1] / cam.image_size_wh[0], img.shape[0] / cam.image_size_wh[1])
        log_camera(rec, cam, img, path=f"world/cams/{name}", static=static, image_plane_distance=depth)
    if len(geo.points):
        cols = np.array([CLUSTER_COLORS.get(int(l), (200, 200, 200)) for l in geo.labels], np.uint8)
        rec.log("world/points", rr.Points3D(geo.points, colors=cols, radii=rr.Radius.ui_points(2.0)), static=static)
    v, f = cylinder_mesh(geo.cylinder)
    rec.log("world/proxies/cylinder", rr.Mesh3D(vertex_positions=v, triangle_indices=f,
                                                 vertex_colors=np.tile([255, 80, 40], (len(v), 1)).astype(np.uint8)),
            static=static)
    centers = np.array([c.center for c in geo.cameras.values()])
    half = 1.5 * max(np.linalg.norm(centers - centers.mean(0), axis=1).max(), geo.cylinder.half_height)
    v, f = plane_mesh(geo.plane, geo.cylinder.center, half)
    rec.log("world/proxies/plane", rr.Mesh3D(vertex_positions=v, triangle_indices=f,
                                              vertex_colors=np.tile([60, 140, 255], (4, 1)).astype(np.uint8)),
            static=static)
    for name, pl in geo.planes.items():
        v, f = plane_mesh(pl, geo.cameras[name].center + geo.cameras[name].R[2] * 1.0, half / 2)
        rec.log(f"world/proxies/planes/{name}", rr.Mesh3D(vertex_positions=v, triangle_indices=f), static=static)


# --- render ---

def log_depth(rec, cam, depth_u16: np.ndarray, unit_m: float, static: bool = True) -> None:
    """A camera's depth map as ``world/cams/<cam>/depth`` (``rr.DepthImage``, meter = 1 / unit),
    at the size ``log_geometry`` gave that camera's pinhole (640 px on the long side at most)."""
    if rec is None:
        return
    rr = _rr()
    d = depth_u16
    if max(d.shape[:2]) > 640:
        import cv2

        s = 640 / max(d.shape[:2])
        d = cv2.resize(d, (round(d.shape[1] * s), round(d.shape[0] * s)), interpolation=cv2.INTER_NEAREST)
    rec.log(f"world/cams/{cam}/depth", rr.DepthImage(d, meter=1.0 / float(unit_m)), static=static)


def log_points(rec, path: str, points: np.ndarray, colors: np.ndarray | None = None, static: bool = True) -> None:
    """A point cloud (world units) at ``path``, e.g. ``world/points/subject``."""
    if rec is None:
        return
    rr = _rr()
    rec.log(path, rr.Points3D(points, colors=colors, radii=rr.Radius.ui_points(1.5)), static=static)


def log_virtual_path(rec, path, every: int = 1, real_images: dict[str, np.ndarray] | None = None,
                     image_plane_distance: float = 0.15) -> None:
    """The virtual cameras as frustums ``world/virtual/<k>`` (static), optionally the real images."""
    if rec is None:
        return
    for k in range(0, len(path.cameras), max(1, int(every))):
        log_camera(rec, path.cameras[k], path=f"world/virtual/{k}", static=True, image_plane_distance=image_plane_distance)
    if real_images:
        for cam, img in real_images.items():
            log_image(rec, f"world/cams/{cam}/image", img, static=True)


def log_render_frame(rec, k: int, frame: np.ndarray, cam=None, image_plane_distance: float = 0.3) -> None:
    """Rendered frame ``k`` as ``render/frame`` on the ``frame`` timeline (and the moving camera)."""
    if rec is None:
        return
    set_frame(rec, k)
    log_image(rec, "render/frame", frame)
    if cam is not None:
        log_camera(rec, cam, path="world/virtual/current", static=False, image_plane_distance=image_plane_distance)
