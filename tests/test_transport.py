"""Transport building blocks: keys, CLI config, codec, drop counter, rt loop, pub/sub, router.

Zenoh tests use real sessions on loopback: peer mode, explicit endpoints on a fresh port, multicast
scouting off. Every session is closed (callback threads are not daemons).
"""

from __future__ import annotations

import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh

from teleop_lab.shared.codec import (
    DecodeError,
    DropCounter,
    encode,
    master_state_decoder,
    operator_command_decoder,
    peek_header,
)
from teleop_lab.shared.messages import SCHEMA_VERSION, MasterState, OperatorCommand, SlaveState
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.publish import (
    LatestValue,
    PayloadQueue,
    TickQueue,
    declare_control_publisher,
    stats_publisher,
)
from teleop_lab.shared.transport.rtloop import LoopStats, RtLoop, percentiles
from teleop_lab.shared.transport.service import SimClock
from teleop_lab.shared.transport.zenoh_cli import LAB_DEFAULTS
from tests.harness.net import free_endpoint, wait_for, zconf

ROOT = Path(__file__).resolve().parents[1]


def master(seq: int, n: int = 2, **kw) -> MasterState:
    z = np.zeros(n)
    fields = dict(t_send=time.time(), q=np.arange(n, dtype=float),
                  dq=z, ddq=z, tau_h=z, tau_f=z, f_h=z, f_e_echo=z)
    return MasterState(seq=seq, **{**fields, **kw})


def test_keys() -> None:
    k = Keys("lab/teleop")
    assert k.master_state == "lab/teleop/master/state"
    assert k.link_master_state == "lab/teleop/link/master/state"
    assert k.link_slave_state == "lab/teleop/link/slave/state"
    assert k.operator_command == "lab/teleop/operator/command"
    assert k.netem_config == "lab/teleop/netem/config"
    assert k.stats("slave") == "lab/teleop/slave/stats"
    assert k.alive("netem") == "lab/teleop/alive/netem"
    for bad in ("", "a/", "/a", "a/*", "a//b"):
        with pytest.raises(ValueError):
            Keys(bad)
    with pytest.raises(ValueError):
        k.stats("a/b")


def test_config_from_args(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    c = zconf("-m", "client", "-e", "tcp/10.0.0.1:7447", "-e", "tcp/10.0.0.2:7447",
              "--cfg", "timestamping/enabled:true")
    assert c.get_json("mode") == '"client"'
    assert "10.0.0.2" in c.get_json("connect/endpoints")
    assert c.get_json("scouting/multicast/enabled") == "false"  # off unless asked
    assert zconf("--multicast-scouting").get_json("scouting/multicast/enabled") == "true"
    file = tmp_path / "z.json5"
    file.write_text('{ mode: "client", /* a comment */ connect: { endpoints: ["tcp/1.2.3.4:7447"] } }')
    monkeypatch.setenv("ZENOH_CONFIG", str(file))
    c = zconf("-l", "tcp/127.0.0.1:0")
    assert c.get_json("mode") == '"client"' and "1.2.3.4" in c.get_json("connect/endpoints")
    assert "127.0.0.1:0" in c.get_json("listen/endpoints")
    with pytest.raises(ValueError, match="KEY:VALUE"):
        zconf("--cfg", "novalue")


def test_lab_defaults_apply_unless_the_user_sets_the_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    key = "transport/link/tx/queue/size/real_time"
    assert LAB_DEFAULTS[key] == 16 and zenoh.Config().get_json(key) == "2"  # the change is ours, not Zenoh's
    assert zconf().get_json(key) == "16"
    assert zconf("--cfg", f"{key}:4").get_json(key) == "4"
    file = tmp_path / "z.json5"
    file.write_text("{ transport: { link: { tx: { queue: { size: { real_time: 8 } } } } } }")
    assert zconf("-c", str(file)).get_json(key) == "8"


def test_codec_roundtrip_numpy_and_header() -> None:
    m = master(7, q=np.array([0.5, -1.25]), f_h=[np.float64(2.0), 3])
    b = encode(m)
    d = master_state_decoder(2).decode(b)
    assert d.seq == 7 and list(d.q) == [0.5, -1.25] and list(d.f_h) == [2.0, 3.0]
    assert math.isnan(d.echo_t_send)
    h = peek_header(b)
    assert (h.version, h.seq, h.t_send) == (SCHEMA_VERSION, 7, m.t_send)
    # Empty task-space vectors are allowed where that is the default ("off" command).
    cmd = OperatorCommand(seq=1, t_send=1.0)
    assert operator_command_decoder(3).decode(encode(cmd)).kind == "off"


def _slave_bytes() -> bytes:
    z = [0.0, 0.0]
    vec = dict.fromkeys(["q", "f_e", "q_ref", "dq_hat", "ddq_hat", "dq_fd", "u", "I_e", "Omega"], z)
    return encode(SlaveState(seq=1, t_send=1.0, **vec))


@pytest.mark.parametrize(
    "payload, kind, words",
    [
        (b"", "malformed", "truncated"),
        (b"garbage \xc1\xff", "schema", "MasterState"),
        (b"\xc1", "malformed", "MasterState"),
        (encode(master(1))[:-4], "malformed", "truncated"),
        (msgspec.msgpack.encode({"seq": 1}), "schema", "array"),
        (encode(master(1, version=SCHEMA_VERSION + 1)), "version", f"version {SCHEMA_VERSION + 1} != {SCHEMA_VERSION}"),
        (msgspec.msgpack.encode([3, 1, 0.0]), "version", "version 3"),
        (encode(master(1, dq=[0.0, math.nan])), "nonfinite", "MasterState.dq"),
        (encode(master(1, t_send=math.inf)), "nonfinite", "MasterState.t_send"),
        (encode(master(1, n=3)), "length", "MasterState.q has 3 elements, not 2"),
        (_slave_bytes(), "schema", "MasterState"),
    ],
)
def test_codec_rejects(payload: bytes, kind: str, words: str) -> None:
    with pytest.raises(DecodeError) as e:
        master_state_decoder(2).decode(payload)
    assert e.value.kind == kind and words in str(e.value), str(e.value)


def test_drop_counter_rate_limits(caplog: pytest.LogCaptureFixture) -> None:
    now = [0.0]
    dc = DropCounter("slave", clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="teleop.drops"):
        for i in range(1000):
            now[0] = i * 1e-3  # a garbage flood at 1 kHz for 1 s: one line, not 1000
            dc.drop("malformed" if i % 2 else "version", "detail")
        assert len(caplog.records) == 1
        now[0] = 1.0
        dc.drop("nonfinite")
        assert len(caplog.records) == 2
        line = caplog.records[1].getMessage()
        assert "malformed=500" in line and "nonfinite=1" in line, line
    assert dc.total == 1001 and dc.totals["version"] == 500


def test_percentiles_match_numpy() -> None:
    x = list(np.random.default_rng(0).random(101))
    assert np.allclose(percentiles(x, [0, 50, 99, 100]), np.percentile(x, [0, 50, 99, 100]))
    assert all(map(math.isnan, percentiles([], [50])))


def _run_loop(loop: RtLoop, n: int, slow_every: int = 0, slow_s: float = 0.0,
              on_stats: Callable | None = None) -> tuple[list[float], list]:
    starts: list[float] = []
    stats: list = []
    stop = threading.Event()

    def tick(k: int, t: float) -> None:
        starts.append(t)
        if k + 1 >= n:
            stop.set()
        if slow_every and k % slow_every == slow_every - 1:
            time.sleep(slow_s)

    loop.run(tick, stop, on_stats or stats.append)
    return starts, stats


def test_rtloop_never_runs_ahead_of_its_period_and_counts_every_tick() -> None:
    """What holds on any host: a tick never starts before its deadline, so no two ticks are closer than
    a period less the lateness tolerance, and the run is never shorter than its deadlines; every tick
    is in one statistics window. How close to 1 kHz a host keeps it is bench/'s to measure."""
    loop = RtLoop(1e-3, service="test", window=0.25)
    starts, stats = _run_loop(loop, 600)
    assert len(starts) == 600 == loop.total_ticks
    assert min(np.diff(starts)) >= 1e-3 - loop.late_tolerance
    assert starts[-1] - starts[0] >= 599e-3 - loop.late_tolerance * (loop.total_overruns + 1)
    assert stats and sum(s.ticks for s in stats) == stats[-1].total_ticks <= 600
    assert sum(s.overruns for s in stats) == stats[-1].total_overruns <= loop.total_overruns
    print(f"\nrt loop: {stats[-1]}")


def test_rtloop_counts_overruns_without_burst() -> None:
    loop = RtLoop(1e-3, service="test", window=10.0)
    starts, _ = _run_loop(loop, 400, slow_every=50, slow_s=0.004)
    slow = sum(1 for k in range(399) if k % 50 == 49)  # slow ticks followed by another tick
    # Each slow tick makes the next one late: at least one overrun each (how many more a busy host
    # adds is the host's, not the loop's).
    assert slow <= loop.total_overruns
    # After a slow tick the schedule skips ahead: no tick follows another by less than
    # period - late_tolerance (a burst catch-up would give periods near zero).
    assert min(np.diff(starts)) > 0.45e-3


def test_sim_clock_keeps_site_time_on_the_grid() -> None:
    """A late wake-up runs the missed steps; the site's time stays within half a period of the clock."""
    dt = 1e-3
    clock = SimClock(dt, max_steps=20)
    wakes = [0.0, 0.0011, 0.0019, 0.0052, 0.0060, 0.0068, 0.0081, 0.0500, 0.0510]
    times = [clock.steps(now) for now in wakes]
    assert times[0] == [0.0] and times[1] == pytest.approx([0.001]) and times[2] == pytest.approx([0.002])
    assert times[3] == pytest.approx([0.003, 0.004, 0.005])  # 3.2 periods late: three steps owed
    steps = [t for ts in times[:7] for t in ts]
    assert np.allclose(np.diff(steps), dt)  # never a skipped or repeated period
    for now, ts in zip(wakes[:7], times[:7], strict=True):
        assert abs(ts[-1] - now) <= dt / 2 + 1e-12
    # 42 periods late is a stall, not a lag: one step at the clock, the grid restarts there.
    assert clock.extra_steps == 2 and times[7] == [0.05] and clock.stalls == 1 and times[8] == pytest.approx([0.051])


def test_latest_value_and_queue() -> None:
    ep = free_endpoint()
    with zenoh.open(zconf("-l", ep)) as a, zenoh.open(zconf("-e", ep, "-l", "tcp/127.0.0.1:0")) as b:
        latest = LatestValue(b, "t/x")
        queue = PayloadQueue(b, "t/x", clock=time.time)
        # BLOCK: this checks what the two receivers keep, not the DROP policy of the control streams
        # (which may drop part of a burst on a starved host).
        pub = declare_control_publisher(a, "t/x", block=True)
        assert wait_for(lambda: pub.matching_status, 30.0)
        # Bursts of 20 until one arrives whole: on a loaded host the first puts after the matching
        # status can be lost (as in the tick-queue test above); what is judged holds whenever they
        # arrive: the queue keeps every message in order, the latest value only the newest.
        decode = master_state_decoder().decode
        seqs: list[int] = []
        burst, end = 0, time.monotonic() + 60.0
        while burst == 0 or seqs[-20:] != list(range(20 * burst - 20, 20 * burst)):
            assert time.monotonic() < end, seqs
            for i in range(20):
                pub.put(encode(master(20 * burst + i)))
            burst += 1
            wait_for(lambda: len(queue) >= 20, 5.0)  # a whole burst, or give the route time
            seqs += [decode(p).seq for _, p in queue.drain()]
        assert seqs == sorted(set(seqs))  # in order, none twice
        assert decode(latest.take()).seq == 20 * burst - 1  # only the newest is kept
        assert latest.take() is None
        latest.undeclare()
        queue.undeclare()
        pub.undeclare()
        # Loop statistics go out as JSON that any Zenoh client can read.
        stats = PayloadQueue(b, Keys().stats("test"))
        publish_stats = stats_publisher(a, Keys().stats("test"))
        # Short runs until a report arrives: the first after a new publisher may be lost (see above).
        end = time.monotonic() + 30.0
        while len(stats) == 0 and time.monotonic() < end:
            _run_loop(RtLoop(1e-3, service="test", window=0.05), 60, on_stats=publish_stats)
            wait_for(lambda: len(stats) >= 1, 1.0)
        assert len(stats) >= 1
        assert msgspec.json.decode(stats.drain()[0][1], type=LoopStats).service == "test"


def test_tick_queue_keeps_the_newest_in_order() -> None:
    # What a site's tick drains: a ring of 8. Each drain returns at most 8, in order, stamped with
    # the drain's own time; across drains nothing repeats or goes back; a burst of 20 drained whole
    # leaves its newest 8 (what the ring dropped was the oldest).
    ep = free_endpoint()
    decode = master_state_decoder().decode
    with zenoh.open(zconf("-l", ep)) as a, zenoh.open(zconf("-e", ep, "-l", "tcp/127.0.0.1:0")) as b:
        ticks = TickQueue(b, "t/tick", capacity=8)
        pub = declare_control_publisher(a, "t/tick", block=True)
        assert wait_for(lambda: pub.matching_status, 30.0)
        # Bursts of 20 until one is drained whole: on a loaded host the first puts after the matching
        # status can be lost (as in the router test below); what is judged holds whenever they arrive.
        drains: list[list[int]] = []
        burst, end = 0, time.monotonic() + 30.0
        while not (drains and drains[-1][-1] == 20 * burst - 1) and time.monotonic() < end:
            for i in range(20):
                pub.put(encode(master(20 * burst + i)))
            burst += 1
            time.sleep(0.5)
            before = time.monotonic()
            got = ticks.drain()
            assert all(t >= before for t, _ in got)
            if got:
                drains.append([decode(p).seq for _, p in got])
        last = 20 * burst - 1
        assert drains and drains[-1][-1] == last, drains
        assert all(len(d) <= 8 for d in drains) and len(drains[-1]) == 8  # a whole burst: the newest 8
        seqs = [k for d in drains for k in d]
        assert seqs == sorted(set(seqs))
        assert drains[-1] == list(range(last - 7, last + 1)) and ticks.drain() == []
        ticks.undeclare()
        pub.undeclare()


def test_router_process_routes_and_stops_cleanly() -> None:
    ep = free_endpoint()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "teleop_lab.shared.transport.router", "-l", ep],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert ep in line, line
        client = ("-m", "client", "-e", ep)
        with zenoh.open(zconf(*client)) as a, zenoh.open(zconf(*client)) as b:
            got = PayloadQueue(b, "t/r")
            pub = a.declare_publisher("t/r")
            assert wait_for(lambda: pub.matching_status, 30.0)
            # Sent until one arrives: a fresh-clone run on a loaded host once lost the single put
            # that followed the matching status (never delivered in 30 s); a stream loses nothing
            # by it, and what is tested is that the router routes and then stops cleanly.
            end = time.monotonic() + 30.0
            while not len(got) and time.monotonic() < end:
                pub.put(b"hello")
                wait_for(lambda: len(got) > 0, 0.5)
            assert len(got) > 0, "nothing published through the router arrived in 30 s"
            assert {p for _, p in got.drain()} == {b"hello"}
            got.undeclare()
            pub.undeclare()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=3) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()


def test_services_import_neither_plotting_nor_progress_bars() -> None:
    """A 1 kHz service loads what it runs: its flags come from shared.scenario_flags, not the experiment."""
    import subprocess
    import sys

    code = ("import sys, teleop_lab.master_app.service, teleop_lab.slave_app.service, teleop_lab.netem.service, "
            "teleop_lab.shared.transport.router; "
            "print(sorted(m for m in ('matplotlib', 'tqdm', 'viser') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout
