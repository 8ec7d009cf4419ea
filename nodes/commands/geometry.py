"""Commands of the geometry worker: ``geometry`` (node), ``sfm`` (offline), ``bench geometry``."""

from __future__ import annotations

import argparse

from nodes.runtime import add_node_args


def _geometry(args: argparse.Namespace) -> int:
    from nodes.cli import UserError
    from nodes.geometry import GeometryError, main
    from nodes.runtime import NodeStartError
    from viewsynth.camera import CalibrationError
    from viewsynth.sfm import SfMError

    try:
        return main(args)
    except (NodeStartError, GeometryError, SfMError, CalibrationError) as exc:
        raise UserError(str(exc), 1) from None


def _sfm(args: argparse.Namespace) -> int:
    import json

    from nodes.cli import UserError
    from nodes.geometry import GeometryError, sfm_folder
    from protocol.errors import ProtocolError
    from viewsynth.sfm import SfMError

    shared = {"auto": None, "shared": True, "per-image": False}[args.camera_mode]
    try:
        geo = sfm_folder(args.images_dir, args.out, focal_px=args.focal_px, max_image_size=args.max_image_size,
                         shared_camera=shared, max_features=args.max_features)
    except (GeometryError, SfMError, ProtocolError, ValueError) as exc:
        raise UserError(str(exc), 1) from None
    print(json.dumps({"out": str(args.out), "registered": sorted(geo.cameras), "dropped": geo.dropped,
                      "points": int(len(geo.points)), "reprojection_error_px": round(geo.reprojection_error_px, 3),
                      "layout": geo.layout, "order": geo.order, "stages_s": geo.stages_s}))
    return 0


def _bench(args: argparse.Namespace) -> int:
    from nodes.bench_geometry import main

    return main(args)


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
    p.set_defaults(func=_geometry)

    p = sub.add_parser("sfm", help="structure from motion on photos you already have: DIR/calibration.json + DIR/points.ply")
    p.add_argument("images_dir", help="folder of JPEG/PNG photos (camera ids = file stems)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--focal-px", type=float, default=0.0,
                   help="focal length guess in pixels of the full-size photos (default: EXIF, else 1.2 x the longer side)")
    p.add_argument("--max-image-size", type=int, default=1024, help="longer side used for SIFT (downscales larger photos)")
    p.add_argument("--max-features", type=int, default=4096, help="SIFT keypoints per image")
    p.add_argument("--camera-mode", choices=["auto", "shared", "per-image"], default="auto",
                   help="one shared camera model, one per image, or decide from image sizes (default)")
    p.set_defaults(func=_sfm)

    p = bench_sub.add_parser("geometry", help="geometry on the simulated rig and the shared real sets: errors and seconds")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--sets", default="sim,sceaux_castle,dino_sparse_ring,pose2sim",
                   help="comma-separated subset of sim, sceaux_castle, dino_sparse_ring, pose2sim")
    p.add_argument("--cameras", type=int, default=8, help="simulated cameras")
    p.add_argument("--warm-repeat", type=int, default=3, help="runs of the warm (reused calibration) shot; the median is reported")
    p.add_argument("--data-root", default=None, help="the shared real data (default ../shared/data next to the project)")
    p.add_argument("--out", default=None, help="keep the work folders and overlay images here (default: a temporary folder)")
    p.set_defaults(func=_bench)
