"""The paper's control law as a pair of :mod:`shared.blocks.law` blocks, beside the baselines'.

:class:`IsmcMaster` is the master's impedance controller (eq. 3, closed loop eq. 5);
:class:`IsmcSlave` the slave's integral sliding-mode impedance controller (eq. 8–11, nominal form
eq. 24), fed by the site's estimator. Their compiled steps :func:`master_step` and
:func:`slave_step` call :mod:`shared.blocks.master_controller` and
:mod:`shared.blocks.slave_controller` and have the signature every law of :mod:`shared.factory`
shares (:mod:`shared.blocks.law`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from teleop_lab.shared.blocks.law import MASTER_OUT, SLAVE_OUT, StatelessMaster, gain_stack
from teleop_lab.shared.blocks.master_controller import MasterImpedanceParams, _impedance_kernel
from teleop_lab.shared.blocks.slave_controller import SlaveISMCParams, _ismc_kernel
from teleop_lab.shared.blocks.smallmat import mtv, mv
from teleop_lab.shared.robots import Robot

CODE = 0


class IsmcMaster(StatelessMaster):
    """The paper's master: the impedance controller of eq. 3 (closed loop eq. 5), stateless.

    ``G = (M̄_m⁻¹, C̄_m, K̄_m, K_f)``."""

    code = CODE

    def __init__(self, robot: Robot, params: MasterImpedanceParams) -> None:
        self.robot, self.params = robot, params
        self.G = gain_stack([np.linalg.inv(params.M_bar), params.C_bar, params.K_bar, params.K_f])


@njit(cache=True)
def master_step(G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, q: np.ndarray, dq: np.ndarray,
                ddq: np.ndarray, f_h: np.ndarray, M: np.ndarray, h: np.ndarray, g: np.ndarray, J: np.ndarray,
                has_remote: bool, r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray, r_w: np.ndarray,
                r_e_in: np.ndarray) -> MASTER_OUT:
    n, m = q.shape[0], f_h.shape[0]
    K_f = G[3, :m, :m]
    f_e_d = r_f_e if has_remote else np.zeros(m)
    u, tau_h, tau_f, ddq_ref = _impedance_kernel(G[0, :n, :n], G[1, :n, :n], G[2, :n, :n], K_f, q, dq, f_h,
                                                 f_e_d, J, M, h)
    # The channel's torque on the master is the reflected force −J^T K_f f_e^d of eq. 5.
    return X, u, tau_h, tau_f, ddq_ref, -tau_f, -mv(K_f, f_e_d), np.zeros(0), np.zeros(0), np.zeros(0)


class IsmcSlave:
    """The paper's slave: ISMC, eq. 8–11 (nominal form eq. 24), fed by the site's estimator.

    State ``X = (S, Ω)`` of eq. 11; ``G`` as :func:`shared.blocks.slave_controller._ismc_kernel`
    takes it, ``c = (exact feed-forward,)``."""

    code = CODE

    def __init__(self, nominal: Robot, params: SlaveISMCParams, dt: float) -> None:
        self.robot, self.params, self.dt = nominal, params, dt
        p = params
        self.G = gain_stack([p.M_bar, p.C_bar, p.K_bar, p.K_p, p.K_i, p.K_g, np.linalg.inv(p.M_bar),
                             p.K_p @ np.linalg.inv(p.M_bar_m), p.C_bar_m, p.K_bar_m])
        self.c = np.array([float(p.feedforward == "exact")])

    def initial_state(self, y: np.ndarray) -> np.ndarray:
        return np.zeros((2, self.robot.n))


@njit(cache=True)
def slave_restart(X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The law's state after a hold: the sliding-mode states restart from zero, their integrals
    referred to a reference the slave was not following."""
    return np.zeros_like(X)


@njit(cache=True)
def slave_step(G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, y: np.ndarray, dq: np.ndarray,
               ddq: np.ndarray, f_e: np.ndarray, M: np.ndarray, h: np.ndarray, g: np.ndarray, J: np.ndarray,
               r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray, r_w: np.ndarray, r_e_in: np.ndarray,
               r_ddq: np.ndarray, r_tau_h: np.ndarray, r_tau_f: np.ndarray) -> SLAVE_OUT:
    u, I_e, q_ref, S, Omega = _ismc_kernel(G, dt, c[0] != 0.0, X[0], X[1], y, dq, ddq, J, f_e, M, h, r_q, r_dq,
                                           r_ddq, r_tau_h, r_tau_f)
    X1 = np.empty_like(X)
    X1[0], X1[1] = S, Omega
    # Port torque: u_s less the nominal model's own compensation (ĥ_s and J^T f_e of eq. 8),
    # i.e. the part of u_s that the master's reference drives.
    return X1, u, q_ref, u - h - mtv(J, f_e), I_e, Omega, np.zeros(0), np.zeros(0), np.zeros(0)
