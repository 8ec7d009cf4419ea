"""CI runs the README's test command: `.ci/run`'s one command is the README's test block, as
written, so a missing install step in that command shows up in CI."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[1]


def readme_test_command() -> str:
    """The one line of the README's sh block right after "The tests:"."""
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^The tests:\s*```sh\n(.*?)```", text, re.S | re.M)
    assert m, "README.md has no ```sh block after 'The tests:'"
    lines = [ln.strip() for ln in m.group(1).splitlines() if ln.strip()]
    assert len(lines) == 1, f"the README's test block must be one command, got {lines}"
    return lines[0]


def ci_commands() -> list[str]:
    """`.ci/run`'s command lines (no shebang, comments or blank lines)."""
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    assert lines[0].startswith("#!"), ".ci/run needs a shebang"
    return [ln.strip() for ln in lines[1:] if ln.strip() and not ln.strip().startswith("#")]


def test_ci_runs_the_readmes_test_command_from_the_repository_root():
    cmd = readme_test_command()
    lines = ci_commands()
    assert lines[-1] == cmd, f".ci/run's last command is {lines[-1]!r}, the README's test command is {cmd!r}"
    # what comes before it only traces the commands (the log shows what CI ran) and moves to the
    # repository's root
    assert lines[:-1] == ["set -x", 'cd "$(dirname "$0")/.." || exit 1'], lines[:-1]
    script = shlex.split(cmd)
    assert script[0] == "bash" and (ROOT / script[1]).is_file(), f"{cmd!r} must run a script of this repository"
