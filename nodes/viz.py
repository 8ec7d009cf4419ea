"""Rerun logging, one module for every node (entity paths of DESIGN.md).

Every function takes the node's ``rerun.RecordingStream`` (``rec``) and does nothing when it is
None, so nodes call them unconditionally. Entity tree::

    world/cams/<cam>            Transform3D (cam_from_world) + Pinhole
    world/cams/<cam>/image      the photo      .../mask, .../background
    world/points                points coloured by cluster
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


def log_camera(rec, cam, image: np.ndarray | None = None, path: str | None = None, static: bool = True) -> None:
    """A camera frustum (cam_from_world pose, pinhole) and optionally its image."""
    if rec is None:
        return
    rr = _rr()
    path = path or f"world/cams/{cam.name}"
    # COLMAP/OpenCV poses are cam_from_world: the child (camera) from the parent (world).
    rec.log(path, rr.Transform3D(translation=cam.t, mat3x3=cam.R, relation=rr.TransformRelation.ChildFromParent), static=static)
    rec.log(path, rr.Pinhole(image_from_camera=cam.K, resolution=list(cam.image_size_wh), camera_xyz=rr.ViewCoordinates.RDF,
                             image_plane_distance=0.3), static=static)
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


def log_text(rec, path: str, text: str, level: str = "INFO") -> None:
    if rec is None:
        return
    rr = _rr()
    rec.log(path, rr.TextLog(text, level=level))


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
