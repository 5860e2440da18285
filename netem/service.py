"""``teleop netem``: the delay proxy between the raw and the link keys, both directions.

``<prefix>/master/state`` is republished on ``<prefix>/link/master/state`` and ``slave/state`` on
``link/slave/state`` after the channel's delay (plus jitter, minus loss), through the same
:class:`DelayLine` as the in-process experiment. Payloads are forwarded byte for byte, never
re-encoded. An undecodable payload is forwarded too (a proxy forwards what it is given; the
receivers validate and count), and counted as ``undecodable`` (header unreadable or ``t_send``
not finite) with no age sample.

Settings (``delay``, ``delay_forward``, ``delay_back``, ``jitter``, ``loss``, ``seed``; on the
lockstep clock also ``pace``) are changed at run time on ``<prefix>/netem/config``: ``get`` returns
them as JSON; ``get`` with a JSON payload (or selector parameters, ``?delay=0.5``) or a ``put`` sets
some of them; a bad value gets an error reply naming the field and changes nothing. ``delay`` is
both directions' ``T``; ``delay_forward`` (``T1``, master -> slave) and ``delay_back`` (``T2``,
slave -> master) set one direction on its own, ``null`` returns it to ``delay``. An update that sets
``delay`` and not a direction's own returns that direction to it: ``{"delay": 0.5}`` always means
0.5 s each way. ``get`` reports both directions' delays as numbers. Once a second it publishes JSON
statistics on ``<prefix>/netem/stats``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import threading
import time
from dataclasses import asdict, replace

import zenoh

from teleop_lab.netem.lockstep import LockstepDirection, ProxyClock, check_pace
from teleop_lab.shared.blocks.channel import (
    ChannelParams,
    DelayLine,
    DelayProfile,
    directions,
    profile_from_dict,
    read_trace,
)
from teleop_lab.shared.codec import DecodeError, DropCounter, Header, peek_header
from teleop_lab.shared.config import parse_object
from teleop_lab.shared.scenario_flags import PlainHelpFormatter
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.lockstep import add_clock_argument, clock_from
from teleop_lab.shared.transport.publish import declare_control_publisher
from teleop_lab.shared.transport.rtloop import ms_summary
from teleop_lab.shared.transport.seqgaps import SeqGaps, SeqRanges
from teleop_lab.shared.transport.zenoh_cli import (
    add_zenoh_arguments,
    config_from_args,
    init_zenoh_log,
    install_stop_handlers,
    keys_from_args,
)

log = logging.getLogger("teleop.netem")
SETTINGS = ("delay", "jitter", "loss", "seed")
#: One direction's own delay (s), or None: ``delay``'s.
SPLIT = ("delay_forward", "delay_back")
#: A release held this much less than its scheduled delay counts as early (clock reads, float sums).
EARLY_TOLERANCE_S = 1e-6


def parse_settings(text: str | bytes, current: ChannelParams) -> ChannelParams:
    """Apply a JSON object of (some) settings to ``current``; raises ValueError naming the field."""
    return apply_settings(parse_object(text, SETTINGS, "config"), current)


def apply_split(changes: dict, current: dict[str, float | None]) -> dict[str, float | None]:
    """The directions' own delays after ``changes`` (which may hold ``delay`` and keys of ``SPLIT``):
    a direction set to a number keeps it, ``null`` or an update of ``delay`` without it returns it to
    ``delay``. Raises ValueError naming the field."""
    out = {k: (None if "delay" in changes else v) for k, v in current.items()}
    for key in SPLIT:
        if key not in changes:
            continue
        value = changes[key]
        if value is not None and (isinstance(value, bool) or not isinstance(value, int | float)
                                  or not math.isfinite(value) or value < 0):
            raise ValueError(f"config.{key} = {value!r}: must be a number of seconds >= 0, or null (as delay)")
        out[key] = None if value is None else float(value)
    return out


def apply_settings(changes: dict, current: ChannelParams) -> ChannelParams:
    """Apply parsed settings (keys of ``SETTINGS``) to ``current``; raises ValueError naming the field."""
    for key, value in changes.items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"config.{key} = {value!r}: must be a number")
    # Floats stay floats in the JSON we send back, whichever way the user wrote them.
    try:
        changes = {k: v if k == "seed" else float(v) for k, v in changes.items()}
    except OverflowError:
        raise ValueError(f"{', '.join(changes)}: number too large") from None
    return replace(current, **changes)  # ChannelParams validates ranges, naming the field



class Direction:
    """One stream through the proxy: subscriber -> DelayLine -> release thread -> publisher."""

    def __init__(self, session: zenoh.Session, src: str, dst: str, params: ChannelParams,
                 profile: DelayProfile | None = None) -> None:
        # A profile's time runs from when it is set: here the proxy's start.
        self.src, self.line = src, DelayLine(params, profile, time.monotonic())
        self._cond = threading.Condition()
        self._stats_lock = threading.Lock()
        self._holds: list[float] = []
        self._ages: list[float] = []
        # How late the OS woke the release thread after a timed wait, and how long a release took
        # to publish: what the hold above the delay is made of when the host is starved or the link
        # pushes back. Appended and swapped out under _stats_lock, like the hold and age samples.
        self._wake_late: list[float] = []
        self._put: list[float] = []
        # Per release, the hold beyond the delay its schedule gave it at push (the profile's at that
        # time, or the constant): jitter and order-keeping add to it, nothing may take from it.
        self._over: list[float] = []
        self.early = 0  # releases held less than that delay: none, ever (tests)
        self.undecodable = 0
        # The seqs that reached the proxy and those its configured loss dropped (under _cond): what
        # a soak needs to say where a message the other site missed was lost (shared.transport.seqgaps).
        self.input_seq, self.loss_seq = SeqGaps(), SeqRanges()
        self._releasing = False  # a thread is publishing popped items: others must wait (order)
        self._pub = declare_control_publisher(session, dst, block=True)
        self._sub = session.declare_subscriber(src, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        now = time.monotonic()
        try:
            header: Header | None = peek_header(payload)
        except DecodeError:
            header = None  # forwarded all the same: the proxy judges delay, not content
        with self._cond:
            if header is not None:
                self.input_seq.see(header.seq)
            # The header travels with the payload: the release reads its send time without decoding
            # again; and the delay the schedule gives it now, to check the release against.
            if not self.line.push(now, (payload, header, self.line.delay_at(now))):
                if header is not None:
                    self.loss_seq.add(header.seq)
                return
            # Due at once (T = 0) with nothing held or in flight: forward from this callback, saving
            # the hand-off to the release thread (about 1 ms). Anything else keeps to the thread,
            # so order is kept.
            nxt, head = self.line.next_release(), len(self.line) == 1
            if self._releasing or not head or nxt is None or nxt > now:
                # Release times never decrease (order is kept), so only a new head can be due
                # sooner than what the release thread waits for; waking it for every message
                # would double its wake-ups.
                if head:
                    self._cond.notify()
                return
            due, self._releasing = self.line.pop(now), True
        self._release(due)

    def configure(self, params: ChannelParams) -> None:
        with self._cond:
            self.line.configure(**asdict(params))
            self._cond.notify()  # the next release time may have changed

    def set_profile(self, profile: DelayProfile | None) -> None:
        with self._cond:
            self.line.set_profile(profile, time.monotonic())  # its time from now

    def run(self, stop: threading.Event) -> None:
        """Release thread: sleep until the oldest item is due (no spinning), then publish."""
        while not stop.is_set():
            with self._cond:
                nxt, now = self.line.next_release(), time.monotonic()
                if self._releasing or nxt is None or nxt > now:
                    timeout = 0.2 if nxt is None or self._releasing else min(nxt - now, 0.2)
                    if not self._cond.wait(timeout):  # timed out: the OS's lateness, not ours
                        late = time.monotonic() - (now + timeout)
                        with self._stats_lock:
                            self._wake_late.append(max(late, 0.0))
                    continue
                due, self._releasing = self.line.pop(now), True
            self._release(due)

    def _release(self, due: list[tuple[float, tuple[bytes, Header | None, float]]]) -> None:
        """Publish what was popped, in order; only one releaser at a time (``_releasing``)."""
        t0 = time.monotonic()
        try:
            for pushed, (payload, header, delay) in due:
                self._pub.put(payload)
                hold = time.monotonic() - pushed
                age = time.time() - header.t_send if header is not None else math.nan
                if not math.isfinite(age):  # no usable send time: forwarded, counted, no age sample
                    age = None
                with self._stats_lock:
                    self._holds.append(hold)
                    self._over.append(hold - delay)
                    if hold < delay - EARLY_TOLERANCE_S:
                        self.early += 1
                    if age is None:
                        self.undecodable += 1
                    else:
                        self._ages.append(age)
        finally:
            with self._stats_lock:
                self._put.append(time.monotonic() - t0)
            with self._cond:
                self._releasing = False
                # Only if something came in meanwhile: the release thread has nothing else to learn
                # here, and waking it for every forwarded message cost a thread switch each (at
                # T = 0, 1.6x a minimal forwarder's CPU instead of ~1.1x).
                if len(self.line):
                    self._cond.notify()

    def stop(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def stats(self) -> dict:
        """Counts since start; hold, age, wake-lateness and publish-time percentiles of the last
        window (then reset)."""
        with self._stats_lock:
            holds, ages, self._holds, self._ages = self._holds, self._ages, [], []
            late, put, self._wake_late, self._put = self._wake_late, self._put, [], []
            over, self._over = self._over, []
            undecodable, early = self.undecodable, self.early
        with self._cond:
            c = self.line.counts
            counts = {"received": c.received, "released": c.released, "dropped": c.dropped, "held": c.held}
            seqs = {"input_seq": self.input_seq.take(), "loss_seq": self.loss_seq.take()}
        return {**counts, **seqs, "undecodable": undecodable, "early": early, "window_released": len(holds),
                "hold_ms": ms_summary(holds), "over_delay_ms": ms_summary(over), "age_ms": ms_summary(ages),
                "wake_late_ms": ms_summary(late), "release_ms": ms_summary(put)}


class Netem:
    """The proxy: two directions sharing one set of settings."""

    def __init__(self, session: zenoh.Session, prefix: str, params: ChannelParams, clock: str = "realtime",
                 split: dict[str, float | None] | None = None, profile: DelayProfile | None = None) -> None:
        self.keys, self.params, self._lock = Keys(prefix), params, threading.Lock()
        #: Each direction's own delay (``SPLIT``), None where it is ``params.delay``.
        self.split = apply_split(split or {}, dict.fromkeys(SPLIT))
        #: The delay profile that replaces ``delay`` in the directions without their own.
        self.profile = profile
        self._profiles = self._direction_profiles(self.split, profile)
        k = self.keys
        down, up = directions(params, self.split["delay_forward"], self.split["delay_back"])
        pd, pu = self._profiles["master/state"], self._profiles["slave/state"]
        self.dirs: dict[str, Direction | LockstepDirection]
        if clock == "lockstep":
            self.dirs = {"master/state": LockstepDirection(session, k.link_master_state, down, pd),
                         "slave/state": LockstepDirection(session, k.link_slave_state, up, pu)}
        else:
            self.dirs = {
                "master/state": Direction(session, k.master_state, k.link_master_state, down, pd),
                "slave/state": Direction(session, k.slave_state, k.link_slave_state, up, pu),
            }
        self.clock: ProxyClock | None = None
        # BLOCK: the stats carry the seqs that reached the proxy and those it dropped (as a site's do).
        self._stats_pub = session.declare_publisher(k.stats("netem"), congestion_control=zenoh.CongestionControl.BLOCK)
        self.drops = DropCounter("netem", logger=log)
        self._put_sub = session.declare_subscriber(k.netem_config, self._on_put)
        self._queryable = session.declare_queryable(k.netem_config, self._on_query)

    @staticmethod
    def _direction_profiles(split: dict[str, float | None], profile: DelayProfile | None
                            ) -> dict[str, DelayProfile | None]:
        # A direction with its own delay keeps it; the others follow the profile.
        return {"master/state": profile if split["delay_forward"] is None else None,
                "slave/state": profile if split["delay_back"] is None else None}

    def settings(self) -> dict:
        """The channel's settings, and the lockstep clock's ``pace`` when the proxy owns that clock."""
        down, up = directions(self.params, self.split["delay_forward"], self.split["delay_back"])
        return {**asdict(self.params), "delay_forward": down.delay, "delay_back": up.delay,
                # The profile, and which directions follow it (forward: master -> slave; back: slave -> master).
                "profile": None if self.profile is None else {
                    **self.profile.as_dict(), "directions": [d for d, name in (("forward", "master/state"),
                                                                               ("back", "slave/state"))
                                                             if self._profiles[name] is not None]},
                **({"pace": self.clock.pace} if self.clock is not None else {})}

    def update(self, text: str | bytes) -> ChannelParams:
        """Validate and apply settings JSON to both directions at once; ValueError changes nothing."""
        with self._lock:
            changes = parse_object(text, (*SETTINGS, *SPLIT, "pace", "profile"), "config")
            pace = changes.pop("pace", None)
            if pace is not None:
                if self.clock is None:
                    raise ValueError("config.pace: only the lockstep clock has a pace (this proxy runs on real time)")
                pace = check_pace(pace)
            profile, restart = self.profile, "profile" in changes
            if restart:
                # Points or a sine: a trace file is read only at start (--profile-trace), never on a
                # remote's word (its errors would quote the file).
                given = changes.pop("profile")
                if isinstance(given, dict):  # a get's reply sent back: which directions follow it is ours to say
                    given = {k: v for k, v in given.items() if k != "directions"}
                profile = None if given is None else profile_from_dict(given)
            split = apply_split(changes, self.split)
            new = apply_settings({k: v for k, v in changes.items() if k not in SPLIT}, self.params)
            down, up = directions(new, split["delay_forward"], split["delay_back"])
            profiles = self._direction_profiles(split, profile)
            self.dirs["master/state"].configure(down)
            self.dirs["slave/state"].configure(up)
            for name, p in profiles.items():
                if restart or p is not self._profiles[name]:
                    self.dirs[name].set_profile(p)  # its time from now; other updates leave it running
            self.params, self.split, self.profile, self._profiles = new, split, profile, profiles
            if pace is not None:
                self.clock.set_pace(pace)
        log.info("settings %s", json.dumps(self.settings()))
        return new

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            body = query.payload.to_bytes() if query.payload else b""
            if not body and query.parameters:
                try:
                    body = json.dumps({k: json.loads(v) for k, v in query.parameters}).encode()
                except ValueError as e:
                    query.reply_err(json.dumps({"error": f"bad selector parameter: {e}"}))
                    return
            try:
                if body:
                    self.update(body)
            except ValueError as e:
                query.reply_err(json.dumps({"error": str(e)}))
                return
            query.reply(self.keys.netem_config, json.dumps(self.settings()))

    def _on_put(self, sample: zenoh.Sample) -> None:
        try:
            self.update(sample.payload.to_bytes())
        except ValueError as e:
            # Counted and logged at most once a second: a flood of bad puts must not flood the log.
            self.drops.drop("config", f"rejected put on {self.keys.netem_config}: {e}")

    def publish_stats(self) -> dict:
        self.drops.flush()
        stats = {"t": time.time(), "settings": self.settings(), "drops": self.drops.totals,
                 **{name: d.stats() for name, d in self.dirs.items()}}
        if self.clock is not None:
            stats["clock"] = self.clock.status()
        self._stats_pub.put(json.dumps(stats))
        return stats


def _env_delay() -> float:
    value = os.environ.get("TELEOP_DELAY", "0")
    try:
        return float(value)
    except ValueError:
        raise ValueError(f"TELEOP_DELAY={value!r} is not a number of seconds") from None


def _env_split(key: str) -> float | None:
    """``TELEOP_DELAY_FORWARD`` / ``TELEOP_DELAY_BACK`` (for ``delay_forward`` / ``delay_back``), or None."""
    name = f"TELEOP_{key.upper()}"
    value = os.environ.get(name, "")
    if not value:
        return None
    try:
        return float(value)
    except ValueError:
        raise ValueError(f"{name}={value!r} is not a number of seconds") from None


def _profile_of(args: argparse.Namespace) -> DelayProfile | None:
    """``--profile`` or ``--profile-trace`` (not both), or None; ValueError naming the flag."""
    if args.profile is not None and args.profile_trace is not None:
        raise ValueError("--profile and --profile-trace: give one of them")
    if args.profile_trace is not None:
        return read_trace(args.profile_trace)
    if args.profile is None:
        return None
    try:
        return profile_from_dict(json.loads(args.profile))
    except ValueError as exc:
        raise ValueError(f"--profile {args.profile!r}: {exc}") from None


def _pace_of(args: argparse.Namespace) -> float:
    """``--pace``, else ``TELEOP_PACE``, else 0; ValueError naming a bad value."""
    if args.pace is not None:
        try:
            return check_pace(args.pace)
        except ValueError:
            raise ValueError(f"--pace {args.pace!r}: must be a number >= 0 (0: as fast as possible)") from None
    value = os.environ.get("TELEOP_PACE", "") or "0"
    try:
        return check_pace(float(value))
    except ValueError:
        raise ValueError(f"TELEOP_PACE={value!r}: must be a number >= 0 (0: as fast as possible)") from None


def _run_defaults(args: argparse.Namespace) -> tuple[int, float]:
    """The run's seed and the step's dt: the flags, else the --scenario's, else 0 and 1 ms."""
    seed, dt = 0, 0.001
    if args.scenario is not None:
        from teleop_lab.shared.scenario import ScenarioError, load  # only then: the proxy needs no scenario otherwise

        try:
            sc = load(args.scenario)
        except ScenarioError as exc:
            raise ValueError(str(exc)) from None
        seed, dt = sc.seed, sc.dt
    return (seed if args.seed is None else args.seed), (dt if args.dt is None else args.dt)


#: After its subscribers are undeclared, how long the proxy lets samples already in flight to it arrive.
DRAIN_S = 0.1


def close_inputs(*owners: object) -> None:
    """Undeclare every subscriber and queryable ``owners`` hold, then let what is in flight land.

    Why: closing a session while the sites still publish to it (``teleop demo`` stops every
    service at once) made Zenoh log ``ERROR ... zenoh::api::session: Received Data for unknown
    expr_id`` for samples that arrived after the close had dropped the key expressions they
    referred to (3 of 4 stops, reproduced). Undeclared first, the router and the peers stop routing
    to the proxy, so nothing arrives during the close.
    """
    for owner in owners:
        if owner is None:
            continue
        for value in list(vars(owner).values()):
            if isinstance(value, zenoh.Subscriber | zenoh.Queryable):
                try:
                    value.undeclare()
                except zenoh.ZError:  # already undeclared
                    pass
    time.sleep(DRAIN_S)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="teleop netem", description=__doc__.splitlines()[0],
                                     formatter_class=PlainHelpFormatter)
    parser.add_argument("--delay", type=float, default=None, help="one-way delay in s (env TELEOP_DELAY; 0)")
    parser.add_argument("--delay-forward", type=float, default=None, metavar="T1",
                        help="master -> slave delay in s, instead of --delay for that direction "
                             "(env TELEOP_DELAY_FORWARD)")
    parser.add_argument("--delay-back", type=float, default=None, metavar="T2",
                        help="slave -> master delay in s, instead of --delay for that direction "
                             "(env TELEOP_DELAY_BACK)")
    parser.add_argument("--profile", default=None, metavar="JSON",
                        help='a delay that changes in time, replacing --delay in the directions without their '
                             'own: {"kind": "points", "points": [[t, delay], ...], "linear": true} (false: '
                             'steps) or {"kind": "sine", "amplitude": A, "frequency_hz": f} about --delay')
    parser.add_argument("--profile-trace", default=None, metavar="CSV",
                        help="a trace of measured one-way delays to replay instead: rows of t, delay (s), "
                             "each held until the next")
    parser.add_argument("--jitter", type=float, default=0.0, help="extra uniform delay in [0, jitter] s")
    parser.add_argument("--loss", type=float, default=0.0, help="drop probability in [0, 1]")
    parser.add_argument("--seed", type=int, default=None,
                        help="the run's seed: each direction draws its jitter and loss from its own stream of it, "
                             "as the in-process experiment with that scenario seed does (default: the "
                             "--scenario's, else 0)")
    add_clock_argument(parser)
    parser.add_argument("--dt", type=float, default=None,
                        help="lockstep: the step's period in s (default: the --scenario's, else 0.001)")
    parser.add_argument("--scenario", default=None,
                        help="the sites' scenario (built-in name or TOML): its seed and dt are the defaults of "
                             "--seed and --dt, so that a lockstep run draws and steps as the experiment does")
    parser.add_argument("--duration", type=float, default=None,
                        help="lockstep: stop stepping after this many simulated seconds (default: never)")
    parser.add_argument("--pace", type=float, default=None,
                        help="lockstep: at most this many simulated seconds per wall-clock second (1: real time, "
                             "for driving the run from the web page; 0: as fast as the sites answer; env "
                             "TELEOP_PACE, else 0); set at run time as netem/config's pace. It never changes "
                             "what a step computes")
    parser.add_argument("--wait-for", metavar="NAME", action="append", default=[],
                        help="lockstep: also wait for this participant's liveliness token (e.g. record) before "
                             "the first step (repeatable)")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s netem %(levelname)s %(message)s")
    try:
        seed, dt = _run_defaults(args)
        args.dt = dt
        delay = _env_delay() if args.delay is None else args.delay
        params = ChannelParams(delay=delay, jitter=args.jitter, loss=args.loss, seed=seed)
        split = {key: _env_split(key) if getattr(args, key) is None else getattr(args, key) for key in SPLIT}
        split = apply_split(split, dict.fromkeys(SPLIT))
        profile = _profile_of(args)
        conf = config_from_args(args)
        clock = clock_from(args)
        if not (args.dt > 0 and math.isfinite(args.dt)):
            raise ValueError(f"--dt {args.dt!r}: must be a positive number of seconds")
        if args.duration is not None and not args.duration >= 0:
            raise ValueError(f"--duration {args.duration!r}: must be >= 0 s")
        pace = _pace_of(args)
        if pace and clock != "lockstep":
            raise ValueError(f"--pace {pace:g}: only the lockstep clock is paced (--clock lockstep)")
    except (ValueError, zenoh.ZError) as e:
        print(f"teleop netem: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)
    init_zenoh_log("error")
    with zenoh.open(conf) as session:
        netem = Netem(session, args.prefix, params, clock, split, profile)
        if clock == "lockstep":
            steps = None if args.duration is None else int(round(args.duration / args.dt))
            netem.clock = ProxyClock(session, netem.keys, netem.dirs["master/state"], netem.dirs["slave/state"],
                                     args.dt, steps, wait_for=tuple(args.wait_for), pace=pace)
            threads = [threading.Thread(target=netem.clock.run, args=(stop,), name="lockstep clock")]
        else:
            threads = [threading.Thread(target=d.run, args=(stop,), name=f"release {name}")
                       for name, d in netem.dirs.items()]
        for t in threads:
            t.start()
        try:
            token = session.liveliness().declare_token(keys_from_args(args).alive("netem"))
            log.info("ready, %s clock, settings %s", clock, json.dumps(netem.settings()))
            while not stop.wait(1.0):
                netem.publish_stats()
            token.undeclare()
        finally:
            # Release threads are not daemons: stop them before the session closes, even on error.
            stop.set()
            for d in netem.dirs.values():
                d.stop()
            for t in threads:
                t.join()
            close_inputs(netem, *netem.dirs.values(), netem.clock)
    log.info("stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
