"""A ``teleop router`` process on a free loopback port, and test sessions connected to it."""

from __future__ import annotations

import contextlib
import json
import subprocess
from collections.abc import Iterator
from pathlib import Path

import zenoh

from tests.harness import procs
from tests.harness.net import free_port, wait_for


def peer_config(endpoint: str, mode: str = "peer") -> zenoh.Config:
    """A session of ``mode`` connecting to ``endpoint`` only (no multicast scouting)."""
    conf = zenoh.Config()
    for key, value in (("mode", json.dumps(mode)), ("connect/endpoints", json.dumps([endpoint])),
                       ("scouting/multicast/enabled", "false")):
        conf.insert_json5(key, value)
    return conf


def open_session(endpoint: str, timeout: float = 30.0, mode: str = "peer") -> zenoh.Session:
    """A session connected to ``endpoint``, retried while the router starts."""
    box: list[zenoh.Session] = []

    def attempt() -> bool:
        try:
            box.append(zenoh.open(peer_config(endpoint, mode)))
            return True
        except zenoh.ZError:
            return False

    assert wait_for(attempt, timeout, 0.2), f"no router answered on {endpoint}"
    return box[0]


@contextlib.contextmanager
def running_router(log_dir: Path) -> Iterator[tuple[str, subprocess.Popen, zenoh.Session]]:
    """A router on a free port, and a session on it; both closed and reaped on exit."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = procs.start(log_dir, "router", "--listen", endpoint)
    session = None
    try:
        session = open_session(endpoint, mode="client")  # all it sees through the router (stack.py says why)
        yield endpoint, proc, session
    finally:
        if session is not None:
            session.close()
        procs.stop(proc)
