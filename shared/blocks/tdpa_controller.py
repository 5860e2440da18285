"""``tdpa``: the time-domain passivity approach on a position-position coupling, joint space.

The coupling (a PD on the delayed remote state, each side; not passive under delay by itself):

    τ_c,m = −K (q_m − q_s(t − T)) − B (q̇_m − q̇_s(t − T))
    τ_c,s = −K (q_s − q_m(t − T)) − B (q̇_s − q̇_m(t − T))

Passivity observer and controller (Hannaford & Ryu, "Time-domain passivity control of haptic
interfaces", IEEE TRA 18(1), 2002; Ryu, Kwon & Hannaford, "Stable teleoperation with time-domain
passivity control", IEEE TRA 20(2), 2004), in the energy-reference form for a delayed channel
(Ryu, Artigas & Preusche, "A passive bilateral control scheme for a teleoperator with time-varying
communication delay", Mechatronics 20(7), 2010; Artigas, Ryu, Preusche & Hirzinger, "Network
representation and passivity of delayed teleoperation systems", IROS 2011). At each port ``i``,
per joint, with ``P_i = τ_c,i q̇_i`` the power the channel delivers to the robot:

    E_in,i(n)  = E_in,i(n−1)  + Ts max(0, −P_i(n))     energy the robot put into the channel
    E_out,i(n) = E_out,i(n−1) + Ts max(0,  P_i(n))     energy the channel gave the robot

Each side sends its ``E_in``; the other side receives it ``T`` later. The channel is passive if
neither port ever gives out more than the other side has put in: ``E_out,s(n) ≤ E_in,m(n − D)``
and ``E_out,m(n) ≤ E_in,s(n − D)``. The passivity observer at port ``i`` is

    W_i(n) = E_in,j(n − D) − E_out,i(n − 1) − Ts P_i(n)

and when ``W_i < 0`` the passivity controller (an adaptive damper ``α`` on the port's velocity,
the impedance-causality form) dissipates exactly the excess: ``τ ← τ_c − α q̇`` with
``α = −W_i / (Ts q̇²)``, so ``τ q̇ = (E_in,j(n−D) − E_out,i(n−1)) / Ts``. Since ``τ = P'/q̇`` it
lies between 0 and ``τ_c``: the PC can only weaken the coupling, never add torque.

``D`` is never known: the reference is simply the newest ``E_in`` that has arrived. The master
also has the ismc master's spring to home and damping (local, passive); ``K_p = I``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from teleop_lab.shared.blocks.law import MASTER_OUT, SLAVE_OUT, gain_stack
from teleop_lab.shared.blocks.smallmat import mtv, mv, task_force
from teleop_lab.shared.robots import Robot


@dataclass(frozen=True)
class TDPAParams:
    """Attributes:
    K, B: Coupling stiffness and relative damping (n × n).
    B_local: Local damping at this site (n × n).
    K_home: Local spring to home (n × n; zero at the slave).
    enabled: False: the bare coupling, no passivity controller (the observers still run).
    """

    K: np.ndarray
    B: np.ndarray
    B_local: np.ndarray
    K_home: np.ndarray
    enabled: bool = True


@dataclass(frozen=True, slots=True)
class TDPAState:
    """Energies of this port, per joint (J): what went into the channel and what came out."""

    E_in: np.ndarray
    E_out: np.ndarray


@njit(cache=True)
def passivity_controller(tau_c: np.ndarray, v: np.ndarray, E_ref: np.ndarray, E_in0: np.ndarray,
                         E_out0: np.ndarray, dt: float, enabled: bool,
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sample of the PO/PC at one port: returns the torque to apply and the new energies."""
    n = tau_c.shape[0]
    tau, E_in, E_out = tau_c.copy(), E_in0.copy(), E_out0.copy()
    for i in range(n):
        P = tau_c[i] * v[i]
        if P <= 0.0:
            E_in[i] = E_in0[i] - dt * P  # the robot pushes energy into the channel
            continue
        allowed = max(0.0, (E_ref[i] - E_out0[i]) / dt)  # power the reference still allows
        if enabled and P > allowed:
            # W < 0: α = (P − P') / v², so that τ v = P' (Hannaford & Ryu's PC).
            tau[i] = allowed / v[i]
            P = allowed
        E_out[i] = E_out0[i] + dt * P
    return tau, E_in, E_out


@njit(cache=True)
def _coupling(K: np.ndarray, B: np.ndarray, q: np.ndarray, dq: np.ndarray, q_r: np.ndarray,
              dq_r: np.ndarray) -> np.ndarray:
    return -mv(K, q - q_r) - mv(B, dq - dq_r)


CODE = 3


@njit(cache=True)
def _port(G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, q: np.ndarray, dq: np.ndarray, g: np.ndarray,
          has_remote: bool, r_q: np.ndarray, r_dq: np.ndarray, r_e_in: np.ndarray,
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One port's tick: ``(X⁺ = (E_in, E_out), u, τ)`` (``G = (K, B, B_local, K_home)``)."""
    n = q.shape[0]
    X1 = X.copy()
    if has_remote:
        tau_c = _coupling(G[0], G[1], q, dq, r_q, r_dq)
        E_ref = r_e_in if r_e_in.shape[0] else np.zeros(n)
        tau, X1[0], X1[1] = passivity_controller(tau_c, dq, E_ref, X[0], X[1], dt, c[0] != 0.0)
    else:
        tau = np.zeros(n)
    u = g + tau - mv(G[2], dq) - mv(G[3], q)
    return X1, u, tau


class _TDPASide:
    code = CODE

    def __init__(self, robot: Robot, params: TDPAParams, dt: float) -> None:
        self.robot, self.params, self.dt = robot, params, dt
        self.G = gain_stack([params.K, params.B, params.B_local, params.K_home])
        self.c = np.array([float(params.enabled)])


class TDPAMaster(_TDPASide):
    """Master port: energies ``X = (E_in, E_out)`` start at zero."""

    def initial_state(self) -> np.ndarray:
        return np.zeros((2, self.robot.n))


@njit(cache=True)
def master_step(G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, q: np.ndarray, dq: np.ndarray,
                ddq: np.ndarray, f_h: np.ndarray, M: np.ndarray, h: np.ndarray, g: np.ndarray, J: np.ndarray,
                has_remote: bool, r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray, r_w: np.ndarray,
                r_e_in: np.ndarray) -> MASTER_OUT:
    X1, u, tau = _port(G, c, dt, X, q, dq, g, has_remote, r_q, r_dq, r_e_in)
    return (X1, u, mtv(J, f_h), np.zeros(q.shape[0]), ddq.copy(), tau, task_force(J, tau), np.zeros(0),
            X1[0].copy(), X1[1].copy())


class TDPASlave(_TDPASide):
    """Slave port: its energies survive a watchdog hold, so that the bookkeeping of the two ports
    stays the same channel's (zeroing ``E_out`` would let the slave give out again what it already
    has)."""

    def initial_state(self, y: np.ndarray) -> np.ndarray:
        return np.zeros((2, self.robot.n))


@njit(cache=True)
def slave_restart(X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The state after a hold: unchanged (the energies survive it, :class:`TDPASlave`)."""
    return X


@njit(cache=True)
def slave_step(G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, y: np.ndarray, dq: np.ndarray,
               ddq: np.ndarray, f_e: np.ndarray, M: np.ndarray, h: np.ndarray, g: np.ndarray, J: np.ndarray,
               r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray, r_w: np.ndarray, r_e_in: np.ndarray,
               r_ddq: np.ndarray, r_tau_h: np.ndarray, r_tau_f: np.ndarray) -> SLAVE_OUT:
    X1, u, tau = _port(G, c, dt, X, y, dq, g, True, r_q, r_dq, r_e_in)
    n = y.shape[0]
    return X1, u, r_q.copy(), tau, np.zeros(n), np.zeros(n), np.zeros(0), X1[0].copy(), X1[1].copy()
