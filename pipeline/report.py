"""``report.json``: one shot's figures in the DESIGN.md shape, from what the stages left in its folder.

The one writer of ``report.json``: the renderer (node or ``freezeframe render``) writes it after
each video, ``freezeframe process`` and ``demo`` rewrite it with their wall time.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.shotdir import ShotDir, read_json

STAGES = ("capture_transfer", "features", "matching", "mapping", "proxies", "segmentation", "inpainting",
          "depth", "path", "rendering", "encoding")


RENDER_KEYS = ("video", "frame_count", "fps", "size_wh", "fps_render")


def build_report(shot_dir: Path, texture_seconds: dict[str, dict] | None = None,
                 render_stages: dict | None = None, total_s: float | None = None, render: dict | None = None) -> dict:
    """Collect the stage seconds of a shot folder into the report.

    Args:
        shot_dir: the shot folder (``shot.json``, ``geometry.json``, ``report.json`` as present).
        texture_seconds: per camera ``{"segmentation": s, "inpainting": s}`` (default: from shot.json).
        render_stages: the renderer's ``{"depth", "path", "rendering", "encoding"}`` (default: ``render``'s,
            else from report.json).
        total_s: wall time trigger to video (default: sum of the stages).
        render: ``pipeline.render.render_shot``'s result: kept as ``render`` (video, frames, fps).

    Returns:
        ``{shot, cameras, sync, stages_s, total_s, ...}``: segmentation and inpainting are summed
        over cameras (a single texture worker's wall time).
    """
    shot_dir = Path(shot_dir)
    folder = ShotDir(shot_dir)
    shot = folder.read_shot({}) or {}
    geometry = read_json(folder.geometry_json, {}) or {}
    previous = folder.read_report({}) or {}
    if render is not None:
        render_stages = render_stages if render_stages is not None else render["stages_s"]
        previous = {**previous, "render": {k: render[k] for k in RENDER_KEYS}}
    stages = {k: 0.0 for k in STAGES}
    if shot.get("capture_transfer_s"):
        stages["capture_transfer"] = float(shot["capture_transfer_s"])
    for k in ("features", "matching", "mapping", "proxies"):
        stages[k] = float(geometry.get("stages_s", {}).get(k, 0.0))
    tex = texture_seconds if texture_seconds is not None else shot.get("texture_seconds", {})
    for k in ("segmentation", "inpainting"):
        stages[k] = float(sum(v.get(k, 0.0) for v in tex.values()))
    rs = render_stages if render_stages is not None else previous.get("stages_s", {})
    for k in ("depth", "path", "rendering", "encoding"):
        stages[k] = float(rs.get(k, 0.0))
    timing = shot.get("timing", {})
    residuals = [abs(v.get("residual_ns", 0)) / 1e6 for v in timing.values()]
    sync = {
        "cameras": shot.get("sync", {}),
        "max_abs_residual_ms": max(residuals) if residuals else None,
        "max_offset_uncertainty_ms": max((v.get("offset_uncertainty_ns", 0) / 1e6 for v in timing.values()), default=None),
    }
    report = {
        **{k: v for k, v in previous.items() if k not in ("stages_s", "total_s")},
        "shot": shot.get("shot", shot_dir.name),
        "cameras": shot.get("delivered") or sorted(geometry.get("cameras", {})),
        "missing": shot.get("missing", []),
        "geometry_source": geometry.get("source"),
        "sync": sync,
        "stages_s": {k: round(v, 4) for k, v in stages.items()},
        "total_s": round(total_s if total_s is not None else sum(stages.values()), 4),
    }
    return report


def write_report(shot_dir: Path, **kwargs) -> dict:
    """``build_report`` written to ``report.json`` (atomically); returns the report."""
    report = build_report(shot_dir, **kwargs)
    ShotDir(shot_dir).write_report(report)
    return report


def format_stages(report: dict) -> str:
    """The stage table as text, like the paper's Figure 8."""
    lines = [f"{'stage':18s} {'seconds':>8s}"]
    for k in STAGES:
        lines.append(f"{k:18s} {report['stages_s'].get(k, 0.0):8.3f}")
    lines.append(f"{'total':18s} {report['total_s']:8.3f}")
    return "\n".join(lines)
