"""Faults with real processes on loopback: kill -9 of each service (on the lockstep clock, judged by
exact counts and steps), a bus flood of random payloads at every subscribed key, crafted master
messages (stale, duplicate, jump, far-off clock) handed to a lockstep slave by the test playing the
proxy (every state compared byte for byte with the in-process site's), and the far-off clock through
the real-time proxy (what its statistics show).

Only what holds on any host is asserted: who is alive, what is counted, what the slave acted on, the
torque limit, and on the lockstep clock the step at which each rule acts. Rates and latencies are
``bench/``'s.
"""

from __future__ import annotations

import json
import math
import os
import random
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import msgspec
import numpy as np
import pytest

from teleop_lab.shared.codec import (
    DecodeError,
    encode,
    master_state_decoder,
    operator_command_decoder,
    slave_state_decoder,
)
from teleop_lab.shared.messages import MasterState, OperatorCommand, SlaveState, SlaveTruth
from teleop_lab.shared.scenario import load
from teleop_lab.shared.sites import MasterSite, SlaveSite
from teleop_lab.shared.transport import live_metrics as live
from tests.harness.net import wait_for
from tests.harness.procs import ROOT
from tests.harness.scripted import ScriptedMaster, ScriptedProxy, master_message
from tests.harness.stack import DELAY, SCENARIO, K, Stack, peak

SC = load(SCENARIO)
TAU_MAX = float(max(SC.slave.torque_limit))
V_MAX = float(max(SC.slave.velocity_limit))
V_MARGIN = 1.25  # braking starts at v_max and is full at 1.1 v_max; the estimate it brakes on lags a little
D = round(DELAY / SC.dt)  # the delay in steps


def _decoded(stream: object, cls: type) -> list:
    dec = msgspec.msgpack.Decoder(cls)
    return [dec.decode(p) for p in stream.messages()]  # type: ignore[attr-defined]


# --- kill -9 of each service, in turn, on one lockstep stack ---------------------------------------


@pytest.fixture(scope="class")
def lockstep_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Router, netem (250 ms), slave, master and web on the lockstep clock, started once."""
    s = Stack(tmp_path_factory.mktemp("faults"))
    try:
        s.boot(("netem", "slave", "master", "web"))
        yield s
    finally:
        s.close()


def _steps(s: Stack) -> int:
    return min(len(s.master_seq), len(s.slave_seq))


def _settled(read: Callable[[], tuple[int, int]], quiet: float = 1.0, timeout: float = 60.0) -> tuple[int, int]:
    """``read()`` once it has not changed for ``quiet`` seconds."""
    last, since, end = read(), time.monotonic(), time.monotonic() + timeout
    while time.monotonic() < end:
        time.sleep(0.1)
        now = read()
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet:
            return now
    raise AssertionError(f"the steps seen did not settle in {timeout:.0f} s: {last}")


class TestKill9Lockstep:
    """Kill -9 of each service in turn, then its restart, on one running lockstep stack.

    The lockstep clock cannot step without both sites and the proxy: while one of them is dead the
    run pauses (and says whom it waits for); the web UI and the router are not part of the clock.
    A restarted service takes the run up where it stopped: every step is published once, in order.
    """

    @pytest.mark.parametrize("victim", ["master", "slave", "netem", "web", "router"])
    def test_kill9_pauses_or_goes_on_and_the_restart_resumes(self, lockstep_stack: Stack, victim: str) -> None:
        s = lockstep_stack
        assert s.wait_steps(300), "the run is not stepping before the fault"
        seen = {"master": s.master_seq, "slave": s.slave_seq}
        conflicts0 = {k: len(v.conflicts) for k, v in seen.items()}
        s.kill(victim)
        counts = lambda: (len(s.master_seq), len(s.slave_seq))  # noqa: E731
        if victim in ("master", "slave", "netem"):
            # What was published before the kill may still be on its way to this session (a loaded
            # host delivers late): wait until nothing more comes for a second, then nothing may.
            settled = _settled(counts)
            before = min(settled)
            time.sleep(2.0)
            assert counts() == settled, f"{counts()} after {settled}: steps without the {victim}"
            # At most the step under way when it died completes (the other site's half of it).
            assert abs(settled[0] - settled[1]) <= 1, f"master and slave steps {settled} without the {victim}"
        elif victim == "web":
            before = _steps(s)
            assert wait_for(lambda: _steps(s) >= before + 100, 60.0), "the run stopped with the web UI"
        # Steps each site had published: a restarted site's first is the one it was waiting on.
        done = dict(zip(("master", "slave"), counts(), strict=True))
        log_before = len(s.log_lines("netem"))
        s.restart(victim)
        assert s.wait_steps(600), f"the run did not resume after {victim} came back"
        ms, ss = _decoded(s.master_seq, MasterState), _decoded(s.slave_seq, SlaveState)
        series = live.slave_series([(0.0, p) for p in s.slave_seq.messages()])
        assert np.isfinite(series["u_s"]).all() and peak(series, "u_s") <= TAU_MAX + 1e-9
        # A step answered twice, differently: only the victim's last one, and only when its message
        # reached this test's session but not the proxy (killed between the two deliveries), which
        # then hands that step to the restarted site again.
        new = {k: v.conflicts[conflicts0[k]:] for k, v in seen.items()}
        allowed = {k: [done[k] - 1] if k == victim else [] for k in seen}
        assert all(new[k] in ([], allowed[k]) for k in seen), f"steps answered twice, differently: {new}"
        redone = {k: 1 if new[k] else 0 for k in seen}  # the restarted site's first step was one earlier
        if victim == "router":
            return  # this test's own session lost the router too: what it missed meanwhile is its own gap
        # Every step once, in order, through the kill and the restart.
        assert [m.seq for m in ms] == list(range(len(ms))) and [x.seq for x in ss] == list(range(len(ss)))
        if victim == "netem":
            # The restarted proxy goes on after the sites' last step, its delay lines empty: no master
            # message for T; the slave holds by its watchdog rule and takes the first one that comes.
            line = next(x for x in s.log_lines("netem")[log_before:] if "stepping from step" in x)
            k0 = int(re.search(r"stepping from step (\d+)", line).group(1))
            assert k0 <= before + 1
            echo = np.array([x.echo_seq for x in ss])
            hold = np.array([x.hold for x in ss])
            t = np.array([x.t_send for x in ss])
            assert (echo[k0:k0 + D] == k0 - 1 - D).all() and echo[k0 + D] == k0
            h = next(k for k in range(k0, k0 + D) if t[k] - t[k0 - 1] > SC.slave.watchdog_s)
            assert not hold[k0:h].any() and hold[h:k0 + D].all() and not hold[k0 + D]
        if victim == "slave":
            # The restarted slave starts from the scenario's initial state at the step it was handed,
            # with that step's inputs (the proxy hands them again): it takes the master's at once.
            k = done["slave"] - redone["slave"]
            assert ss[k].q == SlaveSite(SC).step(0.0).q.tolist() and not ss[k].hold and ss[k].echo_seq == k - D
        if victim == "master":
            # The restarted master starts at rest at the step it was handed, with that step's inputs.
            k = done["master"] - redone["master"]
            assert ms[k].q == MasterSite(SC).x.q.tolist() and ms[k].dq == [0.0] * len(ms[k].dq)
            assert ms[k].echo_seq == k - D


# --- bus fuzz: random payloads at every subscribed key while a real-time stack runs ---------------

FUZZ_KEYS = (K.link_master_state, K.link_slave_state, K.master_state, K.slave_state, K.operator_command,
             K.slave_config, K.master_config, K.netem_config)
FUZZ_S = 5.0
FUZZ_HZ = 10_000.0


def _valid_somewhere(payload: bytes) -> bool:
    """True if any receiver could act on it: then it is not fuzz (a valid ``{"reset": true}`` would
    reset the slave, a valid command would move the master)."""
    for dec in (master_state_decoder(2), slave_state_decoder(2), operator_command_decoder(2)):
        try:
            dec.decode(payload)
            return True
        except DecodeError:
            pass
    try:
        return isinstance(json.loads(payload), dict)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return False


def fuzz_payloads(n: int, seed: int = 8) -> list[bytes]:
    """Random bytes, random msgpack values, truncated and mangled real messages, broken JSON."""
    rng = random.Random(seed)
    z = [0.0, 0.0]
    real = [encode(MasterState(seq=1, t_send=1.0, q=z, dq=z, ddq=z, tau_h=z, tau_f=z, f_h=z, f_e_echo=z)),
            encode(OperatorCommand(seq=1, t_send=1.0, kind="sine", amplitude=[1.0, 1.0]))]

    def junk(depth: int = 0) -> object:
        r = rng.random()
        if depth > 2 or r < 0.4:
            return rng.choice([rng.randint(-2**63, 2**63 - 1), rng.random() * 1e308, math.nan, math.inf, None,
                               True, "x" * rng.randint(0, 40), b"\x00" * rng.randint(0, 40)])
        return [junk(depth + 1) for _ in range(rng.randint(0, 20))]

    out: list[bytes] = []
    while len(out) < n:
        kind = rng.randrange(5)
        if kind == 0:
            p = rng.randbytes(rng.randint(0, 300))
        elif kind == 1:
            p = msgspec.msgpack.encode(junk())
        elif kind == 2:
            r = rng.choice(real)
            p = r[: rng.randint(0, len(r) - 1)]
        elif kind == 3:
            r = bytearray(rng.choice(real))
            for _ in range(rng.randint(1, 4)):
                r[rng.randrange(len(r))] = rng.randrange(256)
            p = bytes(r)
        else:
            p = rng.choice([b'{"wall": ', b'{"reset": "yes"}', b'{"delay": -1}', b"[1, 2]", b'{"observer": 3}',
                            b'{"wall": {"position": "x"}}', b'{"reset": tru'])
        if not _valid_somewhere(p):
            out.append(p)
    return out


def test_bus_fuzz_is_counted_and_never_acted_on(tmp_path_factory: pytest.TempPathFactory) -> None:
    s = Stack(tmp_path_factory.mktemp("flood"), clock="realtime")
    try:
        s.boot()
        payload_file = s.tmp / "fuzz.msgpack"
        payload_file.write_bytes(msgspec.msgpack.encode(fuzz_payloads(4000)))
        assert wait_for(lambda: s.stats.get("master") and s.stats.get("slave"), 10)
        drops0 = {n: sum(s.stats.get(n)[-1]["drops"].values()) for n in ("master", "slave")}
        # The flood comes from its own process at the lowest priority: an attacker on another host.
        flood_run = subprocess.run(
            [sys.executable, "-m", "tests.harness.bus_flood", s.endpoint, str(payload_file), str(FUZZ_HZ),
             str(FUZZ_S), *FUZZ_KEYS], cwd=ROOT, capture_output=True, text=True, timeout=FUZZ_S + 60,
            preexec_fn=lambda: os.nice(19))
        assert flood_run.returncode == 0, flood_run.stderr[-2000:]
        report = json.loads(flood_run.stdout.splitlines()[-1])
        sent, t0 = report["sent"], report["t0"]
        time.sleep(2.5)  # two more stats windows
        drops = {n: sum(s.stats.get(n)[-1]["drops"].values()) - drops0[n] for n in ("master", "slave")}
        expect = {"slave": sent[K.link_master_state] + sent[K.master_state] + sent[K.slave_config],
                  "master": sent[K.link_slave_state] + sent[K.slave_state] + sent[K.operator_command]
                  + sent[K.master_config]}
        print(f"\nflood: {sum(sent.values())} payloads over {len(FUZZ_KEYS)} keys; drops counted {drops} "
              f"of sent-to-them {expect}")
        alive = s.alive_procs()
        assert all(alive.values()), f"died under the flood: {alive}"
        # Every bad payload that arrived was counted (the flood's DROP publishers may lose some on
        # the way, never add any) and none was acted on; the torque stayed within its limit.
        for n in ("master", "slave"):
            assert 0 < drops[n] <= expect[n], f"{n}: {drops[n]} drops for {expect[n]} bad payloads"
        series = s.slave_since(t0)
        assert np.isfinite(series["u_s"]).all() and peak(series, "u_s") <= TAU_MAX + 1e-9
        assert s.counter("slave", "configs") == 0 and s.counter("master", "commands") == 0, "fuzz was acted on"
        assert s.wait_tracking(30), "the slave did not track again after the flood"
    finally:
        s.close()


# --- crafted master messages: no master and no proxy traffic, only the script reaches the slave ----


@pytest.fixture(scope="class")
def scripted(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Router, netem (no delay) and slave on the real-time clock; the test plays the master."""
    s = Stack(tmp_path_factory.mktemp("scripted"), clock="realtime", delay=0.0)
    try:
        s.boot(("netem", "slave"), track=False)
        assert wait_for(lambda: s.stats.get("slave") and s.slave_stream.payloads, 20)
        yield s
    finally:
        s.close()


def _counter_settled(s: Stack, name: str, timeout: float = 10.0) -> int:
    """The slave's counter once two stats windows in a row agree (nothing more in flight)."""
    end, last = time.monotonic() + timeout, None
    while time.monotonic() < end:
        time.sleep(1.1)
        now = s.counter("slave", name)
        if now is not None and now == last:
            return now
        last = now
    return last if last is not None else -1


# --- crafted master messages handed to a lockstep slave, the test playing the proxy ------------------


@pytest.fixture
def lockstep_slave(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Router and a fresh slave on the lockstep clock; no proxy: the test hands the steps."""
    s = Stack(tmp_path_factory.mktemp("scripted-lockstep"))
    try:
        s.boot(("slave",), track=False)
        yield s
    finally:
        s.close()


Q0 = SlaveSite(SC).x.q.copy()  # where the slave starts: the scripted master holds it there


def _regular(k: int, q: np.ndarray = Q0, t_offset: float = 0.0) -> bytes:
    """The master's message of step ``k`` (numbered from 1000), sent at its step time."""
    return master_message(1000 + k, k * SC.dt + t_offset, q)


def _in_process(script: list[list[bytes]]) -> tuple[list[bytes], SlaveSite]:
    """What :class:`SlaveSite` computes on the same inputs at the same steps, as the service encodes it."""
    site, out = SlaveSite(SC), []
    decode = master_state_decoder(site.robot.n, site.robot.task_dim).decode
    for k, inputs in enumerate(script):
        t = k * SC.dt
        for p in inputs:
            site.receive(t, decode(p))
        site.seq = k
        out.append(encode(site.step(t)))
    return out, site


def _play(s: Stack, script: list[list[bytes]]) -> tuple[list[SlaveState], dict, np.ndarray]:
    """Hand ``script`` to the slave step by step; its states, its counters after the last step, and
    the true velocity of every step. Checks that every state is byte for byte the in-process site's."""
    proxy = ScriptedProxy(s.session, K, "slave", SC.dt)
    try:
        got = [proxy.step(k, inputs) for k, inputs in enumerate(script)]
    finally:
        proxy.close()
    want, site = _in_process(script)
    differ = [k for k, (g, w) in enumerate(zip(got, want, strict=True)) if g != w]
    assert not differ, f"{len(differ)} slave states differ from the in-process site's, first at step {differ[0]}"
    n = len(script)
    assert wait_for(lambda: (s.counter("slave", "steps") or 0) >= n, 30.0), "no stats after the last step"
    assert wait_for(lambda: len(s.truth_seq) >= n, 30.0), f"truth for {len(s.truth_seq)} of {n} steps"
    counters = s.stats.get("slave")[-1]["counters"]
    c = site.counters  # each refusal for the reason the in-process site gives
    assert [counters[k] for k in ("jumps", "ahead", "resyncs", "holds")] == [c.jumps, c.ahead, c.resyncs, c.holds]
    assert counters["master_stale"] == c.stale + c.jumps + c.ahead
    dq = np.array([t.dq for t in _decoded(s.truth_seq, SlaveTruth)[:n]])
    dec = slave_state_decoder()
    return [dec.decode(p) for p in got], counters, dq


def _tracking_from(states: list[SlaveState]) -> int:
    """The step the slave left its start-up hold (asserting it did)."""
    first = next((k for k, st in enumerate(states) if not st.hold), None)
    assert first is not None, "the slave never left its start-up hold"
    return first


def test_lockstep_stale_and_duplicate_master_messages_ignored(lockstep_slave: Stack) -> None:
    """20 duplicates of the step's message (+2.5 rad) and 20 messages 50 steps old (-2.5 rad), each
    after a regular one: every one counted as stale, none acted on, at every step."""
    script = [[_regular(k)] for k in range(700)]
    for j in range(20):
        k = 200 + 20 * j
        script[k].append(master_message(1000 + k, k * SC.dt, Q0 + 2.5))            # a duplicate seq
        script[k + 10].append(master_message(1000 + k - 40, k * SC.dt, Q0 - 2.5))   # 50 steps older
    states, counters, _ = _play(lockstep_slave, script)
    start = _tracking_from(states)
    after = states[start:]
    dev = max(float(np.max(np.abs(np.asarray(st.q_ref) - Q0))) for st in after)
    print(f"\n40 crafted: stale {counters['master_stale']}, accepted {counters['master_accepted']}; tracking "
          f"from step {start}; max |q_ref - q0| {dev:.1e} rad; holds after it {sum(st.hold for st in after)}")
    assert start < 200, "still in the start-up hold when the crafted messages began"
    assert counters["master_stale"] == 40 and counters["master_accepted"] == 700 and counters["jumps"] == 0
    assert dev == 0.0 and not any(st.hold for st in after), "the slave acted on a stale or duplicate reference"


def test_lockstep_jump_in_reference_stays_within_limits(lockstep_slave: Stack) -> None:
    """A valid next-seq message 2.5 rad from the last, held 1.5 s, then back: the jump rule refuses it
    at once; whatever the slave then takes, the torque limit and the velocity braking hold at every
    step (the truth of every step is there: lockstep publishes it BLOCK). The rule itself, in
    process: test_slave_rejects_jump below."""
    jump = Q0 + np.array([2.5, -2.5])
    script = [[_regular(k, Q0 if k < 300 or k >= 1800 else jump)] for k in range(3300)]
    states, counters, dq = _play(lockstep_slave, script)
    u = np.array([st.u for st in states])
    q_ref = np.array([st.q_ref for st in states])
    took = int(np.argmax(np.any(np.abs(q_ref - Q0) > 1e-9, axis=1)))
    print(f"\njump of 2.5 rad at step 300: refused (jumps {counters['jumps']}), reference first moved at step "
          f"{took}; peak |u| {np.abs(u).max():.3f} N m (limit {TAU_MAX}); peak true |dq| {np.abs(dq).max():.2f} "
          f"rad/s (limit {V_MAX}, bound {V_MARGIN * V_MAX})")
    assert _tracking_from(states) < 300
    assert counters["jumps"] >= 1 and np.all(q_ref[300] == Q0), "the jump was taken at once"
    assert np.abs(u).max() <= TAU_MAX + 1e-9, "torque above the limit"
    assert np.abs(dq).max() <= V_MARGIN * V_MAX, "velocity far above the limit"


def test_lockstep_master_clock_far_off_changes_nothing(lockstep_slave: Stack) -> None:
    """t_send ± 1 h: the slave judges freshness by seq and its own step, so it takes every message and
    never holds, exactly as with the master's clock right."""
    script = [[_regular(k, t_offset=(0.0, 3600.0, -3600.0)[k // 1000])] for k in range(3000)]
    states, counters, _ = _play(lockstep_slave, script)
    start = _tracking_from(states)
    print(f"\nclock offsets 0, +1 h, -1 h: accepted {counters['master_accepted']}, stale {counters['master_stale']}, "
          f"tracking from step {start}, holds after it {sum(st.hold for st in states[start:])}")
    assert counters["master_accepted"] == 3000 and counters["master_stale"] == 0
    assert start < 1000 and not any(st.hold for st in states[start:])


# --- the master's clock far off, through the real-time proxy: what netem's statistics show ---------


class TestScriptedMaster:
    """Crafted master messages through the proxy on the real-time clock; torn down before the next
    class starts its stack."""

    def test_master_clock_far_off_shows_in_netems_age_only(self, scripted: Stack) -> None:
        """t_send ± 1 h through the real-time proxy: netem's age statistics (the sender's clock against
        its own) show the offset, and the slave refuses none of the messages as stale (what the slave
        does with them, exactly: test_lockstep_master_clock_far_off_changes_nothing)."""
        s = scripted
        q0 = s.slave_q()
        stale0 = _counter_settled(s, "master_stale")
        sm = ScriptedMaster(s.session, K.master_state, q0)  # the raw key: through the proxy, like a master
        phases: dict[float, tuple[float, float]] = {}
        try:
            sm.start()
            assert s.wait_tracking(30)
            for offset in (0.0, 3600.0, -3600.0):
                sm.t_offset = offset
                t_a = time.time()
                time.sleep(3.0)
                phases[offset] = (t_a, time.time())
        finally:
            sm.stop()
        stale = _counter_settled(s, "master_stale") - stale0
        ages = {off: [w["master/state"]["age_ms"]["p50"] for w in s.stats.get("netem")
                      if t_a + 1.0 <= w["t"] <= t_b and w["master/state"]["age_ms"]["p50"] is not None]
                for off, (t_a, t_b) in phases.items()}
        print(f"\nsent {sm.sent}, slave stale {stale}; "
              f"netem age p50 (ms) by offset { {k: [round(a) for a in v] for k, v in ages.items()} }")
        assert stale == 0, "the slave judged messages by the sender's clock"
        for off, a in ages.items():
            assert a and all(abs(x + off * 1e3) < 1000 for x in a), f"netem's age does not show the {off} s offset"


# --- the same rules in process, cheap and exact: SlaveSite.receive on its own ------------------------


def _msg(seq: int, q: np.ndarray) -> MasterState:
    z = [0.0, 0.0]
    return MasterState(seq=seq, t_send=0.0, q=list(q), dq=z, ddq=z, tau_h=z, tau_f=z, f_h=z, f_e_echo=z)


def test_slave_rejects_jump() -> None:
    site = SlaveSite(SC)
    q0 = site.x.q.copy()
    for k in range(200):
        site.receive(k * SC.dt, _msg(k + 1, q0))
        site.step(k * SC.dt)
    site.receive(200 * SC.dt, _msg(201, q0 + 2.5))
    out = site.step(200 * SC.dt)
    # A master cannot move 2.5 rad in one tick: the reference must not either (v_max·(Δt + watchdog)).
    assert np.max(np.abs(np.asarray(out.q_ref) - q0)) <= V_MAX * (SC.dt + SC.slave.watchdog_s)


def test_slave_recovers_from_future_seq() -> None:
    site = SlaveSite(SC)
    q0 = site.x.q.copy()
    t, seq = 0.0, 1000
    for _ in range(100):
        site.receive(t, _msg(seq, q0))
        site.step(t)
        t, seq = t + SC.dt, seq + 1
    site.receive(t, _msg(10**15, q0))  # one bad (or replayed-from-another-epoch) message
    for _ in range(1000):  # 1 s of the real master after it: 10 watchdog periods
        site.receive(t, _msg(seq, q0))
        out = site.step(t)
        t, seq = t + SC.dt, seq + 1
    assert not out.hold, "the real master is still refused 1 s after one future-seq message"


