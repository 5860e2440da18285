"""``teleop demo`` supervises its services: a crash is restarted, five in a minute end the demo.

The policy is a pure rule (checked over crash times); the rest runs the real demo, kills its real
processes with SIGKILL and judges what the slave published and what the demo said: counts and
flags, never how fast anything came back.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import zenoh

from teleop_lab.shared.cli.supervisor import GIVE_UP_AFTER, RestartPolicy, next_record_path
from teleop_lab.shared.codec import slave_state_decoder
from teleop_lab.shared.record.mcap_reader import read_record
from teleop_lab.shared.transport.keys import Keys
from tests.harness.net import free_port, wait_for, zconf

ROOT = Path(__file__).resolve().parents[1]


def test_restart_policy_backs_off_and_gives_up_on_the_fifth_crash_in_a_minute() -> None:
    p = RestartPolicy()
    assert [p.crashed(t) for t in (0.0, 1.0, 2.0, 3.0)] == [0.5, 1.0, 2.0, 4.0]
    assert p.crashed(59.9) is None, "the 5th crash within 60 s gives up"
    # Crashes that a minute separates never add up: the window forgets the old ones.
    q = RestartPolicy()
    assert [q.crashed(61.0 * k) for k in range(10)] == [0.5] * 10
    # The backoff stops doubling at its cap.
    r = RestartPolicy(give_up_after=100)
    assert max(r.crashed(0.1 * k) for k in range(20)) == 8.0
    assert GIVE_UP_AFTER == 5
    assert [next_record_path("out/run.mcap", n) for n in range(3)] == ["out/run.mcap", "out/run.1.mcap",
                                                                       "out/run.2.mcap"]


class Demo:
    """``teleop demo --headless`` on a free router port, its output collected line by line."""

    def __init__(self, *flags: str) -> None:
        self.port = free_port()
        self.proc = subprocess.Popen([sys.executable, "-m", "teleop_lab.shared.cli", "demo", "--headless",
                                      "--router-port", str(self.port), *flags], cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self.reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True)  # type: ignore[arg-type]
        self.reader.start()

    def said(self, pattern: str, start: int = 0) -> re.Match | None:
        return next((m for line in self.lines[start:] if (m := re.search(pattern, line))), None)

    def pid(self, name: str, start: int = 0) -> int:
        """The pid the demo last said it started ``name`` with (at or after line ``start``)."""
        found = [int(m.group(1)) for line in self.lines[start:]
                 if (m := re.search(rf"\[demo\] (?:re)?started {name} \(pid (\d+)", line))]
        assert found, f"the demo never said it started {name}\n" + "".join(self.lines[-30:])
        return found[-1]

    def wait(self, pattern: str, timeout: float, start: int = 0) -> int:
        """The index of the first line at or after ``start`` that matches."""
        def hit() -> int | None:
            return next((i for i in range(start, len(self.lines)) if re.search(pattern, self.lines[i])), None)
        assert wait_for(lambda: hit() is not None, timeout), f"no {pattern!r} from the demo\n" + \
            "".join(self.lines[-40:])
        return hit()  # type: ignore[return-value]

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.reader.join(5)


def test_demo_restarts_crashed_services_the_slave_holds_and_resumes_and_five_crashes_end_it(
        tmp_path: Path) -> None:
    record = tmp_path / "run.mcap"
    demo = Demo("--record", str(record))
    keys, decode = Keys(), slave_state_decoder(2).decode
    session: zenoh.Session | None = None
    try:
        demo.wait(r"\[demo\] all services up", 240.0)
        session = zenoh.open(zconf("-m", "client", "-e", f"tcp/127.0.0.1:{demo.port}"))
        states: list = []
        sub = session.declare_subscriber(keys.slave_state, lambda s: states.append(decode(s.payload.to_bytes())))
        assert wait_for(lambda: len(states) > 200 and not states[-1].hold, 60.0), "the slave is not tracking"

        # The recorder: restarted on a new file, the first one kept.
        mark = len(demo.lines)
        os.kill(demo.pid("record"), signal.SIGKILL)
        demo.wait(r"restarted record \(pid \d+, restart 1\), writing .*run\.1\.mcap", 60.0, mark)

        # The proxy: while it is down the slave hears no master and holds; then it resumes by itself.
        mark, echo_before = len(demo.lines), states[-1].echo_seq
        n_before = len(states)
        os.kill(demo.pid("netem"), signal.SIGKILL)
        demo.wait(r"netem exited unexpectedly \(status -9\): restarting it in 0\.5 s", 60.0, mark)
        demo.wait(r"restarted netem \(pid \d+, restart 1\)", 60.0, mark)
        assert wait_for(lambda: any(s.hold for s in states[n_before:]), 60.0), "the slave did not hold"
        held = next(i for i in range(n_before, len(states)) if states[i].hold)
        assert wait_for(lambda: any(not s.hold and s.echo_seq > echo_before for s in states[held:]), 120.0), \
            "the slave did not resume tracking after netem came back"
        assert demo.proc.poll() is None

        # The master, killed as soon as it is started, five times: the demo gives up, exit status 1.
        for n in range(1, GIVE_UP_AFTER + 1):
            mark = len(demo.lines)
            pid = demo.pid("master")
            os.kill(pid, signal.SIGKILL)
            if n < GIVE_UP_AFTER:
                demo.wait(rf"restarted master \(pid \d+, restart {n}\)", 60.0, mark)
        demo.wait(r"master exited \(status -9\), its 5th crash within 60 s: giving up, stopping all", 60.0, mark)
        assert demo.proc.wait(60) == 1
        assert wait_for(lambda: not left_on(demo.port), 10.0), f"left running: {left_on(demo.port)}"
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        demo.close()
    backoffs = [float(m.group(1)) for line in demo.lines if (m := re.search(r"master exited unexpectedly .* "
                                                                           r"restarting it in ([\d.]+) s", line))]
    assert backoffs == [0.5, 1.0, 2.0, 4.0]
    # Both records are readable and hold the run; the second began after the restart.
    first, second = read_record(record), read_record(tmp_path / "run.1.mcap")
    m1, m2 = first.structs("/master/state"), second.structs("/master/state")
    assert m1 and m2, f"master states recorded: {len(m1)} before the recorder's crash, {len(m2)} after"
    assert m1[-1].seq < m2[0].seq


def test_demo_no_restart_stops_all_on_the_first_death() -> None:
    demo = Demo("--no-restart")
    try:
        demo.wait(r"\[demo\] all services up", 240.0)
        os.kill(demo.pid("netem"), signal.SIGKILL)
        assert demo.proc.wait(60) == 1
        assert wait_for(lambda: not left_on(demo.port), 10.0), f"left running: {left_on(demo.port)}"
    finally:
        demo.close()
    assert demo.said(r"netem exited unexpectedly \(status -9\): stopping all \(--no-restart\)")
    assert not demo.said(r"restarted")


def test_no_restart_is_in_the_help() -> None:
    out = subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli", "demo", "--help"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert "--no-restart" in out.stdout and "5 crashes" in out.stdout


def left_on(port: int) -> list[int]:
    """Pids of the demo's services for ``port`` (their command lines name the endpoint)."""
    out = subprocess.run(["pgrep", "-f", f"shared.cli .*127.0.0.1:{port}"], capture_output=True, text=True)
    return [int(p) for p in out.stdout.split()]
