"""``freezeframe render SHOT --at SECONDS | --at-ns HOST_NS | --time-slice T0:T1``: a clip shot
rendered at another instant, or with the instant moving during the sweep (``pipeline.instant``;
docs/clips.md)."""

from __future__ import annotations

import json
from pathlib import Path

from nodes.errors import UserError
from pipeline.instant import render_at, render_time_slice, spread_summary
from pipeline.options import SegmenterOptions
from pipeline.shotdir import ShotDir, StoreError
from pipeline.texture import make_segmenter_from


def clip_segmenter(shot: ShotDir):
    """The texture stage's segmenter for an instant's frames: ``auto`` (the person model where it
    is installed, GrabCut from the geometry where it finds nobody: on the simulated walker the
    selfie model alone left one camera of eight without a mask at -0.4 s)."""
    return make_segmenter_from(SegmenterOptions())


def render_clip_instant(shot: ShotDir, kwargs: dict, at_s: float, progress=None) -> dict:
    """A re-render request's ``at_s`` (``nodes.rerender``): ``render_at`` with the request's path
    options; the video is ``bullet_time@<T>.mp4`` (no variants: they belong to ``renders/``)."""
    render = {k: v for k, v in kwargs.items() if k not in ("render_id", "gif", "webp", "boomerang")}
    res = render_at(shot.root, clip_segmenter(shot), at_s=at_s, progress=progress, **render)
    return {**res, "variants": {}}


def clip_render_main(config) -> int:
    """``config``: ``nodes.renderer.RenderConfig`` with ``at_s``, ``at_ns`` or ``time_slice`` set."""
    shot = ShotDir(Path(config.shot_dir))
    if not shot.root.is_dir():
        raise UserError(f"{shot.root} is not a folder")
    segmenter = clip_segmenter(shot)
    kwargs = config.render_kwargs()
    try:
        if config.time_slice is not None:
            t0_s, t1_s = config.time_slice
            res = render_time_slice(shot.root, segmenter, t0_s, t1_s, key_instants=config.slice_keys, **kwargs)
            summary = {"video": res["video"], "frames": res["frame_count"], "instants_s": res["instants_s"],
                       "key_instants_s": [k["at_s"] for k in res["keys"]],
                       "proxies": sorted({k["proxies"] for k in res["keys"]}),
                       "textured_frames": res["textured"], "per_frame_true_spread": spread_summary(
                           res["per_frame_spread_ms"]), "stages_s": res["stages_s"]}
        else:
            res = render_at(shot.root, segmenter, at_s=config.at_s, at_ns=config.at_ns, **kwargs)
            inst = res["instant"]
            summary = {"video": res["video"], "frames": res["frame_count"], "at_s": round(inst["at_s"], 4),
                       "folder": str(shot.at(inst["label"]).root), "true_spread_ms": inst["true_spread_ms"],
                       "nearest_true_spread_ms": inst["nearest_true_spread_ms"], "blended": inst["blended"],
                       "max_frame_error_ms": round(inst["max_error_ms"], 3), "geometry": res["geometry_source"],
                       "stages_s": res["stages_s"]}
    except StoreError as exc:
        raise UserError(str(exc), 2) from None
    print(json.dumps(summary, indent=2) if config.json else
          "\n".join(f"{k}: {v}" for k, v in summary.items()), flush=True)
    return 0
