"""The controllers compared: each stable and tracking at a small delay, the sweep's ranking at a large
delay as measured, the sweep's CSV reproducible by seed, and the reproduce figures' data.

Kept lean for a shared 2-core machine: short runs, one process, no timing asserts.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from teleop_lab.shared import reproduce, sweep
from teleop_lab.shared.factory import CONTROLLERS
from teleop_lab.shared.results import Result
from teleop_lab.shared.scenario import load
from teleop_lab.shared.sites import SlaveSite

FREE = {"wall.enabled": False, "duration": 4.0, "channel.delay": 0.05}

# Free-motion NRMSE against the delayed master at T = 50 ms, 4 s of paper-1dof's random force
# (measured 0.001, 0.003, 0.44, 0.22, 0.03, 0.07). P+d's is large by design: its damping meets Nuño's
# condition for T̄ = 0.5 s, which puts the slave's pole at K/B = √2/(1.2 T̄) ≈ 2.4 rad/s, below
# the operator's 0.6 Hz band; pf's slave is the P+d one on the ismc impedance, K/B = K̄_s/C̄_s.
NRMSE_BOUND = {"ismc": 0.02, "ismc-fd": 0.02, "pd": 0.6, "pf": 0.3, "wave": 0.1, "tdpa": 0.15}


@pytest.fixture(scope="module")
def free_runs() -> dict[str, Result]:
    return {c: sweep.run_case(load("paper-1dof", {**FREE, "controller": c})) for c in CONTROLLERS}


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_each_controller_keeps_the_slave_stable_and_tracking_at_a_small_delay(
        free_runs: dict[str, Result], controller: str) -> None:
    r = free_runs[controller]
    m, s = r.metrics, r.series
    print(controller, {k: m[k] for k in ("tracking_nrmse_free", "drift", "energy_min", "max_torque_slave")})
    assert not r.error
    assert np.max(np.abs(s["dq_s"])) < 5.0  # rad/s: far below the 20 rad/s limit, no runaway
    assert np.ptp(s["q_s"]) > 0.1  # the slave really moved with the master (P+d: its master is damped most)
    assert m["tracking_nrmse_free"] < NRMSE_BOUND[controller]
    # The slave ends near the delayed master: no growing error.
    tail = s["q_s"][-500:] - s["q_m"][-550:-50]
    assert np.max(np.abs(tail)) < 0.25


def test_wave_and_tdpa_channels_are_passive_and_the_ismc_master_feels_no_drag(
        free_runs: dict[str, Result]) -> None:
    # Wave variables: passive for any T by construction. TDPA: each port gives out at most what the
    # other put in; the offline observer uses true velocities where the slave's PC used estimated
    # ones, hence a tolerance of a few µJ.
    assert free_runs["wave"].metrics["energy_min"] >= -1e-9
    assert free_runs["tdpa"].metrics["energy_min"] >= -1e-5
    s = free_runs["tdpa"].series
    assert np.all(np.diff(s["e_in_m"], axis=0) >= 0) and np.all(np.diff(s["e_out_s"], axis=0) >= 0)
    # ismc reflects only the contact force (eq. 5): without contact the operator feels nothing.
    assert free_runs["ismc"].metrics["force_rmse"] < 1e-2


@pytest.mark.parametrize("scenario", ["paper-1dof", "paper-2dof-random"])
def test_wave_drift_compensation_takes_out_nine_tenths_of_the_drift_at_two_seconds(scenario: str) -> None:
    """Free motion, T = 2 s, 15 s: the default drift correction (λ = 2 K_s / B_s) leaves at most a
    tenth of the plain scheme's drift (λ = 0), and the channel stays passive (measured: 0.067 to
    0.0015 rad on paper-1dof, 0.27 to 0.0097 rad on paper-2dof-random)."""
    base = {"controller": "wave", "channel.delay": 2.0, "wall.enabled": False, "duration": 15.0}
    plain = sweep.run_case(load(scenario, {**base, "wave.drift_rate": [0.0]})).metrics
    corrected = sweep.run_case(load(scenario, base)).metrics
    print(scenario, plain["drift"], corrected["drift"])
    assert plain["drift"] > 0.05  # rad: there is a drift to take out
    assert corrected["drift"] <= 0.1 * plain["drift"]
    assert corrected["energy_min"] >= -1e-9 and plain["energy_min"] >= -1e-9


def test_ismc_fd_uses_finite_differences_whatever_the_observer_setting() -> None:
    site = SlaveSite(load("paper-1dof", {"controller": "ismc-fd", "observer.kind": "super-twisting"}))
    assert type(site.estimator).__name__ == "FiniteDifferenceEstimator"


# At T = 2 s (paper-1dof, 8 s, with its wall), by position NRMSE against each law's own delay-free run.
# Measured: ismc 0.0008 first by two orders of magnitude (its master feels the slave only through f_e,
# so its free motion does not depend on T); then wave 0.069, whose drift compensation keeps the slave
# on the master (0.48 without it); then pd 0.47 and tdpa 0.68, within 2x of each other: for the
# coupled laws the delay changes what the operator's force does to the master, and the slave follows
# that changed motion (their order is not robust: a 12 s run had them the other way round, so it is
# not asserted). By the channel energy the ranking is sharp: pd, beyond its design bound
# T̄ = 0.5 s, is the only one whose channel makes energy.
COUPLED = ["pd", "wave", "tdpa"]


@pytest.fixture(scope="module")
def grid_2s() -> list[dict[str, object]]:
    return sweep.run_grid("paper-1dof", ["ismc", *COUPLED], [2.0], [0], duration=8.0, jobs=1, progress=False)


def test_sweep_ranking_at_a_large_delay(grid_2s: list[dict[str, object]]) -> None:
    order = sweep.ranking(grid_2s, 2.0)
    energy = {str(r["controller"]): float(r["energy_min"]) for r in grid_2s if r["delay_s"] == 2.0}
    print(order, energy)
    assert all(r["stable"] for r in grid_2s)
    assert order[0][0] == "ismc" and order[0][1] < 0.02
    assert {c for c, _ in order[1:]} == set(COUPLED)
    assert order[1][0] == "wave" and order[1][1] < 0.2
    rest = [v for c, v in order[2:]]
    assert min(rest) > 2.0 * order[1][1] and max(rest) < 2.0 * min(rest)
    assert energy["pd"] < -0.05  # J: the delayed P coupling generates energy
    assert energy["wave"] > -1e-4 and energy["tdpa"] > -1e-4  # passive by construction / by the PCs
    assert energy["ismc"] > -0.02


def test_sweep_csv_is_reproducible_with_a_seed(tmp_path: Path) -> None:
    paths = []
    for k in range(2):
        rows = sweep.run_grid("paper-1dof", ["wave"], [0.1], [3], duration=1.5, jobs=1, progress=False)
        paths.append(tmp_path / f"{k}.csv")
        sweep.write_csv(rows, paths[-1])
    text = paths[0].read_text()
    assert text == paths[1].read_text()
    assert text.count("\n") == 3 and text.startswith(",".join(sweep.COLUMNS))


def test_sweep_cli_writes_csv_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "sw"
    assert sweep.main(["--delays", "0.1", "--controllers", "tdpa", "--duration", "1.2", "--jobs", "1",
                       "--out", str(out), "--no-progress"]) == 0
    for name in ("sweep.csv", "summary.csv", "report.md", "tracking.png", "force.png", "energy.png", "sweep.json"):
        assert (out / name).stat().st_size > 100, name
    summary = json.loads((out / "sweep.json").read_text())
    assert math.isclose(summary["marks"]["llewellyn_t_max_s"], 0.365, abs_tol=0.01)
    assert summary["figures"]["energy.png"] == ["energy_min", "energy_final"]
    # The channel energy over time at the largest delay: one line per controller, from its runs.
    assert (out / "energy_time.png").stat().st_size > 10_000
    over_time = summary["energy_over_time"]
    assert over_time["figure"] == "energy_time.png" and over_time["delay_s"] == 0.1
    assert over_time["lines"]["tdpa"]["seeds"] == 1 and over_time["lines"]["tdpa"]["min_mean_J"] > -1e-5


# --- reproduce ----------------------------------------------------------------------------------

# What each caption names (shared/reproduce.py CAPTIONS): the series that must be drawn.
CAPTION_SERIES = {
    "fig03.png": {"q_m", "q_s", "dq_m", "dq_s", "dq_hat", "ddq_m", "ddq_s", "ddq_hat", "f_e_true"},
    "fig04.png": {"q_m", "q_s", "dq_m", "dq_s", "dq_hat", "ddq_m", "ddq_s", "ddq_hat", "f_e_true"},
    "fig05.png": {"u_m", "u_s"},
    "fig06.png": {"dq_hat-dq_s", "ddq_hat-ddq_s"},
    "fig08.png": {"q_m", "q_s", "f_e_true"},
    "fig09.png": {"dq_m", "dq_s", "dq_hat"},
    "fig10.png": {"ddq_m", "ddq_s", "ddq_hat"},
    "fig11.png": {"u_m", "u_s"},
    "fig12.png": {"dq_s", "dq_hat", "dq_hat-dq_s"},
    "fig13.png": {"q_m", "q_s", "dq_hat", "dq_hat-dq_s"},
    "fig14.png": {"q_m", "q_s", "dq_hat", "dq_hat-dq_s"},
}


@pytest.fixture(scope="module")
def quick_reproduction(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reproduce")
    assert reproduce.main(["--quick", "--out", str(out)]) == 0
    return out


def test_reproduce_draws_every_paper_figure_with_its_captioned_series(quick_reproduction: Path) -> None:
    figdir = quick_reproduction / "figures"
    meta = json.loads((figdir / "figures.json").read_text())
    assert {int(v["figure"]) for k, v in meta.items() if k.startswith("fig")} == {3, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14}
    for png, names in CAPTION_SERIES.items():
        assert (figdir / png).stat().st_size > 10_000, png
        drawn = meta[png]["series"]
        assert names <= set(drawn), f"{png}: missing {names - set(drawn)}"
        for name in names:
            st = drawn[name]
            assert st["points"] > 100, f"{png}: {name} is (nearly) empty"
            assert st["max"] > st["min"], f"{png}: {name} is flat"
    assert meta["fig04.png"]["case"] == "1dof-T2" and meta["fig13.png"]["case"] == "2dof-sine"
    for extra in ("feedforward.png", "llewellyn.png"):
        assert (figdir / extra).stat().st_size > 10_000


def test_reproduce_results_name_what_the_paper_gets_wrong(quick_reproduction: Path) -> None:
    text = (quick_reproduction / "results.md").read_text()
    for needle in ("Eq. 9 drops `f_h^d`", "Llewellyn", "T ≤ 0.365 s", "Table 2", "| case | eq. 9 |"):
        assert needle in text, needle
    for fig in (3, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14):
        assert f"**Fig. {fig}**" in text


def section(text: str, heading: str) -> list[str]:
    """The lines of results.md under ``heading`` (a line starting with it), up to the next heading."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(heading))
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("#")), len(lines))
    return lines[start + 1:end]


def test_reproduce_makes_every_comparison_over_seeds_and_measures_what_the_operator_feels(
        quick_reproduction: Path) -> None:
    text = (quick_reproduction / "results.md").read_text()
    # --quick: 2 seeds per case and variant; every case's two comparisons are stated with their intervals.
    assert "## Over 2 seeds" in text
    rows = [line for line in section(text, "## Over 2 seeds") if line.startswith("- case ") and "NRMSE free:" in line]
    assert len(rows) == len(reproduce.CASES)
    assert all("Velocity RMSE:" in r and ("not resolved" in r or "the intervals separate" in r) for r in rows)
    # The mass mismatch: a verdict on Prop. 2.3 per case and share, from the bounded runs and I_e's interval.
    verdicts = [line for line in text.splitlines() if "Prop. 2.3:" in line]
    assert len(verdicts) == len(reproduce.MISMATCH_CASES) * len(reproduce.MISMATCHES)
    # The stiffness sweep: a K_t for every law and wall, and ismc's against its statics.
    felt = section(text, "### What the operator feels")
    table = [line for line in felt if line.startswith(tuple(f"| {law} |" for law in reproduce.STIFF_LAWS))]
    assert len(table) == len(reproduce.STIFF_LAWS)
    assert all(line.count("|") == len(reproduce.STIFFNESSES) + 2 for line in table)
    assert "ismc against its statics (eq. 3 and eq. 7 at rest): the simulated `K_t` is within" in text


def test_reproduce_reports_stiff_wall_contact_ismc_fd_and_the_coarse_encoders(quick_reproduction: Path) -> None:
    text = (quick_reproduction / "results.md").read_text()
    # Contact: a cell per law, delay and wall, each a depth / overshoot / bounce count or "diverged",
    # and one sentence per law and delay whose bounce counts are the table's.
    contact = section(text, "### Contact with a stiff wall")
    rows = [line for line in contact if line.startswith(tuple(f"| {law} |" for law in reproduce.STIFF_LAWS))]
    assert len(rows) == len(reproduce.STIFF_LAWS) * len(reproduce.CONTACT_DELAYS)
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")][2:]
        assert len(cells) == len(reproduce.STIFFNESSES)
        assert all(c == "diverged" or len(c.split(" / ")) == 3 for c in cells), row
    said = [line for line in contact if line.startswith(tuple(f"- {law}, T = " for law in reproduce.STIFF_LAWS))]
    assert len(said) == len(rows)
    for row, line in zip(rows, said, strict=True):
        cells = [c.strip() for c in row.strip("|").split("|")][2:]
        bounced = [k for k, c in zip(reproduce.STIFFNESSES, cells, strict=True) if c != "diverged"
                   and int(c.split(" / ")[2]) > 0]
        assert ("no bounce at any wall" in line) == (not bounced and "diverged" not in row), line
        assert all(f"k_e = {k:g} (" in line for k in bounced), line
    # ismc-fd against ismc on every case, and the two coarse encoders' estimators, each with its verdict.
    fd = section(text, "### The ISMC on finite differences")
    cases = reproduce.CASES + reproduce.COARSE_CASES
    assert len([line for line in fd if line.startswith("| ") and " bit |" in line]) == len(cases)
    verdicts = [line for line in fd if line.startswith("- ")]
    assert [v.split(":")[0][2:] for v in verdicts] == [c.label for c in cases]
    assert all(("not resolved" in v or "the intervals separate" in v) for v in verdicts)
    assert sum("Velocity RMSE:" in v for v in verdicts) == len(reproduce.COARSE_CASES)
    assert "| 12 bit |" in text and "| 13 bit |" in text
