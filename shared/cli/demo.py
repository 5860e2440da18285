"""``teleop demo``: router, netem, slave, master (and web) as processes on this machine.

Each program runs as ``python -m teleop_lab.shared.cli <command>`` in its own process group, connected to the
router on ``tcp/127.0.0.1:<port>``; their output is forwarded line by line as ``[master] ...``.
Ctrl-C or SIGTERM stops them all (SIGTERM, then SIGKILL after a grace period, within 2 s). A child
that dies is started again (shared.cli.supervisor: backoff, up to 5 times within 60 s; the 6th crash
of one service stops all, exit status 1; ``--no-restart``: the first death does).  With ``--duration``
the demo stops after that many seconds and prints a summary measured from the streams
(shared.transport.live_metrics).
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import zenoh

from teleop_lab.shared.analysis.series import Recorder
from teleop_lab.shared.cli.records import unwritable
from teleop_lab.shared.cli.supervisor import Supervisor, say
from teleop_lab.shared.factory import delay_profile
from teleop_lab.shared.loop import warm_up
from teleop_lab.shared.messages import MasterState, SlaveState, SlaveTruth
from teleop_lab.shared.scenario import Scenario, ScenarioError, load
from teleop_lab.shared.scenario_flags import parser as plain_parser
from teleop_lab.shared.transport import live_metrics as live
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.lockstep import SeqStream
from teleop_lab.shared.transport.zenoh_cli import install_stop_handlers


def pick_port(port: int) -> int:
    """``port`` if no socket listens on it on 127.0.0.1, else a free one chosen by the kernel.

    The probe sets ``SO_REUSEADDR``, as the router's listener does (tokio's, on Unix): the
    connections of a demo stopped a moment ago linger in TIME-WAIT on the port for a minute, and
    without it they alone made the probe move a restarted demo off 7447, where every documented
    ``-e tcp/127.0.0.1:7447`` command then reached nothing. A port some socket really listens on is
    still refused: Linux never lets two sockets bind the same address while one listens.
    """
    for candidate in (port, 0):
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", candidate))
                return s.getsockname()[1]
            except OSError:
                continue
    raise OSError("no free TCP port on 127.0.0.1")


#: Seconds the demo waits for its services' liveliness tokens (:func:`wait_ready`).
READY_S = 90.0


def wait_ready(session: zenoh.Session, keys: Keys, names: set[str], failed: Callable[[], object],
               stop: threading.Event, timeout: float = READY_S) -> set[str]:
    """Wait until every service in ``names`` has declared its liveliness token; returns the missing.

    A few seconds on an idle machine (importing Pinocchio and building the sites); on a crowded
    2-core one it took over 30 s, hence the generous default.
    """
    end, missing = time.monotonic() + timeout, set(names)
    while missing and not stop.is_set() and time.monotonic() < end and not failed():
        replies = session.liveliness().get(keys.all_alive, timeout=1.0)
        missing = names - {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
        time.sleep(0.2 if missing else 0.0)
    return missing


#: The summary's tracking is judged over the last seconds of a ``--duration`` run (the whole run if shorter).
SUMMARY_WINDOW_S = 5.0


def summarize(payloads: list[tuple[float, bytes]], stats: live.StatsRecorder, t_from: float) -> dict:
    """The summary of a real-time run: tracking over the slave's ``payloads`` (the last
    :data:`SUMMARY_WINDOW_S` seconds), delays and loop periods from the stats windows after
    ``t_from`` + 1 s."""
    series = live.slave_series(payloads)
    track = live.tracking(series) if "t" in series else {}
    seq = series.get("seq")
    lost = int(seq[-1] - seq[0] + 1 - len(seq)) if seq is not None else 0  # gaps in the received stream
    # Only the windows that closed a second or more into the run: start-up is not the steady state.
    netem = [w for w in stats.get("netem") if w["t"] >= t_from + 1.0]
    loops = {s: [w for w in stats.get(s) if w["loop"]["t"] >= t_from + 1.0] for s in ("master", "slave")}
    return {"tracking": track, "undecodable": int(series["undecodable"]), "lost": lost,
            "delay_ms": {d: live.age_summary(netem, d, skip=0) for d in ("master/state", "slave/state")},
            "loop": {s: live.loop_summary(w, skip=0) for s, w in loops.items()}}


def print_summary(s: dict, scenario: str, delay: float, seconds: float, back: float | None = None) -> None:
    each = (f"netem delay {delay * 1e3:.0f} ms" if back is None or back == delay else
            f"netem delay {delay * 1e3:.0f} ms master->slave, {back * 1e3:.0f} ms slave->master")
    say("demo", f"summary: {seconds:.1f} s of {scenario}, {each}")
    for d, label in (("master/state", "master->slave"), ("slave/state", "slave->master")):
        a = s["delay_ms"][d]
        say("demo", f"  delay {label}: p50 {a.get('p50_ms', float('nan')):.2f} ms, "
                    f"p99 {a.get('p99_ms', float('nan')):.2f} ms (netem age at release)")
    t = s["tracking"]
    say("demo", f"  tracking: nrmse {t.get('tracking_nrmse', float('nan')):.4f}, max error "
                f"{t.get('tracking_max_error', float('nan')):.4f} rad over {t.get('samples', 0):.0f} samples "
                f"(slave stream: {s['lost']} lost, {s['undecodable']} undecodable)")
    for name, lp in s["loop"].items():
        say("demo", f"  loop {name}: p50 {lp.get('p50_ms', float('nan')):.3f} ms, p99 "
                    f"{lp.get('p99_ms', float('nan')):.3f} ms, overruns {lp.get('overrun_rate', float('nan')):.1%}")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The demo's flags (``--port``, the deprecated name of ``--router-port``, hidden)."""
    ap = plain_parser("teleop demo", __doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-2dof-sine", help="built-in name or TOML (default: %(default)s)")
    ap.add_argument("--delay", type=float, help="one-way delay in s (default: the scenario's)")
    ap.add_argument("--delay-forward", type=float, metavar="T1",
                    help="master -> slave delay in s, instead of --delay for that direction")
    ap.add_argument("--delay-back", type=float, metavar="T2",
                    help="slave -> master delay in s, instead of --delay for that direction")
    ap.add_argument("--duration", type=float, help="stop after S seconds and print a summary")
    ap.add_argument("--headless", action="store_true", help="no web UI")
    ap.add_argument("--router-port", type=int, default=None, metavar="PORT",
                    help="the Zenoh router's port on 127.0.0.1 (default: 7447; busy: a free one; 0: a free one)")
    ap.add_argument("--port", type=int, dest="old_port", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--web-port", type=int, default=8080, metavar="PORT",
                    help="the web page's port (default: %(default)s; busy: the next free one; 0: a free one)")
    ap.add_argument("--summary-json", metavar="FILE", help="also write the summary as JSON")
    ap.add_argument("--record", metavar="FILE", help="record every stream into this MCAP file (teleop record)")
    ap.add_argument("--lockstep", action="store_true",
                    help="run on the lockstep clock: the proxy steps the sites, the run computes what "
                         "teleop experiment computes, at whatever speed the host allows")
    ap.add_argument("--pace", type=float, default=None,
                    help="with --lockstep: at most this many simulated seconds per wall second (default: 1, "
                         "real time, with the web UI; 0, as fast as possible, with --headless); it never "
                         "changes what the run computes")
    ap.add_argument("--no-restart", action="store_true",
                    help="stop all when a service dies (default: restart it, up to 5 times within 60 s; "
                         "its 6th crash stops all)")
    return ap.parse_args(argv)


def check_args(args: argparse.Namespace) -> tuple[Scenario, list[str]]:
    """The scenario and the notes to print, or :class:`ScenarioError`/ValueError naming every
    flag that is wrong: all of it checked before the demo starts any process."""
    notes, problems = [], []
    if args.old_port is not None:
        if args.router_port is not None:
            problems.append("--port and --router-port: give only --router-port")
        else:
            notes.append("--port is deprecated: it is the router's port, now --router-port "
                         "(teleop web --port is the page's)")
            args.router_port = args.old_port
    if args.router_port is None:
        args.router_port = 7447
    if not 0 <= args.router_port <= 65535:
        problems.append(f"--router-port {args.router_port}: must be a TCP port, 0 to 65535 (0: any free one)")
    if not 0 <= args.web_port <= 65535:
        problems.append(f"--web-port {args.web_port}: must be a TCP port, 0 to 65535 (0: any free one)")
    if args.pace is not None and not args.lockstep:
        problems.append(f"--pace {args.pace:g}: only a --lockstep run is paced")
    elif args.pace is not None and not (math.isfinite(args.pace) and args.pace >= 0):
        problems.append(f"--pace {args.pace!r}: must be a number >= 0 (0: as fast as possible)")
    elif args.pace is None:
        args.pace = 0.0 if args.headless else 1.0
    if args.headless and args.web_port != 8080:
        notes.append("--web-port is ignored with --headless (no web UI)")
    for flag, value in (("--record", args.record), ("--summary-json", args.summary_json)):
        if value is not None and (why := unwritable(Path(value))):
            problems.append(f"{flag} {value}: {why}")
    if args.record and args.summary_json and Path(args.record).resolve() == Path(args.summary_json).resolve():
        problems.append(f"--record and --summary-json are the same file ({args.record})")
    try:
        scenario = load(args.scenario, {k: v for k, v in (("channel.delay", args.delay),
                                                          ("channel.delay_forward", args.delay_forward),
                                                          ("channel.delay_back", args.delay_back),
                                                          ("duration", args.duration)) if v is not None})
        delay_profile(scenario)  # a trace that cannot be read: said now, before anything starts
    except ScenarioError as exc:
        if not problems:
            raise
        problems.append(str(exc))
    if problems:
        raise ValueError("; ".join(problems))
    return scenario, notes


def main(argv: list[str] | None = None) -> int:
    """``teleop demo``: check every flag, start the services, run, stop them all; the exit status."""
    args = parse_args(argv)
    try:
        scenario, notes = check_args(args)
    except ValueError as exc:  # ScenarioError is one: nothing has started yet
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for note in notes:
        say("demo", note)
    delay = scenario.channel.delay
    # Compiled once here, not by the two sites at once (each would compile for minutes on a fresh
    # machine and miss the start-up deadline); they then load the steps from the cache.
    say("demo", "loading the compiled site steps (the first run on a machine compiles them, about 2 min)")
    seconds, compiled = warm_up()
    say("demo", f"site steps {'compiled (cached for the next start)' if compiled else 'loaded'} in {seconds:.1f} s")
    port = pick_port(args.router_port)
    endpoint = f"tcp/127.0.0.1:{port}"
    busy = f" (port {args.router_port} is busy)" if args.router_port and port != args.router_port else ""
    say("demo", f"router on {endpoint}{busy}")
    web = not args.headless
    stop, reason = threading.Event(), []
    install_stop_handlers(stop, reason)
    sup = Supervisor(restart=not args.no_restart)
    session: zenoh.Session | None = None
    try:
        sup.start("router", ["--listen", endpoint])
        conn = ["-e", endpoint]
        c = scenario.channel
        profile = delay_profile(scenario)
        split = ["--delay", repr(delay),
                 *(["--delay-forward", repr(c.delay_forward)] if c.delay_forward is not None else []),
                 *(["--delay-back", repr(c.delay_back)] if c.delay_back is not None else []),
                 *(["--profile", json.dumps(profile.as_dict())] if profile is not None else [])]
        if args.lockstep:
            c = scenario.channel
            clock = ["--clock", "lockstep"]
            sup.start("netem", [*conn, *clock, *split, "--jitter", repr(c.jitter),
                                             "--loss", repr(c.loss), "--seed", str(scenario.seed), "--dt",
                                             repr(scenario.dt), "--pace", repr(args.pace), "--wait-for", "demo",
                                             *(["--wait-for", "record"] if args.record else []),
                                             *(["--duration", repr(args.duration)] if args.duration else [])])
        else:
            clock = []
            sup.start("netem", [*conn, *split])
        for name in ("slave", "master"):
            sup.start(name, [*conn, *clock, "--scenario", args.scenario])
        if args.record:
            # The recorder is one more participant on the bus, the same program a remote host would run.
            # Started before the sites are up (the lockstep proxy waits for it): it may wait as long as
            # the demo waits for them (wait_ready, then the first tracking state) before it gives up.
            sup.start("record", [*conn, "-m", "client", "--out", args.record, "--scenario",
                                 args.scenario, "--wait", repr(READY_S + 60.0)])
        if web:
            sup.start("web", [*conn, *clock, "--scenario", args.scenario, "--port", str(args.web_port)],
                      threading.Event())
        # Lockstep: a peer, so that what the sites publish reaches the demo over direct links that
        # outlive a router's crash (a client hears nothing while its router is down, and a lockstep
        # summary needs every step); run_lockstep lets the proxy step only once those links are up.
        session = _open(endpoint, stop, "peer" if args.lockstep else "client")
        if session is None and not stop.is_set():
            say("demo", f"cannot connect to the router on {endpoint}")
        runner = run_lockstep if args.lockstep else run
        rc = runner(args, scenario, session, sup, stop) if session is not None else None if stop.is_set() else 1
    finally:
        t_stop = time.monotonic()
        if session is not None:
            session.close()  # before the router goes: closing against a live router is immediate
        sup.stop_all()
    say("demo", f"stopped{' on ' + reason[0] if reason else ''} in {time.monotonic() - t_stop:.2f} s")
    return rc or 0


def run(args: argparse.Namespace, scenario: Scenario, session: zenoh.Session, sup: Supervisor,
        stop: threading.Event) -> int | None:
    """Wait for the services, then run until ``stop``, the duration, or a child's death.

    While it runs, the demo reads the services' stats (once a second), not their 1 kHz streams:
    the slave's newest state only through a one-slot ring (no Python callback per message), and
    for the summary the slave's stream of the last :data:`SUMMARY_WINDOW_S` seconds, drained ten
    times a second from a queue.

    Returns 0 (duration done), 1 (the supervisor gave up on a service, or the services did not
    come up), None (stopped).
    """
    keys, stats = Keys(), live.StatsRecorder()
    newest = session.declare_subscriber(keys.slave_state, zenoh.handlers.RingChannel(1))
    subs = [newest, session.declare_subscriber(keys.all_stats, stats)]
    missing = wait_ready(session, keys, {"netem", "slave", "master"}, sup.poll, stop)
    # Up means tracking: the slave has left its start-up hold on the master's first messages.
    end = time.monotonic() + 30
    while not missing and not stop.is_set() and time.monotonic() < end and not sup.poll():
        sample = newest.try_recv()
        last = live.slave_series([(time.time(), sample.payload.to_bytes())]) if sample is not None else {}
        if "hold" in last and not last["hold"][-1]:
            break
        time.sleep(0.1)
    newest.undeclare()
    subs.remove(newest)
    t0 = time.time()
    if why := sup.poll():
        say("demo", why)
        return 1
    if missing and not stop.is_set():
        say("demo", f"not up after 90 s: {', '.join(sorted(missing))}")
        return 1
    if not missing:
        say("demo", "all services up" + (f", running {args.duration:g} s" if args.duration else ", Ctrl-C stops"))
    window: zenoh.Subscriber | None = None
    kept: list[tuple[float, bytes]] = []
    while not stop.wait(0.1):
        if why := sup.poll():
            say("demo", why)
            return 1
        if not args.duration:
            continue
        elapsed = time.time() - t0
        if window is None and elapsed >= args.duration - SUMMARY_WINDOW_S:
            window = session.declare_subscriber(keys.slave_state, zenoh.handlers.FifoChannel(1 << 14))
            subs.append(window)
        if window is not None:
            while (sample := window.try_recv()) is not None:
                kept.append((time.time(), sample.payload.to_bytes()))
        if elapsed >= args.duration:
            for sub in subs:
                sub.undeclare()
            summary = summarize(kept, stats, t0)
            print_summary(summary, args.scenario, scenario.channel.forward, time.time() - t0, scenario.channel.back)
            if args.summary_json:
                with open(args.summary_json, "w") as f:
                    json.dump(summary, f, indent=2)
            return 0
    return None


def run_lockstep(args: argparse.Namespace, scenario: Scenario, session: zenoh.Session, sup: Supervisor,
                 stop: threading.Event) -> int | None:
    """Wait for the services, then until the proxy has stepped ``--duration`` (or ``stop``, or a
    child's death); then the experiment's summary of the run, from the messages the sites published.

    Returns 0 (duration done), 1 (the supervisor gave up on a service, or the services did not
    come up), None (stopped).
    """
    keys, stats = Keys(), live.StatsRecorder()
    streams = {"master": SeqStream(), "slave": SeqStream(), "truth": SeqStream()}
    subs = [session.declare_subscriber(keys.master_state, streams["master"]),
            session.declare_subscriber(keys.slave_state, streams["slave"]),
            session.declare_subscriber(keys.slave_truth, streams["truth"]),
            session.declare_subscriber(keys.stats("netem"), stats),
            session.declare_subscriber(keys.stats("record"), stats)]
    missing = wait_ready(session, keys, {"netem", "slave", "master"}, sup.poll, stop)
    if why := sup.poll():
        say("demo", why)
        return 1
    if missing and not stop.is_set():
        say("demo", f"not up after 90 s: {', '.join(sorted(missing))}")
        return 1
    # Direct links to every peer service before the first step: a link that came up mid-run could
    # miss a sample in flight. The proxy waits for this token, after the subscribers: no step is missed.
    peers = 3 + (not args.headless)  # netem, slave, master (and web); the recorder is a client
    end = time.monotonic() + READY_S
    while (linked := len(list(session.info.peers_zid()))) < peers and time.monotonic() < end \
            and not stop.wait(0.05):
        if why := sup.poll():
            say("demo", why)
            return 1
    if linked < peers and not stop.is_set():
        say("demo", f"linked to {linked} of the {peers} peer services after {READY_S:g} s: not starting the clock")
        return 1
    steps = int(round(scenario.duration / scenario.dt)) if args.duration else None
    say("demo", "all services up, lockstep clock" + (f", running {steps} steps ({args.duration:g} s simulated)"
                                                     if steps else ", Ctrl-C stops")
        + (f", paced at {args.pace:g}× real time" if args.pace else ""))
    # The wall time is counted from before the token the proxy waits for: no step can start earlier.
    t0, shown, done_at = time.monotonic(), 0.0, 0.0
    token = session.liveliness().declare_token(keys.alive("demo"))
    while not stop.wait(0.05):
        if why := sup.poll():
            say("demo", why)
            return 1
        done = min(len(s) for s in streams.values())
        proxy = stats.get("netem")[-1].get("clock", {}) if stats.get("netem") else {}
        if proxy.get("done") and steps is not None and done < steps:
            # Every state is published BLOCK in lockstep, so this is a fault, said rather than waited on.
            done_at = done_at or time.monotonic()
            if time.monotonic() - done_at > 10.0:
                say("demo", f"the proxy stepped {proxy['step']} steps, but only {done} reached the demo: stopping")
                return 1
        if time.monotonic() - shown >= 5.0:
            shown = time.monotonic()
            say("demo", f"step {done}" + (f" of {steps}" if steps else ""))
        if steps is not None and done >= steps:
            wall = time.monotonic() - t0
            if args.record and not sup.restarts.get("record"):
                wait_recorded(stats, steps, stop)
            elif args.record:
                say("demo", f"the recorder was restarted {sup.restarts['record']} time(s): each file holds "
                            f"the steps from its start (the first {args.record})")
            token.undeclare()
            for sub in subs:
                sub.undeclare()
            # Imported here: only this summary needs the experiment's metrics (and their plotting imports).
            from teleop_lab.shared.analysis.summary import run_metrics, summary_line
            from teleop_lab.shared.results import jsonable

            kept = (streams[k].messages()[:steps] for k in ("master", "slave", "truth"))
            m = run_metrics(scenario, lockstep_series(*kept, dt=scenario.dt),
                            scenario.duration / wall)
            say("demo", summary_line(scenario.name, m))
            if sup.total_restarts:
                # A restarted site starts from the scenario's initial state, a restarted proxy with empty
                # delay lines: the run is no longer the experiment's. The router, the web UI and the
                # recorder are not part of the clock: every step was computed as the experiment does.
                changed = sorted(set(sup.restarts) & {"master", "slave", "netem"})
                say("demo", f"restarts during the run: {', '.join(f'{k} {v}' for k, v in sup.restarts.items())}; "
                            + (f"{', '.join(changed)} restarted: this summary is not the experiment's" if changed
                               else "the sites and the proxy ran through: this summary is the experiment's"))
            say("demo", f"{steps} steps in {wall:.1f} s of wall time, {wall / steps * 1e3:.2f} ms a step")
            if args.summary_json:
                with open(args.summary_json, "w") as f:
                    json.dump(jsonable(m), f, indent=2)
            return 0
    return None


def wait_recorded(stats: live.StatsRecorder, steps: int, stop: threading.Event, timeout: float = 30.0) -> None:
    """Until the recorder says it wrote ``steps`` messages of each site (its stats, once a second)."""
    end = time.monotonic() + timeout
    while not stop.wait(0.2) and time.monotonic() < end:
        last = stats.get("record")[-1]["streams"] if stats.get("record") else {}
        if all(last.get(k, {}).get("received", 0) >= steps for k in ("master/state", "slave/state", "slave/truth")):
            return
    say("demo", f"the recorder did not report all {steps} steps of both sites within {timeout:.0f} s")


def lockstep_series(master: list[bytes], slave: list[bytes], truth: list[bytes], dt: float) -> dict:
    """The run's series, as the in-process experiment keeps them, from the sites' messages."""
    rec = Recorder()
    dm, ds, dtr = (msgspec.msgpack.Decoder(c) for c in (MasterState, SlaveState, SlaveTruth))
    for k, (mb, sb, tb) in enumerate(zip(master, slave, truth, strict=True)):
        rec.add(k * dt, dm.decode(mb), ds.decode(sb), dtr.decode(tb))
    return rec.arrays()


def _open(endpoint: str, stop: threading.Event, mode: str = "client") -> zenoh.Session | None:
    """Open the demo's own session, retrying while the router starts (it may take seconds to import).

    On the real-time clock a client: what the demo receives comes through the router, never over a
    direct peer link that comes up mid-run (a sample in flight then can miss it).
    """
    conf = zenoh.Config()
    for key, value in (("mode", json.dumps(mode)), ("connect/endpoints", json.dumps([endpoint])),
                       ("scouting/multicast/enabled", "false")):
        conf.insert_json5(key, value)
    end = time.monotonic() + 60
    while not stop.is_set() and time.monotonic() < end:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            time.sleep(0.3)
    return None
