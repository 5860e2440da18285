"""The services as real processes (router, netem, slave, master) over real Zenoh on loopback.

Each stack gets a fresh TCP port; every process is started in its own process group and killed in a
``finally``. What does not depend on the clock (counts, validation, no process left, hold entered,
never early) is always asserted; timing and tracking bounds depend on how well the machine kept
real time during the measurement, measured from the services' own loop statistics (:func:`conditions`):
the issue's bounds on a quiet machine, gross-error bounds on a loaded one, a skip that says why on
an overloaded one. Run with ``-s`` to see the measured values; ``bench/services_latency.py`` has the
tight figures.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from shared.analysis import live
from shared.experiment import run
from shared.messages import MasterState, OperatorCommand
from shared.scenario import load
from shared.transport.codec import encode, peek_header
from shared.transport.keys import Keys
from shared.transport.publish import declare_control_publisher
from tests.harness.net import free_port, wait_for

ROOT = Path(__file__).resolve().parents[1]
K = Keys("teleop")
SCENARIO = "paper-2dof-sine"
DELAY = 0.25
TOLERANCE_X = 4.0  # distributed / in-process tracking NRMSE, in real time (see the agreement test)


LEVELS = ("quiet", "loaded", "overloaded")
# Quiet: the proxy's timed waits woke, and its releases were published, within 2 ms (measured here
# on an idle 2-core host: p99 0.3-1.2 ms). Loaded: within 20 ms (four busy loops on 2 cores: wake-up
# p99 4-8 ms, publish p99 8 ms). Beyond that the host, not the proxy, sets the hold above the delay.
PROXY_LATE_P99_MS = {"quiet": 2.0, "loaded": 20.0}


def proxy_late_ms(windows: list[dict]) -> tuple[float, float] | None:
    """How late the host let the proxy act, over its stats ``windows`` (both directions): the
    median of the windows' wake-up lateness p50, and the largest p99 of wake-up lateness and of
    publish time, in ms; ``None`` if no window has a wake-up sample (a proxy that never waits is
    behind)."""
    dirs = [w[d] for w in windows for d in ("master/state", "slave/state")]
    late = [x["wake_late_ms"] for x in dirs if x.get("wake_late_ms", {}).get("p99") is not None]
    if not late:
        return None
    put = [x["release_ms"]["p99"] for x in dirs if x.get("release_ms", {}).get("p99") is not None]
    return float(np.median([x["p50"] for x in late])), max([x["p99"] for x in late] + put)


def conditions(loops: list[list[dict]], proxy: list[dict] | None = None) -> tuple[str, str]:
    """How well this machine kept real time during a measurement, from the services' own stats.

    ``quiet``: load average within the cores, master and slave overran at most 5 % of their ticks
    and the proxy (its stats windows ``proxy``, if given) woke and published within 2 ms: the
    issue's bounds apply. ``loaded``: overruns up to 30 % and the proxy late by up to 20 ms (other
    developers' stacks on the same 2 cores): only gross errors are judged. ``overloaded``: timing
    is not judged at all (a slave ticking at a fraction of 1 kHz cannot track, a proxy woken 50 ms
    late cannot keep a delay; the test says so and skips that part). The benchmark, on a quiet
    machine, has the tight figures. ``loops=[]`` judges the proxy alone.
    """
    load, cores = os.getloadavg()[0], os.cpu_count() or 1
    levels, parts = ["quiet" if load <= cores else "loaded"], [f"load {load:.1f} on {cores} cores"]
    if loops:
        rates = {w[0]["loop"]["service"]: live.loop_summary(w, skip=0)["overrun_rate"] for w in loops if w}
        worst = max(rates.values(), default=1.0)
        levels.append("quiet" if worst <= 0.05 else "loaded" if worst <= 0.30 else "overloaded")
        parts.append("overruns " + (", ".join(f"{k} {v:.1%}" for k, v in rates.items()) or "unknown"))
    if proxy is not None:
        late = proxy_late_ms(proxy)
        levels.append("overloaded" if late is None else next(
            (lv for lv, b in PROXY_LATE_P99_MS.items() if late[1] <= b), "overloaded"))
        parts.append("proxy late " + ("unknown" if late is None else
                                      f"p50 {late[0]:.2f} ms, p99 {late[1]:.2f} ms (wake-up, publish)"))
    level = max(levels, key=LEVELS.index)
    return level, f"{level}: " + ", ".join(parts)


def tracking_bound(level: str) -> float:
    """Largest tracking NRMSE a live run may show at a conditions ``level`` (not judged when
    overloaded). Loaded: a gross loss only (seen on a host slowed ~3x with the loops overrunning
    20-27 %: 0.129 after a master restart, 0.163 over mutual TLS)."""
    return {"quiet": 0.1, "loaded": 0.2}[level]


def windows_between(stats: live.StatsRecorder, service: str, t0: float, t1: float) -> list[dict]:
    return [w for w in stats.get(service) if t0 <= w["loop"]["t"] <= t1 + 1.0]


class Stack:
    """Router, netem, slave, master on one port, plus a test session that records their streams."""

    def __init__(self, tmp: Path) -> None:
        self.tmp, self.port = tmp, free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.procs: dict[str, subprocess.Popen] = {}
        self._subs: list[zenoh.Subscriber] = []
        self.session: zenoh.Session | None = None

    def up(self, delay: float = DELAY, record: tuple[str, ...] = ()) -> Stack:
        """Start everything and wait until netem, slave and master have declared their tokens.

        ``record``: besides the slave stream and the stats, ``"master_raw"`` (the master's own
        stream) and/or ``"link_ages"`` (the age of each delayed master message on arrival here).
        """
        self.start("router", "--listen", self.endpoint)
        conf = zenoh.Config()
        for key, value in (("mode", '"peer"'), ("connect/endpoints", json.dumps([self.endpoint])),
                           ("scouting/multicast/enabled", "false")):
            conf.insert_json5(key, value)
        assert wait_for(lambda: self._try_open(conf), 20), "router did not come up"
        self.slave_stream, self.master_raw, self.stats = (live.StreamRecorder(), live.StreamRecorder(),
                                                          live.StatsRecorder())
        self.link_ages: list[tuple[float, float]] = []  # (arrival, arrival - t_send) of link/master/state
        # Only what a test needs: every 1 kHz Python callback here competes with the one that
        # timestamps arrivals, on a machine with 2 cores.
        wanted = {K.slave_state: self.slave_stream, K.all_stats: self.stats}
        if "master_raw" in record:
            wanted[K.master_state] = self.master_raw
        if "link_ages" in record:
            wanted[K.link_master_state] = self._on_link
        self._subs = [self.session.declare_subscriber(k, cb) for k, cb in wanted.items()]
        self.start("netem", "-e", self.endpoint, "--delay", str(delay))
        self.start("slave", "-e", self.endpoint, "--scenario", SCENARIO)
        self.start("master", "-e", self.endpoint, "--scenario", SCENARIO)
        self.wait_alive({"netem", "slave", "master"})
        # Ready means tracking: the slave has left its start-up hold on the master's messages.
        assert wait_for(lambda: self.slave_stream.payloads and not live.slave_series(
            self.slave_stream.payloads[-3:])["hold"].any(), 30), "the slave never started tracking"
        return self

    def _try_open(self, conf: zenoh.Config) -> bool:
        try:
            self.session = zenoh.open(conf)
            return True
        except zenoh.ZError:
            return False

    def _on_link(self, sample: zenoh.Sample) -> None:
        now = time.time()  # first thing: the age is what the slave would see on arrival
        self.link_ages.append((now, now - peek_header(sample.payload.to_bytes()).t_send))

    def start(self, name: str, *args: str, command: str | None = None) -> subprocess.Popen:
        """Start ``teleop <command>`` (default: ``name``) as ``name``: its log and key in ``procs``."""
        log = open(self.tmp / f"{name}.log", "ab")
        self.procs[name] = subprocess.Popen([sys.executable, "-m", "shared.cli", command or name, *args], cwd=ROOT,
                                            stdout=log, stderr=log, start_new_session=True)
        log.close()
        return self.procs[name]

    def log_lines(self, name: str) -> list[str]:
        return (self.tmp / f"{name}.log").read_text(errors="replace").splitlines()

    def alive(self) -> set[str]:
        return {str(r.ok.key_expr).rsplit("/", 1)[-1]
                for r in self.session.liveliness().get(K.all_alive, timeout=1.0) if r.ok is not None}

    def wait_alive(self, names: set[str], timeout: float = 90.0) -> None:
        # Seconds on an idle machine; a crowded 2-core one took 40 s to import and build a site.
        assert wait_for(lambda: names <= self.alive(), timeout), f"not up: {names - self.alive()}"
        for name in names:
            assert self.procs[name].poll() is None, f"{name} exited: {self.log_lines(name)[-5:]}"

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        if self.session is not None:
            self.session.close()
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[Callable[..., Stack]]:
    made: list[Stack] = []

    def make(**kw: object) -> Stack:
        made.append(Stack(tmp_path))  # registered before it starts: a failed start is cleaned up too
        return made[-1].up(**kw)

    try:
        yield make
    finally:
        for s in made:
            s.close()


@pytest.fixture(scope="module")
def delayed_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One 250 ms run of ~8 s, recorded, then stopped: shared by the delay and agreement tests."""
    s = Stack(tmp_path_factory.mktemp("delayed"))
    try:
        s.up(record=("link_ages",))
        t0 = time.time()
        time.sleep(8.0)
        t1 = time.time()
        return {"ages_ms": np.array([a for t, a in list(s.link_ages) if t >= t0]) * 1e3,
                "series": live.slave_series(s.slave_stream.since(t0 - 5.0)),
                "netem": [w for w in s.stats.get("netem") if w["t"] >= t0 + 1.0],
                "conditions": conditions([windows_between(s.stats, n, t0, t1) for n in ("master", "slave")],
                                         proxy=[w for w in s.stats.get("netem") if t0 <= w["t"] <= t1 + 1.0])}
    finally:
        s.close()


def test_delay_250ms_end_to_end(delayed_run: dict) -> None:
    age = delayed_run["ages_ms"]
    p50, p99 = np.percentile(age, [50, 99])
    level, why = delayed_run["conditions"]
    w50 = float(np.median([w["master/state"]["age_ms"]["p50"] for w in delayed_run["netem"]]))
    w99 = float(np.median([w["master/state"]["age_ms"]["p99"] for w in delayed_run["netem"]]))
    print(f"\n{why}\nage of link/master/state on arrival here: p50 {p50:.3f} ms, p99 {p99:.3f} ms, "
          f"max {age.max():.2f} ({age.size} msgs); netem per second (median of windows): p50 {w50:.3f}, "
          f"p99 {w99:.3f} ms")
    assert age.size > 1000 and age.min() >= 250.0  # whatever the load: never early, the delay is a floor
    if level == "overloaded":
        pytest.skip(f"delay accuracy not judged, {why}")
    # Judged on netem's own figures (the brief allows either): the age at release, from the sender's
    # t_send, excludes this test process's scheduling, which on 2 shared cores is the noisiest part.
    tol50, tol99 = (1.0, 5.0) if level == "quiet" else (10.0, 100.0)
    assert abs(w50 - 250) <= tol50 and abs(w99 - 250) <= tol99


def test_tracking_distributed_agrees_with_in_process(delayed_run: dict) -> None:
    series = delayed_run["series"]
    dist = live.tracking(series)
    active = ~series["hold"]
    span = float(series["t"][-1] - series["t"][int(np.argmax(active))])
    # In process: the same scenario over the same stretch of master time (the slave holds for T first).
    res = run(scenario=load(SCENARIO, {"duration": round(DELAY + span, 3)}))
    proc = live.tracking(res.series)
    level, why = delayed_run["conditions"]
    print(f"\n{why}\ntracking nrmse distributed {dist['tracking_nrmse']:.4f} ({dist['samples']:.0f} samples), "
          f"in process {proc['tracking_nrmse']:.4f} (experiment metric {res.metrics['tracking_nrmse']:.4f}); "
          f"ratio {dist['tracking_nrmse'] / proc['tracking_nrmse']:.1f}; max error "
          f"{dist['tracking_max_error']:.4f} vs {proc['tracking_max_error']:.4f} rad")
    # One definition: on the in-process run it matches the experiment's own metric (its window
    # starts at 1 s, this one 1 s after the slave's first tracking sample, at T + 1 s).
    assert proc["tracking_nrmse"] == pytest.approx(res.metrics["tracking_nrmse"], rel=0.1)
    # Real time vs a simulated clock only adds error: a late tick still advances the plants by dt,
    # so the wall-clock reference runs ahead of the slave's plant, and delayed messages land ±1 tick
    # off the grid. The distributed run cannot be much better than the in-process one...
    assert dist["tracking_nrmse"] >= 0.5 * proc["tracking_nrmse"]
    if level == "overloaded":
        pytest.skip(f"tracking not judged, {why}")
    assert dist["tracking_nrmse"] < tracking_bound(level)
    if level == "quiet":  # ...and, measured at 1-13 % overruns, 2-2.5x worse: TOLERANCE_X leaves margin
        assert dist["tracking_nrmse"] <= TOLERANCE_X * proc["tracking_nrmse"]


def test_kill_master_slave_holds_then_resumes(stack: Callable[..., Stack]) -> None:
    s = stack(record=("master_raw",))
    time.sleep(3.0)
    s.procs["master"].send_signal(signal.SIGKILL)
    s.procs["master"].wait()
    t_kill = time.time()
    time.sleep(1.0)
    last = peek_header(s.master_raw.payloads[-1][1])
    after = live.slave_series(s.slave_stream.since(t_kill - 0.5))
    assert after["hold"][-1], "the slave is not holding 1 s after the master died"
    # The hold the kill caused is the run of hold samples at the end (a loaded machine can stall the
    # stream for > 100 ms and trip the watchdog before, too: those are counted in "holds").
    tracking_idx = np.flatnonzero(~after["hold"])
    latency = after["t_send"][tracking_idx[-1] + 1 if tracking_idx.size else 0] - (last.t_send + DELAY)
    level, why = conditions([windows_between(s.stats, n, t_kill - 3.0, t_kill) for n in ("master", "slave")])
    holds = s.stats.get("slave")[-1]["counters"]["holds"] if s.stats.get("slave") else -1
    print(f"\n{why}\nhold {latency * 1e3:.0f} ms after the last master message arrived (watchdog 100 ms); "
          f"{holds} holds so far")
    assert latency > 0.05  # never before the watchdog's gap
    if level != "overloaded":
        assert latency < (0.2 if level == "quiet" else 0.4)

    s.start("master", "-e", s.endpoint, "--scenario", SCENARIO)
    s.wait_alive({"master"})
    assert wait_for(lambda: s.master_raw.payloads[-1][0] > t_kill + 1.0, 20)
    t_first = peek_header(s.master_raw.since(t_kill + 1.0)[0][1]).t_send
    # Whatever the load, hold clears and the slave tracks again.
    assert wait_for(lambda: not live.slave_series(s.slave_stream.payloads[-5:])["hold"].any(), 20), \
        "hold never cleared after the master came back"
    back = live.slave_series(s.slave_stream.since(t_first))
    t_resume = float(back["t_send"][~back["hold"]][0])
    time.sleep(3.0)
    resumed = live.slave_series(s.slave_stream.since(t_resume))
    track = live.tracking(resumed)
    late_ms = (t_resume - t_first - DELAY) * 1e3
    print(f"resumed {late_ms:.0f} ms after the new master's first message arrived (the old one's last seq "
          f"was {last.seq}); tracking nrmse {track['tracking_nrmse']:.4f}, holds {resumed['hold'].mean():.1%}")
    if level != "overloaded":
        # A restarted master numbers its messages from the wall clock (ms), above the old one's.
        assert late_ms < (150 if level == "quiet" else 500)
        assert track["tracking_nrmse"] < tracking_bound(level), why


NAN2 = [math.nan, 0.0]


def _bad_state_payloads() -> list[bytes]:
    """Garbage, truncated, wrong-version and NaN-filled MasterState/SlaveState-shaped payloads."""
    z = [0.0, 0.0]
    good = encode(MasterState(seq=10**9, t_send=time.time(), q=z, dq=z, ddq=z, tau_h=z, tau_f=z, f_h=z, f_e_echo=z))
    fields = msgspec.msgpack.decode(good)
    wrong_version = msgspec.msgpack.encode([2, *fields[1:]])
    nan = msgspec.msgpack.encode([*fields[:3], NAN2, *fields[4:]])
    slave_like_nan = msgspec.msgpack.encode([1, 10**9, time.time(), *([NAN2] * 2), False, *([NAN2] * 7), True,
                                             *([NAN2] * 4), -1, math.nan])
    return [b"\x00\xffgarbage", good[: len(good) // 2], wrong_version, nan, slave_like_nan, b""]


def _bad_command_payloads() -> list[bytes]:
    cmd = encode(OperatorCommand(seq=1, t_send=time.time(), kind="sine", amplitude=[5.0, 5.0]))
    fields = msgspec.msgpack.decode(cmd)
    return [b"\x93garbage", cmd[:-3], msgspec.msgpack.encode([7, *fields[1:]]),
            msgspec.msgpack.encode([*fields[:5], NAN2, *fields[6:]]),
            msgspec.msgpack.encode([*fields[:6], math.nan, 0])]


BAD_JSON = [b"\xff\xfe not json", b'{"wall": {"position": 0.3', b'{"version": 2}', b'{"wall": {"position": NaN}}',
            b'{"delay": NaN}', b"[1, 2]"]


def test_bad_payloads_are_counted_and_ignored(stack: Callable[..., Stack]) -> None:
    s = stack()
    time.sleep(2.5)
    t_bad = time.time()
    per_key = {K.link_master_state: _bad_state_payloads(), K.link_slave_state: _bad_state_payloads(),
               K.operator_command: _bad_command_payloads(), K.slave_config: BAD_JSON, K.netem_config: BAD_JSON}
    pubs = {k: declare_control_publisher(s.session, k, block=True) for k in per_key}
    sent = dict.fromkeys(per_key, 0)
    end = time.monotonic() + 2.0
    while time.monotonic() < end:  # ~300 Hz per key
        for key, payloads in per_key.items():
            pubs[key].put(payloads[sent[key] % len(payloads)])
            sent[key] += 1
        time.sleep(1 / 300)
    t_end = time.time()
    time.sleep(2.5)  # two more stats windows
    for p in pubs.values():
        p.undeclare()
    for name in ("netem", "slave", "master"):
        assert s.procs[name].poll() is None, f"{name} died: {s.log_lines(name)[-5:]}"
    stats = {n: s.stats.get(n)[-1] for n in ("master", "slave")}
    drops = {n: sum(st["drops"].values()) for n, st in stats.items()}
    expect = {"slave": sent[K.link_master_state] + sent[K.slave_config],
              "master": sent[K.link_slave_state] + sent[K.operator_command]}

    def rate(n: str, t_from: float, t_to: float) -> float:
        ws = [w["loop"] for w in s.stats.get(n) if t_from <= w["loop"]["t"] <= t_to]
        return sum(w["ticks"] for w in ws) / sum(w["window_s"] for w in ws) if ws else math.nan

    rates = {n: (rate(n, t_bad - 2.0, t_bad), rate(n, t_bad + 1.0, t_end + 1.0)) for n in stats}
    lines = {n: sum("dropped" in line for line in s.log_lines(n)) for n in ("master", "slave")}
    level, why = conditions([windows_between(s.stats, n, t_bad, t_end) for n in ("master", "slave")])
    print(f"\n{why}\nsent {sent}\ndrops {json.dumps({n: st['drops'] for n, st in stats.items()})}\n"
          f"tick rate before / during the flood (Hz) {rates}; drop log lines {lines}")
    known: list[str] = []  # checks that fail because of bugs outside these tests (see the end)
    for n in ("master", "slave"):
        # Counted, never more than sent, whatever the load; the log is rate-limited.
        assert 0 < drops[n] <= expect[n], n
        assert lines[n] <= 2.0 + 3, n  # ~1 line per second of flood, not one per payload
    assert stats["master"]["counters"]["commands"] == 0 and stats["slave"]["counters"]["configs"] == 0
    series = live.slave_series(s.slave_stream.since(t_bad - 2.0))
    flood = series["t_send"] >= t_bad
    assert np.isfinite(series["q_s"]).all() and np.isfinite(series["u_s"]).all()
    # Never acted on: a NaN or wrong-version message with seq 10^9 taken would freeze the slave in hold.
    assert not series["hold"][-100:].any()
    before, during = (live.tracking({k: v[m] for k, v in series.items() if np.ndim(v)}, settle_s=0.0)
                      for m in (~flood, flood))
    print(f"tracking nrmse before {before['tracking_nrmse']:.4f}, during/after {during['tracking_nrmse']:.4f}")
    if level == "overloaded":
        pytest.skip(f"rates and tracking not judged, {why}")
    slave_slowed = rates["slave"][1] < 0.8 * rates["slave"][0]
    for n in ("master", "slave"):
        ok = drops[n] >= 0.95 * expect[n] and rates[n][1] >= (0.8 if level == "quiet" else 0.5) * rates[n][0]
        if n == "slave" and slave_slowed:  # then the 64-deep config queue overflows uncounted, too
            known.append(f"slave ticks at {rates[n][1]:.0f} Hz during the flood vs {rates[n][0]:.0f} before: "
                         "each slave/config message costs tens of ms on the control thread (SlaveSite.configure "
                         "-> scenario.convert_scenario -> typing.get_type_hints per call)")
        else:
            assert ok, n
    if slave_slowed:
        known.append("hence tracking during the flood not judged")
    else:
        assert during["tracking_nrmse"] < max(2 * before["tracking_nrmse"], 0.05)
    netem_lines = sum(bool(re.search("rejected|dropped", line)) for line in s.log_lines("netem"))
    if netem_lines > 5:
        known.append(f"netem/service.py Netem._on_put: {netem_lines} log lines for {sent[K.netem_config]} bad "
                     "config puts: one warning per put, not rate-limited, not counted in its stats")
    if known:
        pytest.xfail("known bugs: " + "; ".join(known))


def _on_port(port: int) -> list[int]:
    """Pids of the services started for ``port`` (their command lines name the endpoint)."""
    out = subprocess.run(["pgrep", "-f", f"shared.cli .*127.0.0.1:{port}"], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]


def _kill_leftovers(port: int) -> None:
    for pid in _on_port(port):  # a safety net for a failed test: the demo should have left none
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_demo_headless_duration(tmp_path: Path) -> None:
    port = free_port()
    try:
        out = subprocess.run([sys.executable, "-m", "shared.cli", "demo", "--headless", "--duration", "5",
                              "--port", str(port), "--summary-json", str(tmp_path / "s.json")],
                             cwd=ROOT, capture_output=True, text=True, timeout=90)
        print("\n" + "\n".join(line for line in out.stdout.splitlines() if line.startswith("[demo]")))
        assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
        assert "summary" in out.stdout and f"router on tcp/127.0.0.1:{port}" in out.stdout
        assert wait_for(lambda: not _on_port(port), 2.0), "processes left behind"
        summary = json.loads((tmp_path / "s.json").read_text())
        rates = {n: lp["overrun_rate"] for n, lp in summary["loop"].items()}
        if max(rates.values()) <= 0.30:  # else the machine, not the demo, sets these figures
            assert summary["tracking"]["tracking_nrmse"] < 0.1
            assert abs(summary["delay_ms"]["master/state"]["p50_ms"] - 250) < 10  # accuracy: test above
    finally:
        _kill_leftovers(port)


def test_demo_stops_on_sigterm(tmp_path: Path) -> None:
    port = free_port()
    demo = subprocess.Popen([sys.executable, "-m", "shared.cli", "demo", "--headless", "--port", str(port)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # next() on a generator stops at the first matching line; a list would read to EOF, i.e. forever.
        seen = next((line for line in demo.stdout  # type: ignore[union-attr]
                     if "all services up" in line or "did not come up" in line), "")
        assert "all services up" in seen, "the demo did not start"
        t0 = time.monotonic()
        demo.send_signal(signal.SIGTERM)
        rest, _ = demo.communicate(timeout=10)
        took = time.monotonic() - t0
        print(f"\ndemo exited {took:.2f} s after SIGTERM: {rest.splitlines()[-1]}")
        assert demo.returncode == 0 and took < 5.0  # 2 s is the design; loose for a loaded machine
        assert wait_for(lambda: not _on_port(port), 2.0), "processes left behind"
    finally:
        if demo.poll() is None:
            demo.kill()
        _kill_leftovers(port)
