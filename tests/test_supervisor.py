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

from teleop_lab.shared.cli.supervisor import MAX_RESTARTS, RestartPolicy, next_record_path
from teleop_lab.shared.codec import slave_state_decoder
from teleop_lab.shared.record.mcap_reader import read_record
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.lockstep import SeqStream
from tests.harness.net import free_port, wait_for, zconf
from tests.harness.procs import services_on_port

ROOT = Path(__file__).resolve().parents[1]


def test_restart_policy_backs_off_and_gives_up_at_the_sixth_crash_in_a_minute() -> None:
    p = RestartPolicy()
    assert [p.crashed(t) for t in (0.0, 1.0, 2.0, 3.0, 4.0)] == [0.5, 1.0, 2.0, 4.0, 8.0]
    assert p.crashed(59.9) is None, "the 6th crash within 60 s gives up"
    # Crashes that a minute separates never add up: the window forgets the old ones.
    q = RestartPolicy()
    assert [q.crashed(61.0 * k) for k in range(10)] == [0.5] * 10
    # The backoff stops doubling at its cap.
    r = RestartPolicy(max_restarts=100)
    assert max(r.crashed(0.1 * k) for k in range(20)) == 8.0
    assert MAX_RESTARTS == 5
    assert [next_record_path("out/run.mcap", n) for n in range(3)] == ["out/run.mcap", "out/run.1.mcap",
                                                                       "out/run.2.mcap"]


class Demo:
    """``teleop demo`` (``--headless`` unless ``web``) on a free router port, its output collected line by line."""

    def __init__(self, *flags: str, web: bool = False) -> None:
        self.port = free_port()
        argv = [sys.executable, "-m", "teleop_lab.shared.cli", "demo", *([] if web else ["--headless"]),
                "--router-port", str(self.port), *flags]
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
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
        print("".join(line for line in self.lines if " step " not in line))  # shown when a test fails


def test_demo_restarts_the_proxy_the_slave_holds_and_resumes_and_the_sixth_crash_ends_it() -> None:
    """Real time: what holds on any host (the slave held, then tracked; the messages the demo printed)."""
    demo = Demo()
    keys, decode = Keys(), slave_state_decoder(2).decode
    session: zenoh.Session | None = None
    try:
        demo.wait(r"\[demo\] all services up", 240.0)
        session = zenoh.open(zconf("-m", "client", "-e", f"tcp/127.0.0.1:{demo.port}"))
        states: list = []
        sub = session.declare_subscriber(keys.slave_state, lambda s: states.append(decode(s.payload.to_bytes())))
        assert wait_for(lambda: len(states) > 200 and not states[-1].hold, 60.0), "the slave is not tracking"

        # The proxy: while it is down the slave hears no master and holds; then it resumes by itself.
        mark, echo_before, n_before = len(demo.lines), states[-1].echo_seq, len(states)
        os.kill(demo.pid("netem"), signal.SIGKILL)
        demo.wait(r"netem exited unexpectedly \(status -9\): restarting it in 0\.5 s", 60.0, mark)
        demo.wait(r"restarted netem \(pid \d+, restart 1\)", 60.0, mark)
        assert wait_for(lambda: any(s.hold for s in states[n_before:]), 60.0), "the slave did not hold"
        held = next(i for i in range(n_before, len(states)) if states[i].hold)
        assert wait_for(lambda: any(not s.hold and s.echo_seq > echo_before for s in states[held:]), 120.0), \
            "the slave did not resume tracking after netem came back"
        assert demo.proc.poll() is None

        # The master, killed as soon as it is started, six times: five restarts, then the demo gives up.
        for n in range(1, MAX_RESTARTS + 2):
            mark = len(demo.lines)
            os.kill(demo.pid("master"), signal.SIGKILL)
            if n <= MAX_RESTARTS:
                demo.wait(rf"restarted master \(pid \d+, restart {n}\)", 60.0, mark)
        demo.wait(r"master exited \(status -9\), its crash 6 within 60 s \(restarted 5 times\): giving up, "
                  r"stopping all", 60.0, mark)
        assert demo.proc.wait(60) == 1
        assert wait_for(lambda: not services_on_port(demo.port), 10.0), f"left running: {services_on_port(demo.port)}"
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        demo.close()
    backoffs = [float(m.group(1)) for line in demo.lines if (m := re.search(r"master exited unexpectedly .* "
                                                                           r"restarting it in ([\d.]+) s", line))]
    assert backoffs == [0.5, 1.0, 2.0, 4.0, 8.0]


#: The lockstep run: 15 s simulated; the test needs about a third of it (six kills, each waited out).
LOCKSTEP_S = 15.0
#: What each service logs once it is up.
UP = {"web": r"\[web\] .*https?://", "record": r"\[record\] INFO recording", "router": r"\[router\] .*listening",
      "master": r"\[master\] INFO master running", "slave": r"\[slave\] INFO slave running",
      "netem": r"\[netem\] .*ready"}


def test_demo_lockstep_restarts_each_service_and_finishes_the_run(tmp_path: Path) -> None:
    """Lockstep, with the web UI and a recorder: each of the six services killed once, in turn.

    Each is restarted; the run goes on (the router, the web UI and the recorder are not part of
    the clock) or pauses and resumes (the sites, the proxy); after the proxy's restart the slave
    holds by its watchdog rule and then tracks the master's new messages; the demo reaches the
    end of the run, prints its summary with the restarts and exits 0; both records are readable.
    """
    record = tmp_path / "run.mcap"
    demo = Demo("--lockstep", "--duration", repr(LOCKSTEP_S), "--record", str(record), "--web-port", "0",
                web=True)
    keys = Keys()
    session: zenoh.Session | None = None
    try:
        demo.wait(r"\[demo\] all services up, lockstep clock", 240.0)
        # A peer, as the demo is: direct links to the sites keep this session hearing them while the
        # router is down (what it misses while its links come up only delays what it waits for).
        session = zenoh.open(zconf("-m", "peer", "-e", f"tcp/127.0.0.1:{demo.port}"))
        slave = SeqStream()
        sub = session.declare_subscriber(keys.slave_state, slave)
        decode = slave_state_decoder(2).decode

        def newest() -> int:
            return max(slave.by_seq, default=-1)

        assert wait_for(lambda: newest() > 500, 120.0), "the run is not stepping"
        for victim in ("web", "record", "router", "master", "slave", "netem"):
            mark, k = len(demo.lines), newest()
            os.kill(demo.pid(victim), signal.SIGKILL)
            back = demo.wait(rf"restarted {victim} \(pid \d+, restart 1\)", 60.0, mark)
            demo.wait(UP[victim], 120.0, back)  # up again before the next kill (a recorder starting while
            # the router is down exits: restarted again, rightly, but no longer the one this test counts)
            # The run goes on (or resumes): 500 more steps, the last of them tracking (no hold).
            assert wait_for(lambda k=k: newest() > k + 500 and not decode(slave.by_seq[newest()]).hold, 120.0), \
                f"the run did not go on after {victim}'s restart (step {newest()}, killed at {k})\n" + \
                "".join(demo.lines[-30:])
            if victim == "netem":
                # Its delay lines were lost with it: the slave held, then took the new messages.
                after = [decode(slave.by_seq[j]) for j in sorted(slave.by_seq) if j > k]
                assert any(x.hold for x in after), "the slave did not hold after the proxy's restart"
            assert demo.proc.poll() is None, f"the demo stopped after {victim}'s crash"
        assert demo.proc.wait(300) == 0, "".join(demo.lines[-30:])
        sub.undeclare()
    finally:
        if session is not None:
            session.close()
        demo.close()
    restarts = demo.said(r"restarts during the run: (.*); (.*)")
    assert restarts, "".join(demo.lines[-20:])
    assert set(restarts.group(1).split(", ")) == {f"{v} 1" for v in ("web", "record", "router", "master",
                                                                       "slave", "netem")}
    assert "not the experiment's" in restarts.group(2)
    assert demo.said(rf"{int(LOCKSTEP_S * 1000)} steps in [\d.]+ s of wall time")
    # The first record was cut by the kill, the second was closed at the end: both readable.
    m1, m2 = read_record(record).structs("/master/state"), read_record(tmp_path / "run.1.mcap").structs("/master/state")
    assert m1 and m2 and m1[-1].seq < m2[0].seq


def test_demo_no_restart_stops_all_on_the_first_death() -> None:
    demo = Demo("--no-restart")
    try:
        demo.wait(r"\[demo\] all services up", 240.0)
        os.kill(demo.pid("netem"), signal.SIGKILL)
        assert demo.proc.wait(60) == 1
        assert wait_for(lambda: not services_on_port(demo.port), 10.0), f"left running: {services_on_port(demo.port)}"
    finally:
        demo.close()
    assert demo.said(r"netem exited unexpectedly \(status -9\): stopping all \(--no-restart\)")
    assert not demo.said(r"restarted")


def test_no_restart_is_in_the_help() -> None:
    out = subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli", "demo", "--help"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    text = " ".join(out.stdout.split())  # argparse wraps the help
    assert "--no-restart" in text and "up to 5 times within 60 s; its 6th crash stops all" in text
