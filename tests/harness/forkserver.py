"""``teleop`` services started as forks of one process that has already imported them.

A service's start costs about 0.8 s of CPU here before it does anything: Python imports numpy,
numba, Pinocchio and Zenoh's bindings, and numba loads the compiled site steps from its cache. The
lockstep matrix (tests/test_lockstep.py) starts three services per run, 74 runs, on two cores, and
those starts were most of its CPU. Here they happen once, in a fork server (this module run as a
program, :func:`serve`) that imports the services and runs :func:`shared.loop.warm_up`, so that
every compiled function is loaded; each service is then a fork of it.

What a forked service runs is what ``teleop <command> ARGS`` runs: ``shared.cli.main`` with the same
arguments, in its own session and process group (so :mod:`tests.harness.procs` stops and kills it
the same way), with the test's environment and its output appended to the same log, and the
interpreter's normal exit. Only the imports and the compiled code's load came from the server. The
other multi-process tests (tests/test_services.py, tests/test_supervisor.py, tests/test_cli.py,
compose) start the services as commands.

The server's protocol, one JSON object per line: the test writes ``{"log", "argv", "env"}``, the
server answers ``{"pid"}`` for it, and ``{"exited": pid, "code"}`` when a child ends (``code`` as
:attr:`subprocess.Popen.returncode` gives it: ``-N`` for signal N).
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import threading
from pathlib import Path

from tests.harness.procs import ROOT


class Forked:
    """A forked service, answering as much of :class:`subprocess.Popen` as the harness uses."""

    def __init__(self, server: _Client, pid: int, args: list[str]) -> None:
        self._server, self.pid, self.args = server, pid, args

    @property
    def returncode(self) -> int | None:
        return self._server.codes.get(self.pid)

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        with self._server.changed:
            if not self._server.changed.wait_for(lambda: self.pid in self._server.codes, timeout):
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            return self._server.codes[self.pid]


class _Client:
    """The test's end: the server process, its answers, and the exit codes of its children."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "tests.harness.forkserver"], cwd=ROOT,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        self.codes: dict[int, int] = {}
        self.changed = threading.Condition()
        self.pids: list[int] = []
        self.lock = threading.Lock()  # one request at a time: answers come in order
        threading.Thread(target=self._read, daemon=True, name="forkserver-reader").start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            msg = json.loads(line)
            with self.changed:
                if "exited" in msg:
                    self.codes[msg["exited"]] = msg["code"]
                else:
                    self.pids.append(msg["pid"])
                self.changed.notify_all()
        with self.changed:  # the server is gone: so are its children, as far as anyone can wait
            self.pids.append(-1)
            self.changed.notify_all()

    def fork(self, log: Path, argv: list[str], timeout: float = 120.0) -> int:
        assert self.proc.stdin is not None
        with self.lock:
            with self.changed:
                seen = len(self.pids)
            self.proc.stdin.write(json.dumps({"log": str(log), "argv": argv, "env": dict(os.environ)}) + "\n")
            with self.changed:
                # The first request waits for the server's imports and the compiled steps' load.
                assert self.changed.wait_for(lambda: len(self.pids) > seen, timeout), "the fork server did not answer"
                pid = self.pids[seen]
        assert pid > 0, f"the fork server exited (status {self.proc.poll()})"
        return pid


_client: _Client | None = None


def start(log_dir: Path, name: str, *args: str) -> Forked:
    """``teleop <name> args...`` as a fork of the server; its output appended to ``log_dir/<name>.log``."""
    global _client
    if _client is None or _client.proc.poll() is not None:
        _client = _Client()
    argv = [name, *args]
    pid = _client.fork(log_dir / f"{name}.log", argv)
    return Forked(_client, pid, [sys.executable, "-m", "teleop_lab.shared.cli", *argv])


def serve() -> tuple[str, list[str], dict[str, str]] | None:
    """The server: load what every service needs, then fork one child per request.

    Returns, in a child only, its ``(log, argv, env)``; in the server, None when the test has gone.
    """
    import zenoh  # noqa: F401

    import teleop_lab.master_app.service  # noqa: F401
    import teleop_lab.netem.lockstep  # noqa: F401
    import teleop_lab.netem.service  # noqa: F401
    import teleop_lab.shared.cli  # noqa: F401
    import teleop_lab.slave_app.service  # noqa: F401
    from teleop_lab.shared.loop import warm_up

    warm_up()  # every compiled function of a tick: loaded from numba's cache (compiled, the first time)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # a handler, so that SIGCHLD writes to the wake-up pipe
    sel = selectors.DefaultSelector()
    sel.register(sys.stdin, selectors.EVENT_READ)
    sel.register(wake_r, selectors.EVENT_READ)
    while True:
        for key, _ in sel.select():
            if key.fileobj is sys.stdin:
                line = sys.stdin.readline()
                if not line:
                    return None
                req = json.loads(line)
                pid = os.fork()
                if pid == 0:
                    sel.close()
                    signal.set_wakeup_fd(-1)
                    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                    os.close(wake_r)
                    os.close(wake_w)
                    return req["log"], req["argv"], req["env"]
                _answer({"pid": pid})
            else:
                os.read(wake_r, 512)
        _reap()


def _reap() -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        _answer({"exited": pid, "code": os.waitstatus_to_exitcode(status)})


def _answer(msg: dict) -> None:
    sys.stdout.write(json.dumps(msg) + "\n")
    sys.stdout.flush()


def _child(log: str, argv: list[str], env: dict[str, str]) -> int:
    """In the fork: the command's own session, its log, environment, folder and arguments."""
    os.setsid()
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    os.environ.clear()
    os.environ.update(env)
    os.chdir(ROOT)
    sys.argv = ["teleop", *argv]
    from teleop_lab.shared.cli import main

    return main(argv)


if __name__ == "__main__":
    got = serve()
    if got is not None:
        sys.exit(_child(*got))
