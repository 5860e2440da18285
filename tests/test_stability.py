"""Llewellyn's criterion, eq. 39, on a named band."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from teleop_lab.shared.analysis import stability
from teleop_lab.shared.scenario import load

TABLE_1 = stability.LlewellynGains(C_bar_m=0.2, M_bar_s=0.0005, C_bar_s=0.15, K_bar_s=1.5, k_p=1.0, k_f=0.1)


def test_table_1_t_max_on_a_10_hz_band_is_the_low_frequency_bound() -> None:
    t_max, worst_hz = stability.t_max(TABLE_1, band_hz=10.0)
    bound = math.sqrt(0.2 * 0.15 / (1.0 * 0.1 * 1.5**2))  # T² <= C̄m C̄s / (kp kf K̄s²)
    assert bound == pytest.approx(0.365, abs=1e-3)
    assert t_max == pytest.approx(bound, rel=0.01)
    assert worst_hz < 0.5  # set near ω = 0


def test_the_margin_really_fails_just_above_t_max_and_holds_below() -> None:
    t_max, _ = stability.t_max(TABLE_1, band_hz=10.0)
    w = np.linspace(1e-3, 2 * math.pi * 10, 200001)
    assert stability.margin(TABLE_1, w, 0.98 * t_max).min() >= 0
    assert stability.margin(TABLE_1, w, 1.05 * t_max).min() < 0


def test_no_band_can_be_certified_for_ever_higher_frequencies() -> None:
    # At high ω the passive term vanishes and cos(2ωT) − 1 reaches −2: any T > 0 fails somewhere.
    w = np.linspace(1e4, 2e4, 200001)
    assert stability.margin(TABLE_1, w, 0.01).min() < -0.19


def test_paper_case_1_at_2_s_fails_the_criterion() -> None:
    report = stability.report_dict(load("paper-1dof-delay"))
    assert report["band_hz"] == 10.0 and report["holds"] is False
    assert report["t_max_s"] == pytest.approx(0.365, abs=0.003)
    assert stability.report_dict(load("paper-1dof"))["holds"] is True


def test_teleop_stability_prints_the_llewellyn_object() -> None:
    out = subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli", "stability", "--scenario", "paper-1dof"],
                         capture_output=True, text=True, check=True).stdout
    report = json.loads(out)
    assert {"band_hz", "holds", "t_max_s"} <= set(report)
    assert report["t_max_s"] == pytest.approx(0.365, abs=0.003)
