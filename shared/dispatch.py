"""Run independent cases on this process, a local process pool or a Dask cluster; each case is
retried once and has a deadline.

:func:`run_all` keeps at most as many cases in flight as the backend has worker slots, so a
case's deadline, counted from its submission, is a bound on its run time (plus the moment it
waits for a free slot on a worker that another client also uses). A case *fails* when its
function raises, when its worker dies (Dask: ``KilledWorker``; the pool: the case never returns,
caught by the deadline) or when its deadline passes; a failed case is submitted once more, and if
that fails too its :class:`Outcome` carries the reason. Nothing waits for ever on a lost worker:
a case whose worker is gone is, at worst, timed out.

Backends:

- :class:`InlineBackend`: in this process, one case at a time (no deadline: a running case
  cannot be interrupted in its own process).
- :class:`PoolBackend`: a spawn-safe :mod:`multiprocessing` pool. A case that times out keeps
  its process busy until it ends (a pool cannot stop one task).
- :class:`DaskBackend`: a ``dask.distributed`` cluster, at a scheduler address or a
  ``LocalCluster`` made here. Each case is a task of its own (``pure=False``); its arguments and
  its return value travel by the cluster's own transport, so workers need no shared filesystem.
  A timed-out task is cancelled (the worker's thread still runs it to its end).
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Hashable, Iterable
from dataclasses import dataclass, field
from typing import Any

# distributed's scheduler marks a task whose worker died "suspicious" and reruns it until this many
# deaths; 0 hands the first death to run_all, so that a lost case is retried once, like one that
# raised (docker-compose.sweep.yml sets the same for its scheduler).
ALLOWED_FAILURES = 0
# A case is a CPU-bound Python loop of short-lived numpy arrays; two defaults of a Dask worker slowed
# it: the statistical profiler (a stack sample every 10 ms, under the GIL) and the nanny's
# MALLOC_TRIM_THRESHOLD_=65536 (glibc gives freed memory back at once, and takes it again). Measured
# (bench/sweep_scale.py's grid, 6 cases on 1 worker, shortest of 3 in turns): 8.89 s with both,
# 6.55 s without, 6.27 s on a pool process; that bench then also waited through the wrong client
# (see DaskBackend.wait), which added up to 0.5 s a case to both figures. docker-compose.sweep.yml's
# workers do the same.
WORKER_TUNING = {"distributed.worker.profile.enabled": False,
                 "distributed.nanny.pre-spawn-environ": {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1,
                                                         "OPENBLAS_NUM_THREADS": 1}}
CONNECT_TIMEOUT_S = 10.0  # how long a --scheduler address may take to answer


class SchedulerError(RuntimeError):
    """No Dask scheduler answered at the address given, or dask.distributed is not installed."""


@dataclass
class Outcome:
    """What became of one case: its function's value, or why it failed (after ``attempts`` tries)."""

    key: Hashable
    value: Any = None
    error: str = ""
    attempts: int = 1
    reasons: list[str] = field(default_factory=list)  # every failed attempt's reason, in order
    # The successful attempt's seconds: its function's run on the worker (its own clock), and from its
    # submission to its value in run_all's hands. Their difference is what dispatching it cost. nan if failed.
    run_s: float = float("nan")
    turnaround_s: float = float("nan")


class CaseError(RuntimeError):
    """A case's exception as it leaves its worker: its one-line reason, which always unpickles (an
    exception whose ``__init__`` takes other arguments than its message does not, and a pool whose
    result cannot be unpickled stops returning results)."""


def _reason(exc: BaseException) -> str:
    if isinstance(exc, CaseError):
        return str(exc)
    if type(exc).__name__ == "KilledWorker":
        # distributed's own message goes on for four sentences; this is what they say.
        worker = getattr(getattr(exc, "last_worker", None), "address", "?")
        return f"its worker died (KilledWorker: {worker} died while running it)"
    # One line: the exception's type and message, never the whole stack.
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


def guarded(fn: Callable[[Any], Any], arg: Any) -> tuple[Any, float]:
    """``fn(arg)`` on a worker and the seconds it took there; its exception, if any, as a :class:`CaseError`."""
    t0 = time.perf_counter()
    try:
        return fn(arg), time.perf_counter() - t0
    except Exception as exc:
        raise CaseError(_reason(exc)) from None


class InlineBackend:
    """Cases run here, one at a time, as they are submitted."""

    slots = 1
    dashboard = ""
    deadlines = False

    def submit(self, fn: Callable[[Any], Any], arg: Any, key: str) -> Any:
        try:
            return ("ok", guarded(fn, arg))
        except CaseError as exc:  # the case's own failure: reported and retried, like on a worker
            return ("raised", exc)

    def wait(self, handles: list[Any], timeout: float) -> None:
        pass

    def done(self, handle: Any) -> bool:
        return True

    def result(self, handle: Any) -> Any:
        kind, value = handle
        if kind == "raised":
            raise value
        return value

    def cancel(self, handle: Any) -> None:
        pass

    def close(self) -> None:
        pass


class PoolBackend:
    """A spawn-context :class:`multiprocessing.Pool` of ``jobs`` processes."""

    dashboard = ""
    deadlines = True

    def __init__(self, jobs: int) -> None:
        # spawn: no fork of a process that has numba and pinocchio loaded; workers re-import.
        self.slots = jobs
        self._pool = mp.get_context("spawn").Pool(jobs)

    def submit(self, fn: Callable[[Any], Any], arg: Any, key: str) -> Any:
        return self._pool.apply_async(guarded, (fn, arg))

    def wait(self, handles: list[Any], timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not any(h.ready() for h in handles):
            time.sleep(0.005)

    def done(self, handle: Any) -> bool:
        return handle.ready()

    def result(self, handle: Any) -> Any:
        return handle.get(0)

    def cancel(self, handle: Any) -> None:
        pass  # a pool cannot stop a task; its result, if it ever comes, is dropped

    def close(self) -> None:
        self._pool.terminate()
        self._pool.join()


class DaskBackend:
    """A ``dask.distributed`` client of the scheduler at ``address``, or of a new ``LocalCluster``
    of ``jobs`` single-threaded worker processes when ``address`` is ``"local"``."""

    deadlines = True

    def __init__(self, address: str, jobs: int = 2) -> None:
        try:
            import distributed  # noqa: F401
        except ImportError as exc:
            raise SchedulerError("dask.distributed is not installed: pip install 'teleop-lab[cluster]'") from exc
        self._cluster = local_cluster(jobs) if address == "local" else None
        if self._cluster is not None:
            address = self._cluster.scheduler_address
        self.client = connect(address, CONNECT_TIMEOUT_S)
        if self.client is None:
            if self._cluster is not None:
                self._cluster.close()
            raise SchedulerError(f"no Dask scheduler answered within {CONNECT_TIMEOUT_S:g} s")
        self.dashboard = self.client.dashboard_link or ""
        self._slots_at = float("-inf")
        self._slots = 1
        # Set by each of this client's futures as it finishes. Not distributed.wait: that waits through
        # the process's *default* client, the newest one, and a future of another client is then seen
        # only when the wait times out (measured: 0.15 s median, 0.43 s p90 per case with a second
        # LocalCluster open, 0.018 s without).
        self._finished = threading.Event()

    @property
    def slots(self) -> int:
        # Workers come and go (a lost one, one started on another host): asked at most once a second.
        now = time.monotonic()
        if now - self._slots_at > 1.0:
            self._slots = max(1, sum(self.client.nthreads().values()))
            self._slots_at = now
        return self._slots

    def submit(self, fn: Callable[[Any], Any], arg: Any, key: str) -> Any:
        future = self.client.submit(guarded, fn, arg, pure=False, key=key)
        future.add_done_callback(lambda _: self._finished.set())
        return future

    def wait(self, handles: list[Any], timeout: float) -> None:
        # A future done before the wait returns at once; one that finishes later sets the event. A set
        # lost to the clear below belongs to a future already done, which the caller's done() sees.
        if not any(h.done() for h in handles):
            self._finished.wait(timeout)
        self._finished.clear()

    def done(self, handle: Any) -> bool:
        return handle.done()

    def result(self, handle: Any) -> Any:
        return handle.result()

    def cancel(self, handle: Any) -> None:
        handle.cancel()

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()


def connect(address: str, timeout: float) -> Any:
    """A ``distributed.Client`` of the scheduler at ``address``, or None if none answered within ``timeout`` s.

    Raises:
        SchedulerError: ``address`` is not a scheduler address (``foo``, ``http://...``).

    Tried again until then: a port that a container engine publishes accepts a connection and
    closes it while the scheduler behind it still starts (``CommClosedError``, not a refusal).
    """
    from distributed import Client

    end = time.monotonic() + timeout
    while True:
        try:
            return Client(address, timeout=max(1.0, end - time.monotonic()))
        except ValueError as exc:  # not an address at all: no use trying again
            raise SchedulerError(f"not a scheduler address ({exc})") from None
        except (OSError, TimeoutError):  # CommClosedError is an OSError
            if time.monotonic() > end:
                return None
            time.sleep(0.5)


def local_cluster(jobs: int) -> Any:
    """A ``LocalCluster`` of ``jobs`` single-threaded worker processes on 127.0.0.1, whose scheduler
    hands the first death of a case's worker to :func:`run_all` (``ALLOWED_FAILURES``)."""
    import dask
    from distributed import LocalCluster

    # The scheduler reads its setting when it starts and the nannies theirs when they spawn the
    # workers, i.e. inside this block.
    with dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES, **WORKER_TUNING}):
        # One thread per worker process: the cases are CPU-bound Python, a second thread per
        # process would only contend for its GIL.
        return LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1",
                            dashboard_address="127.0.0.1:0")


Backend = InlineBackend | PoolBackend | DaskBackend


def make_backend(jobs: int, scheduler: str | None) -> Backend:
    """The backend of ``teleop sweep``'s flags: ``--scheduler`` (an address or ``local``), else a
    pool of ``jobs`` processes (``jobs == 1``: this process)."""
    if scheduler:
        return DaskBackend(scheduler, jobs)
    return InlineBackend() if jobs == 1 else PoolBackend(jobs)


def run_all(backend: Backend, fn: Callable[[Any], Any], items: Iterable[tuple[Hashable, Any]],
            timeout: float, on_done: Callable[[Outcome], Iterable[tuple[Hashable, Any]]] | None = None,
            tries: int = 2) -> list[Outcome]:
    """``fn(arg)`` for every ``(key, arg)`` of ``items`` and of what ``on_done`` returns, on ``backend``.

    Args:
        backend: Where the cases run.
        fn: A module-level function (workers import it by name).
        items: The cases ready now, by a key unique in the run.
        timeout: Seconds a case may take from its submission (ignored by :class:`InlineBackend`).
        on_done: Called with each final outcome, in completion order; returns cases that became
            ready through it (e.g. those that needed its value).
        tries: Attempts per case (2: retried once).

    Returns:
        Every case's final outcome, in completion order.
    """
    ready: deque[tuple[Hashable, Any, int, list[str]]] = deque((k, a, 1, []) for k, a in items)
    flight: dict[int, tuple[Any, Hashable, Any, int, list[str], float, float]] = {}
    outcomes: list[Outcome] = []
    serial = 0
    # Unique on the cluster: a key a scheduler still holds (an earlier sweep's, another client's)
    # would hand back that task's result instead of running this one.
    run = uuid.uuid4().hex[:8]

    def finish(out: Outcome) -> None:
        outcomes.append(out)
        if on_done is not None:
            ready.extend((k, a, 1, []) for k, a in on_done(out))

    def failed(key: Hashable, arg: Any, attempt: int, reasons: list[str], reason: str) -> None:
        reasons = [*reasons, reason]
        if attempt < tries:
            ready.append((key, arg, attempt + 1, reasons))
        else:
            finish(Outcome(key, None, reason, attempt, reasons))

    while ready or flight:
        while ready and len(flight) < backend.slots:
            key, arg, attempt, reasons = ready.popleft()
            serial += 1
            submitted = time.monotonic()
            # The task's name on the dashboard: the case's own (a Task's folder name) and its try.
            handle = backend.submit(fn, arg, f"{getattr(key, 'name', key)}-{run}-{serial}-try{attempt}")
            flight[serial] = (handle, key, arg, attempt, reasons, submitted + timeout, submitted)
        if not flight:
            continue
        backend.wait([f[0] for f in flight.values()], 0.5)
        now = time.monotonic()
        for sid, (handle, key, arg, attempt, reasons, deadline, submitted) in list(flight.items()):
            if backend.done(handle):
                del flight[sid]
                try:
                    value, run_s = backend.result(handle)
                except Exception as exc:  # raised in the case, or its worker died (KilledWorker)
                    failed(key, arg, attempt, reasons, _reason(exc))
                else:
                    # Its value is here now (a cluster's result() fetches it from the worker): an upper
                    # bound on its dispatch when cases of one wait were handled before it.
                    finish(Outcome(key, value, "", attempt, reasons, run_s, time.monotonic() - submitted))
            elif backend.deadlines and now > deadline:
                del flight[sid]
                backend.cancel(handle)
                failed(key, arg, attempt, reasons, f"timed out after {timeout:g} s (the case's deadline)")
    return outcomes
