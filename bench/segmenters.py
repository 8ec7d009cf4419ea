"""The person segmenters side by side on stored shots: selfie, pose, GrabCut and auto (issue 15).

``python -m bench.segmenters --sim-shot SHOT --sim-truth TRUTH_MASKS --p2s-shot SHOT --out DIR``

- On a simulated shot (``frames/<cam>.jpg`` + the pipeline's own ``geometry.json``): mask IoU
  (mask >= 0.5 against the simulator's true mask >= 128, ``TRUTH_MASKS/<cam>.png``) of every
  segmenter, per camera, and the time per image (median of ``--repeats`` runs; the whole
  ``segment_image`` call: crop, model, paste, grown crops, feathering).
- On a real shot without true masks (Pose2Sim): each segmenter's mask area and box, the time,
  and a contact sheet (``DIR/p2s_sheet.png``: one row per segmenter, one column per camera,
  the mask in red over the photo) to look at.

The segmenters see the stored frames and the shot's own geometry only; the truth serves only to
score. ``--out`` also writes every mask (``DIR/<shot>/<segmenter>/<cam>.png``) and the sim's
sheet. Prints a markdown table and writes ``DIR/segmenters.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

from bench.texture import iou
from viewsynth.imageio import read_rgb
from viewsynth.scene import ShotGeometry
from viewsynth.segment import AutoSegmenter, make_segmenter, segment_image

SHEET_TILE_PX = 480  # height of one camera's tile in the contact sheets


def segmenters() -> dict[str, object]:
    """The backends compared: the two person models alone, GrabCut, and auto over each model."""
    selfie, pose, grabcut = make_segmenter("selfie"), make_segmenter("pose"), make_segmenter("geometry")
    return {"selfie": selfie, "pose": pose, "geometry": grabcut,
            "auto(selfie)": AutoSegmenter(selfie, grabcut), "auto(pose)": AutoSegmenter(pose, grabcut)}


def run_shot(shot: Path, segs: dict, repeats: int, truth: Path | None, out: Path | None) -> dict:
    """Segment every frame of ``shot`` with every segmenter.

    Returns:
        {segmenter: {cam: {"iou" (None without truth), "area_fraction", "top_px", "backend",
        "seconds" (median)}}}.
    """
    geometry = ShotGeometry.load(shot)
    cams = sorted(p.stem for p in (shot / "frames").glob("*.jpg"))
    res: dict = {name: {} for name in segs}
    for cam in cams:
        img = read_rgb(shot / "frames" / f"{cam}.jpg")
        t = cv2.imread(str(truth / f"{cam}.png"), cv2.IMREAD_GRAYSCALE) if truth else None
        for name, seg in segs.items():
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                r = segment_image(img, seg, geometry, cam)
                times.append(time.perf_counter() - t0)
            m = r.mask >= 0.5
            ys = np.nonzero(m.any(axis=1))[0]
            res[name][cam] = {"iou": None if t is None else round(iou(m, t >= 128), 4),
                              "area_fraction": round(float(m.mean()), 4),
                              "top_px": int(ys.min()) if len(ys) else None,
                              "backend": r.backend, "seconds": round(statistics.median(times), 4)}
            if out:
                d = out / shot.name / name
                d.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(d / f"{cam}.png"), (np.clip(r.mask, 0, 1) * 255 + 0.5).astype(np.uint8))
    return res


def contact_sheet(shot: Path, masks_root: Path, names: list[str], dest: Path) -> None:
    """One row per segmenter, one column per camera: the mask (>= 0.5) tinted red over the photo,
    the segmenter's name in the row's first tile."""
    cams = sorted(p.stem for p in (shot / "frames").glob("*.jpg"))
    rows = []
    for name in names:
        tiles = []
        for cam in cams:
            img = cv2.imread(str(shot / "frames" / f"{cam}.jpg"))
            m = cv2.imread(str(masks_root / name / f"{cam}.png"), cv2.IMREAD_GRAYSCALE) >= 128
            tint = img.copy()
            tint[m] = (0.45 * tint[m] + 0.55 * np.array([0, 0, 255])).astype(np.uint8)
            edge = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((5, 5), np.uint8)) > 0
            tint[edge] = (0, 255, 255)
            s = SHEET_TILE_PX / tint.shape[0]
            tile = cv2.resize(tint, (round(tint.shape[1] * s), SHEET_TILE_PX), interpolation=cv2.INTER_AREA)
            cv2.putText(tile, cam, (6, tile.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
            tiles.append(tile)
        cv2.putText(tiles[0], name, (6, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 2)
        rows.append(np.hstack(tiles))
    cv2.imwrite(str(dest), np.vstack(rows))


def table(res: dict, key: str, fmt: str) -> str:
    """A markdown table: one row per segmenter, one column per camera, then mean (or median time)."""
    names = list(res)
    cams = list(next(iter(res.values())))
    lines = ["| segmenter | " + " | ".join(cams) + " | all |", "|---" * (len(cams) + 2) + "|"]
    for name in names:
        vals = [res[name][c][key] for c in cams]
        agg = statistics.median(vals) if key == "seconds" else statistics.fmean(vals)
        cells = [fmt.format(v) for v in vals] + [fmt.format(agg)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim-shot", type=Path, required=True)
    ap.add_argument("--sim-truth", type=Path, required=True, help="the simulator's true masks, <cam>.png")
    ap.add_argument("--p2s-shot", type=Path, default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    segs = segmenters()
    report = {"loadavg_start": Path("/proc/loadavg").read_text().split()[:3]}
    report["sim"] = run_shot(a.sim_shot, segs, a.repeats, a.sim_truth, a.out)
    print("IoU, sim shot\n" + table(report["sim"], "iou", "{:.3f}"))
    print("\nseconds per image, sim shot\n" + table(report["sim"], "seconds", "{:.3f}"))
    print("\nbackend that ran (auto)\n" + "\n".join(
        f"{n}: " + ", ".join(f"{c} {v['backend']}" for c, v in report["sim"][n].items()) for n in segs if n.startswith("auto")))
    if a.p2s_shot:
        report["p2s"] = run_shot(a.p2s_shot, segs, a.repeats, None, a.out)
        print("\nmask area (fraction of the frame), Pose2Sim\n" + table(report["p2s"], "area_fraction", "{:.3f}"))
        print("\nmask top (px from the top), Pose2Sim\n" + table(report["p2s"], "top_px", "{}"))
        print("\nseconds per image, Pose2Sim\n" + table(report["p2s"], "seconds", "{:.3f}"))
    report["loadavg_end"] = Path("/proc/loadavg").read_text().split()[:3]
    print(f"\nload average {report['loadavg_start']} -> {report['loadavg_end']}")
    if a.out:
        contact_sheet(a.sim_shot, a.out / a.sim_shot.name, list(segs), a.out / "sim_sheet.png")
        if a.p2s_shot:
            contact_sheet(a.p2s_shot, a.out / a.p2s_shot.name, list(segs), a.out / "p2s_sheet.png")
        (a.out / "segmenters.json").write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
