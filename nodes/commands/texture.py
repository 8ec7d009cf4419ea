"""Commands of the texture worker: ``models install``, ``texture``, ``bench texture``."""

from __future__ import annotations

import argparse

from nodes.commands import command
from nodes.commands.rig import add_subject_args
from nodes.runtime import add_node_args
from pipeline.options import GEOMETRY_WAIT_S, INPAINT_METHODS, SegmenterOptions, TextureOptions


def add_segmenter_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("segmentation")
    g.add_argument("--segmenter", choices=["person", "selfie", "pose", "onnx", "geometry", "auto"], default=None,
                   help="auto (default: the person model -- --seg-model or the selfie model of `freezeframe models "
                        "install` -- and GrabCut from the geometry where it finds no person), selfie, onnx "
                        "(--seg-model), or geometry (GrabCut seeded from the geometry, for subjects that are not people)")
    g.add_argument("--seg-model", metavar="PATH", help="an ONNX segmentation model (implies --segmenter onnx)")
    g.add_argument("--seg-input-size", metavar="WxH", help="model input size (default: from the model)")
    g.add_argument("--seg-layout", choices=["nhwc", "nchw"], default=SegmenterOptions.seg_layout, help="input layout of --seg-model")
    g.add_argument("--seg-range", type=float, default=SegmenterOptions.seg_range, help="scale pixels to 0..this before mean/std (1 or 255)")
    g.add_argument("--seg-mean", type=float, nargs=3, default=list(SegmenterOptions.seg_mean), metavar=("R", "G", "B"))
    g.add_argument("--seg-std", type=float, nargs=3, default=list(SegmenterOptions.seg_std), metavar=("R", "G", "B"))
    g.add_argument("--seg-bgr", action="store_true", help="feed BGR instead of RGB")
    g.add_argument("--seg-output", choices=["prob", "logit", "softmax"], default=SegmenterOptions.seg_output,
                   help="what the model outputs: probability, logit (sigmoid applied) or per-class scores")
    g.add_argument("--seg-channel", type=int, default=SegmenterOptions.seg_channel, help="output channel of the subject (softmax: its class)")
    g.add_argument("--seg-no-crop", action="store_true", help="run on the whole frame even with geometry")
    g.add_argument("--seg-refine", action="store_true",
                   help="without geometry, run a second pass on a crop around the first mask")
    g.add_argument("--seg-threads", type=int, default=SegmenterOptions.seg_threads, help="onnxruntime threads (0 = its default)")


def add_worker_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("textures")
    g.add_argument("--inpaint", choices=list(INPAINT_METHODS), default=TextureOptions.inpaint,
                   help="background inpainting: multiview (neighbours through the plane, then Telea; default), "
                        "telea (the paper's), ns, pyramid (fast, blurred)")
    g.add_argument("--neighbours", type=int, default=TextureOptions.neighbours, help="cameras the multi-view fill reads")
    g.add_argument("--hole-dilate-px", type=int, default=TextureOptions.hole_dilate_px, help="grow the subject's hole by this")
    g.add_argument("--geometry-wait-s", type=float, default=GEOMETRY_WAIT_S,
                   help="wait this long per shot for the geometry before texturing without it")
    g.add_argument("--throttle-s", type=float, default=0.0, help="pause before each job (share a busy machine)")




def register(sub, bench_sub) -> None:
    p = sub.add_parser("models", help="segmentation models: install")
    msub = p.add_subparsers(dest="models_command", metavar="ACTION", required=True)
    q = msub.add_parser("install", help="fetch MediaPipe's selfie segmenter (pip download of the mediapipe wheel, "
                                        "no dependencies), verify, convert to ONNX, check and cache it")
    q.add_argument("--dest", help="cache folder (default $FREEZEFRAME_MODELS, else $XDG_CACHE_HOME/freezeframe/models, "
                                  "else ~/.cache/freezeframe/models)")
    q.add_argument("--wheel", help="use this already downloaded mediapipe-0.10.21 wheel instead of downloading it")
    q.add_argument("--force", action="store_true", help="reinstall even when the models are there")
    q.set_defaults(func=command("nodes.models", "ModelsInstallConfig", errors=("nodes.models:InstallError",)))

    p = sub.add_parser("texture", help="run a texture worker: segmentation, textures, background inpainting")
    add_node_args(p)
    add_segmenter_args(p)
    add_worker_args(p)
    p.set_defaults(func=command("nodes.texture", "TextureConfig", errors=(
        "nodes.runtime:NodeStartError", "viewsynth.segment:ModelError", "builtins:ValueError")))

    p = bench_sub.add_parser("texture", help="segmentation speed and IoU, inpainting speed and hole PSNR")
    add_segmenter_args(p)
    p.add_argument("--cameras", type=int, default=8, help="simulated cameras")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=5, help="timed runs per image (after one warm-up)")
    p.add_argument("--out", help="write mask overlays and inpainted backgrounds here (PNG)")
    p.add_argument("--geometry-worker", action="store_true",
                   help="also segment with the geometry worker's output (known cameras; ~15 s more)")
    p.add_argument("--oracle", action="store_true",
                   help="give the texture stage the answer: the true geometry and the true masks as holes "
                        "(default: the pipeline's own SfM geometry and segmented masks)")
    add_subject_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=command("bench.texture", "BenchTextureConfig", errors=("viewsynth.segment:ModelError",)))
