"""Scenario files: every bad input is one clear line naming the field, exit code 2, nothing written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from teleop_lab.shared.experiment import SimulationError, run
from teleop_lab.shared.loop import build
from teleop_lab.shared.scenario import ScenarioError, builtin_names, load

PAPER = ["paper-1dof", "paper-1dof-delay", "paper-2dof-sine", "paper-2dof-random", "paper-2dof-contact"]


def test_builtin_scenarios_are_all_there_and_load() -> None:
    assert set(PAPER) <= set(builtin_names())
    for name in builtin_names():
        build(load(name))


def test_a_user_file_can_start_from_a_builtin(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text('base = "paper-2dof-sine"\nduration = 3.0\n[channel]\ndelay = 0.1\n[wall]\nposition = 0.3\n')
    s = load(str(f))
    assert s.name == "mine" and s.duration == 3.0 and s.channel.delay == 0.1
    assert s.wall.position == 0.3 and s.slave.K_i == (10.0, 35.0)  # the rest from the base


BAD = [
    ("speed = 3\n", "speed", "unknown key"),
    ("duration = 'long'\n", "duration", "must be a number"),
    ("[slave]\nK_i = [10.0, -3.0]\n", "slave.K_i[1]", "must be >= 0"),
    ("[master]\nM_bar = [[0.7, 0.9], [0.9, 0.87]]\n", "master.M_bar", "positive definite"),
    ("[slave]\nM_bar = [0.02, 0.0]\n", "slave.M_bar[1]", "must be > 0"),
    ("[channel]\ndelay = -0.5\n", "channel.delay", "must be >= 0"),
    ("[slave.robot]\nkind = 'urdf'\nurdf = 'nowhere.urdf'\n", "slave.robot", "does not load"),
    ("[observer]\ndiscretization = 'magic'\n", "observer.discretization", "must be one of"),
    ("[slave]\nK_p = [1.0, 1.0, 1.0]\n", "slave.K_p", "needs 1 or 2"),
    ("[encoder]\ncounts_per_rev = 1.5\n", "encoder.counts_per_rev", "must be an integer"),
]


@pytest.mark.parametrize(("text", "field", "reason"), BAD)
def test_bad_scenario_names_field_and_value(tmp_path: Path, text: str, field: str, reason: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text('base = "paper-2dof-sine"\n' + text)
    with pytest.raises(ScenarioError) as info:
        build(load(str(f)))
    message = str(info.value)
    assert message.startswith(field + " = ") and reason in message and "\n" not in message


def test_cli_bad_scenario_exits_2_and_writes_nothing(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text('base = "paper-1dof"\n[slave]\nK_g = -1.0\n')
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli",
                           "experiment", "--scenario", str(f), "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["error: slave.K_g = -1.0: must be >= 0"]
    assert not out.exists() and list(tmp_path.iterdir()) == [f]
    proc = subprocess.run([sys.executable, "-m", "teleop_lab.shared.cli",
                           "experiment", "--scenario", "paper-1dof",
                           "--delay", "-1", "--out", str(out)], capture_output=True, text=True)
    assert proc.returncode == 2 and "channel.delay = -1.0" in proc.stderr and not out.exists()


def test_nan_stops_the_run_naming_step_and_signal(tmp_path: Path) -> None:
    # 10 ms steps on the stiff 1-DOF impedance (poles near 400 rad/s) diverge: explicit integration
    # is unstable there, so the run must stop and say where, not write garbage.
    s = load("paper-1dof", {"dt": 0.01, "duration": 60.0, "slave.torque_limit": [1e300]})
    with pytest.raises(SimulationError, match=r"non-finite value in \w+ at step \d+ \(t = [\d.]+ s\)"):
        run(scenario=s)


@pytest.mark.parametrize(("forward", "back"), [(0.05, 0.02), (0.0, 0.03)])
def test_each_direction_has_its_own_delay(forward: float, back: float) -> None:
    # channel.delay_forward is T1 (master -> slave), channel.delay_back T2 (slave -> master); each
    # site acts on the other's message of exactly that many steps ago (seq = tick).
    sc = load("paper-2dof-random", {"duration": 0.3, "channel.delay": 0.2, "channel.delay_forward": forward,
                                    "channel.delay_back": back})
    assert (sc.channel.forward, sc.channel.back) == (forward, back)
    loop = build(sc)
    lag_m, lag_s = set(), set()
    for k in range(300):
        m, s, _ = loop.step(k * sc.dt)
        if k >= 200:
            lag_m.add(m.seq - m.echo_seq)
            lag_s.add(s.seq - s.echo_seq)
    assert lag_s == {round(forward / sc.dt)} and lag_m == {round(back / sc.dt)}


def test_channel_delay_sets_both_directions_unless_one_is_set_on_its_own() -> None:
    both = load("paper-1dof", {"channel.delay": 0.3}).channel
    assert (both.forward, both.back) == (0.3, 0.3)
    one = load("paper-1dof", {"channel.delay": 0.3, "channel.delay_back": 0.1}).channel
    assert (one.forward, one.back) == (0.3, 0.1)
    with pytest.raises(ScenarioError, match=r"^channel\.delay_forward = -0\.1: must be >= 0$"):
        load("paper-1dof", {"channel.delay_forward": -0.1})


def test_a_delay_profile_gives_each_message_the_delay_of_its_send_time_and_keeps_order(tmp_path: Path) -> None:
    # Steps: 60 ms, then 10 ms from t = 0.2 s. A message sent after the fall would be due sooner than
    # those held from before it: it waits behind them (order kept), and they come out together.
    sc = load("paper-2dof-random", {"duration": 0.5, "channel.delay": 0.03, "channel.profile.kind": "steps",
                                    "channel.profile.points": [[0.0, 0.06], [0.2, 0.01]]})
    loop = build(sc)
    lag, echoes = {}, []
    for k in range(500):
        _, s, _ = loop.step(k * sc.dt)
        lag[k] = s.seq - s.echo_seq
        echoes.append(s.echo_seq)
    assert {lag[k] for k in range(100, 259)} == {60}  # the last one sent before the fall is due at 0.259 s
    assert lag[259] == 10 and {lag[k] for k in range(259, 500)} == {10}
    assert all(b >= a for a, b in zip(echoes, echoes[1:], strict=False))  # never an older message after a newer one
    # A trace file: rows of t, delay (a header and comments skipped), relative to the scenario file.
    (tmp_path / "trace.csv").write_text("t_s, delay_s  # measured\n0.0, 0.02\n0.1, 0.04\n")
    (tmp_path / "s.toml").write_text('base = "paper-2dof-random"\nduration = 0.3\n'
                                     '[channel.profile]\nkind = "trace"\nfile = "trace.csv"\n')
    loop = build(load(str(tmp_path / "s.toml")))
    lags = [(lambda s: s.seq - s.echo_seq)(loop.step(k * 0.001)[1]) for k in range(300)]
    assert set(lags[50:100]) == {20} and set(lags[200:]) == {40}
    (tmp_path / "trace.csv").write_text("t_s, delay_s\n0.0, 0.02\n0.1, soon\n")
    with pytest.raises(ScenarioError, match=r"^channel\.profile = .*trace\.csv, line 3: '0\.1, soon': must be two"):
        build(load(str(tmp_path / "s.toml")))


def test_delay_profiles_take_their_shape_and_refuse_what_cannot_be_one() -> None:
    from teleop_lab.shared.blocks.channel import DelayProfile, profile_from_dict

    ramp = DelayProfile("points", (1.0, 3.0), (0.1, 0.5))
    assert [ramp.at(t, 9.0) for t in (0.0, 1.0, 2.0, 3.0, 7.0)] == pytest.approx([0.1, 0.1, 0.3, 0.5, 0.5])
    steps = DelayProfile("points", (1.0, 3.0), (0.1, 0.5), linear=False)
    assert [steps.at(t, 9.0) for t in (2.999, 3.0)] == [0.1, 0.5]
    sine = DelayProfile("sine", amplitude=0.05, frequency_hz=0.5)
    assert sine.at(0.5, 0.1) == pytest.approx(0.15) and sine.at(1.5, 0.02) == 0.0  # never below 0
    assert profile_from_dict(ramp.as_dict()) == ramp and profile_from_dict(sine.as_dict()) == sine
    for bad, field in [({"kind": "points", "points": [[1, 0.1], [1, 0.2]]}, "times"),
                       ({"kind": "points", "points": [[0, -0.1]]}, "delays"),
                       ({"kind": "points", "points": []}, "0 times"),
                       ({"kind": "sine", "amplitude": -1}, "amplitude"), ({"kind": "walk"}, "kind"),
                       ({"kind": "sine", "points": []}, "points"), ({"kind": "points", "points": "x"}, "points")]:
        with pytest.raises(ValueError, match=field):
            profile_from_dict(bad)
    with pytest.raises(ScenarioError, match="channel.profile.kind"):
        load("paper-1dof", {"channel.profile.kind": "walk"})


def test_the_waves_drift_rate_is_checked_by_name() -> None:
    from teleop_lab.shared.sites import SlaveSite

    def slave(**overrides: object) -> SlaveSite:
        return SlaveSite(load("paper-1dof", {"controller": "wave", **overrides}))

    assert slave().controller.c[-1] == pytest.approx(2 * 1.5 / 0.15)  # 2 K_s / B_s unless set
    assert slave(**{"wave.drift_rate": [0.0]}).controller.c[-1] == 0.0
    with pytest.raises(ScenarioError, match=r"wave\.drift_rate\[0\] = -1\.0: must be >= 0"):
        slave(**{"wave.drift_rate": [-1.0]})
    with pytest.raises(ScenarioError, match=r"wave\.drift_rate = \[\]: its default 2 K_s / B_s needs wave\.B_s > 0"):
        slave(**{"wave.B_s": [0.0]})


def test_the_operators_hand_is_checked_like_every_field() -> None:
    assert load("paper-1dof").operator.hand.kind == "none"  # a pure force source unless asked
    assert load("paper-1dof", {"operator.hand.kind": "arm"}).operator.hand.stiffness == 135.0
    with pytest.raises(ScenarioError, match=r"operator\.hand\.kind = 'glove': must be one of 'none', 'arm'"):
        load("paper-1dof", {"operator.hand.kind": "glove"})
    with pytest.raises(ScenarioError, match=r"operator\.hand\.mass = -1\.0: must be >= 0"):
        load("paper-1dof", {"operator.hand.mass": -1.0})
