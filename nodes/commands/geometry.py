"""Commands of the geometry worker: ``geometry`` (node), ``sfm`` (offline), ``bench geometry``."""

from __future__ import annotations

from nodes.commands import command
from nodes.commands.rig import add_subject_args
from nodes.runtime import add_node_args

_STAGE_ERRORS = ("pipeline.geometry:GeometryError", "viewsynth.sfm:SfMError", "viewsynth.camera:CalibrationError")


def register(sub, bench_sub) -> None:
    p = sub.add_parser("geometry", help="run the geometry worker: SfM or known calibration, k-means, cylinder and plane proxies")
    add_node_args(p)
    p.add_argument("--calib", metavar="FILE", default=None,
                   help="rig calibration (calibration.json, Middlebury *_par.txt, Qualisys .qca.txt): skip pose estimation")
    p.add_argument("--ignore-shot-calibration", action="store_true",
                   help="run structure from motion even when the host put a calibration.json in the shot")
    p.add_argument("--previous", metavar="SHOT_DIR", default=None,
                   help="the rig's previous shot folder: reuse its poses when no camera moved")
    p.add_argument("--silhouettes", choices=["off", "selfie"], default="off",
                   help="with known poses, add the subject's visual hull from these masks (selfie: "
                        "`freezeframe models install`); for rigs whose cameras are too far apart to match")
    p.add_argument("--once", metavar="SHOT_DIR", default=None,
                   help="process this one shot folder and exit (no Zenoh); prints a JSON summary")
    p.set_defaults(func=command("nodes.geometry", "GeometryConfig",
                                    errors=("nodes.runtime:NodeStartError", *_STAGE_ERRORS)))

    p = sub.add_parser("sfm", help="structure from motion on photos you already have: DIR/calibration.json + DIR/points.ply")
    p.add_argument("images_dir", help="folder of JPEG/PNG photos (camera ids = file stems)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--focal-px", type=float, default=0.0,
                   help="focal length guess in pixels of the full-size photos (default: EXIF, else 1.2 x the longer side)")
    p.add_argument("--max-image-size", type=int, default=1024, help="longer side used for SIFT (downscales larger photos)")
    p.add_argument("--max-features", type=int, default=4096, help="SIFT keypoints per image")
    p.add_argument("--camera-mode", choices=["auto", "shared", "per-image"], default="auto",
                   help="one shared camera model, one per image, or decide from image sizes (default)")
    p.set_defaults(func=command("pipeline.geometry", "SfmConfig", entry="sfm_main",
                                errors=("pipeline.geometry:GeometryError", "viewsynth.sfm:SfMError",
                                        "protocol.errors:ProtocolError", "builtins:ValueError")))

    p = bench_sub.add_parser("geometry", help="geometry on the simulated rig and the shared real sets: errors and seconds")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--sets", default="sim,sceaux_castle,dino_sparse_ring,pose2sim",
                   help="comma-separated subset of sim, sceaux_castle, dino_sparse_ring, pose2sim")
    p.add_argument("--cameras", type=int, default=8, help="simulated cameras")
    p.add_argument("--warm-repeat", type=int, default=3, help="runs of the warm (reused calibration) shot; the median is reported")
    p.add_argument("--data-root", default=None, help="the shared real data (default ../shared/data next to the project)")
    p.add_argument("--out", default=None, help="keep the work folders and overlay images here (default: a temporary folder)")
    add_subject_args(p)  # the sim set's subject
    p.set_defaults(func=command("bench.geometry", "BenchGeometryConfig"))
