"""``teleop`` services started as forks of one process that has already imported them.

A service's start costs about 0.8 s of CPU here before it does anything: Python imports numpy,
numba, Pinocchio and Zenoh's bindings, and numba loads the compiled site steps from its cache. The
lockstep matrices (tests/test_lockstep.py, and in the compose stack tests/test_compose.py) start
three services per run, 88 runs, on two cores, and those starts were most of their CPU. Here they
happen once, in a fork server (this file run as a program, :func:`serve`) that imports the services
and runs :func:`shared.loop.warm_up`, so that every compiled function is loaded; each service is
then a fork of it. The server runs on this host (:func:`start`) or in a container
(:class:`Server` with ``docker exec -i`` in front: this file needs nothing but the installed package).

What a forked service runs is what ``teleop <command> ARGS`` runs: ``shared.cli.main`` with the same
arguments, in its own session and process group (so :mod:`tests.harness.procs` stops and kills it
the same way), with the test's environment (on this host) and its output appended to its log, and
the interpreter's normal exit. Only the imports and the compiled code's load came from the server.
The other multi-process tests (tests/test_services.py, tests/test_supervisor.py, tests/test_cli.py,
the other compose tests) start the services as commands.

The protocol, one JSON object per line: the test writes ``{"log", "argv", "env"}`` (``env`` null:
the server's own), and the server answers ``{"pid"}``; ``{"signal": pid,
"sig"}`` signals a child's process group (no answer); when a child ends the server says
``{"exited": pid, "code"}`` (``code`` as :attr:`subprocess.Popen.returncode` gives it: ``-N`` for
signal N).
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

#: The exit status of a child whose server died before it ended (nobody could wait for it).
UNKNOWN = -255


def killpg(pgid: int, sig: int) -> None:
    """``sig`` to the process group ``pgid``; nothing if it is gone already."""
    try:
        os.killpg(pgid, sig)
    except ProcessLookupError:
        pass


class Forked:
    """A forked service, answering as much of :class:`subprocess.Popen` as the harness uses."""

    def __init__(self, server: Server, pid: int, args: list[str]) -> None:
        self._server, self.pid, self.args = server, pid, args

    @property
    def returncode(self) -> int | None:
        return self._server.codes.get(self.pid)

    def poll(self) -> int | None:
        server = self._server
        if self.pid not in server.codes and server.gone and (
                not server.local or not Path(f"/proc/{self.pid}").exists()):
            server.codes.setdefault(self.pid, UNKNOWN)
        return self.returncode

    def signal_group(self, sig: int) -> None:
        """``sig`` to the child's process group (through the server, which shares its pid namespace)."""
        self._server.signal(self.pid, sig)

    def wait(self, timeout: float | None = None) -> int:
        server = self._server
        with server.changed:
            if not server.changed.wait_for(lambda: self.pid in server.codes or server.gone, timeout):
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            if self.pid in server.codes:
                return server.codes[self.pid]
        # The server died, so nobody reports this child's status. On this host: wait until it is
        # gone (init reaps it); in a container it went with the server's exec session, or will.
        deadline = None if timeout is None else time.monotonic() + timeout
        while server.local and Path(f"/proc/{self.pid}").exists():
            if deadline is not None and time.monotonic() > deadline:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            time.sleep(0.05)
        server.codes.setdefault(self.pid, UNKNOWN)
        return server.codes[self.pid]


class Server:
    """A fork server, its answers and the exit codes of its children.

    Args:
        prefix: What runs this file's source with Python (``[]``: this host's interpreter, from the
            repository; else e.g. ``["docker", "exec", "-i", CID, "python3"]``).
    """

    def __init__(self, prefix: list[str] | None = None) -> None:
        self.local = not prefix
        if self.local:
            from tests.harness.procs import ROOT

            argv, cwd = [sys.executable, "-m", "tests.harness.forkserver"], ROOT
        else:
            argv, cwd = [*prefix, "-c", Path(__file__).read_text()], None
        self.proc = subprocess.Popen(argv, cwd=cwd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     bufsize=1)
        self.codes: dict[int, int] = {}
        self.gone = False  # the server exited: no more statuses will come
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
        with self.changed:  # the server is gone: no more answers
            self.gone = True
            self.pids.append(-1)
            self.changed.notify_all()

    def _send(self, msg: dict) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(msg) + "\n")

    def start(self, log: str | Path, name: str, *args: str, timeout: float = 180.0) -> Forked:
        """``teleop <name> args...`` as a fork; its output appended to ``log`` (a path where the server runs)."""
        argv = [name, *args]
        with self.lock:
            with self.changed:
                seen = len(self.pids)
            self._send({"log": str(log), "argv": argv, "env": dict(os.environ) if self.local else None})
            with self.changed:
                # The first request waits for the server's imports and the compiled steps' load.
                assert self.changed.wait_for(lambda: len(self.pids) > seen, timeout), "the fork server did not answer"
                pid = self.pids[seen]
        assert pid > 0, f"the fork server exited (status {self.proc.poll()})"
        return Forked(self, pid, [sys.executable if self.local else "python3", "-m", "teleop_lab.shared.cli", *argv])

    def signal(self, pid: int, sig: int) -> None:
        if self.local:
            killpg(pid, sig)
            return
        with self.lock:
            if not self.gone:
                self._send({"signal": pid, "sig": int(sig)})

    def close(self) -> None:
        """End the server (its children, if any still run, are left to their own stop)."""
        from tests.harness.procs import end_by_stdin

        end_by_stdin(self.proc)


_local: Server | None = None


def start(log_dir: Path, name: str, *args: str) -> Forked:
    """``teleop <name> args...`` as a fork of this host's server; its output appended to ``log_dir/<name>.log``."""
    global _local
    if _local is None or _local.proc.poll() is not None:
        _local = Server()
    return _local.start(log_dir / f"{name}.log", name, *args)


def serve() -> tuple[str, list[str], dict[str, str] | None] | None:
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
    sel.register(0, selectors.EVENT_READ)
    sel.register(wake_r, selectors.EVENT_READ)
    # Requests are read from the descriptor, not through sys.stdin: a buffered readline takes every
    # line that has come and returns one, and the others would wait unseen until more input came
    # (a signal and the next start, written together, left the start unanswered).
    pending = b""
    while True:
        for key, _ in sel.select():
            if key.fileobj == 0:
                chunk = os.read(0, 65536)
                if not chunk:
                    return None
                *lines, pending = (pending + chunk).split(b"\n")
                for line in lines:
                    got = _handle(json.loads(line))
                    if got is not None:  # in the child
                        sel.close()
                        signal.set_wakeup_fd(-1)
                        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
                        os.close(wake_r)
                        os.close(wake_w)
                        return got
            else:
                os.read(wake_r, 512)
        _reap()


def _handle(req: dict) -> tuple[str, list[str], dict[str, str] | None] | None:
    """One request: a signal sent, or a child forked; returns the request in the child only."""
    if "signal" in req:
        killpg(req["signal"], req["sig"])
        return None
    pid = os.fork()
    if pid == 0:
        return req["log"], req["argv"], req["env"]
    _answer({"pid": pid})
    return None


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


def _child(log: str, argv: list[str], env: dict[str, str] | None) -> int:
    """In the fork: the command's own session, its log, environment and arguments."""
    os.setsid()
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    if env is not None:
        os.environ.clear()
        os.environ.update(env)
    sys.argv = ["teleop", *argv]
    from teleop_lab.shared.cli import main

    return main(argv)


if __name__ == "__main__":
    got = serve()
    if got is not None:
        sys.exit(_child(*got))
