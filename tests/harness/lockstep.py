"""Lockstep runs of the separate services (netem, master, slave) through a real router.

Several cases run at once, each under its own key prefix, so that one run steps while another waits
on a hop or its services close their sessions. Every case's master and slave messages are kept as the
bytes that crossed Zenoh, to be compared with the in-process loop's.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import zenoh

from teleop_lab.shared.codec import encode
from teleop_lab.shared.factory import CONTROLLERS, delay_profile
from teleop_lab.shared.loop import build
from teleop_lab.shared.scenario import Scenario, builtin_names, load
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.lockstep import SeqStream
from tests.harness import forkserver, procs


@dataclass(frozen=True)
class Case:
    """A scenario with a controller and overrides (``duration``, ``channel.*``, ``seed``)."""

    scenario: str
    controller: str
    overrides: tuple[tuple[str, object], ...] = ()

    def load(self) -> Scenario:
        return load(self.scenario, {"controller": self.controller, **dict(self.overrides)})

    @property
    def id(self) -> str:
        extra = ",".join(f"{k.removeprefix('channel.')}={v}" for k, v in self.overrides if k != "duration")
        return f"{self.scenario}-{self.controller}" + (f"[{extra}]" if extra else "")


DURATION = 0.4  # s: past the start-up hold and a 50 ms delay; every law has acted
JITTER_LOSS = (("channel.jitter", 0.02), ("channel.loss", 0.05))


def matrix_cases() -> list[Case]:
    """Every built-in scenario with every law at a constant delay, and the same with 20 ms jitter
    and 5 % loss; then split, ramped and sine delays."""
    out = []
    for name in builtin_names():
        # The scenario's delay, capped so that the short run sees the slave follow; paper-1dof keeps
        # T = 0, which steps the sites one after the other within a step.
        delay = min(load(name).channel.delay, 0.05)
        base = (("duration", DURATION), ("channel.delay", delay))
        for c in CONTROLLERS:
            out += [Case(name, c, base), Case(name, c, base + JITTER_LOSS)]
    # The paper's T1 != T2: each direction its own delay, also with jitter and loss.
    split = (("duration", DURATION), ("channel.delay_forward", 0.05), ("channel.delay_back", 0.02))
    # A delay that changes in time: a ramp that rises and falls (a falling delay queues messages),
    # and a sine about 30 ms on the slave's messages only, jitter and loss on top.
    ramps = (("duration", DURATION), ("channel.delay", 0.03), ("channel.profile.kind", "ramps"),
             ("channel.profile.points", ((0.0, 0.01), (0.2, 0.06), (0.3, 0.005))))
    sine = (("duration", DURATION), ("channel.delay", 0.03), ("channel.delay_forward", 0.02),
            ("channel.profile.kind", "sine"), ("channel.profile.amplitude", 0.02),
            ("channel.profile.frequency_hz", 5.0))
    return out + [Case("paper-2dof-random", "ismc", split), Case("paper-2dof-random", "ismc", split + JITTER_LOSS),
                  Case("paper-2dof-random", "ismc", ramps), Case("paper-2dof-random", "wave", sine + JITTER_LOSS)]


def netem_args(sc: Scenario) -> list[str]:
    """The proxy's flags for a scenario's channel, seed, period and duration, in lockstep."""
    c = sc.channel
    profile = delay_profile(sc)
    return ["--clock", "lockstep", "--delay", repr(c.delay),
            *(["--delay-forward", repr(c.delay_forward)] if c.delay_forward is not None else []),
            *(["--delay-back", repr(c.delay_back)] if c.delay_back is not None else []),
            *(["--profile", json.dumps(profile.as_dict())] if profile is not None else []),
            "--jitter", repr(c.jitter), "--loss", repr(c.loss),
            "--seed", str(sc.seed), "--dt", repr(sc.dt), "--duration", repr(sc.duration)]


def site_args(case: Case) -> list[str]:
    sc = case.load()
    return ["--clock", "lockstep", "--scenario", case.scenario, "--controller", case.controller,
            "--seed", str(sc.seed)]


def in_process(case: Case) -> tuple[list[bytes], list[bytes]]:
    """The in-process loop's messages of ``case``, encoded as the services encode theirs."""
    sc = case.load()
    loop, ms, ss = build(sc), [], []
    for k in range(int(round(sc.duration / sc.dt))):
        m, s, _ = loop.step(k * sc.dt)
        ms.append(encode(m))
        ss.append(encode(s))
    return ms, ss


class Sites(Protocol):
    """Where a run's three services start, and how the test hears the sites' messages."""

    def start(self, prefix: str, name: str, args: list[str]) -> procs.Process:
        """Start ``teleop <name>`` for the run under ``prefix`` with ``args`` (its transport flags added)."""
        ...

    def subscribe(self, key: str, stream: SeqStream) -> Callable[[], None]:
        """Feed ``stream`` every message on ``key``; returns what undeclares it."""
        ...


class HostSites:
    """The services as forks of this host's fork server, on one router; this test's session listens."""

    def __init__(self, session: zenoh.Session, endpoint: str, log_dir: Path) -> None:
        self.session, self.endpoint, self.log_dir = session, endpoint, log_dir

    def start(self, prefix: str, name: str, args: list[str]) -> procs.Process:
        return forkserver.start(self.log_dir / prefix, name, "-e", self.endpoint, "--prefix", prefix, *args)

    def subscribe(self, key: str, stream: SeqStream) -> Callable[[], None]:
        return self.session.declare_subscriber(key, stream).undeclare


@dataclass
class Run:
    case: Case
    prefix: str
    steps: int
    master: SeqStream = field(default_factory=SeqStream)
    slave: SeqStream = field(default_factory=SeqStream)
    procs: list[procs.Process] = field(default_factory=list)
    unsubscribe: list[Callable[[], None]] = field(default_factory=list)
    error: str = ""
    codes: list[int] = field(default_factory=list)  # the exit statuses of netem, slave and master
    started: float = field(default_factory=time.monotonic)
    progress: tuple[int, float] = (0, 0.0)  # (messages seen, when that count was first seen)
    stop_by: float = 0.0  # when its services, sent SIGTERM, are killed if still running

    def done(self) -> bool:
        return len(self.master) >= self.steps and len(self.slave) >= self.steps

    def stalled(self, now: float, stall_s: float) -> bool:
        """No new message for ``stall_s`` (wall clock; since the start while none came)."""
        count = len(self.master) + len(self.slave)
        if count != self.progress[0] or self.progress[1] == 0.0:
            self.progress = (count, now if count else self.started)
        return now - self.progress[1] > stall_s


def run_cases(sites: Sites, cases: list[Case], *, parallel: int = 3, stall_s: float = 120.0,
              stop_s: float = 10.0) -> dict[Case, Run]:
    """Run every case in lockstep (``parallel`` at a time) and return what each published.

    A run is given up (its ``error`` says how far it got) only when one of its processes exits or
    no message of it came for ``stall_s`` of wall time: a slow host makes the matrix slower, never
    red (the services' start-up is counted in that span). A finished run's services are sent
    SIGTERM and the next run starts at once; each gets ``stop_s`` to exit before SIGKILL (a stop
    takes ~0.2 s, mostly closing the session: waited for in turn, that was half the matrix's time).
    """
    pending, running, stopping, finished = list(cases), [], [], {}
    i = 0
    while pending or running or stopping:
        while pending and len(running) < parallel:
            running.append(_start(sites, pending.pop(0), f"ls{i}"))
            i += 1
        time.sleep(0.02)
        now = time.monotonic()
        for run in list(running):
            dead = [p for p in run.procs if p.poll() is not None]
            if run.done() or dead or run.stalled(now, stall_s):
                if not run.done():
                    why = f"exited: {[p.args[3] for p in dead]}" if dead else f"no message for {stall_s:g} s"
                    run.error = f"{len(run.master)}/{run.steps} master and {len(run.slave)} slave messages; {why}"
                procs.terminate_all(run.procs)
                run.stop_by = now + stop_s
                running.remove(run)
                stopping.append(run)
        for run in list(stopping):
            if now > run.stop_by or all(p.poll() is not None for p in run.procs):
                for p in run.procs:
                    if p.poll() is None:
                        procs.kill(p)
                run.codes = [p.wait() for p in run.procs]
                for undeclare in run.unsubscribe:
                    undeclare()
                stopping.remove(run)
                finished[run.case] = run
    return finished


def _start(sites: Sites, case: Case, prefix: str) -> Run:
    sc = case.load()
    k = Keys(prefix)
    run = Run(case, prefix, int(round(sc.duration / sc.dt)))
    run.unsubscribe = [sites.subscribe(k.master_state, run.master), sites.subscribe(k.slave_state, run.slave)]
    run.procs = [sites.start(prefix, "netem", netem_args(sc)), sites.start(prefix, "slave", site_args(case)),
                 sites.start(prefix, "master", site_args(case))]
    return run


def check_equal(run: Run) -> None:
    """The run's master and slave messages are the in-process loop's, byte for byte, every step,
    and its three services exited 0 when stopped."""
    assert not run.error, run.error
    assert run.codes == [0, 0, 0], f"exit statuses of netem, slave, master: {run.codes}"
    want_m, want_s = in_process(run.case)
    assert not run.master.conflicts and not run.slave.conflicts, "a repeated step was answered differently"
    got_m, got_s = run.master.messages(), run.slave.messages()
    assert len(got_m) == len(want_m) and len(got_s) == len(want_s)
    # Bytes of the msgpack encoding: equal bytes are equal fields, bit for bit (floats as float64).
    bad_m = [k for k, (a, b) in enumerate(zip(got_m, want_m, strict=True)) if a != b]
    bad_s = [k for k, (a, b) in enumerate(zip(got_s, want_s, strict=True)) if a != b]
    assert not bad_m and not bad_s, f"master differs at steps {bad_m[:5]}, slave at {bad_s[:5]}"
