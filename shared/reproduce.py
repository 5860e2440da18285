"""``teleop reproduce``: the paper's figures 3–6 and 8–14 from simulation, and ``docs/results.md``.

    teleop reproduce                 # full length, into docs/figures/ and docs/results.md
    teleop reproduce --quick --out /tmp/r   # a few seconds per case, for CI

Cases (docs/paper-reading.md, "The paper's experiments"): case 1 is the 1-DOF pair of Table 1 at ``T = 0``
(Fig. 3) and ``T = 2 s`` (Figs. 4–6), both with the joint meeting a stiff stop; case 2 is the
2-DOF pair of Table 2 at ``T = 2 s`` with a push into a wall (Figs. 8–12), with a sinusoidal
``f_h`` at ``T = 250 ms`` (Fig. 13) and a random one at ``T = 500 ms`` (Fig. 14). Every case runs
twice, with eq. 9's feed-forward ``exact`` (``f_h^d`` kept, the default) and as ``paper`` prints it.

Each figure has what the paper's caption says is in it (master blue, slave red, estimate green in
case 1 and black in case 2). ``figures.json`` beside the PNGs lists, per figure, its caption and
every series drawn with its length and range, computed from the data that was drawn, so tests can
check the data behind a figure rather than its pixels.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from tqdm import tqdm  # noqa: E402

from teleop_lab.shared import dispatch  # noqa: E402
from teleop_lab.shared.analysis import metrics as M  # noqa: E402
from teleop_lab.shared.analysis import seedstats, stability  # noqa: E402
from teleop_lab.shared.analysis.figures import (  # noqa: E402
    dash,
    force_unit,
    legend_outside,
    no_contact_reason,
    save,
    shade,
)
from teleop_lab.shared.analysis.metrics import channel_energy, delayed  # noqa: E402
from teleop_lab.shared.factory import force_scale, make_robot, matrix  # noqa: E402
from teleop_lab.shared.results import Result  # noqa: E402
from teleop_lab.shared.scenario import Scenario, load  # noqa: E402
from teleop_lab.shared.sweep import CASE_TIMEOUT_S, run_case  # noqa: E402

MASTER, SLAVE, EST1, EST2 = "tab:blue", "tab:red", "tab:green", "k"
MAX_POINTS = 5000
#: A slave torque is called chattering-free when its part above the moving average of
#: metrics.CHATTER_WINDOW_S is at most this share of it (metrics.chattering): a fifth leaves the
#: motion's own torque dominant.
CHATTER_FREE_SHARE = 0.2
#: One curve "lies on" another when the RMS of their difference is at most this share of the other's RMS.
LIES_ON_NRMSE = 0.1
#: The estimate "smooths over" the jump of the acceleration at contact onset when its peak in the first
#: 50 ms of contact (metrics.contact_onset) is below this share of the true acceleration's peak.
SMOOTHED_PEAK = 0.5


@dataclass(frozen=True)
class Case:
    """One simulated experiment of the paper."""

    key: str
    scenario: str
    label: str
    quick_s: float  # duration with --quick
    quick: tuple[tuple[str, object], ...] = ()  # further overrides with --quick


CASES = [
    # --quick: the stop is moved in to 0.3 rad so that a few seconds of motion reach it.
    Case("1dof-T0", "paper-1dof", "case 1, 1-DOF, T = 0, contact", 4.0, (("wall.position", 0.3),)),
    Case("1dof-T2", "paper-1dof-delay", "case 1, 1-DOF, T = 2 s, contact", 5.0, (("wall.position", 0.3),)),
    # --quick: the push comes at 1-3 s instead of 10-15 s, so 6 s see it reach the wall and return.
    Case("2dof-T2", "paper-2dof-contact", "case 2, 2-DOF, T = 2 s, push into a wall", 6.0,
         (("operator.start_s", 1.0), ("operator.stop_s", 3.0))),
    Case("2dof-sine", "paper-2dof-sine", "case 2 input 1, 2-DOF, sinusoidal f_h, T = 250 ms", 3.0),
    Case("2dof-random", "paper-2dof-random", "case 2 input 2, 2-DOF, random f_h, T = 500 ms", 3.0),
]
#: Not the paper's: its cases on coarse encoders, where a differentiator has few counts to work with. They run
#: over the seeds only, as ``ismc`` and as ``ismc-fd``.
COARSE_CASES = [
    Case("coarse-1dof", "coarse-1dof-small", "1-DOF, small motion (0.03 N m RMS), T = 0, 12-bit encoder", 3.0),
    Case("coarse-2dof", "coarse-2dof-random", "case 2 input 2, random f_h, T = 500 ms, 13-bit encoder", 3.0),
]

# Paper figure -> (case, caption as printed).
CAPTIONS = {
    3: ("1dof-T0", "1st case: Dynamics of master (blue), slave (red) and estimated (green) without time delay "
                   "and in presence of an external force f_e."),
    4: ("1dof-T2", "1st case: Dynamics of master (blue), slave (red) and estimated (green) with a time delay "
                   "of T_d = 2 s."),
    5: ("1dof-T2", "1st case: Control signal for master (top) and slave (bottom) system with a time delay "
                   "T_d = 2 s."),
    6: ("1dof-T2", "1st case: Velocity (top) and acceleration (bottom) estimation errors, with a time delay "
                   "T_d = 2 s."),
    8: ("2dof-T2", "2nd case: Position of master and slave systems under a time delay of T_d = 2 s and an "
                   "external f_e force. Master (blue), slave (red) and estimated (black)."),
    9: ("2dof-T2", "2nd case: Velocity of master and slave systems under a time delay of T_d = 2 s and an "
                   "external f_e force. Master (blue), slave (red) and estimated (black)."),
    10: ("2dof-T2", "2nd case: Acceleration of master (blue), slave (red) and estimated (black) under a time "
                    "delay of T_d = 2 s (bottom: a zoomed view of the estimate)."),
    11: ("2dof-T2", "2nd case: Control signal for master and slave system for second experiment."),
    12: ("2dof-T2", "2nd case: Velocity and its estimation error. Slave velocity (red) and observer "
                    "estimation (black)."),
    13: ("2dof-sine", "2nd case: Position and velocity estimation error, for a sinusoidal signal with a "
                      "time-delay of T_d = 250 ms. Master (blue), slave (red) and estimated (black)."),
    14: ("2dof-random", "2nd case: Position and velocity estimation error, for a random signal with a "
                        "time-delay of T_d = 500 ms. Master (blue), slave (red) and estimated (black)."),
}


# --- running -------------------------------------------------------------------------------------


def scenario_of(case: Case, feedforward: str, quick: bool, extra: dict[str, object] | None = None) -> Scenario:
    over: dict[str, object] = {"feedforward": feedforward, "controller": "ismc"}
    if quick:
        over["duration"] = case.quick_s
        over |= dict(case.quick)
    return load(case.scenario, over | (extra or {}))


def run_all(quick: bool, log: bool = True) -> dict[tuple[str, str], Result]:
    """Every case with both feed-forwards; runs that diverge come back with ``error`` set."""
    out = {}
    for case in CASES:
        for ff in ("exact", "paper"):
            sc = scenario_of(case, ff, quick)
            if log:
                print(f"  {case.key:12s} feedforward={ff:5s} T = {sc.channel.delay:g} s, {sc.duration:g} s",
                      file=sys.stderr, flush=True)
            out[(case.key, ff)] = run_case(sc)
    return out


#: Seeds per case and feed-forward behind every comparison of results.md (``--seeds``).
SEEDS = 20
#: What each seeded run reports (case_metrics' names): the comparisons of results.md are made of them.
SEED_METRICS = ("tracking_nrmse_free", "vel_rmse_obs", "vel_rmse_fd", "manifold_rms")
#: What each case runs over the seeds: the two feed-forwards of eq. 9, the ISMC fed by finite differences
#: (``fd``: ``ismc-fd``, eq. 9 exact), and (MISMATCH_CASES only) a slave whose true inertia is off the
#: controller's model by these shares (eq. 24: the nominal ``M̂_s`` in the law). COARSE_CASES: ``exact``, ``fd``.
MISMATCHES = (0.5, -0.3)
MISMATCH_CASES = ("1dof-T2", "2dof-random")


def variants(case: Case) -> dict[str, tuple[str, dict[str, object]]]:
    """The seeded variants of ``case``: name -> (feed-forward, further overrides)."""
    out: dict[str, tuple[str, dict[str, object]]] = {"exact": ("exact", {}), "fd": ("exact", {"controller": "ismc-fd"})}
    if case in COARSE_CASES:
        return out
    out["paper"] = ("paper", {})
    if case.key in MISMATCH_CASES:
        out |= {f"mass{m:+.0%}": ("exact", {"slave.mass_mismatch": m}) for m in MISMATCHES}
    return out


def seed_case(job: tuple[str, str, bool, int]) -> dict[str, float]:
    """One seeded run of a case (on a worker): ``(case key, variant, quick, seed)`` -> its SEED_METRICS
    (NaN if it diverged)."""
    key, variant, quick, seed = job
    case = next(c for c in CASES + COARSE_CASES if c.key == key)
    ff, extra = variants(case)[variant]
    # Both draws: the sensors' and the channel's (``seed``) and the operator's random force (its own seed).
    sc = scenario_of(case, ff, quick, {"seed": seed, "operator.seed": seed, **extra})
    r = run_case(sc)
    if r.error:
        return dict.fromkeys(SEED_METRICS, math.nan)
    m = case_metrics(r)
    return {k: float(m[k]) for k in SEED_METRICS}  # type: ignore[arg-type]


def _run_cases(fn: Callable[[Any], Any], items: list[tuple[Hashable, Any]], jobs: int,
               what: str) -> list[dispatch.Outcome]:
    """``fn`` over ``items`` (``(key, arg)``) on ``jobs`` processes (1: here), with a progress bar."""
    backend = dispatch.InlineBackend() if jobs <= 1 else dispatch.PoolBackend(jobs)
    bar = tqdm(total=len(items), desc=what, unit="run", file=sys.stderr)

    def done(out: dispatch.Outcome) -> list:
        bar.update()
        return []

    try:
        return dispatch.run_all(backend, fn, items, CASE_TIMEOUT_S, on_done=done)
    finally:
        backend.close()
        bar.close()


def run_seeds(quick: bool, seeds: int, jobs: int) -> dict[tuple[str, str], dict[str, seedstats.Interval]]:
    """Every case and variant over seeds ``0 … seeds − 1`` (as ``seed``, the sensors' and the channel's
    draws, ``shared/seeds.py``, and as ``operator.seed``, the operator's random force), on ``jobs``
    processes: per ``(case, variant)`` the interval of each of SEED_METRICS (over the runs that did not
    diverge: its ``n``)."""
    items = [((c.key, v, s), (c.key, v, quick, s)) for c in CASES + COARSE_CASES for v in variants(c)
             for s in range(seeds)]
    outcomes = _run_cases(seed_case, items, jobs, "seeds")
    values: dict[tuple[str, str], dict[str, list[float]]] = {}
    for out in outcomes:
        key, ff, _ = out.key  # type: ignore[misc]
        row = out.value if not out.error else dict.fromkeys(SEED_METRICS, math.nan)
        for k in SEED_METRICS:
            values.setdefault((key, ff), {}).setdefault(k, []).append(row[k])
    return {cell: {k: seedstats.interval(v) for k, v in ms.items()} for cell, ms in values.items()}


#: The stiffness sweep (Lawrence's Z_t against Z_e at zero frequency): case 1's 1-DOF pair at T = 0 with its
#: stop moved in to 0.1 rad, pushed by two constant forces; every law, every wall stiffness (N m/rad).
STIFF_LAWS = ("ismc", "ismc-fd", "pd", "wave", "tdpa")
STIFFNESSES = (0.5, 5.0, 50.0, 500.0)
PUSHES = (0.3, 0.5)  # N m: both past the stop in free motion (1 / K̄_m = 1.1 rad per N m)
#: The operator feels the wall "transparently" when K_t is within this share of κ K_p k_e.
TRANSPARENT_WITHIN = 0.2
#: A push's master is at rest when it moves (std over the tail) by at most this share of Δq_m.
AT_REST = 0.1


def stiffness_scenario(law: str, k_e: float, push: float, quick: bool) -> Scenario:
    return load("paper-1dof", {"controller": law, "channel.delay": 0.0, "wall.position": 0.1,
                               "wall.stiffness": k_e, "operator.kind": "step", "operator.amplitude": [push],
                               "duration": 4.0 if quick else 10.0})


def stiffness_case(job: tuple[str, float, bool]) -> dict[str, float]:
    """The felt stiffness of one law against one wall (on a worker): ``(law, k_e, quick)`` -> metrics.felt_stiffness
    of its two pushes, NaN where a run diverged."""
    law, k_e, quick = job
    runs = [run_case(stiffness_scenario(law, k_e, f, quick)) for f in PUSHES]
    if any(r.error for r in runs):
        return {"K_t": math.nan, "dq_m": math.nan, "unsettled": math.nan}
    return M.felt_stiffness(runs[0].series, runs[1].series, tail_s=1.0 if quick else 2.0)


def run_stiffness(quick: bool, jobs: int) -> dict[tuple[str, float], dict[str, float]]:
    """:func:`stiffness_case` for every law and wall stiffness, on ``jobs`` processes."""
    items = [((law, k), (law, k, quick)) for law in STIFF_LAWS for k in STIFFNESSES]
    outs = _run_cases(stiffness_case, items, jobs, "stiffness")
    nan = {"K_t": math.nan, "dq_m": math.nan, "unsettled": math.nan}
    return {o.key: (o.value if not o.error else nan) for o in outs}  # type: ignore[misc]


def ismc_felt_stiffness(sc: Scenario, k_e: float) -> float:
    """What eq. 3 and eq. 7 give at rest for the 1-DOF ismc pair of ``sc`` against a wall of stiffness ``k_e``
    (``inf``: a rigid one): ``K̄_m q_m = f_h − K_f f_e`` and ``K̄_s (q_s − K_p q_m) = −f_e`` with
    ``f_e = k_e (q_s − q_wall)``, so ``K_t = K̄_m + K_f K_p K̄_s k_e / (K̄_s + k_e)``."""
    K_m, K_f, K_s, K_p = (float(np.ravel(v)[0]) for v in (sc.master.K_bar, sc.master.K_f, sc.slave.K_bar,
                                                            sc.slave.K_p))
    return K_m + K_f * K_p * K_s * (1.0 if math.isinf(k_e) else k_e / (K_s + k_e))


#: Contact with a stiff wall: the same push and stop as the stiffness sweep (the larger push), at T = 0 and at
#: case 1's T = 2 s, every law and wall stiffness; one run per cell (a constant push has no random draw).
CONTACT_DELAYS = (0.0, 2.0)
CONTACT_PUSH = PUSHES[-1]


def contact_scenario(law: str, k_e: float, delay: float, quick: bool) -> Scenario:
    # The run lasts the delay longer: the slave starts moving T after the push.
    sc = stiffness_scenario(law, k_e, CONTACT_PUSH, quick)
    return load("paper-1dof", {"controller": law, "channel.delay": delay, "wall.position": sc.wall.position,
                               "wall.stiffness": k_e, "operator.kind": "step", "operator.amplitude": [CONTACT_PUSH],
                               "duration": sc.duration + delay})


def contact_case(job: tuple[str, float, float, bool]) -> dict[str, float]:
    """One push into the wall (on a worker): ``(law, k_e, delay, quick)`` -> metrics.wall_contact of the
    slave joint's depth past the stop, and its largest torque; NaN where the run diverged."""
    law, k_e, delay, quick = job
    r = run_case(contact_scenario(law, k_e, delay, quick))
    if r.error:
        return {"max_depth": math.nan, "overshoot": math.nan, "bounces": math.nan, "max_torque": math.nan}
    # run_case measured the contact already (metrics.wall_contact of sweep.wall_depth).
    return {**{k: r.metrics[k] for k in ("max_depth", "overshoot", "bounces")},
            "max_torque": float(np.max(np.abs(r.series["u_s"])))}


def run_contact(quick: bool, jobs: int) -> dict[tuple[str, float, float], dict[str, float]]:
    """:func:`contact_case` for every law, wall stiffness and delay, on ``jobs`` processes."""
    items = [((law, k, T), (law, k, T, quick)) for T in CONTACT_DELAYS for law in STIFF_LAWS for k in STIFFNESSES]
    outs = _run_cases(contact_case, items, jobs, "contact")
    nan = {"max_depth": math.nan, "overshoot": math.nan, "bounces": math.nan, "max_torque": math.nan}
    return {o.key: (o.value if not o.error else nan) for o in outs}  # type: ignore[misc]


def explicit_stiffness_bound(sc: Scenario) -> float:
    """The stiffest wall the simulation itself integrates stably: semi-implicit Euler (shared/blocks/plant.py)
    on the slave's inertia ``m`` against an undamped spring ``k`` is stable for ``ω Ts < 2``, ``k < 4 m / Ts²``."""
    import pinocchio as pin

    robot = make_robot(sc.slave.robot, "slave.robot")
    m = float(pin.crba(robot.model, robot.data, robot.q0)[0, 0])
    return 4.0 * m / sc.dt ** 2


# --- figures -------------------------------------------------------------------------------------


class FigureLog:
    """Draws panels and records what was drawn (series, length, range) for ``figures.json``."""

    def __init__(self, out: Path, keep: dict[str, Figure] | None = None) -> None:
        self.out = out
        self.keep = keep
        self.entries: dict[str, dict[str, object]] = {}

    def draw(self, name: str, fig_no: int, s: dict[str, np.ndarray], title: str,
             panels: list[tuple[str, list[tuple[str, np.ndarray, str, str, str]]]],
             xlim: tuple[float, float] | None = None, notes: dict[int, str] | None = None) -> Path:
        """Draw one figure and log what it drew.

        Args:
            name: The PNG's file name.
            fig_no: The paper's figure number.
            s: The run's series (``t`` is the time axis).
            title: The figure's title, after "Fig. N (simulated): ".
            panels: ``(ylabel with its unit, [(series name, values (T,), label, color, style), ...])``
                per panel, top to bottom.
            xlim: A time window (a zoom); the panels then do not share the time axis.
            notes: Panel index -> a title over that panel (e.g. that it shows sensor noise only).
        """
        t = s["t"]
        fig, axes = plt.subplots(len(panels), 1, figsize=(10.5, 2.2 * len(panels) + 0.7), sharex=xlim is None,
                                 squeeze=False)
        drawn: dict[str, dict[str, float]] = {}
        step = max(1, len(t) // MAX_POINTS)
        for i, (ax, (ylabel, lines)) in enumerate(zip(axes[:, 0], panels, strict=True)):
            if notes and i in notes:
                ax.set_title(notes[i], fontsize=8, loc="left")
            for series, y, label, color, style in lines:
                tt, yy = t, y
                if xlim is not None:
                    keep = (t >= xlim[0]) & (t <= xlim[1])
                    tt, yy = t[keep], y[keep]
                    ax.set_xlim(*xlim)
                ax.plot(tt[::step], yy[::step], style, color=color, label=label, lw=1.0)
                stats = drawn.setdefault(series, {"points": 0, "min": math.inf, "max": -math.inf})
                stats["points"] += int(len(yy))
                if len(yy):
                    stats["min"] = min(stats["min"], float(np.min(yy)))
                    stats["max"] = max(stats["max"], float(np.max(yy)))
            ax.set_ylabel(ylabel, fontsize=8)
            ax.grid(alpha=0.3)
            legend_outside(ax)
            if xlim is not None:  # not shared: every panel shows its own time axis
                ax.set_xlabel("time (s)")
        axes[-1, 0].set_xlabel("time (s)")
        fig.suptitle(f"Fig. {fig_no} (simulated): {title}", fontsize=9)
        path = save(fig, self.out / name, dpi=100, keep=self.keep)
        self.entries[name] = {"figure": fig_no, "caption": CAPTIONS[fig_no][1], "case": CAPTIONS[fig_no][0],
                              "series": drawn}
        return path


def _j(a: np.ndarray, j: int) -> np.ndarray:
    return a[:, j]


def draw_paper_figures(runs: dict[tuple[str, str], Result], out: Path,
                       keep: dict[str, Figure] | None = None) -> dict[str, dict[str, object]]:
    """Figs. 3–6 and 8–14 from the ``exact`` runs (``keep``: the Figures, left open, by file name)."""
    log = FigureLog(out, keep)
    for fig_no, case_key in ((3, "1dof-T0"), (4, "1dof-T2")):
        s = runs[(case_key, "exact")].series
        T = "T = 0" if fig_no == 3 else "T = 2 s"
        reason = no_contact_reason(s, runs[(case_key, "exact")].scenario.wall.enabled)
        log.draw(f"fig{fig_no:02d}.png", fig_no, s, f"case 1, master, slave and estimates, {T}", [
            ("position (rad)", [("q_m", _j(s["q_m"], 0), "master $q_m$", MASTER, "-"),
                                ("q_s", _j(s["q_s"], 0), "slave $q_s$", SLAVE, "-")]),
            ("velocity (rad/s)", [("dq_m", _j(s["dq_m"], 0), "master", MASTER, "-"),
                                  ("dq_s", _j(s["dq_s"], 0), "slave (sensor)", SLAVE, "-"),
                                  ("dq_hat", _j(s["dq_hat"], 0), "observer", EST1, "--")]),
            ("acceleration (rad/s²)", [("ddq_m", _j(s["ddq_m"], 0), "master", MASTER, "-"),
                                       ("ddq_s", _j(s["ddq_s"], 0), "slave (sensor)", SLAVE, "-"),
                                       ("ddq_hat", _j(s["ddq_hat"], 0), "observer", EST1, "--")]),
            (f"force ({force_unit(s['f_e'].shape[1])})", [
                ("f_e_true", _j(s["f_e_true"], 0), "contact $f_e$", SLAVE, "-"),
                ("f_h", _j(s["f_h"], 0), "operator $f_h$", MASTER, "-")]),
        ], notes=None if reason is None else {3: f"{reason}: the contact force $f_e$ is 0"})
    s = runs[("1dof-T2", "exact")].series
    log.draw("fig05.png", 5, s, "case 1, control signals, T = 2 s", [
        ("master $u_m$ (N m)", [("u_m", _j(s["u_m"], 0), "$u_m$", MASTER, "-")]),
        ("slave $u_s$ (N m)", [("u_s", _j(s["u_s"], 0), "$u_s$", SLAVE, "-")]),
    ])
    log.draw("fig06.png", 6, s, "case 1, estimation errors, T = 2 s", [
        ("velocity error (rad/s)", [("dq_hat-dq_s", _j(s["dq_hat"] - s["dq_s"], 0), "observer − true", EST1, "-")]),
        ("acceleration error (rad/s²)", [("ddq_hat-ddq_s", _j(s["ddq_hat"] - s["ddq_s"], 0), "observer − true",
                                          EST1, "-")]),
    ])

    s = runs[("2dof-T2", "exact")].series
    n = s["q_m"].shape[1]
    T2 = "T = 2 s"
    reason = no_contact_reason(s, runs[("2dof-T2", "exact")].scenario.wall.enabled)
    log.draw("fig08.png", 8, s, f"case 2, positions and contact force, {T2}", [
        *[(f"joint {j + 1} position (rad)", [("q_m", _j(s["q_m"], j), "master", MASTER, "-"),
                                    ("q_s", _j(s["q_s"], j), "slave", SLAVE, "-"),
                                    ("q_s_meas", _j(s["q_s_meas"], j), "encoder", EST2, ":")]) for j in range(n)],
        (f"contact force, x ({force_unit(s['f_e'].shape[1])})", [
            ("f_e_true", _j(s["f_e_true"], 0), "$f_e$ x", SLAVE, "-"),
            ("f_e_echo", _j(s["f_e_echo"], 0), "$f_e^d$ at master", MASTER, "--")]),
    ], notes=None if reason is None else {n: f"{reason}: $f_e^d$ is the force sensor's noise only"})
    log.draw("fig09.png", 9, s, f"case 2, velocities, {T2}", [
        (f"joint {j + 1} velocity (rad/s)", [("dq_m", _j(s["dq_m"], j), "master", MASTER, "-"),
                                    ("dq_s", _j(s["dq_s"], j), "slave (sensor)", SLAVE, "-"),
                                    ("dq_hat", _j(s["dq_hat"], j), "observer", EST2, "--")]) for j in range(n)])
    t_zoom = _zoom_window(s)
    log.draw("fig10.png", 10, s, f"case 2, accelerations, {T2}", [
        *[(f"joint {j + 1} acceleration (rad/s²)", [("ddq_m", _j(s["ddq_m"], j), "master", MASTER, "-"),
                                       ("ddq_s", _j(s["ddq_s"], j), "slave (sensor)", SLAVE, "-"),
                                       ("ddq_hat", _j(s["ddq_hat"], j), "observer", EST2, "--")]) for j in range(n)],
    ])
    _zoom_inset(log, s, t_zoom)
    log.draw("fig11.png", 11, s, f"case 2, control signals, {T2}", [
        ("master $u_m$ (N m)", [("u_m", _j(s["u_m"], j), f"$u_m$[{j + 1}]", shade(MASTER, j), dash(j))
                                for j in range(n)]),
        ("slave $u_s$ (N m)", [("u_s", _j(s["u_s"], j), f"$u_s$[{j + 1}]", shade(SLAVE, j), dash(j))
                               for j in range(n)]),
    ])
    log.draw("fig12.png", 12, s, f"case 2, slave velocity and its estimation error, {T2}", [
        *[(f"joint {j + 1} velocity (rad/s)", [("dq_s", _j(s["dq_s"], j), "slave", SLAVE, "-"),
                                      ("dq_hat", _j(s["dq_hat"], j), "observer", EST2, "--")]) for j in range(n)],
        ("velocity error (rad/s)", [("dq_hat-dq_s", _j(s["dq_hat"] - s["dq_s"], j), f"joint {j + 1}",
                                     shade(EST2, j), dash(j)) for j in range(n)]),
    ])
    for fig_no, key, T in ((13, "2dof-sine", "T = 250 ms"), (14, "2dof-random", "T = 500 ms")):
        s = runs[(key, "exact")].series
        kind = "sinusoidal" if fig_no == 13 else "random"
        log.draw(f"fig{fig_no}.png", fig_no, s, f"case 2, {kind} $f_h$, {T}", [
            *[(f"joint {j + 1} position (rad)", [("q_m", _j(s["q_m"], j), "master", MASTER, "-"),
                                        ("q_s", _j(s["q_s"], j), "slave", SLAVE, "-")]) for j in range(n)],
            ("velocity (rad/s)", [("dq_s", _j(s["dq_s"], j), f"slave [{j + 1}]", shade(SLAVE, j), dash(j))
                                  for j in range(n)]
             + [("dq_hat", _j(s["dq_hat"], j), f"observer [{j + 1}]", shade(EST2, j), dash(j + 2))
                for j in range(n)]),
            ("velocity est. error (rad/s)", [("dq_hat-dq_s", _j(s["dq_hat"] - s["dq_s"], j), f"joint {j + 1}",
                                              shade(EST2, j), dash(j)) for j in range(n)]),
        ])
    return log.entries


def _zoom_window(s: dict[str, np.ndarray]) -> tuple[float, float]:
    # Fig. 10's bottom: a zoomed view of the acceleration estimate, here one second in the push.
    t = s["t"]
    pushing = np.flatnonzero(np.any(s["f_h"] != 0, axis=1))
    t0 = float(t[pushing[0]]) + 1.0 if pushing.size else float(t[len(t) // 2])
    return (t0, min(t0 + 1.0, float(t[-1])))


def _zoom_inset(log: FigureLog, s: dict[str, np.ndarray], window: tuple[float, float]) -> None:
    # The zoom goes in a figure of its own, part of Fig. 10 (fig10_zoom.png).
    n = s["q_m"].shape[1]
    log.draw("fig10_zoom.png", 10, s, f"case 2, acceleration, zoom {window[0]:.1f}–{window[1]:.1f} s", [
        (f"joint {j + 1} acceleration (rad/s²)", [("ddq_s", _j(s["ddq_s"], j), "slave (sensor)", SLAVE, "-"),
                                     ("ddq_hat", _j(s["ddq_hat"], j), "observer", EST2, "--")]) for j in range(n)],
        xlim=window)


def draw_feedforward(runs: dict[tuple[str, str], Result], out: Path,
                     keep: dict[str, Figure] | None = None) -> dict[str, object]:
    """Tracking error ``q_s − K_p q_m(t − T)`` with eq. 9 exact and as printed, one panel per case
    (``keep``: the Figure, left open, under its file name)."""
    fig, axes = plt.subplots(len(CASES), 1, figsize=(10.5, 2.1 * len(CASES) + 0.7), squeeze=False)
    drawn = {}
    for ax, case in zip(axes[:, 0], CASES, strict=True):
        key, positive = case.key, False
        for ff, color in (("exact", "tab:red"), ("paper", "tab:gray")):
            r = runs[(key, ff)]
            if r.error:
                ax.text(0.02, 0.8, f"{ff}: {r.error}", transform=ax.transAxes, fontsize=7)
                continue
            s = r.series
            shift = int(round(r.scenario.channel.delay / r.scenario.dt))
            e = np.linalg.norm(s["q_s"] - delayed(s["q_m"], shift), axis=1)
            step = max(1, len(e) // MAX_POINTS)
            ax.plot(s["t"][::step], e[::step], color=color, lw=0.9, label=f"eq. 9 {ff}")
            drawn[f"{key}/{ff}"] = {"points": int(len(e)), "max": float(np.max(e))}
            positive = positive or bool(np.max(e) > 0)
        if positive:
            ax.set_yscale("log")
        else:  # a run no longer than T: the delayed reference has not started, a log axis shows nothing
            ax.text(0.02, 0.5, "the error is 0 at every sample", transform=ax.transAxes, fontsize=7)
        ax.set_ylabel("$|q_s - q_m(t-T)|$ (rad)", fontsize=8)
        ax.set_title(case.label, fontsize=8, loc="left")
        ax.set_xlabel("time (s)", fontsize=8)  # the cases differ in length: each panel has its own time axis
        ax.grid(alpha=0.3)
        legend_outside(ax)
    fig.suptitle("|q_s − q_m(t − T)| (rad): eq. 9 with f_h^d (exact) and without (as printed)", fontsize=9)
    save(fig, out / "feedforward.png", dpi=100, keep=keep)
    return {"caption": "Tracking error with both feed-forwards of eq. 9, every case", "series": drawn}


def draw_llewellyn(out: Path, keep: dict[str, Figure] | None = None) -> dict[str, object]:
    """``L(ω)`` of eq. 39 with Table 1's gains at ``T = 0.365 s`` and the paper's ``T = 2 s``
    (``keep``: the Figure, left open, under its file name)."""
    sc = load("paper-1dof-delay")
    g = stability.gains_of(sc)[0]
    tm, _ = stability.t_max(g, sc.llewellyn_band_hz)
    w = np.linspace(0.01, 2 * math.pi * 10.0, 4000)
    fig, ax = plt.subplots(figsize=(9, 3.2))
    drawn = {}
    for T, color in ((tm, "tab:blue"), (2.0, "tab:red")):
        L = stability.margin(g, w, T)
        ax.plot(w / (2 * math.pi), L, color=color, lw=1.0, label=f"T = {T:.3g} s")
        drawn[f"T={T:.3g}"] = {"points": int(len(L)), "min": float(L.min()), "max": float(L.max())}
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("frequency (Hz)")
    # L(ω) is a ratio of impedances (the passive term: C̄_m C̄_s ω² over the slave's impedance squared).
    ax.set_ylabel("L(ω), eq. 39 (dimensionless)")
    ax.set_title("Llewellyn margin, Table 1 gains: ≥ 0 certifies absolute stability", fontsize=9)
    legend_outside(ax)
    ax.grid(alpha=0.3)
    save(fig, out / "llewellyn.png", dpi=100, keep=keep)
    return {"caption": "Eq. 39 on [0, 10] Hz for Table 1", "series": drawn}


# --- results.md ----------------------------------------------------------------------------------


def case_metrics(r: Result) -> dict[str, object]:
    """The numbers of the results table for one run."""
    if r.error:
        return {"error": r.error}
    m, s = r.metrics, r.series
    E = channel_energy(s, r.scenario.dt)
    shift = int(round(r.scenario.channel.delay / r.scenario.dt))
    e = s["q_s"] - delayed(s["q_m"], shift)
    n = s["q_m"].shape[1] if s["q_m"].ndim == 2 else 1
    after = s["t"] >= s["t"][0] + 1.0  # the settling time of metrics.compute
    free = after & ~M.in_contact(s)
    return {
        "tracking_nrmse": m["tracking_nrmse"], "tracking_nrmse_free": m["tracking_nrmse_free"],
        "tracking_max_error": m["tracking_max_error"], "tracking_rmse": m["tracking_rmse"],
        "vel_rmse_obs": max(m["velocity_rmse_observer"]), "vel_rmse_fd": max(m["velocity_rmse_fd"]),
        "acc_rmse_obs": max(m["acceleration_rmse_observer"]), "obs_conv_s": m["observer_convergence_s"],
        "obs_gates_s": m["observer_gates_s"],
        "manifold_rms": m["manifold_rms"], "max_torque_slave": m["max_torque_slave"],
        "max_torque_master": float(np.max(np.abs(s["u_m"]))), "contact_time_s": m["contact_time_s"],
        "energy_min": float(E.min()), "energy_final": float(E[-1]),
        "slave_peak": float(np.max(np.abs(s["q_s"]))), "master_peak": float(np.max(np.abs(s["q_m"]))),
        "error_last_quarter": float(np.sqrt(np.mean(e[-len(e) // 4:] ** 2))),
        "error_first_half": float(np.sqrt(np.mean(e[: len(e) // 2] ** 2))),
        # Sample-to-sample change relative to the signal's RMS: comparable across robots and units.
        "u_s_roughness": _roughness(s["u_s"]), "u_m_roughness": _roughness(s["u_m"]),
        "chattering_rms": max(m["chattering_rms"]), "chattering_share": max(m["chattering_share"]),
        # The observer's velocity error's mean (worse joint), after the settling second: is it centred?
        "vel_err_mean_obs": float(np.max(np.abs(np.mean((s["dq_hat"] - s["dq_s"])[after], axis=0)))),
        "master_bounce": _bounce(s), "transparency_nrmse": float(m.get("transparency_nrmse", math.nan)),
        **{f"{k}_free": v for k, v in M.derivative_tracking(s, K_p=matrix(r.scenario.slave.K_p, n, "slave.K_p"),
                                                              delay_s=r.scenario.channel.delay, dt=r.scenario.dt,
                                                              mask=free).items()},
        **{f"onset_{k}": v for k, v in M.contact_onset(s, r.scenario.dt).items()},
        "obs_band": m["observer_band"], "dq_s_rms": float(np.sqrt(np.mean(s["dq_s"] ** 2))),
        **{f"vel_err_peak_{k}": v for k, v in M.velocity_error_peaks(s).items()},
        "duration_s": float(s["t"][-1] - s["t"][0] + r.scenario.dt),
    }


def _roughness(u: np.ndarray) -> float:
    rms = float(np.sqrt(np.mean(u ** 2)))
    return float(np.sqrt(np.mean(np.diff(u, axis=0) ** 2))) / rms if rms > 0 else float("nan")


def _bounce(s: dict[str, np.ndarray]) -> float:
    """Largest master speed while the operator applies no force and a contact force is reflected:
    the "bouncing on the master side" the paper reports (Section 4.2)."""
    idle = ~np.any(s["f_h"] != 0, axis=1) & np.any(s["f_e_echo"] != 0, axis=1)
    return float(np.max(np.abs(s["dq_m"][idle]))) if idle.any() else 0.0


def _f(v: object, digits: int = 4) -> str:
    if isinstance(v, float):
        return "—" if not math.isfinite(v) else f"{v:.{digits}g}"
    return str(v)


def llewellyn_facts() -> dict[str, object]:
    """Eq. 39 for both tables, at the paper's delays."""
    out = {}
    for key, name in (("table1", "paper-1dof-delay"), ("table2", "paper-2dof-contact")):
        sc = load(name)
        joints = stability.gains_of(sc)
        rep = stability.check(joints, sc.llewellyn_band_hz, 2.0)
        g = joints[0]
        w = np.linspace(1e-3, 2 * math.pi * sc.llewellyn_band_hz, 20001)
        L2 = stability.margin(g, w, 2.0)
        low = math.sqrt(g.C_bar_m * g.C_bar_s / (g.k_p * g.k_f * g.K_bar_s ** 2))
        out[key] = {"t_max_s": rep.t_max_s, "worst_hz": rep.worst_hz, "band_hz": sc.llewellyn_band_hz,
                    "holds_at_2s": rep.holds, "min_L_at_2s": float(L2.min()),
                    "argmin_hz_at_2s": float(w[int(np.argmin(L2))] / (2 * math.pi)), "low_freq_bound_s": low,
                    "holds_at": {T: stability.check(joints, sc.llewellyn_band_hz, T).holds for T in (0.25, 0.5, 2.0)},
                    "t_max_1hz_s": stability.check(joints, 1.0, 2.0).t_max_s}
    return out


def provenance() -> str:
    """The code the results come from: the checkout's commit, marked when its code (not the docs this
    writes) has uncommitted changes; outside a checkout, the installed package's version."""
    root = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], capture_output=True, text=True, cwd=root, check=False).stdout.strip()
        except OSError:
            return ""

    commit = git("rev-parse", "--short", "HEAD")
    if not commit:
        from importlib.metadata import PackageNotFoundError, version

        try:
            return f"teleop-lab {version('teleop-lab')}"
        except PackageNotFoundError:
            return "unknown"
    code = ["shared", "master_app", "slave_app", "netem", "web", "pyproject.toml"]
    dirty = git("status", "--porcelain", "--untracked-files=no", "--", *code)
    return f"{commit} with uncommitted changes" if dirty else commit


def write_results(runs: dict[tuple[str, str], Result], figs: dict[str, dict[str, object]], path: Path,
                  quick: bool, seeds: dict[tuple[str, str], dict[str, seedstats.Interval]],
                  stiffness: dict[tuple[str, float], dict[str, float]], seed_count: int,
                  contact: dict[tuple[str, float, float], dict[str, float]]) -> None:
    cm = {k: case_metrics(r) for k, r in runs.items()}
    ll = llewellyn_facts()
    commit = provenance()
    L: list[str] = []
    add = L.append
    add("# Reproducing González et al. 2016 in simulation")
    add("")
    add(f"Generated by `teleop reproduce{' --quick' if quick else ''}` (code at commit `{commit}`); figures in "
        "`docs/figures/`, the data behind each in `docs/figures/figures.json`. Everything here is simulation: "
        "the paper's rig is replaced by the models of `shared/robots.py`, a 17-bit encoder, a noisy force sensor "
        "and a seeded virtual operator (docs/paper-reading.md lists every reading of the paper this rests on). The "
        "controller is the paper's (`ismc`: eq. 3 master, eq. 8–11 slave, super-twisting observer eq. 41–45).")
    add("")
    add("## Metrics per case")
    add("")
    add("Tracking error is `q_s − K_p q_m(t − T)` (the evaluation knows `T`; the controllers do not), after 1 s; "
        "NRMSE divides its RMS by the RMS of the reference; *free* leaves out samples in contact (where the wall "
        "holds the slave back on purpose). Velocity RMSE is against the simulator's true velocity (worst joint). "
        "Channel energy: `∫ −(τ_m·q̇_m + τ_s·q̇_s) dt` at the two ports (a passivity observer's reading, "
        "`shared/analysis/metrics.py`); negative means the controllers put energy in. *u_s chatter share*: the "
        f"slave torque's part above its {M.CHATTER_WINDOW_S * 1e3:g} ms moving average, as a share of its RMS "
        "(worse joint; 0 smooth, 1 all switching). *obs conv*: the time after which the observer's velocity error "
        "stays within 3 encoder counts per sample (`3Δ/Ts`) up to the first contact (`observer_convergence_s`). "
        "*f_h vs κ f_e^d NRMSE*: the operator's force at the master port against the slave's measured contact "
        "force as it reached the master, scaled by `K_f`, while that force comes from a contact "
        "(`metrics.force_transparency`; 0 would be a hand that meets exactly the scaled wall).")
    add("")
    cols = [("tracking_nrmse", "NRMSE"), ("tracking_nrmse_free", "NRMSE free"), ("tracking_max_error", "max err (rad)"),
            ("vel_rmse_obs", "vel RMSE obs"), ("vel_rmse_fd", "vel RMSE FD"), ("acc_rmse_obs", "acc RMSE obs"),
            ("obs_conv_s", "obs conv (s)"), ("manifold_rms", "I_e RMS"), ("max_torque_slave", "max |u_s|"),
            ("chattering_share", "u_s chatter share"), ("contact_time_s", "contact (s)"),
            ("transparency_nrmse", "f_h vs κ f_e^d NRMSE"),
            ("energy_min", "min energy (J)")]
    add("| case | eq. 9 | " + " | ".join(c for _, c in cols) + " |")
    add("|---|---|" + "---|" * len(cols))
    for case in CASES:
        for ff in ("exact", "paper"):
            m = cm[(case.key, ff)]
            if "error" in m:
                add(f"| {case.label} | {ff} | diverged: {m['error']} |" + " |" * (len(cols) - 1))
                continue
            add(f"| {case.label} | {ff} | " + " | ".join(_f(m[k]) for k, _ in cols) + " |")
    add("")

    def g(key: str, ff: str, metric: str) -> float:
        return float(cm[(key, ff)].get(metric, math.nan))  # type: ignore[arg-type]

    n = seed_count
    add(f"## Over {n} seeds")
    add("")
    add(f"The runs above are one draw of the operator's force and the sensors' noise. Every comparison below and in "
        f"the figures' sentences is made over seeds 0 … {n - 1} of each case (`--seeds`; each seed sets both the "
        "sensors' draws, `seed`, and the operator's random force, `operator.seed`; a sine or a push has no draw): "
        "the mean and its 95 % "
        "Student-t interval (`shared/analysis/seedstats.py`); a difference is said only where the two intervals "
        "separate, else *not resolved*. Velocity RMSE: the worse joint.")
    add("")
    add("| case | NRMSE free, eq. 9 exact | NRMSE free, as printed | vel RMSE observer | vel RMSE FD + 20 Hz |")
    add("|---|---|---|---|---|")
    for case in CASES:
        ex, pr = seeds[(case.key, "exact")], seeds[(case.key, "paper")]
        add(f"| {case.label} | {_iv(ex['tracking_nrmse_free'])} | {_iv(pr['tracking_nrmse_free'])} | "
            f"{_iv(ex['vel_rmse_obs'])} | {_iv(ex['vel_rmse_fd'])} |")
    add("")
    for case in CASES:
        ex, pr = seeds[(case.key, "exact")], seeds[(case.key, "paper")]
        ff = seedstats.compare_sentence("NRMSE free", "eq. 9 exact", ex["tracking_nrmse_free"], "as printed",
                                        pr["tracking_nrmse_free"])[0]
        obs = seedstats.compare_sentence("velocity RMSE", "the observer", ex["vel_rmse_obs"], "FD + 20 Hz",
                                         ex["vel_rmse_fd"])[0]
        add(f"- {case.label}: {ff} {obs[0].upper()}{obs[1:]}")
    add("")

    add("## The figures, one by one")
    add("")
    sentences = _figure_sentences(cm, g, seeds)
    for name in sorted(figs):
        meta = figs[name]
        add(f"- **Fig. {meta['figure']}** (`{name}`): paper caption: *{meta['caption']}* — "
            + sentences.get(name, "Content as captioned."))
    add("- `feedforward.png`: tracking error with eq. 9 exact and as printed, every case (see below).")
    add("- `llewellyn.png`: eq. 39's margin `L(ω)` for Table 1 at its `T_max` and at the paper's 2 s.")
    add("")
    add("## What the paper leaves out or gets wrong, and what the simulation shows")
    add("")
    add("### Eq. 9 drops `f_h^d`")
    add("")
    add("As printed, `Ψ = −C̄_m q̇_m^d − K̄_m q_m^d − K_f J^T f_e^dd`; the proof sets `Δf_h^d = −K_f f_e^dd`, true "
        "only while the operator applies no force. With `f_h^d` kept, `M̄_m⁻¹ Ψ` is the master's delayed "
        "acceleration exactly (eq. 5 delayed). Both were run on every case (`feedforward = \"exact\" | \"paper\"`):")
    add("")
    add("NRMSE out of contact (in contact the wall, not the feed-forward, sets the error):")
    add("")
    add("| case | NRMSE exact | NRMSE as printed | ratio | I_e RMS exact | I_e RMS as printed |")
    add("|---|---|---|---|---|---|")
    for case in CASES:
        a, b = g(case.key, "exact", "tracking_nrmse_free"), g(case.key, "paper", "tracking_nrmse_free")
        add(f"| {case.label} | {_f(a)} | {_f(b)} | {_f(b / a if a else math.nan, 3)} | "
            f"{_f(g(case.key, 'exact', 'manifold_rms'))} | {_f(g(case.key, 'paper', 'manifold_rms'))} |")
    add("")
    n_seeds = seed_count

    def nrmse(c: Case, ff: str) -> seedstats.Interval:
        return seeds[(c.key, ff)]["tracking_nrmse_free"]

    def ratio(c: Case) -> float:  # of the seeds' means
        a = nrmse(c, "exact").mean
        return nrmse(c, "paper").mean / a if a > 0 else math.nan

    def apart(c: Case) -> bool:
        return seedstats.compare_sentence("NRMSE free", "exact", nrmse(c, "exact"), "printed", nrmse(c, "paper"))[1]

    ratios = [ratio(c) for c in CASES if math.isfinite(ratio(c))]
    worst = max(CASES, key=lambda c: ratio(c) if math.isfinite(ratio(c)) else -1.0)
    same = [c.label for c in CASES if not apart(c)]

    def by_table(prefix: str) -> str:
        cs = [c for c in CASES if c.key.startswith(prefix) and math.isfinite(ratio(c))]
        if not cs:
            return "no case ran"
        rs = [ratio(c) for c in cs]
        span = f"{min(rs):.3g}×" if len(rs) == 1 else f"{min(rs):.3g}× to {max(rs):.3g}×"
        return (f"{span} the exact law's (means over {n_seeds} seeds); the intervals separate in "
                f"{sum(apart(c) for c in cs)} of its {len(cs)} cases")

    add(f"Over {n_seeds} seeds per case (the table of *Over {n_seeds} seeds* above), the printed eq. 9 changes the "
        f"mean free-motion tracking error by a factor {min(ratios):.3g} to {max(ratios):.3g}; the largest is in "
        f"{worst.label}. "
        + (f"In {'; '.join(same)} the seeds do not resolve a difference (the 95 % intervals overlap). " if same
           else "")
        + "The missing term `K_p M̄_m⁻¹ J^T f_h^d` enters the slave's sliding variable as a disturbance that "
        "`K_i ∫sign(I_e)` (eq. 10–11) works against. With Table 1's `k_i = 1` (case 1) the printed law's error is "
        f"{by_table('1dof')}; with Table 2's `K_i = diag(10, 35)` (case 2) it is {by_table('2dof')}. `K_i` is "
        "not varied here, so these runs do not say whether `K_i` is what makes the difference.")
    add("")
    add("### A slave heavier or lighter than its model (eq. 24, Prop. 2.3)")
    add("")
    add("Prop. 2.3 claims that with the nominal `M̂_s` in the law (eq. 24) the trajectories stay bounded and the "
        "integral sliding mode `I_e = 0` still arises in finite time. Each case below ran with the slave's true "
        f"inertia {', '.join(f'{m:+.0%}' for m in MISMATCHES)} off its model, over the same {n_seeds} seeds as the "
        "nominal runs (eq. 9 exact). *Bounded* is judged by the runs that did not diverge; the sliding mode by "
        "`I_e`'s RMS (after 1 s, outside holds) against the nominal's, which is not 0 either (the sampled, "
        "quantised loop's own floor): the claim is taken to hold where the mismatch's is not resolved above the "
        "nominal's.")
    add("")
    add("| case | slave inertia | runs not diverged | NRMSE free | I_e RMS |")
    add("|---|---|---|---|---|")
    for c in CASES:
        if c.key not in MISMATCH_CASES:
            continue
        for v in ["exact", *(f"mass{m:+.0%}" for m in MISMATCHES)]:
            iv = seeds[(c.key, v)]
            label = "as modelled" if v == "exact" else f"{v[4:]} off"
            add(f"| {c.label} | {label} | {iv['manifold_rms'].n} of {n_seeds} | {_iv(iv['tracking_nrmse_free'])} | "
                f"{_iv(iv['manifold_rms'])} |")
    add("")
    for c in CASES:
        if c.key not in MISMATCH_CASES:
            continue
        nominal = seeds[(c.key, "exact")]["manifold_rms"]
        for m in MISMATCHES:
            iv = seeds[(c.key, f"mass{m:+.0%}")]["manifold_rms"]
            bounded = iv.n == n_seeds
            apart = iv.resolved and nominal.resolved
            above, below = apart and iv.lo > nominal.hi, apart and iv.hi < nominal.lo
            verdict = ("matches Prop. 2.3" if bounded and not above else "differs from Prop. 2.3")
            add(f"- {c.label}, inertia {m:+.0%} off: {verdict}: {iv.n} of {n_seeds} runs bounded; I_e RMS "
                f"{_iv(iv)} against {_iv(nominal)} as modelled: "
                + ("resolved above it (the intervals separate)." if above else
                   "resolved below it (the intervals separate)." if below else
                   "not resolved from it (the intervals overlap)."))
    add("")
    add("### What the operator feels: the wall's stiffness through each law (Lawrence's `Z_t` against `Z_e`)")
    add("")
    sc0 = stiffness_scenario("ismc", STIFFNESSES[0], PUSHES[0], quick)
    kf = float(np.ravel(sc0.master.K_f)[0])
    kp = float(np.ravel(sc0.slave.K_p)[0])
    add(f"Case 1's 1-DOF pair at `T = 0`, its stop moved in to {sc0.wall.position:g} rad, pushed by a constant "
        f"`f_h` of {PUSHES[0]:g} N m and then, in a second run, {PUSHES[1]:g} N m ({sc0.duration:g} s each): the "
        "stiffness the operator feels is `K_t = Δf_h / Δq_m` at rest (`metrics.felt_stiffness`, the last "
        f"{1.0 if quick else 2.0:g} s of each run), the zero-frequency value of Lawrence's transmitted impedance "
        "`Z_t`. A transparent teleoperator gives the wall's `k_e` scaled by the law's force and position scaling, "
        f"`κ K_p k_e` (κ = `K_f` = {kf:g} for ismc and ismc-fd, 1 for the others; `K_p` = {kp:g}). Each cell: `K_t` "
        "(N m/rad) and `K_t / (κ K_p k_e)`; *transparent* means that ratio is within "
        f"{TRANSPARENT_WITHIN:.0%} of 1; *not at rest* that the master still moved by more than a tenth of "  # AT_REST
        "`Δq_m` over the tail.")
    add("")
    add("| law | " + " | ".join(f"k_e = {k:g}" for k in STIFFNESSES) + " |")
    add("|---|" + "---|" * len(STIFFNESSES))

    def ratio(law: str, k: float) -> float:  # K_t / (κ K_p k_e), κ as the law reflects force
        kappa = float(force_scale(stiffness_scenario(law, k, PUSHES[0], quick), 1)[0, 0])
        return stiffness[(law, k)]["K_t"] / (kappa * kp * k)

    def at_rest(law: str, k: float) -> bool:
        return stiffness[(law, k)]["unsettled"] <= AT_REST

    def cell(law: str, k: float) -> str:
        v = stiffness[(law, k)]
        if not math.isfinite(v["K_t"]):
            return "diverged"
        return f"{_f(v['K_t'], 3)} ({_f(ratio(law, k), 3)}{'' if at_rest(law, k) else ', not at rest'})"

    for law in STIFF_LAWS:
        add(f"| {law} | " + " | ".join(cell(law, k) for k in STIFFNESSES) + " |")
    model = [ismc_felt_stiffness(sc0, k) for k in STIFFNESSES]
    add("| ismc, eq. 3 + eq. 7 at rest | " + " | ".join(_f(m, 3) for m in model) + " |")
    add("")
    for law in STIFF_LAWS:
        ok = [k for k in STIFFNESSES if math.isfinite(stiffness[(law, k)]["K_t"]) and at_rest(law, k)
              and abs(ratio(law, k) - 1) <= TRANSPARENT_WITHIN]
        add(f"- {law}: transparent at k_e = {', '.join(f'{k:g}' for k in ok)} N m/rad." if ok else
            f"- {law}: transparent at none of k_e = {', '.join(f'{k:g}' for k in STIFFNESSES)} N m/rad.")
    gaps = [abs(stiffness[("ismc", k)]["K_t"] / m - 1) for k, m in zip(STIFFNESSES, model, strict=True)
            if math.isfinite(stiffness[("ismc", k)]["K_t"])]
    if gaps:
        add(f"- ismc against its statics (eq. 3 and eq. 7 at rest): the simulated `K_t` is within {max(gaps):.1%} "
            "of `K̄_m + K_f K_p K̄_s k_e / (K̄_s + k_e)` at every stiffness that ran. However stiff the wall, that "
            f"value stays below `K̄_m + K_f K_p K̄_s` = {ismc_felt_stiffness(sc0, math.inf):.3g} N m/rad, of which "
            f"{float(np.ravel(sc0.master.K_bar)[0]):g} is the master impedance's own `K̄_m`, felt in free motion too.")
    add("")
    _write_contact(add, contact, quick)
    _write_fd_and_coarse(add, seeds, quick, n_seeds)
    add("### Llewellyn's criterion (eq. 39) does not hold at the paper's own delay")
    add("")
    t1, t2 = ll["table1"], ll["table2"]
    add(f"With Table 1 (`C̄_m = 0.2, C̄_s = 0.15, k_f = 0.1, k_p = 1, K̄_s = 1.5`), on the band [0, "
        f"{t1['band_hz']:g}] Hz, eq. 39 holds only for `T ≤ {t1['t_max_s']:.3f} s` (set at "
        f"{t1['worst_hz']:.3g} Hz; the low-frequency bound `√(C̄_m C̄_s / (k_p k_f K̄_s²))` = "
        f"{t1['low_freq_bound_s']:.3f} s). At the paper's `T = 2 s`, `min L(ω)` = {t1['min_L_at_2s']:.4f} at "
        f"{t1['argmin_hz_at_2s']:.3g} Hz: not certified. And for any `T > 0` it fails at high enough frequency, "
        "since the first term swings to `−2 k_p k_f` while the passive term falls to 0 — it can only be "
        "certified on a named band.")
    add("")
    add(f"For Table 2 (the paper says its gains were *chosen according to* eq. 39): `T_max` = "
        f"{t2['t_max_s']:.3f} s on [0, {t2['band_hz']:g}] Hz; eq. 39 holds at 250 ms: {t2['holds_at'][0.25]}, "
        f"at 500 ms: {t2['holds_at'][0.5]}, at 2 s: {t2['holds_at'][2.0]}. On a 1 Hz band `T_max` = "
        f"{t2['t_max_1hz_s']:.3f} s. Table 2's slave (`M̄_s = 0.02`, `K̄_s = 2.5`) resonates near "
        f"{math.sqrt(2.5 / 0.02) / (2 * math.pi):.2f} Hz and its passive term falls above it, so the verdict "
        "depends on the band as much as on `T`; the paper names neither.")
    add("")
    m2 = cm[("1dof-T2", "exact")]
    sc1 = load("paper-1dof-delay")
    k_f, K_m, K_s = (float(v) for v in (sc1.master.K_f, sc1.master.K_bar, sc1.slave.K_bar))  # type: ignore[arg-type]
    k_w = sc1.wall.stiffness
    series_k = K_s * k_w / (K_s + k_w)  # the slave's impedance spring in series with the stop
    # C̄² > 4 M̄ K̄ for both impedances: no resonance of either (computed, not assumed).
    overdamped = all(float(c) ** 2 > 4 * float(mm) * float(k) for c, mm, k in (
        (sc1.master.C_bar, sc1.master.M_bar, sc1.master.K_bar), (sc1.slave.C_bar, sc1.slave.M_bar, sc1.slave.K_bar)))
    grows = m2.get("error_last_quarter", math.nan) > 1.5 * m2.get("error_first_half", math.nan)  # type: ignore[operator]
    add("What the closed loop actually does at `T = 2 s` (case 1): "
        + ("the error grows: " if grows else "it stays bounded and tracks the delayed master: ")
        + f"NRMSE {_f(m2.get('tracking_nrmse'))} ({_f(m2.get('tracking_nrmse_free'))} out of contact), slave peak "
        f"{_f(m2.get('slave_peak'))} rad, max `|u_s|` {_f(m2.get('max_torque_slave'))} N m, tracking-error RMS "
        f"{_f(m2.get('error_first_half'))} rad over the first half and {_f(m2.get('error_last_quarter'))} rad "
        "over the last quarter. The criterion is sufficient, not necessary: it asks the linear two-port of eq. 39 "
        "to be absolutely stable against *any* passive operator and environment, while the run has one of each. "
        "The loop the delay could destabilise is the force reflection through the stop: the slave's contact "
        "force reaches the master `T` later, moves it, and the master moves the slave `T` later again. At low "
        f"frequency its gain is `k_f k / K̄_m` with `k` the slave's impedance spring in series with the stop, "
        f"`K̄_s k_wall / (K̄_s + k_wall)` = {series_k:.2f} N m/rad: {k_f:g} × {series_k:.2f} / {K_m:g} = "
        f"{k_f * series_k / K_m:.2f}, and at most `k_f K̄_s / K̄_m` = {k_f * K_s / K_m:.2f} for any stop. "
        + ("Both impedances are overdamped (`C̄² > 4 M̄ K̄`, computed from the scenario), so no resonance lifts "
           "that gain at higher frequency; a small-gain argument (ours, not the paper's) then makes this loop "
           "stable for every `T` while the gain stays below 1, " if overdamped else
           "Not both impedances are overdamped (`C̄² > 4 M̄ K̄` fails for one), so a resonance can lift that gain "
           "at higher frequency and no small-gain argument is made here, ")
        + ("and the run agrees (its error does not grow). " if not grows else "and the run's error grows. ")
        + "The sweep (`teleop sweep`) runs the loop over delays for every controller, with `T_max` marked.")
    add("")
    add("### Table 2 and other values that had to be read or assumed")
    add("")
    for line in TABLE2_NOTES:
        add(f"- {line}")
    add("")
    add("## Per-figure numbers")
    add("")
    add("| figure | series | points | min | max |")
    add("|---|---|---|---|---|")
    for name in sorted(figs):
        for series, st in figs[name]["series"].items():  # type: ignore[union-attr]
            add(f"| {name} | `{series}` | {st['points']} | {_f(st['min'], 3)} | {_f(st['max'], 3)} |")
    add("")
    path.write_text("\n".join(L) + "\n")


TABLE2_NOTES = [
    "Table 2's text is garbled by the PDF extraction (`diag(0.` / `7, 0.87)`, `diag(1)` / `2 , 1.0)`, "
    "`diag(1)` / `1,1.02)`); read as `M̄_m = diag(0.7, 0.87)`, `C̄_m = diag(1.2, 1.0)`, "
    "`K̄_m = diag(1.1, 1.02)`. Any other reading (e.g. `C̄_m = diag(1, 2)`) changes eq. 39's verdict.",
    "`M̄_s` is not given for case 2: `M̄_s = M_s = diag(0.02, 0.06)` is taken. `K_f` is not given for case 2: "
    "Table 1's 0.1 is kept. The slave's physical damping in case 2 is not given: 0.05 N m s assumed.",
    "Units: Table 1 gives inertias in kg and rotary stiffness/damping in N/m, N·s/m; they are read as "
    "kg m², N m/rad, N m s/rad (a 1-DOF rotary joint).",
    "Section 4.2 lists `ε1 = 0.01, ε2 = 0.05 and ε2 = 0.01`; eq. 42 uses only `ε1, ε2`, so the third value "
    "(presumably `ε3`) is unused. The print of eq. 45 shifts the gate indices by one; eq. 41 and ref. [18] are "
    "followed.",
    "Not in the paper, chosen here: encoder resolution (17 bit), force-sensor noise, the operator's force "
    "(band-limited random for case 1, a 5 s push for Figs. 8–12 instead of the contact from 149 s to 154 s of a "
    "run whose length is not given, a 0.1 Hz ellipse for Fig. 13, 0.3 Hz band random for Fig. 14), the wall's "
    "position and stiffness, the torque limits.",
    "The master of case 1 has physical inertia 0.0006 and desired 0.0005: eq. 3 needs `f_h` (a force cell, "
    "as the paper says); case 2's master is virtual with `M̄_m = M_m` (Remark 1).",
]


def _write_contact(add: Callable[[str], None], contact: dict[tuple[str, float, float], dict[str, float]],
                   quick: bool) -> None:
    """The section on contact with stiff walls (:func:`run_contact`)."""
    sc = contact_scenario(STIFF_LAWS[0], STIFFNESSES[0], CONTACT_DELAYS[-1], quick)
    bound = explicit_stiffness_bound(sc)
    add("### Contact with a stiff wall: how deep, how far past rest, how often it bounces")
    add("")
    add(f"The stiffness sweep's stop (at {sc.wall.position:g} rad) and its larger push ({CONTACT_PUSH:g} N m from "
        f"t = 0), at T = {' and '.join(f'{T:g} s' for T in CONTACT_DELAYS)}, one run per cell (a constant push has "
        f"no random draw), {sc.duration - CONTACT_DELAYS[-1]:g} s plus the delay (`metrics.wall_contact`). Each "
        "cell: the deepest penetration past the stop and the *overshoot* (that depth minus the mean depth over the "
        "last second, where the slave came to rest), both in mrad, and the *bounces*: how often the contact was "
        "lost and made again after the first contact. Stiffer walls than these are not the controllers' test: "
        f"the simulation's own integrator (semi-implicit Euler on the slave's inertia at `Ts` = {sc.dt * 1e3:g} ms) "
        f"is stable against an undamped wall only below `4 m / Ts²` = {bound:.4g} N m/rad"
        + (f", and the stiffest here is {max(STIFFNESSES):g}." if max(STIFFNESSES) < bound else
           f", which the stiffest here, {max(STIFFNESSES):g}, exceeds: its cells measure the integrator too."))
    add("")
    add("| law | T (s) | " + " | ".join(f"k_e = {k:g}" for k in STIFFNESSES) + " |")
    add("|---|---|" + "---|" * len(STIFFNESSES))

    def cell(v: dict[str, float]) -> str:
        if not math.isfinite(v["bounces"]):
            return "diverged"
        return f"{v['max_depth'] * 1e3:.3g} / {v['overshoot'] * 1e3:.3g} / {int(v['bounces'])}"

    for T in CONTACT_DELAYS:
        for law in STIFF_LAWS:
            add(f"| {law} | {T:g} | " + " | ".join(cell(contact[(law, k, T)]) for k in STIFFNESSES) + " |")
    add("")
    for T in CONTACT_DELAYS:
        for law in STIFF_LAWS:
            cells = {k: contact[(law, k, T)] for k in STIFFNESSES}
            diverged = [k for k, v in cells.items() if not math.isfinite(v["bounces"])]
            ran = {k: int(v["bounces"]) for k, v in cells.items() if math.isfinite(v["bounces"])}
            bounced = [(k, b) for k, b in ran.items() if b > 0]
            calm = [k for k, b in ran.items() if b == 0]
            parts = []
            if bounced:
                parts.append("bounces at " + ", ".join(f"k_e = {k:g} ({b} time{'s' if b > 1 else ''})"
                                                       for k, b in bounced))
            if calm:
                parts.append("no bounce at any wall" if len(calm) == len(cells) else
                             "none at " + ", ".join(f"{k:g}" for k in calm))
            if diverged:
                parts.append("diverged at " + ", ".join(f"{k:g}" for k in diverged))
            add(f"- {law}, T = {T:g} s: " + "; ".join(parts) + ".")
    add("")


def _write_fd_and_coarse(add: Callable[[str], None], seeds: dict[tuple[str, str], dict[str, seedstats.Interval]],
                         quick: bool, n_seeds: int) -> None:
    """The section on ``ismc-fd`` against ``ismc`` over every case, and on the coarse encoders."""
    add("### The ISMC on finite differences (`ismc-fd`), and on coarse encoders")
    add("")
    add("`ismc-fd` is the same slave law fed by a backward difference of the encoder through a 20 Hz low-pass "
        "instead of the super-twisting observer (eq. 41–45). Every case ran with both over the same "
        f"{n_seeds} seeds (eq. 9 exact), and so did two cases on coarser encoders than the paper's 17 bits. The "
        "velocity columns compare the two estimators on the same encoder readings of the `ismc` runs, against "
        "the quantisation floor `Δ/(Ts√6)` (`Δ` one count: the RMS error of a backward difference whose two "
        "readings each carry an independent quantisation error, uniform over one count). A difference is "
        "said only where the intervals separate.")
    add("")
    add("| case | encoder | NRMSE free, ismc | NRMSE free, ismc-fd | I_e RMS, ismc | I_e RMS, ismc-fd | "
        "vel RMSE observer | vel RMSE FD + 20 Hz | floor `Δ/(Ts√6)` |")
    add("|---|---|---|---|---|---|---|---|---|")
    for case in CASES + COARSE_CASES:
        sc = scenario_of(case, "exact", quick)
        counts = sc.encoder.counts_per_rev
        floor = 2 * math.pi / counts / (sc.dt * math.sqrt(6))
        ob, fd = seeds[(case.key, "exact")], seeds[(case.key, "fd")]
        add(f"| {case.label} | {math.log2(counts):.3g} bit | {_iv(ob['tracking_nrmse_free'])} | "
            f"{_iv(fd['tracking_nrmse_free'])} | {_iv(ob['manifold_rms'])} | {_iv(fd['manifold_rms'])} | "
            f"{_iv(ob['vel_rmse_obs'])} | {_iv(ob['vel_rmse_fd'])} | {floor:.4g} |")
    add("")
    for case in CASES + COARSE_CASES:
        ob, fd = seeds[(case.key, "exact")], seeds[(case.key, "fd")]
        track = seedstats.compare_sentence("NRMSE free", "ismc", ob["tracking_nrmse_free"], "ismc-fd",
                                           fd["tracking_nrmse_free"])[0]
        line = f"- {case.label}: {track}"
        if case in COARSE_CASES:
            vel = seedstats.compare_sentence("velocity RMSE", "the observer", ob["vel_rmse_obs"], "FD + 20 Hz",
                                             ob["vel_rmse_fd"])[0]
            line += f" {vel[0].upper()}{vel[1:]}"
        add(line)
    add("")


def _iv(iv: seedstats.Interval) -> str:
    return f"{_f(iv.mean)} [{_f(iv.lo)}, {_f(iv.hi)}]" if iv.resolved else f"{_f(iv.mean)} (n = {iv.n})"


def _figure_sentences(cm: dict, g, seeds: dict) -> dict[str, str]:  # noqa: ANN001
    """One sentence per figure: what matches the paper's text and what does not.

    The verdicts are computed from the runs (which estimator is better, which case is smoother),
    not written in advance.
    """
    c1, c1d, c2 = "1dof-T0", "1dof-T2", "2dof-T2"

    def obs_vs_fd(key: str) -> str:
        o, f = g(key, "exact", "vel_rmse_obs"), g(key, "exact", "vel_rmse_fd")
        io, i_f = seeds[(key, "exact")]["vel_rmse_obs"], seeds[(key, "exact")]["vel_rmse_fd"]
        # Only what the intervals say: which error is lower over the seeds (the reason is not measured here).
        if io.resolved and i_f.resolved and io.hi < i_f.lo:
            verdict = "the observer's is the lower, as the paper's claim has it"
        elif io.resolved and i_f.resolved and i_f.hi < io.lo:
            verdict = ("finite differences + 20 Hz low-pass have the lower error, unlike the paper's claim that "
                       "the observer 'overcomes noisy measurements'")
        else:
            verdict = "not resolved (the intervals overlap)"
        return (f"observer velocity error {_f(o)} rad/s RMS against {_f(f)} for finite differences in this run; over "
                f"{io.n} seeds {_iv(io)} against {_iv(i_f)}: {verdict}")

    def contact(key: str) -> str:
        c = g(key, "exact", "contact_time_s")
        return (f"through {_f(c, 3)} s of contact with the stop" if c > 0 else
                "(this run is too short to reach the stop: no contact)")

    def chatter(key: str) -> str:
        share, rms = g(key, "exact", "chattering_share"), g(key, "exact", "chattering_rms")
        measured = (f"the slave torque's part above its {M.CHATTER_WINDOW_S * 1e3:g} ms moving average is "
                    f"{_f(rms)} N m RMS, {_f(share, 2)} of it (the worse joint; chattering-free means a share "
                    f"≤ {CHATTER_FREE_SHARE:g})")
        return (f"matches the paper's smooth control signals: {measured}" if share <= CHATTER_FREE_SHARE else
                f"differs: the paper's control signals show no chattering; here {measured}")

    def lies_on(key: str) -> str:
        # Position, velocity and acceleration of the slave against the delayed master's, out of contact.
        parts = [(what, g(key, "exact", metric)) for what, metric in (
            ("position", "tracking_nrmse_free"), ("velocity", "velocity_nrmse_free"),
            ("acceleration", "acceleration_nrmse_free"))]
        on = [w for w, v in parts if v <= LIES_ON_NRMSE]
        off = [w for w, v in parts if not v <= LIES_ON_NRMSE]
        numbers = ", ".join(f"{w} {_f(v)}" for w, v in parts)

        def words(names: list[str]) -> str:
            return " and ".join([", ".join(names[:-1]), names[-1]] if len(names) > 1 else names)

        head = (f"matches: the slave's {words(on)} {'lie' if len(on) > 1 else 'lies'} on the master's" if on else
                "differs: none of the slave's position, velocity and acceleration lies on the master's")
        tail = f"; differs: its {words(off)} {'do' if len(off) > 1 else 'does'} not" if on and off else ""
        return (f"{head}{tail} (NRMSE out of contact: {numbers}; lying on means ≤ {LIES_ON_NRMSE:g})")

    def tracks_velocity(key: str) -> str:
        v = g(key, "exact", "velocity_nrmse_free")
        verdict = "matches" if v <= LIES_ON_NRMSE else "differs"
        return (f"{verdict}: the slave's velocity against the delayed master's has NRMSE {_f(v)} out of contact "
                f"(tracking means ≤ {LIES_ON_NRMSE:g})")

    def estimate_on_truth(key: str) -> str:
        e, rms = g(key, "exact", "vel_rmse_obs"), g(key, "exact", "dq_s_rms")
        ratio = e / rms if rms > 0 else float("nan")
        return (f"the observer's estimate {'lies' if ratio <= LIES_ON_NRMSE else 'does not lie'} on the true "
                f"velocity (error RMS {_f(ratio, 3)} of the velocity's RMS; lying on means ≤ {LIES_ON_NRMSE:g})")

    def onset(key: str) -> str:
        true, hat, lag = (g(key, "exact", f"onset_{k}") for k in ("peak_true", "peak_hat", "lag_s"))
        if not true > 0:
            return "No contact in this run: the contact onset is not judged"
        verdict = (f"the estimate smooths over the jump (its peak below {SMOOTHED_PEAK:g} of the true one)"
                   if hat < SMOOTHED_PEAK * true else
                   f"the estimate follows the jump (its peak at least {SMOOTHED_PEAK:g} of the true one)")
        return (f"In the first 50 ms of contact the true acceleration peaks at {_f(true)} rad/s², the "
                f"observer's estimate at {_f(hat)} rad/s², {_f(abs(lag) * 1e3, 3)} ms "
                f"{'earlier' if lag < 0 else 'later'}: {verdict}")

    def peaking(key: str) -> str:
        free, hit, band = (g(key, "exact", k) for k in ("vel_err_peak_free", "vel_err_peak_contact", "obs_band"))
        verdict = ("matches: the velocity estimate shows no peaking" if free <= band else
                   "differs: the velocity estimate peaks")
        after = f"; from the first contact on it reaches {_f(hit)} rad/s" if hit == hit else ""
        return (f"{verdict} (its largest error before the first contact is {_f(free)} rad/s against the band of 3 "
                f"encoder counts per sample, {_f(band)} rad/s; no peaking means within the band{after})")

    def follows(key: str) -> tuple[str, str]:
        ok = g(key, "exact", "tracking_nrmse_free") <= LIES_ON_NRMSE
        return ("matches", "follows") if ok else ("differs", "does not follow")

    def in_contact(key: str) -> str:
        free, both = g(key, "exact", "tracking_nrmse_free"), g(key, "exact", "tracking_nrmse")
        return ("As the paper remarks, the delay costs most in contact: the error with contact counted is the larger "
                "(the master keeps moving for `2T` before the stop's force reaches it)." if both > free else
                "Unlike the paper's remark, the error with contact counted is not the larger.")

    def centred(key: str) -> str:
        mean, rms = g(key, "exact", "vel_err_mean_obs"), g(key, "exact", "vel_rmse_obs")
        verdict = "matches" if abs(mean) <= 0.1 * rms else "differs"
        return (f"{verdict}: the velocity error is centred at zero (its mean {_f(mean)} rad/s against its RMS "
                f"{_f(rms)}; centred means |mean| ≤ 0.1 RMS)")

    r1, r2 = g(c1d, "exact", "u_s_roughness"), g(c2, "exact", "u_s_roughness")
    smoother = ("matches: case 2's slave control is smoother than case 1's, as the paper says" if r2 < r1 else
                "differs: the paper finds case 2's slave control smoother than case 1's; here it is not")
    return {
        "fig03.png": f"{lies_on(c1)}; the loop stays stable {contact(c1)}; {obs_vs_fd(c1)}.",
        "fig04.png": (f"{follows(c1d)[0]}: with `T = 2 s` the slave {follows(c1d)[1]} the master's motion 2 s later "
                      f"(NRMSE {_f(g(c1d, 'exact', 'tracking_nrmse_free'))} out of contact, "
                      f"{_f(g(c1d, 'exact', 'tracking_nrmse'))} with contact counted, where the stop holds the "
                      f"slave back on purpose; following means ≤ {LIES_ON_NRMSE:g} out of contact) and stays "
                      f"stable {contact(c1d)}. {in_contact(c1d)}"),
        "fig05.png": (f"{chatter(c1d)}; max `|u_s|` {_f(g(c1d, 'exact', 'max_torque_slave'))} N m, max `|u_m|` "
                      f"{_f(g(c1d, 'exact', 'max_torque_master'))} N m. The paper's signals also carry the "
                      f"rig's measurement noise; here the master's state is exact."),
        "fig06.png": (f"{centred(c1d)}; once the observer's gates are open "
                      f"({_f(g(c1d, 'exact', 'obs_gates_s'), 3)} s) the errors are: velocity "
                      f"{_f(g(c1d, 'exact', 'vel_rmse_obs'))} rad/s, acceleration "
                      f"{_f(g(c1d, 'exact', 'acc_rmse_obs'))} rad/s² RMS."),
        "fig08.png": (f"{follows(c2)[0]}: at `T = 2 s` the slave {follows(c2)[1]} the master's joints 2 s late "
                      f"(NRMSE out of contact {_f(g(c2, 'exact', 'tracking_nrmse_free'))}; following means ≤ "
                      f"{LIES_ON_NRMSE:g}), and the contact force, {_f(g(c2, 'exact', 'contact_time_s'), 3)} s of "
                      f"it, reaches the master through the channel's 2 s. Differs: the paper's contact is at "
                      f"149–154 s of a long manual run; here the first contact is at "
                      f"{_f(g(c2, 'exact', 'onset_onset_s'), 3)} s of a {_f(g(c2, 'exact', 'duration_s'), 3)} s run. "
                      f"'Estimated (black)' is drawn "
                      f"as the encoder's reading. The paper's 'bouncing' of the master when `f_e` arrives while "
                      f"the operator is idle: the master's speed then peaks at "
                      f"{_f(g(c2, 'exact', 'master_bounce'))} rad/s."),
        "fig09.png": (f"{tracks_velocity(c2)}; {estimate_on_truth(c2)}; {obs_vs_fd(c2)}."),
        "fig10.png": (f"the observer's acceleration error is {_f(g(c2, 'exact', 'acc_rmse_obs'))} rad/s² RMS; "
                      f"`fig10_zoom.png` is the bottom zoom. {onset(c2)}."),
        "fig10_zoom.png": "the zoomed bottom panel of Fig. 10: slave acceleration and its estimate over one second.",
        "fig11.png": (f"{chatter(c2)}. {smoother[0].upper()}{smoother[1:]} (sample-to-sample change of `u_s` "
                      f"relative to its RMS: {_f(r2)} in case 2, "
                      f"{_f(r1)} in case 1 at `T = 2 s`). The paper attributes the difference to the virtual "
                      f"master's noise-free signals; in simulation both masters' states are exact, so that cause "
                      f"is absent here, and what makes the difference here is not measured."),
        "fig12.png": (f"{peaking(c2)}; {obs_vs_fd(c2)}. "
                      f"Differs: the paper also plots a position error; it is not drawn here."),
        "fig13.png": (f"{follows('2dof-sine')[0]}: with a sinusoidal `f_h` and `T = 250 ms` the slave "
                      f"{follows('2dof-sine')[1]} the master's motion (NRMSE "
                      f"{_f(g('2dof-sine', 'exact', 'tracking_nrmse_free'))}; following means ≤ {LIES_ON_NRMSE:g}); "
                      f"{obs_vs_fd('2dof-sine')}. The "
                      f"caption's 'position and velocity estimation error' is drawn as the master/slave positions, "
                      f"the velocities with their estimate, and the velocity estimation error."),
        "fig14.png": (f"{follows('2dof-random')[0]}: with a random `f_h` and `T = 500 ms` the slave "
                      f"{follows('2dof-random')[1]} the master (NRMSE "
                      f"{_f(g('2dof-random', 'exact', 'tracking_nrmse_free'))}; following means ≤ {LIES_ON_NRMSE:g}); "
                      f"{obs_vs_fd('2dof-random')}."),
    }


def main(argv: list[str] | None = None) -> int:
    from teleop_lab.shared.scenario_flags import parser  # plain-text help; only the command line needs it

    ap = parser("teleop reproduce", __doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few seconds per case (CI)")
    ap.add_argument("--seeds", type=int, default=None,
                    help=f"seeds per case behind every comparison (default: {SEEDS}; 2 with --quick)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                    help="processes for the seeded runs (default: this machine's cores, %(default)s)")
    ap.add_argument("--out", type=Path, default=Path("docs"),
                    help="folder for results.md; figures go to OUT/figures (default: %(default)s)")
    args = ap.parse_args(argv)
    seed_count = args.seeds if args.seeds is not None else (2 if args.quick else SEEDS)
    if seed_count < 1:  # before anything runs or is written
        ap.error(f"--seeds {seed_count}: must be at least 1 (2 or more for an interval)")
    if args.jobs < 1:
        ap.error(f"--jobs {args.jobs}: must be at least 1")
    figdir = args.out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    runs = run_all(args.quick)
    ok = {k: r for k, r in runs.items() if k[1] == "exact"}
    if bad := [f"{k[0]}: {r.error}" for k, r in ok.items() if r.error]:
        print("error: a paper case diverged with eq. 9 exact: " + "; ".join(bad), file=sys.stderr)
        return 1
    figs = draw_paper_figures(runs, figdir)
    extra = {"feedforward.png": draw_feedforward(runs, figdir), "llewellyn.png": draw_llewellyn(figdir)}
    (figdir / "figures.json").write_text(json.dumps({**figs, **extra}, indent=2) + "\n")
    seeds = run_seeds(args.quick, seed_count, args.jobs)
    stiffness = run_stiffness(args.quick, args.jobs)
    contact = run_contact(args.quick, args.jobs)
    write_results(runs, figs, args.out / "results.md", args.quick, seeds, stiffness, seed_count, contact)
    print(f"wrote {len(figs) + len(extra)} figures to {figdir} and {args.out / 'results.md'}")
    return 0
