"""The renderer node's re-renders: ``cmd/render-request`` renders a stored shot again with another
duration, speed or easing, into ``renders/<request_id>/`` (the shot's own video stays).

Progress and the outcome go out as ``shot/<s>/status`` with stage ``rerender`` and a message that
starts with the request id (``"<request_id>: ..."``), which the console follows.
"""

from __future__ import annotations

import json

from pipeline.render import RenderInputError, render_shot
from pipeline.shotdir import GEOMETRY_JSON, TEXTURE_SUFFIX, TEXTURES, ShotDir
from protocol.messages import RenderRequest
from viewsynth.camera import write_atomic
from viewsynth.scene import ShotGeometry

BASE_FPS = 30.0             # virtual cameras per second of path (the video's rate at speed 1)


def rerender_kwargs(base: dict, msg: RenderRequest) -> dict:
    """``render_shot`` keyword arguments: the node's path options with the request's duration, speed and easing."""
    return {**base, "n_frames": max(2, round(msg.duration_s * BASE_FPS)), "fps": BASE_FPS * msg.speed,
            "duration_s": msg.duration_s, "easing": msg.easing, "gif": msg.gif, "webp": msg.webp,
            "boomerang": msg.boomerang, "render_id": msg.request_id}


def fetch_inputs(node, shot_dir: ShotDir) -> None:
    """A renderer on another machine than the host: the geometry and textures it lacks, from the store."""
    if shot_dir.shot_json.exists():
        return  # the host's own folder (same machine): what is not there is not in the store either
    if not shot_dir.geometry_json.exists():
        data = node.fetch_store(shot_dir.shot, GEOMETRY_JSON)
        if data:
            write_atomic(shot_dir.geometry_json, data)
    if not shot_dir.geometry_json.exists():
        return
    for cam in ShotGeometry.load(shot_dir.root).order:
        for kind, path in shot_dir.texture_paths(cam).items():
            if not path.exists():
                data = node.fetch_store(shot_dir.shot, f"{TEXTURES}/{cam}{TEXTURE_SUFFIX[kind]}", timeout_s=5.0)
                if data:
                    write_atomic(path, data)


def rerender(node, shot_dir: ShotDir, base_kwargs: dict, msg: RenderRequest) -> dict | None:
    """Render ``msg.shot`` again; the outcome is published as status (returns render_shot's result or None)."""
    rid = msg.request_id

    def say(done: int, total: int, text: str, error: bool = False) -> None:
        node.status(msg.shot, "rerender", done, total, f"{rid}: {text}", error)

    if not shot_dir.root.is_dir() and node.fetch_store(msg.shot, "shot.json") is None:
        say(0, 0, f"shot {msg.shot} is not in the store", True)
        return None
    fetch_inputs(node, shot_dir)
    if not shot_dir.geometry_json.exists():
        say(0, 0, f"shot {msg.shot} has no geometry (its pipeline never finished): shoot again", True)
        return None
    kwargs = rerender_kwargs(base_kwargs, msg)
    say(0, kwargs["n_frames"], f"re-rendering shot {msg.shot}: {msg.duration_s:g} s path at speed {msg.speed:g}, "
                               f"easing {msg.easing}")

    def progress(done: int, total: int) -> None:
        if done == total or done % 30 == 0:
            say(done, total, f"frame {done}/{total}")

    try:
        if msg.at_s is not None:  # a clip shot frozen at another instant (the console's scrubber)
            from nodes.clip_render import render_clip_instant

            res = render_clip_instant(shot_dir, kwargs, msg.at_s, progress)
        else:
            res = render_shot(shot_dir.root, progress=progress, **kwargs)
    except RenderInputError as exc:
        say(0, 0, f"cannot re-render shot {msg.shot}: {exc} (the textures are gone: the shot's own video is "
                  "unchanged; shoot again for a new one)", True)
        return None
    except (ValueError, OSError) as exc:
        say(0, 0, f"re-render of shot {msg.shot} failed: {type(exc).__name__}: {exc}", True)
        return None
    record = {"request": {k: getattr(msg, k) for k in ("requester", "request_id", "shot", "duration_s", "speed",
                                                       "easing", "gif", "webp", "boomerang", "at_s")},
              "frame_count": res["frame_count"], "fps": res["fps"], "variants": res["variants"],
              "video": res["video"], "stages_s": res["stages_s"]}
    write_atomic(shot_dir.render_json(rid), json.dumps(record, indent=2).encode())
    files = sorted(k for k in ["mp4", *res["variants"]])
    say(res["frame_count"], res["frame_count"], f"done: {', '.join(files)}")
    node.log.info("shot %s re-rendered (%s): %s", msg.shot, rid, res["video"])
    return res
