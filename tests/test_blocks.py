"""Channel, wall, operator signals and sensors: the small blocks, each on its own."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleop_lab.shared.blocks.channel import ChannelParams, DelayLine
from teleop_lab.shared.blocks.environment import Wall, WallParams
from teleop_lab.shared.blocks.operator import Operator, OperatorParams
from teleop_lab.shared.blocks.sensors import Encoder, EncoderParams, ForceSensor, ForceSensorParams

DT = 0.001


@pytest.mark.parametrize("delay", [0.0, 0.001, 0.25, 2.0])
def test_delay_line_delays_by_exactly_T_in_samples(delay: float) -> None:
    line: DelayLine[int] = DelayLine(ChannelParams(delay=delay))
    k_delay = int(round(delay / DT))
    arrivals: dict[int, int] = {}
    for k in range(k_delay + 500):
        line.push(k * DT, k)
        for _, item in line.pop(k * DT):
            arrivals[item] = k
    assert arrivals, "nothing came out"
    assert all(k - sent == k_delay for sent, k in arrivals.items())
    assert list(arrivals) == sorted(arrivals)  # order kept
    assert line.counts.released == len(arrivals) and line.counts.dropped == 0


def test_jitter_keeps_order_and_bounds_the_hold() -> None:
    line: DelayLine[int] = DelayLine(ChannelParams(delay=0.05, jitter=0.02, seed=3))
    held = []
    out = []
    for k in range(3000):
        line.push(k * DT, k)
        for pushed, item in line.pop(k * DT):
            held.append(k * DT - pushed)
            out.append(item)
    assert out == sorted(out) and len(out) > 2800
    assert min(held) >= 0.05 - 1e-9 and max(held) <= 0.07 + DT + 1e-9
    assert np.std(held) > 0.002  # the jitter is there


def test_loss_is_seeded_and_counted() -> None:
    def survivors(seed: int) -> list[int]:
        line: DelayLine[int] = DelayLine(ChannelParams(loss=0.3, seed=seed))
        kept = [k for k in range(10000) if line.push(k * DT, k)]
        assert line.counts.dropped == 10000 - len(kept)
        return kept

    a, b = survivors(7), survivors(7)
    assert a == b
    assert 0.27 < 1 - len(a) / 10000 < 0.33
    assert survivors(8) != a


def test_bad_channel_settings_raise_and_change_nothing() -> None:
    line: DelayLine[int] = DelayLine(ChannelParams(delay=0.1))
    for bad in ({"delay": -0.1}, {"loss": 1.5}, {"jitter": float("nan")}, {"delay": "fast"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            line.configure(**bad)
        assert line.params == ChannelParams(delay=0.1)


def test_wall_pushes_only() -> None:
    I2 = np.eye(2)  # task velocity = J q̇ with J = I
    wall = Wall(WallParams(enabled=True, normal=(1.0, 0.0), position=0.3, stiffness=100.0, damping=5.0), 2)
    assert np.all(wall.force(np.array([0.29, 0.0]), I2, np.array([1.0, 0.0])) == 0)  # not touching
    f = wall.force(np.array([0.31, 0.5]), I2, np.array([0.0, 0.0]))
    assert f == pytest.approx([1.0, 0.0])  # k * 0.01 along the normal
    # Leaving fast: the damper would pull; a wall never pulls.
    assert np.all(wall.force(np.array([0.31, 0.0]), I2, np.array([-1.0, 0.0])) == 0)
    assert np.all(Wall(WallParams(enabled=False), 1).force(np.array([9.0]), np.eye(1), np.zeros(1)) == 0)
    with pytest.raises(ValueError, match="normal"):
        Wall(WallParams(enabled=True, normal=(1.0,)), 2)


def test_operator_signals() -> None:
    sine = Operator(OperatorParams(kind="sine", amplitude=(2.0,), frequency_hz=0.5), 1)
    assert sine.force(0.5, np.zeros(1), np.zeros(1)) == pytest.approx([2.0])
    step = Operator(OperatorParams(kind="step", amplitude=(1.0, -1.0), start_s=1.0, stop_s=2.0), 2)
    assert list(step.force(0.5, np.zeros(2), np.zeros(2))) == [0, 0]
    assert list(step.force(1.5, np.zeros(2), np.zeros(2))) == [1.0, -1.0]
    assert list(step.force(2.5, np.zeros(2), np.zeros(2))) == [0, 0]
    chirp = Operator(OperatorParams(kind="chirp", amplitude=(1.0,), frequency_hz=0.5, frequency_end_hz=5.0,
                                    duration_s=10.0), 1)
    t = np.arange(0, 10, DT)
    y = np.array([chirp.force(tt, np.zeros(1), np.zeros(1))[0] for tt in t])
    crossings_early = np.count_nonzero(np.diff(np.sign(y[:2000])))
    crossings_late = np.count_nonzero(np.diff(np.sign(y[-2000:])))
    assert crossings_late > 4 * crossings_early  # the frequency sweeps up
    coupling = Operator(OperatorParams(kind="coupling", target=(0.3, 0.1), stiffness=20.0, damping=1.0), 2)
    assert coupling.force(0.0, np.array([0.2, 0.1]), np.array([0.0, 1.0])) == pytest.approx([2.0, -1.0])


def test_the_arm_passes_the_intended_force_through_the_hands_damper_and_spring() -> None:
    from teleop_lab.shared.blocks.operator import HandParams

    arm = HandParams(kind="arm")
    rest = np.array([0.2, 0.3])
    op = Operator(OperatorParams(kind="step", amplitude=(1.0, -1.0), hand=arm), 2, rest=rest)
    x, dx = np.array([0.25, 0.3]), np.array([0.1, -0.2])
    # f_h = f* - b x' - k (x - x_rest), with the cited arm's b = 6.45 N s/m, k = 135 N/m.
    assert op.force(0.5, x, dx) == pytest.approx([1.0 - 6.45 * 0.1 - 135 * 0.05, -1.0 + 6.45 * 0.2])
    J = np.array([[0.3, 0.1], [0.0, 0.2]])
    assert np.allclose(op.hand_inertia(J), 0.554 * J.T @ J)
    # No arm: the signal itself and no mass; coupling keeps its own spring-damper as the hand's.
    assert Operator(OperatorParams(kind="step", amplitude=(1.0, -1.0)), 2).hand_inertia(J) is None
    coupling = Operator(OperatorParams(kind="coupling", target=(0.3, 0.1), hand=arm), 2, rest=rest)
    assert coupling.force(0.0, x, dx) == pytest.approx(20.0 * (np.array([0.3, 0.1]) - x) - 1.0 * dx)
    # A joint task space: the hand holds the joint at lever 0.1 m, so k acts as 135 * 0.01 N m/rad.
    joint = Operator(OperatorParams(kind="off", hand=arm), 1, joint_task=True)
    assert joint.force(0.0, np.array([0.1]), np.zeros(1)) == pytest.approx([-1.35 * 0.1])
    assert np.allclose(joint.hand_inertia(np.eye(1)), [[0.554 * 0.01]])


def test_an_intended_push_through_the_arm_rests_where_hand_and_master_impedance_balance() -> None:
    """Eq. 3 at rest in free motion, 1-DOF: K̄_m q = f_h; through the arm f_h = F − k_h q, so
    q = F / (K̄_m + k_h) (as a pure force source: F / K̄_m). The hand's mass, 9× the master's
    inertia here, unknown to the master's law, leaves the loop stable."""
    from teleop_lab.shared.loop import build
    from teleop_lab.shared.scenario import load

    def rest(hand: str) -> tuple[float, float]:
        sc = load("paper-1dof", {"duration": 8.0, "channel.delay": 0.0, "wall.enabled": False, "operator.kind": "step",
                                 "operator.amplitude": [0.2], "operator.hand.kind": hand})
        loop = build(sc)
        qs = [loop.step(k * sc.dt)[0].q[0] for k in range(round(sc.duration / sc.dt))]
        return float(np.mean(qs[-1000:])), float(np.ravel(sc.master.K_bar)[0])

    (q_arm, K_m), (q_force, _) = rest("arm"), rest("none")
    k_h = 135.0 * 0.1**2
    assert q_arm == pytest.approx(0.2 / (K_m + k_h), rel=0.02)
    assert q_force == pytest.approx(0.2 / K_m, rel=0.02)


def test_random_signal_is_seeded_band_limited_and_has_the_rms_asked() -> None:
    def signal(seed: int) -> np.ndarray:
        op = Operator(OperatorParams(kind="random", amplitude=(0.3,), frequency_hz=1.0, seed=seed), 1)
        return np.array([op.force(tt, np.zeros(1), np.zeros(1))[0] for tt in np.arange(0, 48, 0.01)])

    a = signal(5)
    assert np.array_equal(a, signal(5)) and not np.array_equal(a, signal(6))
    assert np.sqrt(np.mean(a**2)) == pytest.approx(0.3, rel=0.2)
    spectrum = np.abs(np.fft.rfft(a)) ** 2
    freqs = np.fft.rfftfreq(len(a), 0.01)
    assert spectrum[freqs > 1.1].sum() < 1e-3 * spectrum.sum()


def test_encoder_quantises_and_force_sensor_is_seeded() -> None:
    enc = Encoder(EncoderParams(counts_per_rev=4096), 1, seed=0)
    step = 2 * math.pi / 4096
    y = enc.measure(np.array([0.1234]))
    assert abs(y[0] - 0.1234) <= step / 2 and (y[0] / step) == pytest.approx(round(y[0] / step))
    noisy = [Encoder(EncoderParams(counts_per_rev=0, noise_std=1e-3), 1, seed=9).measure(np.zeros(1))[0]
             for _ in range(2)]
    assert noisy[0] == noisy[1] != 0.0
    fs = ForceSensor(ForceSensorParams(noise_std=0.02), 2, seed=4)
    samples = np.array([fs.measure(np.ones(2)) for _ in range(5000)])
    assert samples.mean() == pytest.approx(1.0, abs=0.002) and samples.std() == pytest.approx(0.02, rel=0.1)


def test_plant_and_small_solves_agree_with_pinocchio_and_numpy() -> None:
    # The compiled plant solves M q̈ = τ − h from the one rigid-body pass of a tick; it must give
    # what Pinocchio's own forward dynamics (aba) gives. The compiled force solve must give numpy's.
    from teleop_lab.shared import robots
    from teleop_lab.shared.blocks.plant import Plant, PlantState
    from teleop_lab.shared.blocks.smallmat import solve, task_force

    rng = np.random.default_rng(3)
    for robot in (robots.one_dof(), robots.planar_2dof()):
        plant = Plant(robot, DT)
        for _ in range(20):
            q, dq, tau = rng.normal(size=(3, robot.n))
            x = plant.step(PlantState(q, dq, np.zeros(robot.n)), tau, np.zeros(robot.n))
            assert x.ddq == pytest.approx(robots.forward_dynamics(robot, q, dq, tau), rel=1e-10, abs=1e-10)
            assert x.dq == pytest.approx(dq + DT * x.ddq) and x.q == pytest.approx(q + DT * x.dq)
    for shape in ((2, 2), (3, 3), (3, 6), (2, 1)):
        J, tau = rng.normal(size=shape), rng.normal(size=shape[1])
        assert task_force(J, tau) == pytest.approx(np.linalg.lstsq(J.T, tau, rcond=None)[0], rel=1e-8, abs=1e-10)
    x, ok = solve(np.array([[1.0, 2.0], [2.0, 4.0]]), np.ones(2))
    assert not ok and np.array_equal(x, np.zeros(2))  # singular: said, not divided by zero


@pytest.mark.parametrize("overrides", [
    {},  # the scenario's random operator
    {"operator.kind": "sine", "operator.amplitude": [1.0, 0.5], "operator.phase": [0.0, 1.0]},
    {"operator.kind": "chirp", "operator.amplitude": [0.8]},
    {"operator.kind": "step", "operator.amplitude": [1.0, -1.0], "operator.start_s": 0.05, "operator.stop_s": 0.15},
    {"operator.kind": "coupling", "operator.target": [0.3, 0.2], "operator.hand.kind": "arm"},
    {"operator.kind": "sine", "operator.amplitude": [1.0], "operator.hand.kind": "arm"},
])
def test_the_master_step_applies_the_operators_force_at_the_end_effectors_state(overrides: dict) -> None:
    """The force in each master message is ``Operator.force`` at the task position and velocity of
    the state the message reports (the compiled step computes it from its own rigid-body pass)."""
    from teleop_lab.shared import robots
    from teleop_lab.shared.loop import build
    from teleop_lab.shared.scenario import load

    loop = build(load("paper-2dof-random", {"duration": 0.3, **overrides}))
    master = loop.master
    op, r = master.operator, master.robot
    moved = 0.0
    for k in range(250):
        m, _, _ = loop.step(k * 1e-3)
        want = op.force(k * 1e-3, robots.x_task(r, m.q), robots.J(r, m.q) @ m.dq)
        np.testing.assert_allclose(m.f_h, want, rtol=1e-12, atol=1e-12)
        moved = max(moved, float(np.abs(m.f_h).max()))
    assert moved > 0.05  # the operator acted: the identity was checked on a force, not on zeros
