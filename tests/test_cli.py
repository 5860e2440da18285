"""The command line fails loudly and alike: one line naming what is wrong, no traceback, the exit
status (2 for a bad flag, file or value; 1 for a run that cannot happen), nothing started or written.

Every command runs as the user runs it: ``python -m teleop_lab.shared.cli ...`` in a subprocess,
against real routers where one is needed.
"""

from __future__ import annotations

import importlib.metadata
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from teleop_lab.shared.cli import COMMANDS
from teleop_lab.shared.cli.demo import check_args, parse_args, pick_port
from teleop_lab.shared.record.mcap_writer import RecordWriter
from teleop_lab.shared.record.schema import json_encode
from teleop_lab.shared.scenario import CONTROLLERS
from tests.harness import procs
from tests.harness.net import free_port, wait_for
from tests.harness.router import open_session, running_router
from tests.harness.stack import K, Stack

ROOT = Path(__file__).resolve().parents[1]


def teleop(*args: str, timeout: float = 120.0, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    """``teleop ARGS`` as a user runs it; its exit status and output."""
    return subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout)


def one_error_line(proc: subprocess.CompletedProcess[str]) -> str:
    """The one line a failed command printed on stderr (asserting it is one, with no traceback)."""
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    return lines[0]


# --- teleop record: a recorder that reaches nothing says so -----------------------------------


@pytest.mark.parametrize("connect", [False, True], ids=["no-connect", "no-router-there"])
def test_record_that_reaches_no_router_exits_1_within_10_s_and_writes_nothing(tmp_path: Path, connect: bool) -> None:
    args = ["-e", f"tcp/127.0.0.1:{free_port()}"] if connect else []  # a port nobody listens on
    out = tmp_path / "run.mcap"
    t0 = time.monotonic()
    proc = teleop("record", *args, "--out", str(out), timeout=30)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 1
    line = one_error_line(proc)
    assert line.startswith("error: teleop record: reached no Zenoh router or peer within 5 s"), line
    assert "no file written" in line
    assert not out.exists() and list(tmp_path.iterdir()) == []
    assert elapsed < 10.0  # the issue's bound; the recorder's own wait is 5 s


def test_record_as_a_client_of_a_missing_router_fails_at_once(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = teleop("record", "-m", "client", "-e", endpoint, "--out", str(tmp_path / "run.mcap"), timeout=30)
    assert proc.returncode == 1
    assert one_error_line(proc).startswith(f"error: teleop record: cannot open a Zenoh session ({endpoint})")
    assert list(tmp_path.iterdir()) == []


def test_record_on_a_router_without_a_run_exits_1_and_keeps_no_file(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    with running_router(tmp_path) as (endpoint, _router, _session):
        proc = teleop("record", "-e", endpoint, "--out", str(out), "--wait", "2", timeout=60)
    assert proc.returncode == 1
    # Its INFO line says it started; the error is the one line after it.
    assert "Traceback" not in proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "no control stream under teleop/" in errors[0], proc.stderr
    assert "no file written" in errors[0]
    assert not out.exists()


@pytest.mark.parametrize("flags, what", [(["--wait", "0"], "--wait 0.0"), (["--duration", "-1"], "--duration -1.0"),
                                         (["--out", "/nonexistent-dir/run.mcap"], "no such folder")])
def test_record_bad_flag_exits_2(tmp_path: Path, flags: list[str], what: str) -> None:
    args = ["--out", str(tmp_path / "run.mcap"), *flags]
    proc = teleop("record", *args, timeout=30)
    assert proc.returncode == 2
    assert what in one_error_line(proc)
    assert list(tmp_path.iterdir()) == []


# --- teleop demo: the router keeps its port; every flag checked before anything starts ---------


def _time_wait_on(port: int) -> None:
    """Leave a connection in TIME-WAIT on ``port``, as a stopped router leaves its accepted links: the
    side that closes first keeps it, so the listening side closes first."""
    with socket.socket() as listener:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", port))
        listener.listen()
        client = socket.create_connection(("127.0.0.1", port))
        accepted, _ = listener.accept()
        accepted.close()  # the active close: this end (local port ``port``) goes to TIME-WAIT
        client.recv(1)  # the FIN has arrived
        client.close()


def test_port_probe_accepts_a_port_held_only_by_time_wait_and_refuses_a_listened_one(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = procs.start(tmp_path, "router", "--listen", endpoint)
    session = open_session(endpoint, mode="client")
    try:
        assert pick_port(port) != port  # the router listens: busy
    finally:
        session.close()
        assert procs.stop(router) == 0
    _time_wait_on(port)
    with socket.socket() as plain:  # without SO_REUSEADDR, the lingering connection blocks the port
        with pytest.raises(OSError):
            plain.bind(("127.0.0.1", port))
    assert pick_port(port) == port
    # And a router really starts there again, which is what the demo does next.
    again = procs.start(tmp_path, "router2", "--listen", endpoint, command="router")
    try:
        open_session(endpoint, mode="client").close()
        assert again.poll() is None
    finally:
        procs.stop(again)


def test_demo_refuses_bad_flags_in_one_line_before_starting_anything(tmp_path: Path) -> None:
    port = free_port()
    proc = teleop("demo", "--headless", "--router-port", str(port), "--delay", "-1", timeout=60)
    assert proc.returncode == 2
    assert one_error_line(proc) == "error: channel.delay = -1.0: must be >= 0"
    assert proc.stdout == ""  # not even the compile note: nothing ran
    with socket.socket() as s:  # no router was started on the port
        s.bind(("127.0.0.1", port))
    # Several mistakes: all named at once.
    proc = teleop("demo", "--headless", "--router-port", "70000", "--web-port", "-1", "--record",
                  str(tmp_path / "no" / "run.mcap"), "--duration", "-2", timeout=60)
    assert proc.returncode == 2
    line = one_error_line(proc)
    for what in ("--router-port 70000", "--web-port -1", f"--record {tmp_path / 'no' / 'run.mcap'}: no such folder",
                 "duration = -2.0: must be > 0"):
        assert what in line, line
    assert proc.stdout == "" and list(tmp_path.iterdir()) == []
    for flags, want in ((["--pace", "2"], "--pace 2: only a --lockstep run is paced"),
                        (["--lockstep", "--pace", "nan"],
                         "--pace nan: must be a number >= 0 (0: as fast as possible)")):
        proc = teleop("demo", "--headless", "--router-port", str(port), *flags, timeout=60)
        assert proc.returncode == 2 and one_error_line(proc) == f"error: {want}", (flags, proc.stderr)


def test_demo_port_is_a_deprecated_alias_of_router_port() -> None:
    args = parse_args(["--port", "7500"])
    _, notes = check_args(args)
    assert args.router_port == 7500
    assert len(notes) == 1 and "--port is deprecated" in notes[0] and "--router-port" in notes[0]
    args = parse_args([])
    assert check_args(args)[1] == [] and args.router_port == 7447
    proc = teleop("demo", "--port", "7500", "--router-port", "7501", timeout=60)
    assert proc.returncode == 2 and "give only --router-port" in one_error_line(proc)


# --- teleop report / replay: a bad file is named, exit 2 ---------------------------------------


def _record(path: Path) -> Path:
    """A small real record: metadata and 50 messages on one channel, by the project's writer."""
    with RecordWriter(path) as w:
        w.metadata("teleop", {"kind": "live"})
        w.channel("/tick")
        for k in range(50):
            w.write("/tick", json_encode({"k": k}), log_time_ns=k * 1000, publish_time_ns=k * 1000, sequence=k)
    return path


def _bad_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    whole = _record(tmp_path / "whole.mcap").read_bytes()
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "some.toml").write_text('base = "paper-1dof"\n')
    (tmp_path / "cut.mcap").write_bytes(whole[:20])
    return {"missing": (tmp_path / "nope.mcap", "no such file"),
            "empty": (tmp_path / "empty.mcap", "empty file (0 bytes), not an MCAP record"),
            "not-mcap": (tmp_path / "some.toml", "not an MCAP record (it does not start with MCAP's magic bytes)"),
            "truncated": (tmp_path / "cut.mcap", "truncated MCAP record (20 bytes: it ends inside its header)"),
            "folder": (tmp_path, "is a folder, not an MCAP record")}


@pytest.mark.parametrize("kind", ["missing", "empty", "not-mcap", "truncated", "folder"])
def test_report_and_replay_of_a_bad_file_exit_2_naming_it(tmp_path: Path, kind: str) -> None:
    path, why = _bad_files(tmp_path)[kind]
    out = tmp_path / "report"
    for args in (["report", str(path), "--out", str(out)], ["replay", str(path), "--no-gui"]):
        proc = teleop(*args, timeout=60)
        assert proc.returncode == 2, (args, proc.stderr)
        assert one_error_line(proc) == f"error: {path}: {why}", args
    assert not out.exists()


def test_report_and_replay_of_a_record_cut_before_any_message_exit_2(tmp_path: Path) -> None:
    whole = _record(tmp_path / "whole.mcap").read_bytes()
    # Cut after the header and the metadata, before the first chunk of messages is whole.
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: whole.index(b"/tick")])
    out = tmp_path / "report"
    proc = teleop("report", str(cut), "--out", str(out), timeout=60)
    assert proc.returncode == 2
    line = one_error_line(proc)
    assert line.startswith(f"cannot judge: {cut}: ") and "it is truncated" in line, line
    proc = teleop("replay", str(cut), "--no-gui", timeout=60)
    assert proc.returncode == 2
    line = one_error_line(proc)
    assert line.startswith(f"error: {cut}: nothing to play") and "it is truncated" in line, line
    assert not out.exists()


# --- scenarios: every mistake at once ---------------------------------------------------------


def test_a_scenario_with_several_mistakes_reports_them_all_in_one_line(tmp_path: Path) -> None:
    toml = tmp_path / "two.toml"
    toml.write_text('base = "paper-2dof-sine"\n[slave]\nK_i = [1.0, -3.0]\nbogus = 1\n[channel]\nloss = 2.0\n')
    out = tmp_path / "out"
    proc = teleop("experiment", "--scenario", str(toml), "--out", str(out), "--controller", "nope", timeout=120)
    assert proc.returncode == 2
    line = one_error_line(proc)
    assert line.startswith("error: 4 mistakes: ")
    for what in ("slave.K_i[1] = -3.0: must be >= 0", "slave.bogus = 1: unknown key",
                 "channel.loss = 2.0: must be <= 1",
                 "controller = 'nope': must be one of 'ismc', 'ismc-fd', 'pd', 'pf', 'wave', 'tdpa'"):
        assert what in line, line
    assert not out.exists()


# --- version and help -------------------------------------------------------------------------


def test_version_names_the_package_version() -> None:
    proc = teleop("--version", timeout=30)
    assert proc.returncode == 0
    assert proc.stdout.startswith(f"teleop-lab {importlib.metadata.version('teleop-lab')}")
    if (ROOT / ".git").exists():
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                              text=True).stdout.strip()
        assert proc.stdout.strip().endswith(f"(git {head})")


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_help_is_plain_text(command: str) -> None:
    proc = teleop(command, "--help", timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith(f"usage: teleop {command}")
    for markup in ("``", ":mod:`", ":func:`", ":class:`"):
        assert markup not in proc.stdout, (command, markup)


def test_help_says_what_each_flag_does() -> None:
    text = teleop("experiment", "--help").stdout
    assert ", ".join(CONTROLLERS) in " ".join(text.split())
    text = " ".join(teleop("router", "--help").stdout.split())
    assert "always router for this program" in text
    text = teleop("sweep", "--help").stdout
    options = text[text.index("options:"):]
    # Every option line of argparse's help has its text on the same line or the next one.
    lines = options.splitlines()[1:]
    for i, line in enumerate(lines):
        if line.startswith("  -"):
            rest = line.strip().split("  ", 1)
            described = len(rest) == 2 or (i + 1 < len(lines) and lines[i + 1].startswith(" " * 10))
            assert described, line
    text = teleop("demo", "--help").stdout
    assert "--router-port" in text and "--port PORT" not in text.replace("--router-port PORT", "").replace(
        "--web-port PORT", "")



# --- the sites log every run-time setting they applied ----------------------------------------


def test_each_site_logs_every_setting_it_applied_once(tmp_path: Path) -> None:
    slave_settings = [{"wall": {"enabled": True, "position": 0.3}}, {"observer": "finite-difference"},
                      {"controller": "pd"}, {"reset": True}]
    st = Stack(tmp_path, clock="realtime", delay=0.05).boot(("netem", "slave", "master"), track=False)
    try:
        for setting in slave_settings:
            st.session.put(K.slave_config, json.dumps(setting))
        st.session.put(K.slave_config, json.dumps({"wall": {"position": "far"}}))  # refused
        st.session.put(K.master_config, json.dumps({"controller": "pd"}))
        assert wait_for(lambda: st.counter("slave", "configs") == 4 and st.counter("master", "configs") == 1
                        and (st.stats.get("slave")[-1]["drops"].get("config") == 1), 60.0, 0.2)
        assert wait_for(lambda: any("dropped" in line for line in st.log_lines("slave")), 10.0, 0.2)
    finally:
        st.close()
    slave = [line for line in st.log_lines("slave") if " applied: " in line]
    assert slave == [
        '[slave] INFO slave config applied: {"wall": {"enabled": true, "position": 0.3}}',
        '[slave] INFO slave config applied: {"observer": "finite-difference"}',
        '[slave] INFO slave config applied: {"controller": "pd"} (the site restarted from rest)',
        '[slave] INFO slave config applied: {"reset": true} (the site restarted from rest)',
    ]
    assert [line for line in st.log_lines("master") if " applied: " in line] == [
        '[master] INFO master config applied: {"controller": "pd"} (the site restarted from rest)']
    refused = [line for line in st.log_lines("slave") if "dropped" in line]
    assert len(refused) == 1 and "config=1" in refused[0] and "wall.position" in refused[0], refused


# --- bad Zenoh flags and output folders: one line, exit 2 -------------------------------------


@pytest.mark.parametrize("command, flags, want", [
    ("router", ["-l", "garbage"], "teleop router: Zenoh configuration (-l garbage): Endpoints must be of the form"),
    ("router", ["-c", "/nonexistent/z.json5"], "teleop router: Zenoh configuration (--config /nonexistent/z.json5): "
                                                 "No such file or directory"),
    ("master", ["-c", "/nonexistent/z.json5"], "error: Zenoh configuration (--config /nonexistent/z.json5): "
                                                 "No such file or directory"),
    ("netem", ["-e", "garbage"], "teleop netem: Zenoh configuration (-e garbage): Endpoints must be of the form"),
    ("netem", ["--pace", "1"], "teleop netem: --pace 1: only the lockstep clock is paced (--clock lockstep)"),
    ("netem", ["--clock", "lockstep", "--pace", "-1"], "teleop netem: --pace -1.0: must be a number >= 0"),
])
def test_bad_zenoh_flags_exit_2_in_one_line(command: str, flags: list[str], want: str) -> None:
    proc = teleop(command, *flags, timeout=60)
    assert proc.returncode == 2
    line = one_error_line(proc)
    assert line.startswith(want), line
    assert ".rs:" not in line  # no Rust source locations


def test_record_with_a_bad_zenoh_config_exits_2_and_writes_nothing(tmp_path: Path) -> None:
    proc = teleop("record", "-c", str(tmp_path / "none.json5"), "--out", str(tmp_path / "run.mcap"), timeout=60)
    assert proc.returncode == 2
    assert one_error_line(proc).startswith(f"error: Zenoh configuration (--config {tmp_path / 'none.json5'})")
    assert list(tmp_path.iterdir()) == []


def test_experiment_and_report_refuse_an_out_that_is_a_file_before_running(tmp_path: Path) -> None:
    file = tmp_path / "taken"
    file.write_text("x")
    proc = teleop("experiment", "--scenario", "paper-1dof", "--duration", "0.2", "--out", str(file), timeout=120)
    assert proc.returncode == 2
    assert one_error_line(proc) == f"error: --out {file}: not a folder"
    rec = _record(tmp_path / "r.mcap")
    proc = teleop("report", str(rec), "--out", str(file), timeout=120)
    assert proc.returncode == 2
    assert one_error_line(proc) == f"error: --out {file}: not a folder"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.mcap", "taken"] and file.read_text() == "x"


# --- logs: the proxy stops without Zenoh errors; no colour codes in files ---------------------


# Zenoh's own error when a sample arrives before the declaration of the key expression it names,
# logged 1.1 s after netem was ready while its links came up: a race inside Zenoh between declarations
# and data on a new link (eclipse-zenoh/zenoh#2529), not a line of ours and not a stop (seen once, in
# the CI run of stop 25).
ZENOH_LINK_RACE = "zenoh::api::session: Received Data for unknown expr_id"
# Zenoh's start-up, when its connection to the router took longer than the scouting delay (500 ms): on a
# loaded host (the CI run of stop 28, with the test image building beside it), not a stop, not a line of ours.
ZENOH_SLOW_START = "zenoh::net::runtime::orchestrator: Scouting delay elapsed before start conditions are met"


def test_netem_stops_without_error_lines_and_logs_no_colour_codes_into_files(tmp_path: Path) -> None:
    st = Stack(tmp_path, clock="realtime", delay=0.05).boot(("slave", "master"), track=False)
    try:
        for run in range(3):
            # RUST_LOG=info: Zenoh's own logger writes lines too (the default is errors only).
            seen = len(st.stats.get("netem"))
            netem = procs.start(tmp_path, f"netem{run}", *st.argv("netem"), command="netem", env={"RUST_LOG": "info"})
            # Both directions flowing through it: the sites keep publishing to it while it stops.
            assert wait_for(lambda seen=seen: len(w := st.stats.get("netem")) > seen
                            and w[-1]["master/state"]["released"] > 200 and w[-1]["slave/state"]["released"] > 200,
                            90.0, 0.2)
            assert procs.stop(netem) == 0
            lines = procs.log_lines(tmp_path, f"netem{run}")
            assert any("zenoh::" in line for line in lines)  # Zenoh's logger did write into the file
            assert not [line for line in lines if "\x1b[" in line]
            assert not [line for line in lines if (" ERROR " in line or " WARN " in line)
                        and ZENOH_LINK_RACE not in line and ZENOH_SLOW_START not in line], lines
            assert lines[-1].endswith("netem INFO stopped")
    finally:
        st.close()


def test_scenario_loader_raises_one_error_holding_every_mistake_of_file_and_overrides(tmp_path: Path) -> None:
    from teleop_lab.shared.scenario import ScenarioError, load

    toml = tmp_path / "s.toml"
    toml.write_text('base = "paper-1dof"\nduration = 0.0\n[wall]\nstiffness = -5.0\n')
    with pytest.raises(ScenarioError) as info:
        load(str(toml), {"channel.delay": -1.0, "observer.kind": "kalman"})
    err = info.value
    assert [e.path for e in err.errors] == ["duration", "channel.delay", "observer.kind", "wall.stiffness"]
    assert (err.path, err.value) == ("duration", 0.0)  # the first mistake's, as a single error has
    assert str(err).startswith("4 mistakes: duration = 0.0: must be > 0; channel.delay = -1.0: must be >= 0; ")
    # A single mistake reads as before.
    with pytest.raises(ScenarioError, match=r"^channel\.delay = -1\.0: must be >= 0$"):
        load("paper-1dof", {"channel.delay": -1.0})


@pytest.mark.parametrize("flag", ["-h", "--version", "experiment --help"])
def test_output_into_a_closed_pipe_is_no_traceback(flag: str) -> None:
    # `head -c 0` exits before the program writes: its first write meets a closed pipe.
    proc = subprocess.run(f"{sys.executable} -m teleop_lab.shared.cli {flag} | head -c 0", shell=True,
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert "Traceback" not in proc.stderr and "BrokenPipeError" not in proc.stderr, proc.stderr
