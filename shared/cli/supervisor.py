"""The processes of ``teleop demo``: start them, restart one that dies, stop them all.

The demo supervises its services as the compose stack's ``restart: unless-stopped`` does its
containers: a service that exits while the demo runs is started again after a backoff (0.5 s,
doubling to 8 s with each crash in the last minute), :data:`MAX_RESTARTS` times within
:data:`WINDOW_S` seconds; the next crash of that service ends the demo. While a service is down,
the others go on by their own rules: the slave, hearing no master, holds by its watchdog (and on
the lockstep clock nobody steps); when the service is back they resume by themselves.

A restarted recorder writes to a new file beside the first (``run.mcap``, then ``run.1.mcap``, ...):
a restart never overwrites what was recorded.
"""

from __future__ import annotations

import ctypes
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

# SIGTERM to SIGKILL. A service has closed its session ~10 ms after SIGTERM; what follows is the
# interpreter's teardown (0.3-1 s on a loaded 2-core machine, module GC), harmless to cut short. 1 s
# leaves room in the 2 s budget for the kill, the reaping and the demo's own exit.
GRACE_S = 1.0
#: A service is restarted at most this many times within :data:`WINDOW_S`; its next crash ends the demo.
MAX_RESTARTS = 5
WINDOW_S = 60.0
#: The wait before a restart: FIRST_BACKOFF_S after the first crash in the window, doubling, at most MAX_BACKOFF_S.
FIRST_BACKOFF_S = 0.5
MAX_BACKOFF_S = 8.0

_print_lock = threading.Lock()


def say(name: str, text: str) -> None:
    with _print_lock:  # one line at a time: several forwarder threads share stdout
        print(f"[{name}] {text}", flush=True)


_libc = ctypes.CDLL(None) if sys.platform == "linux" else None


def _child_setup() -> None:
    # Linux: the child gets SIGTERM if the demo dies without cleaning up (even by SIGKILL): no orphans.
    if _libc is not None:
        _libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass
class Child:
    """One service: its program (``teleop NAME ARGS``), and the process running it now."""

    name: str
    args: list[str]
    proc: subprocess.Popen
    forwarder: threading.Thread
    url_seen: threading.Event | None = None


def spawn(name: str, args: list[str], url_seen: threading.Event | None = None) -> Child:
    """Start ``teleop NAME ARGS`` in its own process group; its output forwarded as ``[NAME] ...``."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "teleop_lab.shared.cli", name, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True, env=env,
                            start_new_session=True, preexec_fn=_child_setup)

    def forward() -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            say(name, line.rstrip().removeprefix(f"[{name}] "))  # the services' own log format names them
            if url_seen is not None and not url_seen.is_set() and (m := re.search(r"https?://\S+", line)):
                url_seen.set()
                say("demo", f"web UI at {m.group(0)}")

    thread = threading.Thread(target=forward, name=f"log {name}", daemon=True)
    thread.start()
    return Child(name, list(args), proc, thread, url_seen)



def stop_all(children: list[Child]) -> None:
    """SIGTERM every process group, SIGKILL what is left after ``GRACE_S``, reap everything."""
    # After SIGKILL, wait for the kernel to finish them (bounded, in case one is stuck in the kernel).
    for sig, wait_s in ((signal.SIGTERM, GRACE_S), (signal.SIGKILL, 3.0)):
        for c in children:
            if c.proc.poll() is None:
                try:
                    os.killpg(c.proc.pid, sig)
                except ProcessLookupError:
                    pass
        end = time.monotonic() + wait_s
        for c in children:
            try:
                c.proc.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                say("demo", f"{c.name} still running {wait_s:g} s after {sig.name}"
                            + (": killing it" if sig == signal.SIGTERM else ""))
    for c in children:
        c.forwarder.join(0.3)


def dead(children: list[Child]) -> Child | None:
    """The first child that has exited, if any."""
    return next((c for c in children if c.proc.poll() is not None), None)


@dataclass
class RestartPolicy:
    """When to start a crashed service again, and when to give up on it (times in seconds).

    A pure rule over the crash times of one service: no process, no clock of its own.
    """

    max_restarts: int = MAX_RESTARTS
    window_s: float = WINDOW_S
    first_backoff_s: float = FIRST_BACKOFF_S
    max_backoff_s: float = MAX_BACKOFF_S
    crashes: deque[float] = field(default_factory=deque)

    def crashed(self, t: float) -> float | None:
        """Record a crash at ``t``: the backoff before the restart, or None to give up."""
        self.crashes.append(t)
        while self.crashes and self.crashes[0] <= t - self.window_s:
            self.crashes.popleft()
        n = len(self.crashes)
        if n > self.max_restarts:
            return None
        return min(self.first_backoff_s * 2.0 ** (n - 1), self.max_backoff_s)


def next_record_path(first: str, restarts: int) -> str:
    """The file a recorder restarted ``restarts`` times writes: ``run.mcap`` → ``run.1.mcap`` → ..."""
    p = Path(first)
    return str(p.with_name(f"{p.stem}.{restarts}{p.suffix}")) if restarts else first


class Supervisor:
    """The demo's services: restarts one that dies (unless ``restart`` is off), gives up as stated.

    :meth:`poll` is called from the demo's loops, ten or more times a second; it reaps, waits out
    the backoff and restarts, without blocking.
    """

    def __init__(self, restart: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        self.children: list[Child] = []
        self.restart = restart
        self.clock = clock
        self.policies: dict[str, RestartPolicy] = {}
        self.due: dict[str, float] = {}  # name -> when its restart is due
        self.restarts: dict[str, int] = {}
        self.failure: str | None = None

    def start(self, name: str, args: list[str], url_seen: threading.Event | None = None) -> Child:
        child = spawn(name, args, url_seen)
        self.children.append(child)
        say("demo", f"started {name} (pid {child.proc.pid})")
        return child

    @property
    def total_restarts(self) -> int:
        return sum(self.restarts.values())

    def poll(self) -> str | None:
        """Restart what died and is due; the reason the demo must stop, if it must."""
        if self.failure is not None:
            return self.failure
        now = self.clock()
        for c in self.children:
            status = c.proc.poll()
            if status is None or c.name in self.due:
                continue
            if not self.restart:
                self.failure = f"{c.name} exited unexpectedly (status {status}): stopping all (--no-restart)"
                return self.failure
            backoff = self.policies.setdefault(c.name, RestartPolicy()).crashed(now)
            if backoff is None:
                p = self.policies[c.name]
                self.failure = (f"{c.name} exited (status {status}), its crash {p.max_restarts + 1} within "
                                f"{p.window_s:g} s (restarted {p.max_restarts} times): giving up, stopping all")
                return self.failure
            self.due[c.name] = now + backoff
            n = len(self.policies[c.name].crashes)
            say("demo", f"{c.name} exited unexpectedly (status {status}): restarting it in {backoff:g} s "
                        f"(crash {n} within {WINDOW_S:g} s; the demo gives up at crash {MAX_RESTARTS + 1})")
        for name, t in list(self.due.items()):
            if now >= t:
                del self.due[name]
                self._restart(name)
        return None

    def _restart(self, name: str) -> None:
        i, old = next((i, c) for i, c in enumerate(self.children) if c.name == name)
        old.forwarder.join(0.3)
        n = self.restarts[name] = self.restarts.get(name, 0) + 1
        args = list(old.args)
        if name == "record":  # never overwrite what the first recorder wrote
            j = args.index("--out") + 1
            args[j] = next_record_path(old.args[j], n)
        self.children[i] = spawn(name, args, old.url_seen)
        self.children[i].args = old.args  # the next restart numbers from the first file's name
        extra = f", writing {args[args.index('--out') + 1]}" if name == "record" else ""
        say("demo", f"restarted {name} (pid {self.children[i].proc.pid}, restart {n}){extra}")

    def stop_all(self) -> None:
        stop_all(self.children)
