"""``teleop sweep``'s throughput and Dask's cost per case: 1 and 2 workers, local process pool against Dask.

    .venv/bin/python bench/sweep_scale.py [--seeds 2] [--repeats 5] [--out docs/benchmarks.md]

One grid of 5 s cases (``paper-1dof``; ismc, pd and wave at T = 0.5 s; its references at T = 0
included) runs on: this process (no dispatch), a spawn pool of 1 and 2 processes, and a Dask
``LocalCluster`` of 1 and 2 single-threaded worker processes. Each backend first runs one case per
worker, untimed (the workers' imports and compiled-code loads), then the grid ``--repeats`` times,
the backends taking turns round after round (a change of the machine's other load falls on all
alike). All backends are open at once, so the idle ones' processes take a little from the one
being timed.

Two measures, because on a shared host the second is blurred by what else runs there:

- **Dispatch cost per case**, per case: the seconds from its submission to its row in the client,
  minus the seconds its function ran on the worker (:class:`teleop_lab.shared.dispatch.Outcome`).
  What the backend adds to every case (serialising, scheduling, moving the result), whatever the
  host's speed; given as the median over every case of every round and as a share of the median
  case's run time. The issue's aim: ≤ 10 % for Dask.
- **Wall time** of the grid per round (shortest, median, longest), runs/s from the shortest, and
  the case's run time on the worker (median per round): whether a Dask worker runs a case slower
  than a pool process (its event loop shares the process). A difference is stated only where the
  rounds' ranges do not overlap; else "not resolved".

The rows must be the same on every backend (``sweep.csv`` byte for byte); the run says whether
they were. The tables go into ``docs/benchmarks.md`` as its section ``Sweep scaling``, with the
machine (:func:`bench.machine.describe`) and the load average at the start and the end.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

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


@dataclass
class Measured:
    """One backend's rounds: wall time per round, per case (run on the worker, submission to row),
    and whether every round's sweep.csv was the same (and which it was)."""

    walls: list[float] = field(default_factory=list)
    run_s: list[list[float]] = field(default_factory=list)  # per round, per case
    dispatch_s: list[float] = field(default_factory=list)  # every case of every round
    csvs: set[bytes] = field(default_factory=set)


def timed(backends: dict[tuple[str, int], dispatch.Backend], grid: sweep.Grid, repeats: int
          ) -> dict[tuple[str, int], Measured]:
    """Every backend's ``repeats`` rounds of ``grid``, taken in turns after one untimed case per worker."""
    for (_, workers), backend in backends.items():  # untimed: one case per worker
        warm = sweep.make_grid(["paper-1dof"], ["wave"], [], list(range(100, 100 + workers)), DURATION)
        sweep.run_sweep(warm, backend, progress=False)
    out = {k: Measured() for k in backends}
    bar = tqdm(total=repeats * len(backends), desc="rounds", unit="grid", file=sys.stderr)
    for _ in range(repeats):
        for key, backend in backends.items():
            t0 = time.perf_counter()
            res = sweep.run_sweep(grid, backend, progress=False)
            m = out[key]
            m.walls.append(time.perf_counter() - t0)
            if res.failed:
                raise SystemExit(f"bench: {len(res.failed)} cases failed: {res.retried}")
            m.csvs.add(_csv(res.rows))
            m.run_s.append([run for run, _ in res.timing.values()])
            m.dispatch_s += [total - run for run, total in res.timing.values()]
            bar.update()
    bar.close()
    return out


def _span(values: list[float]) -> str:
    return f"{min(values):.2f} / {statistics.median(values):.2f} / {max(values):.2f}"


def _apart(a: list[float], b: list[float]) -> bool:
    return max(a) < min(b) or max(b) < min(a)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2, help="seeds per controller (default: %(default)s)")
    ap.add_argument("--repeats", type=int, default=5,
                    help="rounds per backend, taken in turns (default: %(default)s)")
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
    reference = next(iter(measured[("this process", 1)].csvs))
    order = sorted(measured, key=lambda k: (k[0] != "this process", k[0] != "process pool", k[1]))
    load1 = os.getloadavg()[0]
    lines = [SECTION, "",
             f"Machine: `{describe()}`. Load average (1 min) {load0:.1f} at the start, {load1:.1f} at the end; the "
             f"run took {time.perf_counter() - start:.0f} s. Grid: `paper-1dof`, {', '.join(CONTROLLERS)} at "
             f"T = {DELAY:g} s and their T = 0 references, {args.seeds} seeds: {n} cases of {DURATION:g} s "
             f"simulated each, {args.repeats} rounds per backend taken in turns (all backends open at once), after "
             "one untimed case per worker (imports, compiled-code loads).", "",
             "Dispatch cost per case: seconds from a case's submission to its row in the client minus the seconds "
             f"it ran on its worker, over the {args.repeats} × {n} cases; its share: the median cost over the "
             "backend's median case run time. Aim (issue 17): ≤ 10 % for Dask.", "",
             "| backend | workers | dispatch cost per case, median (s) | 90th percentile (s) "
             "| case run time, median (s) "
             "| cost / case's time | aim ≤ 10 % |",
             "|---|---|---|---|---|---|---|"]
    share: dict[tuple[str, int], float] = {}
    for key in order:
        m = measured[key]
        cost = statistics.median(m.dispatch_s)
        p90 = statistics.quantiles(m.dispatch_s, n=10)[-1]
        run = statistics.median([r for rnd in m.run_s for r in rnd])
        share[key] = cost / run
        aim = ("met" if share[key] <= 0.10 else "**not met**") if key[0].startswith("Dask") else "–"
        lines.append(f"| {key[0]} | {key[1]} | {cost:.4f} | {p90:.4f} | {run:.3f} | {share[key]:.1%} | {aim} |")
    lines += ["", "Wall time of the grid per round and a case's run time on its worker (each round's median), "
              "shortest / median / longest over the rounds; runs/s from the shortest round.", "",
              "| backend | workers | wall (s) | runs/s | case run time on the worker (s) "
              "| sweep.csv as this process's, every round |",
              "|---|---|---|---|---|---|"]
    for key in order:
        m = measured[key]
        same = len(m.csvs) == 1 and next(iter(m.csvs)) == reference
        per_round = [statistics.median(r) for r in m.run_s]
        lines.append(f"| {key[0]} | {key[1]} | {_span(m.walls)} | {n / min(m.walls):.3f} | {_span(per_round)} | "
                     f"{'identical' if same else '**differs**'} |")
    verdicts = []
    for w in (1, 2):
        pool, dask = measured[("process pool", w)], measured[("Dask LocalCluster", w)]
        ratio = min(dask.walls) / min(pool.walls)
        pr = [statistics.median(r) for r in pool.run_s]
        dr = [statistics.median(r) for r in dask.run_s]
        wall_verdict = (("Dask slower" if min(dask.walls) > max(pool.walls) else "Dask faster")
                        if _apart(dask.walls, pool.walls) else "not resolved (the rounds' ranges overlap)")
        run_verdict = (("slower on Dask's worker" if min(dr) > max(pr) else "faster on Dask's worker")
                       if _apart(dr, pr) else "not resolved (the rounds' ranges overlap)")
        verdicts.append(f"- {w} worker{'s' if w > 1 else ''}: Dask's shortest wall time is {ratio:.3f}× the pool's; "
                        f"wall times: {wall_verdict}. A case's run time on the worker: {run_verdict}. Dask's "
                        f"dispatch cost per case is {share[('Dask LocalCluster', w)]:.1%} of a case's time "
                        f"({'within' if share[('Dask LocalCluster', w)] <= 0.10 else 'above'} the 10 % aim).")
    lines += ["", *verdicts, ""]
    section = "\n".join(lines)
    text = args.out.read_text() if args.out.exists() else ""
    pattern = re.compile(re.escape(SECTION) + r".*?(?=^## |\Z)", re.S | re.M)
    text = pattern.sub(lambda _: section + "\n", text) if pattern.search(text) else text.rstrip() + "\n\n" + section
    args.out.write_text(text.rstrip() + "\n")
    print(section)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
