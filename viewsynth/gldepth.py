"""OpenGL rendering of a virtual view from the sources' depth meshes (issue 15, "Rendering").

The algorithm of ``viewsynth.depthrender.render_depth_view``, drawn by OpenGL (moderngl over an
EGL context: Mesa's llvmpipe on a machine without a GPU, the GPU where there is one). The same
inputs (``DepthSource``), the same choice of sources (``rank_sources``, ``_roi``,
``_fills_a_hole`` of the CPU module: one place), the same ``DepthRender``.

Per shot (``GlDepthRenderer(sources)``): each source's mesh (world vertices relative to its
centroid, source pixel, confidence) and triangles are uploaded once, its photo as RGBA8 with the
alpha in A.
Per frame (``GlDepthRenderer.render``):
1. each blended source's mesh is drawn with a depth test at ``raster_scale`` of the ROI into its
   own float targets: source pixel, ULR penalty and confidence (RGBA32F), virtual depth and a hit
   flag (RG32F), all interpolated perspective-correctly (clip w = camera z);
2. the fills are chosen from the low-res rasters (``_fills_a_hole`` on where no blended layer is
   drawn, ``drawn_of`` their hits read back) and each chosen one is drawn into a layer of its own;
3. one pass over the ROI at full resolution does per pixel what ``_draw_source``, ``_blend`` and
   the fill loop do: the normalised bilinear upsampling of every layer as ``cv2.resize`` (clamped
   edges, drawn where the hit weight >= 0.5), the photo and alpha sampled as ``cv2.remap``
   (coordinates on a 1/32 px grid, border 0, colour rounded to 8 bits), the front-surface test,
   the ULR weights, the normalisation, then where the blend covered nothing the first fill layer
   drawn there, and the background; it is drawn over the ``PASS_TILE_PX`` tiles some layer
   reaches (without a background the rest of the ROI is cleared: what the pass gives there), and
   its RGB8 + coverage code (which fill took the pixel) is read back;
4. the R32F alpha is read back.
Each read-back first waits for llvmpipe with ``wait_for_gl`` (``glFinish`` through ctypes),
which releases Python's GIL: moderngl's own wait inside a read keeps it, and stalled every other
thread of the render.

The depth buffer maps the drawn source's bounding sphere onto [-1, 1] (``z_ndc = a + b / z``):
24 bits over that range are well under a micrometre at a few metres.

A GL context is current on one thread: every ``GlDepthWorker`` of a process draws on one GL
thread that keeps its context and compiled programs from shot to shot (a renderer node's next
shot skips the context's creation and the shaders' compilation, about 0.15 s).
The engine is chosen by ``choose_engine`` ("auto": GL when a context can be created, probed once
per process; ``FREEZEFRAME_GL=0`` makes the probe fail, e.g. to force the CPU path).

Convention: as ``viewsynth.depthrender`` (RGB uint8, pinhole, pixel centres at integers). The
framebuffer's row 0 is the image's row 0 (no flip anywhere: textures and read-backs share it).
"""

from __future__ import annotations

import ctypes
import logging
import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor

import cv2
import numpy as np

from viewsynth.camera import CameraModel
from viewsynth.depthrender import (ONE_LAYER_MIN_WEIGHT, RESOLUTION_PENALTY, ULR_EPS_RAD, VISIBILITY_TOLERANCE,
                                   DepthRender, DepthSource, _fills_a_hole, drawn_of, far_sources,
                                   start_frame)

log = logging.getLogger("freezeframe.gldepth")

GL_ENV = "FREEZEFRAME_GL"  # "0": no GL (the probe fails, "auto" is the CPU path)
ENGINES = ("auto", "gl", "cpu")
MAX_LAYERS = 8  # blended + filling sources per frame (the composite shader's arrays)
_BIG = 1e30  # "no surface" depth in the shaders (the CPU's inf)
PASS_TILE_PX = 16  # the pass is drawn over the tiles some layer reaches (the rest of the ROI is empty)


class GlUnavailable(RuntimeError):
    """No OpenGL context can be created here (the reason is the message)."""


def create_context():
    """A standalone OpenGL 4.3+ context over EGL (headless), current on the calling thread."""
    import moderngl

    return moderngl.create_standalone_context(backend="egl", require=430)


# GL entry points called through ctypes, which releases the GIL for a foreign call (moderngl keeps
# it through its own: docs/depth.md section 11): name -> (restype, argtypes)
_U, _I, _P = ctypes.c_uint, ctypes.c_int, ctypes.c_void_p
_GL_SIGNATURES = {
    "glFinish": (None, ()),
    "glUseProgram": (None, (_U,)), "glBindVertexArray": (None, (_U,)), "glDrawElements": (None, (_U, _I, _U, _P)),
    "glBindFramebuffer": (None, (_U, _U)), "glReadBuffer": (None, (_U,)), "glPixelStorei": (None, (_U, _I)),
    "glReadPixels": (None, (_I, _I, _I, _I, _U, _U, _P)),
}
_gl_lock = threading.Lock()
_gl_calls: dict = {}  # name -> the ctypes function, or None where libEGL does not give it


def _gl(*names: str) -> list | None:
    """The named GL entry points (resolved once per process by libEGL's ``eglGetProcAddress``,
    which dispatches to the calling thread's current context), or None if one is missing."""
    with _gl_lock:
        for name in names:
            if name not in _gl_calls:
                _gl_calls[name] = _resolve_gl(name)
        fns = [_gl_calls[n] for n in names]
    return fns if all(fns) else None


def _resolve_gl(name: str):
    restype, argtypes = _GL_SIGNATURES[name]
    try:
        egl = ctypes.CDLL("libEGL.so.1")
        egl.eglGetProcAddress.restype = ctypes.c_void_p
        egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
        address = egl.eglGetProcAddress(name.encode())
    except (OSError, AttributeError):
        return None
    return ctypes.CFUNCTYPE(restype, *argtypes)(address) if address else None


def wait_for_gl(ctx) -> None:
    """Wait for the context's queued drawing to finish without holding Python's GIL.

    moderngl keeps the GIL through its calls, and a read-back waits there for llvmpipe's threads
    to draw everything queued: the planning and render threads then wait too (py-spy: the GL
    threads held the GIL in half of its samples on Pose2Sim). ``glFinish`` through ctypes does
    that wait first, and the read then only copies. Falls back to ``ctx.finish()``."""
    fns = _gl("glFinish")
    if fns is None:
        ctx.finish()
    else:
        fns[0]()


_GL_TRIANGLES, _GL_UNSIGNED_INT = 0x0004, 0x1405


def draw_triangles(vao) -> None:
    """``vao.render(TRIANGLES)`` of an indexed vertex array with 32-bit indices, by
    ``glDrawElements`` through ctypes: llvmpipe shades and bins the vertices in the calling
    thread, without the GIL so. Falls back to moderngl's render."""
    fns = _gl("glUseProgram", "glBindVertexArray", "glDrawElements")
    if fns is None or vao.index_element_size != 4:
        vao.render(_GL_TRIANGLES)
        return
    use_program, bind_vertex_array, draw_elements = fns
    use_program(vao.program.glo)
    bind_vertex_array(vao.glo)
    draw_elements(_GL_TRIANGLES, vao.vertices, _GL_UNSIGNED_INT, None)


_GL_READ_FRAMEBUFFER, _GL_COLOR_ATTACHMENT0, _GL_PACK_ALIGNMENT = 0x8CA8, 0x8CE0, 0x0D05
_GL_FORMATS = {1: 0x1903, 2: 0x8227, 4: 0x1908}  # GL_RED, GL_RG, GL_RGBA
_GL_TYPES = {"f1": (0x1401, np.uint8), "f4": (0x1406, np.float32)}  # GL_UNSIGNED_BYTE, GL_FLOAT


def read_pixels(ctx, fbo, viewport: tuple[int, int, int, int], components: int, dtype: str,
                attachment: int) -> np.ndarray:
    """``fbo.read(viewport, components, attachment, alignment=1, dtype)`` as an (h, w, components)
    array, read by ``glReadPixels`` through ctypes: without the GIL, as ``wait_for_gl`` (llvmpipe
    detiles the framebuffer into the copy, a few ms a frame). Falls back to moderngl's read."""
    x, y, w, h = viewport
    gl_type, np_type = _GL_TYPES[dtype]
    fns = _gl("glBindFramebuffer", "glReadBuffer", "glPixelStorei", "glReadPixels")
    if fns is None:
        raw = fbo.read(viewport=viewport, components=components, dtype=dtype, attachment=attachment)
        return np.frombuffer(raw, np_type).reshape(h, w, components)
    bind, read_buffer, pixel_store, read = fns
    out = np.empty((h, w, components), np_type)
    bind(_GL_READ_FRAMEBUFFER, fbo.glo)
    read_buffer(_GL_COLOR_ATTACHMENT0 + attachment)
    pixel_store(_GL_PACK_ALIGNMENT, 1)
    read(x, y, w, h, _GL_FORMATS[components], gl_type, out.ctypes.data)
    bind(_GL_READ_FRAMEBUFFER, ctx.fbo.glo)  # moderngl's bound framebuffer reads again
    return out


_probe_lock = threading.Lock()
_probed: dict[str, tuple[bool, str]] = {}


def gl_probe() -> tuple[bool, str]:
    """(whether a GL context can be created, why / the GL renderer's name), probed once per process
    and per value of ``FREEZEFRAME_GL``."""
    env = os.environ.get(GL_ENV, "")
    with _probe_lock:
        if env not in _probed:
            _probed[env] = _probe(env)
        return _probed[env]


def _probe(env: str) -> tuple[bool, str]:
    if env == "0":
        return False, f"{GL_ENV}=0"
    try:
        import moderngl  # noqa: F401
    except ImportError as exc:
        return False, f"moderngl is not installed ({exc})"
    try:
        ctx = create_context()
    except Exception as exc:  # noqa: BLE001 - every backend failure means "no GL here"
        return False, f"no OpenGL context over EGL ({type(exc).__name__}: {exc})"
    try:
        return True, f"{ctx.info['GL_RENDERER']}, GL {ctx.version_code}"
    finally:
        ctx.release()


_logged: set[tuple[str, str]] = set()


def choose_engine(engine: str = "auto") -> tuple[str, str]:
    """The subject's drawing engine.

    Args:
        engine: ``"auto"`` (GL when a context can be created, else the CPU), ``"gl"`` or ``"cpu"``.

    Returns:
        (``"gl"`` or ``"cpu"``, why), logged once per process for each distinct answer.

    Raises:
        ValueError: an unknown engine. GlUnavailable: ``"gl"`` asked where there is no GL.
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
    if engine == "cpu":
        used, why = "cpu", "asked for"
    else:
        ok, why = gl_probe()
        if not ok and engine == "gl":
            raise GlUnavailable(f"the GL engine was asked for but {why}")
        used = "gl" if ok else "cpu"
        why = f"OpenGL: {why}" if ok else f"no OpenGL: {why}"
    if (used, why) not in _logged:
        _logged.add((used, why))
        log.info("subject drawing engine: %s (%s, engine=%s)", used, why, engine)
    return used, why


_MESH_VS = """
#version 430
uniform mat3 KR;        // K R of the virtual camera
uniform vec3 p0;        // K (R origin + t): the source's origin projected
uniform vec2 roi0;      // the ROI's corner, virtual pixels
uniform vec2 scale;     // low-res / ROI size per axis
uniform vec2 low_size;  // the layer's size, pixels
uniform vec2 depth_ab;  // z_ndc = a + b / z
uniform vec3 to_virtual;  // virtual centre - origin
uniform vec3 to_source;   // source centre - origin
uniform float res_penalty;
in vec3 in_pos;   // world point - origin
in vec2 in_px;    // source pixel
in float in_conf;
out vec4 v_attr;  // source pixel, penalty, confidence
out float v_z;
void main() {
    vec3 p = KR * in_pos + p0;
    float z = p.z;
    vec2 uv = p.xy / z - roi0;
    vec2 win = (uv + 0.5) * scale;  // pixel centres at integers at both scales (cv2.resize's)
    vec2 ndc = win / low_size * 2.0 - 1.0;
    gl_Position = vec4(ndc * z, depth_ab.x * z + depth_ab.y, z);
    vec3 tv = to_virtual - in_pos;
    vec3 ts = to_source - in_pos;
    float angle = atan(length(cross(tv, ts)), dot(tv, ts));  // accurate near 0, unlike acos
    float pen = angle + res_penalty * max(length(ts) / length(tv) - 1.0, 0.0);
    v_attr = vec4(in_px, pen, in_conf);
    v_z = z;
}
"""

_MESH_FS = """
#version 430
in vec4 v_attr;
in float v_z;
layout(location = 0) out vec4 o_attr;
layout(location = 1) out vec2 o_zhit;
void main() {
    o_attr = v_attr;
    o_zhit = vec2(v_z, 1.0);
}
"""

_QUAD_VS = """
#version 430
in vec2 in_xy;
void main() { gl_Position = vec4(in_xy, 0.0, 1.0); }
"""

# The per-pixel passes over the ROI, compiled per layer count: constant loop bounds unroll, and
# llvmpipe then indexes samplers and per-layer values statically (dynamic indexing made a pass 5x
# slower). Texture fetches are their cost (about 5 ns a pixel each on llvmpipe, and a branch saves
# none): one filtered fetch per layer's depth, attributes and photo, the hardware's bilinear
# weights standing in for cv2's.
_PASS_HEAD = f"""
#version 430
#define BIG {_BIG:.1e}
uniform vec2 low_size;
uniform vec2 scale;
uniform ivec2 roi0;
uniform sampler2D bg_tex;
uniform int has_bg;

// cv2.resize INTER_LINEAR's source position (x + 0.5) s - 0.5 for ROI pixel pix, clamped to the
// edge texels' centres (its replicated border), as a texture coordinate of the layer
vec2 low_coord(ivec2 pix, sampler2D t) {{
    vec2 low = clamp((vec2(pix) + 0.5) * scale - 0.5, vec2(0.0), low_size - 1.0) + 0.5;
    return low / vec2(textureSize(t, 0));
}}

// A layer at ROI pixel pix, as _draw_source: the layers hold attribute x hit (0 where not drawn),
// so the filtered values are the normalised upsampling's numerators and the hit weight its
// denominator; drawn where that weight >= 0.5 (elsewhere no surface, colour and alpha 0); the
// photo sampled as cv2.remap INTER_LINEAR with BORDER_CONSTANT 0, the coordinate on its 1/32 px grid
void sample_layer(ivec2 pix, sampler2D zt, sampler2D at, sampler2D ph, out float depth, out vec3 colour,
                  out float alpha, out float pen, out float conf) {{
    vec2 zh = texture(zt, low_coord(pix, zt)).xy;
    depth = BIG; colour = vec3(0.0); alpha = 0.0; pen = 0.0; conf = 0.0;
    if (zh.y >= 0.5) {{
        vec4 a = texture(at, low_coord(pix, at)) / zh.y;
        depth = zh.x / zh.y;
        vec2 m = roundEven(a.xy * 32.0) / 32.0;
        vec4 c = texture(ph, (m + 0.5) / vec2(textureSize(ph, 0)));
        colour = floor(c.rgb * 255.0 + 0.5);  // cv2.remap of uint8 rounds
        alpha = c.a;
        pen = a.z;
        conf = a.w;
    }}
}}

// the premultiplied colour over the background, rounded to 8 bits as the CPU path; A = code / 255
vec4 over_background(ivec2 pix, vec3 col, float av, float code) {{
    vec3 bg = has_bg != 0 ? floor(texelFetch(bg_tex, pix + roi0, 0).rgb * 255.0 + 0.5) : vec3(0.0);
    return vec4(clamp(floor(col + (1.0 - av) * bg + 0.5), 0.0, 255.0) / 255.0, code / 255.0);
}}
"""

# the blend (_blend) of the first NB layers (front-surface test, ULR weights, normalisation),
# then the fills (render_depth_view's loop): where the blend covered nothing, the first of the
# NL - NB fill layers drawn there. Coverage in A: 255 blended, 1 + j the j-th fill, 0 none.
_BLEND_FS = _PASS_HEAD + """
uniform sampler2D attr_tex[NL];
uniform sampler2D zhit_tex[NL];
uniform sampler2D photos[NL];
uniform float p_k;
uniform float eps;
uniform float tol;
uniform float min_w;  // a lone blended layer's weight where drawn (_blend's ONE_LAYER_MIN_WEIGHT)
layout(location = 0) out vec4 o_rgb;  // RGB8 + coverage
layout(location = 1) out float o_alpha;

void main() {
    ivec2 pix = ivec2(gl_FragCoord.xy);  // ROI pixel (row 0 = the image's row 0)
    float depth[NL]; vec3 colour[NL]; float alpha[NL]; float pen[NL]; float conf[NL];
    for (int i = 0; i < NL; ++i)
        sample_layer(pix, zhit_tex[i], attr_tex[i], photos[i], depth[i], colour[i], alpha[i], pen[i], conf[i]);
    // the front surface: the nearest that some source sees as subject
    float front = BIG;
    for (int i = 0; i < NB; ++i) if (alpha[i] >= 0.5) front = min(front, depth[i]);
    bool none = front >= BIG;
    vec3 acc_c = vec3(0.0); float acc_a = 0.0; float acc_w = 0.0;
    for (int i = 0; i < NB; ++i) {
        float p = pen[i];
        float w = max(1.0 - p / p_k, 0.0) / (p + eps) * conf[i];
        if (NB == 1) w = max(w, min_w);
        bool same = depth[i] <= front * tol && depth[i] * tol >= front;
        if (!(depth[i] < BIG && (same || none))) w = 0.0;
        acc_c += w * alpha[i] * colour[i];
        acc_a += w * alpha[i];
        acc_w += w;
    }
    float inv = acc_w > 0.0 ? 1.0 / acc_w : 0.0;
    vec3 col = acc_c * inv; float av = acc_a * inv; float taken = acc_w > 0.0 ? 255.0 : 0.0;
    for (int i = NB; i < NL; ++i) {
        if (taken == 0.0 && depth[i] < BIG) {
            col = colour[i] * alpha[i]; av = alpha[i]; taken = float(i - NB + 1);
        }
    }
    o_rgb = over_background(pix, col, av, taken);
    o_alpha = av;
}
"""

# texture units of the passes
_UNIT_BG, _UNIT_ATTR, _UNIT_ZHIT, _UNIT_PHOTO = 0, 1, 1 + MAX_LAYERS, 1 + 2 * MAX_LAYERS


def _set(prog, name: str, value) -> None:
    """A uniform's value, unless the compiler dropped it (e.g. a layer offset with one layer)."""
    u = prog.get(name, None)
    if u is not None:
        u.value = value


def _tiles_of(drawn: np.ndarray, tile_px: int = PASS_TILE_PX) -> np.ndarray:
    """(th, tw) bool: the ``tile_px`` tiles of the ROI's (h, w) ``drawn`` (where some layer is
    drawn, ``drawn_of``) that hold a drawn pixel or touch one (a pixel's margin: the engines'
    bilinear weights may put a pixel on the other side of 0.5)."""
    h, w = drawn.shape
    th, tw = -(-h // tile_px), -(-w // tile_px)
    pad = np.zeros((th * tile_px, tw * tile_px), np.uint8)
    pad[:h, :w] = drawn
    pad = cv2.dilate(pad, np.ones((3, 3), np.uint8))
    return pad.reshape(th, tile_px, tw, tile_px).max(axis=(1, 3)) > 0


class _GpuSource:
    """A ``DepthSource`` on the GPU: its mesh, and its photo with the alpha in A (RGBA8: exact for
    the 8-bit masks the pipeline passes; a float alpha is rounded to 1/255)."""

    def __init__(self, ctx, prog, src: DepthSource):
        v = np.asarray(src.vertices, np.float64)
        self.origin = v.mean(axis=0)
        self.radius = float(np.linalg.norm(v - self.origin, axis=1).max())
        data = np.c_[v - self.origin, src.vertex_px, src.vertex_conf].astype(np.float32)
        self.vbo = ctx.buffer(np.ascontiguousarray(data).tobytes())
        self.ibo = ctx.buffer(np.ascontiguousarray(src.triangles, np.uint32).tobytes())
        self.vao = ctx.vertex_array(prog, [(self.vbo, "3f 2f 1f", "in_pos", "in_px", "in_conf")], self.ibo)
        h, w = src.alpha.shape
        a8 = np.clip(np.rint(src.alpha * 255.0), 0, 255).astype(np.uint8)
        self.photo = ctx.texture((w, h), 4, np.ascontiguousarray(np.dstack([src.image, a8])).tobytes())
        self.cam = src.cam

    def release(self) -> None:
        for o in (self.vao, self.vbo, self.ibo, self.photo):
            o.release()


class GlDepthRenderer:
    """``render_depth_view`` with OpenGL, for one shot's sources (uploaded once).

    The context is created on the calling thread and must be used there only (``GlDepthWorker``
    owns one on its own thread).

    Args:
        sources: camera id -> ``DepthSource``.
        ctx: a moderngl context current on this thread; default a new standalone EGL one (released
            by ``release``).
    """

    def __init__(self, sources: dict[str, DepthSource], ctx=None, programs: dict | None = None):
        if not sources:
            raise ValueError("GlDepthRenderer needs at least one source")
        self._own_ctx = ctx is None
        self.ctx = create_context() if ctx is None else ctx
        self.sources = sources
        # the compiled programs and the quad: the caller's cache (for ``ctx``), kept by it, or ours
        self._own_progs = programs is None
        self._progs = {} if programs is None else programs  # "mesh", "quad", (blended, layers) -> (program, VAO)
        if "mesh" not in self._progs:
            self._progs["mesh"] = self.ctx.program(vertex_shader=_MESH_VS, fragment_shader=_MESH_FS)
            self._progs["quad"] = self.ctx.buffer(np.array([-1, -1, 1, -1, -1, 1, 1, 1], np.float32).tobytes())
        self._mesh, self._quad_vbo = self._progs["mesh"], self._progs["quad"]
        self._gpu = {c: _GpuSource(self.ctx, self._mesh, s) for c, s in sources.items()}
        self._targets_wh: tuple[int, int, int, int] | None = None
        self._objects: list = []
        self._mesh["res_penalty"].value = float(RESOLUTION_PENALTY)
        self._bg = None
        linear = (self.ctx.LINEAR, self.ctx.LINEAR)
        # the layers: bilinear, edges clamped by the shader; the photos: bilinear, border 0 (cv2's)
        self._low_sampler = self.ctx.sampler(repeat_x=False, repeat_y=False, filter=linear)
        self._photo_sampler = self.ctx.sampler(repeat_x=False, repeat_y=False, filter=linear,
                                               border_color=(0.0, 0.0, 0.0, 0.0))

    def _targets(self, w: int, h: int, raster_scale: float, n_layers: int) -> None:
        """The low-res layers (one texture pair each: normalised coordinates over a texture a layer
        wide keep the filter's weights exact to 1e-5) and the full-resolution output, sized for
        (w, h) frames, ``n_layers`` of them at least (a 4-layer frame at 800x1422 holds 27 MB)."""
        s = min(raster_scale, 1.0)
        key = (w, h, int(np.ceil(w * s)) + 1, n_layers)
        if self._targets_wh is not None and self._targets_wh[:3] == key[:3] and self._targets_wh[3] >= n_layers:
            return
        for o in self._objects:
            o.release()
        low = (key[2], int(np.ceil(h * s)) + 1)
        ctx = self.ctx
        self._depth = ctx.depth_renderbuffer(low)
        self._attr = [ctx.texture(low, 4, dtype="f4") for _ in range(n_layers)]
        self._zhit = [ctx.texture(low, 2, dtype="f4") for _ in range(n_layers)]
        self._low_fbos = [ctx.framebuffer([a, z], self._depth) for a, z in zip(self._attr, self._zhit)]
        # the output: RGB8 + coverage code, alpha
        self._out_tex = (ctx.texture((w, h), 4, dtype="f1"), ctx.texture((w, h), 1, dtype="f4"))
        self._out_fbo = ctx.framebuffer(list(self._out_tex))
        self._objects = [*self._low_fbos, self._depth, *self._attr, *self._zhit, self._out_fbo, *self._out_tex]
        self._targets_wh = key

    def _draw_layer(self, virtual: CameraModel, name: str, slot: int, roi, low_wh, cull: bool = False) -> None:
        """Source ``name``'s mesh into layer ``slot`` (step 1); with ``cull`` without its back faces."""
        g = self._gpu[name]
        x0, y0, _, _ = roi
        ws, hs = low_wh
        w, h = roi[2] - roi[0], roi[3] - roi[1]
        KR = virtual.K @ virtual.R
        p0 = KR @ g.origin + virtual.K @ virtual.t
        zc = float((virtual.R @ g.origin + virtual.t)[2])
        zlo = zc - 1.01 * g.radius - 1e-6
        zhi = zc + 1.01 * g.radius + 1e-6
        zlo = max(zlo, 1e-3 * zhi)
        b = 2.0 / (1.0 / zhi - 1.0 / zlo)
        a = 1.0 - b / zhi
        m = self._mesh
        m["KR"].write(np.ascontiguousarray(KR.T, np.float32).tobytes())  # GLSL matrices are column-major
        m["p0"].value = tuple(float(v) for v in p0)
        m["roi0"].value = (float(x0), float(y0))
        m["scale"].value = (ws / w, hs / h)
        m["low_size"].value = (float(ws), float(hs))
        m["depth_ab"].value = (a, b)
        m["to_virtual"].value = tuple(float(v) for v in virtual.center - g.origin)
        m["to_source"].value = tuple(float(v) for v in g.cam.center - g.origin)
        fbo = self._low_fbos[slot]
        fbo.use()
        fbo.viewport = (0, 0, ws, hs)
        # the layer and a texel past its far edges (the filter reads them, at weight 0): clearing
        # the whole frame-sized target cost more than drawing the mesh
        tw, th = self._attr[slot].size
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=(0, 0, min(ws + 1, tw), min(hs + 1, th)))
        self.ctx.enable(self.ctx.DEPTH_TEST)
        self.ctx.depth_func = "<"
        if cull:  # as viewsynth.depthrender.facing_triangles: a source's triangles wind
            # counter-clockwise here (pixel y maps to NDC y unflipped), clockwise seen from behind
            self.ctx.front_face = "ccw"
            self.ctx.enable(self.ctx.CULL_FACE)
        draw_triangles(g.vao)
        if cull:
            self.ctx.disable(self.ctx.CULL_FACE)

    def _program(self, n_blend: int, n_layers: int):
        """The pass over ``n_blend`` blended and ``n_layers - n_blend`` fill layers, compiled once."""
        key = (n_blend, n_layers)
        if key not in self._progs:
            defines = f"#version 430\n#define NB {n_blend}\n#define NL {n_layers}\n"
            c = self.ctx.program(vertex_shader=_QUAD_VS, fragment_shader=_BLEND_FS.replace("#version 430\n", defines, 1))
            _set(c, "bg_tex", _UNIT_BG)
            for name, first in (("attr_tex", _UNIT_ATTR), ("zhit_tex", _UNIT_ZHIT), ("photos", _UNIT_PHOTO)):
                units = list(range(first, first + n_layers))
                _set(c, name, units if n_layers > 1 else units[0])  # moderngl: an array of 1 is a scalar
            _set(c, "eps", float(ULR_EPS_RAD))
            _set(c, "tol", 1.0 + VISIBILITY_TOLERANCE)
            _set(c, "min_w", float(ONE_LAYER_MIN_WEIGHT))
            self._progs[key] = (c, self.ctx.vertex_array(c, [(self._quad_vbo, "2f", "in_xy")]))
        return self._progs[key]

    def _hit_low(self, slot: int, low_wh) -> np.ndarray:
        """Layer ``slot``'s low-res raster read back: (hs, ws) bool, where its mesh was drawn."""
        ws, hs = low_wh
        wait_for_gl(self.ctx)
        return read_pixels(self.ctx, self._low_fbos[slot], (0, 0, ws, hs), 2, "f4", 1)[:, :, 1] >= 0.5

    def _pass(self, n_blend: int, layers: list[tuple[int, str]], roi, low_wh, p_k: float,
              has_bg: bool, tiles: np.ndarray | None = None) -> np.ndarray:
        """The pass over the ROI on ``layers`` ((slot, source) pairs, the first ``n_blend``
        blended, the others filling) into the output; returns its RGB8 + coverage code read back
        as (h, w, 4) uint8. With ``tiles`` ((th, tw) bool of ``PASS_TILE_PX`` tiles of the ROI; only
        without a background) it is drawn over those tiles only, the rest cleared: what the pass
        gives where no layer is drawn."""
        x0, y0, x1, y1 = roi
        w, h = x1 - x0, y1 - y0
        c, quad = self._program(n_blend, len(layers))
        _set(c, "low_size", tuple(float(v) for v in low_wh))
        _set(c, "scale", (low_wh[0] / w, low_wh[1] / h))
        _set(c, "roi0", (x0, y0))
        _set(c, "p_k", p_k)
        _set(c, "has_bg", int(has_bg))
        if has_bg:
            self._bg.use(_UNIT_BG)
        for j, (slot, name) in enumerate(layers):
            for tex, sampler, unit in ((self._attr[slot], self._low_sampler, _UNIT_ATTR + j),
                                       (self._zhit[slot], self._low_sampler, _UNIT_ZHIT + j),
                                       (self._gpu[name].photo, self._photo_sampler, _UNIT_PHOTO + j)):
                tex.use(unit)
                sampler.use(unit)
        fbo = self._out_fbo
        fbo.use()
        fbo.viewport = (0, 0, w, h)
        self.ctx.disable(self.ctx.DEPTH_TEST)
        if tiles is None:
            quad.render(self.ctx.TRIANGLE_STRIP)
        else:
            fbo.clear(0.0, 0.0, 0.0, 0.0, viewport=(0, 0, w, h))
            ty, tx = np.nonzero(tiles)
            if len(tx):
                t = PASS_TILE_PX
                # two triangles a tile, in the viewport's clip coordinates (the last tiles clipped by it)
                xa, xb = tx * t * 2.0 / w - 1.0, (tx + 1) * t * 2.0 / w - 1.0
                ya, yb = ty * t * 2.0 / h - 1.0, (ty + 1) * t * 2.0 / h - 1.0
                xy = np.stack([xa, ya, xb, ya, xa, yb, xa, yb, xb, ya, xb, yb], axis=1).astype(np.float32)
                buf = self.ctx.buffer(xy.tobytes())
                vao = self.ctx.vertex_array(c, [(buf, "2f", "in_xy")])
                vao.render(self.ctx.TRIANGLES)
                vao.release()
                buf.release()
        wait_for_gl(self.ctx)
        return read_pixels(self.ctx, fbo, (0, 0, w, h), 4, "f1", 0)

    def render(self, virtual: CameraModel, background: np.ndarray | None = None, n_blend: int = 2,
               n_fill: int = 2, at: np.ndarray | None = None, raster_scale: float = 0.5) -> DepthRender:
        """As ``viewsynth.depthrender.render_depth_view`` (same arguments, same result), drawn by GL."""
        w, h = virtual.image_size_wh
        if background is not None and np.asarray(background).shape != (h, w, 3):
            raise ValueError(f"background is {np.asarray(background).shape}, the virtual camera is ({h}, {w}, 3)")
        if n_blend + n_fill > MAX_LAYERS:
            raise ValueError(f"the GL engine blends and fills at most {MAX_LAYERS} sources, got {n_blend} + {n_fill}")
        sources = self.sources
        blend, fill, p_k, roi, empty = start_frame(virtual, sources, background, n_blend, n_fill, at)
        if roi is None:
            return empty
        rgb, alpha, coverage = empty.rgb, empty.alpha, empty.coverage
        x0, y0, x1, y1 = roi
        rw, rh = x1 - x0, y1 - y0
        # the CPU path's low-res size (raster_scale >= 1: full resolution, the upsampling is exact)
        s = min(raster_scale, 1.0)
        low_wh = (max(1, round(rw * s)), max(1, round(rh * s))) if s < 1.0 else (rw, rh)
        self._targets(w, h, raster_scale, max(1, n_blend + n_fill))
        has_bg = background is not None
        if has_bg:
            if self._bg is None or self._bg.size != (w, h):
                if self._bg is not None:
                    self._bg.release()
                self._bg = self.ctx.texture((w, h), 3, alignment=1)
            self._bg.write(np.ascontiguousarray(rgb).tobytes())
        cull = far_sources(virtual, sources, blend + fill, at)
        for i, c in enumerate(blend):
            self._draw_layer(virtual, c, i, roi, low_wh, c in cull)
        layers = list(enumerate(blend))
        hole = ~np.logical_or.reduce([drawn_of(self._hit_low(i, low_wh), (rw, rh)) for i in range(len(blend))])
        for c in fill:  # the fill sources, chosen from the low-res rasters (the CPU's rule, one place)
            if not _fills_a_hole(virtual, sources[c], hole, roi):
                continue
            slot = len(layers)
            self._draw_layer(virtual, c, slot, roi, low_wh, c in cull)
            layers.append((slot, c))
            hole &= ~drawn_of(self._hit_low(slot, low_wh), (rw, rh))
        tiles = None if has_bg else _tiles_of(~hole)  # a background is drawn over the whole ROI
        out = self._pass(len(blend), layers, roi, low_wh, p_k, has_bg, tiles)
        rgb[y0:y1, x0:x1] = out[:, :, :3]
        alpha[y0:y1, x0:x1] = read_pixels(self.ctx, self._out_fbo, (0, 0, rw, rh), 1, "f4", 1)[:, :, 0]
        code = out[:, :, 3]
        coverage[y0:y1, x0:x1] = code > 0
        filled = ()
        if len(layers) > len(blend):  # a fill source that takes no pixel is not one (the CPU's take.any())
            took = np.bincount(code.ravel(), minlength=256)
            filled = tuple(c for j, (_, c) in enumerate(layers[len(blend):]) if took[j + 1])
        return DepthRender(rgb, alpha, coverage, tuple(blend), filled)

    def release(self) -> None:
        """Free the GPU objects (and the context when this renderer created it)."""
        for g in self._gpu.values():
            g.release()
        progs = ([o for k, v in self._progs.items() if k not in ("mesh", "quad") for o in v] + [self._quad_vbo, self._mesh]
                 if self._own_progs else [])
        for o in [*self._objects, *progs, self._low_sampler, self._photo_sampler] + ([self._bg] if self._bg else []):
            o.release()
        self._objects = []
        if self._own_ctx:
            self.ctx.release()


class GlDepthWorker:
    """A shot's ``GlDepthRenderer`` on the process's GL thread (its context is current there only,
    and kept with its compiled programs for the next shot): the renderer is built by the first
    task, every ``render`` runs there in submission order; ``close`` frees the shot's objects.

    Args:
        sources: camera id -> ``DepthSource`` (uploaded once, on the GL thread).
    """

    def __init__(self, sources: dict[str, DepthSource]):
        self._pool = _gl_thread()
        self.busy_s = 0.0  # seconds the GL thread spent (context creation and upload included)
        self._gl: Future = self._pool.submit(self._timed, _thread_renderer, sources)

    def _timed(self, fn, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.busy_s += time.perf_counter() - t0  # one thread: no race

    def render(self, virtual: CameraModel, **kwargs) -> Future:
        """A future of ``GlDepthRenderer.render(virtual, **kwargs)``'s ``DepthRender``."""
        return self._pool.submit(lambda: self._timed(self._gl.result().render, virtual, **kwargs))

    def close(self) -> None:
        """Release the renderer on its thread and stop the thread."""
        def release() -> None:
            if self._gl.exception() is None:
                self._gl.result().release()

        self._pool.submit(release).result()  # the thread, its context and programs serve the next shot


_process_gl: dict = {"pool": None, "ctx": None, "programs": {}}  # the GL thread, its context and programs
_process_gl_lock = threading.Lock()


def _gl_thread() -> ThreadPoolExecutor:
    """The process's GL thread (every ``GlDepthWorker`` draws there), started on first use."""
    with _process_gl_lock:
        if _process_gl["pool"] is None:
            _process_gl["pool"] = ThreadPoolExecutor(max_workers=1, thread_name_prefix="gl-depth")
        return _process_gl["pool"]


def _thread_renderer(sources: dict[str, DepthSource]) -> GlDepthRenderer:
    """A renderer in the GL thread's context (created on its first call, on that thread)."""
    if _process_gl["ctx"] is None:
        _process_gl["ctx"] = create_context()
    return GlDepthRenderer(sources, ctx=_process_gl["ctx"], programs=_process_gl["programs"])
