"""The Pinocchio models against the analytic 1-DOF and 2-DOF formulas, and Pinocchio identities."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from teleop_lab.shared import robots
from tests.harness.data import robot_data_dir


def test_one_dof_matches_table_1() -> None:
    r = robots.one_dof(inertia=0.0006, damping=0.0658)
    q, dq = np.array([0.3]), np.array([1.5])
    assert robots.M(r, q) == pytest.approx(np.array([[0.0006]]), rel=1e-4)
    assert robots.h(r, q, dq) == pytest.approx(0.0658 * dq, rel=1e-4)  # no gravity, no Coriolis
    tau = np.array([0.2])
    assert robots.forward_dynamics(r, q, dq, tau) == pytest.approx((tau - 0.0658 * dq) / 0.0006, rel=1e-3)
    assert np.array_equal(robots.J(r, q), np.eye(1))


def _planar_analytic(q: np.ndarray, dq: np.ndarray, l1: float, l2: float, m1: float, m2: float,
                     arm: np.ndarray, elbow: float) -> tuple[np.ndarray, np.ndarray]:
    """Textbook 2R planar arm with uniform rods and rotor inertia; q2 measured from the elbow offset."""
    c2 = math.cos(q[1] + elbow)
    s2 = math.sin(q[1] + elbow)
    I1, I2 = m1 * l1**2 / 12, m2 * l2**2 / 12
    lc1, lc2 = l1 / 2, l2 / 2
    M11 = I1 + I2 + m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + arm[0]
    M12 = I2 + m2 * (lc2**2 + l1 * lc2 * c2)
    M22 = I2 + m2 * lc2**2 + arm[1]
    hc = m2 * l1 * lc2 * s2
    Cdq = np.array([-hc * (2 * dq[0] * dq[1] + dq[1] ** 2), hc * dq[0] ** 2])
    return np.array([[M11, M12], [M12, M22]]), Cdq


def test_planar_2dof_matches_analytic_formulas() -> None:
    r = robots.planar_2dof(home_inertia=(0.02, 0.06), damping=(0.0, 0.0))
    arm = r.model.armature
    rng = np.random.default_rng(0)
    for _ in range(5):
        q, dq = rng.uniform(-1.5, 1.5, 2), rng.uniform(-2, 2, 2)
        M_ref, Cdq_ref = _planar_analytic(q, dq, 0.2, 0.2, 0.05, 0.05, arm, math.pi / 2)
        assert robots.M(r, q) == pytest.approx(M_ref, abs=1e-9)
        assert robots.h(r, q, dq) == pytest.approx(Cdq_ref, abs=1e-9)
    # Table 2 read as the inertia at home: M(0) has the table's diagonal.
    assert np.diag(robots.M(r, np.zeros(2))) == pytest.approx([0.02, 0.06])


def test_aba_inverts_rnea_with_damping() -> None:
    r = robots.planar_2dof(damping=(0.05, 0.07))
    q, dq, ddq = np.array([0.2, -0.4]), np.array([0.5, -1.0]), np.array([3.0, -2.0])
    tau = pin.rnea(r.model, r.data, q, dq, ddq) + r.D * dq
    assert robots.forward_dynamics(r, q, dq, tau) == pytest.approx(ddq, abs=1e-9)


def test_task_jacobian_is_derivative_of_task_position() -> None:
    r = robots.planar_2dof()
    q = np.array([0.4, -0.3])
    eps = 1e-7
    numeric = np.column_stack([(robots.x_task(r, q + eps * e) - robots.x_task(r, q - eps * e)) / (2 * eps)
                               for e in np.eye(2)])
    assert robots.J(r, q) == pytest.approx(numeric, abs=1e-6)
    # q = 0 is the L-shaped pose, well away from the stretched-arm singularity.
    assert abs(np.linalg.det(robots.J(r, np.zeros(2)))) > 0.01


def test_scaled_model_scales_inertia() -> None:
    r = robots.planar_2dof()
    q = np.array([0.1, 0.7])
    assert robots.M(robots.scaled(r, 1.3), q) == pytest.approx(1.3 * robots.M(r, q))


@pytest.mark.skipif(robot_data_dir() is None, reason="example-robot-data is not installed")
def test_urdf_from_example_robot_data() -> None:
    path = robot_data_dir() / "double_pendulum_description" / "urdf" / "double_pendulum_simple.urdf"
    r = robots.from_urdf(path)
    assert r.n == 2 and r.task == "cartesian" and r.task_dim == 3
    q = np.array([0.3, -0.2])
    Mq = robots.M(r, q)
    assert np.all(np.linalg.eigvalsh(Mq) > 0)
    tau = pin.rnea(r.model, r.data, q, np.zeros(2), np.zeros(2))
    assert robots.forward_dynamics(r, q, np.zeros(2), tau + r.D * 0) == pytest.approx(np.zeros(2), abs=1e-8)
    assert robots.J(r, q).shape == (3, 2)


def test_urdf_that_does_not_load_names_the_file(tmp_path) -> None:  # noqa: ANN001
    bad = tmp_path / "broken.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(ValueError, match="broken.urdf"):
        robots.from_urdf(bad)
    with pytest.raises(ValueError, match="missing.urdf"):
        robots.from_urdf(tmp_path / "missing.urdf")
