"""``pd``: P+d, a proportional coupling of the delayed positions with damping injection.

Nuño, Basañez, Ortega & Spong (the paper's ref. 5: "Position tracking for nonlinear
teleoperators with variable time-delay", IJRR 28(7), 2009; constant-delay form in Nuño, Ortega,
Barabanov & Basañez, "A globally stable PD controller for bilateral teleoperators", IEEE T-RO
24(3), 2008; unified in Nuño, Basañez & Ortega, "Passivity-based control for bilateral
teleoperation: a tutorial", Automatica 47, 2011), in joint space:

    τ_m = g_m(q_m) − K (q_m − q_s(t − T)) − B_m q̇_m − K̄_m q_m
    τ_s = g_s(q_s) − K (q_s − q_m(t − T)) − B_s q̇_s

Delay-dependent gain condition (the tutorial's P+d proposition, with ``T̄_m = T̄_s = T̄`` the
bound on each one-way delay): ``4 B_m B_s > (T̄_m² + T̄_s²) K²``, i.e. ``T̄ < √(2 B_m B_s) / K``.
Under it the velocities and the position error are bounded and, with ``f_h = f_e = 0``,
``q̇ → 0`` and ``q_m − q_s → 0``. The condition is sufficient, not necessary; the sweep measures
what happens beyond it.

``pf`` (position–force, the force-reflecting PD; Hokayem & Spong, "Bilateral teleoperation: an
historical survey", Automatica 42, 2006, Section 3) keeps this slave and replaces the master's
coupling spring by the slave's measured contact force, scaled as the ismc master scales it:

    τ_m = g_m(q_m) − B_m q̇_m − K̄_m q_m + J_mᵀ (−K_f f_e(t − T))

so at rest in contact ``f_h − K̄_m x_m = K_f f_e``: the force ratio is ``K_f``. Its gains follow a
stated rule: each site's ismc impedance (``K = K̄_s``, ``B_s = C̄_s``, ``B_m`` = the master's share
of ``C̄_m``, ``K̄_m``, ``K_f``), so that at ``T = 0`` it meets a wall with the ismc's stiffness.
Force reflection is not passive under delay: no delay bound is certified.

The term ``−K̄_m q_m`` is not Nuño's: the paper's operator is a force source, and without a spring
to home a force would drive the master pair away. It is the same spring the ismc master's
impedance (eq. 5) has, a passive local element, so it leaves the proof intact (its potential
``½ q_mᵀ K̄_m q_m`` joins the Lyapunov function). ``B_m`` includes the master's share of the
impedance damping. The slave's velocity is the estimator's. No force sensor is used: the
operator feels the coupling spring, which equals ``f_e`` at rest in contact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from teleop_lab.shared.blocks.law import MASTER_OUT, SLAVE_OUT, StatelessMaster, gain_stack
from teleop_lab.shared.blocks.smallmat import mtv, mv, task_force
from teleop_lab.shared.robots import Robot


@dataclass(frozen=True)
class PDParams:
    """Joint-space gains (n × n).

    Attributes:
        K: Coupling stiffness (the same both sides, as the condition assumes).
        B_m, B_s: Damping injection at master and slave.
        K_home: The master's spring to home (``K̄_m``).
    """

    K: np.ndarray
    B_m: np.ndarray
    B_s: np.ndarray
    K_home: np.ndarray


def t_max(p: PDParams) -> float:
    """Largest one-way delay the condition ``4 B_m B_s > 2 T² K²`` certifies (joints decoupled:
    the diagonal gains; the smallest over joints)."""
    k, bm, bs = np.diag(p.K), np.diag(p.B_m), np.diag(p.B_s)
    with np.errstate(divide="ignore"):
        per_joint = np.where(k > 0, np.sqrt(2.0 * bm * bs) / np.where(k > 0, k, 1.0), np.inf)
    return float(np.min(per_joint))


def design_damping(K: np.ndarray, delay_bound: float, floor: np.ndarray, margin: float = 1.2) -> np.ndarray:
    """The damping that meets the condition for ``delay_bound`` with ``margin``: ``B = margin T̄ K / √2``
    (per diagonal entry), and at least ``floor``."""
    b = margin * delay_bound * np.diag(K) / math.sqrt(2.0)
    return np.diag(np.maximum(b, np.diag(floor)))


@njit(cache=True)
def _pd_kernel(K: np.ndarray, B: np.ndarray, K_home: np.ndarray, q: np.ndarray, dq: np.ndarray, q_remote: np.ndarray,
               g: np.ndarray, coupled: bool) -> tuple[np.ndarray, np.ndarray]:
    tau_port = -mv(K, q - q_remote) if coupled else np.zeros(q.shape[0])
    u = g + tau_port - mv(B, dq) - mv(K_home, q)
    return u, tau_port


CODE = 1


class PDMaster(StatelessMaster):
    """Master side of P+d: stateless. ``G = (K, B_m, K̄_m)``."""

    code = CODE

    def __init__(self, robot: Robot, params: PDParams) -> None:
        self.robot, self.params = robot, params
        self.G = gain_stack([params.K, params.B_m, params.K_home])


@njit(cache=True)
def master_step(G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, q: np.ndarray, dq: np.ndarray,
                ddq: np.ndarray, f_h: np.ndarray, M: np.ndarray, h: np.ndarray, g: np.ndarray, J: np.ndarray,
                has_remote: bool, r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray, r_w: np.ndarray,
                r_e_in: np.ndarray) -> MASTER_OUT:
    q_s = r_q if has_remote else q
    u, tau_port = _pd_kernel(G[0], G[1], G[2], q, dq, q_s, g, has_remote)
    return (X, u, mtv(J, f_h), np.zeros(q.shape[0]), ddq.copy(), tau_port, task_force(J, tau_port), np.zeros(0),
            np.zeros(0), np.zeros(0))


CODE_PF = 4


class PFMaster(StatelessMaster):
    """Master side of ``pf``: stateless. ``G = (B_m, K̄_m, K_f)`` (``K_f`` task-space, m × m)."""

    code = CODE_PF

    def __init__(self, robot: Robot, B_m: np.ndarray, K_home: np.ndarray, K_f: np.ndarray) -> None:
        self.robot = robot
        self.G = gain_stack([B_m, K_home, K_f])


@njit(cache=True)
def master_step_pf(G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, q: np.ndarray, dq: np.ndarray,
                   ddq: np.ndarray, f_h: np.ndarray, M: np.ndarray, h: np.ndarray, g: np.ndarray, J: np.ndarray,
                   has_remote: bool, r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray, r_w: np.ndarray,
                   r_e_in: np.ndarray) -> MASTER_OUT:
    n, m = q.shape[0], J.shape[0]
    # The reflected force −K_f f_e(t − T), the newest slave message's (none before the first).
    f_fb = -mv(G[2, :m, :m], r_f_e) if has_remote else np.zeros(m)
    tau_port = mtv(J, f_fb)
    u = g + tau_port - mv(G[0, :n, :n], dq) - mv(G[1, :n, :n], q)
    return (X, u, mtv(J, f_h), np.zeros(n), ddq.copy(), tau_port, f_fb, np.zeros(0), np.zeros(0), np.zeros(0))


class PDSlave:
    """Slave side of P+d: stateless. ``G = (K, B_s, 0)``."""

    code = CODE

    def __init__(self, robot: Robot, params: PDParams) -> None:
        self.robot, self.params = robot, params
        self.G = gain_stack([params.K, params.B_s, np.zeros_like(params.K)])
        self.c = np.zeros(0)

    def initial_state(self, y: np.ndarray) -> np.ndarray:
        return np.zeros((0, self.robot.n))


@njit(cache=True)
def slave_restart(X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The state after a hold: unchanged. The PD keeps no state across a hold."""
    return X


@njit(cache=True)
def slave_step(G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, y: np.ndarray, dq: np.ndarray,
               ddq: np.ndarray, f_e: np.ndarray, M: np.ndarray, h: np.ndarray, g: np.ndarray, J: np.ndarray,
               r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray, r_w: np.ndarray, r_e_in: np.ndarray,
               r_ddq: np.ndarray, r_tau_h: np.ndarray, r_tau_f: np.ndarray) -> SLAVE_OUT:
    u, tau_port = _pd_kernel(G[0], G[1], G[2], y, dq, r_q, g, True)
    n = y.shape[0]
    return X, u, r_q.copy(), tau_port, np.zeros(n), np.zeros(n), np.zeros(0), np.zeros(0), np.zeros(0)
