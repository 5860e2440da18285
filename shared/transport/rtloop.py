"""Deadline-based periodic loop for the 1 kHz services, with per-second statistics.

Each tick has a deadline on a fixed grid ``t0 + k * period``; between ticks the thread sleeps in
``time.sleep`` for the remaining time. It never spins: a spinning Python thread holds the GIL
and delays every Zenoh callback of the process by the switch interval (measured on this project's
host: one-way latency 0.16 -> 5.2 ms with a busy-waiting main thread).

A tick that starts more than ``late_tolerance`` after its deadline (woken late, or the previous
tick ran long) is an overrun: it is counted, it runs at once, and the grid is re-anchored on it,
so missed deadlines are dropped rather than replayed in a burst.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence

import msgspec


def percentiles(values: Sequence[float], qs: Sequence[float]) -> list[float]:
    """Percentiles ``qs`` (0-100) of ``values``, interpolated like numpy's default; NaN if empty.

    Plain Python on purpose: numpy's first ``percentile`` call imports lazily for ~14 ms, a stall
    that a 1 kHz loop (or the proxy's release thread, through the GIL) would feel.
    """
    if not values:
        return [math.nan] * len(qs)
    s = sorted(values)
    out = []
    for q in qs:
        x = (len(s) - 1) * q / 100.0
        i = int(x)
        j = min(i + 1, len(s) - 1)
        out.append(s[i] + (s[j] - s[i]) * (x - i))
    return out


def ms_summary(values: Sequence[float]) -> dict[str, float | None]:
    """p50, p99 and max of ``values`` (seconds) in ms, rounded to 0.1 µs; None for each if empty."""
    if not values:
        return {"p50": None, "p99": None, "max": None}
    p50, p99, pmax = percentiles(values, [50, 99, 100])
    return {"p50": round(p50 * 1e3, 4), "p99": round(p99 * 1e3, 4), "max": round(pmax * 1e3, 4)}


class LoopStats(msgspec.Struct, kw_only=True):
    """One window of loop statistics (published as JSON on ``<prefix>/<service>/stats``).

    Attributes:
        service: Who measured it.
        t: Wall-clock time at the end of the window (s since the epoch).
        window_s: Length of the window (s).
        period_ms: Target period.
        ticks, overruns: Ticks and overruns in this window; ``overrun_rate`` = overruns / ticks.
        p50_ms, p90_ms, p99_ms, max_ms: Percentiles of the measured start-to-start period.
        late_p99_ms: 99th percentile of how late ticks started after their deadline.
        work_p99_ms: 99th percentile of the tick's own duration.
        total_ticks, total_overruns: Since the loop started.
    """

    service: str
    t: float
    window_s: float
    period_ms: float
    ticks: int
    overruns: int
    overrun_rate: float
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float
    late_p99_ms: float
    work_p99_ms: float
    total_ticks: int
    total_overruns: int


class StatsWindow:
    """Per-second statistics of a stepping loop: the ``LoopStats`` windows of a service.

    :class:`RtLoop` feeds it every tick; the lockstep clock feeds it every step (no deadlines
    there, so no lateness and no overruns).
    """

    def __init__(self, period: float, service: str, window: float = 1.0) -> None:
        self.period, self.service, self.window = period, service, window
        self.total_ticks = 0
        self.total_overruns = 0
        self.history: list[LoopStats] = []  # every window, for a summary at exit
        self._last_start = math.nan
        self.reset(time.monotonic())

    def reset(self, now: float) -> None:
        self._w_start = now
        self._periods: list[float] = []
        self._late: list[float] = []
        self._work: list[float] = []
        self._w_overruns = 0

    def add(self, start: float, end: float, late: float = 0.0, overrun: bool = False) -> LoopStats | None:
        """Count one tick that ran from ``start`` to ``end`` (monotonic); returns a window it closed."""
        if self._last_start == self._last_start:  # not NaN: a period to measure
            self._periods.append(start - self._last_start)
        self._last_start = start
        self._late.append(max(late, 0.0))
        self._work.append(end - start)
        self.total_ticks += 1
        if overrun:
            self.total_overruns += 1
            self._w_overruns += 1
        return self.close(end) if end - self._w_start >= self.window else None

    def close(self, now: float) -> LoopStats:
        p50, p90, p99, pmax = (v * 1e3 for v in percentiles(self._periods, [50, 90, 99, 100]))
        ticks = len(self._work)
        stats = LoopStats(
            service=self.service,
            t=time.time(),
            window_s=round(now - self._w_start, 6),
            period_ms=self.period * 1e3,
            ticks=ticks,
            overruns=self._w_overruns,
            overrun_rate=self._w_overruns / ticks if ticks else 0.0,
            p50_ms=p50,
            p90_ms=p90,
            p99_ms=p99,
            max_ms=pmax,
            late_p99_ms=percentiles(self._late, [99])[0] * 1e3,
            work_p99_ms=percentiles(self._work, [99])[0] * 1e3,
            total_ticks=self.total_ticks,
            total_overruns=self.total_overruns,
        )
        self.history.append(stats)
        self.reset(now)
        return stats


class RtLoop:
    """Run ``tick(k, t)`` every ``period`` seconds until ``stop`` is set.

    Args:
        period: Target period in seconds.
        service: Name written in the statistics.
        late_tolerance: A tick starting later than this after its deadline is an overrun
            (default half a period).
        window: Seconds per statistics window.
    """

    def __init__(
        self,
        period: float = 1e-3,
        *,
        service: str = "loop",
        late_tolerance: float | None = None,
        window: float = 1.0,
    ) -> None:
        if not period > 0:
            raise ValueError(f"period = {period!r}: must be > 0")
        self.period = period
        self.service = service
        self.late_tolerance = period / 2 if late_tolerance is None else late_tolerance
        self.stats = StatsWindow(period, service, window)

    @property
    def total_ticks(self) -> int:
        return self.stats.total_ticks

    @property
    def total_overruns(self) -> int:
        return self.stats.total_overruns

    @property
    def history(self) -> list[LoopStats]:
        return self.stats.history

    def run(
        self,
        tick: Callable[[int, float], object],
        stop: threading.Event,
        on_stats: Callable[[LoopStats], object] | None = None,
    ) -> None:
        """Loop on the calling thread. ``tick`` gets the tick index and its start time (monotonic)."""
        clock, sleep, period, window = time.monotonic, time.sleep, self.period, self.stats
        deadline = clock()
        k = 0
        while not stop.is_set():
            remaining = deadline - clock()
            if remaining > 0:
                sleep(remaining)
            start = clock()
            late = start - deadline
            overrun = late > self.late_tolerance
            if overrun:
                deadline = start  # re-anchor: skip the missed deadlines, no catch-up burst
            tick(k, start)
            k += 1
            deadline += period
            closed = window.add(start, clock(), late, overrun)
            if closed is not None and on_stats is not None:
                on_stats(closed)
