"""Lockstep runs of the separate services (netem, master, slave) through a real router.

Several cases run at once, each under its own key prefix on one router, so the two cores stay
busy while the next processes import. Every case's master and slave messages are kept as the
bytes that crossed Zenoh, to be compared with the in-process loop's.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from teleop_lab.shared.codec import encode
from teleop_lab.shared.factory import delay_profile
from teleop_lab.shared.loop import build
from teleop_lab.shared.scenario import Scenario, load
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


@dataclass
class Run:
    case: Case
    prefix: str
    steps: int
    master: SeqStream = field(default_factory=SeqStream)
    slave: SeqStream = field(default_factory=SeqStream)
    procs: list[forkserver.Forked] = field(default_factory=list)
    subs: list[zenoh.Subscriber] = field(default_factory=list)
    error: str = ""
    codes: list[int] = field(default_factory=list)  # the exit statuses of netem, slave and master
    started: float = field(default_factory=time.monotonic)
    progress: tuple[int, float] = (0, 0.0)  # (messages seen, when that count was first seen)

    def done(self) -> bool:
        return len(self.master) >= self.steps and len(self.slave) >= self.steps

    def stalled(self, now: float, stall_s: float) -> bool:
        """No new message for ``stall_s`` (wall clock; since the start while none came)."""
        count = len(self.master) + len(self.slave)
        if count != self.progress[0] or self.progress[1] == 0.0:
            self.progress = (count, now if count else self.started)
        return now - self.progress[1] > stall_s


def run_cases(session: zenoh.Session, endpoint: str, cases: list[Case], log_dir: Path, *, parallel: int = 3,
              stall_s: float = 120.0) -> dict[Case, Run]:
    """Run every case in lockstep (``parallel`` at a time) and return what each published.

    A run is given up (its ``error`` says how far it got) only when one of its processes exits or
    no message of it came for ``stall_s`` of wall time: a slow host makes the matrix slower, never
    red (the services' start-up is counted in that span: imports and the compiled steps' load).
    """
    pending, running, finished = list(cases), [], {}
    i = 0
    while pending or running:
        while pending and len(running) < parallel:
            case = pending.pop(0)
            run = _start(session, endpoint, case, f"ls{i}", log_dir)
            i += 1
            running.append(run)
        time.sleep(0.05)
        now = time.monotonic()
        for run in list(running):
            dead = [p for p in run.procs if p.poll() is not None]
            if run.done() or dead or run.stalled(now, stall_s):
                if not run.done():
                    why = f"exited: {[p.args[3] for p in dead]}" if dead else f"no message for {stall_s:g} s"
                    run.error = f"{len(run.master)}/{run.steps} master and {len(run.slave)} slave messages; {why}"
                run.codes = procs.stop_all(run.procs)
                for s in run.subs:
                    s.undeclare()
                running.remove(run)
                finished[run.case] = run
    return finished


def _start(session: zenoh.Session, endpoint: str, case: Case, prefix: str, log_dir: Path) -> Run:
    sc = case.load()
    k = Keys(prefix)
    run = Run(case, prefix, int(round(sc.duration / sc.dt)))
    run.subs = [session.declare_subscriber(k.master_state, run.master),
                session.declare_subscriber(k.slave_state, run.slave)]
    common = ["-e", endpoint, "--prefix", prefix]
    log = log_dir / prefix
    log.mkdir(parents=True, exist_ok=True)
    run.procs = [forkserver.start(log, "netem", *common, *netem_args(sc)),
                 forkserver.start(log, "slave", *common, *site_args(case)),
                 forkserver.start(log, "master", *common, *site_args(case))]
    return run
