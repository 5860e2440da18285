"""The verdicts of the services benchmark (bench/services_cpu.py) across its rounds: an aim is met
only when every round meets it, not met when none does, and not resolved when they disagree."""

from __future__ import annotations

import numpy as np
import pytest

from bench.services_cpu import floor_against_aims, judged, measures


def test_an_aim_is_judged_on_every_round() -> None:
    assert judged([1.8, 1.9, 2.0], 2.0) == "≤ 2: met in every round"
    assert judged([2.1, 2.4, 2.2], 2.0) == "≤ 2: **not met** in any round (median × 1.10)"
    assert judged([1.9, 2.1, 2.0], 2.0) == "≤ 2: not resolved (the rounds lie on both sides)"
    assert judged([float("nan"), 1.0], 2.0) == "not measured"


def test_each_service_is_held_against_its_own_rounds_floor() -> None:
    fl = {"cpu": {"site a": 0.10, "site b": 0.12, "forwarder": 0.05, "router": 0.2},
          "latency_ms": np.array([0.2, 0.3, 0.4])}
    run = {"cpu": {"router": 0.01, "netem": 0.125, "slave": 0.22, "master": 0.11, "demo (supervisor)": 0.0},
           "loops": {"master": {"windows": 20, "overrun_rate": 0.001, "p99_ms": 1.1}, "slave": {}},
           "latency_ms": np.array([0.3, 0.39, 0.5]), "delay_error_ms": {0.25: np.array([0.1, -0.6])}}
    m = measures(fl, run, headless=True)
    assert m["slave CPU ÷ floor"] == (0.22 / 0.11, 2.0) and m["master CPU ÷ floor"] == (1.0, 2.0)
    assert m["netem CPU ÷ floor"] == (2.5, 2.5)
    assert m["whole demo (cores)"] == (pytest.approx(0.465), 0.6)
    assert m["master overruns (%)"] == (0.1, 0.5) and "slave overruns (%)" not in m  # no statistics: not judged
    assert m["latency p50 ÷ forwarder's"] == (0.39 / 0.3, 1.3)
    assert m["delay error p99 at T = 0.25 s (ms)"][1] == 0.5
    assert "whole demo (cores)" not in measures(fl, run, headless=False)


def test_the_report_says_where_the_floor_itself_misses_an_aim() -> None:
    loops = {"site a": {"ticks": 1000, "overruns": 3}, "site b": {"ticks": 1000, "overruns": 5}}
    quiet = {"loops": loops, "latency_ms": np.linspace(0.4, 0.6, 101)}
    assert floor_against_aims(quiet) == []  # 0.40 % overruns, spread 0.198 ms: both under the aims
    busy = {"loops": {"site a": {"ticks": 1000, "overruns": 9}, "site b": {"ticks": 1000, "overruns": 5}},
            "latency_ms": np.concatenate([np.full(98, 0.5), [3.5, 3.5]])}
    overrun, spread = floor_against_aims(busy)
    assert "overran 0.70 %" in overrun
    # 98 samples of 0.5 ms and 2 of 3.5: p99 (rank 98.01 of 0-99) 3.5, p50 0.5
    assert "p99 − p50 = 3.000 ms, 6.0×" in spread
