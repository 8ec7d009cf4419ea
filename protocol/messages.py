"""Message types of the rig, one dataclass each (DESIGN.md wire contract).

Every field documents its unit and special values. Times are nanoseconds; ``*_host_ns``
and unsuffixed absolute times such as ``capture_at_ns`` are on the host's clock (the rig's
reference), ``*_local_ns`` on the sender's own clock.

``encode(msg)`` gives msgpack bytes with ``v`` (schema version) and ``type``;
``decode(payload, expected)`` validates every field and raises ``ProtocolError`` only.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field

import numpy as np

from protocol.codec import pack, unpack
from protocol.constants import (
    CLIP_AFTER_S,
    CLIP_BEFORE_S,
    MAX_CLIP_CHUNK_BYTES,
    MAX_CLIP_CHUNKS,
    MAX_CLIP_FRAMES,
    MAX_CLIP_WINDOW_NS,
    MAX_DEPTH_BYTES,
    MAX_FRAME_BYTES,
    MAX_GEOMETRY_BYTES,
    MAX_IMAGE_SIDE_PX,
    MAX_MESSAGE_BYTES,
    MAX_TEXTURE_BYTES,
    SCHEMA_VERSION,
)
from protocol.errors import ProtocolError
from protocol.ids import check_id

_REGISTRY: dict[str, type] = {}
_ID_FIELDS = {"shot", "cam", "node", "worker", "requester"}


def message(type_name: str, max_bytes: int = MAX_MESSAGE_BYTES):
    """Register a dataclass as a message type with its wire name and size limit."""

    def wrap(cls):
        cls = dataclass(cls)
        cls.TYPE = type_name
        cls.MAX_BYTES = max_bytes
        _REGISTRY[type_name] = cls
        return cls

    return wrap


# --- clock ---------------------------------------------------------------------------

@message("clock_request")
class ClockRequest:
    seq: int            # the client's exchange counter
    t0_ns: int          # client clock when the request left


@message("clock_reply")
class ClockReply:
    seq: int            # echoed
    t0_ns: int          # echoed, client clock
    t1_ns: int          # host clock when the request arrived
    t2_ns: int          # host clock when the reply left


@message("clock_report")
class ClockReport:
    cam: str
    host_from_local_ns: int         # host = local + this
    uncertainty_ns: int             # 1-sigma of the offset
    asymmetry_bound_ns: int         # half the smallest round trip
    delay_ns: int                   # typical one-way delay
    max_delay_ns: int               # high quantile of one-way delays (the trigger plans with it)
    drift_ppm: float                # d(host_from_local)/d(local), ppm
    samples: int
    lost: int = 0                   # exchanges that timed out since start
    steps: int = 0                  # clock steps detected since start
    local_ns: int = 0               # camera clock when reported


# --- commands ------------------------------------------------------------------------

@message("shoot_request")
class ShootRequest:
    requester: str                          # node id of the asker
    request_id: str                         # the asker's token, echoed in the shot's status
    settings: dict = field(default_factory=dict)   # optional overrides (e.g. {"allowance_ms": 150})


@message("shoot")
class Shoot:
    shot: str                               # shot id
    capture_at_ns: int                      # host clock: the instant every camera captures
    deadline_ns: int                        # host clock: frames later than this are reported missing
    expected: list[str] = field(default_factory=list)   # camera ids the host waits for
    settings: dict = field(default_factory=dict)        # jpeg_quality, max_width, ...
    request_id: str = ""                    # the ShootRequest that caused it ("" = host's own schedule)


# --- frames --------------------------------------------------------------------------

@message("frame", MAX_FRAME_BYTES)
class Frame:
    shot: str
    cam: str
    jpeg: bytes                             # the photo, JPEG
    image_size_wh: list[int]                # pixels
    focal_px_guess: float                   # focal length guess in pixels, 0 = unknown
    capture_at_ns: int                      # host clock: the scheduled instant
    frame_host_ns: int                      # host clock: when this frame was exposed, by the camera's estimate
    residual_ns: int                        # frame_host_ns - capture_at_ns
    host_from_local_ns: int                 # the camera's offset estimate: host = local + offset
    offset_uncertainty_ns: int              # 1-sigma of that estimate, 0 = unknown
    wake_late_ns: int = 0                   # how late the camera process woke for the instant (machine load)
    capture_mode: str = "still"             # "still" or "stream"
    source: str = ""                        # the camera's source spec (for the record)
    attempt: int = 1                        # 1 = first send, >1 = resend after no ack
    extra: dict = field(default_factory=dict)   # source-specific evidence (sim: sensor phase, etc.)


@message("frame_ack")
class FrameAck:
    shot: str
    cam: str
    stored: bool                            # True: on disk at the host; the camera may drop it
    reason: str = ""                        # why not stored ("" when stored)
    retry: bool = False                     # not stored for now (disk full, host fault): send it again


@message("shot_ready")
class ShotReady:
    shot: str
    shot_dir: str                           # absolute path on the host (same-machine workers read it)
    delivered: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    capture_at_ns: int = 0


# --- work ----------------------------------------------------------------------------

@message("texture_job")
class TextureJob:
    shot: str
    cam: str
    worker: str                             # the worker it is assigned to
    shot_dir: str                           # absolute path on the host
    attempt: int = 1                        # >1: reassigned after a worker left


@message("geometry", MAX_GEOMETRY_BYTES)
class GeometryMsg:
    shot: str
    node: str
    geometry: dict                          # viewsynth.scene.ShotGeometry.to_dict()
    points: np.ndarray                      # (N, 3) float32 world points
    colors: np.ndarray                      # (N, 3) uint8 RGB
    labels: np.ndarray                      # (N,) int8, 1 = foreground


@message("texture", MAX_TEXTURE_BYTES)
class TextureMsg:
    shot: str
    cam: str
    node: str
    fg_png: bytes                           # RGBA PNG: foreground texture with alpha matte
    bg_jpg: bytes                           # inpainted background, JPEG
    mask_png: bytes                         # soft mask 0..255, PNG
    segmenter: str = ""
    seconds: dict = field(default_factory=dict)   # {"segmentation": s, "inpainting": s}


@message("depth", MAX_DEPTH_BYTES)
class Depth:
    """One camera's subject depth (``pipeline.depth``), renderer -> host: the three files of
    ``depth/<cam>`` as the stage wrote them, so the host's store serves them (docs/depth.md)."""

    shot: str
    cam: str
    node: str                               # the renderer that computed it
    depth_png: bytes                        # ``depth/<cam>.png``: (H, W) uint16 grey PNG, metres = value x depth_unit_m, 0 = none
    conf_png: bytes                         # ``depth/<cam>_conf.png``: (H, W) uint8 grey PNG, confidence 0..1 x meta["conf_scale"]
    depth_unit_m: float                     # metres (world units) per depth unit, > 0; = meta["depth_unit_m"]
    meta: dict = field(default_factory=dict)   # ``depth/<cam>.json``: depth_unit_m, conf_scale, size_wh (px), source, k, ...


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_header(data: bytes) -> tuple[int, int, int, int]:
    """``(width_px, height_px, bit_depth, colour_type)`` of a PNG's IHDR (colour type 0 = grey);
    ProtocolError when ``data`` does not start as a PNG."""
    if len(data) < 26 or data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise ProtocolError("not a PNG (no signature and IHDR chunk)")
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big"), data[24], data[25]


def _check_depth(msg: Depth) -> None:
    if not 0.0 < msg.depth_unit_m < float("inf"):
        raise ProtocolError(f"depth.depth_unit_m {msg.depth_unit_m:g} must be a positive number of metres")
    try:  # the host writes it as depth/<cam>.json
        json.dumps(msg.meta)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"depth.meta is not JSON: {exc}") from None
    if msg.meta.get("depth_unit_m") != msg.depth_unit_m:
        raise ProtocolError(f"depth.meta's depth_unit_m {msg.meta.get('depth_unit_m')!r} is not depth_unit_m "
                            f"{msg.depth_unit_m:g}")
    sizes = []
    for name, data, bits in (("depth_png", msg.depth_png, 16), ("conf_png", msg.conf_png, 8)):
        try:
            w, h, bit_depth, colour_type = png_header(data)
        except ProtocolError as exc:
            raise ProtocolError(f"depth.{name}: {exc}") from None
        if (bit_depth, colour_type) != (bits, 0):
            raise ProtocolError(f"depth.{name} must be a {bits}-bit grey PNG, got bit depth {bit_depth}, "
                                f"colour type {colour_type}")
        if not (0 < w <= MAX_IMAGE_SIDE_PX and 0 < h <= MAX_IMAGE_SIDE_PX):
            raise ProtocolError(f"depth.{name} of {w}x{h} px is outside 1..{MAX_IMAGE_SIDE_PX} px a side")
        sizes.append([w, h])
    if sizes[0] != sizes[1] or ("size_wh" in msg.meta and msg.meta["size_wh"] != sizes[0]):
        raise ProtocolError(f"depth: depth {sizes[0]} px, confidence {sizes[1]} px and meta size_wh "
                            f"{msg.meta.get('size_wh')!r} differ")


@message("result")
class Result:
    shot: str
    node: str
    video_path: str                         # on the renderer's machine
    frame_count: int
    stages_s: dict = field(default_factory=dict)
    ok: bool = True
    error: str = ""


@message("status")
class Status:
    shot: str
    node: str
    stage: str                              # capture, geometry, texture, render, ...
    done: int = 0
    total: int = 0
    message: str = ""
    error: bool = False


@message("preview")
class Preview:
    cam: str
    jpeg: bytes                             # a small thumbnail for aiming
    local_ns: int = 0


# --- clips (--capture clip, docs/clips.md) -------------------------------------------------
#
# Around the trigger a camera keeps the frames of its stream in a window and sends them as
# JPEG in chunks on ``shot/<s>/clip/<cam>``; the host acks each chunk on ``shot/<s>/clip-ack/<cam>``
# (an un-acked chunk is sent again, as frames are). ``frame`` messages still carry stills.

CAPTURE_MODES = ("still", "stream", "clip")


@message("clip_chunk", MAX_CLIP_CHUNK_BYTES)
class ClipChunk:
    shot: str
    cam: str
    capture_at_ns: int                      # host clock: the shot's instant (the trigger)
    window_start_ns: int                    # host clock: capture_at_ns - the before-window
    window_end_ns: int                      # host clock: capture_at_ns + the after-window
    chunk: int                              # this chunk's index, 0..n_chunks-1
    n_chunks: int                           # chunks of the whole clip
    n_frames: int                           # frames of the whole clip
    first_index: int                        # the clip index (camera's order) of this chunk's first frame
    jpegs: list[bytes]                      # the frames, JPEG
    frame_host_ns: list[int]                # host clock per frame: its exposure, by the camera's estimate
    uncertainty_ns: list[int]               # 1-sigma of each frame's host time (the clock estimate's)
    image_size_wh: list[int]                # pixels, every frame
    focal_px_guess: float = 0.0             # focal length guess in pixels, 0 = unknown
    host_from_local_ns: int = 0             # the camera's offset estimate when the clip was cut
    extra: list[dict] = field(default_factory=list)   # per frame source evidence (sim: true_exposure_ns), or empty
    clip_extra: dict = field(default_factory=dict)    # the clip's evidence: source, frame period, settings
    attempt: int = 1                        # 1 = first send, >1 = resend after no ack


@message("clip_ack")
class ClipAck:
    shot: str
    cam: str
    chunk: int                              # the chunk answered
    stored: bool                            # True: held by the host; the camera may drop it
    reason: str = ""                        # why not ("" when stored)
    retry: bool = False                     # not stored for now: send it again
    complete: bool = False                  # the host holds the whole clip (the camera may drop every chunk)


def _check_clip(msg: ClipChunk) -> None:
    n = len(msg.jpegs)
    if not 1 <= n <= MAX_CLIP_FRAMES:
        raise ProtocolError(f"clip_chunk carries {n} frames, outside 1..{MAX_CLIP_FRAMES}")
    if len(msg.frame_host_ns) != n or len(msg.uncertainty_ns) != n or (msg.extra and len(msg.extra) != n):
        raise ProtocolError(f"clip_chunk: {n} frames but {len(msg.frame_host_ns)} times, "
                            f"{len(msg.uncertainty_ns)} uncertainties, {len(msg.extra)} extras")
    if not 1 <= msg.n_chunks <= MAX_CLIP_CHUNKS or not 0 <= msg.chunk < msg.n_chunks:
        raise ProtocolError(f"clip_chunk {msg.chunk} of {msg.n_chunks}: outside 0..n_chunks-1 or over {MAX_CLIP_CHUNKS}")
    if not 1 <= msg.n_frames <= MAX_CLIP_FRAMES or not 0 <= msg.first_index <= msg.n_frames - n:
        raise ProtocolError(f"clip_chunk frames {msg.first_index}..{msg.first_index + n - 1} do not fit a clip of "
                            f"{msg.n_frames} (at most {MAX_CLIP_FRAMES})")
    if not msg.window_start_ns <= msg.capture_at_ns <= msg.window_end_ns \
            or msg.window_end_ns - msg.window_start_ns > MAX_CLIP_WINDOW_NS:
        raise ProtocolError("clip_chunk window must hold capture_at_ns and span at most "
                            f"{MAX_CLIP_WINDOW_NS / 1e9:g} s")
    if any(u < 0 for u in msg.uncertainty_ns) or not all(msg.jpegs):
        raise ProtocolError("clip_chunk: an empty JPEG or a negative uncertainty")
    if len(msg.image_size_wh) != 2 or not all(0 < v <= MAX_IMAGE_SIDE_PX for v in msg.image_size_wh):
        raise ProtocolError(f"clip_chunk.image_size_wh {msg.image_size_wh} must be two sizes in 1..{MAX_IMAGE_SIDE_PX} px")


# --- operator console: previews, camera settings, re-renders, the store's listing ----------
#
# The console (``freezeframe web``'s ``/console``, docs/web.md) is an operator: it leases
# thumbnails from every camera while it is open, locks exposure and white balance, asks for
# shots and re-renders, and lists the host's store.

SETTINGS_MODES = ("lock", "unlock", "report")
SETTINGS_FIELDS = ("exposure_us", "iso", "wb_kelvin")   # the lockable fields, units in CameraSettings
MAX_PREVIEW_LEASE_MS = 60_000                # a lease longer than this is refused (a console that went away stops them)
MAX_LISTED_SHOTS = 100                       # a store listing names at most this many shots
RENDER_EASINGS = ("none", "smoothstep", "sine")
RENDER_DURATION_RANGE_S = (0.5, 20.0)
RENDER_SPEED_RANGE = (0.25, 4.0)


@message("preview_request")
class PreviewRequest:
    requester: str                          # node id of the asker (the console's gateway)
    lease_ms: int                           # ms from receipt: send thumbnails until then; 0 = stop now
    interval_ms: int = 1000                 # ms between thumbnails
    max_width_px: int = 240                 # thumbnail width, px


@message("camera_settings")
class CameraSettings:
    requester: str
    request_id: str                         # an id, echoed in every camera's answer
    mode: str                               # lock | unlock (back to auto) | report (answer the values in use, change nothing)
    cams: list[str] = field(default_factory=list)   # the cameras it is for; empty = every camera
    exposure_us: float = 0.0                # exposure time, microseconds; 0 = not locked
    iso: float = 0.0                        # sensor gain as ISO (100 = unity gain); 0 = not locked
    wb_kelvin: float = 0.0                  # white balance, colour temperature in kelvin; 0 = not locked


@message("camera_settings_reply")
class CameraSettingsReply:
    cam: str
    request_id: str                         # the CameraSettings answered
    mode: str
    locked: bool                            # the camera holds locked values now (kept until an unlock)
    applied: dict = field(default_factory=dict)       # field -> value applied (SETTINGS_FIELDS, their units)
    unsupported: dict = field(default_factory=dict)   # field -> why it could not be applied (text)
    current: dict = field(default_factory=dict)       # field -> the value in use now (auto or locked), where known


@message("render_request")
class RenderRequest:
    requester: str
    request_id: str                         # an id; the re-render goes to renders/<request_id>/ of the shot
    shot: str
    duration_s: float = 4.0                 # the path's length: duration_s * 30 virtual cameras
    speed: float = 1.0                      # playback speed: the video runs at 30 * speed fps
    easing: str = "none"                    # RENDER_EASINGS
    gif: bool = True                        # also an animated GIF
    webp: bool = True                       # also an animated WebP
    boomerang: bool = False                 # also the forth-and-back variant of each
    at_s: float | None = None               # clip shots: frozen at this instant, s from the trigger (at/<T>/, docs/clips.md)


@message("store_list_request")
class StoreListRequest:
    requester: str
    limit: int = 20                         # newest shots wanted, 1..MAX_LISTED_SHOTS


@message("store_listing")
class StoreListing:
    node: str                               # the host that answered
    shots: list[dict] = field(default_factory=list)   # newest first: {shot, status, triggered_ns (host clock),
                                            #   delivered, missing, files (store relpaths), report}
    total: int = 0                          # shots stored (may exceed len(shots))


# --- web camera (browser <-> gateway) ------------------------------------------------
#
# A phone's browser is a camera through the web gateway (``freezeframe web``, docs/web.md).
# These messages travel as JSON text over the gateway's WebSocket (``encode_json`` /
# ``decode_json``: the same ``v``/``type`` and validation as every message); the photo itself
# travels as binary WebSocket messages after a ``web_upload_begin``. Times are integer
# MICROseconds (``*_us``): a JavaScript number holds integers exactly only up to 2**53, which
# nanoseconds since 1970 exceed and microseconds do not. ``*_local_us`` are on the browser's clock
# (``performance.timeOrigin + performance.now()``), unsuffixed absolute times such as
# ``capture_at_us`` on the host's. ``host_from_local_us``: host = browser local + this.

WEB_PROTOCOL_VERSION = 1                     # the page's protocol; a page of another version is refused
WEB_UPLOAD_CHUNK_BYTES = 256 * 1024          # the page sends the photo in binary messages of at most this
WEB_MAX_UPLOAD_BYTES = MAX_FRAME_BYTES - 256 * 1024   # room left for the Frame's other fields
WEB_CAPTURE_MODES = ("auto", "still", "stream", "clip")
WEB_MAX_CLIP_BYTES = 64 * 1024 * 1024        # a page's clip upload (and the ring of frames it keeps) at most this
WEB_STAMP_SOURCES = ("captureTime", "expectedDisplayTime", "performance.now")   # how a clip frame was stamped
WEB_UPLOAD_STATES = ("go", "received", "stored", "refused")


@message("web_hello")
class WebHello:
    page_version: int                       # WEB_PROTOCOL_VERSION of the page's app.js
    resume_cam: str = ""                    # the camera id this page had before a reconnect ("" = new)
    token: str = ""                         # the secret the gateway gave with that id ("" = new)
    pending: list[str] = field(default_factory=list)   # shots whose photo the page holds, not yet stored
    user_agent: str = ""
    caps: dict = field(default_factory=dict)           # {"image_capture": bool, "video_frame_callback": bool}


@message("web_welcome")
class WebWelcome:
    cam: str                                # this page's camera id, web-<n>
    token: str                              # present it with resume_cam after a reconnect
    gateway: str                            # the gateway's node id
    rig: str
    ideal_size_wh: list[int]                # pixels: the resolution the rig asks the camera for
    capture: str = "auto"                   # auto (still where ImageCapture exists), still, stream
    jpeg_quality: int = 92                  # 1..100
    max_width: int = 0                      # downscale wider photos to this (0 = never)
    chunk_bytes: int = WEB_UPLOAD_CHUNK_BYTES
    max_upload_bytes: int = WEB_MAX_UPLOAD_BYTES
    max_clip_bytes: int = WEB_MAX_CLIP_BYTES   # a clip upload at most this (the page bounds its ring of frames by it)


@message("web_rig")
class WebRig:
    up: bool                                # the host is reachable and the gateway's clock is synced to it
    message: str = ""                       # what the page shows ("waiting for the rig's host", ...)


@message("web_camera")
class WebCamera:
    ok: bool                                # the page has a camera stream
    size_wh: list[int] = field(default_factory=list)   # pixels of that stream (empty when not ok)
    label: str = ""                         # the camera's label
    error: str = ""                         # why not (NotAllowedError: ..., no camera, ...)


@message("web_burst")
class WebBurst:
    count: int                              # clock exchanges to run now
    gap_ms: float                           # ms between them


@message("web_clock_request")
class WebClockRequest:
    seq: int                                # the page's exchange counter
    t0_local_us: int                        # browser clock when the request left


@message("web_clock_reply")
class WebClockReply:
    seq: int                                # echoed
    t0_local_us: int                        # echoed, browser clock
    t1_us: int                              # host clock (the gateway's estimate) when the request arrived
    t2_us: int                              # host clock (the gateway's estimate) when the reply left


@message("web_clock_done")
class WebClockDone:
    seq: int
    t3_local_us: int                        # browser clock when the reply arrived
    burst_end: bool = False                 # the last exchange of a burst


@message("web_sync")
class WebSync:
    host_from_local_us: int                 # host = browser local + this
    uncertainty_us: float                   # 1-sigma, browser-to-gateway and gateway-to-host combined
    delay_us: float                         # typical one-way delay host -> browser
    samples: int                            # exchanges in the browser's window
    lost: int = 0                           # exchanges the page reported lost


@message("web_shoot")
class WebShoot:
    shot: str
    capture_at_us: int                      # host clock: the instant
    deadline_us: int                        # host clock: later frames are missing
    host_from_local_us: int                 # the offset to apply at the instant (drift included)
    capture: str = "auto"                   # auto, still, stream or clip for this shot
    jpeg_quality: int = 92
    max_width: int = 0                      # 0 = keep the size
    clip_before_s: float = CLIP_BEFORE_S    # clip: the window is capture_at - before .. capture_at + after
    clip_after_s: float = CLIP_AFTER_S


@message("web_upload_begin")
class WebUploadBegin:
    shot: str
    size_bytes: int                         # the JPEG's length; the binary messages that follow add up to it
    image_size_wh: list[int]                # pixels of the JPEG
    capture_mode: str                       # "still" (ImageCapture.takePhoto) or "stream" (a video frame)
    capture_at_us: int                      # host clock: the instant it was asked for
    frame_local_us: int                     # browser clock: the exposure (still: when takePhoto was called;
                                            #   stream: the chosen frame's captureTime)
    target_local_us: int                    # browser clock: when the page aimed to capture
    wake_late_us: int = 0                   # how late the page woke for the instant
    host_from_local_us: int = 0             # the offset the page applied
    attempt: int = 1                        # >1: sent again after a reconnect or a refusal
    evidence: dict = field(default_factory=dict)   # the page's raw timing (frame times, takePhoto window, ...)


@message("web_clip_begin")
class WebClipBegin:
    """A clip (``capture: clip``): the frames of the window, JPEG, as binary messages after this one."""

    shot: str
    size_bytes: int                         # the JPEGs' total length; the binary messages that follow add up to it
    image_size_wh: list[int]                # pixels of every frame
    capture_at_us: int                      # host clock: the shot's instant
    host_from_local_us: int                 # the offset the page applied to place the window
    clip_before_s: float                    # the window the page cut: capture_at - before .. capture_at + after
    clip_after_s: float
    frame_local_us: list[int]               # browser clock per frame: its stamp (stamp_source says which)
    frame_bytes: list[int]                  # per frame: its JPEG's length, in order (the binary messages concatenate them)
    stamp_source: list[str]                 # per frame: one of WEB_STAMP_SOURCES (captureTime and expectedDisplayTime
                                            #   from requestVideoFrameCallback; performance.now: the grab, no callback)
    stamp_uncertainty_us: list[int]         # per frame: 1-sigma of the stamp itself, on top of the clock's (0: captureTime)
    presented_frames: list[int] = field(default_factory=list)   # per frame: the callback's presentedFrames (or the
                                            #   grab's count without it); empty = not known
    attempt: int = 1                        # >1: sent again after a reconnect
    evidence: dict = field(default_factory=dict)   # the ring's record (frames skipped, evicted, encode times, ...)


@message("web_upload_state")
class WebUploadState:
    shot: str
    state: str                              # go | received (at the gateway) | stored (at the host) | refused
    message: str = ""
    received_bytes: int = 0


@message("web_result")
class WebResult:
    shot: str
    video_url: str                          # path on the gateway, e.g. /results/<shot>.mp4
    frame_count: int = 0


@message("web_page_event")
class WebPageEvent:
    level: str                              # info | warning | error
    code: str                               # short tag: camera-denied, no-camera, capture-failed, ...
    message: str                            # what the page showed its user


@message("web_error")
class WebError:
    code: str                               # version, bad-message, upload, ...
    message: str                            # shown to the user as is
    fatal: bool = False                     # the gateway closes the connection after it


@message("web_preview_request")
class WebPreviewRequest:
    lease_ms: int                           # send thumbnails for this long from now; 0 = stop
    interval_ms: int = 1000                 # ms between thumbnails
    max_width_px: int = 240


@message("web_preview_begin")
class WebPreviewBegin:
    size_bytes: int                         # the thumbnail JPEG's length: the next binary message
    image_size_wh: list[int]                # pixels


@message("web_camera_settings")
class WebCameraSettings:
    request_id: str                         # the rig's CameraSettings.request_id
    mode: str                               # lock | unlock | report
    exposure_us: float = 0.0                # 0 = not locked (units as in CameraSettings)
    iso: float = 0.0
    wb_kelvin: float = 0.0


@message("web_settings_reply")
class WebSettingsReply:
    request_id: str
    mode: str
    locked: bool
    applied: dict = field(default_factory=dict)
    unsupported: dict = field(default_factory=dict)
    current: dict = field(default_factory=dict)


# --- the operator console (console page <-> gateway, JSON over /console/ws) ---------------

CONSOLE_PROTOCOL_VERSION = 1
NOTICE_LEVELS = ("info", "warning", "error")


@message("console_hello")
class ConsoleHello:
    page_version: int                       # CONSOLE_PROTOCOL_VERSION of console.js
    token: str = ""                         # a session token of an earlier login ("" = none)


@message("console_login")
class ConsoleLogin:
    password: str                           # the operator's password (security init's users.txt)


@message("console_welcome")
class ConsoleWelcome:
    rig: str
    auth_needed: bool                       # the rig runs with security: the operator's password is asked
    authed: bool                            # this connection may use the console
    token: str = ""                         # for the thumbnail and download URLs (``?t=``) and a reload
    message: str = ""


@message("console_state")
class ConsoleState:
    rig_up: bool                            # the console's operator session reaches the host
    message: str
    cameras: list[dict] = field(default_factory=list)   # one tile each, in sweep order (docs/web.md)
    shot: dict = field(default_factory=dict)            # the shot in progress or the last one: stages, missing, video


@message("console_lock")
class ConsoleLock:
    mode: str                               # lock | unlock
    reference: str = ""                     # the camera whose values everyone takes ("" = the first in the sweep)


@message("console_shoot")
class ConsoleShoot:
    countdown_s: float = 3.0                # seconds the page counted down (recorded; the gateway asks at once)


@message("console_render")
class ConsoleRender:
    shot: str
    duration_s: float = 4.0
    speed: float = 1.0
    easing: str = "none"
    gif: bool = True
    webp: bool = True
    boomerang: bool = False
    at_s: float | None = None               # clip shots: render at this instant (the scrubber)


@message("console_gallery")
class ConsoleGallery:
    limit: int = 20


@message("console_gallery_list")
class ConsoleGalleryList:
    shots: list[dict] = field(default_factory=list)     # the store listing's entries with download URLs


@message("console_notice")
class ConsoleNotice:
    level: str                              # NOTICE_LEVELS
    message: str                            # shown on the page as is


CONSOLE_PAGE_MESSAGES = (ConsoleHello, ConsoleLogin, ConsoleLock, ConsoleShoot, ConsoleRender, ConsoleGallery)
CONSOLE_GATEWAY_MESSAGES = (ConsoleWelcome, ConsoleState, ConsoleGalleryList, ConsoleNotice)


WEB_PAGE_MESSAGES = (WebHello, WebCamera, WebClockRequest, WebClockDone, WebUploadBegin, WebPageEvent,
                     WebPreviewBegin, WebSettingsReply, WebClipBegin)
WEB_GATEWAY_MESSAGES = (WebWelcome, WebRig, WebBurst, WebClockReply, WebSync, WebShoot, WebUploadState, WebResult,
                        WebError, WebPreviewRequest, WebCameraSettings)
JSON_MESSAGES = WEB_PAGE_MESSAGES + WEB_GATEWAY_MESSAGES + CONSOLE_PAGE_MESSAGES + CONSOLE_GATEWAY_MESSAGES


def _check_web(msg) -> None:
    """Semantic checks of the web messages (decode() has checked the field types and ids)."""
    if isinstance(msg, (WebUploadBegin,)):
        if len(msg.image_size_wh) != 2 or not all(0 < v <= MAX_IMAGE_SIDE_PX for v in msg.image_size_wh):
            raise ProtocolError(f"web_upload_begin.image_size_wh {msg.image_size_wh} must be two sizes in "
                                f"1..{MAX_IMAGE_SIDE_PX} px")
        if msg.capture_mode not in ("still", "stream"):
            raise ProtocolError(f"web_upload_begin.capture_mode {msg.capture_mode!r} is not still or stream")
        if msg.size_bytes <= 0:
            raise ProtocolError("web_upload_begin.size_bytes must be positive")
    if isinstance(msg, WebClipBegin):
        _check_web_clip(msg)
    if isinstance(msg, (WebWelcome, WebShoot)) and msg.capture not in WEB_CAPTURE_MODES:
        raise ProtocolError(f"{msg.TYPE}.capture {msg.capture!r} is not one of {WEB_CAPTURE_MODES}")
    if isinstance(msg, WebUploadState) and msg.state not in WEB_UPLOAD_STATES:
        raise ProtocolError(f"web_upload_state.state {msg.state!r} is not one of {WEB_UPLOAD_STATES}")
    if isinstance(msg, WebHello):
        if msg.resume_cam:
            check_id(msg.resume_cam, "web_hello.resume_cam")
        for shot in msg.pending:
            check_id(shot, "web_hello pending shot id")
    if isinstance(msg, WebPageEvent) and msg.level not in ("info", "warning", "error"):
        raise ProtocolError(f"web_page_event.level {msg.level!r} is not info, warning or error")
    if isinstance(msg, WebPreviewBegin):
        if len(msg.image_size_wh) != 2 or not all(0 < v <= 1024 for v in msg.image_size_wh):
            raise ProtocolError(f"web_preview_begin.image_size_wh {msg.image_size_wh} must be two sizes in 1..1024 px")
        if not 0 < msg.size_bytes <= WEB_UPLOAD_CHUNK_BYTES:
            raise ProtocolError(f"web_preview_begin.size_bytes must be 1..{WEB_UPLOAD_CHUNK_BYTES}")
    if isinstance(msg, ConsoleNotice) and msg.level not in NOTICE_LEVELS:
        raise ProtocolError(f"console_notice.level {msg.level!r} is not one of {NOTICE_LEVELS}")
    if isinstance(msg, ConsoleLock):
        if msg.mode not in ("lock", "unlock"):
            raise ProtocolError(f"console_lock.mode {msg.mode!r} is not lock or unlock")
        if msg.reference:
            check_id(msg.reference, "console_lock.reference")
    if isinstance(msg, ConsoleRender):
        _check_render_options("console_render", msg.duration_s, msg.speed, msg.easing)
    if isinstance(msg, (WebCameraSettings, WebSettingsReply)):
        _check_settings(msg)


def _check_web_clip(msg: WebClipBegin) -> None:
    n = len(msg.frame_local_us)
    if not 1 <= n <= MAX_CLIP_FRAMES:
        raise ProtocolError(f"web_clip_begin carries {n} frames, outside 1..{MAX_CLIP_FRAMES}")
    lists = {"frame_bytes": msg.frame_bytes, "stamp_source": msg.stamp_source,
             "stamp_uncertainty_us": msg.stamp_uncertainty_us, "presented_frames": msg.presented_frames or [0] * n}
    for name, values in lists.items():
        if len(values) != n:
            raise ProtocolError(f"web_clip_begin: {n} frames but {len(values)} {name}")
    if any(b <= 0 for b in msg.frame_bytes) or sum(msg.frame_bytes) != msg.size_bytes:
        raise ProtocolError(f"web_clip_begin.frame_bytes must be positive and add up to size_bytes {msg.size_bytes}")
    if any(s not in WEB_STAMP_SOURCES for s in msg.stamp_source) or any(u < 0 for u in msg.stamp_uncertainty_us):
        raise ProtocolError(f"web_clip_begin: a stamp_source not in {WEB_STAMP_SOURCES} or a negative uncertainty")
    if len(msg.image_size_wh) != 2 or not all(0 < v <= MAX_IMAGE_SIDE_PX for v in msg.image_size_wh):
        raise ProtocolError(f"web_clip_begin.image_size_wh {msg.image_size_wh} must be two sizes in 1..{MAX_IMAGE_SIDE_PX} px")
    if not (msg.clip_before_s >= 0 and msg.clip_after_s >= 0
            and (msg.clip_before_s + msg.clip_after_s) * 1e9 <= MAX_CLIP_WINDOW_NS):
        raise ProtocolError(f"web_clip_begin window -{msg.clip_before_s:g} .. +{msg.clip_after_s:g} s must span at most "
                            f"{MAX_CLIP_WINDOW_NS / 1e9:g} s")


def encode_json(msg) -> str:
    """A web message as JSON text with ``v`` and ``type`` (bytes fields are not allowed)."""
    if not isinstance(msg, JSON_MESSAGES):
        raise TypeError(f"{type(msg).__name__} is not a web or console message")
    _check_web(msg)
    body = {"v": SCHEMA_VERSION, "type": msg.TYPE, **{f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}}
    text = json.dumps(body, separators=(",", ":"), allow_nan=False)
    if len(text) > msg.MAX_BYTES:
        raise ProtocolError(f"{msg.TYPE} message of {len(text)} bytes exceeds its limit of {msg.MAX_BYTES}")
    return text


def decode_json(text: str | bytes, expected: type | tuple[type, ...]):
    """Parse and validate a web message sent as JSON; raises ``ProtocolError`` only.

    The JSON map goes through ``decode`` (repacked as msgpack), so a web message is checked by
    exactly the machinery of every other message, then by the web messages' own rules.
    """
    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ProtocolError(f"web message is not UTF-8: {exc}") from None
    if not isinstance(text, str):
        raise ProtocolError(f"web message must be text, got {type(text).__name__}")
    if len(text) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"web message of {len(text)} characters exceeds the limit of {MAX_MESSAGE_BYTES}")

    def no_constants(name: str):
        raise ProtocolError(f"web message contains {name}, which JSON does not allow")

    try:
        body = json.loads(text, parse_constant=no_constants)
    except json.JSONDecodeError as exc:
        raise ProtocolError(f"web message is not JSON: {exc}") from None
    except RecursionError:
        raise ProtocolError("web message nests too deeply") from None
    if not isinstance(body, dict):
        raise ProtocolError(f"web message must be a JSON object, got {type(body).__name__}")
    msg = decode(pack(body), expected)
    _check_web(msg)
    return msg


# --- codec ---------------------------------------------------------------------------

def encode(msg) -> bytes:
    """Serialise a message dataclass to msgpack bytes with ``v`` and ``type``."""
    if type(msg).__name__ not in {c.__name__ for c in _REGISTRY.values()}:
        raise TypeError(f"{type(msg).__name__} is not a registered message")
    body = {"v": SCHEMA_VERSION, "type": msg.TYPE}
    for f in dataclasses.fields(msg):
        body[f.name] = getattr(msg, f.name)
    payload = pack(body)
    if len(payload) > msg.MAX_BYTES:
        raise ProtocolError(f"{msg.TYPE} message of {len(payload)} bytes exceeds its limit of {msg.MAX_BYTES}")
    return payload


def _check_value(name: str, value, hint, type_name: str):
    origin = typing.get_origin(hint)
    if hint is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ProtocolError(f"{type_name}.{name} must be an integer, got {type(value).__name__}")
        if not -(2**63) <= value < 2**63:
            raise ProtocolError(f"{type_name}.{name} is out of range")
    elif hint is float:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ProtocolError(f"{type_name}.{name} must be a number, got {type(value).__name__}")
        value = float(value)
        if value != value:
            raise ProtocolError(f"{type_name}.{name} is NaN")
    elif hint is bool:
        if not isinstance(value, bool):
            raise ProtocolError(f"{type_name}.{name} must be true/false, got {type(value).__name__}")
    elif hint is str:
        if not isinstance(value, str):
            raise ProtocolError(f"{type_name}.{name} must be a string, got {type(value).__name__}")
        if len(value) > 4096:
            raise ProtocolError(f"{type_name}.{name} is longer than 4096 characters")
    elif hint is bytes:
        if not isinstance(value, bytes):
            raise ProtocolError(f"{type_name}.{name} must be bytes, got {type(value).__name__}")
    elif hint is dict:
        if not isinstance(value, dict):
            raise ProtocolError(f"{type_name}.{name} must be a map, got {type(value).__name__}")
    elif hint is np.ndarray:
        if not isinstance(value, np.ndarray):
            raise ProtocolError(f"{type_name}.{name} must be an array, got {type(value).__name__}")
    elif origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, list):
            raise ProtocolError(f"{type_name}.{name} must be a list, got {type(value).__name__}")
        value = [_check_value(f"{name}[{i}]", v, item, type_name) for i, v in enumerate(value)]
    elif origin in (typing.Union, types.UnionType):
        errors = []
        for alt in typing.get_args(hint):
            if alt is type(None) and value is None:
                return None
            try:
                return _check_value(name, value, alt, type_name)
            except ProtocolError as exc:
                errors.append(str(exc))
        raise ProtocolError("; ".join(errors))
    else:  # pragma: no cover - a message definition error
        raise TypeError(f"unsupported field type {hint} for {type_name}.{name}")
    return value


def _check_render_options(type_name: str, duration_s: float, speed: float, easing: str) -> None:
    lo, hi = RENDER_DURATION_RANGE_S
    if not lo <= duration_s <= hi:
        raise ProtocolError(f"{type_name}.duration_s {duration_s:g} is outside {lo:g}..{hi:g} s")
    lo, hi = RENDER_SPEED_RANGE
    if not lo <= speed <= hi:
        raise ProtocolError(f"{type_name}.speed {speed:g} is outside {lo:g}..{hi:g}")
    if easing not in RENDER_EASINGS:
        raise ProtocolError(f"{type_name}.easing {easing!r} is not one of {RENDER_EASINGS}")


def _check_settings(msg) -> None:
    """Mode, request id and fields of the camera-settings messages."""
    if msg.mode not in SETTINGS_MODES:
        raise ProtocolError(f"{msg.TYPE}.mode {msg.mode!r} is not one of {SETTINGS_MODES}")
    check_id(msg.request_id, f"{msg.TYPE}.request_id")
    for name in SETTINGS_FIELDS:
        value = getattr(msg, name, 0.0)
        if not 0.0 <= value <= 1e7:
            raise ProtocolError(f"{msg.TYPE}.{name} {value:g} must be 0 (not locked) or positive")
    for name in ("applied", "unsupported", "current"):
        extra = set(getattr(msg, name, {})) - set(SETTINGS_FIELDS)
        if extra:
            raise ProtocolError(f"{msg.TYPE}.{name} names unknown fields {sorted(extra)}; known: {SETTINGS_FIELDS}")


def _validate_semantics(msg) -> None:
    for name in _ID_FIELDS:
        if hasattr(msg, name) and not (name == "requester" and getattr(msg, name) == ""):
            check_id(getattr(msg, name), f"{msg.TYPE}.{name}")
    if isinstance(msg, Frame):
        if len(msg.image_size_wh) != 2 or not all(0 < v <= MAX_IMAGE_SIDE_PX for v in msg.image_size_wh):
            raise ProtocolError(
                f"frame.image_size_wh {msg.image_size_wh} must be two sizes in 1..{MAX_IMAGE_SIDE_PX} px"
            )
        if not msg.jpeg:
            raise ProtocolError("frame.jpeg is empty")
        if msg.capture_mode not in CAPTURE_MODES:
            raise ProtocolError(f"frame.capture_mode {msg.capture_mode!r} is not one of {CAPTURE_MODES}")
    if isinstance(msg, ClipChunk):
        _check_clip(msg)
    if isinstance(msg, Depth):
        _check_depth(msg)
    if isinstance(msg, Shoot):
        for cam in msg.expected:
            check_id(cam, "shoot.expected camera id")
        if msg.deadline_ns < msg.capture_at_ns:
            raise ProtocolError("shoot.deadline_ns is before capture_at_ns")
    if isinstance(msg, ShotReady):
        for cam in msg.delivered + msg.missing:
            check_id(cam, "shot_ready camera id")
    if isinstance(msg, (CameraSettings, CameraSettingsReply)):
        _check_settings(msg)
        for cam in getattr(msg, "cams", []):
            check_id(cam, "camera_settings camera id")
        if len(getattr(msg, "cams", [])) > 256:
            raise ProtocolError("camera_settings names more than 256 cameras")
    if isinstance(msg, PreviewRequest):
        if not 0 <= msg.lease_ms <= MAX_PREVIEW_LEASE_MS:
            raise ProtocolError(f"preview_request.lease_ms {msg.lease_ms} is outside 0..{MAX_PREVIEW_LEASE_MS}")
        if not 100 <= msg.interval_ms <= 60_000 or not 16 <= msg.max_width_px <= 1024:
            raise ProtocolError("preview_request: interval_ms must be 100..60000 and max_width_px 16..1024")
    if isinstance(msg, RenderRequest):
        check_id(msg.request_id, "render_request.request_id")
        _check_render_options("render_request", msg.duration_s, msg.speed, msg.easing)
        if msg.at_s is not None and not abs(msg.at_s) * 1e9 <= MAX_CLIP_WINDOW_NS:
            raise ProtocolError(f"render_request.at_s {msg.at_s:g} is outside the longest clip window")
    if isinstance(msg, StoreListRequest) and not 1 <= msg.limit <= MAX_LISTED_SHOTS:
        raise ProtocolError(f"store_list_request.limit {msg.limit} is outside 1..{MAX_LISTED_SHOTS}")
    if isinstance(msg, StoreListing):
        if len(msg.shots) > MAX_LISTED_SHOTS:
            raise ProtocolError(f"store_listing names {len(msg.shots)} shots, over {MAX_LISTED_SHOTS}")
        for entry in msg.shots:
            check_id(entry.get("shot"), "store_listing shot id")
            if not isinstance(entry.get("files", []), list) or len(entry.get("files", [])) > 4096:
                raise ProtocolError("store_listing entry's files must be a list of at most 4096 paths")
    if isinstance(msg, GeometryMsg):
        if msg.points.ndim != 2 or msg.points.shape[1:] != (3,):
            raise ProtocolError(f"geometry.points must have shape (N, 3), got {msg.points.shape}")
        n = msg.points.shape[0]
        if msg.colors.shape != (n, 3) or msg.labels.shape != (n,):
            raise ProtocolError(
                f"geometry.colors {msg.colors.shape} / labels {msg.labels.shape} do not match {n} points"
            )


def decode(payload: bytes, expected: type | tuple[type, ...] | None = None):
    """Parse and validate a message.

    Args:
        payload: msgpack bytes as received.
        expected: the message class (or classes) the key carries; None accepts any.

    Raises:
        ProtocolError: anything is wrong; the message says what.
    """
    expected_types = expected if isinstance(expected, tuple) else ((expected,) if expected else ())
    limit = max((c.MAX_BYTES for c in expected_types), default=max(c.MAX_BYTES for c in _REGISTRY.values()))
    body = unpack(payload, limit)
    if not isinstance(body, dict):
        raise ProtocolError(f"message must be a map, got {type(body).__name__}")
    version = body.get("v")
    if version != SCHEMA_VERSION:
        raise ProtocolError(
            f"message schema version {version!r} is not {SCHEMA_VERSION}: the sender runs another freezeframe "
            "version; install the same version on every node"
        )
    type_name = body.get("type")
    cls = _REGISTRY.get(type_name) if isinstance(type_name, str) else None
    if cls is None:
        raise ProtocolError(f"unknown message type {type_name!r}")
    if expected_types and cls not in expected_types:
        names = ", ".join(c.TYPE for c in expected_types)
        raise ProtocolError(f"expected a {names} message, got {type_name}")
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in body:
            kwargs[f.name] = _check_value(f.name, body[f.name], hints[f.name], type_name)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ProtocolError(f"{type_name} message lacks the field {f.name!r}")
    unknown = set(body) - {f.name for f in dataclasses.fields(cls)} - {"v", "type"}
    if unknown:
        raise ProtocolError(f"{type_name} message has unknown fields {sorted(unknown)}")
    msg = cls(**kwargs)
    _validate_semantics(msg)
    return msg


def message_types() -> dict[str, type]:
    """Registered message classes by wire name."""
    return dict(_REGISTRY)
