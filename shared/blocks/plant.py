"""The robot as a simulated plant: eq. 1 (master) and eq. 2 (slave) integrated at ``Ts``.

It plays the hardware: its state is what a real driver would hide behind an encoder.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleop_lab.shared import robots
from teleop_lab.shared.robots import Robot


@dataclass(frozen=True, slots=True)
class PlantState:
    """Joint position, velocity, and the acceleration of the last step."""

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray


class Plant:
    """``M q̈ + C q̇ + g + D q̇ = τ + J^T f_ext`` (eq. 1 with ``f_ext = f_h``, eq. 2 with ``−f_e``).

    Semi-implicit Euler: velocity first, then the configuration with ``pin.integrate``; it keeps
    the stiff impedance loops (poles near 400 rad/s, Table 1) stable at ``Ts = 1 ms``.
    """

    def __init__(self, robot: Robot, dt: float) -> None:
        self.robot = robot
        self.dt = dt

    def initial_state(self, q0: np.ndarray | None = None) -> PlantState:
        q = self.robot.q0 if q0 is None else np.asarray(q0, float)
        zero = np.zeros(self.robot.n)
        return PlantState(q, zero, zero)

    def step(self, x: PlantState, tau: np.ndarray, tau_ext: np.ndarray) -> PlantState:
        """Advance one sample under joint torque ``tau`` and external joint torque ``J^T f_ext``."""
        ddq = robots.forward_dynamics(self.robot, x.q, x.dq, tau + tau_ext)
        dq = x.dq + ddq * self.dt
        return PlantState(robots.integrate(self.robot, x.q, dq * self.dt), dq, ddq)
