"""The stages' options as frozen dataclasses, importable without the stages' dependencies.

The CLI takes its defaults from here (parsing stays light) and each command's config inherits
the groups it uses, so a field name is the parser's dest.
"""

from __future__ import annotations

from dataclasses import dataclass

INPAINT_METHODS = ("telea", "ns", "pyramid", "multiview")
GEOMETRY_WAIT_S = 5.0  # the texture worker waits this long per shot for the geometry
#: The simulator's subjects (``sim.scene.SUBJECTS``, repeated so the CLI parses without the simulator).
SIM_SUBJECTS = ("person", "cylinder")


#: The render's subject proxies (``pipeline.render.render_shot``), and the earlier names they accept.
PROXIES = ("depth", "cylinder", "masks", "auto")
PROXY_ALIASES = {"geometry": "cylinder"}
PROXIES_HELP = ("depth (default): the subject from every camera's depth (visual hull of the masks, docs/depth.md) "
                "drawn as meshes over the background proxies; cylinder (alias geometry): the shot's cylinder and "
                "planes (paper); masks: a cylinder from the silhouettes and a floor-and-wall background; "
                "auto: depth, the cylinder where no camera has depth")


@dataclass(frozen=True, kw_only=True)
class SubjectOptions:
    """The simulated rig's subject (``--subject``, ``--motion-speed``) of the demo and the benches."""

    subject: str = "person"  # person (walking figure) | cylinder (the paper-check scene, still)
    motion_speed: float = 1.0  # the person's walk speed factor


def segmenter_for_subject(subject: str) -> tuple[str, str]:
    """The segmenter the pipeline uses on a simulated subject, and why (for the output).

    GrabCut seeded from the geometry for both. The cylinder is no person. The walking person is
    a flat-shaded cartoon figure, not a photo of a person, and the person models do worse on it
    than GrabCut (``python -m bench.segmenters`` on the 7-camera sim shot, IoU with the true
    masks, docs/texture.md "Pose against selfie"): GrabCut 0.88, the pose model 0.55 (0.00 in
    two views), selfie 0.44, auto over the pose model 0.80, auto over selfie 0.88 (GrabCut in all
    7 views). Real people (``freezeframe process``, the texture worker's ``auto``) get the pose
    model, which holds the Pose2Sim person's head, cap and hands.

    Returns:
        (kind, reason): kind ``"geometry"`` (``viewsynth.segment.make_segmenter``).
    """
    if subject not in SIM_SUBJECTS:
        raise ValueError(f"unknown simulated subject {subject!r} (one of {', '.join(SIM_SUBJECTS)})")
    if subject == "cylinder":
        return "geometry", ("GrabCut seeded by the projected point cloud, because the subject is a textured "
                            "cylinder, not a person")
    return "geometry", ("GrabCut seeded by the projected point cloud: the simulated person is a cartoon figure, on "
                        "which it measures better than the person models (docs/texture.md)")


@dataclass(frozen=True, kw_only=True)
class SegmenterOptions:
    """Which subject segmenter, and how to feed an ONNX model (``--segmenter``, ``--seg-*``)."""

    segmenter: str | None = None  # selfie | onnx | geometry | auto; None = auto
    seg_model: str | None = None  # an ONNX model path (implies onnx)
    seg_input_size: str | None = None  # "WxH"; None = from the model
    seg_layout: str = "nchw"  # nhwc | nchw
    seg_range: float = 1.0  # pixels scaled to 0..this before mean/std
    seg_mean: tuple[float, float, float] = (0.0, 0.0, 0.0)  # R, G, B
    seg_std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    seg_bgr: bool = False
    seg_output: str = "prob"  # prob | logit | softmax
    seg_channel: int = 0  # output channel of the subject
    seg_no_crop: bool = False  # whole frame even with geometry
    seg_refine: bool = False  # without geometry: a second pass on a crop around the first mask
    seg_threads: int = 0  # onnxruntime threads, 0 = its default


@dataclass(frozen=True, kw_only=True)
class TextureOptions:
    """How the texture stage fills the background (``--inpaint``, ``--neighbours``, ``--hole-dilate-px``)."""

    inpaint: str = "multiview"  # one of INPAINT_METHODS
    neighbours: int = 4  # cameras the multi-view fill reads
    hole_dilate_px: int = 4  # grow the subject's hole by this, px


@dataclass(frozen=True, kw_only=True)
class PathOptions:
    """The virtual camera path and blending of the render stage (``add_path_args``)."""

    fps: float = 30.0
    duration: float = 4.0  # video length, s
    frames: int | None = None  # virtual cameras; overrides duration
    size: tuple[int, int] | None = None  # output (W, H); None = the images' size
    orientation: str = "gaussian"  # gaussian | look-at
    sigma: float | None = None  # Gaussian width, world units; None = half the camera spacing
    loop: bool = False  # there and back
    easing: str = "none"  # none | smoothstep | sine
    cameras: str | None = None  # comma-separated cameras in order; None = all
    ring_path: str = "auto"  # auto | loop | arc
    blend: str = "two"  # two | nearest
    no_colour_match: bool = False
    proxies: str = "depth"  # depth | cylinder (alias geometry) | masks | auto
    fg_depth: str = "cylinder"  # cylinder | points
    crf: int = 20  # x264 quality, lower is better

    def render_kwargs(self) -> dict:
        """The keyword arguments of ``pipeline.render.render_shot`` these options stand for."""
        cams = [c for c in self.cameras.split(",") if c] if self.cameras else None
        return dict(fps=self.fps, duration_s=self.duration, n_frames=self.frames,
                    size_wh=tuple(self.size) if self.size else None, orientation=self.orientation, sigma=self.sigma,
                    loop=self.loop, easing=self.easing, cameras=cams,
                    full_loop=None if self.ring_path == "auto" else self.ring_path == "loop",
                    colour_match=not self.no_colour_match, blend=self.blend, proxies=self.proxies,
                    fg_depth=self.fg_depth, crf=self.crf)
