"""compose.yaml and the Dockerfile, checked without a Docker engine.

A real compose implementation (Debian's ``docker-compose``, or the ``docker compose`` plugin)
must accept the file (``config`` validates it against the compose specification's schema and
resolves the anchors); without one that test skips and says why. Every service's command must be
a valid invocation of our CLI (``nodes.cli.build_parser``), with a Zenoh config that builds and a
``--rerun`` value that parses, and the services must form the rig the file promises.
"""

from __future__ import annotations

import shutil
import subprocess
import tomllib
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml", reason="PyYAML is needed to read compose.yaml")

from nodes.cli import build_parser  # noqa: E402
from nodes.runtime import parse_rerun_option, zenoh_config  # noqa: E402

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "compose.yaml"
SERVICES = {"host", "cam0", "cam1", "cam2", "cam3", "geometry", "texture", "renderer", "shoot"}
SERVER_SIDE = {"host", "geometry", "texture", "renderer", "shoot"}


def compose_tool() -> list[str] | None:
    """A compose implementation that runs here: ``docker-compose`` or the ``docker compose`` plugin."""
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    if shutil.which("docker"):
        probe = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True, timeout=30)
        if probe.returncode == 0:
            return ["docker", "compose"]
    return None


def raw_services() -> dict:
    return yaml.safe_load(COMPOSE.read_text())["services"]


def parse(cmd: list[str]):
    try:
        return build_parser().parse_args([str(c) for c in cmd])
    except SystemExit as exc:  # argparse printed why on stderr
        pytest.fail(f"`freezeframe {' '.join(map(str, cmd))}` is not a valid invocation (exit {exc.code})")


@pytest.fixture(scope="module")
def resolved() -> dict:
    tool = compose_tool()
    if tool is None:
        reason = "no compose implementation (apt-get install docker-compose); compose.yaml not validated"
        print(reason)
        pytest.skip(reason)
    out = subprocess.run([*tool, "-f", str(COMPOSE), "--profile", "tools", "config"], capture_output=True,
                         text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, f"{' '.join(tool)} config rejected compose.yaml:\n{out.stderr}"
    return yaml.safe_load(out.stdout)


def test_compose_implementation_accepts_the_file(resolved):
    services = resolved["services"]
    assert set(services) == SERVICES
    for name, svc in services.items():
        assert svc["image"] == "freezeframe:local", name
        assert Path(svc["build"]["context"]).resolve() == ROOT, name
    # What compose will run is what the file says (anchors and merges resolved the same way).
    raw = raw_services()
    for name, svc in services.items():
        assert [str(c) for c in svc["command"]] == [str(c) for c in raw[name]["command"]], name
    assert "ffdata" in resolved["volumes"]
    assert "7447" in str(services["host"]["ports"])


def test_every_service_command_is_a_valid_cli_invocation():
    services = raw_services()
    assert set(services) == SERVICES
    parsed = {}
    for name, svc in services.items():
        args = parse(svc["command"])
        assert callable(getattr(args, "func", None)), name
        zenoh_config(args)                       # the Zenoh options build a config
        parse_rerun_option(args.rerun)            # the Rerun option is one of its forms
        parsed[name] = args
    host = parsed["host"]
    assert host.command == "host" and host.mode == "router" and host.listen == ["tcp/0.0.0.0:7447"]
    cams = [parsed[f"cam{i}"] for i in range(4)]
    assert all(c.command == "camera" and c.source == "sim" and c.sim_cameras == 4 for c in cams)
    assert sorted(c.sim_index for c in cams) == [0, 1, 2, 3]
    assert all(c.preview_s > 0 for c in cams)
    assert parsed["texture"].segmenter == "geometry"
    for name in ("geometry", "texture", "renderer", "shoot"):
        assert parsed[name].command == name
    for name, args in parsed.items():
        if name != "host":
            assert args.mode == "client" and args.connect == ["tcp/host:7447"], name
    for name in SERVER_SIDE:
        assert parsed[name].data == "/data", name
        assert "ffdata:/data" in services[name]["volumes"], name
    # Node ids: explicit where there is one of a kind, from the container for scalable texture workers.
    assert parsed["texture"].node_id is None
    assert parsed["geometry"].node_id == "geometry" and parsed["renderer"].node_id == "renderer"


def test_every_service_is_commented_with_its_keys():
    text = COMPOSE.read_text()
    lines = text.splitlines()
    for name in ("host", "cam0", "geometry", "texture", "renderer", "shoot"):
        at = lines.index(f"  {name}:")
        comment = []
        for line in reversed(lines[:at]):
            if not line.strip().startswith("#"):
                break
            comment.append(line)
        block = " ".join(comment)
        assert "publishes" in block and "subscribes" in block, f"service {name} lacks its keys comment"


def test_dockerfile_builds_one_image_for_every_service():
    text = (ROOT / "Dockerfile").read_text()
    instructions = [line.split(None, 1) for line in text.splitlines() if line and not line.startswith((" ", "#"))]
    first = next(i for i in instructions if i[0] == "FROM")
    assert first[1].strip() == "python:3.11-slim"
    assert 'pip install "/src[all]"' in text
    assert "RUN freezeframe models install" in text
    assert ["ENTRYPOINT", '["freezeframe"]'] in instructions
    # The build context keeps what `pip install` needs.
    ignored = {line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#")}
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    needed = {"pyproject.toml", project["project"]["readme"]}
    needed |= {p.split(".")[0] for p in project["tool"]["setuptools"]["packages"]}
    assert not needed & ignored, needed & ignored
