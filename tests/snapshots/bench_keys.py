"""Record or check the key structure of `freezeframe bench ... --json` outputs.

    python tests/snapshots/bench_keys.py record NAME OUT.json   # add NAME's keys to bench_keys.json
    python tests/snapshots/bench_keys.py check NAME OUT.json    # exit 1 and list the differences

Benchmarks are not part of the test suite (they measure; they take minutes); this file pins what
their JSON holds so a refactor can be checked against a short run of each (docs/ARCHITECTURE.md).
Keys of maps keyed by camera or scene ids are collapsed to ``*``.

The record (2026-12-17, at the commit before the layout change) came from these runs, each with
``--json``; rerun them with ``--subject cylinder`` (the scene of that record) to check:

    freezeframe bench pipeline --runs 1 --cameras 4
    freezeframe bench soak --shots 3 --cameras 3
    freezeframe bench sync --trials 2 --cameras 4
    freezeframe bench geometry --sets sim,dino_sparse_ring --warm-repeat 1 --cameras 4
    freezeframe bench texture --repeats 1 --cameras 4
    freezeframe bench render --frames 10 --cameras 4
    freezeframe bench stereo --data-dir ../shared/data
    freezeframe bench quality --dataset ../shared/data/multiview/dinoSparseRing --holdout dinoSR0008
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

SNAPSHOT = Path(__file__).with_name("bench_keys.json")
ID_LIKE = re.compile(r"^(cam\d+|dinoSR\d+|web-\d+|\d+|[a-z]+\d{2,})$")


def key_paths(value, prefix: str = "") -> set[str]:
    out: set[str] = set()
    if isinstance(value, dict):
        for k, v in value.items():
            name = "*" if ID_LIKE.match(str(k)) else str(k)
            out.add(prefix + name)
            out |= key_paths(v, prefix + name + ".")
    elif isinstance(value, list) and value and isinstance(value[0], dict):
        out |= key_paths(value[0], prefix + "[].")
    return out


def main(argv: list[str]) -> int:
    action, name, path = argv
    keys = sorted(key_paths(json.loads(Path(path).read_text())))
    snap = json.loads(SNAPSHOT.read_text()) if SNAPSHOT.exists() else {}
    if action == "record":
        snap[name] = keys
        SNAPSHOT.write_text(json.dumps(snap, indent=1, sort_keys=True) + "\n")
        return 0
    expected = set(snap[name])
    missing, added = sorted(expected - set(keys)), sorted(set(keys) - expected)
    print(f"{name}: {len(keys)} keys; missing {missing or 'none'}; new {added or 'none'}")
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
