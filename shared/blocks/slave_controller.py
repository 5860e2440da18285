"""Slave integral second-order sliding-mode impedance controller, eq. 6–11 (nominal form eq. 24).

Errors against the delayed master (eq. 6): ``q̃ = q_s − K_p q_m^d`` and its derivatives.
Impedance residual (eq. 7): ``I_e = M̄_s q̃̈ + C̄_s q̃̇ + K̄_s q̃ + J_s^T f_e``.

    u_s = M̂_s K_p M̄_m⁻¹ Ψ − M̂_s M̄_s⁻¹ Υ + ĝ_s + Ĉ_s q̇_s + J_s^T f_e − K_g Ω   (8), (24)
    Ψ   = −C̄_m q̇_m^d − K̄_m q_m^d + J^T(q_m^d)(f_h^d − K_f f_e^dd)              (9)
    Υ   = C̄_s q̃̇ + K̄_s q̃ + J_s^T f_e + K_i ∫ sign(I_e)                         (10)
    Ω   = ∫ I_e + K_i ∫∫ sign(I_e)                                              (11)

``M̂, Ĉ, ĝ`` are the controller's nominal model (eq. 24): with a mass mismatch the true plant
differs. Velocity and acceleration come from the estimator, never from the simulator.

Feed-forward: eq. 9 as printed drops ``f_h^d``; it is then exact only while the operator applies
no force. ``exact`` (default) keeps it, so ``M̄_m⁻¹ Ψ`` is the master's delayed acceleration
(eq. 5 delayed); ``paper`` follows the print. The master publishes ``J^T f_h`` and
``J^T K_f f_e^d`` so the slave needs no master kinematics.

Discrete form at ``Ts``: the states are ``S = ∫ sign(I_e)`` and ``Ω``; ``S += sign(I_e) Ts``,
``Ω += (I_e + K_i S) Ts``. The sign is integrated, so ``u_s`` is continuous (no chattering).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from numba import njit

from teleop_lab.shared import robots
from teleop_lab.shared.blocks.smallmat import mtv, mv
from teleop_lab.shared.robots import Robot

Feedforward = Literal["exact", "paper"]


@dataclass(frozen=True)
class SlaveISMCParams:
    """Gains of eq. 8–11 (joint space, n × n) and the master impedance the slave assumes.

    Attributes:
        M_bar, C_bar, K_bar: Desired slave impedance ``M̄_s``, ``C̄_s``, ``K̄_s``.
        K_p: Position scaling ``K_p``.
        K_i: Gain of the integrated sign (eq. 10, 11).
        K_g: Gain on ``Ω`` (eq. 8); ``Ω`` decays at the rate ``M̄_s M_s⁻¹ K_g`` (eq. 15).
        M_bar_m, C_bar_m, K_bar_m: The master's desired impedance (eq. 9).
        feedforward: ``exact`` or ``paper`` (see module docstring).
    """

    M_bar: np.ndarray
    C_bar: np.ndarray
    K_bar: np.ndarray
    K_p: np.ndarray
    K_i: np.ndarray
    K_g: np.ndarray
    M_bar_m: np.ndarray
    C_bar_m: np.ndarray
    K_bar_m: np.ndarray
    feedforward: Feedforward = "exact"


@dataclass(frozen=True, slots=True)
class SlaveISMCState:
    """``S = ∫ sign(I_e)`` and ``Ω`` of eq. 11."""

    S: np.ndarray
    Omega: np.ndarray


class MasterReference(NamedTuple):
    """What the slave knows of the master, as received (all delayed by the unknown ``T``)."""

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    tau_h: np.ndarray  # J^T f_h^d
    tau_f: np.ndarray  # J^T K_f f_e^dd


class SlaveCommand(NamedTuple):
    u: np.ndarray
    I_e: np.ndarray
    q_ref: np.ndarray  # K_p q_m^d


class SlaveISMC:
    """``step`` is pure: it returns the next ``(S, Ω)`` and the torque, changing nothing."""

    def __init__(self, nominal: Robot, params: SlaveISMCParams, dt: float) -> None:
        self.robot = nominal
        self.params = params
        self.dt = dt
        p = params
        # The gains, stacked once for the compiled step.
        self._G = np.ascontiguousarray(np.stack([
            p.M_bar, p.C_bar, p.K_bar, p.K_p, p.K_i, p.K_g, np.linalg.inv(p.M_bar),
            p.K_p @ np.linalg.inv(p.M_bar_m), p.C_bar_m, p.K_bar_m]), dtype=float)
        self._exact = p.feedforward == "exact"

    def initial_state(self) -> SlaveISMCState:
        z = np.zeros(self.robot.n)
        return SlaveISMCState(z, z)

    def step(
        self,
        x: SlaveISMCState,
        q: np.ndarray,
        dq: np.ndarray,
        ddq: np.ndarray,
        f_e: np.ndarray,
        ref: MasterReference,
    ) -> tuple[SlaveISMCState, SlaveCommand]:
        """One sample: ``q`` measured, ``dq``/``ddq`` estimated, ``f_e`` measured (task space)."""
        r = self.robot
        u, I_e, q_ref, S, Omega = _ismc_kernel(
            self._G, self.dt, self._exact, x.S, x.Omega, q, dq, ddq, robots.J(r, q), f_e,
            robots.M(r, q), robots.h(r, q, dq), ref.q, ref.dq, ref.ddq, ref.tau_h, ref.tau_f)
        return SlaveISMCState(S, Omega), SlaveCommand(u, I_e, q_ref)


@njit(cache=True)
def _ismc_kernel(G: np.ndarray, dt: float, exact: bool, S0: np.ndarray, Omega0: np.ndarray, q: np.ndarray,
                 dq: np.ndarray, ddq: np.ndarray, J: np.ndarray, f_e: np.ndarray, M: np.ndarray, h: np.ndarray,
                 q_m: np.ndarray, dq_m: np.ndarray, ddq_m: np.ndarray, tau_h: np.ndarray, tau_f: np.ndarray,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 6–11 in one compiled pass (G: M̄_s, C̄_s, K̄_s, K_p, K_i, K_g, M̄_s⁻¹, K_p M̄_m⁻¹, C̄_m, K̄_m)."""
    M_bar, C_bar, K_bar, K_p, K_i, K_g, M_bar_inv, Kp_Mm_inv, C_bar_m, K_bar_m = (
        G[0], G[1], G[2], G[3], G[4], G[5], G[6], G[7], G[8], G[9])
    q_ref = mv(K_p, q_m)
    e, de, dde = q - q_ref, dq - mv(K_p, dq_m), ddq - mv(K_p, ddq_m)  # eq. 6
    tau_e = mtv(J, f_e)  # J_s^T f_e
    I_e = mv(M_bar, dde) + mv(C_bar, de) + mv(K_bar, e) + tau_e  # eq. 7
    S = S0 + np.sign(I_e) * dt
    Omega = Omega0 + (I_e + mv(K_i, S)) * dt  # eq. 11, differentiated
    tau_master = tau_h - tau_f if exact else -tau_f
    Psi = -mv(C_bar_m, dq_m) - mv(K_bar_m, q_m) + tau_master  # eq. 9
    Upsilon = mv(C_bar, de) + mv(K_bar, e) + tau_e + mv(K_i, S)  # eq. 10
    u = mv(M, mv(Kp_Mm_inv, Psi) - mv(M_bar_inv, Upsilon)) + h + tau_e - mv(K_g, Omega)  # eq. 8 / 24
    return u, I_e, q_ref, S, Omega
