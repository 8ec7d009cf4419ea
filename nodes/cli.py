"""freezeframe: a casual bullet-time rig over Zenoh, and two-view novel view synthesis.

Each area of the product registers its commands from a light module in
``nodes/commands/``; a command's handler imports its node or algorithm module only
when it runs, so ``freezeframe camera`` on a Raspberry Pi never imports pycolmap,
onnxruntime or rerun-sdk.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# Before numpy loads OpenBLAS: its threads make the small (N, 3) @ (3, 3) products of the
# pipeline slower, not faster, on a shared machine (70 k points: 43 -> 7.9 ms wall, 2 cores).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# Area modules, each with ``register(sub, bench_sub)``.
COMMAND_MODULES = [
    "nodes.commands.rig",
    "nodes.commands.geometry",
    "nodes.commands.texture",
    "nodes.commands.render",
    "nodes.commands.stereo",
    "nodes.commands.web",
    "nodes.commands.security",
]


from nodes.errors import UserError  # noqa: F401  (re-exported: handlers raise nodes.cli.UserError)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="freezeframe", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    bench = sub.add_parser("bench", help="benchmarks (speed and accuracy, printed as a table or --json)")
    bench_sub = bench.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # an area not written yet
                continue
            raise
        module.register(sub, bench_sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s.%(msecs)03d %(levelname).1s %(name)s: %(message)s",  # ms: a rig's stages from its logs
        datefmt="%H:%M:%S",
    )
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"freezeframe {args.command}: error: {exc}", file=sys.stderr)
        return exc.code
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
