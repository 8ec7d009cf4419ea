"""Commands of the rig's reliability and security: security init, bench soak."""

from __future__ import annotations

import argparse

from nodes.commands import command
from nodes.commands.rig import add_subject_args


def _security_init(args: argparse.Namespace) -> int:
    from nodes.commands import config_from_args
    from nodes.errors import UserError
    from nodes.security import SecurityError, SecurityInitConfig, init_main

    try:
        return init_main(config_from_args(SecurityInitConfig, args))
    except (SecurityError, ValueError) as exc:  # a bad request: exit 2, as argparse's own errors
        raise UserError(str(exc), 2) from None


def register(sub, bench_sub) -> None:
    p = sub.add_parser("security", help="TLS, passwords and access control for a rig on a shared LAN")
    ssub = p.add_subparsers(dest="security", metavar="ACTION", required=True)
    q = ssub.add_parser("init", help="generate a CA, the router certificate, passwords and every node's Zenoh config")
    q.add_argument("--dir", required=True, help="output folder")
    q.add_argument("--rig", default="rig", help="rig id (the access rules cover ff/<rig>/)")
    q.add_argument("--cameras", default="8", help="camera count (cam00..) or comma-separated camera ids (default 8)")
    q.add_argument("--host", action="append", default=[], metavar="NAME_OR_IP",
                   help="the host's LAN name or IP for its certificate (repeatable; localhost and 127.0.0.1 are added)")
    q.add_argument("--connect-host", default=None,
                   help="the name or IP the nodes connect to (default: the first --host)")
    q.add_argument("--port", type=int, default=7447, help="the router's TLS port (default 7447)")
    q.add_argument("--force", action="store_true", help="replace an existing CA in --dir")
    q.set_defaults(func=_security_init)

    p = bench_sub.add_parser("soak",
                             help="many shots in a row on the simulated rig: completion, memory, sync over time")
    p.add_argument("--shots", type=int, default=100)
    p.add_argument("--cameras", type=int, default=6)
    p.add_argument("--profile", default="congested", help="simulated network: none, lan, wifi, congested")
    p.add_argument("--interval-s", type=float, default=0.5, help="pause between a shot's end and the next request")
    p.add_argument("--sim-size", type=int, nargs=2, default=[640, 480], metavar=("W", "H"))
    p.add_argument("--keep", type=int, default=0, help="host --keep (0 = keep all)")
    p.add_argument("--data", default=None, help="data folder (default: a temporary one)")
    p.add_argument("--memory-at", type=int, nargs="+", default=[10, 100], help="shot numbers to sample RSS at")
    p.add_argument("--json", action="store_true", help="print the full result as JSON")
    p.add_argument("--out", default=None, help="also write the JSON result to this file")
    add_subject_args(p)
    p.set_defaults(func=command("bench.soak", "BenchSoakConfig"))
