"""The shareable variants of a render: GIF, animated WebP and the boomerang (forth and back) of each.

Written next to the video, under the names ``ShotDir.videos`` gives (``VIDEO_FILES``); no Zenoh.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ANIMATION_FPS = 15.0        # GIF and WebP frames per second at most (they get every n-th frame)


def boomerang(frames: list[np.ndarray]) -> list[np.ndarray]:
    """The frames forth and back: ``f0 .. fn-1, fn-2 .. f1`` (the ends not doubled, so it loops smoothly)."""
    return list(frames) + list(frames[-2:0:-1])


def write_variants(paths: dict[str, Path], frames: list[np.ndarray], fps: float, gif: bool, webp: bool,
                   boomerang_too: bool, crf: int = 20) -> dict[str, str]:
    """Write the variants asked for; returns ``{kind: path}`` of the files written.

    Args:
        paths: ``ShotDir.videos(...)`` (kinds ``gif``, ``webp``, ``boomerang_mp4``, ``boomerang_gif``,
            ``boomerang_webp``).
        frames: the video's frames, (H, W, 3) uint8 RGB, in order.
        fps: the video's rate; the animations take every ``round(fps / ANIMATION_FPS)``-th frame.
        gif, webp: write the GIF / the animated WebP; boomerang_too: also the boomerang mp4, and
            the boomerang GIF / WebP of the formats asked.
        crf: x264 quality of the boomerang mp4.
    """
    from viewsynth.video import H264Writer, write_gif, write_webp

    step = max(1, round(fps / ANIMATION_FPS))
    anim_fps = min(fps, ANIMATION_FPS) if step == 1 else fps / step
    out: dict[str, str] = {}
    runs = [("", frames)] + ([("boomerang_", boomerang(frames))] if boomerang_too else [])
    for prefix, seq in runs:
        if prefix:
            with H264Writer(paths[f"{prefix}mp4"], fps=fps, crf=crf) as writer:
                for f in seq:
                    writer.write(f)
            out[f"{prefix}mp4"] = str(paths[f"{prefix}mp4"])
        if gif:
            out[f"{prefix}gif"] = str(write_gif(paths[f"{prefix}gif"], seq[::step], fps=anim_fps))
        if webp:
            out[f"{prefix}webp"] = str(write_webp(paths[f"{prefix}webp"], seq[::step], fps=anim_fps))
    return out
