"""``teleop sweep`` beyond one process: the same CSVs from this process and a Dask ``LocalCluster``,
a killed worker's cases retried to completion, a case that raises as a failed row, a stuck case
timed out, the seed statistics and the command's refusals of bad input.

Every cluster here is a real ``LocalCluster`` of real worker processes on 127.0.0.1.
"""

from __future__ import annotations

import csv
import math
import os
import signal
import socket
import statistics
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from teleop_lab.shared import dispatch, sweep
from teleop_lab.shared.analysis import seedstats


def _csvs(rows: list[dict[str, object]], folder: Path) -> tuple[bytes, bytes]:
    folder.mkdir()
    sweep.write_csv(rows, folder / "sweep.csv")
    seedstats.write_summary(seedstats.summarize(rows, sweep.CELL, sweep.METRICS), folder / "summary.csv",
                            sweep.CELL, sweep.METRICS)
    return (folder / "sweep.csv").read_bytes(), (folder / "summary.csv").read_bytes()


def _bad_robot(tmp_path: Path) -> Path:
    # Loads (the file is only opened when the sites are built): every run of it raises on its worker.
    path = tmp_path / "bad.toml"
    path.write_text('base = "paper-1dof"\n[slave.robot]\nkind = "urdf"\nurdf = "missing.urdf"\nee_frame = "tool"\n')
    return path


@pytest.fixture(scope="module")
def cluster() -> Iterator[object]:
    """One LocalCluster of 2 worker processes for the module (its start is most of a test's time)."""
    c = dispatch.local_cluster(2)
    try:
        yield c
    finally:
        c.close()


def test_this_process_and_a_local_cluster_give_byte_identical_csvs(tmp_path: Path, cluster: Any) -> None:
    axes = dict(scenario="paper-1dof", controllers=["ismc", "wave"], delays=[0.2], seeds=[0, 1], duration=1.0,
                jitters=[0.0, 0.02])
    here = sweep.run_grid(**axes, jobs=1, progress=False)  # type: ignore[arg-type]
    there = sweep.run_grid(**axes, scheduler=cluster.scheduler_address, progress=False)  # type: ignore[arg-type]
    a, b = _csvs(here, tmp_path / "here"), _csvs(there, tmp_path / "cluster")
    assert a == b
    # 2 laws x 2 seeds: 4 references, and 4 x 2 jitters delayed runs; every row names every axis.
    assert len(here) == 12 and all(r["status"] == "ok" for r in here)
    header = a[0].decode().splitlines()[0].split(",")
    assert header == sweep.COLUMNS and header[:len(sweep.AXES)] == sweep.AXES
    assert {(r["delay_s"], r["jitter_s"]) for r in here} == {(0.0, 0.0), (0.2, 0.0), (0.2, 0.02)}
    assert all(r["delay_back_s"] == r["delay_s"] for r in here)  # no --delays-back: T2 = T1
    assert all(r["hand"] == "none" for r in here)  # no --hands: the scenario's force source
    # summary.csv: one row per cell (every axis but the seed), over the 2 seeds.
    summary = a[1].decode().splitlines()
    n = len(sweep.CELL)  # then seeds, stable
    assert len(summary) == 1 + 6 and all(line.split(",")[n:n + 2] == ["2", "2"] for line in summary[1:])


def test_delays_back_is_the_papers_t2_of_each_delayed_run() -> None:
    """``--delays-back``: each delay > 0 as T1 with each T2; a row is the experiment with
    ``channel.delay_forward = T1``, ``channel.delay_back = T2`` (the same metrics, exactly)."""
    from teleop_lab.shared.experiment import run as run_experiment
    from teleop_lab.shared.scenario import load

    rows = sweep.run_grid("paper-1dof", ["ismc"], [0.2], [0], duration=1.0, jobs=1, progress=False,
                          delays_back=[0.05, 0.2])
    assert [(r["delay_s"], r["delay_back_s"]) for r in rows] == [(0.0, 0.0), (0.2, 0.05), (0.2, 0.2)]
    asym = rows[1]
    m = run_experiment(scenario=load("paper-1dof", {"duration": 1.0, "seed": 0, "channel.delay_forward": 0.2,
                                                    "channel.delay_back": 0.05})).metrics
    for key in ("tracking_nrmse", "tracking_nrmse_free", "tracking_max_error", "max_torque_slave"):
        assert asym[key] == m[key] or (math.isnan(asym[key]) and math.isnan(m[key])), key  # type: ignore[arg-type]
    assert asym["tracking_nrmse"] != rows[2]["tracking_nrmse"]  # T2 changed the run


def test_profiles_sine_swings_the_delay_about_each_t_and_seed_operator_draws_the_operator() -> None:
    """``--profiles constant sine``: each delayed case also with the sweep's sine about its T (a row is
    the experiment with that profile, exactly, and the profile changed the run; the reference stays
    delay-free). ``--seed-operator``: the seed also sets operator.seed, so seeds give different forces."""
    from teleop_lab.shared.experiment import run as run_experiment
    from teleop_lab.shared.scenario import load

    rows = sweep.run_grid("paper-1dof", ["ismc"], [0.2], [0, 1], duration=2.0, jobs=1, progress=False,
                          profiles=["constant", "sine"], operator_seed=True)
    assert [(r["delay_s"], r["profile"], r["seed"]) for r in rows] == [
        (0.0, "constant", 0), (0.0, "constant", 1), (0.2, "constant", 0), (0.2, "constant", 1),
        (0.2, "sine", 0), (0.2, "sine", 1)]
    sine = rows[4]
    m = run_experiment(scenario=load("paper-1dof", {
        "duration": 2.0, "seed": 0, "operator.seed": 0, "channel.delay": 0.2,
        "channel.profile": {"kind": "sine", "amplitude": sweep.PROFILE_SINE_SHARE * 0.2,
                            "frequency_hz": sweep.PROFILE_SINE_HZ}})).metrics
    for key in ("tracking_nrmse", "tracking_max_error", "max_torque_slave"):
        assert math.isfinite(m[key]) and sine[key] == m[key], key
    assert sine["tracking_max_error"] != rows[2]["tracking_max_error"]  # the swing changed the run
    # operator.seed follows the seed: the two references are different runs of the same law.
    assert rows[0]["max_torque_slave"] != rows[1]["max_torque_slave"]
    same = sweep.run_grid("paper-1dof", ["ismc"], [], [0, 1], duration=2.0, jobs=1, progress=False)
    m0 = run_experiment(scenario=load("paper-1dof", {"duration": 2.0, "seed": 1})).metrics
    assert same[1]["max_torque_slave"] == m0["max_torque_slave"]  # without it: the scenario's operator.seed


def test_hands_runs_each_case_with_the_force_source_and_with_the_arm(tmp_path: Path) -> None:
    """``--hands none arm``: every case, its T = 0 reference included, once per hand; an arm row is
    ``teleop experiment`` with ``operator.hand.kind = "arm"`` (the same metrics, exactly), and the arm
    changed the run; its record is under ``_Harm``."""
    from teleop_lab.shared.experiment import run as run_experiment
    from teleop_lab.shared.scenario import load

    out = tmp_path / "sw"
    assert sweep.main(["--controllers", "ismc", "--delays", "0.2", "--duration", "2", "--jobs", "1",
                       "--no-progress", "--hands", "none", "arm", "--out", str(out)]) == 0
    with (out / "sweep.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["delay_s"], r["hand"]) for r in rows] == [("0", "arm"), ("0", "none"), ("0.2", "arm"),
                                                         ("0.2", "none")]
    assert (out / "runs" / "ismc_T0.2_Harm_seed0" / "record.mcap").is_file()
    assert (out / "runs" / "ismc_T0.2_seed0" / "record.mcap").is_file()
    assert "## paper-1dof: T = 0.2 s, jitter 0 s, loss 0, mass mismatch 0, hand arm" in (out / "report.md").read_text()
    m = run_experiment(scenario=load("paper-1dof", {"duration": 2.0, "seed": 0, "channel.delay": 0.2,
                                                    "operator.hand.kind": "arm"})).metrics
    arm, source = rows[2], rows[3]
    for key in ("tracking_nrmse", "tracking_max_error", "max_torque_slave"):
        assert math.isfinite(m[key]) and float(arm[key]) == pytest.approx(m[key], rel=1e-8), key
    assert arm["tracking_max_error"] != source["tracking_max_error"]


def test_a_killed_worker_loses_no_case_and_a_raising_case_is_a_failed_row(tmp_path: Path, cluster: Any) -> None:
    backend = dispatch.DaskBackend(cluster.scheduler_address)
    try:
        # A case that raises on its worker: tried twice, then a failed row with its error.
        bad = sweep.run_sweep(sweep.make_grid([str(_bad_robot(tmp_path))], ["wave"], [0.2], [0], 1.0), backend,
                              progress=False)
        assert [r["status"] for r in bad.rows] == ["failed", "failed"]
        assert all(str(r["error"]).startswith("failed 2 times: ScenarioError: slave.robot") and
                   "does not load" in str(r["error"]) for r in bad.rows)
        assert len(bad.failed) == 2 and all(math.isnan(float(r["ref_nrmse"])) for r in bad.rows)  # type: ignore[arg-type]

        grid = sweep.make_grid(["paper-1dof"], ["wave"], [0.2], [0, 1], duration=3.0)
        done: dict[str, sweep.SweepResult] = {}
        run = threading.Thread(target=lambda: done.setdefault("res", sweep.run_sweep(grid, backend, progress=False)))
        pids = backend.client.run(os.getpid)
        run.start()
        # Kill a worker while the scheduler has a case on it (each case runs ~1 s).
        victim = None
        while victim is None and run.is_alive():
            victim = next((w for w, keys in backend.client.processing().items() if keys), None)
            time.sleep(0.02)
        assert victim is not None, "the sweep ended before a case ran"
        os.kill(pids[victim], signal.SIGKILL)
        run.join(timeout=600)
        assert not run.is_alive()
        res = done["res"]
        assert len(res.rows) == grid.size == 4 and all(r["status"] == "ok" for r in res.rows)
        assert res.retried and res.failed == [], (res.retried, res.failed)
        assert all(reasons[0].startswith("its worker died (KilledWorker: tcp://127.0.0.1:")
                   for reasons in res.retried.values()), res.retried
    finally:
        backend.close()
    # The retried cases computed what an undisturbed run does.
    inline = sweep.run_sweep(grid, dispatch.InlineBackend(), progress=False)
    assert _csvs(res.rows, tmp_path / "killed") == _csvs(inline.rows, tmp_path / "inline")


def test_a_stuck_case_times_out_twice_and_fails() -> None:
    backend = dispatch.PoolBackend(1)
    try:
        # time.sleep: a module-level function any worker imports; 60 s is far past the 0.5 s deadline.
        outs = dispatch.run_all(backend, time.sleep, [("stuck", 60)], timeout=0.5)
    finally:
        backend.close()
    assert len(outs) == 1 and outs[0].attempts == 2 and outs[0].value is None
    assert outs[0].reasons == ["timed out after 0.5 s (the case's deadline)"] * 2 == [outs[0].error] * 2


def test_a_finished_case_wakes_its_own_client_with_another_client_open(cluster: Any) -> None:
    # distributed.wait goes through the newest client of the process; a second one open made a case of
    # the first seen only at the end of the wait's timeout. 60 s here: a case of time.sleep(0) that
    # takes half of that is that bug, not a slow host.
    backend = dispatch.DaskBackend(cluster.scheduler_address)
    other = dispatch.DaskBackend("local", 1)  # the newest: the process's default client
    try:
        handle = backend.submit(time.sleep, 0, "wake-1")
        t0 = time.monotonic()
        backend.wait([handle], 60.0)
        assert backend.done(handle) and time.monotonic() - t0 < 30.0
        outs = dispatch.run_all(backend, time.sleep, [("nap", 0)], timeout=60.0)
    finally:
        other.close()
        backend.close()
    # Its own time on the worker and its turnaround here, one inside the other.
    assert len(outs) == 1 and not outs[0].error
    assert 0.0 <= outs[0].run_s <= outs[0].turnaround_s < 30.0


def test_inline_sweep_writes_a_raising_case_as_failed_rows(tmp_path: Path) -> None:
    rows = sweep.run_grid(str(_bad_robot(tmp_path)), ["pd"], [0.1], [0, 1], duration=1.0, jobs=1, progress=False)
    assert len(rows) == 4 and {r["status"] for r in rows} == {"failed"} and not any(r["stable"] for r in rows)
    cells = seedstats.summarize(rows, sweep.CELL, sweep.METRICS)
    assert [(c["seeds"], c["stable"], c["failed"], c["ref_nrmse_n"]) for c in cells] == [(2, 0, 2, 0)] * 2


def test_student_t_interval_and_the_sentences_it_allows() -> None:
    iv = seedstats.interval([1.0, 2.0, 3.0, math.nan])  # a NaN (no value) is not a seed's value
    half = 4.302652729749462 / math.sqrt(3)  # t(0.975, 2 degrees of freedom) x std 1 / sqrt(n)
    assert (iv.n, iv.mean, iv.std) == (3, 2.0, 1.0)
    assert math.isclose(iv.lo, 2.0 - half, rel_tol=1e-12) and math.isclose(iv.hi, 2.0 + half, rel_tol=1e-12)
    one = seedstats.interval([5.0])
    assert one.n == 1 and one.mean == 5.0 and not one.resolved and math.isnan(one.lo)
    far = seedstats.interval([10.0, 11.0, 12.0])
    text, diff = seedstats.compare_sentence("ref_nrmse", "wave", far, "ismc", iv)
    assert diff and text.startswith("ref_nrmse: ismc is lower than wave:") and f"({iv.hi:.4g} < {far.lo:.4g})" in text
    near = seedstats.interval([2.5, 3.5, 4.5])
    text, diff = seedstats.compare_sentence("ref_nrmse", "ismc", iv, "pd", near)
    assert not diff and "not resolved, the intervals overlap" in text
    text, diff = seedstats.compare_sentence("drift", "ismc", iv, "pd", one)
    assert not diff and "not resolved (an interval needs 2 stable seeds or more)" in text


def test_student_t_quantile_meets_its_closed_forms_and_the_normal_limit() -> None:
    q, F = seedstats.student_t_quantile, seedstats.student_t_cdf
    for p in (0.6, 0.9, 0.975, 0.995, 0.9999):
        # 1 degree of freedom (Cauchy): tan(pi (p - 1/2)); 2: (2p - 1) sqrt(2 / (1 - (2p - 1)^2)).
        assert math.isclose(q(p, 1), math.tan(math.pi * (p - 0.5)), rel_tol=1e-12), p
        a = 2 * p - 1
        assert math.isclose(q(p, 2), a * math.sqrt(2 / (1 - a * a)), rel_tol=1e-12), p
        assert math.isclose(q(1 - p, 7), -q(p, 7), rel_tol=1e-15)  # symmetric about 0
        for df in (1, 3, 19, 200):
            assert abs(F(q(p, df), df) - p) < 1e-14, (p, df)  # the inverse of its distribution function
    # Many degrees of freedom: the normal quantile (stdlib's), t = z + (z^3 + z) / (4 df) + O(df^-2).
    z = statistics.NormalDist().inv_cdf(0.975)
    assert abs(q(0.975, 1e4) - (z + (z**3 + z) / 4e4)) < 1e-7
    assert q(0.975, 19) > q(0.975, 29) > q(0.975, 99) > z  # wider with fewer seeds
    for bad in ((0.0, 3), (1.0, 3), (0.975, 0)):
        with pytest.raises(ValueError, match="need 0 < p < 1 and df > 0"):
            q(*bad)


def test_seed_ranges() -> None:
    assert sweep.parse_seeds(["0:3", "7", "2"]) == [0, 1, 2, 7]
    assert sweep.parse_seeds(["0:30"]) == list(range(30))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(("flags", "says"), [
    (["--seeds", "5:2"], "--seeds 5:2: an empty range"),
    (["--seeds", "x"], "--seeds x: not a seed"),
    (["--seeds", "0:x"], "--seeds 0:x: not a seed"),
    (["--scenarios", "paper-1dof", "nope"], "nope"),
    (["--losses", "2"], "--losses 2: must be between 0 and 1"),
    (["--jitters", "-0.1"], "--jitters -0.1: must be between 0 and inf"),
    (["--mass-mismatches", "-1"], "--mass-mismatches -1: must exceed -1"),
    (["--delays-back", "-0.1"], "--delays-back -0.1: must be between 0 and inf"),
    (["--hands", "none", "glove"], "--hands glove: must be one of 'none', 'arm'"),
    (["--profiles", "square"], "--profiles square: must be one of 'constant', 'sine'"),
    (["--case-timeout", "0"], "--case-timeout 0: must be > 0 s"),
    (["--scheduler", "tcp://127.0.0.1:{port}"], "--scheduler tcp://127.0.0.1:{port}: no Dask scheduler answered"),
    (["--scheduler", "http://127.0.0.1:{port}"], "--scheduler http://127.0.0.1:{port}: not a scheduler address"),
])
def test_bad_input_is_one_error_line_exit_2_and_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                              flags: list[str], says: str) -> None:
    port = _free_port()  # nothing listens there
    out = tmp_path / "sw"
    argv = [f.format(port=port) for f in flags]
    assert sweep.main(["--controllers", "wave", "--delays", "0.1", "--duration", "1", "--jobs", "1", "--no-progress",
                       "--out", str(out), *argv]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("error: ") and says.format(port=port) in err[0], err
    assert not out.exists()
