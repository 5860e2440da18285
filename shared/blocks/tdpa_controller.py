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

from teleop_lab.shared.blocks.law import MasterOutput, Remote, SlaveOutput, gravity, task_force
from teleop_lab.shared.blocks.smallmat import mv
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


class _TDPASide:
    def __init__(self, robot: Robot, params: TDPAParams, dt: float) -> None:
        self.robot, self.params, self.dt = robot, params, dt
        self._zero = np.zeros(robot.n)

    def _tick(self, x: TDPAState, q: np.ndarray, dq: np.ndarray, remote: Remote | None,
              ) -> tuple[TDPAState, np.ndarray, np.ndarray]:
        p = self.params
        if remote is None:
            tau = self._zero
            E_in, E_out = x.E_in, x.E_out
        else:
            tau_c = _coupling(p.K, p.B, q, dq, np.asarray(remote.q, float), np.asarray(remote.dq, float))
            E_ref = np.asarray(remote.e_in, float) if len(remote.e_in) else self._zero
            tau, E_in, E_out = passivity_controller(tau_c, dq, E_ref, x.E_in, x.E_out, self.dt, p.enabled)
        u = gravity(self.robot, q) + tau - mv(p.B_local, dq) - mv(p.K_home, q)
        return TDPAState(E_in, E_out), u, tau


class TDPAMaster(_TDPASide):
    """Master port: energies start at zero."""

    def initial_state(self) -> TDPAState:
        return TDPAState(self._zero.copy(), self._zero.copy())

    def step(self, x: TDPAState, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, f_h: np.ndarray, J: np.ndarray,
             remote: Remote | None) -> tuple[TDPAState, MasterOutput]:
        x, u, tau = self._tick(x, q, dq, remote)
        return x, MasterOutput(u, J.T @ f_h, self._zero, ddq, tau, task_force(J, tau), e_in=x.E_in, e_out=x.E_out)


class TDPASlave(_TDPASide):
    """Slave port: its energies survive a watchdog hold, so that the bookkeeping of the two ports
    stays the same channel's (zeroing ``E_out`` would let the slave give out again what it already
    has)."""

    def initial_state(self, y: np.ndarray) -> TDPAState:
        return TDPAState(self._zero.copy(), self._zero.copy())

    def restart(self, x: TDPAState, y: np.ndarray) -> TDPAState:
        return x

    def step(self, x: TDPAState, y: np.ndarray, dq: np.ndarray, ddq: np.ndarray, f_e: np.ndarray,
             remote: Remote) -> tuple[TDPAState, SlaveOutput]:
        x, u, tau = self._tick(x, y, dq, remote)
        return x, SlaveOutput(u, np.asarray(remote.q, float), tau, self._zero, self._zero,
                              e_in=x.E_in, e_out=x.E_out)
