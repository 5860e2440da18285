"""Statistics of a sweep over seeds: per cell the mean, standard deviation and 95 % interval.

A *cell* is one combination of every axis of a sweep but the seed (scenario, controller, delay,
jitter, loss, mass mismatch, hand); its seeds are independent draws of what the seed draws (in
``teleop sweep`` the sensors' noise and the channel's jitter and loss; ``teleop reproduce`` also
sets the operator's random force from it), so the spread over them is what one more seed would
vary by. Per cell and metric
(:func:`summarize`): ``n`` (the stable runs of the cell whose value is finite; an unstable or
failed run has no value that a mean could use), the mean, the sample standard deviation
(``ddof = 1``) and the 95 % confidence interval of the mean by Student's t,
``mean ± t(0.975, n - 1) · std / √n``. With ``n < 2`` there is no interval (its bounds are NaN).

:func:`compare_sentences` says a difference between two cells only where their intervals
separate (one's upper bound below the other's lower bound); where they overlap it says
"not resolved". Non-overlap of two 95 % intervals is a conservative test of a difference of
means (it implies a two-sample test at a level well below 5 %): a difference it reports is one
the seeds resolve, and some real differences stay "not resolved" until more seeds run.
"""

from __future__ import annotations

import csv
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

LEVEL = 0.95  # the confidence level of every interval here


@dataclass(frozen=True)
class Interval:
    """The seed statistics of one metric in one cell."""

    n: int
    mean: float
    std: float
    lo: float
    hi: float

    @property
    def resolved(self) -> bool:
        """Whether there is an interval at all (two values or more)."""
        return self.n >= 2 and math.isfinite(self.lo) and math.isfinite(self.hi)


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function (modified Lentz), converging for
    ``x < (a + 1) / (a + b + 2)``."""
    tiny, eps = 1e-300, 1e-16
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 1000):
        m2 = 2 * m
        for num in (m * (b - m) * x / ((a + m2 - 1.0) * (a + m2)),
                    -(a + m) * (a + b + m) * x / ((a + m2) * (a + m2 + 1.0))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < eps:
            break
    return h


def _beta_inc(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function ``I_x(a, b)``, 0 <= x <= 1."""
    if x <= 0.0 or x >= 1.0:
        return 0.0 if x <= 0.0 else 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b  # I_x(a, b) = 1 - I_(1-x)(b, a)


def student_t_cdf(t: float, df: float) -> float:
    """Student's t distribution with ``df`` degrees of freedom: P(T <= t), through
    ``P(|T| < t) = I_(t² / (df + t²))(1 / 2, df / 2)`` for ``t² < df`` and
    ``P(T > |t|) = I_(df / (df + t²))(df / 2, 1 / 2) / 2`` beyond (each argument formed where it
    keeps its digits)."""
    t2 = t * t
    if t2 < df:
        central = 0.5 * _beta_inc(0.5, 0.5 * df, t2 / (df + t2))
        return 0.5 + central if t >= 0 else 0.5 - central
    tail = 0.5 * _beta_inc(0.5 * df, 0.5, df / (df + t2))
    return 1.0 - tail if t >= 0 else tail


@functools.lru_cache(maxsize=256)
def student_t_quantile(p: float, df: float) -> float:
    """The ``p`` quantile of Student's t with ``df`` > 0 degrees of freedom (0 < p < 1): the t with
    :func:`student_t_cdf` ``(t, df) = p``, by bisection of the monotone distribution function."""
    if not (0.0 < p < 1.0 and df > 0):
        raise ValueError(f"p = {p!r}, df = {df!r}: need 0 < p < 1 and df > 0")
    if p < 0.5:
        return -student_t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while student_t_cdf(hi, df) < p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):  # each halves the bracket: far below a float's resolution well before 200
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if student_t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def band(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per column of ``samples`` (one row per seed): the mean and the bounds of its 95 % Student-t
    interval, as :func:`interval` gives them for one value (NaN bounds with one row)."""
    x = np.asarray(samples, float)
    n = x.shape[0]
    mean = x.mean(axis=0)
    if n < 2:
        nan = np.full_like(mean, math.nan)
        return mean, nan, nan.copy()
    half = student_t_quantile(0.5 + LEVEL / 2, n - 1) * x.std(axis=0, ddof=1) / math.sqrt(n)
    return mean, mean - half, mean + half


def interval(values: Sequence[float]) -> Interval:
    """Mean, sample std and the 95 % Student-t interval of the mean of ``values`` (finite ones only)."""
    v = np.array([x for x in values if math.isfinite(x)], dtype=float)
    n = len(v)
    if n == 0:
        return Interval(0, math.nan, math.nan, math.nan, math.nan)
    mean = float(np.mean(v))
    if n == 1:
        return Interval(1, mean, math.nan, math.nan, math.nan)
    std = float(np.std(v, ddof=1))
    half = student_t_quantile(0.5 + LEVEL / 2, n - 1) * std / math.sqrt(n)
    return Interval(n, mean, std, mean - half, mean + half)


def summarize(rows: Sequence[dict[str, object]], cell_axes: Sequence[str],
              metrics: Sequence[str]) -> list[dict[str, object]]:
    """One summary row per cell (the distinct values of ``cell_axes``), in the rows' order.

    Each summary row holds the cell's axes, ``seeds`` (its rows), ``stable`` and ``failed`` (how
    many of them), and per metric ``<m>_n``, ``<m>_mean``, ``<m>_std``, ``<m>_ci95_lo``,
    ``<m>_ci95_hi`` over the cell's stable runs.
    """
    cells: dict[tuple, list[dict[str, object]]] = {}
    for r in rows:
        cells.setdefault(tuple(r[a] for a in cell_axes), []).append(r)
    out = []
    for key, members in cells.items():
        stable = [r for r in members if r["stable"]]
        row: dict[str, object] = dict(zip(cell_axes, key, strict=True))
        row |= {"seeds": len(members), "stable": len(stable),
                "failed": sum(1 for r in members if r.get("status") == "failed")}
        for m in metrics:
            iv = interval([float(r[m]) for r in stable])  # type: ignore[arg-type]
            row |= {f"{m}_n": iv.n, f"{m}_mean": iv.mean, f"{m}_std": iv.std, f"{m}_ci95_lo": iv.lo,
                    f"{m}_ci95_hi": iv.hi}
        out.append(row)
    return out


def columns(cell_axes: Sequence[str], metrics: Sequence[str]) -> list[str]:
    """The header of ``summary.csv``."""
    return [*cell_axes, "seeds", "stable", "failed",
            *(f"{m}_{s}" for m in metrics for s in ("n", "mean", "std", "ci95_lo", "ci95_hi"))]


def interval_of(cell: dict[str, object], metric: str) -> Interval:
    """The :class:`Interval` of ``metric`` that :func:`summarize` put in ``cell``."""
    return Interval(int(cell[f"{metric}_n"]), *(float(cell[f"{metric}_{s}"])  # type: ignore[arg-type]
                                                for s in ("mean", "std", "ci95_lo", "ci95_hi")))


def write_summary(cells: Sequence[dict[str, object]], path: Path, cell_axes: Sequence[str],
                  metrics: Sequence[str]) -> None:
    """``summary.csv``: floats to 9 significant digits, like ``sweep.csv``, so reruns compare byte for byte."""
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns(cell_axes, metrics))
        w.writeheader()
        for c in cells:
            w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in c.items()})


def _fmt(iv: Interval) -> str:
    if iv.n == 0:
        return "no value (n = 0)"
    if not iv.resolved:
        return f"{iv.mean:.4g} (n = {iv.n}, no interval)"
    return f"{iv.mean:.4g} [{iv.lo:.4g}, {iv.hi:.4g}] (n = {iv.n})"


def compare_sentence(metric: str, a: str, ia: Interval, b: str, ib: Interval) -> tuple[str, bool]:
    """One sentence on ``metric`` of cells ``a`` and ``b``, and whether it claims a difference.

    A difference is said only where both intervals exist and separate; the numbers it follows
    from are in the sentence.
    """
    nums = f"{a} {_fmt(ia)}, {b} {_fmt(ib)}"
    if not (ia.resolved and ib.resolved):
        return f"{metric}: {nums}: not resolved (an interval needs 2 stable seeds or more).", False
    lo, hi = (a, ia), (b, ib)
    if ib.mean < ia.mean:
        lo, hi = hi, lo
    if lo[1].hi < hi[1].lo:
        return (f"{metric}: {lo[0]} is lower than {hi[0]}: {nums}; the intervals separate "
                f"({lo[1].hi:.4g} < {hi[1].lo:.4g})."), True
    return (f"{metric}: {nums}: not resolved, the intervals overlap "
            f"({max(ia.lo, ib.lo):.4g} to {min(ia.hi, ib.hi):.4g} is in both)."), False
