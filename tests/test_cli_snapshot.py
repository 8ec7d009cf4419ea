"""The CLI's surface, pinned: every command, flag, choice and default of the argparse tree.

A refactor must leave this unchanged; a deliberate change of the CLI regenerates the snapshot
(``FREEZEFRAME_UPDATE_SNAPSHOT=1 pytest tests/test_cli_snapshot.py``) and shows up in review as
a diff of ``tests/snapshots/cli.json``.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import pytest

from nodes.cli import build_parser

pytestmark = pytest.mark.unit

SNAPSHOT = Path(__file__).parent / "snapshots" / "cli.json"
# Defaults read from the environment at parse-build time; pinned by name, not value.
ENV_DEFAULTS = {"rig", "data", "recording_id"}


def _default(action: argparse.Action):
    value = action.default
    if action.dest in ENV_DEFAULTS:
        return "<env>"
    if value is argparse.SUPPRESS:
        return "<suppress>"
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, (str, int, float, bool, list)) or value is None:
        return value
    return repr(value)


def describe(parser: argparse.ArgumentParser) -> dict:
    """{option strings or dest: {dest, nargs, choices, default, required, type}} plus subcommands."""
    out: dict = {"options": {}, "commands": {}}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                out["commands"][name] = describe(child)
            continue
        if isinstance(action, argparse._HelpAction):
            continue
        key = ",".join(action.option_strings) or action.dest
        out["options"][key] = {
            "dest": action.dest,
            "kind": type(action).__name__,
            "nargs": action.nargs,
            "choices": list(action.choices) if action.choices is not None else None,
            "default": _default(action),
            "required": action.required,
            "type": getattr(action.type, "__name__", None) if action.type else None,
        }
    return out


def test_cli_surface_unchanged():
    current = describe(build_parser())
    if os.environ.get("FREEZEFRAME_UPDATE_SNAPSHOT") or not SNAPSHOT.exists():
        SNAPSHOT.parent.mkdir(exist_ok=True)
        SNAPSHOT.write_text(json.dumps(current, indent=1, sort_keys=True) + "\n")
    expected = json.loads(SNAPSHOT.read_text())
    now, was = _flatten(current), _flatten(expected)
    changes = sorted(f"{k}: {was.get(k, '<absent>')!r} -> {now.get(k, '<absent>')!r}"
                     for k in set(now) | set(was) if now.get(k) != was.get(k))
    assert not changes, "the CLI changed (if deliberate, regenerate tests/snapshots/cli.json):\n" + "\n".join(changes)


def _flatten(tree: dict, prefix: str = "") -> dict[str, object]:
    """``{"camera --fps.default": 30.0, ...}``: one entry per command, option and property."""
    out: dict[str, object] = {}
    for option, props in tree["options"].items():
        for prop, value in props.items():
            out[f"{prefix}{option}.{prop}"] = value
    for name, child in tree["commands"].items():
        out[f"{prefix}{name}"] = "<command>"
        out.update(_flatten(child, f"{prefix}{name} "))
    return out
