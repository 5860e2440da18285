"""``teleop sweep``: controllers × delays × seeds, in parallel, into a CSV and plots against delay.

    teleop sweep --delays 0 0.1 0.5 2 --controllers ismc pd wave tdpa --seeds 0 1 --out runs/sweep

Every run is the in-process loop of :func:`shared.loop.build` on the same scenario with only
``controller``, ``channel.delay`` and ``seed`` changed; each ``(controller, seed)`` also runs at
``T = 0``, the delay-free reference its delayed runs are judged against
(:func:`shared.analysis.metrics.reference_error`). Metrics per run (``sweep.csv``, one row each):
position RMSE/NRMSE against the reference, the tracking error against the delayed master, maximum
error, force tracking error, position drift, and the channel energy a passivity observer measures
(:func:`shared.analysis.metrics.channel_energy`). Each run also leaves
``runs/<controller>_T<delay>_seed<seed>/record.mcap`` (the same record ``teleop experiment``
writes, :mod:`shared.record.experiment_record`, so ``teleop report`` judges it by the same code)
and that run's ``metrics.json``. Plots (``tracking.png``, ``force.png``,
``energy.png``): one line per controller against delay, the Llewellyn ``T_max`` of the ismc gains
(eq. 39) marked when an ismc law ran and the P+d condition's ``T̄`` when pd did.

The grid runs on a spawn-safe :mod:`multiprocessing` pool (``--jobs``, default: the machine's
cores); rows are sorted, and no wall-clock figure enters the CSV, so a seeded grid gives the same
file every time.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing as mp
import os
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from teleop_lab.shared import experiment
from teleop_lab.shared.analysis import metrics as M
from teleop_lab.shared.analysis import stability
from teleop_lab.shared.analysis.series import Recorder
from teleop_lab.shared.blocks import pd_controller
from teleop_lab.shared.factory import CONTROLLERS, base_dir, force_scale, make_robot, matrix, pd_params
from teleop_lab.shared.loop import warm_up
from teleop_lab.shared.record.experiment_record import write_experiment_record
from teleop_lab.shared.results import Result, SimulationError, jsonable
from teleop_lab.shared.scenario import Scenario, ScenarioError, load

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# The comparison needs a few fields beyond the experiment's series (shared.analysis.series).
EXTRA_MASTER = {"tau_port_m": "tau_port", "f_fb": "f_fb", "e_in_m": "e_in", "e_out_m": "e_out"}
EXTRA_SLAVE = {"tau_port_s": "tau_port", "e_in_s": "e_in", "e_out_s": "e_out"}

COLUMNS = ["scenario", "controller", "delay_s", "seed", "stable", "ref_nrmse", "ref_rmse", "ref_max_error",
           "tracking_nrmse", "tracking_nrmse_free", "tracking_rmse", "tracking_max_error", "force_rmse",
           "force_nrmse", "drift",
           "energy_final", "energy_min", "max_torque_slave", "slave_velocity_max", "error"]

COLORS = {"ismc": "tab:red", "ismc-fd": "tab:orange", "pd": "tab:blue", "wave": "tab:green", "tdpa": "tab:purple"}


class CompareRecorder(Recorder):
    """The experiment's recorder plus the port torques, reflected force and TDPA energies."""

    def _flush(self) -> None:
        ms, ss = self._m, self._s
        super()._flush()
        if not ms:
            return
        chunk = self._chunks[-1]
        n = len(ms[0].q)
        for name, attr in EXTRA_MASTER.items():
            chunk[name] = _stack(ms, attr, n if name != "f_fb" else len(ms[0].f_h))
        for name, attr in EXTRA_SLAVE.items():
            chunk[name] = _stack(ss, attr, n)


def _stack(msgs: Sequence, attr: str, width: int) -> np.ndarray:
    # A law that does not fill a field (e.g. energies outside tdpa) leaves it empty: zeros then.
    rows = [getattr(m, attr) for m in msgs]
    if not len(rows[0]):
        return np.zeros((len(rows), width))
    return np.array(rows, dtype=float)


def run_case(scenario: Scenario, reference: dict[str, np.ndarray] | None = None) -> Result:
    """Run ``scenario`` by ``teleop experiment``'s own :func:`shared.experiment.run`, keeping the
    comparison's extra fields, and add the comparison metrics.

    A run that diverges is not an exception here: it comes back with ``error`` set and the
    series up to the first chunk that held a non-finite value.
    """
    try:
        res = experiment.run(scenario=scenario, recorder=CompareRecorder)
    except SimulationError as exc:
        assert exc.result is not None
        res = exc.result
    # No wall-clock figure in a sweep's outputs: a seeded grid gives the same files every time.
    res.metrics.pop("realtime_factor", None)
    res.metrics = {"delay_s": scenario.channel.delay, "controller": scenario.controller, **res.metrics}
    if not res.error:
        n, m = res.series["q_m"].shape[1], res.series["f_h"].shape[1]
        K_p = matrix(scenario.slave.K_p, n, "slave.K_p")
        # A delay-free run is its own reference (its reference errors are 0 by definition).
        ref = res.series if reference is None and scenario.channel.delay == 0 else reference
        with np.errstate(all="ignore"):
            res.metrics |= M.compare(res.series, ref, K_p=K_p, kappa=force_scale(scenario, m),
                                     delay_s=scenario.channel.delay, dt=scenario.dt)
    return res


# --- the grid ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    scenario: str
    controller: str
    delay: float
    seed: int
    duration: float | None
    record_dir: str | None = None  # where each run's record.mcap and metrics.json go (None: nowhere)

    @property
    def name(self) -> str:
        """The run's folder name under ``runs/``."""
        return f"{self.controller}_T{self.delay:g}_seed{self.seed}"


def _scenario_of(task: Task) -> Scenario:
    over: dict[str, object] = {"controller": task.controller, "channel.delay": task.delay, "seed": task.seed}
    if task.duration is not None:
        over["duration"] = task.duration
    return load(task.scenario, over)


def _row(task: Task, res: Result) -> dict[str, object]:
    m = res.metrics
    v_lim = float(np.min(res.scenario.slave.velocity_limit))
    stable = not res.error and float(m.get("slave_velocity_max", math.inf)) < v_lim
    row: dict[str, object] = {"scenario": task.scenario, "controller": task.controller, "delay_s": task.delay,
                              "seed": task.seed, "stable": stable, "error": res.error}
    for key in COLUMNS:
        if key not in row:
            v = m.get(key, float("nan"))
            row[key] = float(v) if isinstance(v, int | float | np.floating) else float("nan")
    return row


def write_run(res: Result, folder: Path) -> Path:
    """The run's ``record.mcap`` (as ``teleop experiment`` writes it) and ``metrics.json`` in ``folder``.

    A diverged run is recorded too, up to where it stopped: its record is where to look why.
    """
    folder.mkdir(parents=True, exist_ok=True)
    # Written under a temporary name and moved: a record.mcap that exists is complete.
    tmp = folder / f".record.mcap.partial-{os.getpid()}"
    write_experiment_record(res, tmp)
    os.replace(tmp, folder / "record.mcap")
    (folder / "metrics.json").write_text(json.dumps(jsonable({**res.metrics, "error": res.error}), indent=2) + "\n")
    return folder / "record.mcap"


def _finish(task: Task, res: Result) -> None:
    if task.record_dir is not None:
        write_run(res, Path(task.record_dir) / task.name)


def _work_reference(task: Task) -> tuple[Task, dict[str, object], dict[str, np.ndarray] | None]:
    res = run_case(_scenario_of(task))
    _finish(task, res)
    return task, _row(task, res), None if res.error else {"q_s": res.series["q_s"], "t": res.series["t"]}


def _work_delayed(args: tuple[Task, dict[str, np.ndarray] | None]) -> tuple[Task, dict[str, object], None]:
    task, ref = args
    res = run_case(_scenario_of(task), ref)
    _finish(task, res)
    return task, _row(task, res), None


def run_grid(scenario: str, controllers: Sequence[str], delays: Sequence[float], seeds: Sequence[int],
             duration: float | None = None, jobs: int | None = None, progress: bool = True,
             record_dir: Path | None = None) -> list[dict[str, object]]:
    """All rows of the grid (the ``T = 0`` reference runs included), sorted.

    With ``record_dir``, each run's ``record.mcap`` and ``metrics.json`` go to
    ``record_dir/<controller>_T<delay>_seed<seed>/``, written by the worker that ran it.
    """
    rd = None if record_dir is None else str(record_dir)
    refs = [Task(scenario, c, 0.0, s, duration, rd) for c in controllers for s in seeds]
    delayed = [Task(scenario, c, float(d), s, duration, rd) for c in controllers for s in seeds for d in delays
               if d > 0]
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(refs) + len(delayed)))
    rows: list[dict[str, object]] = []
    bar = tqdm(total=len(refs) + len(delayed), desc="sweep", unit="run", disable=not progress, file=sys.stderr)
    ref_series: dict[tuple[str, int], dict[str, np.ndarray] | None] = {}

    def collect(results: Iterable) -> None:
        for task, row, series in results:
            rows.append(row)
            if task.delay == 0.0:
                ref_series[(task.controller, task.seed)] = series
            bar.update()

    if jobs == 1:
        collect(map(_work_reference, refs))
        collect(map(_work_delayed, [(t, ref_series[(t.controller, t.seed)]) for t in delayed]))
    else:
        # Compiled (or loaded) here once, before the workers start: on a machine's first run each
        # spawned worker would otherwise compile the site steps on its own, about 90 s apiece.
        seconds, compiled = warm_up()
        if compiled:
            print(f"compiled the site steps in {seconds:.0f} s (cached for the next run)", file=sys.stderr)
        # spawn: no fork of a process that has numba and pinocchio loaded; workers re-import.
        with mp.get_context("spawn").Pool(jobs) as pool:
            collect(pool.imap_unordered(_work_reference, refs))
            collect(pool.imap_unordered(_work_delayed, [(t, ref_series[(t.controller, t.seed)]) for t in delayed]))
    bar.close()
    rows.sort(key=lambda r: (str(r["controller"]), float(r["delay_s"]), int(r["seed"])))  # type: ignore[arg-type]
    return rows


def write_csv(rows: list[dict[str, object]], path: Path) -> None:
    """Rows with fixed columns; floats to 9 significant digits so reruns compare byte for byte."""
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in r.items()})


def limits(scenario: str) -> dict[str, float]:
    """The two certified delays the plots mark: Llewellyn's (eq. 39, ismc gains) and P+d's."""
    sc = load(scenario)
    n = len(stability.gains_of(sc))
    llew = stability.report_dict(sc)["t_max_s"]
    return {"llewellyn_t_max_s": math.inf if llew is None else float(llew),
            "llewellyn_band_hz": sc.llewellyn_band_hz,
            "pd_t_max_s": pd_controller.t_max(pd_params(sc, n))}


def plot(rows: list[dict[str, object]], out: Path, marks: dict[str, float], title: str,
         keep: dict[str, Figure] | None = None) -> dict[str, list[str]]:
    """``tracking.png``, ``force.png``, ``energy.png``: mean over seeds per controller against delay
    (bars: min to max); unstable runs are drawn as crosses at the top of the panel, a stable run
    without the value (shorter than its settling time) draws nothing.

    Marks only what ran: Llewellyn's ``T_max`` (the ismc gains) when ismc or ismc-fd is in the
    rows, the P+d condition's ``T̄`` when pd is. ``keep``: the Figures, left open, by file name.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from teleop_lab.shared.analysis.figures import legend_outside, save

    panels = {"tracking.png": [("ref_nrmse", "position NRMSE vs\ndelay-free run (dimensionless)"),
                               ("tracking_nrmse_free", "NRMSE vs delayed master,\nfree motion (dimensionless)"),
                               ("drift", "position drift (rad)")],
              "force.png": [("force_rmse", f"force error RMS ({force_unit_of(rows)})")],
              "energy.png": [("energy_min", "min channel energy (J)"), ("energy_final", "final channel energy (J)")]}
    drawn: dict[str, list[str]] = {}
    controllers = sorted({str(r["controller"]) for r in rows})
    shown = [(marks["llewellyn_t_max_s"], "--", "Llewellyn $T_{max}$ (ismc, eq. 39)",
              bool({"ismc", "ismc-fd"} & set(controllers))),
             (marks["pd_t_max_s"], ":", "P+d condition $\\bar T$", "pd" in controllers)]
    for png, metrics_ in panels.items():
        fig, axes = plt.subplots(len(metrics_), 1, figsize=(9, 2.6 * len(metrics_) + 0.6), squeeze=False,
                                 sharex=True)
        for ax, (key, label) in zip(axes[:, 0], metrics_, strict=True):
            finite = 0
            for c in controllers:
                pts: dict[float, list[float]] = {}
                bad: set[float] = set()
                for r in rows:
                    if r["controller"] != c:
                        continue
                    d, v = float(r["delay_s"]), float(r[key])  # type: ignore[arg-type]
                    if not r["stable"]:
                        bad.add(d)
                    elif math.isfinite(v):  # a stable run without the value (too short) draws nothing
                        pts.setdefault(d, []).append(v)
                finite += len(pts)
                ds = sorted(pts)
                mean = [float(np.mean(pts[d])) for d in ds]
                lo = [mean[i] - min(pts[d]) for i, d in enumerate(ds)]
                hi = [max(pts[d]) - mean[i] for i, d in enumerate(ds)]
                # The line carries the legend entry; its min-max bars beside it are unlabelled.
                ax.plot(ds, mean, "-", marker="o", ms=3, lw=1.2, label=c, color=COLORS.get(c))
                ax.errorbar(ds, mean, yerr=[lo, hi], fmt="none", capsize=2, lw=1.0, ecolor=COLORS.get(c))
                if bad:
                    ax.plot(sorted(bad), [1.0] * len(bad), "x", color=COLORS.get(c), label=f"{c}: unstable",
                            transform=ax.get_xaxis_transform())
            for mark, style, name, ran in shown:
                if ran and math.isfinite(mark):
                    ax.axvline(mark, ls=style, color="k", lw=0.9, label=name)
            if key.startswith("energy"):
                ax.axhline(0.0, color="gray", lw=0.6)
            if not finite:
                ax.text(0.5, 0.5, f"no stable run has a finite {key}", transform=ax.transAxes, ha="center",
                        fontsize=8, color="gray")
            ax.set_ylabel(label, fontsize=8)
            ax.grid(alpha=0.3)
        # One legend, outside the data, holding every labelled line of every panel once.
        entries: dict[str, object] = {}
        for ax in axes[:, 0]:
            for handle, text in zip(*ax.get_legend_handles_labels(), strict=True):
                entries.setdefault(text, handle)
        legend_outside(axes[0, 0], handles=list(entries.values()), labels=list(entries))
        axes[-1, 0].set_xlabel("one-way delay T (s)")
        fig.suptitle(f"{title}: {png.removesuffix('.png')} against delay", fontsize=10)
        save(fig, out / png, keep=keep)
        drawn[png] = [key for key, _ in metrics_]
    return drawn


def force_unit_of(rows: list[dict[str, object]]) -> str:
    """The unit of the force metrics of ``rows``: that of their scenario's slave task space."""
    # Here, not at the top: the grid's spawned workers import this module and never draw.
    from teleop_lab.shared.analysis.figures import force_unit

    names = {str(r["scenario"]) for r in rows}
    if len(names) != 1:
        raise ValueError(f"rows of {len(names)} scenarios ({sorted(names)}): a plot is of one")
    sc = load(names.pop())
    return force_unit(make_robot(sc.slave.robot, "slave", base_dir(sc)).task_dim)


def ranking(rows: list[dict[str, object]], delay: float, key: str = "ref_nrmse") -> list[tuple[str, float]]:
    """Controllers at ``delay`` ordered by the seed-mean of ``key`` (unstable ones last, as inf)."""
    by: dict[str, list[float]] = {}
    for r in rows:
        if abs(float(r["delay_s"]) - delay) < 1e-12:  # type: ignore[arg-type]
            v = float(r[key]) if r["stable"] else math.inf  # type: ignore[arg-type]
            by.setdefault(str(r["controller"]), []).append(v)
    return sorted(((c, float(np.mean(v))) for c, v in by.items()), key=lambda cv: cv[1])


def main(argv: list[str] | None = None) -> int:
    from teleop_lab.shared.scenario_flags import parser  # plain-text help; only the command line needs it

    ap = parser("teleop sweep", __doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-1dof", help="built-in name or TOML file (default: %(default)s)")
    ap.add_argument("--delays", type=float, nargs="+", default=[0.05, 0.25, 0.5, 1.0, 2.0], metavar="T",
                    help="one-way delays T in s (T = 0 always runs, as the reference; default: %(default)s)")
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS, metavar="LAW",
                    help=f"control laws to compare: {', '.join(CONTROLLERS)} (default: all)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], metavar="SEED",
                    help="seeds of sensors, channel and random signals; each runs every case (default: %(default)s)")
    ap.add_argument("--duration", type=float, help="simulated seconds per run (default: the scenario's)")
    ap.add_argument("--jobs", type=int, help="worker processes (default: the machine's cores)")
    ap.add_argument("--out", type=Path, required=True, help="folder for the CSV, the plots and the runs")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--no-records", action="store_true",
                    help="skip each run's runs/<controller>_T<delay>_seed<seed>/record.mcap and metrics.json")
    args = ap.parse_args(argv)
    if any(d < 0 or not math.isfinite(d) for d in args.delays):
        print(f"error: --delays {args.delays}: must be finite and >= 0", file=sys.stderr)
        return 2
    try:
        load(args.scenario)
        marks = limits(args.scenario)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    rows = run_grid(args.scenario, args.controllers, args.delays, args.seeds, args.duration, args.jobs,
                    progress=not args.no_progress and sys.stderr.isatty(),
                    record_dir=None if args.no_records else args.out / "runs")
    write_csv(rows, args.out / "sweep.csv")
    drawn = plot(rows, args.out, marks, Path(args.scenario).stem)
    largest = max(args.delays)
    summary = {"scenario": args.scenario, "marks": marks, "figures": drawn,
               "records": None if args.no_records else "runs/<controller>_T<delay>_seed<seed>/record.mcap",
               "ranking_at_largest_delay": {"delay_s": largest, "by": "ref_nrmse",
                                            "order": ranking(rows, largest)}}
    (args.out / "sweep.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    print(f"wrote {args.out}/sweep.csv ({len(rows)} runs), tracking.png, force.png, energy.png"
          + ("" if args.no_records else ", and runs/*/record.mcap + metrics.json per run"))
    print("at T = {:g} s, by position NRMSE vs the delay-free run: {}".format(
        largest, ", ".join(f"{c} {v:.3f}" for c, v in ranking(rows, largest))))
    return 0
