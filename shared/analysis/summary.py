"""The metrics of a whole run (``metrics.json``) and the one line they are summed up in.

One function for every producer of a run's metrics: ``teleop experiment``, ``teleop report`` of an
experiment's record, and ``teleop demo --lockstep``, so their files compare equal.
"""

from __future__ import annotations

import numpy as np

from teleop_lab.shared.analysis import metrics, stability
from teleop_lab.shared.factory import matrix
from teleop_lab.shared.scenario import Scenario

#: The band ``observer_convergence_s`` is judged in, in encoder counts per sample: 3 Δ / Ts.
BAND_COUNTS = 3.0


def run_metrics(scenario: Scenario, series: dict[str, np.ndarray],
                realtime_factor: float | None = None) -> dict[str, object]:
    """The metrics of a run's series: the same for the in-process loop and a distributed lockstep
    run of the same scenario, but for ``realtime_factor`` (left out when None)."""
    n = series["q_m"].shape[1] if series["q_m"].ndim == 2 else 1
    cpr = scenario.encoder.counts_per_rev
    band = BAND_COUNTS * (2.0 * np.pi / cpr) / scenario.dt if cpr else None  # no encoder: no quantum to state it in
    m = metrics.compute(series, K_p=matrix(scenario.slave.K_p, n, "slave.K_p"), delay_s=scenario.channel.forward,
                        dt=scenario.dt, velocity_band=band)
    m["observer_band"] = band
    if realtime_factor is not None:
        m["realtime_factor"] = realtime_factor
    m["llewellyn"] = {k: v for k, v in stability.report_dict(scenario).items() if k in ("band_hz", "holds", "t_max_s")}
    # The master -> slave delay T1 the tracking was judged with, and the slave -> master T2.
    m["delay_s"], m["delay_back_s"] = scenario.channel.forward, scenario.channel.back
    m["steps"] = len(series["t"])
    return m


def summary_line(name: str, m: dict) -> str:
    """The one line a run's metrics are summed up in (``teleop experiment``, ``teleop demo --lockstep``)."""
    return (f"{name}: tracking_nrmse {m['tracking_nrmse']:.4f}, "
            f"velocity_rmse observer {_fmt(m['velocity_rmse_observer'])} vs fd {_fmt(m['velocity_rmse_fd'])} rad/s, "
            f"{m['realtime_factor']:.1f}x real time")


def _fmt(values: object) -> str:
    return "[" + ", ".join(f"{v:.4f}" for v in values) + "]"  # type: ignore[union-attr]
