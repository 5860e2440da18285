"""``teleop experiment``: one scenario, in process, on a simulated clock, reproducible by seed.

    run(scenario=load("paper-2dof-sine"))  ->  Result(series, metrics)

The loop is :func:`shared.loop.build`'s; this module only clocks it, records the messages that
crossed the channel, and writes ``metrics.json``, ``timeseries.npz`` and the figures.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from teleop_lab.shared.analysis import figures
from teleop_lab.shared.analysis.outdir import atomic_files
from teleop_lab.shared.analysis.series import Recorder, first_nonfinite
from teleop_lab.shared.analysis.summary import run_metrics, summary_line
from teleop_lab.shared.codec import encode
from teleop_lab.shared.loop import Teleop, build
from teleop_lab.shared.record.experiment_record import write_experiment_record
from teleop_lab.shared.results import Result, SimulationError, jsonable
from teleop_lab.shared.scenario import Scenario, ScenarioError, load
from teleop_lab.shared.scenario_flags import add_override_flags, out_dir_problem, overrides_from, parser

# Re-exported: what a caller of ``run`` needs, in one import.
__all__ = ["Result", "SimulationError", "jsonable", "main", "run", "run_metrics", "summary_line", "write"]


def run(*, scenario: Scenario, progress: bool = False, keep_messages: bool = False,
        recorder: Callable[[], Recorder] = Recorder) -> Result:
    """Run ``scenario`` to its end.

    Args:
        scenario: What to run.
        progress: Show a progress bar on stderr.
        keep_messages: Keep every message, encoded (``Result.messages``): about 1 kB a tick.
        recorder: Makes the recorder of the series (a subclass may keep more fields: ``teleop sweep``'s).

    Raises:
        ScenarioError: the scenario cannot be built.
        SimulationError: NaN or inf in any signal (the run stops within one chunk of it; the
            exception's ``result`` holds the series up to there).
    """
    loop = build(scenario)
    dt, steps = scenario.dt, int(round(scenario.duration / scenario.dt))
    rec = recorder()
    messages: list[tuple[bytes, bytes, bytes]] | None = [] if keep_messages else None
    ticks = tqdm(range(steps), desc=scenario.name, unit="step", unit_scale=True, disable=not progress,
                 mininterval=0.5, file=sys.stderr)
    wall0 = time.perf_counter()
    # Divergence is detected and reported below, with its step and signal; numpy's own overflow
    # warnings would only bury that message.
    try:
        with np.errstate(all="ignore"):
            _loop(loop, ticks, rec, dt, messages)
            series = rec.arrays()
            if bad := first_nonfinite({k: v[-(steps % Recorder.CHUNK or Recorder.CHUNK):] for k, v in series.items()}):
                _raise_nonfinite(bad, steps - (steps % Recorder.CHUNK or Recorder.CHUNK), dt)
    except SimulationError as exc:
        exc.result = Result(scenario, rec.arrays(), {}, messages, str(exc))
        raise
    wall = time.perf_counter() - wall0
    return Result(scenario, series, run_metrics(scenario, series, scenario.duration / wall), messages)


def _loop(loop: Teleop, ticks: Iterable[int], rec: Recorder, dt: float,
          messages: list[tuple[bytes, bytes, bytes]] | None) -> None:
    for k in ticks:
        t = k * dt
        m_msg, s_msg, truth = loop.step(t)
        rec.add(t, m_msg, s_msg, truth)
        if messages is not None:
            messages.append((encode(m_msg), encode(s_msg), encode(truth)))
        if (k + 1) % Recorder.CHUNK == 0 and (bad := first_nonfinite(rec.last_chunk())):
            _raise_nonfinite(bad, k + 1 - Recorder.CHUNK, dt)


def _raise_nonfinite(bad: tuple[str, int], offset: int, dt: float) -> None:
    name, i = bad
    step = offset + i
    raise SimulationError(f"non-finite value in {name} at step {step} (t = {step * dt:.3f} s)")


def write(result: Result, out: Path) -> list[Path]:
    """Write the run's outputs into ``out``, each file complete or not at all."""
    with atomic_files(out) as (tmp, written):
        (tmp / "metrics.json").write_text(json.dumps(jsonable(result.metrics), indent=2) + "\n")
        np.savez_compressed(tmp / "timeseries.npz", **result.series)
        (tmp / "scenario.json").write_text(json.dumps(asdict(result.scenario), indent=2) + "\n")
        drawn = figures.paper_figures(result.series, title=result.scenario.name,
                                      delay_s=result.scenario.channel.forward, dt=result.scenario.dt, out=tmp)
        (tmp / "figures.json").write_text(json.dumps(drawn, indent=2) + "\n")
        # The run as an MCAP record (docs/records.md), moved in with the rest.
        write_experiment_record(result, tmp / "record.mcap")
    return written


def main(argv: list[str] | None = None) -> int:
    ap = parser("teleop experiment", "Run a scenario in process, on a simulated clock.")
    add_override_flags(ap)
    ap.add_argument("--out", required=True, type=Path, help="folder for metrics.json, timeseries.npz, figures")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    if problem := out_dir_problem(args.out):
        print(f"error: --out {args.out}: {problem}", file=sys.stderr)
        return 2
    try:
        scenario = load(args.scenario, overrides_from(args))
        result = run(scenario=scenario, progress=not args.no_progress and sys.stderr.isatty(), keep_messages=True)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SimulationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    try:
        write(result, args.out)
    except OSError as exc:  # the folder could not be made after all (the check above cannot see all)
        print(f"error: --out {args.out}: cannot write ({exc.strerror or exc}); nothing written", file=sys.stderr)
        return 2
    print(summary_line(scenario.name, result.metrics))
    print(f"wrote {args.out}/metrics.json, timeseries.npz and figures (positions.png, velocities.png, ...)")
    return 0
