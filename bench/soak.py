"""Soak benchmark (a script, not a CI test): the full demo for ``--minutes``, watched from outside.

Starts router, netem, slave, master (and the web UI unless ``--headless``) exactly as ``teleop demo``
does (its own ``start``/``stop_all``), then every ``--interval`` seconds samples each process's RSS and
CPU time from ``/proc``, while a monitor session counts sequence gaps on the four control streams
(header only: a few µs per message) and keeps every 10th slave message for the tracking figure. At
the end it prints a table and writes ``docs/soak.md`` (``--out``), naming the machine.

    .venv/bin/python bench/soak.py                 # 10 minutes
    .venv/bin/python bench/soak.py --minutes 2 --headless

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
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.machine import describe  # noqa: E402
from teleop_lab.shared.cli import demo, supervisor  # noqa: E402
from teleop_lab.shared.codec import DecodeError, peek_header  # noqa: E402
from teleop_lab.shared.transport import live_metrics as live  # noqa: E402
from teleop_lab.shared.transport.keys import Keys  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")
PAGE_KB = os.sysconf("SC_PAGE_SIZE") / 1024


@dataclass
class SeqWatch:
    """Gaps and reorders of one stream, from the header's ``seq`` (a Zenoh callback, thread-safe
    enough: one callback thread per subscriber)."""

    received: int = 0
    gaps: int = 0  # messages missing between two received ones
    gap_events: int = 0
    reordered: int = 0  # seq not above the previous one (duplicates included)
    undecodable: int = 0
    last: int | None = None

    def __call__(self, sample) -> None:  # noqa: ANN001 - zenoh.Sample
        try:
            seq = peek_header(sample.payload.to_bytes()).seq
        except DecodeError:
            self.undecodable += 1
            return
        self.received += 1
        if self.last is not None:
            if seq > self.last + 1:
                self.gaps += seq - self.last - 1
                self.gap_events += 1
            elif seq <= self.last:
                self.reordered += 1
        self.last = seq if self.last is None or seq > self.last else self.last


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
    ap.add_argument("--note", default="", help="a line added to the report (e.g. how loaded the machine was)")
    args = ap.parse_args(argv)

    port = demo.pick_port(args.port or 7447)
    endpoint = f"tcp/127.0.0.1:{port}"
    keys = Keys()
    stop = threading.Event()
    children: list[supervisor.Child] = []
    session = None
    load_start = os.getloadavg()
    try:
        children.append(supervisor.spawn("router", ["--listen", endpoint]))
        conn = ["-e", endpoint]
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
            w.received = w.gaps = w.gap_events = w.reordered = w.undecodable = 0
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
        load_end = os.getloadavg()
        report = build_report(args, t1 - t0, watches, samples, stats, slave_kept, t0, load_start, load_end,
                              [c.name for c in children if c.proc.poll() is not None])
    finally:
        if session is not None:
            session.close()
        supervisor.stop_all(children)
    print(report)
    args.out.write_text(report)
    print(f"soak: written {args.out}")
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


def build_report(args: argparse.Namespace, span: float, watches: dict[str, SeqWatch],
                 samples: dict[str, list], stats: live.StatsRecorder, kept: Decimated, t0: float,
                 load_start: tuple, load_end: tuple, died: list[str]) -> str:
    loops = {n: live.loop_summary([w for w in stats.get(n) if w["loop"]["t"] >= t0 + 1.0], skip=0)
             for n in ("master", "slave")}
    series = live.slave_series(kept.payloads)
    track = live.tracking(series) if "t" in series else {"tracking_nrmse": float("nan")}
    ages = [w for w in stats.get("netem") if w["t"] >= t0 + 1.0]
    age = {d: live.age_summary(ages, d, skip=0) for d in ("master/state", "slave/state")}
    lines = [
        "# Soak benchmark (`bench/soak.py`)",
        "",
        f"{datetime.datetime.now().isoformat(timespec='seconds')}: {span / 60:.1f} min of `{args.scenario}` as "
        f"`teleop demo` runs it ({'headless' if args.headless else 'with the web UI'}), netem "
        f"{args.delay * 1e3:.0f} ms, on {describe()}.",
        f"Load average (1 min) {load_start[0]:.1f} at the start, {load_end[0]:.1f} at the end, on "
        f"{os.cpu_count()} cores.",
    ]
    if args.note:
        lines += ["", f"**Note:** {args.note}"]
    if died:
        lines += ["", f"**Exited during the run:** {', '.join(died)}"]
    lines += ["", "## Sequence gaps (seen by a monitor session on the router)", "",
              "| stream | received | missing (gaps) | gap events | reordered/dup | undecodable |",
              "|---|---|---|---|---|---|"]
    for k, w in watches.items():
        lines.append(f"| `{k}` | {w.received} | {w.gaps} | {w.gap_events} | {w.reordered} | {w.undecodable} |")
    lines += ["", "A gap on `master/state` or `slave/state` is lost between the service and the monitor (or "
              "at the monitor: `seq` goes up by one per executed tick, so a late tick is no gap); on the `link/` "
              "streams it adds what netem's republishing lost.", "",
              "## Loops (the services' own stats, pooled over the run)", "",
              "| service | rate (Hz) | period p50 (ms) | p99 median (ms) | p99 worst (ms) | overruns |",
              "|---|---|---|---|---|---|"]
    for n, lp in loops.items():
        if lp.get("windows"):
            lines.append(f"| {n} | {lp['rate_hz']:.1f} | {lp['p50_ms']:.3f} | {lp['p99_ms']:.2f} | "
                         f"{lp['p99_worst_ms']:.1f} | {lp['overrun_rate']:.2%} |")
    lines += ["", f"Tracking NRMSE over the run (every 10th slave message): {track['tracking_nrmse']:.4f}; "
              f"netem age p50 master→slave {age['master/state'].get('p50_ms', float('nan')):.2f} ms, "
              f"worst p99 {age['master/state'].get('p99_ms', float('nan')):.1f} ms.", "",
              f"## Memory and CPU (sampled every {args.interval:g} s from /proc)", "",
              "| process | RSS after warm-up (MB) | RSS at end (MB) | RSS slope (MB/min) | CPU (% of a core) |",
              "|---|---|---|---|---|"]
    lines += [_rss_row(n, rows, args.warmup, span) for n, rows in samples.items()]
    lines += ["", f"RSS slope: a least-squares line through the samples after {args.warmup:g} s of warm-up. "
              "Raw figures: " + json.dumps({k: {"gaps": w.gaps, "received": w.received} for k, w in watches.items()}),
              ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
