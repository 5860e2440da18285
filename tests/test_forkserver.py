"""The fork server of the lockstep matrix (tests/harness/forkserver.py) hands back what a command
would: the exit status, the log, the process group, the arguments as given."""

from __future__ import annotations

import json
import signal
from pathlib import Path

from tests.harness import forkserver, procs
from tests.harness.net import free_port, wait_for


def test_a_forked_command_exits_as_the_command_does_and_logs_to_its_file(tmp_path: Path) -> None:
    bad = forkserver.start(tmp_path, "netem", "--delay", "-1")
    assert bad.wait(60) == 2
    lines = procs.log_lines(tmp_path, "netem")
    assert any("-1" in line and "must be" in line for line in lines), lines
    assert bad.args[3:] == ["netem", "--delay", "-1"]


def test_a_forked_service_leads_its_own_group_and_a_kill_is_its_status(tmp_path: Path) -> None:
    router = forkserver.start(tmp_path, "router", "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert wait_for(lambda: any("listening" in line for line in procs.log_lines(tmp_path, "router")), 60.0), \
        procs.log_lines(tmp_path, "router")
    assert router.poll() is None
    procs.kill(router, signal.SIGKILL)  # to its process group: it is a group of its own
    assert router.returncode == -signal.SIGKILL
    stopped = forkserver.start(tmp_path, "router", "--listen", f"tcp/127.0.0.1:{free_port()}")
    assert wait_for(lambda: sum("listening" in line for line in procs.log_lines(tmp_path, "router")) >= 2, 60.0)
    assert procs.stop(stopped) == 0  # SIGTERM: the router's own clean stop


def test_requests_written_together_are_each_answered(tmp_path: Path) -> None:
    # A signal and the next start in one write (the matrix stops one run as it starts the next): the
    # server reads both, it does not leave the second in a buffer unseen.
    server = forkserver.Server()
    try:
        router = server.start(tmp_path / "router.log", "router", "--listen", f"tcp/127.0.0.1:{free_port()}")
        assert wait_for(lambda: any("listening" in line for line in procs.log_lines(tmp_path, "router")), 60.0)
        with server.lock, server.changed:
            seen = len(server.pids)
            assert server.proc.stdin is not None
            term = {"signal": router.pid, "sig": int(signal.SIGTERM)}
            start = {"log": str(tmp_path / "netem.log"), "argv": ["netem", "--delay", "-1"], "env": None}
            server.proc.stdin.write(json.dumps(term) + "\n" + json.dumps(start) + "\n")
            assert server.changed.wait_for(lambda: len(server.pids) > seen, 30.0), "the start was not answered"
        bad = forkserver.Forked(server, server.pids[seen], ["netem"])
        assert bad.wait(60) == 2
        assert router.wait(60) == 0
    finally:
        server.close()
