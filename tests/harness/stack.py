"""The services as real processes over real Zenoh on loopback: router, netem, slave, master, web.

One fresh TCP port per stack; every process in its own process group, killed at ``close``. The clock
is ``lockstep`` (the default: results that do not depend on the host) or ``realtime``. The test's
own session records the slave's and master's streams (arrival time and payload), the stats, and in
lockstep each site's messages by ``seq``.
"""

from __future__ import annotations

import math
import subprocess
import time
from pathlib import Path

import numpy as np
import zenoh

from teleop_lab.shared.codec import slave_state_decoder
from teleop_lab.shared.transport import live_metrics as live
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.lockstep import SeqStream
from tests.harness import procs
from tests.harness.net import free_port, wait_for
from tests.harness.router import open_session

K = Keys("teleop")
SCENARIO = "paper-2dof-sine"
DELAY = 0.25
SERVICES = ("router", "netem", "slave", "master", "web")


class Stack:
    """A chosen set of services on one port; any of them can be killed and restarted.

    Args:
        tmp: Folder for the processes' logs.
        clock: ``lockstep`` or ``realtime``, for netem, slave and master.
        delay: The proxy's one-way delay (s).
        scenario: The sites' scenario.
        netem_args: Extra flags for the proxy (``--jitter``...).
    """

    def __init__(self, tmp: Path, *, clock: str = "lockstep", delay: float = DELAY, scenario: str = SCENARIO,
                 netem_args: tuple[str, ...] = ()) -> None:
        self.tmp, self.clock, self.delay, self.scenario = tmp, clock, delay, scenario
        self.netem_args = netem_args
        self.port, self.web_port = free_port(), free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.procs: dict[str, subprocess.Popen] = {}
        self.session: zenoh.Session | None = None
        self._subs: list[zenoh.Subscriber] = []

    def argv(self, name: str) -> list[str]:
        """The arguments each service is (re)started with: the same endpoint, scenario and ports."""
        ep = ["-e", self.endpoint]
        clock = ["--clock", self.clock]
        return {"router": ["--listen", self.endpoint],
                "netem": [*ep, *clock, "--delay", repr(self.delay), *self.netem_args],
                "slave": [*ep, *clock, "--scenario", self.scenario],
                "master": [*ep, *clock, "--scenario", self.scenario],
                "web": [*ep, *clock, "--scenario", self.scenario, "--port", str(self.web_port)]}[name]

    def boot(self, names: tuple[str, ...] = ("netem", "slave", "master"), *, track: bool = True,
             record: tuple[str, ...] = ()) -> Stack:
        """Start the router and ``names``, wait for their liveliness tokens (the web: its address).

        Args:
            names: The services besides the router.
            track: Also wait until the slave has left its start-up hold (needs a master and netem).
            record: Keys (beyond slave/state, master/state and the stats) whose payloads to keep.
        """
        self.start("router")
        # A client: everything it sees comes through the router. A peer would also get direct links
        # from the services' peers, and a sample in flight while such a link comes up (a restarted
        # service's) can miss it: seen once, a step of the master's missing from this session only.
        self.session = open_session(self.endpoint, mode="client")
        self.slave_stream, self.master_stream, self.stats = (live.StreamRecorder(), live.StreamRecorder(),
                                                            live.StatsRecorder())
        self.truth_stream = live.StreamRecorder()
        self.slave_seq, self.master_seq, self.truth_seq = SeqStream(), SeqStream(), SeqStream()
        self.extra = {key: live.StreamRecorder() for key in record}
        wanted = [(K.slave_state, self.slave_stream), (K.master_state, self.master_stream), (K.all_stats, self.stats),
                  (K.slave_truth, self.truth_stream), *self.extra.items()]
        if self.clock == "lockstep":
            wanted += [(K.slave_state, self.slave_seq), (K.master_state, self.master_seq),
                       (K.slave_truth, self.truth_seq)]
        self._subs = [self.session.declare_subscriber(k, cb) for k, cb in wanted]
        for name in names:
            self.start(name)
        self.wait_alive({n for n in names if n != "web"})
        if "web" in names:
            assert self.wait_web(0), f"web did not start: {self.log_lines('web')[-5:]}"
        if track:
            assert self.wait_tracking(), "the slave never left its start-up hold"
        return self

    def start(self, name: str, *args: str, command: str | None = None) -> subprocess.Popen:
        """Start ``name`` with :meth:`argv` (or ``args``); its log goes to ``<tmp>/<name>.log``."""
        self.procs[name] = procs.start(self.tmp, name, *(args or self.argv(name)), command=command)
        return self.procs[name]

    def log_lines(self, name: str) -> list[str]:
        return procs.log_lines(self.tmp, name)

    def alive(self) -> set[str]:
        """The services whose liveliness tokens are declared."""
        assert self.session is not None
        return {str(r.ok.key_expr).rsplit("/", 1)[-1]
                for r in self.session.liveliness().get(K.all_alive, timeout=1.0) if r.ok is not None}

    def wait_alive(self, names: set[str], timeout: float = 90.0) -> None:
        assert wait_for(lambda: names <= self.alive(), timeout), f"not up: {names - self.alive()}"
        for name in names:
            assert self.procs[name].poll() is None, f"{name} exited: {self.log_lines(name)[-5:]}"

    def _served(self) -> int:
        return sum("serving http" in line for line in self.log_lines("web"))

    def wait_web(self, before: int, timeout: float = 90.0) -> bool:
        """Until the web UI has printed its address more than ``before`` times, and still runs."""
        web = self.procs["web"]
        return wait_for(lambda: self._served() > before or web.poll() is not None, timeout) and web.poll() is None

    def wait_tracking(self, timeout: float = 60.0) -> bool:
        """Until the last few slave messages are all out of hold."""
        return wait_for(lambda: self.slave_stream.payloads and not live.slave_series(
            self.slave_stream.payloads[-5:])["hold"].any(), timeout)

    def wait_steps(self, n: int, timeout: float = 120.0) -> bool:
        """Lockstep: until both sites have published ``n`` more steps than now."""
        target = min(len(self.master_seq), len(self.slave_seq)) + n
        return wait_for(lambda: min(len(self.master_seq), len(self.slave_seq)) >= target, timeout)

    def kill(self, name: str) -> float:
        """SIGKILL the service's process group and reap it; returns the wall time of the kill."""
        procs.kill(self.procs[name])
        return time.time()

    def restart(self, name: str) -> None:
        before = self._served() if name == "web" else 0
        self.start(name)
        if name == "web":
            assert self.wait_web(before), f"web did not serve again: {self.log_lines('web')[-3:]}"
        elif name != "router":
            self.wait_alive({name})

    def alive_procs(self) -> dict[str, bool]:
        return {n: p.poll() is None for n, p in self.procs.items()}

    def counter(self, service: str, name: str) -> int | None:
        """The latest value of a service's counter from its stats (None if none seen yet)."""
        ws = self.stats.get(service)
        return ws[-1]["counters"].get(name) if ws else None

    def slave_since(self, t_wall: float) -> dict[str, np.ndarray]:
        """The slave's series from ``t_wall`` on, with the simulator's truth joined by ``seq``."""
        return live.slave_series(self.slave_stream.since(t_wall), truth=self.truth_stream.since(t_wall - 1.0))

    def slave_q(self) -> np.ndarray:
        return np.asarray(slave_state_decoder().decode(self.slave_stream.payloads[-1][1]).q, float)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        if self.session is not None:
            self.session.close()
        for p in self.procs.values():
            procs.kill(p)


def peak(series: dict[str, np.ndarray], name: str, mask: np.ndarray | None = None) -> float:
    a = np.abs(series[name] if mask is None else series[name][mask])
    return float(a.max()) if a.size else math.nan
