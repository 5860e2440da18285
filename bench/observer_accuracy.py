"""Accuracy and cost of the slave's velocity/acceleration estimators on a realistic encoder.

Open loop: ``q = A sin(2πft)`` sampled at ``Ts = 1 ms``, quantised to an encoder of ``bits``
counts/rev (``round(q/Δ)·Δ``, ``Δ = 2π/2^bits``), optionally with Gaussian noise added before the
quantiser. Each estimator starts from its ``initial_state(y0)`` (at rest: a wrong initial state),
runs 10 s, and is scored by the RMSE of velocity and acceleration over t ∈ [2 s, 10 s].

Closed loop: built-in scenarios run by ``teleop experiment``'s own ``run`` with the observer of
each form in the loop, 10 s each; the velocity error is against the simulator's truth, and the
finite-difference baseline is the one every slave computes alongside, on the same trajectory.

Run ``python bench/observer_accuracy.py``; it prints a markdown report and writes it to
``docs/observer.md``. Every sentence of its last section is made from a number of this run and the
criterion written next to it.
"""

from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # a plain `python bench/…` run, without the editable install

from bench.machine import describe  # noqa: E402
from teleop_lab.shared.blocks.observer import (  # noqa: E402
    Estimator,
    FiniteDifferenceEstimator,
    FiniteDifferenceParams,
    SuperTwistingObserver,
    SuperTwistingParams,
    levant_gains,
    levant_stage,
)

TS = 1e-3
DURATION, SKIP = 10.0, 2.0
# (encoder bits, amplitude rad, frequency Hz, noise std rad)
CASES = [
    (17, 0.9, 0.5, 0.0),
    (17, 0.5, 2.0, 0.0),
    (12, 0.9, 0.5, 0.0),
    (12, 0.5, 2.0, 0.0),
    (17, 0.9, 0.5, 1e-4),
    (17, 0.5, 2.0, 1e-4),
]


def signal(amp: float, freq: float, bits: int, noise: float, seed: int = 0):
    """True position, velocity, acceleration and the encoder reading, on the sample grid."""
    t = np.arange(round(DURATION / TS) + 1) * TS
    w = 2 * math.pi * freq
    q, v, a = amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w * w * np.sin(w * t)
    y = q + np.random.default_rng(seed).normal(0.0, noise, q.shape) if noise > 0 else q
    delta = 2 * math.pi / 2**bits
    return t, v, a, np.round(y / delta) * delta


def run(est: Estimator, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration estimates along ``y`` (steps × n), from ``initial_state(y[0])``."""
    dq, ddq = np.zeros_like(y), np.zeros_like(y)
    x = est.initial_state(y[0])
    for k in range(1, len(y)):
        x, e = est.step(x, y[k])
        dq[k], ddq[k] = e.dq, e.ddq
    return dq, ddq


FORMS: dict[str, dict] = {
    # name -> discretisation, gains (the paper's Table 1 or 2, else Levant's rule on the scenario's
    # observer.bounds) and whether the recovery gains act (implicit-cell only)
    "explicit, paper gains": {"discretization": "explicit", "paper": True},
    "implicit, paper gains": {"discretization": "implicit", "paper": True},
    "implicit, rule gains": {"discretization": "implicit"},
    "implicit-cell, rule gains, no recovery": {"discretization": "implicit-cell", "recovery": False},
    "implicit-cell, rule gains + recovery (default)": {"discretization": "implicit-cell"},
}
DEFAULT = "implicit-cell, rule gains + recovery (default)"
PAPER_FORM, NO_RECOVERY = "implicit, paper gains", "implicit-cell, rule gains, no recovery"
MAIN = list(FORMS)  # the forms of the tables; the bound sweep adds more below
#: The paper's observer gains: Table 1 (1-DOF, also the open loop's) and Table 2 (2-DOF).
PAPER_GAINS = {1: {"lam": (30.0, 75.0, 130.0), "alpha": (250.0, 150.0, 200.0)},
               2: {"lam": (25.0, 40.0, 90.0), "alpha": (385.0, 650.0, 900.0)}}
CLOSED = ["paper-1dof", "paper-2dof-sine", "paper-2dof-random", "coarse-2dof-random", "coarse-1dof-small"]
CLOSED_S = 10.0


def floor(bits: int) -> float:
    """RMS of the raw backward difference's error from quantisation alone: ``Δ / (Ts √6)``."""
    return 2 * math.pi / 2**bits / TS / math.sqrt(6)


def equal_raw(dq: np.ndarray, y: np.ndarray, sel: np.ndarray) -> float:
    """Share of the samples in ``sel`` where the encoder moved and ``dq`` is its raw backward difference."""
    bd = np.vstack([np.zeros((1, y.shape[1])), np.diff(y, axis=0)]) / TS
    moving = sel[:, None] & (bd != 0)
    return float(np.mean(np.abs(dq - bd)[moving] < 1e-9)) if moving.any() else float("nan")


def make_form(form: dict, n: int, cell: float) -> SuperTwistingObserver:
    """A form in open loop: the rule's gains on the default ``observer.bounds``, the recovery as the
    scenario default's (``recovery_counts`` quanta off the cell, Levant's rule on ``recovery_bound``)."""
    from teleop_lab.shared.scenario import ObserverConfig

    o = ObserverConfig()
    gains = PAPER_GAINS[1] if form.get("paper") else dict(zip(("lam", "alpha"), levant_gains(o.bounds), strict=True))
    recovery = {"far": 2 * cell * o.recovery_counts, "recovery": levant_stage(o.recovery_bound)}
    if form["discretization"] != "implicit-cell" or form.get("recovery") is False:
        recovery = {}
    return SuperTwistingObserver(SuperTwistingParams(discretization=form["discretization"], cell=cell, **gains,
                                                     **recovery), n, TS)


def form_overrides(form: dict, n: int) -> dict[str, object]:
    """The scenario settings of a form in the loop of an ``n``-joint scenario (its own bounds)."""
    over: dict[str, object] = {"observer.discretization": form["discretization"]}
    if form.get("paper"):
        over |= {f"observer.{k}": list(v) for k, v in PAPER_GAINS[2 if n > 1 else 1].items()}
    if form.get("recovery") is False:
        over["observer.recovery_bound"] = 0.0
    if "bounds" in form:
        over["observer.bounds"] = list(form["bounds"])
    return over


def open_loop() -> list[dict]:
    rows = []
    for i, (bits, amp, freq, noise) in enumerate(CASES):
        t, v, a, y = signal(amp, freq, bits, noise, seed=i)
        v, y = v[:, None], y[:, None]
        sel = t >= SKIP
        cell = math.pi / 2**bits
        row = {"case": (bits, amp, freq, noise), "floor": floor(bits), "forms": {}}
        for name, form in FORMS.items():
            dq, _ = run(make_form(form, 1, cell), y)
            row["forms"][name] = (float(np.sqrt(np.mean((dq - v)[sel] ** 2))), equal_raw(dq, y, sel))
        dq, _ = run(FiniteDifferenceEstimator(FiniteDifferenceParams(), 1, TS), y)
        row["forms"]["FD + 20 Hz LPF"] = (float(np.sqrt(np.mean((dq - v)[sel] ** 2))), equal_raw(dq, y, sel))
        rows.append(row)
    return rows


def closed_case(args: tuple[str, str]) -> dict:
    from teleop_lab.shared.experiment import SimulationError
    from teleop_lab.shared.experiment import run as run_experiment
    from teleop_lab.shared.scenario import load

    name, form_name = args
    n = 2 if load(name).slave.robot.kind == "2dof" else 1
    sc = load(name, {"duration": CLOSED_S, **form_overrides(FORMS[form_name], n)})
    try:
        r = run_experiment(scenario=sc)
    except SimulationError as exc:
        return {"name": name, "form": form_name, "error": str(exc)}
    s = r.series
    sel = s["t"] >= SKIP
    bits = round(math.log2(sc.encoder.counts_per_rev))
    return {"name": name, "form": form_name, "bits": bits, "floor": floor(bits),
            "nrmse": float(r.metrics["tracking_nrmse"]),
            "vel": float(np.sqrt(np.mean((s["dq_hat"] - s["dq_s"])[sel] ** 2))),
            "fd": float(np.sqrt(np.mean((s["dq_fd"] - s["dq_s"])[sel] ** 2))),
            "equal_raw": equal_raw(s["dq_hat"], s["q_s_meas"], sel)}



SWEEP_L1 = (6.0, 8.0, 10.0, 12.0, 20.0, 40.0)  # |q̈| bounds tried for the default form, per scenario
RAW_LIMIT = 0.03  # the bound's criterion: = raw at most 3 % (the 5 % of tests/test_observer.py with a margin)


def sweep_form(L1: float) -> str:
    name = f"default, L1 = {L1:g}"
    FORMS.setdefault(name, {"discretization": "implicit-cell", "bounds": (L1, 1000.0, 10000.0), "sweep": True})
    return name


for _L1 in SWEEP_L1:  # at import, so that the pool's spawned workers know the sweep's forms too
    sweep_form(_L1)


def closed_loop() -> list[dict]:
    import multiprocessing as mp

    from tqdm import tqdm

    jobs = [(n, f) for n in CLOSED for f in list(FORMS) if not FORMS[f].get("sweep")]
    jobs += [(n, sweep_form(L1)) for n in CLOSED for L1 in SWEEP_L1]
    with mp.get_context("spawn").Pool(min(2, os.cpu_count() or 1)) as pool:
        return list(tqdm(pool.imap(closed_case, jobs), total=len(jobs), desc="closed loop", unit="run",
                         file=sys.stderr))


def chosen_bound(by: dict, name: str) -> float | None:
    """The sweep's criterion: the largest L1 whose run equals the raw difference in <= RAW_LIMIT."""
    ok = [L1 for L1 in SWEEP_L1 if "error" not in by[(name, sweep_form(L1))]
          and by[(name, sweep_form(L1))]["equal_raw"] <= RAW_LIMIT]
    return max(ok) if ok else None


def main() -> None:
    from teleop_lab.shared.scenario import ObserverConfig, load

    o = ObserverConfig()
    lam, alpha = levant_gains(o.bounds)
    lam_r, alpha_r = levant_stage(o.recovery_bound)
    ol, cl = open_loop(), closed_loop()
    forms = [*MAIN, FD_FORM]
    out = [
        "# Slave observer: accuracy",
        "",
        "Generated by `bench/observer_accuracy.py` on " + describe() + f", numpy {np.__version__}.",
        "",
        "Forms: the super-twisting step-by-step observer (eq. 41–45) discretised `explicit` (forward Euler), "
        "`implicit` (each stage's set-valued sign solved in closed form) and `implicit-cell` (implicit, the "
        "first stage taking the encoder reading as its quantisation cell `[y − Δ/2, y + Δ/2]`), and the "
        "finite-difference baseline (backward difference + 20 Hz first-order low-pass). *Paper gains*: "
        "Table 1's λ = 30, 75, 130, α = 250, 150, 200 (1-DOF, and the open loop), Table 2's λ = 25, 40, 90, "
        "α = 385, 650, 900 (2-DOF); the scenarios `examples/scenarios/paper-observer-1dof.toml`, "
        "`paper-observer-2dof.toml` run them. *Rule gains*: Levant's rule λ = 1.5 √L, α = 1.1 L on the "
        "scenario's `observer.bounds` (|q̈| rad/s², |q⃛| rad/s³, |q⁽⁴⁾| rad/s⁴; in open loop the default "
        f"{', '.join(f'{b:g}' for b in o.bounds)}: λ = {', '.join(f'{x:.1f}' for x in lam)}, "
        f"α = {', '.join(f'{x:g}' for x in alpha)}); L1 is the scenario's, chosen by the sweep below. "
        "*Recovery*: in a sample whose predicted position lies more than "
        f"`observer.recovery_counts` = {o.recovery_counts:g} counts outside the cell, the first stage uses "
        f"Levant's rule on `observer.recovery_bound` = {o.recovery_bound:g} rad/s² (λ1 = {lam_r:.1f}, "
        f"α1 = {alpha_r:g}). *The default*: implicit-cell, rule gains, recovery. *Floor*: `Δ / (Ts √6)`, the "
        "RMS error of the raw backward difference from quantisation alone. *= raw*: the share of samples, among "
        "those where the encoder moved, in which the velocity estimate equals the raw backward difference "
        "`(y_k − y_{k−1}) / Ts` to 1e-9.",
        "",
        f"## Open loop: `q = A sin(2πft)`, {DURATION:g} s, RMSE over t ≥ {SKIP:g} s",
        "",
        "Velocity RMSE (rad/s) / = raw.",
        "",
        "| encoder | A, f | noise | floor | " + " | ".join(forms) + " |",
        "|" + "---|" * (4 + len(forms)),
    ]
    for row in ol:
        bits, amp, freq, noise = row["case"]
        cells = [f"{row['forms'][f][0]:.4f} / {row['forms'][f][1]:.0%}" for f in forms]
        nz = f"{noise * 1e3:g} mrad" if noise else "–"
        out.append(f"| {bits}-bit | {amp} rad, {freq} Hz | {nz} | {row['floor']:.4f} | " + " | ".join(cells) + " |")
    out += ["", f"## Closed loop: the scenario with each form in the slave, {CLOSED_S:g} s, from t = {SKIP:g} s", "",
            "Tracking NRMSE / velocity RMSE (rad/s, joints pooled) / = raw; *FD* is the baseline computed "
            "alongside in the default's run, on its trajectory.", "",
            "| scenario | L1 | floor | " + " | ".join(MAIN) + " | FD (default's run) |", "|" + "---|" * (4 + len(MAIN))]
    by = {(r["name"], r["form"]): r for r in cl}
    for name in CLOSED:
        cells = []
        for f in MAIN:
            r = by[(name, f)]
            cells.append(f"diverged ({r['error']})" if "error" in r else
                         f"{r['nrmse']:.4f} / {r['vel']:.4f} / {r['equal_raw']:.1%}")
        d = by[(name, DEFAULT)]
        out.append(f"| {name} | {load(name).observer.bounds[0]:g} | {d.get('floor', float('nan')):.4f} | "
                   + " | ".join(cells) + f" | {d.get('fd', float('nan')):.4f} |")
    out += ["", "## The |q̈| bound L1 of each scenario", "",
            "The default with L1 from the grid (L2, L3 = 1000, 10000): tracking NRMSE / velocity RMSE / = raw. "
            f"Criterion: the largest L1 whose estimate equals the raw difference in at most {RAW_LIMIT:.0%} of the "
            "moving samples (the 5 % of the tests, with a margin); larger L1 follows larger accelerations, but on a "
            "fine encoder its exact-sliding zone h²α1 grows towards the cell and its steps land on the cell's "
            "edges, where two in a row give the raw difference.", "",
            "| scenario | " + " | ".join(f"L1 = {L1:g}" for L1 in SWEEP_L1) + " | criterion's L1 | scenario's L1 |",
            "|" + "---|" * (3 + len(SWEEP_L1))]
    for name in CLOSED:
        cells = []
        for L1 in SWEEP_L1:
            r = by[(name, sweep_form(L1))]
            cells.append("diverged" if "error" in r else f"{r['nrmse']:.4f} / {r['vel']:.4f} / {r['equal_raw']:.1%}")
        best, own = chosen_bound(by, name), load(name).observer.bounds[0]
        out.append(f"| {name} | " + " | ".join(cells) + f" | {'none' if best is None else f'{best:g}'} | {own:g}"
                   + ("" if best == own else " (differs)") + " |")
    restart = {f: switch_back(f) for f in (DEFAULT, NO_RECOVERY, PAPER_FORM)}
    out += ["", "## A restart while the slave moves", "",
            f"`{SWITCH_ON}`, in process: ismc for {SWITCH_S[0]:g} s, `pd` for {SWITCH_S[1]:g} s, ismc again (each "
            "switch restarts both sites from rest, as a service's `configure` does, while the slave moves); "
            f"tracking NRMSE (live-metrics rule) over {SWITCH_S[2]:g} s after the switch back, against before the "
            "first switch.", "", "| form | before | after the switch back | ratio |", "|---|---|---|---|"]
    for f, (b, a) in restart.items():
        out.append(f"| {f} | {b:.4f} | {a:.4f} | {a / b:.1f}× |")
    conv = [convergence(f) for f in (*MAIN, FD_FORM)]
    out += ["", "## Convergence from an initial error", "",
            f"`{CONV_ON}`, {CONV_S:g} s, each estimator in the loop started with the velocity estimate "
            f"{_fmt_error()} rad/s while the slave is at rest (`observer.initial_error`): `observer_convergence_s`, "
            f"the time after which the velocity error stays within {conv[0]['band']:.3f} rad/s (3 encoder counts "
            "per sample, `3Δ/Ts`) on both joints (shared/analysis/metrics.py).", "",
            "| form | enters the band for good after |", "|---|---|"]
    for r in conv:
        out.append(f"| {r['form']} | " + (f"{r['conv'] * 1e3:.0f} ms" if r["conv"] < r["end"] else "not in the run")
                   + " |")
    out += ["", "## What it shows", "", *notes(ol, by), *restart_notes(restart), *convergence_notes(conv), ""]
    text = "\n".join(out)
    print(text)
    (ROOT / "docs").mkdir(exist_ok=True)
    (ROOT / "docs" / "observer.md").write_text(text)


SWITCH_ON, SWITCH_S = "paper-2dof-sine", (3.0, 3.0, 3.0)
#: Convergence from an initial error: the scenario, its length and the estimate's start (rad/s).
CONV_ON, CONV_S, CONV_ERROR = "paper-2dof-sine", 3.0, (1.0, -1.0)
FD_FORM = "FD + 20 Hz LPF"


def convergence(form_name: str) -> dict:
    """``observer_convergence_s`` of ``form_name`` in the loop, started ``CONV_ERROR`` off the truth."""
    from teleop_lab.shared.experiment import run as run_experiment
    from teleop_lab.shared.scenario import load

    over: dict[str, object] = {"duration": CONV_S, "observer.initial_error": list(CONV_ERROR)}
    if form_name == FD_FORM:
        over["observer.kind"] = "finite-difference"
    else:
        over |= form_overrides(FORMS[form_name], 2)
    sc = load(CONV_ON, over)
    m = run_experiment(scenario=sc).metrics
    return {"form": form_name, "conv": float(m["observer_convergence_s"]), "band": float(m["observer_band"]),
            "end": CONV_S - sc.dt}


def convergence_notes(rows: list[dict]) -> list[str]:
    """One sentence per form: entered the band (criterion: before the run's last sample) or not."""
    out = []
    for r in rows:
        if r["conv"] < r["end"]:
            out.append(f"- From {_fmt_error()} rad/s off, {r['form']} enters the {r['band']:.3f} rad/s band for good "
                       f"after {r['conv'] * 1e3:.0f} ms (criterion: before the run's last sample, {r['end']:g} s).")
        else:
            out.append(f"- From {_fmt_error()} rad/s off, {r['form']} does not stay within the {r['band']:.3f} rad/s "
                       f"band by the end of the {CONV_S:g} s run (criterion: before its last sample).")
    return out


def _fmt_error() -> str:
    return ", ".join(f"{e:+g}" for e in CONV_ERROR)




def switch_back(form_name: str) -> tuple[float, float]:
    """Tracking NRMSE before a switch to pd and in the seconds after switching back to ismc."""
    from teleop_lab.shared.loop import build
    from teleop_lab.shared.scenario import load
    from teleop_lab.shared.transport.live_metrics import tracking

    sc = load(SWITCH_ON, {"duration": sum(SWITCH_S), **form_overrides(FORMS[form_name], 2)})
    loop = build(sc)
    rows: list[tuple[float, bool, np.ndarray, np.ndarray]] = []
    marks = np.cumsum([SWITCH_S[0], SWITCH_S[1], SWITCH_S[2]])
    k_end = round(marks[-1] / sc.dt)
    for k in range(k_end):
        t = k * sc.dt
        if k == round(marks[0] / sc.dt) or k == round(marks[1] / sc.dt):
            law = "pd" if k == round(marks[0] / sc.dt) else "ismc"
            loop.master = loop.master.configure(t, f'{{"controller": "{law}"}}')
            loop.slave = loop.slave.configure(t, f'{{"controller": "{law}"}}')
        _, s, _ = loop.step(t)
        rows.append((t, s.hold, np.asarray(s.q, float), np.asarray(s.q_ref, float)))

    def score(t0: float, t1: float) -> float:
        sel = [r for r in rows if t0 <= r[0] < t1]
        series = {"t": np.array([r[0] for r in sel]), "hold": np.array([r[1] for r in sel]),
                  "q_s_meas": np.array([r[2] for r in sel]), "q_ref": np.array([r[3] for r in sel])}
        return tracking(series)["tracking_nrmse"]

    return score(0.0, marks[0]), score(marks[1] + sc.channel.delay, marks[2])


def restart_notes(restart: dict[str, tuple[float, float]]) -> list[str]:
    lines = []
    for f, (b, a) in restart.items():
        ok = a <= 3 * b
        lines.append(f"- After a restart while moving, {f}: tracking NRMSE {a:.4f} against {b:.4f} before "
                     f"({a / b:.1f}×; criterion of tests/test_web_controller.py: ≤ 3×): "
                     + ("recovers." if ok else "does not recover."))
    d, c = restart[DEFAULT], restart[NO_RECOVERY]
    if c[1] > 3 * c[0] and d[1] <= 3 * d[0]:
        lines.append("- So the recovery gains are what let the low rule gains run the loop: without them the same "
                     "form does not recover (criterion above).")
    return lines


def notes(ol: list[dict], by: dict) -> list[str]:
    """Each sentence with its number and the criterion that decides it."""
    lines = []
    for name in CLOSED:
        d, p = by[(name, DEFAULT)], by[(name, PAPER_FORM)]
        if "error" in d or "error" in p:
            lines.append(f"- **{name}**: a form diverged ({d.get('error') or p.get('error')}).")
            continue
        lines.append(
            f"- **{name}**: the default's velocity RMSE {d['vel']:.4f} rad/s, "
            f"{'below' if d['vel'] < d['floor'] else 'not below'} the floor {d['floor']:.4f} (criterion: RMSE < "
            f"floor), {'below' if d['vel'] < d['fd'] else 'not below'} FD + 20 Hz on its own trajectory "
            f"({d['fd']:.4f}; criterion: RMSE < FD's), = raw in {d['equal_raw']:.1%} of the moving samples "
            f"(criterion of the tests: ≤ 5 %: {'met' if d['equal_raw'] <= 0.05 else 'not met'}); the paper's gains, "
            f"implicit: {p['vel']:.4f} rad/s, = raw in {p['equal_raw']:.1%}.")
    for row in ol:
        bits, amp, freq, noise = row["case"]
        v = row["forms"][DEFAULT][0]
        fd = row["forms"][FD_FORM][0]
        acc = amp * (2 * math.pi * freq) ** 2
        nz = f", {noise * 1e3:g} mrad noise" if noise else ""
        if v > row["floor"] and v > fd:
            from teleop_lab.shared.scenario import ObserverConfig

            bound, bare = ObserverConfig().bounds[0], row["forms"][NO_RECOVERY][0]
            why = []
            if acc > bound:
                why.append(f"the motion's |q̈| reaches {acc:.0f} rad/s², above the bound {bound:g} its gains are made "
                           "for (criterion: peak > bound)")
            if bare < v:
                why.append(f"without the recovery gains it gets {bare:.3f}: here the recovery gains cost it "
                           "(criterion: RMSE without < with)")
            lines.append(
                f"- Open loop, {bits}-bit, {amp} rad at {freq} Hz{nz}: the default loses (velocity RMSE {v:.3f} "
                f"against FD {fd:.3f}; criterion: RMSE above both the floor and FD)"
                + ("; " + "; ".join(why) if why else "") + ".")
    return lines


if __name__ == "__main__":
    main()
