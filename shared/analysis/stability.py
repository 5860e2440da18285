"""Llewellyn absolute stability of the delayed two-port, eq. 39, certified on a named band.

    L(ω) = [cos(2ωT) − 1] k_p k_f + 2 C̄_m C̄_s ω² / ((K̄_s − M̄_s ω²)² + (C̄_s ω)²) ≥ 0

from the hybrid matrix ``h11 = M̄_m s + C̄_m + K̄_m/s``, ``h12 = −k_f e^{−sT}``,
``h21 = k_p e^{−sT}``, ``h22 = s / (M̄_s s² + C̄_s s + K̄_s)``. Two facts the paper does not say
(docs/paper-reading.md): for any ``T > 0`` the first term swings to ``−2 k_p k_f`` while the second falls to 0,
so the inequality fails at high enough frequency; it can only be certified on ``[0, ω_max]``.
And near ``ω = 0`` it needs ``T² ≤ C̄_m C̄_s / (k_p k_f K̄_s²)``.

Per joint, with the diagonal gains; for a robot whose task is not its joints this takes
``J = I`` (the criterion is linear and the paper applies it so).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class LlewellynGains:
    """Scalar gains of one joint."""

    C_bar_m: float
    M_bar_s: float
    C_bar_s: float
    K_bar_s: float
    k_p: float
    k_f: float


@dataclass(frozen=True)
class LlewellynReport:
    """Attributes: band_hz: the certified band ``[0, band_hz]``; holds: eq. 39 on the whole band
    at ``delay_s``; t_max_s: the largest ``T`` for which it holds on the band for every smaller
    ``T`` too; worst_hz: the frequency that sets ``t_max_s``."""

    band_hz: float
    delay_s: float
    holds: bool
    t_max_s: float
    worst_hz: float


def margin(g: LlewellynGains, omega: np.ndarray, T: float) -> np.ndarray:
    """``L(ω)`` of eq. 39."""
    w = np.asarray(omega, float)
    passive = 2 * g.C_bar_m * g.C_bar_s * w**2 / ((g.K_bar_s - g.M_bar_s * w**2) ** 2 + (g.C_bar_s * w) ** 2)
    return (np.cos(2 * w * T) - 1.0) * g.k_p * g.k_f + passive


def t_max(g: LlewellynGains, band_hz: float, points: int = 20001) -> tuple[float, float]:
    """Largest ``T`` with ``L(ω; T') ≥ 0`` on ``(0, 2π band_hz]`` for all ``T' ≤ T``.

    At each ω, ``1 − cos(2ωT) ≤ R(ω)`` with ``R`` the passive term over ``k_p k_f``: if ``R ≥ 2``
    every ``T`` passes there, else the first failing ``T`` is ``arccos(1 − R) / (2ω)``.
    Returns ``(t_max_s, worst_hz)``; ``inf`` when no ω in the band can fail.
    """
    if g.k_p * g.k_f == 0:
        return math.inf, 0.0
    w = np.linspace(2 * math.pi * band_hz / points, 2 * math.pi * band_hz, points)
    R = margin(g, w, 0.0) / (g.k_p * g.k_f)
    with np.errstate(invalid="ignore"):
        first_fail = np.where(R < 2.0, np.arccos(np.clip(1.0 - R, -1.0, 1.0)) / (2 * w), np.inf)
    i = int(np.argmin(first_fail))
    return float(first_fail[i]), float(w[i] / (2 * math.pi))


def check(joints: list[LlewellynGains], band_hz: float, delay_s: float) -> LlewellynReport:
    """The report over all joints: the smallest ``t_max`` wins."""
    results = [t_max(g, band_hz) for g in joints]
    tm, worst = min(results)
    return LlewellynReport(band_hz, delay_s, bool(delay_s <= tm), tm, worst)


def gains_of(scenario) -> list[LlewellynGains]:  # noqa: ANN001 - a shared.scenario.Scenario
    """Per-joint diagonal gains of a scenario (its master and slave impedances, ``K_p``, ``K_f``)."""
    from teleop_lab.shared.factory import make_robot, matrix

    robot = make_robot(scenario.master.robot, "master")
    n, task_dim = robot.n, robot.task_dim
    m, s = scenario.master, scenario.slave
    d = {k: np.diag(matrix(v, n, k)) for k, v in
         {"master.C_bar": m.C_bar, "slave.M_bar": s.M_bar, "slave.C_bar": s.C_bar,
          "slave.K_bar": s.K_bar, "slave.K_p": s.K_p}.items()}
    k_f = np.diag(matrix(m.K_f, task_dim, "master.K_f"))
    return [
        LlewellynGains(d["master.C_bar"][i], d["slave.M_bar"][i], d["slave.C_bar"][i], d["slave.K_bar"][i],
                       d["slave.K_p"][i], float(k_f[min(i, task_dim - 1)]))
        for i in range(n)
    ]


def report_dict(scenario) -> dict:  # noqa: ANN001
    # h12 h21 = −k_f k_p e^{−s(T1 + T2)}: eq. 39 sees only the round trip, so T1 ≠ T2 is judged as T = (T1 + T2) / 2.
    c = scenario.channel
    r = check(gains_of(scenario), scenario.llewellyn_band_hz, (c.forward + c.back) / 2)
    out = asdict(r)
    out["t_max_s"] = None if math.isinf(r.t_max_s) else round(r.t_max_s, 6)
    return out


def main(argv: list[str] | None = None) -> int:
    from teleop_lab.shared.scenario import ScenarioError, load

    ap = argparse.ArgumentParser(prog="teleop stability", description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", required=True, help="built-in name or TOML file")
    ap.add_argument("--band-hz", type=float, help="certify on [0, band] Hz (default: the scenario's)")
    ap.add_argument("--delay", type=float, help="one-way delay T to judge (default: the scenario's)")
    args = ap.parse_args(argv)
    overrides = {}
    if args.band_hz is not None:
        overrides["llewellyn_band_hz"] = args.band_hz
    if args.delay is not None:
        overrides["channel.delay"] = args.delay
    try:
        print(json.dumps(report_dict(load(args.scenario, overrides)), indent=2))
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0
