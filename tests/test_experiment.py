"""``teleop experiment``: the output contract, reproducibility, and every paper scenario tracking."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from teleop_lab.shared.analysis.series import MASTER_FIELDS, SLAVE_FIELDS, Recorder, first_nonfinite
from teleop_lab.shared.codec import encode, master_state_decoder, slave_state_decoder
from teleop_lab.shared.experiment import run
from teleop_lab.shared.loop import build
from teleop_lab.shared.scenario import load

PAPER = ["paper-1dof", "paper-1dof-delay", "paper-2dof-sine", "paper-2dof-random", "paper-2dof-contact"]


@pytest.fixture(scope="module")
def paper_runs() -> dict[str, dict]:
    return {name: run(scenario=load(name)).metrics for name in PAPER}


@pytest.mark.parametrize("name", PAPER)
def test_every_paper_scenario_tracks_the_delayed_master(paper_runs: dict[str, dict], name: str) -> None:
    m = paper_runs[name]
    print(name, {k: m[k] for k in ("tracking_nrmse", "tracking_nrmse_free", "velocity_rmse_observer",
                                   "velocity_rmse_fd", "manifold_rms", "realtime_factor")})
    assert m["tracking_nrmse_free"] < 0.05
    assert m["max_torque_slave"] <= 5.0 + 1e-9
    if "contact" in name or name.startswith("paper-1dof"):
        assert m["contact_time_s"] > 0.5  # the wall was really touched


def test_output_contract(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli", "experiment", "--scenario", "paper-2dof-sine",
                           "--duration", "4", "--delay", "0.1", "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    m = json.loads((out / "metrics.json").read_text())
    for key in ("tracking_nrmse", "velocity_rmse_observer", "velocity_rmse_fd", "observer_convergence_s",
                "manifold_rms", "realtime_factor", "llewellyn"):
        assert key in m
    assert set(m["llewellyn"]) == {"band_hz", "holds", "t_max_s"}
    assert len(m["velocity_rmse_observer"]) == 2 and m["delay_s"] == 0.1
    series = np.load(out / "timeseries.npz")
    assert len(series["t"]) == 4000 and series["q_m"].shape == (4000, 2)
    drawn = json.loads((out / "figures.json").read_text())
    contact = {"f_e_true", "f_e_echo"}  # no wall in this scenario: flat by design
    for png, names in drawn.items():
        assert (out / png).stat().st_size > 10_000
        for name in names:
            assert name in series.files, f"{png}: {name} is not in the series"
            assert name in contact or np.ptp(series[name]) > 0, f"{png}: {name} is flat"
    assert not list(tmp_path.glob(".run.partial-*"))


def test_same_seed_same_run_other_seed_other_noise() -> None:
    a = run(scenario=load("paper-2dof-random", {"duration": 2.0}))
    b = run(scenario=load("paper-2dof-random", {"duration": 2.0}))
    c = run(scenario=load("paper-2dof-random", {"duration": 2.0, "seed": 99}))
    for key in a.series:
        assert np.array_equal(a.series[key], b.series[key]), key
    assert not np.array_equal(a.series["f_e"], c.series["f_e"])  # force-sensor noise follows the seed


def test_the_slave_holds_still_until_the_first_master_message_arrives() -> None:
    r = run(scenario=load("paper-2dof-sine", {"duration": 1.0, "channel.delay": 0.5}))
    s = r.series
    before = s["t"] < 0.5
    assert s["hold"][before].all() and not s["hold"][s["t"] > 0.6].any()
    assert np.max(np.abs(s["q_s"][before])) < 1e-3


def test_the_series_are_the_message_fields_stacked_as_float64_from_arrays_and_decoded_messages_alike() -> None:
    loop = build(load("paper-2dof-sine", {"duration": 0.1}))
    live, decoded = Recorder(), Recorder()
    dm, ds = master_state_decoder(2), slave_state_decoder(2)
    msgs = []
    for k in range(60):
        m, s, truth = loop.step(k * 1e-3)
        msgs.append((m, s))
        live.add(k * 1e-3, m, s, truth)
        decoded.add(k * 1e-3, dm.decode(encode(m)), ds.decode(encode(s)), None)
    a, b = live.arrays(), decoded.arrays()
    for name, attr in MASTER_FIELDS.items():
        want = np.array([np.asarray(getattr(m, attr), float) for m, _ in msgs])
        assert a[name].dtype == b[name].dtype == np.float64 and a[name].shape == (60, want.shape[1]), name
        np.testing.assert_array_equal(a[name], want)
        np.testing.assert_array_equal(b[name], want)
    for name, attr in SLAVE_FIELDS.items():
        want = np.array([np.asarray(getattr(s, attr), float) for _, s in msgs])
        assert a[name].dtype == b[name].dtype == np.float64, name
        np.testing.assert_array_equal(a[name], want)
        np.testing.assert_array_equal(b[name], want)
    # A record without the simulator's truth: NaN truth series of the right shapes.
    assert np.isnan(b["q_s"]).all() and b["q_s"].shape == a["q_s"].shape


def test_the_earliest_non_finite_value_of_a_chunk_is_found_by_series_and_row() -> None:
    chunk = {"t": np.arange(10.0), "q": np.zeros((10, 2)), "seq": np.arange(10), "hold": np.zeros(10, bool)}
    assert first_nonfinite(chunk) is None
    chunk["q"][6, 1] = np.nan
    assert first_nonfinite(chunk) == ("q", 6)
    chunk["t"][3] = np.inf
    assert first_nonfinite(chunk) == ("t", 3)  # the earliest row wins, whatever the series
    assert first_nonfinite({}) is None
