"""What the web tests share: Chromium, progress lines, a collector of payloads, and the stack of
services with ``teleop web`` (lockstep by default) on a fresh loopback port."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from teleop_lab.shared.transport.keys import Keys
from tests.harness.net import free_port, zconf
from tests.harness.procs import ROOT

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]
# The paper's 2-DOF arms with the operator off: the master rests at q = 0 until the gizmo moves it.
SCENARIO = 'base = "paper-2dof-sine"\nduration = 600.0\n[operator]\nkind = "off"\n'

# The paper's 2-DOF arms with the operator off: the master rests at q = 0 until the gizmo moves it.


def step(text: str) -> None:
    """Progress on stdout (pytest -s), so a slow machine shows where the time goes."""
    print(f"[{time.strftime('%H:%M:%S')}] {text}", flush=True)


def wait_for(cond: Callable[[], object], timeout: float, what: str, step: float = 0.05) -> object:
    """Poll ``cond`` (sleeping, never spinning) until it is truthy; fail naming ``what``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


class Collector:
    """Every payload of some keys with its arrival time (the callback only appends)."""

    def __init__(self, session: zenoh.Session, *keys: str) -> None:
        self.items: dict[str, list[tuple[float, bytes]]] = {k: [] for k in keys}
        self._subs = [session.declare_subscriber(k, self._cb(k)) for k in keys]

    def _cb(self, key: str) -> Callable[[zenoh.Sample], None]:
        out = self.items[key]
        return lambda s: out.append((time.time(), s.payload.to_bytes()))

    def undeclare(self) -> None:
        for s in self._subs:
            s.undeclare()


def two_sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """Two peer sessions on loopback: the page's, and a test session that watches and fakes."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = zenoh.open(zconf("-l", ep))
    b = zenoh.open(zconf("-e", ep))
    time.sleep(0.3)
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def fake_proxy(session: zenoh.Session, keys: Keys) -> zenoh.Queryable:
    """A netem stand-in: applies settings, refuses a delay above 1 s like a proxy that says no."""
    settings = {"delay": 0.25, "jitter": 0.0, "loss": 0.0, "seed": 0}

    def on_query(q: zenoh.Query) -> None:
        if q.payload is not None:
            changes = json.loads(q.payload.to_string())
            if changes.get("delay", 0.0) > 1.0:
                q.reply_err(json.dumps({"error": f"delay = {changes['delay']}: too long for this proxy"}))
                return
            settings.update(changes)
        q.reply(keys.netem_config, json.dumps(settings))

    return session.declare_queryable(keys.netem_config, on_query)


def netem_settings(session: zenoh.Session, keys: Keys) -> dict:
    """The proxy's settings, as its ``netem/config`` answers a query without a payload."""
    replies = list(session.get(keys.netem_config, timeout=2.0))
    assert replies and replies[0].ok is not None, replies
    return json.loads(replies[0].ok.payload.to_bytes())


def chromium_or_skip() -> str:
    """Chromium's path; installs Debian's package with the project's script if missing."""
    if not Path(CHROMIUM).exists() and shutil.which("apt-get"):
        subprocess.run(["bash", str(ROOT / "scripts" / "system-deps.sh")], check=False,
                       capture_output=True, timeout=600)
    if not Path(CHROMIUM).exists():
        reason = f"{CHROMIUM} is missing and scripts/system-deps.sh could not install it"
        print(f"SKIP: {reason}")
        pytest.skip(reason)
    pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    return CHROMIUM


def _die_with_parent() -> None:
    # Linux: a child gets SIGTERM if pytest itself is killed, so no service outlives the test.
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class WebStack:
    """Router, netem, slave, master and web as processes on a fresh loopback port.

    ``clock``: netem's, slave's and master's (``lockstep`` by default: the run the page shows is the
    one the experiment computes, at whatever speed the host allows).
    """

    def __init__(self, tmp: Path, clock: str = "lockstep") -> None:
        self.tmp = tmp
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        scenario = tmp / "web-test.toml"
        scenario.write_text(SCENARIO)
        self.procs: list[tuple[str, subprocess.Popen]] = []
        self._start("router", "--listen", self.endpoint)
        time.sleep(0.5)
        common = ["-e", self.endpoint]
        clock_args = ["--clock", clock]
        self._start("netem", *common, *clock_args, "--delay", "0.25")
        self._start("slave", *common, *clock_args, "--scenario", str(scenario))
        self._start("master", *common, *clock_args, "--scenario", str(scenario))
        # 15 Hz instead of 30 and plain lights: the same code paths, far less software rendering
        # for a shared 2-core machine (the environment map's prefiltering alone costs seconds).
        self._start("web", *common, *clock_args, "-m", "client", "--scenario", str(scenario),
                    "--port", str(free_port()), "--rate", "15", "--lighting", "simple",
                    "--record-dir", str(tmp / "rec"))
        self.url = wait_for(self._web_url, 60.0, "teleop web to print its address", step=0.2)

    def _start(self, name: str, *args: str) -> None:
        log = (self.tmp / f"{name}.log").open("w")
        p = subprocess.Popen([sys.executable, "-m", "teleop_lab.shared.cli", name, *args], cwd=ROOT, stdout=log,
                             stderr=subprocess.STDOUT, preexec_fn=_die_with_parent)
        self.procs.append((name, p))

    def _web_url(self) -> str | None:
        for name, p in self.procs:
            assert p.poll() is None, f"{name} exited early:\n{self.log(name)}"
        m = re.search(r"serving (http://\S+)", self.log("web"))
        return m.group(1) if m else None

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()

    def stop(self) -> None:
        for _, p in reversed(self.procs):
            p.terminate()
        for name, p in reversed(self.procs):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                print(f"{name} did not stop on SIGTERM")


