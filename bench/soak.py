"""Soak benchmark (a script, not a CI test): the full demo for ``--minutes``, watched from outside.

Starts router, netem, slave, master (and the web UI unless ``--headless``) exactly as ``teleop demo``
does (its own ``start``/``stop_all``), then every ``--interval`` seconds samples each process's RSS and
CPU time from ``/proc``, while a monitor session counts sequence gaps on the four control streams
(header only: a few µs per message) and keeps every 10th slave message for the tracking figure. At
the end it prints a table and writes ``docs/soak.md`` (``--out``), naming the machine.

    .venv/bin/python bench/soak.py                 # 10 minutes
    .venv/bin/python bench/soak.py --minutes 2 --headless
    .venv/bin/python bench/soak.py --from-raw /tmp/soak-XXXX.json   # the report again, from a run's JSON

The measurements are written as JSON first (``--raw``, else a new temporary file, named at the end),
then the report is built from them: a report that fails loses no run.

Where each lost message was lost: the sites and the proxy publish, with their stats, the seqs that
did not reach them (``shared/transport/seqgaps.py``); with the monitor's own logs of both streams,
each seq an observer missed is put in one place (publisher, hop to the proxy, proxy, hop to the
site, or the monitor only), and the seconds in which losses were seen are set against the sender's
longest loop period then.

What it reports: sequence gaps and reorders per stream (aim: zero on loopback), loop overruns of
master and slave (from their stats), RSS at start / end and its slope after warm-up (aim: flat), CPU
per service (% of one core), the tracking NRMSE and the machine's load average (other users'
processes count: on a shared machine the figures say as much about the machine as about the code).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.machine import describe  # noqa: E402
from teleop_lab.shared.cli import demo, supervisor  # noqa: E402
from teleop_lab.shared.codec import DecodeError, peek_header  # noqa: E402
from teleop_lab.shared.transport import live_metrics as live  # noqa: E402
from teleop_lab.shared.transport.keys import Keys  # noqa: E402
from teleop_lab.shared.transport.seqgaps import PATHS, PLACES, Log, SeqGaps, SeqRanges, attribute_paths  # noqa: E402
from teleop_lab.shared.transport.zenoh_cli import LAB_DEFAULTS  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")
PAGE_KB = os.sysconf("SC_PAGE_SIZE") / 1024


class SeqWatch:
    """A monitor's log of one stream (a Zenoh callback: one callback thread per subscriber): every seq
    it missed (:class:`SeqGaps`, unbounded here: the monitor keeps its whole log for the attribution),
    reorders and what did not decode."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.log = SeqGaps(missed=SeqRanges(max_ranges=10**7))
        self.undecodable = 0

    def __call__(self, sample) -> None:  # noqa: ANN001 - zenoh.Sample
        try:
            seq = peek_header(sample.payload.to_bytes()).seq
        except DecodeError:
            self.undecodable += 1
            return
        self.log.see(seq)

    def as_dict(self) -> dict[str, Any]:
        """The whole log (never taken: the monitor keeps it all), for the measurements' JSON."""
        return {**self.log.as_dict(), "undecodable": self.undecodable}

    @property
    def gaps(self) -> int:
        return self.log.missed.count


@dataclass
class Decimated:
    """Every ``k``-th slave message, for the tracking figure without keeping 600 k payloads."""

    k: int = 10
    n: int = 0
    payloads: list[tuple[float, bytes]] = field(default_factory=list)

    def __call__(self, sample) -> None:  # noqa: ANN001 - zenoh.Sample
        self.n += 1
        if self.n % self.k == 0:
            self.payloads.append((time.time(), sample.payload.to_bytes()))


def proc_sample(pid: int) -> tuple[float, float] | None:
    """(RSS in MB, CPU seconds user+system) of one process, or None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        with open(f"/proc/{pid}/statm") as f:
            rss_pages = int(f.read().split()[1])
    except (OSError, IndexError, ValueError):
        return None
    return rss_pages * PAGE_KB / 1024, (int(fields[11]) + int(fields[12])) / TICK


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="run length (default: %(default)s)")
    ap.add_argument("--scenario", default="paper-2dof-sine")
    ap.add_argument("--delay", type=float, default=0.25, help="netem one-way delay, s (default: %(default)s)")
    ap.add_argument("--interval", type=float, default=5.0, help="RSS/CPU sampling period, s (default: %(default)s)")
    ap.add_argument("--warmup", type=float, default=30.0, help="s excluded from the RSS slope (default: %(default)s)")
    ap.add_argument("--headless", action="store_true", help="without the web UI")
    ap.add_argument("--port", type=int, default=0, help="router port (default: a free one)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "soak.md", help="report file (default: %(default)s)")
    ap.add_argument("--cfg", metavar="KEY:VALUE", action="append", default=[],
                    help="a Zenoh setting for every process of the demo, router included (repeatable), e.g. "
                         "'transport/link/tx/queue/size/real_time:16'")
    ap.add_argument("--note", default="", help="a line added to the report (e.g. how loaded the machine was)")
    ap.add_argument("--raw", type=Path, default=None,
                    help="where to keep the measurements as JSON (default: a new file in the temporary folder)")
    ap.add_argument("--from-raw", type=Path, default=None, metavar="FILE",
                    help="do not run: build the report (--out) from the measurements of an earlier run")
    args = ap.parse_args(argv)
    if args.from_raw is not None:
        try:
            raw = json.loads(args.from_raw.read_text())
        except (OSError, ValueError) as exc:
            print(f"soak: --from-raw {args.from_raw}: {exc}", file=sys.stderr)
            return 2
        return _write(raw, args.out)

    port = demo.pick_port(args.port or 7447)
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    stop = threading.Event()
    children: list[supervisor.Child] = []
    session = None
    load_start = os.getloadavg()
    try:
        cfg = [a for c in args.cfg for a in ("--cfg", c)]
        children.append(supervisor.spawn("router", ["--listen", endpoint, *cfg]))
        conn = ["-e", endpoint, *cfg]
        children.append(supervisor.spawn("netem", [*conn, "--delay", str(args.delay)]))
        children += [supervisor.spawn(n, [*conn, "--scenario", args.scenario]) for n in ("slave", "master")]
        if not args.headless:
            web_args = [*conn, "--scenario", args.scenario, "--port", str(demo.pick_port(8080))]
            children.append(supervisor.spawn("web", web_args, threading.Event()))
        session = demo._open(endpoint, stop)
        if session is None:
            print("soak: cannot reach the router", file=sys.stderr)
            return 1
        watches = {k: SeqWatch() for k in (keys.master_state, keys.link_master_state, keys.slave_state,
                                           keys.link_slave_state)}
        slave_kept, stats = Decimated(), live.StatsRecorder()
        subs = [session.declare_subscriber(k, w) for k, w in watches.items()]
        subs += [session.declare_subscriber(keys.slave_state, slave_kept),
                 session.declare_subscriber(keys.all_stats, stats)]
        missing = demo.wait_ready(session, keys, {"netem", "slave", "master"}, lambda: supervisor.dead(children), stop)
        if missing:
            print(f"soak: not up: {missing}", file=sys.stderr)
            return 1
        # Counting starts now: start-up (a slave holding until the first master message) is not soak.
        for w in watches.values():
            w.reset()
        t0, t_end = time.time(), time.time() + args.minutes * 60
        samples: dict[str, list[tuple[float, float, float]]] = {c.name: [] for c in children}
        print(f"soak: {args.minutes:g} min of {args.scenario}, netem {args.delay * 1e3:.0f} ms, on {endpoint}",
              flush=True)
        next_print = t0 + 60
        while time.time() < t_end:
            if (c := supervisor.dead(children)) is not None:
                print(f"soak: {c.name} exited (status {c.proc.returncode}): stopping", file=sys.stderr)
                break
            now = time.time()
            for c in children:
                s = proc_sample(c.proc.pid)
                if s is not None:
                    samples[c.name].append((now - t0, *s))
            if now >= next_print:
                print(f"soak: {(now - t0) / 60:.0f} min, gaps "
                      f"{ {k.split('/', 1)[1]: w.gaps for k, w in watches.items()} }", flush=True)
                next_print += 60
            time.sleep(args.interval)
        t1 = time.time()
        for sub in subs:
            sub.undeclare()
        series = live.slave_series(slave_kept.payloads)
        raw = {"args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
               "ended": datetime.datetime.now().isoformat(timespec="seconds"), "machine": describe(),
               "cores": os.cpu_count(), "span": t1 - t0, "t0": t0, "load_start": load_start,
               "load_end": os.getloadavg(), "died": [c.name for c in children if c.proc.poll() is not None],
               "stats": {n: stats.get(n) for n in ("master", "slave", "netem")}, "samples": samples,
               "monitor": {k: w.as_dict() for k, w in watches.items()},
               "tracking_nrmse": live.tracking(series)["tracking_nrmse"] if "t" in series else None}
    finally:
        if session is not None:
            session.close()
        supervisor.stop_all(children)
    # Everything measured, first: a report that fails to build loses no 10-minute run (--from-raw).
    raw_path = args.raw or Path(tempfile.mkstemp(prefix="soak-", suffix=".json")[1])
    raw_path.write_text(json.dumps(raw))
    print(f"soak: measurements in {raw_path} (rebuild the report: bench/soak.py --from-raw {raw_path})")
    return _write(raw, args.out)


def _write(raw: dict[str, Any], out: Path) -> int:
    report = build_report(raw)
    print(report)
    out.write_text(report)
    print(f"soak: written {out}")
    return 0


def _rss_row(name: str, rows: list[tuple[float, float, float]], warmup: float, span: float) -> str:
    if len(rows) < 2:
        return f"| {name} | – | – | – | – |"
    a = np.asarray(rows)
    t, rss, cpu = a[:, 0], a[:, 1], a[:, 2]
    steady = t >= min(warmup, 0.5 * span)
    slope = float(np.polyfit(t[steady] / 60, rss[steady], 1)[0]) if steady.sum() >= 3 else float("nan")
    cpu_pct = 100 * (cpu[-1] - cpu[0]) / (t[-1] - t[0])
    return (f"| {name} | {rss[steady][0] if steady.any() else rss[0]:.1f} | {rss[-1]:.1f} | {slope:+.2f} | "
            f"{cpu_pct:.0f} |")


#: What each place of a loss means, by the definition of the place (``shared.transport.seqgaps.attribute``).
#: Why a loss happened and what would remove it are not in the report: docs/reliability.md says what
#: was measured about that.
MEANING = {
    "publisher": "neither the proxy nor the monitor got it: it never left the sender's session, or was lost on "
                 "every hop out of it",
    "to proxy": "the monitor got it and the proxy did not: lost on the hop to the proxy or at its subscriber",
    "proxy publisher": "the proxy got and kept it, and neither the site nor the monitor got it on the link stream",
    "to site": "the monitor got it on the link stream and the site did not: lost on the hop to the site or in "
               "its input queue",
    "monitor only": "only the monitor missed it: a loss of the observer, not of the system",
    "inconsistent": "the site got a seq the proxy never had or dropped: a log is wrong",
}


def stalls_at_losses(where: dict[str, dict[str, Any]], stats: dict[str, list[dict]], queue: int) -> list[str]:
    """Per path with losses: the sender's longest loop period in the seconds around them, against its run.

    A lost seq is found in the receiving site's stats window that listed it (the second its gap was
    seen); the sender's windows ending from 2 s before to 0.5 s after that one are "around" it.
    """
    lines = []
    for name, _direction, receiver, what in PATHS:
        w = where[name]
        lost = {s for p in PLACES if p not in ("monitor only", "proxy loss (configured)") for s in w["seqs"][p]}
        if not lost:
            continue
        sender = "master" if receiver == "slave" else "slave"
        seen_at = sorted({win["loop"]["t"] for win in stats.get(receiver, []) if "loop" in win
                          for a, b in win.get("gaps", {}).get(what, {}).get("ranges", ())
                          if any(a <= s <= b for s in lost)})
        windows = [win["loop"] for win in stats.get(sender, []) if "loop" in win and win["loop"].get("ticks")]
        windows = [lp for lp in windows if lp.get("max_ms") is not None]  # null: a window without periods
        around = [lp["max_ms"] for lp in windows if any(t - 2.0 <= lp["t"] <= t + 0.5 for t in seen_at)]
        if not around:
            continue
        median = float(np.median([lp["max_ms"] for lp in windows]))
        lines.append(f"- {name}: the {len(lost)} lost messages were seen missing in {len(seen_at)} seconds of the "
                     f"run; around them the {sender}'s longest loop period was {min(around):.1f}–{max(around):.1f} ms "
                     f"(its median over the run's {len(windows)} seconds: {median:.1f} ms), against the "
                     f"{queue} ms a real-time queue of {queue} batches holds at 1 kHz.")
    return lines


QUEUE_KEY = "transport/link/tx/queue/size/real_time"


def queue_batches(cfg: list[str]) -> int:
    """The real-time queue the run's sessions had: a ``--cfg`` for it, else the lab's default (batches;
    one express message each, so milliseconds of a 1 kHz stream)."""
    given = [c.partition(":")[2] for c in cfg if c.partition(":")[0] == QUEUE_KEY]
    return int(given[-1]) if given else LAB_DEFAULTS[QUEUE_KEY]


def loss_section(where: dict[str, dict[str, Any]], stats: dict[str, list[dict]] | None = None,
                 queue: int = LAB_DEFAULTS[QUEUE_KEY]) -> list[str]:
    """The table of where each lost message was lost, and a sentence per place that holds any."""
    lines = ["## Where the lost messages were lost (per seq, from the services' own logs)", "",
             "Each site and the proxy log the seqs that did not reach them (`gaps` and `input_seq`/`loss_seq` in "
             "their stats); the monitor logs both streams on the router. Every seq that some observer missed, "
             "within the span all of them watched, is put in one place (`shared/transport/seqgaps.py`).", "",
             "| path | messages judged | lost at the site | " + " | ".join(PLACES) + " | unlisted |",
             "|---|---|---|" + "---|" * len(PLACES) + "---|"]
    for name, w in where.items():
        lines.append(f"| {name} | {w['messages']} | {w['lost']} | "
                     + " | ".join(str(w["places"][p]) for p in PLACES) + f" | {w['unlisted']} |")
    lost = sum(w["lost"] for w in where.values())
    judged = sum(w["messages"] for w in where.values())
    lines.append("")
    if judged == 0:
        lines.append("No span was watched by every observer: nothing is judged.")
    elif lost == 0:
        lines.append(f"Nothing was lost: 0 of {judged} messages missed at the receiving sites beyond the proxy's "
                     "configured loss (criterion: 0).")
    else:
        lines.append(f"{lost} of {judged} messages ({lost / judged:.3%}) did not reach the receiving site "
                     "(criterion for nothing lost: 0). By place:")
    for place in PLACES:
        n = sum(w["places"][place] for w in where.values())
        if n and place in MEANING:
            lines.append(f"- **{place}** ({n}): {MEANING[place]}.")
    if stats is not None and lost:
        lines += ["", "When (from the services' loop stats):", *stalls_at_losses(where, stats, queue)]
    return lines + [""]


def build_report(raw: dict[str, Any]) -> str:
    """The report of one run, from its measurements (what :func:`main` keeps as JSON)."""
    args, stats, t0, span = raw["args"], raw["stats"], raw["t0"], raw["span"]
    monitor = raw["monitor"]
    loops = {n: live.loop_summary([w for w in stats.get(n, []) if w["loop"]["t"] >= t0 + 1.0], skip=0)
             for n in ("master", "slave")}
    ages = [w for w in stats.get("netem", []) if w["t"] >= t0 + 1.0]
    age = {d: live.age_summary(ages, d, skip=0) for d in ("master/state", "slave/state")}
    track = raw["tracking_nrmse"] if raw["tracking_nrmse"] is not None else float("nan")
    lines = [
        "# Soak benchmark (`bench/soak.py`)",
        "",
        f"{raw['ended']}: {span / 60:.1f} min of `{args['scenario']}` as `teleop demo` runs it "
        f"({'headless' if args['headless'] else 'with the web UI'}), netem {args['delay'] * 1e3:.0f} ms, on "
        f"{raw['machine']}.",
        f"Load average (1 min) {raw['load_start'][0]:.1f} at the start, {raw['load_end'][0]:.1f} at the end, on "
        f"{raw['cores']} cores.",
    ]
    if args["cfg"]:
        lines += ["", "Zenoh settings given to every process: " + ", ".join(f"`{c}`" for c in args["cfg"]) + "."]
    if args["note"]:
        lines += ["", f"**Note:** {args['note']}"]
    if raw["died"]:
        lines += ["", f"**Exited during the run:** {', '.join(raw['died'])}"]
    lines += ["", "## Sequence gaps (seen by a monitor session on the router)", "",
              "| stream | received | missing (gaps) | gap events | reordered/dup | undecodable |",
              "|---|---|---|---|---|---|"]
    for k, w in monitor.items():
        lines.append(f"| `{k}` | {w['received']} | {w['missing']} | {len(w['ranges'])} | {w['backwards']} | "
                     f"{w['undecodable']} |")
    lines += ["", "A gap on `master/state` or `slave/state` is lost between the service and the monitor (or "
              "at the monitor: `seq` goes up by one per executed tick, so a late tick is no gap); on the `link/` "
              "streams it adds what netem's republishing lost.", ""]
    prefix = Keys().prefix
    monitors = {d: (Log.of([monitor[f"{prefix}/{d}"]]), Log.of([monitor[f"{prefix}/link/{d}"]]))
                for d in ("master/state", "slave/state")}
    lines += loss_section(attribute_paths(stats, monitors), stats, queue_batches(args["cfg"]))
    lines += [
              "## Loops (the services' own stats, pooled over the run)", "",
              "| service | rate (Hz) | period p50 (ms) | p99 median (ms) | p99 worst (ms) | overruns |",
              "|---|---|---|---|---|---|"]
    for n, lp in loops.items():
        if lp.get("windows"):
            lines.append(f"| {n} | {lp['rate_hz']:.1f} | {lp['p50_ms']:.3f} | {lp['p99_ms']:.2f} | "
                         f"{lp['p99_worst_ms']:.1f} | {lp['overrun_rate']:.2%} |")
    lines += ["", f"Tracking NRMSE over the run (every 10th slave message): {track:.4f}; "
              f"netem age p50 master→slave {age['master/state'].get('p50_ms', float('nan')):.2f} ms, "
              f"worst p99 {age['master/state'].get('p99_ms', float('nan')):.1f} ms.", "",
              f"## Memory and CPU (sampled every {args['interval']:g} s from /proc)", "",
              "| process | RSS after warm-up (MB) | RSS at end (MB) | RSS slope (MB/min) | CPU (% of a core) |",
              "|---|---|---|---|---|"]
    lines += [_rss_row(n, rows, args["warmup"], span) for n, rows in raw["samples"].items()]
    lines += ["", f"RSS slope: a least-squares line through the samples after {args['warmup']:g} s of warm-up. "
              "Raw figures: " + json.dumps({k: {"gaps": w["missing"], "received": w["received"]}
                                           for k, w in monitor.items()}),
              ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
