"""What every 1 kHz site service shares: flags, session, liveliness, the loop, stats, shutdown.

A service module supplies only its adapter: which keys it reads and writes and how a tick feeds
its site (``master_app.service``, ``slave_app.service``). Everything here is transport and clock.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import msgspec
import zenoh

from teleop_lab.shared.codec import DecodeError, DropCounter, encode
from teleop_lab.shared.loop import warm_up
from teleop_lab.shared.scenario import Scenario, ScenarioError, load
from teleop_lab.shared.scenario_flags import PlainHelpFormatter, add_override_flags, overrides_from
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.lockstep import SiteClock, add_clock_argument, clock_from
from teleop_lab.shared.transport.publish import PayloadQueue, TickQueue, declare_control_publisher
from teleop_lab.shared.transport.rtloop import LoopStats, RtLoop, StatsWindow
from teleop_lab.shared.transport.seqgaps import SeqGaps
from teleop_lab.shared.transport.zenoh_cli import (
    add_zenoh_arguments,
    config_from_args,
    install_stop_handlers,
    keys_from_args,
)

log = logging.getLogger("teleop")


@dataclass
class ServiceContext:
    """What a service's ``setup`` gets: the open session and everything configured."""

    name: str
    args: argparse.Namespace
    scenario: Scenario
    session: zenoh.Session
    keys: Keys
    drops: DropCounter
    t0: float = field(default_factory=time.monotonic)
    counters: dict[str, int] = field(default_factory=dict)
    #: What the service runs (e.g. ``controller``), published with its stats as ``info``.
    info: dict[str, Any] = field(default_factory=dict)
    #: The log of the run-time settings the site applied.
    applied: AppliedLog = field(default_factory=lambda: AppliedLog(log))
    #: Per input stream (``feed``'s ``what``), the seqs that did not arrive: published with the stats.
    gaps: dict[str, SeqGaps] = field(default_factory=dict)

    def local_time(self, monotonic: float) -> float:
        """Seconds since the service started: the site's clock (never compared across hosts)."""
        return monotonic - self.t0


def first_seq() -> int:
    """A service's first sequence number: the wall clock in ms.

    A loop never ticks faster than its deadlines, so a sender restarted after a crash starts above
    everything it sent before, and its receivers' "newest wins" check accepts it at once.
    """
    return int(time.time() * 1000)


class SimClock:
    """The times at which a simulated site steps, on the fixed grid of its period ``dt``.

    A simulated robot must keep real time as hardware does: a motor does not wait for a late
    controller. So a tick that wakes ``k`` periods late runs the ``k`` steps its missed deadlines
    owed, each with the inputs at hand (as the controller would have, had it run on time), and the
    site's time never falls more than half a period behind the clock. Without this, a loop slowed
    to 60 % by a busy host (seen under a 10 kHz bus flood on 2 cores) slowed the simulated world
    with it while the other site's messages kept arriving in real time, and the slave's tracking
    error doubled. Beyond ``max_steps`` the host has stalled rather than lagged: the rest is
    dropped (counted in ``stalls``) and the grid restarts at the clock, as ``RtLoop`` does.
    """

    def __init__(self, dt: float, max_steps: int = 20) -> None:
        self.dt, self.max_steps = dt, max_steps
        self.t: float | None = None  # site time of the last step
        self.extra_steps = 0  # steps run beyond one per tick (catching up)
        self.stalls = 0

    def steps(self, now: float) -> list[float]:
        """The site times to step at for a tick starting at site time ``now`` (at least one)."""
        if self.t is None:
            self.t = now
            return [now]
        n = round((now - self.t) / self.dt)
        if n > self.max_steps:
            self.stalls += 1
            self.t = now
            return [now]
        n = max(n, 1)
        self.extra_steps += n - 1
        times = [self.t + i * self.dt for i in range(1, n + 1)]
        self.t = times[-1]
        return times


def drain(ctx: ServiceContext, queue: PayloadQueue, what: str) -> list[tuple[float, bytes]]:
    """``queue.drain()``, counting as drops what its backlog bound threw away before this tick."""
    for _ in range(queue.take_overflow()):
        ctx.drops.drop("overflow", f"{what}: backlog full")
    return queue.drain()


def feed(ctx: ServiceContext, inputs: list[tuple[float, bytes]], decode: Callable[[bytes], Any],
         accept: Callable[[float, Any], bool], what: str) -> None:
    """Decode every ``(site_arrival_time, payload)`` and hand it to ``accept(arrival_time, msg)``.

    What does not decode is dropped and counted by reason; what ``accept`` refuses (stale or
    repeated) is counted as ``<what>_stale``; the rest as ``<what>_accepted``. Every decoded seq goes
    to ``ctx.gaps[what]``, which logs the ones that never came.
    """
    if not inputs:
        return
    counters = ctx.counters
    gaps = ctx.gaps.get(what) or ctx.gaps.setdefault(what, SeqGaps())
    accepted = stale = 0
    for arrived, payload in inputs:
        try:
            msg = decode(payload)
        except DecodeError as exc:
            ctx.drops.drop(exc.kind, f"{what}: {exc}")
            continue
        gaps.see(msg.seq)
        if accept(arrived, msg):
            accepted += 1
        else:
            stale += 1
    for key, count in ((f"{what}_accepted", accepted), (f"{what}_stale", stale)):
        if count:
            counters[key] = counters.get(key, 0) + count


S = TypeVar("S")


class AppliedLog:
    """One INFO line per run-time setting a site applied, at most ``burst`` a second.

    A person changes settings a few times a minute, and each deserves its line; a script that
    floods valid settings must not flood the log: past ``burst`` in one second the rest are
    counted and said in one line once the second is over (or at :meth:`flush`).

    Args:
        logger: Where to log.
        burst: Lines per second before counting instead.
        clock: Monotonic clock.
    """

    def __init__(self, logger: logging.Logger, burst: int = 5, clock: Callable[[], float] = time.monotonic) -> None:
        self._log, self.burst, self._clock = logger, burst, clock
        self._second, self._lines, self._unlogged, self._what = -1.0, 0, 0, ""

    def applied(self, what: str, payload: bytes, replaced: bool) -> None:
        """Log that ``what`` applied ``payload``; ``replaced``: the site was rebuilt (a reset, a new law)."""
        now = self._clock()
        if now - self._second >= 1.0:
            self.flush()
            self._second, self._lines = now, 0
        if self._lines >= self.burst:
            self._unlogged, self._what = self._unlogged + 1, what
            return
        self._lines += 1
        text = payload.decode("utf-8", errors="replace")
        text = text if len(text) <= 200 else text[:200] + "..."
        self._log.info("%s applied: %s%s", what, text,
                       " (the site restarted from rest)" if replaced else "")

    def flush(self) -> None:
        """Say how many settings were applied without a line of their own, if any."""
        if self._unlogged:
            self._log.info("%s applied %d more settings (beyond %d lines a second; their count is in the "
                           "stats' counters.configs)", self._what, self._unlogged, self.burst)
            self._unlogged = 0


def configure(ctx: ServiceContext, queue: PayloadQueue, site: S, t: float, what: str) -> S:
    """Apply every queued run-time setting to ``site`` (its ``configure``); returns the site to use.

    A setting the site refuses (``ValueError``) is dropped and counted as ``config`` with its reason
    (logged at most once a second); each applied one counts as ``configs`` and is logged as applied
    (:class:`AppliedLog`), and each that replaced the site (a reset, a new law) counts as ``resets``.
    """
    for _, payload in drain(ctx, queue, what):
        try:
            new = site.configure(t, payload)  # type: ignore[attr-defined]
        except ValueError as exc:
            ctx.drops.drop("config", f"{what}: {exc}")
            continue
        ctx.counters["configs"] += 1
        if new is not site:
            ctx.counters["resets"] += 1
        ctx.applied.applied(what, payload, new is not site)
        site = new
    return site


class SiteAdapter(Protocol):
    """What a site service supplies: its keys and one step of its site.

    ``step(t, inputs, seq)`` applies what arrived (settings, commands: the adapter's own queues;
    ``inputs``: the other site's delayed states as ``(site arrival time, payload)``), steps the site
    at site time ``t`` and returns its message. ``seq`` (lockstep) numbers that message; ``None``
    (real time) lets the site number on from its first :func:`first_seq`.

    ``evaluation_key`` (or None) names a stream of the simulator's ground truth, kept off the
    site's own messages; ``evaluation()`` returns the message of the step just taken, published
    there after the site's (with the same ``t_send``). ``sync_counters()`` brings ``ctx.counters``
    up to date with the site's own counts once per stats message, not once per tick.
    """

    input_key: str
    output_key: str
    evaluation_key: str | None

    def evaluation(self) -> msgspec.Struct | None: ...

    def sync_counters(self) -> None:
        """Copy the site's own counts into ``ctx.counters``: called before each stats message."""

    def step(self, t: float, inputs: list[tuple[float, bytes]], seq: int | None) -> msgspec.Struct: ...


def service_parser(name: str, description: str) -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=f"teleop {name}", description=description, formatter_class=PlainHelpFormatter)
    add_override_flags(ap, scenario_required=False)
    add_clock_argument(ap)
    add_zenoh_arguments(ap, default_mode="peer")
    ap.add_argument("--log-level", default="INFO", help="logging level (default: %(default)s)")
    return ap


def run_service(name: str, args: argparse.Namespace, setup: Callable[[ServiceContext], SiteAdapter]) -> int:
    """Open the session, let ``setup`` build the site's adapter, and step it on the chosen clock.

    Real time: once per period of site time (:class:`SimClock`: after a late wake-up, once per
    missed period too), with the inputs that arrived since. Lockstep: once per step the proxy
    announces, with the inputs it hands over (:class:`shared.transport.lockstep.SiteClock`). Stats
    (loop periods, drops, the service's counters and ``info``) go out once a second on
    ``<prefix>/<name>/stats`` as JSON.
    """
    logging.basicConfig(level=args.log_level.upper(), format=f"[{name}] %(levelname)s %(message)s",
                        stream=sys.stderr)
    try:
        scenario = load(args.scenario, overrides_from(args))
        conf = config_from_args(args)
        clock_kind = clock_from(args)
    except (ScenarioError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)
    keys = keys_from_args(args)
    with zenoh.open(conf) as session:
        ctx = ServiceContext(name, args, scenario, session, keys, DropCounter(name))
        ctx.info["clock"] = clock_kind
        try:
            adapter = setup(ctx)
        except ScenarioError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        # Lockstep has no deadline to protect: a state blocks rather than drops, so that every observer
        # (a recorder, the demo's summary) gets every step.
        pub = declare_control_publisher(session, adapter.output_key, block=clock_kind == "lockstep")
        eval_pub = (declare_control_publisher(session, adapter.evaluation_key, block=clock_kind == "lockstep")
                    if adapter.evaluation_key else None)
        # BLOCK: once a second, and the stats carry the seqs that did not arrive (``gaps``): a lost
        # window would hide a loss from whoever attributes them (bench/soak.py).
        stats_pub = session.declare_publisher(keys.stats(name), encoding=zenoh.Encoding.APPLICATION_JSON,
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        encode_json = msgspec.json.Encoder().encode
        window = StatsWindow(scenario.dt, name)

        def publish_stats(stats: LoopStats) -> None:
            adapter.sync_counters()
            ctx.drops.flush()
            ctx.applied.flush()
            stats_pub.put(encode_json({"loop": stats, "drops": ctx.drops.totals, "counters": ctx.counters,
                                       "info": ctx.info, "gaps": {k: g.take() for k, g in ctx.gaps.items()}}))

        log.info("%s: loading the compiled site step (the first run on a machine compiles it, about 2 min)", name)
        seconds, compiled = warm_up()
        log.info("%s: site step %s in %.1f s", name, "compiled (cached for the next start)" if compiled
                 else "loaded from the cache", seconds)
        log.info("%s running: scenario %s, keys under %s/, %.0f Hz, %s clock", name, scenario.name, keys.prefix,
                 1.0 / scenario.dt, clock_kind)
        try:
            if clock_kind == "lockstep":
                rc = _run_lockstep(ctx, adapter, pub, eval_pub, window, publish_stats, stop)
            else:
                rc = _run_realtime(ctx, adapter, pub, eval_pub, window, publish_stats, stop)
        finally:
            ctx.drops.flush(force=True)
            ctx.applied.flush()
        last = window.history[-1] if window.history else None
        if last is not None:
            log.info("%s stopped after %d ticks, %d overruns; last window p50 %.3f ms p99 %.3f ms", name,
                     window.total_ticks, window.total_overruns, last.p50_ms, last.p99_ms)
    return rc


def _run_realtime(ctx: ServiceContext, adapter: SiteAdapter, pub: zenoh.Publisher, eval_pub: zenoh.Publisher | None,
                  window: StatsWindow, publish_stats: Callable[[LoopStats], None], stop: threading.Event) -> int:
    inputs = TickQueue(ctx.session, adapter.input_key)
    token = ctx.session.liveliness().declare_token(ctx.keys.alive(ctx.name))
    clock = SimClock(ctx.scenario.dt)

    def on_stats(stats: LoopStats) -> None:
        ctx.counters.update(catch_up_steps=clock.extra_steps, stalls=clock.stalls)  # once a second, not per tick
        publish_stats(stats)

    def on_tick(_k: int, start: float) -> None:
        for t in clock.steps(ctx.local_time(start)):
            arrived = [(ctx.local_time(a), p) for a, p in inputs.drain()]
            out = adapter.step(t, arrived, None)
            out.t_send = time.time()  # the transport stamps its own clock; the site's t is local
            pub.put(encode(out))
            if eval_pub is not None and (truth := adapter.evaluation()) is not None:
                truth.t_send = out.t_send
                eval_pub.put(encode(truth))

    loop = RtLoop(ctx.scenario.dt, service=ctx.name)
    loop.stats = window
    loop.run(on_tick, stop, on_stats)
    token.undeclare()
    return 0


def _run_lockstep(ctx: ServiceContext, adapter: SiteAdapter, pub: zenoh.Publisher, eval_pub: zenoh.Publisher | None,
                  window: StatsWindow, publish_stats: Callable[[LoopStats], None], stop: threading.Event) -> int:
    site = SiteClock(ctx.session, ctx.keys.step(ctx.name), ctx.keys.last_step(ctx.name), ctx.scenario.dt, ctx.name)
    # Declared after the step subscriber and the queryable: a proxy that sees the token can reach both.
    token = ctx.session.liveliness().declare_token(ctx.keys.alive(ctx.name))
    counters, clock = ctx.counters, time.monotonic

    def step(t: float, k: int, inputs: list[bytes]) -> bytes:
        start = clock()
        out = encode(adapter.step(t, [(t, p) for p in inputs], k))  # t_send stays the step's time
        if eval_pub is not None and (truth := adapter.evaluation()) is not None:
            eval_pub.put(encode(truth))  # before the state: an observer holding state k has truth k too
        if (closed := window.add(start, clock())) is not None:
            idle()
            publish_stats(closed)
        return out

    def idle() -> None:
        counters.update(steps=site.last_k + 1, step_repeats=site.repeats, step_stale=site.stale,
                        step_undecodable=site.undecodable)

    def on_idle() -> None:
        idle()
        publish_stats(window.close(clock()))

    try:
        site.run(step, pub.put, stop, on_idle)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        token.undeclare()
        site.close()
    return 0
