"""The OpenGL engine of the depth-mesh renderer (``viewsynth.gldepth``) against the CPU one
(``viewsynth.depthrender``), on the analytic sphere of ``tests/test_hull_depth.py`` and on the
ray-traced shot of ``tests/test_render.py``; the engine's choice and its CPU fallback.

The GL tests skip, saying why, where no OpenGL context can be created (no Mesa EGL / DRI
libraries: tests/run.sh installs them as root).

The GL-CPU bound, derived (not tuned): both engines compute the same thing in different
arithmetic. The source-pixel coordinates differ by float32 rounding (about 1e-4 px), so where
one of them crosses a step of ``cv2.remap``'s 1/32 px grid the sample moves by 1/32 px: on the
texture (steepest 5.4 grey levels per pixel) that is 0.17 grey levels, so inside the silhouette
each 8-bit value differs by at most 1 after rounding. On the silhouette the binary mask's alpha
has a slope up to 1 per pixel: 1/32 of alpha, so the premultiplied colour differs by up to
255 / 32 + 1 < 9 grey levels (9 after rounding) against the black background, on at most its
~2 pi r edge pixels (r = 83 px here: 522 of 120 000). And a per-pixel threshold (a layer drawn
where its hit weight >= 0.5, the front surface the nearest with alpha >= 0.5, a low-res pixel
centre on a triangle's edge: CPU inclusive, GL top-left) may fall either way where the engines'
inputs straddle it, and the pixel then differs by anything: those lie on the same edge curves, and
the inputs differ by under 5e-4 px (measured: the drawn layers' source-pixel coordinates, median
2e-5), a 1/32
px grid step crossed at most 32 x 5e-4 = 1.6 % of the time, so at most ``FLIP_SHARE`` = 2 % of
the edge pixels (measured 0-6 of 522). The whole frame's mean squared error is then at most
1 + 522 x 9^2 / 120 000 + 11 x 255^2 / 120 000 = 7.3: PSNR >= 39.5 dB (measured 43-67).
"""

from __future__ import annotations

import numpy as np
import pytest

from tests import test_hull_depth
from tests.test_hull_depth import SIZE_WH, interior_pixels, ring, sphere_view
from viewsynth.depthrender import prepare_depth_source, render_depth_view
from viewsynth.gldepth import (
    GL_ENV,
    GlDepthRenderer,
    GlDepthWorker,
    GlUnavailable,
    choose_engine,
    gl_probe,
)
from viewsynth.metrics import psnr

pytestmark = pytest.mark.unit

SPHERE_R_PX = 83.0  # 0.5 m at 3 m with f = 500 px
EDGE_PX = int(np.ceil(2 * np.pi * SPHERE_R_PX))
EDGE_GREY = int(np.floor(255 / 32 + 1 + 1))  # the alpha's 1/32 and the colour's 1, then rounding: 9
FLIP_SHARE = 0.02
FLIPS = int(np.ceil(FLIP_SHARE * EDGE_PX))


def min_psnr_db(edge_px: int, n_px: int) -> float:
    """The bound above for ``edge_px`` silhouette pixels in an image of ``n_px``."""
    flips = np.ceil(FLIP_SHARE * edge_px)
    return float(10 * np.log10(255.0**2 / (1.0 + (edge_px * EDGE_GREY**2 + flips * 255.0**2) / n_px)))


MIN_PSNR_DB = min_psnr_db(EDGE_PX, SIZE_WH[0] * SIZE_WH[1])


@pytest.fixture(scope="module")
def gl():
    """A ``GlDepthRenderer`` factory (one context for the module), or a skip with the reason."""
    ok, why = gl_probe()
    if not ok:
        pytest.skip(f"no OpenGL here: {why}")
    from viewsynth.gldepth import create_context

    ctx = create_context()
    made = []

    def make(sources):
        made.append(GlDepthRenderer(sources, ctx=ctx))
        return made[-1]

    yield make
    for r in made:
        r.release()
    ctx.release()


scene8 = test_hull_depth.scene8  # its fixture: the exact views of 8 ring cameras


@pytest.fixture(scope="module")
def ring8(scene8):
    """The 8-camera ring of tests/test_hull_depth.py's ``scene8`` as depth sources."""
    cams, views, _ = scene8
    return sources_of(cams, views=views)


def sources_of(cams, cut_right=(), views=None):
    """``DepthSource`` per camera from its exact sphere view (cameras in ``cut_right`` without
    depth on the right half of their image)."""
    out = {}
    for c, cam in cams.items():
        mask, depth, img = sphere_view(cam) if views is None else views[c]
        if c in cut_right:
            depth = depth.copy()
            depth[:, SIZE_WH[0] // 2:] = 0
        out[c] = prepare_depth_source(cam, img, depth, mask)
    return out


def assert_same_render(g, c):
    """The GL render ``g`` is the CPU render ``c`` within the module's bound."""
    assert (g.blended, g.filled) == (c.blended, c.filled)
    mask = c.alpha > 0.999
    xs, ys = interior_pixels((mask * 255).astype(np.uint8), margin_px=2, every=1)
    inside = np.abs(g.rgb[ys, xs].astype(int) - c.rgb[ys, xs]).max()
    assert inside <= 1, f"inside the silhouette the engines differ by {inside} grey levels"
    assert (np.abs(g.rgb.astype(int) - c.rgb).max(axis=-1) > EDGE_GREY).sum() <= FLIPS
    assert psnr(g.rgb, c.rgb) >= MIN_PSNR_DB
    assert (np.abs(g.alpha - c.alpha) > 1.0 / 32 + 1e-4).sum() <= FLIPS
    assert (g.coverage != c.coverage).sum() <= EDGE_PX  # the raster rules may differ on the mesh's rim


def test_gl_and_cpu_give_the_same_image_between_sources(gl, ring8):
    """An 8-camera ring, the virtual camera 22 degrees round (between c0 and c1, 45 apart): two
    blended, two filling (both engines use them: the same ``rank_sources`` and ``_fills_a_hole``)."""
    srcs = ring8
    virtual = ring(1, azimuth0_deg=22.0)["c0"]
    r = gl(srcs)
    for n_blend, n_fill in ((2, 0), (2, 2), (1, 1)):
        c = render_depth_view(virtual, srcs, n_blend=n_blend, n_fill=n_fill)
        assert_same_render(r.render(virtual, n_blend=n_blend, n_fill=n_fill), c)
    background = np.dstack([np.full(virtual.image_size_wh[::-1], v, np.uint8) for v in (30, 140, 220)])
    assert_same_render(r.render(virtual, background), render_depth_view(virtual, srcs, background))
    # full-resolution rasterising: no upsampling, the same
    assert_same_render(r.render(virtual, raster_scale=1.0), render_depth_view(virtual, srcs, raster_scale=1.0))


def test_gl_at_a_source_gives_back_its_photo(gl):
    cams = ring(3, elevations_deg=(0.0,), step_deg=20.0)
    out = gl(sources_of(cams)).render(cams["c1"], n_blend=2, n_fill=0)
    mask, _, img = sphere_view(cams["c1"])
    assert out.blended[0] == "c1"
    xs, ys = interior_pixels(mask, margin_px=3, every=1)
    assert psnr(out.rgb[ys, xs], img[ys, xs]) > 40  # the CPU test's bound (test_hull_depth)


def test_gl_fills_what_the_blended_sources_did_not_see(gl):
    """The scene of ``test_what_the_blended_sources_did_not_see_is_filled_from_the_next_one``: the
    two nearest sources lack the right half, the third (25 degrees away) fills it."""
    cams = ring(4, elevations_deg=(0.0,), azimuth0_deg=-10.0, step_deg=10.0)
    cams["c3"] = ring(1, elevations_deg=(0.0,), azimuth0_deg=25.0)["c0"]
    cams["c3"].name = "c3"
    virtual = cams.pop("c1")
    half = sources_of(cams, cut_right=("c0", "c2"))
    r = gl(half)
    out = r.render(virtual, n_blend=2, n_fill=1)
    assert set(out.blended) == {"c0", "c2"} and out.filled == ("c3",)
    mask, _, truth = sphere_view(virtual)
    xs, ys = interior_pixels(mask, margin_px=3, every=1)
    right = xs > SIZE_WH[0] // 2 + 10
    assert out.coverage[ys, xs].all()
    assert psnr(out.rgb[ys[right], xs[right]], truth[ys[right], xs[right]]) > 40.0
    assert_same_render(out, render_depth_view(virtual, half, n_blend=2, n_fill=1))
    without = r.render(virtual, n_blend=2, n_fill=0)
    assert without.filled == ()
    assert psnr(without.rgb[ys[right], xs[right]], truth[ys[right], xs[right]]) < 15.0, "unfilled: background"


def test_a_layer_drawn_after_a_larger_one_is_as_from_a_fresh_renderer(gl, ring8):
    """The low-res layers are cleared only where a frame reads them: a view after one whose
    subject covered more of the frame (a longer focal length) gives the same image as a renderer
    that drew nothing before."""
    from viewsynth.camera import CameraModel

    virtual = ring(1, azimuth0_deg=22.0)["c0"]
    K = np.array(virtual.K, float)
    K[0, 0] *= 1.8
    K[1, 1] *= 1.8
    near = CameraModel("near", virtual.image_size_wh, K, virtual.dist, virtual.R, virtual.t)
    used = gl(ring8)
    big = used.render(near, n_blend=2, n_fill=2)
    after = used.render(virtual, n_blend=2, n_fill=2)
    fresh = gl(ring8).render(virtual, n_blend=2, n_fill=2)
    assert big.coverage.sum() > 2 * fresh.coverage.sum()
    assert np.array_equal(after.rgb, fresh.rgb) and np.array_equal(after.alpha, fresh.alpha)


def test_the_gl_worker_draws_on_its_own_thread_as_the_renderer_does(gl, ring8):
    srcs = ring8
    virtual = ring(1, azimuth0_deg=-30.0)["c0"]
    worker = GlDepthWorker(srcs)
    try:
        futures = [worker.render(virtual, n_blend=2, n_fill=2) for _ in range(2)]
        outs = [f.result() for f in futures]
    finally:
        worker.close()
    assert worker.busy_s > 0
    assert np.array_equal(outs[0].rgb, outs[1].rgb)
    assert_same_render(outs[0], render_depth_view(virtual, srcs))


def test_the_next_shots_worker_keeps_the_context_and_programs_and_draws_as_a_fresh_renderer(gl, ring8):
    """A renderer node's next shot: its ``GlDepthWorker`` draws on the same GL thread, in the
    same context with the programs already compiled (no second context, no recompilation),
    and draws what a fresh renderer in a context of its own draws."""
    import viewsynth.gldepth as gldepth

    virtual = ring(1, azimuth0_deg=-30.0)["c0"]
    other = {c: s for c, s in ring8.items() if c != "c0"}  # the next shot: other sources
    compiled = []
    program = gldepth.GlDepthRenderer._program

    def counting(self, n_blend, n_layers):
        if (n_blend, n_layers) not in self._progs:
            compiled.append((n_blend, n_layers))
        return program(self, n_blend, n_layers)

    first = GlDepthWorker(ring8)
    try:
        first.render(virtual, n_blend=2, n_fill=2).result()
    finally:
        first.close()
    ctx, programs = gldepth._process_gl["ctx"], dict(gldepth._process_gl["programs"])
    assert ctx is not None and "mesh" in programs
    gldepth.GlDepthRenderer._program = counting
    try:
        nxt = GlDepthWorker(other)
        try:
            out = nxt.render(virtual, n_blend=2, n_fill=2).result()
        finally:
            nxt.close()
    finally:
        gldepth.GlDepthRenderer._program = program
    assert gldepth._process_gl["ctx"] is ctx and gldepth._process_gl["programs"]["mesh"] is programs["mesh"]
    assert any(isinstance(k, tuple) for k in programs) and compiled == [], compiled  # the same pass: not compiled again
    fresh = gl(other).render(virtual, n_blend=2, n_fill=2)
    assert np.array_equal(out.rgb, fresh.rgb) and np.array_equal(out.alpha, fresh.alpha)
    assert (out.blended, out.filled) == (fresh.blended, fresh.filled)


def test_waiting_for_gl_lets_other_python_threads_run(gl):
    """``wait_for_gl`` waits for the queued drawing without the GIL (moderngl's own wait in a
    read-back keeps it, and the render's planning threads stalled behind it): a Python thread
    counts on while a slow fragment shader runs, and the drawing is done when it returns."""
    import threading
    import time

    import moderngl

    from viewsynth.gldepth import create_context, wait_for_gl

    ctx = create_context()
    try:
        prog = ctx.program(vertex_shader="#version 430\nin vec2 p; void main() { gl_Position = vec4(p, 0, 1); }",
                           fragment_shader="#version 430\nout vec4 o; void main() { float s = 0.0;"
                                           " for (int i = 0; i < 3000; ++i) s += sin(float(i) * gl_FragCoord.x);"
                                           " o = vec4(s); }")
        quad = ctx.buffer(np.array([-1, -1, 1, -1, -1, 1, 1, 1], np.float32).tobytes())
        vao = ctx.vertex_array(prog, [(quad, "2f", "p")])
        fbo = ctx.simple_framebuffer((256, 256))
        fbo.use()
        counted, stop = [0], threading.Event()

        def count():
            while not stop.is_set():
                counted[0] += 1

        counter = threading.Thread(target=count)
        counter.start()
        try:
            time.sleep(0.05)  # the GIL free: the counting thread's own rate
            c0, t0 = counted[0], time.perf_counter()
            time.sleep(0.2)
            free_per_s = (counted[0] - c0) / (time.perf_counter() - t0)
            vao.render(moderngl.TRIANGLE_STRIP)
            before, t0 = counted[0], time.perf_counter()
            wait_for_gl(ctx)
            waited_s, during = time.perf_counter() - t0, counted[0] - before
            t1 = time.perf_counter()
            fbo.read()
            read_s = time.perf_counter() - t1
        finally:
            stop.set()
            counter.join()
        assert waited_s > 0.05, "the shader must be slow enough for the wait to be seen"
        # held, the counting thread gets the GIL only around the call (4 % of its rate measured);
        # released, it shares the cores with llvmpipe's threads (about 2 / 3 of its rate on 2 cores)
        assert during / waited_s > 0.12 * free_per_s, \
            f"the counting thread ran at {during / waited_s:.0f}/s during the wait, {free_per_s:.0f}/s free: the GIL was held"
        assert read_s < waited_s / 2, "the drawing was not finished when wait_for_gl returned"
    finally:
        ctx.release()


def test_without_the_ctypes_entry_points_moderngl_draws_the_same(gl, ring8, monkeypatch):
    """Where libEGL gives no glFinish / glReadPixels / glDrawElements, ``wait_for_gl``,
    ``read_pixels`` and ``draw_triangles`` fall back to moderngl's own calls: the same image."""
    import viewsynth.gldepth as G

    virtual = ring(1, azimuth0_deg=22.0)["c0"]
    r = gl(ring8)
    through_ctypes = r.render(virtual, n_blend=2, n_fill=2)
    monkeypatch.setattr(G, "_gl_calls", dict.fromkeys(G._GL_SIGNATURES))  # none resolved
    calls = []
    monkeypatch.setattr(type(r.ctx), "finish", lambda self: calls.append("finish"), raising=True)
    by_moderngl = r.render(virtual, n_blend=2, n_fill=2)
    assert calls, "the fallback wait is moderngl's finish"
    assert np.array_equal(by_moderngl.rgb, through_ctypes.rgb) and np.array_equal(by_moderngl.alpha, through_ctypes.alpha)
    assert (by_moderngl.blended, by_moderngl.filled) == (through_ctypes.blended, through_ctypes.filled)


def test_auto_falls_back_to_the_cpu_without_gl(monkeypatch):
    """``FREEZEFRAME_GL=0`` makes the probe fail (the path a machine without EGL takes): auto is the
    CPU and says why, gl is refused with the reason, an unknown engine is refused."""
    monkeypatch.setenv(GL_ENV, "0")
    assert gl_probe() == (False, f"{GL_ENV}=0")
    assert choose_engine("auto") == ("cpu", f"no OpenGL: {GL_ENV}=0")
    assert choose_engine("cpu")[0] == "cpu"
    with pytest.raises(GlUnavailable, match=f"{GL_ENV}=0"):
        choose_engine("gl")
    with pytest.raises(ValueError, match="engine must be one of"):
        choose_engine("vulkan")


def test_render_shot_with_either_engine_gives_the_same_video_frames(tmp_path, monkeypatch, capsys):
    """The ray-traced shot of tests/test_render.py rendered with depth proxies by each engine: the
    frames agree within the bound above (the same subject; the background pass is the same code),
    ``"engine"`` says which drew the subject, and auto without GL is the CPU."""
    from pipeline.render import RenderInputError, render_shot
    from tests.test_render import _cameras, _raytrace, _shot_folder
    from viewsynth.imageio import read_rgb

    cams = _cameras()
    _shot_folder(tmp_path, cams, {n: _raytrace(c) for n, c in cams.items()})
    frames = {}
    engines = ("gl", "cpu") if gl_probe()[0] else ("cpu",)
    for engine in engines:
        res = render_shot(tmp_path, n_frames=6, colour_match=False, engine=engine, frames_dir=tmp_path / engine)
        assert res["engine"] == engine and res["proxies"] == "depth"
        frames[engine] = [read_rgb(p) for p in sorted((tmp_path / engine).glob("*.png"))]
    if "gl" in frames:
        w, h = cams["c00"].image_size_wh
        for g, c in zip(frames["gl"], frames["cpu"]):
            # the cylinder's silhouette in 320 x 240 (f = 256 px at 3 m): 2 x 0.3 m = 51 px wide,
            # 2 x 0.85 m = 145 px high; its edge is the only place the alpha differs (by 1/32)
            edge = 2 * (145 + 51)
            assert psnr(g, c) >= min_psnr_db(edge, w * h)
    monkeypatch.setenv(GL_ENV, "0")
    assert render_shot(tmp_path, n_frames=3, colour_match=False)["engine"] == "cpu"
    with pytest.raises(RenderInputError, match="GL engine was asked for"):
        render_shot(tmp_path, n_frames=3, colour_match=False, engine="gl")
    assert render_shot(tmp_path, n_frames=3, proxies="cylinder", colour_match=False, engine="gl")["engine"] == "cpu"
    # the CLI's choice reaches the render, its choices are the engine's
    import json

    from nodes.cli import main
    from nodes.commands.render import ENGINES as CLI_ENGINES
    from viewsynth.gldepth import ENGINES

    assert CLI_ENGINES == ENGINES
    monkeypatch.delenv(GL_ENV)
    assert main(["render", str(tmp_path), "--frames", "3", "--engine", "cpu", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["engine"] == "cpu"


def test_gl_culls_the_back_faces_as_the_cpu_does(gl):
    """A view 120 degrees round from the only source sees most of its half of the sphere from
    behind: both engines draw only the front-facing sliver (``facing_triangles``; GL's face
    culling), the same image."""
    src = ring(1, elevations_deg=(0.0,))
    srcs = sources_of(src)
    virtual = ring(1, elevations_deg=(0.0,), azimuth0_deg=120.0)["c0"]
    c = render_depth_view(virtual, srcs, n_blend=1, n_fill=0)
    xs, ys = interior_pixels(sphere_view(virtual)[0], margin_px=3, every=1)
    assert 0.0 < c.coverage[ys, xs].mean() < 0.2  # the sliver both see, edge on (measured 0.06)
    assert_same_render(gl(srcs).render(virtual, n_blend=1, n_fill=0), c)
