"""``teleop compare``: every control law under four kinds of channel and two operators, over seeds: docs/compare.md.

    teleop compare                    # the full grid (20 seeds), docs/compare.md and docs/figures/compare/
    teleop compare --quick --out OUT  # a small grid, a few seconds of simulation per run

One grid of :mod:`shared.sweep` cases, run by its own code (its metrics, its seed statistics, its
dispatch: ``--jobs`` local processes or a Dask ``--scheduler``): on ``paper-1dof`` (a random
operator force whose swings reach the wall at 0.45 rad), every law of :data:`shared.factory.CONTROLLERS`
× each delay ``T`` of ``--delays`` × each channel kind of :data:`KINDS` × each operator of
:data:`shared.sweep.HANDS` × ``--seeds``, each seed drawing the sensors, the channel and the
operator's random force. Each ``(law, operator, seed)`` also runs delay-free, the reference the
position error is judged against.

The report says a law is lowest on a metric in a cell only where its 95 % interval lies below every
other law's (:func:`verdict`); otherwise it names the laws whose intervals overlap the lowest one's,
"not resolved". Every number it rests on is in the tables beside it and in ``summary.csv``.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from teleop_lab.shared import dispatch, sweep
from teleop_lab.shared.analysis import seedstats
from teleop_lab.shared.factory import CONTROLLERS
from teleop_lab.shared.scenario import ScenarioError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

SCENARIO = "paper-1dof"
#: paper-1dof's wall moved in from 0.45 rad, within the swings of either operator (the contact metrics need
#: contact; the report counts the runs that made it).
OVERRIDES = {"wall.position": 0.2}
DELAYS = (0.25, 0.5, 1.0, 2.0)
SEEDS = 20
DURATION_S = 8.0
QUICK = {"delays": (0.5,), "seeds": 2, "duration": 2.0}
JITTER_S = 0.02  # the "jitter + loss" channel's: 20 ms uniform extra delay per message ...
LOSS = 0.05  # ... and 5 % of the messages lost, both directions
ASYMMETRY = 0.5  # asymmetric: T1 = (1 + a) T, T2 = (1 - a) T, the round trip 2T of the constant channel's


@dataclass(frozen=True)
class Kind:
    """A kind of channel at nominal delay ``T``: what it sets on a sweep case, and what the report says of it."""

    name: str
    description: str
    apply: Callable[[sweep.Task, float], sweep.Task]


KINDS = (
    Kind("constant", "T both ways", lambda t, T: replace(t, delay=T)),
    Kind("asymmetric", f"T1 = {1 + ASYMMETRY:g} T master → slave, T2 = {1 - ASYMMETRY:g} T back (the same "
         "round trip 2T)", lambda t, T: replace(t, delay=(1 + ASYMMETRY) * T, delay_back=(1 - ASYMMETRY) * T)),
    Kind("time-varying", f"T (1 + {sweep.PROFILE_SINE_SHARE:g} sin(2π {sweep.PROFILE_SINE_HZ:g} Hz t)) both ways, "
         "order kept", lambda t, T: replace(t, delay=T, profile="sine")),
    Kind("jitter + loss", f"T plus a uniform 0 to {JITTER_S * 1e3:g} ms per message, {LOSS:.0%} of the messages "
         "lost, both ways", lambda t, T: replace(t, delay=T, jitter=JITTER_S, loss=LOSS)),
)
HAND_NAMES = {"none": "force source", "arm": "human arm"}


@dataclass(frozen=True)
class Metric:
    """A metric of the comparison: its sweep column, what it measures, and which way is better."""

    key: str
    label: str
    lower_is_better: bool = True
    #: A contact metric: a law whose slave reached the wall in no run of a cell is not ranked there (its
    #: 0 would win by never touching it).
    contact: bool = False


COMPARED = (
    Metric("ref_nrmse", "position error against the law's own delay-free run, NRMSE (dimensionless)"),
    Metric("tracking_nrmse_received", "position error against the master message the slave had, NRMSE "
           "(dimensionless)"),
    Metric("transparency_nrmse", "what the operator feels against the scaled contact force, NRMSE (dimensionless)"),
    Metric("drift", "position drift, slave against the delayed master (rad)"),
    Metric("max_depth", "deepest penetration into the wall (rad)", contact=True),
    Metric("bounces", "contacts lost and made again after the first (count)", contact=True),
    Metric("chattering_rms", "slave torque about its 50 ms moving average, RMS (N m)"),
    Metric("energy_min", "lowest channel energy (J), below 0: energy the channel made", lower_is_better=False),
)


def kind_of(row: dict[str, object]) -> tuple[str, float]:
    """The channel kind and nominal ``T`` of a sweep row (``("reference", 0)`` for a delay-free run)."""
    d, b = float(row["delay_s"]), float(row["delay_back_s"])  # type: ignore[arg-type]
    if d == 0.0:
        return "reference", 0.0
    if not math.isclose(d, b):
        return "asymmetric", (d + b) / 2
    if row["profile"] == "sine":
        return "time-varying", d
    if float(row["jitter_s"]) > 0 or float(row["loss"]) > 0:  # type: ignore[arg-type]
        return "jitter + loss", d
    return "constant", d


def make_grid(controllers: Sequence[str], delays: Sequence[float], seeds: Sequence[int], duration: float,
              scenario: str = SCENARIO) -> sweep.Grid:
    """The comparison's cases: each law × operator × seed delay-free, and at each ``T`` of ``delays`` in each kind.

    Raises:
        ScenarioError: A value the scenario does not accept (checked before anything runs).
    """
    grid = sweep.make_grid([scenario], controllers, [], seeds, duration, hands=sweep.HANDS,
                           profiles=["constant"], operator_seed=True, overrides=OVERRIDES)
    for ref in grid.references:
        grid.delayed[ref] = [k.apply(ref, float(T)) for T in delays for k in KINDS]
    for t in {replace(t, seed=0) for v in grid.delayed.values() for t in v}:
        sweep.scenario_of(t)
    return grid


def verdict(ivs: dict[str, seedstats.Interval], lower_is_better: bool = True) -> tuple[str, list[str]]:
    """Which law is best on one metric in one cell, by the criterion the report states.

    The best is the law with the best mean; it is said to be best only if its interval and every other
    law's separate (for lower-is-better: its upper bound below each other's lower bound). Otherwise the
    laws whose intervals overlap the best's interval are tied with it. A law without an interval (fewer
    than 2 stable seeds) cannot be ranked.

    Returns:
        ``(best, tied)``: the best law ("" if no law has an interval) and the others it is not resolved from.
    """
    ranked = {c: iv for c, iv in ivs.items() if iv.resolved}
    if not ranked:
        return "", []
    sign = 1.0 if lower_is_better else -1.0
    best = min(ranked, key=lambda c: sign * ranked[c].mean)
    b = ranked[best]
    tied = [c for c, iv in sorted(ranked.items(), key=lambda kv: sign * kv[1].mean)
            if c != best and not (b.hi < iv.lo if lower_is_better else b.lo > iv.hi)]
    return best, tied


def verdict_sentence(metric: Metric, ivs: dict[str, seedstats.Interval],
                     untouched: Sequence[str] = ()) -> tuple[str, str, bool]:
    """The verdict of :func:`verdict` as a table entry and as a sentence naming the intervals it rests on,
    and whether one law won. ``untouched``: the laws a contact metric does not rank (they never reached
    the wall), named after the sentence."""
    entry, sentence, won = _verdict_sentence(metric, ivs)
    if untouched:
        sentence += f" Not ranked, their slave reached the wall in no run: {', '.join(untouched)}."
        if not ivs:
            entry, sentence = "no law reached the wall", f"no law's slave reached the wall in any run: " \
                f"{', '.join(untouched)}."
    return entry, sentence, won


def _verdict_sentence(metric: Metric, ivs: dict[str, seedstats.Interval]) -> tuple[str, str, bool]:
    best, tied = verdict(ivs, metric.lower_is_better)
    if not best:
        return "no interval", "no law has an interval (fewer than 2 stable seeds in every cell).", False
    side = "above" if metric.lower_is_better else "below"
    if not tied:
        others = [c for c in ivs if c != best and ivs[c].resolved]
        if not others:
            return f"**{best}**", f"**{best}** {_iv(ivs[best])}, the only law with an interval.", True
        near = min(others, key=lambda c: ivs[c].lo if metric.lower_is_better else -ivs[c].hi)
        return (f"**{best}**", f"**{best}** {_iv(ivs[best])}; every other law's interval lies {side} it (the "
                f"nearest: {near} {_iv(ivs[near])}).", True)
    return (f"not resolved: {', '.join([best, *tied])}",
            f"not resolved: {best} {_iv(ivs[best])} has the best mean, and its interval overlaps "
            + ", ".join(f"{c}'s {_iv(ivs[c])}" for c in tied) + ".", False)


def _iv(iv: seedstats.Interval) -> str:
    if iv.n == 0:
        return "–"
    if not iv.resolved:
        return f"{iv.mean:.3g} (n {iv.n})"
    return f"{iv.mean:.3g} [{iv.lo:.3g}, {iv.hi:.3g}]"


@dataclass
class Comparison:
    """The summary cells of a comparison, indexed as the report reads them."""

    cells: list[dict[str, object]]
    controllers: list[str]
    delays: list[float]

    def __post_init__(self) -> None:
        # Each cell by (law, kind, nominal T, operator), read once: the report looks cells up thousands of times.
        self._by: dict[tuple[str, str, float, str], dict[str, object]] = {}
        for c in self.cells:
            kind, T = kind_of(c)
            self._by.setdefault((str(c["controller"]), kind, round(T, 9), str(c["hand"])), c)

    def cell(self, controller: str, kind: str, T: float, hand: str) -> dict[str, object] | None:
        return self._by.get((controller, kind, round(T, 9), hand))

    def intervals(self, metric: str, kind: str, T: float, hand: str) -> dict[str, seedstats.Interval]:
        out = {}
        for law in self.controllers:
            c = self.cell(law, kind, T, hand)
            if c is not None:
                out[law] = seedstats.interval_of(c, metric)
        return out

    def judged(self, metric: Metric, kind: str, T: float, hand: str) -> tuple[dict[str, seedstats.Interval],
                                                                               list[str]]:
        """The intervals a verdict on ``metric`` ranks, and the laws it leaves out: on a contact metric,
        those whose slave reached the wall in no stable run of the cell (``max_depth`` 0 in every one)."""
        ivs = self.intervals(metric.key, kind, T, hand)
        if not metric.contact:
            return ivs, []
        depth = self.intervals("max_depth", kind, T, hand)
        # max_depth is >= 0 in every run: a mean of 0 is no contact in any of them.
        untouched = [law for law in ivs if depth[law].n and depth[law].mean == 0.0]
        return {law: iv for law, iv in ivs.items() if law not in untouched}, untouched


def contact_shares(rows: Sequence[dict[str, object]], controllers: Sequence[str]) -> dict[str, tuple[int, int]]:
    """Per law, how many of its stable runs (every ``T``, kind, operator and seed, the delay-free ones too) had
    its slave reach the wall (``max_depth`` > 0), and of how many."""
    shares = {law: (0, 0) for law in controllers}
    for r in rows:
        law = str(r["controller"])
        if r["stable"] and law in shares:
            touched, total = shares[law]
            shares[law] = (touched + (float(r["max_depth"]) > 0.0), total + 1)  # type: ignore[arg-type]
    return shares


def contact_sentence(shares: dict[str, tuple[int, int]]) -> str:
    """How many runs met the wall, in all and per law, and whether that is most of them (over half)."""
    touched = sum(t for t, _ in shares.values())
    total = sum(n for _, n in shares.values())
    if not total:
        return "no run was stable, so none is known to have met the wall"
    share = touched / total
    per_law = ", ".join(f"{law} {t} of {n}" for law, (t, n) in shares.items())
    return (f"the slave met it in {touched} of {total} stable runs ({share:.0%}: "
            f"{'most' if share > 0.5 else 'not most'} of them, the criterion being over half; per law: {per_law})")


def plot_metric(cmp: Comparison, metric: Metric, path: Path, keep: dict[str, Figure] | None = None) -> None:
    """One panel per channel kind: the seed mean of ``metric`` against ``T`` per law, its 95 % interval as a
    band; solid the force source, dashed the human arm. ``keep``: the Figure, left open, by file name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from teleop_lab.shared.analysis.figures import legend_outside, save

    fig, axes = plt.subplots(1, len(KINDS), figsize=(4.0 * len(KINDS) + 2.2, 3.4), sharey=True, squeeze=False)
    for ax, kind in zip(axes[0], KINDS, strict=True):
        for law in cmp.controllers:
            for hand, style in (("none", "-"), ("arm", "--")):
                pts = [(T, seedstats.interval_of(c, metric.key)) for T in cmp.delays
                       if (c := cmp.cell(law, kind.name, T, hand)) is not None]
                pts = [(T, iv) for T, iv in pts if iv.n]
                if not pts:
                    continue
                ts = [T for T, _ in pts]
                ax.plot(ts, [iv.mean for _, iv in pts], style, marker="o", ms=3, lw=1.2,
                        color=sweep.COLORS.get(law), label=f"{law}, {HAND_NAMES[hand]}")
                lo = [iv.lo for _, iv in pts]
                if all(math.isfinite(v) for v in lo):
                    ax.fill_between(ts, lo, [iv.hi for _, iv in pts], color=sweep.COLORS.get(law), alpha=0.15, lw=0)
        ax.set_title(kind.name, fontsize=10)
        ax.set_xlabel("delay T (s)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(metric.label.replace(", NRMSE", ",\nNRMSE").replace(" (", "\n(", 1), fontsize=9)
    if axes[0][-1].get_legend_handles_labels()[0]:
        legend_outside(axes[0][-1])
    else:  # no law has a value here (e.g. no contact in any run: no force transparency)
        fig.suptitle(f"{metric.key}: no run has a value", fontsize=10)
    save(fig, path, keep=keep)


@dataclass(frozen=True)
class Lowest:
    """Where a line of the energy plot is lowest: its seed mean there (J), the interval's bounds at that time."""

    mean: float
    lo: float
    hi: float

    @property
    def verdict(self) -> str:
        """Whether the channel made energy, by the interval at the line's lowest mean."""
        if self.mean >= 0:
            return "made none (the mean never falls below 0)"
        if self.hi < 0:
            return "made energy (the interval at the lowest mean lies below 0)"
        if not math.isfinite(self.hi):
            return "not resolved (one seed, no interval)"
        return "not resolved (the interval at the lowest mean reaches 0)"


def plot_energy(energy: dict[sweep.Task, tuple[np.ndarray, np.ndarray]], T: float, path: Path,
                keep: dict[str, Figure] | None = None) -> dict[str, Lowest]:
    """The channel energy over time at ``T``: a panel per channel kind (rows) and operator (columns), a line per
    law (the seed mean, its 95 % interval as a band). Returns where each line is lowest."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from teleop_lab.shared.analysis.figures import legend_outside, save

    runs: dict[tuple[str, str, str], list[np.ndarray]] = {}
    time: dict[tuple[str, str, str], np.ndarray] = {}
    for task, (t, E) in sorted(energy.items(), key=lambda kv: kv[0].seed):
        kind, nominal = kind_of(sweep.axes_of(task))
        if math.isclose(nominal, T):
            key = (kind, task.hand, task.controller)
            runs.setdefault(key, []).append(E)
            time.setdefault(key, t)
    fig, axes = plt.subplots(len(KINDS), 2, figsize=(11.5, 2.4 * len(KINDS) + 0.6), sharex=True, squeeze=False)
    lowest: dict[str, Lowest] = {}
    for i, kind in enumerate(KINDS):
        for j, hand in enumerate(("none", "arm")):
            ax = axes[i][j]
            for law in sorted({k[2] for k in runs}):
                Es = runs.get((kind.name, hand, law))
                if not Es:
                    continue
                n = min(len(E) for E in Es)
                mean, lo, hi = seedstats.band(np.stack([E[:n] for E in Es]))
                t = time[(kind.name, hand, law)][:n]
                ax.plot(t, mean, lw=1.1, color=sweep.COLORS.get(law), label=law)
                if np.isfinite(lo).any():
                    ax.fill_between(t, lo, hi, color=sweep.COLORS.get(law), alpha=0.15, lw=0)
                i_min = int(np.argmin(mean))
                lowest[f"{kind.name}, {HAND_NAMES[hand]}, {law}"] = Lowest(float(mean[i_min]), float(lo[i_min]),
                                                                           float(hi[i_min]))
            ax.axhline(0.0, color="0.4", lw=0.8)
            ax.set_title(f"{kind.name}, {HAND_NAMES[hand]}", fontsize=9)
            ax.set_ylabel("E(t) (J)")
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    legend_outside(axes[0][-1])
    fig.suptitle(f"channel energy over time at T = {T:g} s (seed mean, band: its 95 % interval; below 0: energy "
                 "the channel made)", fontsize=10)
    save(fig, path, keep=keep)
    return lowest


def write_report(cmp: Comparison, path: Path, figures: dict[str, str], lowest_energy: dict[str, Lowest], *,
                 seeds: int, duration: float, quick: bool, provenance: str,
                 contact: dict[str, tuple[int, int]]) -> tuple[int, int]:
    """``compare.md``. ``contact``: :func:`contact_shares` of the runs. Returns how many verdicts it gave and
    how many of them one law won outright."""
    T = max(cmp.delays)
    hands = ("none", "arm")
    lines = ["# The control laws compared under delay", "",
             f"Generated by `teleop compare{' --quick' if quick else ''}` (code at commit `{provenance}`); "
             f"data: `{figures['summary']}`. Do not edit: rerun it.", "",
             "## The grid", "",
             f"- Scenario `{SCENARIO}` (1-DOF master and slave, a random operator force) with its wall moved in "
             f"to {OVERRIDES['wall.position']:g} rad (from 0.45), within the operator's swings: "
             f"{contact_sentence(contact)}; "
             f"{duration:g} s per run, {seeds} seeds per cell; each seed draws the sensors' noise, the channel's "
             "jitter and loss and the operator's random force.",
             f"- Laws: {', '.join(cmp.controllers)} (docs/baselines.md: how each is tuned).",
             f"- Delays T: {', '.join(f'{d:g}' for d in cmp.delays)} s; each law and operator also runs "
             "delay-free, the reference of the position error.",
             *[f"- Channel `{k.name}`: {k.description}." for k in KINDS],
             "- Operators: the force source (the intended force acts on the master as is) and the human arm "
             "(the intended force through a hand's mass-damper-spring, `operator.hand`).", "",
             "## How a verdict is decided", "",
             f"Each cell's interval is the {seedstats.LEVEL:.0%} Student-t interval of the mean over its stable seeds "
             "(a run is stable when it stays finite and below the slave's velocity limit). On each metric the law "
             "with the best mean is called **best** only where its interval and every other law's separate; "
             "otherwise the verdict is *not resolved* and names the laws whose intervals overlap the best one's. "
             "Lower is better on every metric but the lowest channel energy, where higher is (a negative value is "
             "energy the channel made). A law with fewer than 2 stable seeds in a cell is not ranked there, nor, "
             "on the wall's two metrics, a law whose slave reached the wall in none of the cell's runs (its 0 "
             "would win by never touching it). "
             "Compare laws within a channel, not channels: `ref_nrmse` is against the delay-free run shifted by "
             "the nominal T, so on the time-varying channel it also holds the delay's own swing, whatever the law; "
             "`tracking_nrmse_received` is against the master message the slave really had (its echo), whatever "
             "delay brought it.", ""]
    # Stability first: a metric of an unstable law is over its stable seeds only.
    lines += ["## Stability", "", "Stable seeds of each cell (of " f"{seeds}).", "",
              "| law | " + " | ".join(f"{k.name}, {HAND_NAMES[h]}" for k in KINDS for h in hands) + " |",
              "|---|" + "---|" * (len(KINDS) * len(hands))]
    unstable: list[str] = []
    for law in cmp.controllers:
        cells = []
        for k in KINDS:
            for h in hands:
                per_T = []
                for d in cmp.delays:
                    c = cmp.cell(law, k.name, d, h)
                    if c is None:
                        continue
                    per_T.append(f"{c['stable']}")
                    if int(c["stable"]) < int(c["seeds"]):  # type: ignore[call-overload]
                        unstable.append(f"{law} at T = {d:g} s, {k.name}, {HAND_NAMES[h]}: "
                                        f"{int(c['seeds']) - int(c['stable'])} of {c['seeds']} seeds "  # type: ignore
                                        "unstable")
                cells.append(" / ".join(per_T))
        lines.append(f"| {law} | " + " | ".join(cells) + " |")
    lines += ["", f"Each entry lists T = {' / '.join(f'{d:g}' for d in cmp.delays)} s.", ""]
    lines += ([f"- {u}." for u in unstable] if unstable else
              ["- Every run of every cell stayed stable."])
    lines.append("")
    # The verdicts at the largest delay, then each metric's figure and table.
    made = won = 0
    lines += [f"## Verdicts at T = {T:g} s", "",
              "Best law on each metric in each channel and operator, by the criterion above; the numbers are in "
              "each metric's table below.", "",
              "| channel, operator | " + " | ".join(m.key for m in COMPARED) + " |",
              "|---|" + "---|" * len(COMPARED)]
    sentences: list[str] = []
    for k in KINDS:
        for h in hands:
            entries = []
            sentences += [f"**{k.name}, {HAND_NAMES[h]}**", ""]
            for m in COMPARED:
                entry, sentence, one = verdict_sentence(m, *cmp.judged(m, k.name, T, h))
                made += 1
                won += one
                entries.append(entry)
                sentences.append(f"- {m.key}: {sentence}")
            sentences.append("")
            lines.append(f"| {k.name}, {HAND_NAMES[h]} | " + " | ".join(entries) + " |")
    lines += ["", f"{won} of {made} verdicts name one law; the rest are not resolved by the intervals.", "",
              "### The intervals each verdict rests on", "",
              f"Seed mean [95 % interval] at T = {T:g} s.", "", *sentences]
    for m in COMPARED:
        lines += [f"## {m.key}: {m.label}", "", f"![{m.key}]({figures[m.key]})", "",
                  f"At T = {T:g} s: seed mean [95 % interval].", "",
                  "| law | " + " | ".join(f"{k.name}, {HAND_NAMES[h]}" for k in KINDS for h in hands) + " |",
                  "|---|" + "---|" * (len(KINDS) * len(hands))]
        for law in cmp.controllers:
            row = []
            for k in KINDS:
                for h in hands:
                    c = cmp.cell(law, k.name, T, h)
                    row.append(_iv(seedstats.interval_of(c, m.key)) if c is not None else "–")
            lines.append(f"| {law} | " + " | ".join(row) + " |")
        lines.append("")
    lines += ["## Channel energy over time", "", f"![energy over time]({figures['energy_time']})", "",
              f"Each line's lowest seed mean at T = {T:g} s with the 95 % interval at that time; the channel made "
              "energy where that interval lies below 0 J, none where the mean never falls below 0, and it is not "
              "resolved where the interval reaches 0.", ""]
    for label, v in lowest_energy.items():
        lines.append(f"- {label}: {v.mean:.3g} J [{v.lo:.3g}, {v.hi:.3g}]: {v.verdict}.")
    path.write_text("\n".join(lines).rstrip() + "\n")
    return made, won


def main(argv: list[str] | None = None) -> int:
    from teleop_lab.shared.reproduce import provenance  # the commit stamp results.md carries too
    from teleop_lab.shared.scenario_flags import out_dir_problem, parser

    ap = parser("teleop compare", __doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help=f"a small grid: T = {', '.join(map(str, QUICK['delays']))} s, {QUICK['seeds']} seeds, "
                         f"{QUICK['duration']:g} s per run (CI)")
    ap.add_argument("--seeds", nargs="+", metavar="SEED",
                    help=f"seeds, each N or a range A:B (default: 0:{SEEDS}; 0:{QUICK['seeds']} with --quick)")
    ap.add_argument("--delays", type=float, nargs="+", metavar="T",
                    help=f"nominal one-way delays in s, each > 0 (default: {' '.join(f'{d:g}' for d in DELAYS)})")
    ap.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS, metavar="LAW",
                    help=f"laws: {', '.join(CONTROLLERS)} (default: all)")
    ap.add_argument("--duration", type=float, help=f"simulated seconds per run (default: {DURATION_S:g})")
    ap.add_argument("--jobs", type=int, help="local worker processes (default: the machine's cores)")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="a Dask scheduler (tcp://HOST:8786) or 'local', as teleop sweep's")
    ap.add_argument("--out", type=Path, default=Path("docs"),
                    help="folder for compare.md; figures and summary.csv go to OUT/figures/compare "
                         "(default: %(default)s)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        seeds = sweep.parse_seeds(args.seeds or [f"0:{QUICK['seeds'] if args.quick else SEEDS}"])
        delays = list(args.delays or (QUICK["delays"] if args.quick else DELAYS))
        if any(not (d > 0 and math.isfinite(d)) for d in delays):
            raise ValueError(f"--delays {' '.join(f'{d:g}' for d in delays)}: each must be finite and > 0 "
                             "(the delay-free reference always runs)")
        duration = args.duration if args.duration is not None else (QUICK["duration"] if args.quick else DURATION_S)
        if not (duration > 0 and math.isfinite(duration)):
            raise ValueError(f"--duration {duration:g}: must be > 0 s")
        if args.jobs is not None and args.jobs < 1:
            raise ValueError(f"--jobs {args.jobs}: must be >= 1")
        if why := out_dir_problem(args.out):
            raise ValueError(f"--out {args.out}: {why}")
        grid = make_grid(args.controllers, delays, seeds, duration)
    except (ValueError, ScenarioError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        backend = sweep.open_backend(args.jobs, args.scheduler, grid.size)
    except dispatch.SchedulerError as exc:
        print(f"error: --scheduler {args.scheduler}: {exc}", file=sys.stderr)
        return 2
    largest = max(delays)
    try:
        if backend.dashboard:
            print(f"Dask dashboard: {backend.dashboard}", file=sys.stderr)
        res = sweep.run_sweep(grid, backend, progress=not args.no_progress and sys.stderr.isatty(),
                              energy=lambda t: math.isclose(kind_of(sweep.axes_of(t))[1], largest))
    finally:
        backend.close()
    figdir = args.out / "figures" / "compare"
    figdir.mkdir(parents=True, exist_ok=True)
    cells = seedstats.summarize(res.rows, sweep.CELL, sweep.METRICS)
    seedstats.write_summary(cells, figdir / "summary.csv", sweep.CELL, sweep.METRICS)
    cmp = Comparison(cells, list(dict.fromkeys(args.controllers)), sorted(set(delays)))
    rel = os.path.relpath(figdir, args.out)
    figures = {"summary": f"{rel}/summary.csv"}
    for m in COMPARED:
        plot_metric(cmp, m, figdir / f"{m.key}.png")
        figures[m.key] = f"{rel}/{m.key}.png"
    lowest = plot_energy(res.energy, largest, figdir / "energy_time.png")
    figures["energy_time"] = f"{rel}/energy_time.png"
    made, won = write_report(cmp, args.out / "compare.md", figures, lowest, seeds=len(seeds), duration=duration,
                             quick=args.quick, provenance=provenance(),
                             contact=contact_shares(res.rows, cmp.controllers))
    print(f"wrote {args.out / 'compare.md'} ({grid.size} runs, {len(res.failed)} failed; {won} of {made} verdicts "
          f"name one law) and {len(COMPARED) + 1} figures and summary.csv to {figdir}")
    return 0 if not res.failed else 1
