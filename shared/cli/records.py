"""``teleop record``, ``teleop replay``, ``teleop report``: records of runs (see docs/records.md)."""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from teleop_lab.shared.scenario_flags import out_dir_problem
from teleop_lab.shared.scenario_flags import parser as plain_parser

if TYPE_CHECKING:
    from teleop_lab.shared.record.mcap_reader import Record
    from teleop_lab.shared.scenario import Scenario


#: ``teleop record --wait``: seconds to reach a router (or peer) and then a control stream.
WAIT_S = 5.0


def unwritable(path: Path) -> str:
    """Why a file cannot be written at ``path`` ('' if it can), without creating anything."""
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        return "is a folder"
    if not parent.is_dir():
        return f"no such folder {parent}"
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        return "not writable"
    return ""


def record_main(argv: list[str] | None = None) -> int:
    """``teleop record --out FILE [--duration S] [--wait S] [zenoh flags]``: the exit status.

    Exits 1 without keeping a file if no router or peer is reached, or no control stream arrives,
    within ``--wait`` seconds (2 for a bad flag).
    """
    import zenoh

    from teleop_lab.shared.transport.recorder import LiveRecording
    from teleop_lab.shared.transport.zenoh_cli import (
        add_zenoh_arguments,
        config_from_args,
        install_stop_handlers,
        keys_from_args,
        zenoh_error_text,
    )

    ap = plain_parser("teleop record", "Record a distributed run's Zenoh streams into an MCAP file (stops on "
                      "Ctrl-C/SIGTERM or after --duration; fails if no router or no control stream is reached "
                      "within --wait).")
    ap.add_argument("--out", required=True, type=Path, help="the .mcap file to write")
    ap.add_argument("--duration", type=float, help="stop after this many seconds")
    ap.add_argument("--scenario", help="scenario the services were started with (stored as metadata only)")
    ap.add_argument("--note", default="", help="free text stored in the record's metadata")
    ap.add_argument("--flush-interval", type=float, default=0.5,
                    help="close the open chunk at least this often, seconds (crash safety; default %(default)s)")
    ap.add_argument("--wait", type=float, default=WAIT_S, metavar="S",
                    help="give up (exit 1, no file kept) if no router or peer is reached, or no control stream "
                         "arrives, within S seconds; raise it to start the recorder before the run "
                         "(default: %(default)s)")
    add_zenoh_arguments(ap, default_mode="peer")
    ap.add_argument("--log-level", default="INFO", help="logging level (default: %(default)s)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="[record] %(levelname)s %(message)s", stream=sys.stderr)
    if not 0 < args.flush_interval <= 1.0:
        print("error: --flush-interval must be in (0, 1] s", file=sys.stderr)
        return 2
    if not 0 < args.wait < float("inf"):
        print(f"error: --wait {args.wait}: must be a positive number of seconds", file=sys.stderr)
        return 2
    if args.duration is not None and not 0 < args.duration < float("inf"):
        print(f"error: --duration {args.duration}: must be a positive number of seconds", file=sys.stderr)
        return 2
    if why := unwritable(args.out):
        print(f"error: --out {args.out}: {why}", file=sys.stderr)
        return 2
    try:
        conf = config_from_args(args)
        keys = keys_from_args(args)
        scenario = None
        if args.scenario:
            from teleop_lab.shared.scenario import load
            scenario = load(args.scenario)
    except ValueError as exc:  # ScenarioError is a ValueError
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_handlers(stop)
    # The receiver thread stamps receive times as soon as it holds the GIL: hand it over more often
    # than the default 5 ms while the writer thread converts and compresses.
    sys.setswitchinterval(0.0005)
    where = " ".join(args.connect) if args.connect else "no -e/--connect given, multicast scouting " + (
        "on" if args.multicast_scouting else "off")
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:  # a client that reaches no router fails here
        print(f"error: teleop record: cannot open a Zenoh session ({where}): {zenoh_error_text(exc)}",
              file=sys.stderr)
        return 1
    with session:
        # Nobody to record from: say so before any file exists.
        t_wait = time.monotonic() + args.wait
        while not (session.info.routers_zid() or session.info.peers_zid()):
            if stop.wait(0.1):
                print("stopped before reaching a Zenoh router or peer: no file written", file=sys.stderr)
                return 0
            if time.monotonic() >= t_wait:
                print(f"error: teleop record: reached no Zenoh router or peer within {args.wait:g} s ({where}); "
                      f"nothing recorded, no file written", file=sys.stderr)
                return 1
        recording = LiveRecording(session, keys, args.out, source="teleop record", scenario=scenario,
                                  note=args.note, connect=args.connect or [], flush_interval=args.flush_interval)
        recording.start()
        # After the subscriber: a lockstep proxy told to wait for the recorder (--wait-for record)
        # starts stepping only once the record can miss nothing.
        token = session.liveliness().declare_token(keys.alive("record"))
        logging.getLogger("teleop.record").info("recording %s/** into %s", keys.prefix, args.out)
        t_end = time.monotonic() + args.duration if args.duration else None
        t_first = time.monotonic() + args.wait
        silent = False
        while not stop.is_set():
            now = time.monotonic()
            if now >= t_first and not recording.control_messages():
                silent = True  # a router, but no run behind it (or under another --prefix)
                break
            left = None if t_end is None else t_end - now
            if left is not None and left <= 0:
                break
            stop.wait(0.2 if left is None else min(0.2, left))
        token.undeclare()
        recording.stop()
        if not recording.control_messages():
            # Only metadata and the recorder's own stats: not a record of any run; keep nothing.
            args.out.unlink(missing_ok=True)
            if silent or not stop.is_set():
                print(f"error: teleop record: no control stream under {keys.prefix}/ (master/state, slave/state) "
                      f"within {args.wait:g} s ({where}); is the run up, with this --prefix? no file written",
                      file=sys.stderr)
                return 1
            print(f"stopped before any control stream arrived: no file written ({args.out})", file=sys.stderr)
            return 0
    print(f"wrote {args.out}: {recording.summary()}")
    return 0


def replay_main(argv: list[str] | None = None) -> int:
    """``teleop replay FILE [--prefix replay] [--speed X] [--start S] [--paused] [--loop] [--no-gui]``.

    Plays the record onto Zenoh under ``--prefix`` and, unless ``--no-gui``, serves the web UI for
    it in the same process: the live views plus the Replay folder (time slider, play/pause, speed).
    """
    import zenoh

    from teleop_lab.shared.record.mcap_reader import read_record
    from teleop_lab.shared.scenario import ScenarioError
    from teleop_lab.shared.transport.player import Player, default_topics, events_of
    from teleop_lab.shared.transport.zenoh_cli import (
        add_zenoh_arguments,
        config_from_args,
        install_stop_handlers,
        keys_from_args,
    )
    from teleop_lab.web.app import Page, add_page_arguments, page_argument_error

    ap = plain_parser("teleop replay", "Play a record onto Zenoh and show it in the web UI (time slider, "
                      "play/pause, speed).")
    ap.add_argument("file", type=Path, help="the MCAP record to play")
    ap.add_argument("--speed", type=float, default=1.0, help="playback speed (default %(default)s)")
    ap.add_argument("--start", type=float, default=0.0, help="start at this record time, seconds")
    ap.add_argument("--paused", action="store_true", help="start paused (use the slider or replay/control)")
    ap.add_argument("--loop", action="store_true", help="start over at the end")
    ap.add_argument("--topics", nargs="+", help="topics to play (default: states and stats)")
    ap.add_argument("--no-gui", action="store_true", help="no web UI; exit at the end unless --loop")
    ap.add_argument("--scenario", help="robots to draw (default: the record's scenario, else by joint count)")
    add_page_arguments(ap, port=8080)
    add_zenoh_arguments(ap, default_mode="peer")
    ap.set_defaults(prefix="replay")
    args = ap.parse_args(argv)
    logging.basicConfig(level="INFO", format="[replay] %(levelname)s %(message)s", stream=sys.stderr)
    if not args.speed > 0:
        print("error: --speed must be > 0", file=sys.stderr)
        return 2
    if error := page_argument_error(args):
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:
        rec = read_record(args.file)
        conf = config_from_args(args)
        keys = keys_from_args(args)
        scenario = None if args.no_gui else _replay_scenario(rec, args.scenario)
    except (OSError, ValueError) as exc:  # ScenarioError is a ValueError
        print(f"error: {exc}", file=sys.stderr)
        return 2
    topics = args.topics or default_topics(rec)
    events = events_of(rec, topics)
    if not events:
        cut = f"; it is truncated ({rec.error})" if rec.error else ""
        print(f"error: {args.file}: nothing to play (topics {', '.join(topics) or 'none'}){cut}", file=sys.stderr)
        return 2
    if rec.error:
        print(f"note: {args.file} ends early ({rec.error}); playing what it holds", file=sys.stderr)
    stop = threading.Event()
    install_stop_handlers(stop)
    with zenoh.open(conf) as session:
        page = None
        if scenario is not None:
            try:
                page = Page(session, keys, scenario, args)  # subscribed before the first put
            except ScenarioError as exc:
                print(f"error: {exc}", file=sys.stderr)
                return 2
        try:
            player = Player(session, keys, events, name=args.file.name, loop=args.loop)
            player.set_speed(args.speed)
            player.seek(args.start)
            print(f"replaying {args.file.name} ({player.duration:.1f} s, {len(events)} messages) under "
                  f"{keys.prefix}/", file=sys.stderr)
            if page is not None:
                # The address viser really got (a busy port moves to the next): scripts read this line.
                print(f"teleop replay: serving {page.url} (scenario {scenario.name}, keys under {keys.prefix}/)",
                      flush=True)
            time.sleep(0.5)  # let remote subscribers' declarations reach this new session before the first put
            player.play(not args.paused)
            if page is None and not args.loop:
                threading.Thread(target=lambda: (player.finished.wait(), stop.set()), daemon=True).start()
            player.run(stop)
            player.close()
        finally:
            if page is not None:
                page.close()
    print(f"published {player.published} messages", file=sys.stderr)
    return 0


def _replay_scenario(rec: Record, name: str | None) -> Scenario:
    """The scenario whose robots the replay page draws: ``--scenario``, the record's, or a paper one."""
    from teleop_lab.shared.scenario import load

    if name:
        return load(name)
    stored = rec.scenario()
    if stored is not None:
        return stored
    # A live record made without --scenario: pick the paper's arm with the record's joint count.
    n = 2
    for topic in ("/slave/state", "/master/state", "/link/slave/state"):
        if rec.messages.get(topic):
            n = len(rec.structs(topic)[0].q)  # type: ignore[attr-defined]
            break
    fallback = "paper-1dof" if n == 1 else "paper-2dof-sine"
    print(f"note: {rec.path.name} names no scenario; drawing {fallback}'s robots (--scenario to choose)",
          file=sys.stderr)
    return load(fallback)


def _truncation(path: Path) -> str:
    """Why reading ``path`` stopped early ('' if it read to its end or cannot be read at all)."""
    from teleop_lab.shared.record.mcap_reader import read_record

    try:
        return read_record(path).error
    except ValueError:
        return ""


def report_main(argv: list[str] | None = None) -> int:
    """``teleop report FILE --out DIR``."""
    from teleop_lab.shared.record.report import ReportError, write_report

    ap = plain_parser("teleop report", "metrics.json and figures from a record, by the same code as "
                      "teleop experiment.")
    ap.add_argument("file", type=Path, help="the MCAP record to judge")
    ap.add_argument("--out", required=True, type=Path, help="folder for metrics.json, timeseries.npz, figures")
    args = ap.parse_args(argv)
    if problem := out_dir_problem(args.out):
        print(f"error: --out {args.out}: {problem}", file=sys.stderr)
        return 2
    try:
        written = write_report(args.file, args.out)
    except (OSError, ValueError, KeyError) as exc:  # RecordError and ReportError are ValueErrors
        # A bad file or folder is an input error (2), like every other command's; nothing was written
        # (write_report moves its files in only once all are complete).
        kind = "cannot judge" if isinstance(exc, ReportError) else "error"
        if isinstance(exc, OSError):
            where = args.file if exc.filename and Path(exc.filename) == args.file else f"--out {args.out}"
            text = f"{where}: {exc.strerror or exc}; nothing written"
        elif isinstance(exc, KeyError):
            text = f"{args.file}: a record without {exc}"
        else:
            text = str(exc)
        if isinstance(exc, ReportError | KeyError) and (cut := _truncation(args.file)):
            text += f"; it is truncated ({cut})"
        print(f"{kind}: {text}", file=sys.stderr)
        return 2
    m = json.loads((args.out / "metrics.json").read_text())
    print(f"{args.file.name}: tracking_nrmse {m.get('tracking_nrmse')}, manifold_rms {m.get('manifold_rms')}, "
          f"steps {m.get('steps')}")
    print(f"wrote {len(written)} files into {args.out}")
    return 0
