"""Starting and stopping the rig's processes (demo, benchmarks, process-level tests)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def freezeframe_cmd(*args: str) -> list[str]:
    """The CLI as a subprocess command (the same interpreter, no reliance on PATH)."""
    return [sys.executable, "-m", "nodes", *args]


def stop_process(p: subprocess.Popen, timeout_s: float = 8.0) -> int | None:
    """SIGTERM to the process group of ``p`` (started with ``start_new_session``), SIGKILL after
    ``timeout_s``; returns its exit code."""
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=5)
    return p.returncode


class ProcessGroup:
    """Processes started together and stopped together (also on Ctrl-C)."""

    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, cmd: list[str], env: dict | None = None) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "ab")
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}, start_new_session=True)
        log.close()
        self.procs[name] = proc
        return proc

    def alive(self, name: str) -> bool:
        p = self.procs.get(name)
        return p is not None and p.poll() is None

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs.get(name)
        if p is not None and p.poll() is None:
            os.killpg(p.pid, sig)
            p.wait(timeout=10)

    def stop(self, name: str, timeout_s: float = 8.0) -> int | None:
        p = self.procs.get(name)
        return None if p is None else stop_process(p, timeout_s)

    def stop_all(self, timeout_s: float = 8.0) -> None:
        # Stop the leaves first (cameras, workers), the host last.
        for name in sorted(self.procs, key=lambda n: n == "host"):
            self.stop(name, timeout_s)

    def log_tail(self, name: str, lines: int = 20) -> str:
        path = self.log_dir / f"{name}.log"
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) if path.exists() else ""

    def __enter__(self) -> "ProcessGroup":
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()


def port_listening(endpoint: str) -> bool:
    """True when something accepts TCP connections at ``tcp/<host>:<port>``."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex((host, int(port))) == 0


def wait_for(predicate, timeout_s: float, interval_s: float = 0.1) -> bool:
    until = time.monotonic() + timeout_s
    while time.monotonic() < until:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())
