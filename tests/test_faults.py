"""Faults with real processes on loopback: kill -9 of each service (on the lockstep clock, judged by
exact counts and steps), a bus flood of random payloads at every subscribed key, and crafted master
messages (stale, duplicate, jump, far-off clock) on the real-time clock.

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
from teleop_lab.shared.messages import MasterState, OperatorCommand, SlaveState
from teleop_lab.shared.scenario import load
from teleop_lab.shared.sites import MasterSite, SlaveSite
from teleop_lab.shared.transport import live_metrics as live
from tests.harness.net import wait_for
from tests.harness.procs import ROOT
from tests.harness.scripted import Injection, ScriptedMaster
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


class TestScriptedMaster:
    """Crafted master messages; torn down before the next class starts its stack."""

    def test_stale_and_duplicate_master_messages_ignored(self, scripted: Stack) -> None:
        s = scripted
        q0 = s.slave_q()
        sm = ScriptedMaster(s.session, K.link_master_state, q0).start()
        try:
            assert s.wait_tracking(30), "the slave never tracked the scripted master"
            stale0 = _counter_settled(s, "master_stale")
            t0 = time.time()
            # Far from the reference: if the slave ever acted on one, q_ref would show it.
            for _ in range(20):
                sm.inject(Injection(0, +2.5))     # a duplicate of the last regular seq
                time.sleep(0.02)
                sm.inject(Injection(-50, -2.5))   # an old message (200 ms older), e.g. a late duplicate path
                time.sleep(0.02)
            time.sleep(0.5)
            t1 = time.time()
            stale = _counter_settled(s, "master_stale") - stale0
        finally:
            sm.stop()
        series = s.slave_since(t0)
        during = series["t_send"] <= t1
        # Tracking, q_ref = K_p q_m^d = q0 exactly; in a hold (the loaded machine's stalls trip the
        # watchdog) it is the measured position the slave stopped at, a few mrad off.
        tracking = during & ~series["hold"]
        dev = float(np.max(np.abs(series["q_ref"][tracking] - q0)))
        dev_all = float(np.max(np.abs(series["q_ref"][during] - q0)))
        print(f"\n40 crafted (20 duplicates, 20 older): counted stale {stale}; "
              f"max |q_ref - q0| {dev:.2e} rad tracking, "
              f"{dev_all:.2e} with holds; "
              f"peak |u| {peak(series, 'u_s', during):.3f} N m; hold {series['hold'][during].mean():.1%}")
        assert stale == 40, "every duplicate and older message is counted as master_stale, nothing else"
        assert dev < 1e-9 and dev_all < 0.1, "the slave acted on a stale or duplicate reference"
        assert peak(series, "u_s") <= TAU_MAX + 1e-9


    def test_jump_in_reference_stays_within_limits(self, scripted: Stack) -> None:
        """A next-seq message far from the last: refused by the jump rule (counted in ``jumps``) until
        the watchdog gives up on the old reference; whatever the slave takes, the torque limit and the
        velocity braking hold. The rule itself, exactly: test_slave_rejects_jump below."""
        s = scripted
        q0 = s.slave_q()
        sm = ScriptedMaster(s.session, K.link_master_state, q0).start()
        try:
            assert s.wait_tracking(30)
            time.sleep(0.5)
            t0 = time.time()
            sm.q = q0 + np.array([2.5, -2.5])  # a 2.5 rad step on both joints, valid seq, valid everything
            time.sleep(1.5)
            sm.q = q0.copy()
            time.sleep(1.5)
            t1 = time.time()
        finally:
            sm.stop()
        series = s.slave_since(t0)
        win = series["t_send"] <= t1
        took = bool(np.any(np.abs(series["q_ref"][win] - q0) > 2.0))
        # The true velocity where its message arrived (real time: the truth stream, like the states, is
        # published DROP, so a starved host may lose a few); judged only if nearly all did.
        have = win & np.isfinite(series["dq_s"]).all(axis=1)
        assert have.sum() >= 0.9 * win.sum(), f"truth for {have.sum()} of {win.sum()} slave states"
        du, dv = peak(series, "u_s", win), peak(series, "dq_s", have)
        print(f"\njump of 2.5 rad: acted on {took}; peak |u| {du:.3f} N m (limit {TAU_MAX}); peak |dq| {dv:.2f} rad/s "
              f"(limit {V_MAX}, bound {V_MARGIN * V_MAX}); peak |q - q0| "
              f"{float(np.max(np.abs(series['q_s'][have] - q0))):.2f} rad")
        assert du <= TAU_MAX + 1e-9, "torque above the limit"
        assert dv <= V_MARGIN * V_MAX, "velocity far above the limit"


    def test_master_clock_far_off_changes_nothing_for_the_slave(self, scripted: Stack) -> None:
        """t_send ± 1 h: the slave judges freshness by seq and local arrival, so it accepts every message and
        does not hold; netem's age statistics (sender's clock vs its own) show the offset."""
        s = scripted
        q0 = s.slave_q()
        accepted0, stale0 = _counter_settled(s, "master_accepted"), _counter_settled(s, "master_stale")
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
        accepted = _counter_settled(s, "master_accepted") - accepted0
        stale = s.counter("slave", "master_stale") - stale0
        ages = {off: [w["master/state"]["age_ms"]["p50"] for w in s.stats.get("netem")
                      if t_a + 1.0 <= w["t"] <= t_b and w["master/state"]["age_ms"]["p50"] is not None]
                for off, (t_a, t_b) in phases.items()}
        holds = {}
        for off, (t_a, t_b) in phases.items():
            # By the slave's send time, not by a sample count: a starved slave ticks below 1 kHz, and a
            # count would reach past the phase into the hold after the scripted master stops.
            ser = s.slave_since(t_a + 0.5)
            holds[off] = float(ser["hold"][ser["t_send"] <= t_b].mean())
        print(f"\nsent {sm.sent}, slave accepted {accepted}, stale {stale}; hold fraction by offset {holds}; "
              f"netem age p50 (ms) by offset { {k: [round(a) for a in v] for k, v in ages.items()} }")
        assert accepted == sm.sent and stale == 0, "the slave judged messages by the sender's clock"
        for off, a in ages.items():
            assert a and all(abs(x + off * 1e3) < 1000 for x in a), f"netem's age does not show the {off} s offset"
        # The slave judged nothing by the sender's clock: what holds there are the scripted master's
        # own gaps (seen only when this test process was starved), never the offset's.
        assert holds[3600.0] <= max(holds[0.0], 0.2) and holds[-3600.0] <= max(holds[0.0], 0.2), holds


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


