"""The services as real processes (router, netem, slave, master) over real Zenoh on loopback.

Values are judged on the lockstep clock, where they cannot depend on the host: the delay in steps,
the watchdog's hold and resume, the demo's summary against the experiment's. On the real-time
clock only what holds on any host is asserted: nothing early, bad input counted and never acted
on, a clean stop. Timing itself is measured by ``bench/``.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest

from teleop_lab.shared.codec import encode, peek_header
from teleop_lab.shared.experiment import jsonable, run, summary_line
from teleop_lab.shared.messages import SCHEMA_VERSION, MasterState, OperatorCommand, SlaveState, SlaveTruth
from teleop_lab.shared.scenario import load
from teleop_lab.shared.transport import live_metrics as live
from teleop_lab.shared.transport.publish import declare_control_publisher
from teleop_lab.shared.transport.seqgaps import attribute_paths
from tests.harness.net import free_port, wait_for
from tests.harness.procs import ROOT, services_on_port
from tests.harness.stack import DELAY, SCENARIO, K, Stack, peak

SC = load(SCENARIO)
TAU_MAX = float(max(SC.slave.torque_limit))


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[Callable[..., Stack]]:
    made: list[Stack] = []

    def make(*names: str, clock: str = "lockstep", **kw: object) -> Stack:
        made.append(Stack(tmp_path, clock=clock, **kw))  # registered first: a failed boot is cleaned up too
        return made[-1].boot(names or ("netem", "slave", "master"))

    try:
        yield make
    finally:
        for s in made:
            s.close()


def decoded(payloads: list[bytes], cls: type) -> list:
    dec = msgspec.msgpack.Decoder(cls)
    return [dec.decode(p) for p in payloads]


def test_lockstep_delay_is_exactly_T_in_steps(stack: Callable[..., Stack]) -> None:
    s = stack()
    assert s.wait_steps(600)
    d = round(DELAY / SC.dt)
    ms, ss = decoded(s.master_seq.messages(), MasterState), decoded(s.slave_seq.messages(), SlaveState)
    assert [m.seq for m in ms] == list(range(len(ms))) and [x.seq for x in ss] == list(range(len(ss)))
    # Each site acts at step k on the other's message of step k - T/dt, never anything newer.
    assert all(m.echo_seq == (m.seq - d if m.seq >= d else -1) for m in ms)
    assert all(x.echo_seq == (x.seq - d if x.seq >= d else -1) for x in ss)
    assert all(x.t_send == x.seq * SC.dt for x in ss)  # simulated time, not the host's
    assert all(x.hold for x in ss[:d]) and not any(x.hold for x in ss[d:])


def test_lockstep_watchdog_holds_after_its_steps_and_resumes_on_the_next_message(
        stack: Callable[..., Stack]) -> None:
    s = stack()
    assert s.wait_steps(300)
    for loss, steps in ((1.0, 1000), (0.0, 400)):  # the proxy drops every message for a while, then none
        replies = list(s.session.get(K.netem_config, payload=json.dumps({"loss": loss}), timeout=5.0))
        assert replies and replies[0].ok is not None
        assert s.wait_steps(steps)
    payloads = s.slave_seq.messages()  # one snapshot: the run goes on
    ss = decoded(payloads, SlaveState)
    hold = np.array([x.hold for x in ss])
    echo = np.array([x.echo_seq for x in ss])
    t = np.array([x.t_send for x in ss])
    start = int(np.argmax(~hold))  # tracking from here (after the start-up hold)
    h = start + int(np.argmax(hold[start:]))  # the first hold the loss caused
    assert hold[h] and h > start
    j = int(np.flatnonzero(np.diff(echo[:h]) != 0)[-1]) + 1  # the last step a master message arrived
    wd = SC.slave.watchdog_s
    # The rule, on the slave's own step times: hold at the first step more than watchdog_s after it.
    assert h == next(k for k in range(j + 1, len(t)) if t[k] - t[j] > wd)
    r = h + int(np.argmax(~hold[h:]))  # the first step out of the hold
    assert r > h and echo[r] != echo[r - 1] and (echo[h:r] == echo[j]).all(), "resumed without a new message"
    series = live.slave_series([(0.0, p) for p in payloads])
    assert peak(series, "u_s") <= TAU_MAX + 1e-9
    # Holding still: from 0.5 s into the hold the arm moves slower than 0.5 rad/s (it entered the
    # hold at whatever phase of the sine the proxy's change landed, and its spring and damping stop it),
    # judged on the simulator's truth of the same steps.
    truth = decoded(s.truth_seq.messages()[:len(payloads)], SlaveTruth)
    assert [x.seq for x in truth] == [x.seq for x in ss]
    dq_true = np.abs(np.array([x.dq for x in truth]))
    still = (np.arange(len(hold)) >= h + 500) & (np.arange(len(hold)) < r)
    assert still.any() and float(dq_true[still].max()) < 0.5


def test_realtime_delay_is_a_floor_and_nothing_is_lost(stack: Callable[..., Stack]) -> None:
    s = stack(clock="realtime")
    ages: list[float] = []
    sub = s.session.declare_subscriber(K.link_master_state, lambda x: ages.append(
        time.time() - peek_header(x.payload.to_bytes()).t_send))
    # Until 500 have come, however long a starved host takes (a loaded fresh-clone run saw 290 in 4 s).
    wait_for(lambda: len(ages) >= 500, 120.0)
    sub.undeclare()
    # The proxy's stats come once a second: the 500 can all have come before its first.
    assert wait_for(lambda: s.stats.get("netem"), 30.0), "no stats from netem"
    netem = s.stats.get("netem")[-1]["master/state"]
    # Whatever the host: never early, and the proxy dropped nothing it was not told to.
    assert len(ages) >= 500 and min(ages) >= DELAY
    assert netem["dropped"] == 0 and netem["received"] == netem["released"] + netem["held"]


def test_realtime_losses_are_placed_seq_by_seq(stack: Callable[..., Stack]) -> None:
    """With a configured loss of 5 %, the sites' and the proxy's logs put each missing seq in one place:
    every seq the proxy's loss drew is missing at the other site, and none is called a contradiction."""
    s = stack(clock="realtime", netem_args=("--loss", "0.05"))

    def judged() -> dict[str, dict]:
        return attribute_paths({n: s.stats.get(n) for n in ("master", "slave", "netem")})

    # Until both paths have 2000 messages in the span every log covers, however slow the host.
    wait_for(lambda: min(w["messages"] for w in judged().values()) >= 2000, 180.0)
    for path, w in judged().items():
        configured = w["places"]["proxy loss (configured)"]
        assert w["places"]["inconsistent"] == 0 and w["unlisted"] == 0, (path, w)
        # The draws are the seeded DelayLine's: 5 % of ~2000, far from both bounds.
        assert 0.02 * w["messages"] < configured < 0.09 * w["messages"], (path, w)


NAN2 = [math.nan, 0.0]


def _bad_state_payloads() -> list[bytes]:
    """Garbage, truncated, wrong-version and NaN-filled MasterState/SlaveState-shaped payloads."""
    z = [0.0, 0.0]
    good = encode(MasterState(seq=10**9, t_send=time.time(), q=z, dq=z, ddq=z, tau_h=z, tau_f=z, f_h=z, f_e_echo=z))
    fields = msgspec.msgpack.decode(good)
    wrong_version = msgspec.msgpack.encode([SCHEMA_VERSION + 1, *fields[1:]])
    nan = msgspec.msgpack.encode([*fields[:3], NAN2, *fields[4:]])
    slave_like_nan = msgspec.msgpack.encode([SCHEMA_VERSION, 10**9, time.time(), *([NAN2] * 2), False,
                                             *([NAN2] * 7), True, -1, math.nan])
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
    s = stack(clock="realtime")
    per_key = {K.link_master_state: _bad_state_payloads(), K.link_slave_state: _bad_state_payloads(),
               K.operator_command: _bad_command_payloads(), K.slave_config: BAD_JSON, K.netem_config: BAD_JSON}
    pubs = {k: declare_control_publisher(s.session, k, block=True) for k in per_key}
    sent = dict.fromkeys(per_key, 0)
    t_bad = time.time()
    for _ in range(300):
        for key, payloads in per_key.items():
            pubs[key].put(payloads[sent[key] % len(payloads)])
            sent[key] += 1
        time.sleep(1 / 300)
    for p in pubs.values():
        p.undeclare()
    expect = {"slave": sent[K.link_master_state] + sent[K.slave_config],
              "master": sent[K.link_slave_state] + sent[K.operator_command]}

    def drops(n: str) -> int:
        return sum(s.stats.get(n)[-1]["drops"].values()) if s.stats.get(n) else 0

    # Every one arrives (reliable, BLOCK) and is counted by the next stats window; nothing else is.
    assert wait_for(lambda: all(drops(n) == expect[n] for n in expect), 30), {n: drops(n) for n in expect}
    assert wait_for(lambda: s.stats.get("netem")[-1]["drops"].get("config", 0) == sent[K.netem_config], 30)
    for name in ("netem", "slave", "master"):
        assert s.procs[name].poll() is None, f"{name} died: {s.log_lines(name)[-5:]}"
    stats = {n: s.stats.get(n)[-1] for n in ("master", "slave")}
    assert stats["master"]["counters"]["commands"] == 0 and stats["slave"]["counters"]["configs"] == 0
    series = s.slave_since(t_bad)
    assert np.isfinite(series["q_s_meas"]).all() and np.isfinite(series["u_s"]).all()
    assert peak(series, "u_s") <= TAU_MAX + 1e-9
    # Never acted on: a NaN or wrong-version message with seq 10^9 taken would freeze the slave in hold.
    assert s.wait_tracking(30)
    for n in ("master", "slave", "netem"):  # said at a bounded rate: a line a second at most, not one a payload
        lines = sum("dropped" in line or "rejected" in line for line in s.log_lines(n))
        assert 0 < lines <= 10, (n, lines)


def _demo(port: int, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli",
                           "demo", "--headless", "--router-port", str(port), *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=180)


def test_demo_lockstep_prints_the_experiments_summary(tmp_path: Path) -> None:
    port = free_port()
    # Paced below real time: the run may not go faster than 0.8 simulated s a wall s, and computes
    # the same (pacing only delays a step's start).
    pace = 0.8
    out = _demo(port, "--lockstep", "--duration", "2", "--pace", str(pace), "--summary-json", str(tmp_path / "s.json"))
    lines = [line.removeprefix("[demo] ") for line in out.stdout.splitlines() if line.startswith("[demo]")]
    print("\n" + "\n".join(lines))
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert wait_for(lambda: not services_on_port(port), 5.0), "processes left behind"
    got = json.loads((tmp_path / "s.json").read_text())
    want = jsonable(run(scenario=load(SCENARIO, {"duration": 2.0})).metrics)
    assert isinstance(want, dict)
    assert {k: v for k, v in got.items() if k != "realtime_factor"} == \
        {k: v for k, v in want.items() if k != "realtime_factor"}
    # The line the experiment prints, but for the speed.
    assert summary_line(SCENARIO, {**want, "realtime_factor": got["realtime_factor"]}) in lines
    # From before the demo's token (which the proxy waits for) to the last step, 1999 steps later on
    # the paced schedule: at least 1999 * dt / pace of wall time, on any host.
    assert got["realtime_factor"] <= pace * 2000 / 1999 + 1e-12, got["realtime_factor"]


def test_demo_headless_duration(tmp_path: Path) -> None:
    port = free_port()
    out = _demo(port, "--duration", "3", "--summary-json", str(tmp_path / "s.json"))
    print("\n" + "\n".join(line for line in out.stdout.splitlines() if line.startswith("[demo]")))
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "summary" in out.stdout and f"router on tcp/127.0.0.1:{port}" in out.stdout
    assert wait_for(lambda: not services_on_port(port), 5.0), "processes left behind"
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["tracking"]["samples"] > 0 and summary["undecodable"] == 0


def test_demo_stops_on_sigterm(tmp_path: Path) -> None:
    port = free_port()
    demo = subprocess.Popen([sys.executable, "-m", "teleop_lab.shared.cli", "demo", "--headless", "--router-port",
                             str(port)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # next() on a generator stops at the first matching line; a list would read to EOF, i.e. forever.
        seen = next((line for line in demo.stdout  # type: ignore[union-attr]
                     if "all services up" in line or "did not come up" in line), "")
        assert "all services up" in seen, "the demo did not start"
        demo.send_signal(signal.SIGTERM)
        rest, _ = demo.communicate(timeout=30)
        print(f"\n{rest.splitlines()[-1]}")
        assert demo.returncode == 0 and "stopped on SIGTERM" in rest
        assert wait_for(lambda: not services_on_port(port), 5.0), "processes left behind"
    finally:
        if demo.poll() is None:
            demo.kill()
