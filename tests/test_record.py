"""Run records in MCAP: experiment records judged like the experiment, live records complete,
a killed recorder's file readable.

The live tests run the real services (router, netem, slave, master) on loopback on a fresh port
and ``teleop record`` as a subprocess.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from teleop_lab.shared.experiment import run, write
from teleop_lab.shared.messages import MasterState
from teleop_lab.shared.record.experiment_record import write_experiment_record
from teleop_lab.shared.record.mcap_reader import read_record
from teleop_lab.shared.record.mcap_writer import RecordWriter
from teleop_lab.shared.record.report import write_report
from teleop_lab.shared.record.schema import codec_for, struct_schema, struct_to_json
from teleop_lab.shared.scenario import load
from teleop_lab.shared.transport.player import default_topics, events_of

ROOT = Path(__file__).resolve().parents[1]


# --- format ------------------------------------------------------------------------------------


def test_json_round_trip_is_exact_and_keeps_nan() -> None:
    m = MasterState(seq=7, t_send=1797279120.1026244, q=[0.1, 1 / 3], dq=[1e-300, -2.5], ddq=[0.0, 0.0],
                    tau_h=[0.0, 0.0], tau_f=[0.0, 0.0], f_h=[0.0, 0.0], f_e_echo=[0.0, 0.0])
    data = struct_to_json(m)
    assert json.loads(data)["q"] == [0.1, 1 / 3] and json.loads(data)["echo_t_send"] is None
    back = codec_for("master/state").from_json(data)
    assert back.q == m.q and back.dq == m.dq and back.t_send == m.t_send and np.isnan(back.echo_t_send)
    schema = struct_schema(MasterState)
    assert schema["type"] == "object" and "$ref" not in json.dumps(schema)
    assert set(schema["properties"]) == set(MasterState.__struct_fields__)


# --- experiment records ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def experiment_out(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("exp") / "run"
    write(run(scenario=load("paper-2dof-contact", {"duration": 2.0, "channel.delay": 0.1})), out)
    return out


def test_experiment_record_opens_with_the_mcap_library(experiment_out: Path) -> None:
    with (experiment_out / "record.mcap").open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None  # finalized: indexed, Foxglove seeks in it
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/master/state", "/slave/state", "/slave/truth"}
        for c in topics.values():
            assert c.message_encoding == "json"
            assert summary.schemas[c.schema_id].encoding == "jsonschema"
        counts = {summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}
        assert counts == {"/master/state": 2000, "/slave/state": 2000, "/slave/truth": 2000}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert {"teleop", "scenario", "parameters", "controller", "channel", "versions", "hosts"} <= set(meta)
    assert meta["teleop"]["kind"] == "experiment"
    assert json.loads(meta["channel"]["delay_s"]) == 0.1
    assert json.loads(meta["scenario"]["json"])["name"] == "paper-2dof-contact"
    assert {"python", "numpy", "pinocchio", "zenoh", "teleop-lab"} <= set(meta["versions"])


def test_report_of_an_experiment_record_gives_the_experiment_metrics(experiment_out: Path, tmp_path: Path) -> None:
    write_report(experiment_out / "record.mcap", tmp_path / "report")
    assert (tmp_path / "report" / "metrics.json").read_text() == (experiment_out / "metrics.json").read_text()
    a, b = np.load(experiment_out / "timeseries.npz"), np.load(tmp_path / "report" / "timeseries.npz")
    assert sorted(a.files) == sorted(b.files)
    for k in a.files:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k  # bit for bit
    assert (tmp_path / "report" / "positions.png").stat().st_size > 0


# --- crash safety of the writer alone ----------------------------------------------------------

_WRITER = """
import sys, time
from teleop_lab.shared.record.mcap_writer import RecordWriter
w = RecordWriter(sys.argv[1], flush_interval=0.5)
w.metadata("teleop", {"kind": "live"})
k = 0
while True:
    t = time.time()
    w.write("/tick", b'{"k": %d, "t": %r}' % (k, t), log_time_ns=int(t * 1e9), publish_time_ns=int(t * 1e9),
            sequence=k)
    w.maybe_flush()
    k += 1
    if k == 200:
        print("ready", flush=True)
    time.sleep(0.001)
"""


def test_writer_killed_with_sigkill_leaves_a_readable_file(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], cwd=ROOT, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(2.0)
    finally:
        t_kill = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    rec = read_record(path)
    assert not rec.finalized
    msgs = rec.messages["/tick"]
    assert [m.sequence for m in msgs] == list(range(len(msgs)))  # whole, in order, no hole
    lost_s = t_kill - msgs[-1].publish_time * 1e-9
    assert lost_s < 1.0, f"lost the last {lost_s:.2f} s"
    # The official library reads it too: its seeking reader finds no footer, its streaming reader
    # reads front to back up to the cut.
    with path.open("rb") as f, pytest.raises(McapError):
        make_reader(f).get_summary()
    got = 0
    with path.open("rb") as f:
        try:
            for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                got += 1
        except McapError:
            pass  # the truncated tail (if the kill fell inside a record)
    assert got == len(msgs)


# --- live records ------------------------------------------------------------------------------


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _teleop(*args: str, **kw: object) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "teleop_lab.shared.cli", *args], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, **kw)  # type: ignore[call-overload]


def _wait_streaming(ep: str, timeout: float = 240.0) -> None:
    """Until master/state and slave/state both flow.

    The services import Pinocchio and JIT-compile for a while: ~5 s idle, ~55 s seen on a 2-core
    machine under a load of 15.
    """
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    seen: set[str] = set()
    with zenoh.open(conf) as s:
        # "teleop/**", not "teleop/*/state": in peer mode the latter received nothing from the
        # services' peers (zenoh 1.x, seen in testing), while "**" and client mode do.
        sub = s.declare_subscriber("teleop/**", lambda x: seen.add(str(x.key_expr)))
        end = time.monotonic() + timeout
        while not {"teleop/master/state", "teleop/slave/state"} <= seen:
            assert time.monotonic() < end, f"services not streaming after {timeout} s (saw {seen})"
            time.sleep(0.2)
        sub.undeclare()


@pytest.fixture(scope="module")
def services() -> Iterator[str]:
    """router, netem (250 ms), slave and master on a fresh loopback port; yields the endpoint."""
    ep = _free_endpoint()
    procs = [_teleop("router", "--listen", ep, stdout=subprocess.DEVNULL)]
    time.sleep(1.0)
    procs += [_teleop("netem", "-e", ep, "--delay", "0.25"), _teleop("slave", "-e", ep), _teleop("master", "-e", ep)]
    try:
        _wait_streaming(ep)
        yield ep
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGINT)
        for p in reversed(procs):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_lockstep_record_holds_every_message_of_the_experiments_record(tmp_path: Path) -> None:
    """``teleop demo --lockstep --record`` against ``teleop experiment``: the same messages, every field,
    bit for bit (the records' JSON writes floats in their shortest exact form), and every step once."""
    demo = subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli",
                           "demo", "--headless", "--lockstep", "--router-port", "0",
                           "--duration", "1.5", "--record", str(tmp_path / "live.mcap")],
                          cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert demo.returncode == 0, demo.stdout[-3000:]
    # What `teleop experiment` writes as its record.mcap (the same functions, without the figures).
    write_experiment_record(run(scenario=load("paper-2dof-sine", {"duration": 1.5}), keep_messages=True),
                            tmp_path / "exp.mcap")
    live, offline = read_record(tmp_path / "live.mcap"), read_record(tmp_path / "exp.mcap")
    assert live.finalized and not live.error and offline.finalized
    for topic in ("/master/state", "/slave/state", "/slave/truth"):
        got, want = [m.data for m in live.messages[topic]], [m.data for m in offline.messages[topic]]
        assert len(want) == 1500 and got == want, topic
    # The proxy's copies too: every released message, in order, none lost (T = 250 steps of 1500).
    for topic in ("/link/master/state", "/link/slave/state"):
        assert [m.sequence for m in live.messages[topic]] == list(range(1250)), topic
    stats = json.loads(live.messages["/record/stats"][-1].data)
    assert stats["overflow"] == 0 and stats["undecodable"] == 0 and stats["queued"] == 0
    # Replayed, it lasts the run's 1.5 s: its states are on step time, the services' stats (recorded
    # too) on the wall clock, so only the states play (on one axis the replay lasted ~1.8e9 s).
    assert any(t.endswith("/stats") and not t.startswith("/record/") for t in live.topics())
    topics = default_topics(live)
    assert set(topics) == {"/master/state", "/slave/state", "/slave/truth", "/link/master/state",
                           "/link/slave/state"}
    events = events_of(live, topics)
    assert events[0].t == 0.0 and events[-1].t == pytest.approx(1.499, abs=1e-9)


def test_live_recorder_killed_with_sigkill_keeps_all_but_the_last_second(services: str, tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    proc = _teleop("record", "-e", services, "--out", str(out), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                   text=True)
    try:
        # Started when its log line says so, then let it record for a while.
        line = proc.stderr.readline()
        assert "recording" in line, line
        # Until its file holds 600 master states (read as a crash would leave it), however long a
        # starved host takes: a fixed 3 s saw fewer on a loaded run.
        end = time.monotonic() + 120.0
        while time.monotonic() < end:
            time.sleep(1.0)
            try:
                if len(read_record(out).messages.get("/master/state", [])) >= 600:
                    break
            except ValueError:
                pass  # nothing whole written yet
    finally:
        t_kill = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    rec = read_record(out)
    assert not rec.finalized  # no summary, no footer: read front to back
    assert rec.metadata["teleop"]["kind"] == "live"
    msgs = rec.messages["/master/state"]
    assert len(msgs) >= 600
    lost_s = t_kill - msgs[-1].publish_time * 1e-9
    # Flushed every 0.5 s (+ one 20 ms drain); 1.5 s leaves room for a starved writer thread.
    assert lost_s < 1.5, f"the record ends {lost_s:.2f} s before the kill"
    seqs = [m.sequence for m in msgs]
    assert seqs == sorted(seqs)


def test_report_of_a_live_record(services: str, tmp_path: Path) -> None:
    out = tmp_path / "live.mcap"
    proc = _teleop("record", "-e", services, "--out", str(out), "--duration", "5", stdout=subprocess.DEVNULL)
    assert proc.wait(timeout=120) == 0
    write_report(out, tmp_path / "report")
    m = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert m["source"]["kind"] == "live" and m["delay_s"] == 0.25
    # dt is the median send period: 1 ms idle, 2.1 ms seen under a load of 30 (no timing assert);
    # the report judges every slave state the record holds (a count, not a rate).
    assert m["steps"] == len(read_record(out).messages["/slave/state"]) and m["steps"] > 100 and m["dt_s"] > 0
    assert m["tracking_nrmse"] is not None and m["tracking_nrmse"] < 1.0
    assert (tmp_path / "report" / "positions.png").exists()
    # A real-time record's states and stats share the wall clock: both play.
    assert {"/master/stats", "/slave/stats", "/master/state"} <= set(default_topics(read_record(out)))


def test_replay_republishes_under_its_prefix(experiment_out: Path) -> None:
    import zenoh

    ep = _free_endpoint()
    router = _teleop("router", "--listen", ep, stdout=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        conf = zenoh.Config()
        conf.insert_json5("connect/endpoints", json.dumps([ep]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        got: list[bytes] = []
        with zenoh.open(conf) as s:
            sub = s.declare_subscriber("replay/master/state", lambda x: got.append(x.payload.to_bytes()))
            proc = _teleop("replay", str(experiment_out / "record.mcap"), "-e", ep, "--no-gui", "--speed", "4",
                           stderr=subprocess.DEVNULL)
            assert proc.wait(timeout=120) == 0
            time.sleep(0.5)
            sub.undeclare()
    finally:
        router.send_signal(signal.SIGINT)
        router.wait(timeout=10)
    assert len(got) > 1000  # 2000 sent; a subscriber that joined late misses the first ones
    from teleop_lab.shared.codec import master_state_decoder

    msgs = [master_state_decoder(2).decode(p) for p in got]  # what the services send: validates
    seqs = [m.seq for m in msgs]
    assert seqs == sorted(seqs) and seqs[-1] == 1999
    ref = np.load(experiment_out / "timeseries.npz")
    assert np.array_equal(np.array(msgs[-1].q), ref["q_m"][-1])


def test_record_writer_is_usable_as_a_library(tmp_path: Path) -> None:
    with RecordWriter(tmp_path / "x.mcap") as w:
        w.metadata("teleop", {"kind": "live", "note": "by hand"})
        w.write("/operator/command", b'{"kind": "sine"}', log_time_ns=5, publish_time_ns=6)
    rec = read_record(tmp_path / "x.mcap")
    assert rec.finalized and rec.messages["/operator/command"][0].publish_time == 6


def test_web_ui_replay_controls_seek_and_pause_the_player(experiment_out: Path, tmp_path: Path) -> None:
    """``teleop replay`` serves the web UI; its Replay folder drives the player, seen on the clock."""
    import re

    import zenoh

    from tests.harness.viser_client import ViserClient

    ep = _free_endpoint()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    router = _teleop("router", "--listen", ep, stdout=subprocess.DEVNULL)
    log = (tmp_path / "replay.log").open("w+")
    replay = None
    client = None
    try:
        time.sleep(1.0)
        replay = _teleop("replay", str(experiment_out / "record.mcap"), "-e", ep, "--paused", "--loop",
                         "--port", str(port), "--rate", "15", "--lighting", "simple", stdout=log,
                         stderr=subprocess.STDOUT, text=True)
        conf = zenoh.Config()
        conf.insert_json5("connect/endpoints", json.dumps([ep]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        clocks: list[dict] = []
        with zenoh.open(conf) as z:
            sub = z.declare_subscriber("replay/replay/clock", lambda x: clocks.append(json.loads(x.payload.to_bytes())))

            def until(cond, what: str, timeout: float = 30.0) -> None:  # noqa: ANN001
                end = time.monotonic() + timeout
                while time.monotonic() < end:
                    assert replay.poll() is None, f"teleop replay exited:\n{(tmp_path / 'replay.log').read_text()}"
                    if cond():
                        return
                    time.sleep(0.05)
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what}; last clock "
                                     f"{clocks[-1] if clocks else None}")

            until(lambda: re.search(r"serving (http://\S+)", (tmp_path / "replay.log").read_text()), "the page",
                  120.0)
            url = re.search(r"serving (http://\S+)", (tmp_path / "replay.log").read_text()).group(1)
            client = ViserClient(url)
            folder = client.wait_for("Replay", "GuiFolderMessage")
            # The page shows the folder only once it has seen the player's clock over Zenoh.
            until(lambda: client.props(folder)["visible"], "the Replay folder to show")
            for live_only in ("Operator input", "Network (netem proxy)", "Slave", "Run"):
                until(lambda n=live_only: not client.props(client.find(n, "GuiFolderMessage"))["visible"],
                      f"{live_only} to hide during the replay")
            until(lambda: any("**REPLAY** of `record.mcap`" in c for c in client.markdown()), "the replay banner")
            slider, button = client.wait_for("Time (s)"), client.wait_for("Play", "GuiButtonMessage")
            assert client.props(slider)["max"] == pytest.approx(1.999, abs=0.01)
            until(lambda: clocks and not clocks[-1]["playing"], "a paused clock")

            # Seek while paused: the player's clock stands exactly there.
            client.set_value(slider, 1.25)
            until(lambda: clocks and clocks[-1]["t"] == 1.25 and not clocks[-1]["playing"], "the seek to 1.25 s")
            # Play: the clock runs on from the seek.
            client.click(button)
            until(lambda: clocks[-1]["playing"] and clocks[-1]["t"] > 1.3, "play")
            until(lambda: client.props(button)["label"] == "Pause", "the button to read Pause")
            # The views are the live ones, fed by the replayed streams (the status panel's watchdog line).
            until(lambda: any("tracking the delayed master" in c for c in client.markdown()),
                  "the page to show the replayed slave")
            # Pause: the clock stops and stays.
            client.click(button)
            until(lambda: not clocks[-1]["playing"], "pause")
            time.sleep(0.5)
            t_paused = clocks[-1]["t"]
            time.sleep(0.5)
            assert clocks[-1]["t"] == t_paused and not clocks[-1]["playing"]
            # Speed.
            client.set_value(client.wait_for("Speed"), "0.25")
            until(lambda: clocks[-1]["speed"] == 0.25, "speed 0.25")
            sub.undeclare()
    finally:
        if client is not None:
            client.close()
        for p in (replay, router):
            if p is not None:
                p.send_signal(signal.SIGINT)
        for p in (replay, router):
            if p is not None:
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    assert replay.returncode == 0, (tmp_path / "replay.log").read_text()


def test_sweep_writes_a_record_per_run_and_report_reproduces_its_metrics(tmp_path: Path) -> None:
    """``teleop sweep`` leaves ``runs/<run>/record.mcap`` per run; ``teleop report`` of one gives its metrics."""
    import csv

    out = tmp_path / "sweep"
    proc = _teleop("sweep", "--controllers", "ismc", "pd", "--delays", "0.1", "--duration", "2", "--jobs", "1",
                   "--out", str(out), "--no-progress", stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, log
    rows = list(csv.DictReader((out / "sweep.csv").open()))
    assert len(rows) == 4  # ismc and pd, each at T = 0 (the reference) and 0.1 s
    for row in rows:
        folder = out / "runs" / f"{row['controller']}_T{float(row['delay_s']):g}_seed{row['seed']}"
        with (folder / "record.mcap").open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None
            counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert counts == {"/master/state": 2000, "/slave/state": 2000, "/slave/truth": 2000}, counts
        assert meta["teleop"]["kind"] == "experiment" and meta["controller"]["slave"] == row["controller"]
        assert json.loads(meta["channel"]["delay_s"]) == float(row["delay_s"])

    run = out / "runs" / "pd_T0.1_seed0"
    rep = _teleop("report", str(run / "record.mcap"), "--out", str(tmp_path / "report"), stdout=subprocess.PIPE,
                  stderr=subprocess.STDOUT, text=True)
    log, _ = rep.communicate(timeout=300)
    assert rep.returncode == 0, log
    reported = json.loads((tmp_path / "report" / "metrics.json").read_text())
    swept = json.loads((run / "metrics.json").read_text())
    common = set(reported) & set(swept)
    assert {"tracking_nrmse", "manifold_rms", "delay_s"} <= common and len(common) >= 10, sorted(common)
    assert {k: reported[k] for k in common} == {k: swept[k] for k in common}
    row = next(r for r in rows if r["controller"] == "pd" and float(r["delay_s"]) == 0.1)
    for key in ("tracking_nrmse", "tracking_rmse", "tracking_max_error", "tracking_nrmse_free"):
        if key in reported:
            # metrics.json rounds to 9 decimals, the CSV to 9 significant digits.
            assert reported[key] == pytest.approx(float(row[key]), rel=1e-8, abs=1e-9), key
