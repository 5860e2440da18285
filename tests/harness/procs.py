"""Starting ``teleop`` programs as real processes, each in its own process group, and ending them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Protocol

from tests.harness.forkserver import killpg

ROOT = Path(__file__).resolve().parents[2]


class Process(Protocol):
    """What the harness uses of a started service: a :class:`subprocess.Popen`, or a fork of
    :mod:`tests.harness.forkserver`."""

    pid: int
    args: Any

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int: ...


def start(log_dir: Path, name: str, *args: str, command: str | None = None,
          env: dict[str, str] | None = None) -> subprocess.Popen:
    """``teleop <command or name> args...``, its output appended to ``log_dir/<name>.log``."""
    with open(log_dir / f"{name}.log", "ab") as log:
        return subprocess.Popen([sys.executable, "-m", "teleop_lab.shared.cli", command or name, *args], cwd=ROOT,
                                stdout=log, stderr=log, start_new_session=True,
                                env=None if env is None else {**os.environ, **env})


def log_lines(log_dir: Path, name: str) -> list[str]:
    path = log_dir / f"{name}.log"
    return path.read_text(errors="replace").splitlines() if path.exists() else []


def signal_group(proc: Process, sig: int) -> None:
    """``sig`` to the process group of ``proc`` (a fork in a container: through its fork server)."""
    send = getattr(proc, "signal_group", None)
    if send is not None:
        send(sig)
    else:
        killpg(proc.pid, sig)


def kill(proc: Process, sig: int = signal.SIGKILL) -> None:
    """Send ``sig`` to the process group of ``proc`` (if it still runs) and reap it."""
    if proc.poll() is None:
        signal_group(proc, sig)
    proc.wait()


def stop(proc: Process, timeout: float = 10.0) -> int:
    """SIGTERM, then SIGKILL after ``timeout`` s; returns the exit status."""
    return stop_all([proc], timeout)[0]


def stop_all(procs: list[Process], timeout: float = 10.0) -> list[int]:
    """SIGTERM to every one at once, then SIGKILL to any still running ``timeout`` s later; their exit statuses.

    At once: each takes a fraction of a second to close its session, and one after the other they add up.
    """
    terminate_all(procs)
    deadline = time.monotonic() + timeout
    for proc in procs:
        try:
            proc.wait(max(deadline - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            kill(proc)
    return [proc.returncode for proc in procs]


def terminate_all(procs: list[Process]) -> None:
    """SIGTERM to every one still running, without waiting for any."""
    for proc in procs:
        if proc.poll() is None:
            signal_group(proc, signal.SIGTERM)


def end_by_stdin(proc: subprocess.Popen, timeout: float = 30.0) -> int:
    """Close ``proc``'s stdin (the end of its input is its signal to end), wait for it, kill it after
    ``timeout`` s; its exit status."""
    if proc.stdin is not None:
        proc.stdin.close()
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def services_on_port(port: int) -> list[int]:
    """Pids of the ``teleop`` services started for router ``port`` (their command lines name the endpoint)."""
    out = subprocess.run(["pgrep", "-f", f"shared.cli .*127.0.0.1:{port}"], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]
