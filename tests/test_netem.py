"""The netem delay proxy as a real process, driven over real Zenoh sessions on loopback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from teleop_lab.shared.codec import encode, master_state_decoder, peek_header
from teleop_lab.shared.messages import MasterState, SlaveState
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.publish import PayloadQueue, declare_control_publisher
from teleop_lab.shared.transport.rtloop import RtLoop
from tests.harness.net import free_endpoint, wait_for, zconf

ROOT = Path(__file__).resolve().parents[1]
K = Keys("teleop")
Z2 = np.zeros(2)


def master(seq: int) -> MasterState:
    vectors = dict.fromkeys(["q", "dq", "ddq", "tau_h", "tau_f", "f_h", "f_e_echo"], Z2)
    return MasterState(seq=seq, t_send=time.time(), **vectors)


def slave(seq: int) -> SlaveState:
    names = ["q", "f_e", "q_ref", "dq_hat", "ddq_hat", "dq_fd", "u", "I_e", "Omega"]
    return SlaveState(seq=seq, t_send=time.time(), **dict.fromkeys(names, Z2))


def get(session: zenoh.Session, payload: str | None = None, selector: str = K.netem_config
        ) -> tuple[bool, dict]:
    """One query to the proxy: (ok, JSON body of the reply or of the error)."""
    replies = list(session.get(selector, payload=payload, timeout=2.0))
    assert len(replies) == 1, replies
    r = replies[0]
    body = r.ok.payload if r.ok is not None else r.err.payload
    return r.ok is not None, json.loads(body.to_string())


def collect_json(session: zenoh.Session, key: str) -> tuple[list[dict], zenoh.Subscriber]:
    """Subscribe to a JSON stream; the callback only appends."""
    out: list[dict] = []
    return out, session.declare_subscriber(key, lambda x: out.append(json.loads(x.payload.to_string())))


Netem = Callable[..., tuple[subprocess.Popen, zenoh.Session]]


@pytest.fixture
def netem() -> Iterator[Netem]:
    """Start ``python -m teleop_lab.netem ARGS`` listening on a fresh port; returns it and a connected session."""
    procs: list[subprocess.Popen] = []
    sessions: list[zenoh.Session] = []

    def start(*args: str) -> tuple[subprocess.Popen, zenoh.Session]:
        ep = free_endpoint()
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        env.pop("TELEOP_DELAY", None)
        procs.append(subprocess.Popen([sys.executable, "-m", "teleop_lab.netem", "-l", ep, *args], cwd=ROOT, env=env))
        sessions.append(zenoh.open(zconf("-e", ep, "-l", "tcp/127.0.0.1:0")))
        end = time.monotonic() + 120  # start-up is imports; on a loaded 2-core machine that can take a minute
        while not any(r.ok for r in sessions[-1].get(K.netem_config, timeout=0.5)):
            assert procs[-1].poll() is None and time.monotonic() < end, "netem did not start"
            time.sleep(0.05)
        return procs[-1], sessions[-1]

    try:
        yield start
    finally:
        for s in sessions:
            s.close()
        for p in procs:
            if p.poll() is None:
                p.kill()
            p.wait()


def stop_cleanly(proc: subprocess.Popen) -> None:
    proc.terminate()
    assert proc.wait(timeout=3) == 0


def publish_at_1khz(session: zenoh.Session, n: int, slave_every: int = 0) -> RtLoop:
    """Publish ``n`` MasterState (and every ``slave_every``-th tick a SlaveState) at 1 kHz.

    BLOCK, not the services' DROP: on a loaded 2-core machine a stalled Zenoh TX thread makes DROP lose
    messages at the source (seen: 18 of 400), and these tests are about what the proxy does.
    """
    pm = declare_control_publisher(session, K.master_state, block=True)
    ps = declare_control_publisher(session, K.slave_state, block=True)
    stop = threading.Event()

    def tick(k: int, _t: float) -> None:
        pm.put(encode(master(k)))
        if slave_every and k % slave_every == 0:
            ps.put(encode(slave(k // slave_every)))
        if k + 1 >= n:
            stop.set()

    loop = RtLoop(1e-3, service="test-publisher")
    loop.run(tick, stop)
    pm.undeclare()
    ps.undeclare()
    return loop


def ages_ms(received: list[tuple[float, bytes]]) -> np.ndarray:
    return np.array([t - peek_header(p).t_send for t, p in received]) * 1e3


def test_constant_delay_250ms(netem: Netem) -> None:
    proc, s = netem("--delay", "0.25")
    link_m = PayloadQueue(s, K.link_master_state, clock=time.time)
    link_s = PayloadQueue(s, K.link_slave_state, clock=time.time)
    stats, stats_sub = collect_json(s, K.stats("netem"))
    time.sleep(0.2)  # let the link subscriptions reach the proxy
    publish_at_1khz(s, 1500, slave_every=10)
    time.sleep(0.6)
    got_m, got_s = link_m.drain(), link_s.drain()
    # Every message arrives, in order, and decodes (forwarded byte for byte), never early.
    dec = master_state_decoder(2)
    assert [dec.decode(p).seq for _, p in got_m] == list(range(1500))
    assert [peek_header(p).seq for _, p in got_s] == list(range(150))
    age = ages_ms(got_m)
    assert age.min() >= 250 and ages_ms(got_s).min() >= 250
    # A window after the last release, so the stats cover the whole stream.
    assert wait_for(lambda: stats and stats[-1]["master/state"]["released"] == 1500
                    and not stats[-1]["master/state"]["window_released"], 2.5)
    last = stats[-1]
    assert last["settings"]["delay"] == 0.25
    assert last["slave/state"]["released"] == 150 and last["master/state"]["dropped"] == 0
    stats_sub.undeclare()
    stop_cleanly(proc)
    windows = [w for w in stats if w["master/state"]["window_released"]]
    # The windows say how the host let the proxy keep time: how long each release took to publish,
    # how late its timed waits woke (a proxy that is behind never waits: none then, in that window).
    assert windows and all(w["master/state"]["release_ms"]["p50"] is not None for w in windows), windows
    assert any(w["master/state"]["wake_late_ms"]["p50"] is not None for w in windows), windows
    holds = [w["master/state"]["hold_ms"]["p50"] for w in windows]
    assert all(h >= 250 for h in holds), holds  # the proxy's own clock: never released early either
    # How close to 250 ms, on this host, is bench/services_cpu.py's to measure, not this test's.
    print(f"\nmaster->link age ms: p50 {np.median(age):.3f} max {age.max():.3f}; netem hold p50 per window {holds}")


def test_config_queryable(netem: Netem) -> None:
    proc, s = netem()
    assert get(s) == (True, {"delay": 0.0, "jitter": 0.0, "loss": 0.0, "seed": 0, "delay_forward": 0.0,
                             "delay_back": 0.0, "profile": None})
    expected = {"delay": 0.05, "jitter": 0.0, "loss": 0.0, "seed": 4, "delay_forward": 0.05, "delay_back": 0.05,
                "profile": None}
    assert get(s, '{"delay": 0.05, "seed": 4}') == (True, expected)
    s.put(K.netem_config, '{"jitter": 0.001}')
    assert wait_for(lambda: get(s)[1]["jitter"] == 0.001, 5.0)
    assert get(s, selector=K.netem_config + "?jitter=0")[1]["jitter"] == 0
    before = get(s)[1]
    for bad, field in [('{"delay": -1}', "delay"), ('{"delay": "x"}', "delay"), ('{"delay": true}', "delay"),
                       ('{"loss": 1.5}', "loss"), ('{"seed": 1.5}', "seed"), ('{"bogus": 1}', "bogus"),
                       ('{"delay": 0.1, "loss": -1}', "loss"), ("not json", "JSON"), ("[1]", "object"),
                       ('{"delay_back": -1}', "delay_back"), ('{"delay_forward": "x"}', "delay_forward"),
                       ('{"delay_back": 0.1, "loss": 2}', "loss"),
                       ('{"pace": 1}', "pace: only the lockstep clock")]:
        ok, body = get(s, bad)
        assert not ok and field in body["error"], (bad, body)
    s.put(K.netem_config, '{"delay": -5}')  # a bad put is logged and ignored
    time.sleep(0.1)
    assert get(s)[1] == before
    # The new delay is in effect; an undecodable payload is forwarded too (receivers validate).
    link = PayloadQueue(s, K.link_master_state, clock=time.time)
    stats, stats_sub = collect_json(s, K.stats("netem"))
    time.sleep(0.2)
    publish_at_1khz(s, 100)
    s.put(K.master_state, b"\x00garbage")
    assert wait_for(lambda: len(link) == 101, 2.0)
    got = link.drain()
    assert got[-1][1] == b"\x00garbage"
    age = ages_ms(got[:-1])
    assert age.min() >= 50
    assert wait_for(lambda: stats and stats[-1]["master/state"]["released"] == 101
                    and not stats[-1]["master/state"]["window_released"], 2.5)
    stats_sub.undeclare()
    stop_cleanly(proc)
    print(f"\nage at delay 50 ms: p50 {np.median(age):.3f} ms")


def test_lockstep_pace_is_a_setting_of_the_proxy(netem: Netem) -> None:
    proc, s = netem("--clock", "lockstep", "--pace", "0.5")  # no sites: it waits for them, and answers
    zero = {"delay": 0.0, "jitter": 0.0, "loss": 0.0, "seed": 0, "delay_forward": 0.0, "delay_back": 0.0,
            "profile": None}
    assert get(s) == (True, {**zero, "pace": 0.5})
    assert get(s, '{"pace": 2, "delay": 0.1}') == (True, {**zero, "delay": 0.1, "delay_forward": 0.1,
                                                           "delay_back": 0.1, "pace": 2.0})
    for bad in ('{"pace": -1}', '{"pace": "fast"}', '{"pace": true}', '{"pace": 1, "delay": -1}'):
        ok, body = get(s, bad)
        assert not ok and ("pace" in body["error"] or "delay" in body["error"]), (bad, body)
    assert get(s)[1]["pace"] == 2.0 and get(s)[1]["delay"] == 0.1  # a refused setting changed nothing
    stats, sub = collect_json(s, K.stats("netem"))
    assert wait_for(lambda: stats and stats[-1]["clock"]["pace"] == 2.0, 3.0), stats[-1:]
    sub.undeclare()
    stop_cleanly(proc)


def test_seeded_loss_drops_about_half(netem: Netem) -> None:
    proc, s = netem("--loss", "0.5", "--seed", "3")
    link = PayloadQueue(s, K.link_master_state)
    stats, sub = collect_json(s, K.stats("netem"))
    time.sleep(0.2)
    publish_at_1khz(s, 400)
    assert wait_for(lambda: stats and stats[-1]["master/state"]["received"] == 400, 2.5), stats[-1:]
    n = len(link.drain())
    counts = stats[-1]["master/state"]
    assert 140 <= n <= 260 and counts["released"] == n and counts["dropped"] == 400 - n, counts
    sub.undeclare()
    stop_cleanly(proc)


def test_each_direction_has_its_own_delay_set_at_start_and_at_run_time(netem: Netem) -> None:
    proc, s = netem("--delay", "0.3", "--delay-back", "0.1")
    assert get(s)[1] == {"delay": 0.3, "delay_forward": 0.3, "delay_back": 0.1, "jitter": 0.0,
                         "loss": 0.0, "seed": 0, "profile": None}
    link_m = PayloadQueue(s, K.link_master_state, clock=time.time)
    link_s = PayloadQueue(s, K.link_slave_state, clock=time.time)
    time.sleep(0.2)  # let the link subscriptions reach the proxy
    publish_at_1khz(s, 300, slave_every=1)
    assert wait_for(lambda: len(link_m) == 300 and len(link_s) == 300, 5.0)
    # Every message of each direction, in order, none before its own direction's delay.
    got_m, got_s = link_m.drain(), link_s.drain()
    assert [peek_header(p).seq for _, p in got_m] == [peek_header(p).seq for _, p in got_s] == list(range(300))
    assert ages_ms(got_m).min() >= 300 and ages_ms(got_s).min() >= 100
    # One direction on its own, then "delay" alone: both again (the directions' own values cleared).
    assert get(s, '{"delay_forward": 0.05}')[1] == {
        "delay": 0.3, "delay_forward": 0.05, "delay_back": 0.1, "jitter": 0.0, "loss": 0.0, "seed": 0, "profile": None}
    assert get(s, '{"delay_back": null}')[1]["delay_back"] == 0.3
    ok, body = get(s, '{"delay": 0.2}')
    assert ok and (body["delay_forward"], body["delay_back"]) == (0.2, 0.2), body
    stop_cleanly(proc)


def test_a_delay_profile_from_the_command_line_and_at_run_time(netem: Netem, tmp_path: Path) -> None:
    steps = {"kind": "points", "points": [[0.0, 0.2], [3600.0, 0.01]], "linear": False}
    proc, s = netem("--delay", "0.05", "--delay-forward", "0.05", "--profile", json.dumps(steps))
    ok, got = get(s)
    # The profile replaces delay where a direction has no delay of its own: here slave -> master only.
    assert ok and got["profile"] == {**steps, "directions": ["back"]} and got["delay_forward"] == 0.05, got
    link_m = PayloadQueue(s, K.link_master_state, clock=time.time)
    link_s = PayloadQueue(s, K.link_slave_state, clock=time.time)
    time.sleep(0.2)
    publish_at_1khz(s, 200, slave_every=1)
    assert wait_for(lambda: len(link_m) == 200 and len(link_s) == 200, 5.0)
    got_m, got_s = link_m.drain(), link_s.drain()
    assert [peek_header(p).seq for _, p in got_s] == list(range(200))
    assert ages_ms(got_m).min() >= 50 and ages_ms(got_s).min() >= 200  # the first hour of the profile: 200 ms
    # At run time: a sine about delay, then none; what a get replied is accepted back as it is.
    sine = {"kind": "sine", "amplitude": 0.02, "frequency_hz": 1.0}
    ok, got = get(s, json.dumps({"profile": sine, "delay_forward": None}))
    assert ok and got["profile"] == {**sine, "directions": ["forward", "back"]}, got
    assert get(s, json.dumps({"profile": got["profile"]}))[0]
    # A ramp from 20 to 300 ms over 1 s, both ways, in real time: order kept, nothing lost, no message
    # out before the ramp's delay (the profile's time starts when netem applies it, no later than the
    # reply, and the ramp rises, so T(send − reply) bounds each message's delay from below), and the
    # proxy's own count of releases held less than their scheduled delay stays 0.
    ramp = {"kind": "points", "points": [[0.0, 0.02], [1.0, 0.3]], "linear": True}
    stats, stats_sub = collect_json(s, K.stats("netem"))
    ok, got = get(s, json.dumps({"profile": ramp}))
    t_set = time.time()
    assert ok and got["profile"]["directions"] == ["forward", "back"], got
    publish_at_1khz(s, 1500, slave_every=1)
    assert wait_for(lambda: len(link_m) == 1500 and len(link_s) == 1500, 10.0), (len(link_m), len(link_s))
    for link in (link_m, link_s):
        got_l = link.drain()
        assert [peek_header(p).seq for _, p in got_l] == list(range(1500))
        sent = np.array([peek_header(p).t_send for _, p in got_l])
        floor_ms = 1e3 * np.interp(sent - t_set, [0.0, 1.0], [0.02, 0.3])
        assert (ages_ms(got_l) >= floor_ms - 0.5).all(), (ages_ms(got_l) - floor_ms).min()
    dirs = ("master/state", "slave/state")
    assert wait_for(lambda: bool(stats) and all(stats[-1][d]["released"] == stats[-1][d]["received"] for d in dirs),
                    3.0), stats[-1:]
    assert [stats[-1][d]["early"] for d in dirs] == [0, 0], stats[-1]
    stats_sub.undeclare()
    for bad, field in [({"kind": "walk"}, "profile.kind"), ({"kind": "sine", "amplitude": -1}, "amplitude"),
                       ({"kind": "trace", "file": "/etc/passwd"}, "profile.kind"), ([1], "profile")]:
        ok, body = get(s, json.dumps({"profile": bad}))
        assert not ok and field in body["error"], (bad, body)
    assert get(s, '{"profile": null}')[1]["profile"] is None
    stop_cleanly(proc)
    # A trace that cannot be read stops the proxy before it starts, naming the file's line.
    bad = tmp_path / "trace.csv"
    bad.write_text("0.0, 0.1\nlater, 0.2\n")
    out = subprocess.run([sys.executable, "-m", "teleop_lab.netem", "--profile-trace", str(bad)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and f"trace {bad}, line 2: 'later, 0.2'" in out.stderr, out.stderr
