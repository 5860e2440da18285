"""Master impedance controller, eq. 3 (printed as "(2)"); closed loop eq. 5.

    u_m = h_m(q_m, q̇_m) − J^T f_h + M_m M̄_m⁻¹ ( J^T Δf_h − C̄_m q̇_m − K̄_m q_m ),
    Δf_h = f_h − K_f f_e^d

where ``h_m = C_m q̇_m + g_m`` plus the rig's viscous damping ``D q̇`` (Table 1's ``c_m``), so that
the closed loop is exactly eq. 5: ``M̄_m q̈_m + C̄_m q̇_m + K̄_m q_m = J^T (f_h − K_f f_e^d)``.
The print has ``−C_m q̇_m`` inside the braces; it is the desired damping ``−C̄_m q̇_m``
(docs/paper-reading.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from teleop_lab.shared import robots
from teleop_lab.shared.blocks.smallmat import mtv, mv
from teleop_lab.shared.robots import Robot


@dataclass(frozen=True)
class MasterImpedanceParams:
    """Desired master impedance (joint space) and force-reflection gain (task space).

    Attributes:
        M_bar, C_bar, K_bar: ``M̄_m``, ``C̄_m``, ``K̄_m`` (n × n).
        K_f: Force-feedback gain ``K_f`` (task_dim × task_dim).
    """

    M_bar: np.ndarray
    C_bar: np.ndarray
    K_bar: np.ndarray
    K_f: np.ndarray


class MasterCommand(NamedTuple):
    """Controller output: torque ``u_m`` and the terms the slave needs for eq. 9."""

    u: np.ndarray
    tau_h: np.ndarray  # J^T f_h
    tau_f: np.ndarray  # J^T K_f f_e^d
    ddq_ref: np.ndarray  # M̄⁻¹ (J^T Δf_h − C̄ q̇ − K̄ q): the acceleration eq. 5 imposes


class MasterImpedance:
    """Stateless: ``step`` maps the master's state and forces to ``u_m`` (eq. 3)."""

    def __init__(self, robot: Robot, params: MasterImpedanceParams) -> None:
        self.robot = robot
        self.params = params
        self.M_bar_inv = np.linalg.inv(params.M_bar)

    def step(self, q: np.ndarray, dq: np.ndarray, f_h: np.ndarray, f_e_d: np.ndarray,
             J: np.ndarray | None = None) -> MasterCommand:
        """``J`` may be passed when the caller already has ``J(q)``."""
        p, r = self.params, self.robot
        Jq = robots.J(r, q) if J is None else J
        return MasterCommand(*_impedance_kernel(self.M_bar_inv, p.C_bar, p.K_bar, p.K_f, q, dq, f_h, f_e_d,
                                                Jq, robots.M(r, q), robots.h(r, q, dq)))


@njit(cache=True)
def _impedance_kernel(M_bar_inv: np.ndarray, C_bar: np.ndarray, K_bar: np.ndarray, K_f: np.ndarray, q: np.ndarray,
                      dq: np.ndarray, f_h: np.ndarray, f_e_d: np.ndarray, J: np.ndarray, M: np.ndarray,
                      h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    tau_h = mtv(J, f_h)
    tau_f = mtv(J, mv(K_f, f_e_d))
    ddq_ref = mv(M_bar_inv, tau_h - tau_f - mv(C_bar, dq) - mv(K_bar, q))  # eq. 5
    u = h - tau_h + mv(M, ddq_ref)  # eq. 3
    return u, tau_h, tau_f, ddq_ref
