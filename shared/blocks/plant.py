"""The robot as a simulated plant: eq. 1 (master) and eq. 2 (slave) integrated at ``Ts``.

It plays the hardware: its state is what a real driver would hide behind an encoder.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from teleop_lab.shared import robots
from teleop_lab.shared.blocks.smallmat import solve
from teleop_lab.shared.robots import Robot


class PlantState(NamedTuple):
    """Joint position, velocity, and the acceleration of the last step."""

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray


@njit(cache=True)
def semi_implicit_euler(M: np.ndarray, h: np.ndarray, tau: np.ndarray, q: np.ndarray, dq: np.ndarray,
                        dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sample of ``M q̈ + h = τ`` (eq. 1–2, ``h = C q̇ + g + D q̇``, ``τ`` with ``J^T f_ext``):
    velocity first, then position. Returns ``(q⁺, q̇⁺, q̈)``; ``q̈`` is zero where ``M`` is singular
    (no model here has one).

    ``q ⊕ v dt`` is ``q + v dt`` for every model here (``nq == nv``: revolute and prismatic
    joints; :func:`shared.robots.from_urdf` refuses others).
    """
    ddq, _ = solve(M, tau - h)
    dq1 = dq + ddq * dt
    return q + dq1 * dt, dq1, ddq


class Plant:
    """``M q̈ + C q̇ + g + D q̇ = τ + J^T f_ext`` (eq. 1 with ``f_ext = f_h``, eq. 2 with ``−f_e``).

    Semi-implicit Euler: velocity first, then the configuration; it keeps the stiff impedance
    loops (poles near 400 rad/s, Table 1) stable at ``Ts = 1 ms``.
    """

    def __init__(self, robot: Robot, dt: float) -> None:
        self.robot = robot
        self.dt = dt

    def initial_state(self, q0: np.ndarray | None = None) -> PlantState:
        q = self.robot.q0 if q0 is None else np.asarray(q0, float)
        zero = np.zeros(self.robot.n)
        return PlantState(np.array(q, float), zero, zero)

    def step(self, x: PlantState, tau: np.ndarray, tau_ext: np.ndarray) -> PlantState:
        """Advance one sample under joint torque ``tau`` and external joint torque ``J^T f_ext``
        (the sites run :func:`semi_implicit_euler` inside their compiled steps instead)."""
        d = robots.dynamics(self.robot, x.q, x.dq)
        h = d.nle + self.robot.D * x.dq
        q, dq, ddq = semi_implicit_euler(d.M, h, np.asarray(tau, float) + tau_ext, x.q, x.dq, self.dt)
        return PlantState(q, dq, ddq)
