"""``teleop sweep``'s throughput: runs/s on 1 and 2 workers, local process pool against Dask.

    .venv/bin/python bench/sweep_scale.py [--seeds 2] [--out docs/benchmarks.md]

One grid of 5 s cases (``paper-1dof``; ismc, pd and wave at T = 0.5 s; its references at T = 0
included) runs on: this process (no dispatch), a spawn pool of 1 and 2
processes, and a Dask ``LocalCluster`` of 1 and 2 single-threaded worker processes. Each backend
first runs one case per worker, untimed (the workers' imports and compiled-code loads), then the
grid ``--repeats`` times, each timed from its first submission to its last row; the backends take
turns, round after round, and each one's shortest run is kept (other load on the machine only ever
adds time, and a change of it falls on all alike). All backends are open at once, so the idle ones'
processes (Dask's scheduler and nannies) take a little from the one being timed. Per backend:

- runs/s: cases / wall time;
- time per case per worker: workers × wall time / cases, what one case costs a worker there;
- overhead per case: that minus the case's own time (the 1-process pool's time per case: a
  process that does nothing else), and as a ratio of it.

The rows must be the same on every backend (``sweep.csv`` byte for byte); the run says whether
they were. The table goes into ``docs/benchmarks.md`` as its section ``Sweep scaling``, with the
machine (:func:`bench.machine.describe`) and the load average at the start and the end: the
machine's other work shares its 2 cores with the workers.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.machine import describe  # noqa: E402
from teleop_lab.shared import dispatch, sweep  # noqa: E402
from teleop_lab.shared.loop import warm_up  # noqa: E402

SECTION = "## Sweep scaling (`bench/sweep_scale.py`)"
CONTROLLERS = ["ismc", "pd", "wave"]
DELAY = 0.5
DURATION = 5.0  # simulated seconds per case


def _csv(rows: list[dict[str, object]]) -> bytes:
    with tempfile.TemporaryDirectory() as tmp:
        sweep.write_csv(rows, Path(tmp) / "sweep.csv")
        return (Path(tmp) / "sweep.csv").read_bytes()


def timed(backends: dict[tuple[str, int], dispatch.Backend], grid: sweep.Grid,
          repeats: int) -> dict[tuple[str, int], tuple[float, bool, bytes]]:
    """Per backend: the shortest of its ``repeats`` wall times of ``grid``, whether every repeat gave
    the same sweep.csv, and that file. The backends take turns, round after round, so that a change
    of the machine's other load falls on all of them alike."""
    for (_, workers), backend in backends.items():  # untimed: one case per worker
        warm = sweep.make_grid(["paper-1dof"], ["wave"], [], list(range(100, 100 + workers)), DURATION)
        sweep.run_sweep(warm, backend, progress=False)
    walls: dict[tuple[str, int], list[float]] = {k: [] for k in backends}
    csvs: dict[tuple[str, int], set[bytes]] = {k: set() for k in backends}
    for r in range(repeats):
        for key, backend in backends.items():
            t0 = time.perf_counter()
            res = sweep.run_sweep(grid, backend, progress=False)
            walls[key].append(time.perf_counter() - t0)
            if res.failed:
                raise SystemExit(f"bench: {len(res.failed)} cases failed: {res.retried}")
            csvs[key].add(_csv(res.rows))
            print(f"round {r}: {key[0]} x{key[1]}: {walls[key][-1]:.1f} s", file=sys.stderr)
    return {k: (min(walls[k]), len(csvs[k]) == 1, next(iter(csvs[k]))) for k in backends}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2, help="seeds per controller (default: %(default)s)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed runs per backend, the shortest kept: the machine's other load only adds time "
                         "(default: %(default)s)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks.md",
                    help="markdown file whose section 'Sweep scaling' is (re)written (default: %(default)s)")
    args = ap.parse_args()
    warm_up()
    load0 = os.getloadavg()[0]
    start = time.perf_counter()
    grid = sweep.make_grid(["paper-1dof"], CONTROLLERS, [DELAY], list(range(args.seeds)), DURATION)
    n = grid.size
    print(f"{n} cases of {DURATION:g} s", file=sys.stderr)
    backends: dict[tuple[str, int], dispatch.Backend] = {("this process", 1): dispatch.InlineBackend()}
    try:
        for workers in (1, 2):
            backends[("process pool", workers)] = dispatch.PoolBackend(workers)
            backends[("Dask LocalCluster", workers)] = dispatch.DaskBackend("local", workers)
        measured = timed(backends, grid, args.repeats)
    finally:
        for backend in backends.values():
            backend.close()
    reference = measured[("this process", 1)][2]
    # A case's own time: in a process that does nothing else. Not this process's: it also runs the
    # open Dask clients' event-loop threads, which take their share of its GIL.
    case_s = measured[("process pool", 1)][0] / n
    results = [(label, workers, wall, stable and csv == reference)
               for (label, workers), (wall, stable, csv) in sorted(measured.items(), key=lambda kv: (
                   kv[0][0] != "this process", kv[0][0] != "process pool", kv[0][1]))]
    load1 = os.getloadavg()[0]
    lines = [SECTION, "",
             f"Machine: `{describe()}`. Load average (1 min) {load0:.1f} at the start, {load1:.1f} at the end; the "
             f"run took {time.perf_counter() - start:.0f} s. Grid: `paper-1dof`, {', '.join(CONTROLLERS)} at "
             f"T = {DELAY:g} s and their T = 0 references, {args.seeds} seeds: {n} cases of {DURATION:g} s "
             f"simulated each. Wall time from the first submission to the last row, the shortest of {args.repeats} "
             "runs taken in turns by the backends (all open at once), after one untimed case per worker "
             "(imports, compiled-code loads). A case's own time: the 1-process pool's wall time / cases (a "
             "process that does nothing else; this process also runs the open Dask clients' threads). "
             "Overhead per case: workers × wall time / cases − the case's own time.", "",
             "| backend | workers | wall (s) | runs/s | time per case per worker (s) | overhead per case (s) "
             "| overhead / case's time | sweep.csv as this process's, every repeat |",
             "|---|---|---|---|---|---|---|---|"]
    for label, workers, wall, same in results:
        per = workers * wall / n
        over = per - case_s
        lines.append(f"| {label} | {workers} | {wall:.1f} | {n / wall:.3f} | {per:.3f} | "
                     f"{over:+.3f} | {over / case_s:+.1%} | {'identical' if same else '**differs**'} |")
    wall = {(label, workers): w for label, workers, w, _ in results}
    ratios = ", ".join(f"{w} worker{'s' if w > 1 else ''}: "
                       f"{wall[('Dask LocalCluster', w)] / wall[('process pool', w)]:.3f}×" for w in (1, 2))
    lines += ["", f"Dask's wall time against the pool's on as many workers: {ratios}. With 2 workers on 2 cores the "
              "machine's other processes (the client, the scheduler, anything else running) take from the workers' "
              "share, so the 2-worker rows measure the machine as much as the dispatch.", ""]
    section = "\n".join(lines)
    text = args.out.read_text() if args.out.exists() else ""
    pattern = re.compile(re.escape(SECTION) + r".*?(?=^## |\Z)", re.S | re.M)
    text = pattern.sub(lambda _: section + "\n", text) if pattern.search(text) else text.rstrip() + "\n\n" + section
    args.out.write_text(text.rstrip() + "\n")
    print(section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
