"""Accuracy and cost of the slave's velocity/acceleration estimators on a realistic encoder.

Open loop: ``q = A sin(2πft)`` sampled at ``Ts = 1 ms``, quantised to an encoder of ``bits``
counts/rev (``round(q/Δ)·Δ``, ``Δ = 2π/2^bits``), optionally with Gaussian noise added before the
quantiser. Each estimator starts from its ``initial_state(y0)`` (at rest: a wrong initial state),
runs 10 s, and is scored by the RMSE of velocity and acceleration over t ∈ [2 s, 10 s].

Run ``python bench/observer_accuracy.py``; it prints a markdown report and writes it to
``docs/observer.md``.
"""

from __future__ import annotations

import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # a plain `python bench/…` run, without the editable install

from teleop_lab.shared.blocks.observer import (  # noqa: E402
    Estimator,
    FiniteDifferenceEstimator,
    FiniteDifferenceParams,
    SuperTwistingObserver,
    SuperTwistingParams,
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
VARIANTS = [("explicit", "tilde"), ("explicit", "hat"), ("implicit", "tilde"), ("implicit", "hat")]


def envelope_lipschitz() -> tuple[float, float, float]:
    """Bounds of |q̈|, |q⃛|, |q⁽⁴⁾| over the motions of CASES: ``max A ω^k``, k = 2, 3, 4."""
    return tuple(max(a * (2 * math.pi * f) ** k for _, a, f, _ in CASES) for k in (2, 3, 4))  # type: ignore[return-value]


def signal(amp: float, freq: float, bits: int, noise: float, seed: int = 0):
    """True position, velocity, acceleration and the encoder reading, on the sample grid."""
    t = np.arange(round(DURATION / TS) + 1) * TS
    w = 2 * math.pi * freq
    q, v, a = amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w * w * np.sin(w * t)
    y = q + np.random.default_rng(seed).normal(0.0, noise, q.shape) if noise > 0 else q
    delta = 2 * math.pi / 2**bits
    return t, v, a, np.round(y / delta) * delta


def all_cases():
    """CASES side by side, one per joint: the estimators are vectorised over joints."""
    sigs = [signal(amp, freq, bits, noise, seed=i) for i, (bits, amp, freq, noise) in enumerate(CASES)]
    t = sigs[0][0]
    v, a, y = (np.stack([s[k] for s in sigs], axis=1) for k in (1, 2, 3))
    return t, v, a, y


def run(est: Estimator, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration estimates along ``y`` (steps × n), from ``initial_state(y[0])``."""
    dq, ddq = np.zeros_like(y), np.zeros_like(y)
    x = est.initial_state(y[0])
    for k in range(1, len(y)):
        x, e = est.step(x, y[k])
        dq[k], ddq[k] = e.dq, e.ddq
    return dq, ddq


def time_steps(makers: dict, repeats: int = 9, steps: int = 2000) -> dict[str, tuple[float, float, float]]:
    """Wall time of one ``step`` at n = 2 along a moving trajectory, gates on.

    The estimators, and a reference loop of one ``a + b`` on two-element arrays, take turns within
    each repeat, so a load burst on this (shared) machine hits all alike.

    Returns:
        Per estimator: median µs, fastest µs, and the median of (step time / ``a + b`` loop time)
        over the repeats: the step's cost in tiny numpy operations, which travels between machines.
    """
    _, _, _, y1 = signal(0.9, 0.5, 17, 0.0)
    _, _, _, y2 = signal(0.5, 0.5, 17, 0.0)
    ys = np.stack((y1, np.roll(y2, 500)), axis=1)
    seq = list(ys[2000 : 2000 + steps])
    warm = {}
    for name, make in makers.items():
        est = make(2)
        x = est.initial_state(ys[0])
        for k in range(1, 2000):  # warm up to the loop's steady state
            x, _ = est.step(x, ys[k])
        warm[name] = (est, x)
    a, b = np.ones(2), np.ones(2)
    times: dict[str, list[float]] = {name: [] for name in makers}
    ratios: dict[str, list[float]] = {name: [] for name in makers}
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _y in seq:
            a + b  # noqa: B018
        ref = time.perf_counter() - t0
        for name, (est, x) in warm.items():
            t0 = time.perf_counter()
            for y in seq:
                x, _ = est.step(x, y)
            dt = time.perf_counter() - t0
            times[name].append(dt / steps * 1e6)
            ratios[name].append(dt / ref)
    return {n: (float(np.median(times[n])), min(times[n]), float(np.median(ratios[n]))) for n in makers}


def machine() -> str:
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"`{platform.node()}`, {cpu}, Python {platform.python_version()}, numpy {np.__version__}"


def accuracy_table(gains: dict) -> tuple[list[str], dict]:
    """One markdown table of RMSEs (velocity / acceleration) for one gain set."""
    t, v, a, y = all_cases()
    m, n = t >= SKIP, len(CASES)
    ests = {
        (d, o): SuperTwistingObserver(SuperTwistingParams(discretization=d, output=o, **gains), n, TS)
        for d, o in VARIANTS
    }
    ests[("fd", "")] = FiniteDifferenceEstimator(FiniteDifferenceParams(), n, TS)
    res, lagged = {}, {}
    for key, est in ests.items():
        dq, ddq = run(est, y)
        ev, ea = np.sqrt(np.mean((dq - v)[m] ** 2, 0)), np.sqrt(np.mean((ddq - a)[m] ** 2, 0))
        res[key] = list(zip(ev, ea, strict=True))
        # the exact sequential cascade's x̃3 is this one's, one sample earlier
        lagged[key] = np.sqrt(np.mean((ddq[1:] - a[:-1])[m[1:]] ** 2, 0))
    head = "| encoder | A, f | noise | " + " | ".join(f"{d} {o}" for d, o in VARIANTS) + " | FD + 20 Hz LPF |"
    lines = [head, "|" + "---|" * (4 + len(VARIANTS))]
    for i, (bits, amp, freq, noise) in enumerate(CASES):
        cells = [res[key][i] for key in ests]
        best_v, best_a = min(c[0] for c in cells), min(c[1] for c in cells)
        txt = [
            (f"**{ev:.3f}**" if ev == best_v else f"{ev:.3f}")
            + " / "
            + (f"**{ea:.2f}**" if ea == best_a else f"{ea:.2f}")
            for ev, ea in cells
        ]
        nz = f"{noise * 1e3:g} mrad" if noise else "–"
        lines.append(f"| {bits}-bit | {amp} rad, {freq} Hz | {nz} | " + " | ".join(txt) + " |")
    return lines, {"rmse": res, "lagged": lagged}


def main() -> None:
    lip = envelope_lipschitz()
    levant = SuperTwistingParams.levant(lip)
    paper = SuperTwistingParams()
    gain_sets = [
        ("paper", "Paper gains (Table 1): λ = 30, 75, 130; α = 250, 150, 200; ε = 0.01, 0.05", {}),
        (
            "levant",
            "Levant's rule λ = 1.5√L, α = 1.1 L on the motion envelope, "
            f"L = {lip[0]:.0f}, {lip[1]:.0f}, {lip[2]:.0f}: λ = "
            + ", ".join(f"{v:.1f}" for v in levant.lam)
            + "; α = "
            + ", ".join(f"{v:.0f}" for v in levant.alpha)
            + "; ε = 0.01, 0.05",
            {"lam": levant.lam, "alpha": levant.alpha},
        ),
    ]
    out = [
        "# Slave observer: accuracy and cost",
        "",
        "Generated by `bench/observer_accuracy.py` on " + machine() + ".",
        "",
        f"Open loop, `q = A sin(2πft)`, `Ts = {TS * 1e3:g} ms`, encoder `round(q/Δ)·Δ` with "
        "`Δ = 2π/2^bits` (Gaussian noise, when given, added before the quantiser). Every estimator "
        f"starts at rest at `y0` and runs {DURATION:g} s; cells are RMSE over t ≥ {SKIP:g} s of "
        "velocity (rad/s) / acceleration (rad/s²), best of each row in bold. `tilde` reports "
        "`x̃2, x̃3`, `hat` reports `x̂2, x̂3`. The envelope `L` bounds |q̈|, |q⃛|, |q⁽⁴⁾| of all "
        "the motions below (`max A ω^k`, k = 2, 3, 4).",
        "",
    ]
    results = {}
    for key, title, gains in gain_sets:
        lines, results[key] = accuracy_table(gains)
        out += ["## " + title, "", *lines, ""]

    makers = {
        f"super-twisting {d} {o}": (
            lambda n, d=d, o=o: SuperTwistingObserver(SuperTwistingParams(discretization=d, output=o), n, TS)
        )
        for d, o in VARIANTS
    }
    makers["finite difference + LPF"] = lambda n: FiniteDifferenceEstimator(FiniteDifferenceParams(), n, TS)
    us = time_steps(makers)
    out += [
        "## Cost per step, n = 2",
        "",
        "9 runs of 2000 steps along a moving trajectory (17-bit, 0.5 Hz, after a 2 s warm-up), "
        "taking turns with a reference loop of one `a + b` on two-element arrays. This machine is "
        "shared and its load varies between runs (1.5–2× on the µs); the last column, the step's "
        "cost in such `a + b`, is steadier and travels better to another machine.",
        "",
        "| estimator | µs / step, median | fastest run | in `a + b` |",
        "|---|---|---|---|",
    ]
    out += [f"| {name} | {med:.1f} | {best:.1f} | {ratio:.0f} |" for name, (med, best, ratio) in us.items()]
    out += ["", "## What it shows", "", *notes(results, paper, levant), ""]
    text = "\n".join(out)
    print(text)
    (ROOT / "docs").mkdir(exist_ok=True)
    (ROOT / "docs" / "observer.md").write_text(text)


def notes(results: dict, paper: SuperTwistingParams, levant: SuperTwistingParams) -> list[str]:
    """The prose, with its numbers taken from this run."""
    p, lv = results["paper"]["rmse"], results["levant"]["rmse"]
    et, eh, it, ih, fd = (
        ("explicit", "tilde"),
        ("explicit", "hat"),
        ("implicit", "tilde"),
        ("implicit", "hat"),
        ("fd", ""),
    )
    slow17, fast17, slow12, fast12, noisy = 0, 1, 2, 3, 4
    lag = results["levant"]["lagged"][it][fast17]
    a_rms = 0.5 * (2 * math.pi * 2.0) ** 2 / math.sqrt(2)
    return [
        f"- **Explicit Euler chatters numerically.** `x̃2` moves by exactly `±α1·Ts` every sample "
        f"({paper.alpha[0] * TS:g} rad/s with the paper's `α1`), so its velocity RMSE is "
        f"{p[et][slow17][0]:.2f}–{p[et][slow12][0]:.2f} rad/s whatever the encoder; `x̂2`, integrated, is "
        f"smoother on slow motion ({p[eh][slow17][0]:.3f}). The chattering also keeps `|e2|` above `ε2` "
        "much of the time, so the gates of eq. 42 flicker.",
        f"- **The implicit discretisation removes it.** On the 17-bit encoder implicit `x̃2` has "
        f"{p[it][slow17][0]:.3f} / {p[it][fast17][0]:.3f} rad/s (slow / fast) against explicit "
        f"{p[et][slow17][0]:.3f} / {p[et][fast17][0]:.3f} and FD {p[fd][slow17][0]:.3f} / "
        f"{p[fd][fast17][0]:.3f}: the 20 Hz low-pass lag costs FD dearly on the 2 Hz motion.",
        f"- **Coarse quantisation** (12-bit, Δ = 1.5 mrad) costs the differentiator on slow motion: there "
        f"FD has the best velocity ({p[fd][slow12][0]:.3f} vs implicit {p[it][slow12][0]:.3f}). Levant's "
        "accuracy `~√(L·Δ)` says why, and why the paper's large `α1` (L ≈ 230 rad/s²) hurts: Levant gains "
        f"bring implicit to {lv[it][slow12][0]:.3f}. On fast motion the ST still wins "
        f"({p[it][fast12][0]:.3f} vs FD {p[fd][fast12][0]:.3f}). With 0.1 mrad noise on slow motion, "
        f"implicit `x̂2` is best ({p[ih][noisy][0]:.3f}), FD next ({p[fd][noisy][0]:.3f}).",
        f"- **Acceleration with the paper's gains fails on fast motion**: `α2 = {paper.alpha[1]:g}` is below "
        "the 2 Hz motion's jerk (~990 rad/s³), so stage 2 cannot follow: implicit `x̃3` RMSE "
        f"{p[it][fast17][1]:.1f} rad/s², no better than `ddq = 0` ({a_rms:.1f}). Levant's rule with the "
        f"jerk bound fixes it ({lv[it][fast17][1]:.1f} vs FD {lv[fd][fast17][1]:.1f}). On slow motion FD "
        f"gives the best acceleration ({p[fd][slow17][1]:.2f} vs {p[it][slow17][1]:.2f} rad/s²).",
        "- Stage `j` reads stage `j-1` as it was at the start of the sample (one vectorised update over "
        "the stages), which delays `x̃3` by one sample. Scored against `q̈(t - Ts)`, i.e. as the exact "
        f"sequential cascade would be, the 2 Hz 17-bit implicit `x̃3` with Levant gains has {lag:.1f} "
        f"instead of {lv[it][fast17][1]:.1f} rad/s².",
        "- `hat` accelerations (`x̂3`, stage 3) are only as good as gate `E2`: with `ε2 = 0.05` and "
        "quantised velocity it is often off, which freezes `x̂3` (the large `hat` acceleration errors).",
        "- Recommendation for the slave controller: `implicit` + `tilde` (the default). Use Levant gains "
        "from the operator's motion bound (`SuperTwistingParams.levant`) when the acceleration matters "
        "(`I_e` of eq. 7 needs it); FD + LPF stays a fair choice on a coarse encoder at slow motion.",
    ]


if __name__ == "__main__":
    main()
