"""``wave``: wave variables (the scattering transformation) on the delayed channel, joint space.

Niemeyer & Slotine, "Stable adaptive teleoperation", IEEE J. Oceanic Eng. 16(1), 1991, and
"Telemanipulation with time delays", IJRR 23(9), 2004 (the line of Anderson & Spong's scattering,
IEEE TAC 34(5), 1989; the paper's ref. 4 builds on it). Per joint, with wave impedance ``b > 0``:

    master:  u_m = (b q̇_m + F_m) / √(2b),   F_m = b q̇_m − √(2b) v_m      (sends u_m, gets v_m)
    slave:   ẋ_sd = (√(2b) u_s − F_s) / b,   v_s = (b ẋ_sd − F_s) / √(2b)   (gets u_s, sends v_s)
    channel: u_s(t) = u_m(t − T),  v_m(t) = v_s(t − T)

The channel's energy ``∫ (F_m q̇_m − F_s ẋ_sd) dt = ½ ∫_{t−T}^{t} (u_m² + v_s²) dτ ≥ 0`` for any
constant ``T``: passive whatever the delay, at the price of wave reflections and position drift
(velocities are transmitted, not positions). The master feels ``−F_m``; the slave's local PD
tracks the commanded ``x_sd = ∫ ẋ_sd``:

    F_s = K_s (x_sd − q_s) + B_s (ẋ_sd − q̇_s)

which is implicit in ``F_s`` (``ẋ_sd`` depends on it); at the sample ``Ts`` with
``x_sd = x_sd⁻ + Ts ẋ_sd`` it solves in closed form: with ``G = K_s Ts + B_s`` and
``A = K_s (x_sd⁻ − q_s) − B_s q̇_s``, ``F_s = (b A + G √(2b) u_s) / (b + G)``.

Wave variables send velocities, so the slave's commanded position drifts from the master's by
``∫ (F_m(t − T) − F_s) / b dt``. Drift compensation in the manner of Niemeyer & Slotine (IJRR 2004,
their drift correction: modify the incoming wave, within what passivity allows): the master's
message carries its position, so the slave knows ``Δ = x_sd − q_m(t − T)``, and it replaces the
incoming wave by the one that would also steer ``x_sd`` back at the rate ``λ``,

    u_c = u_s − λ √(b/2) Δ          (then ``ẋ_sd`` loses ``λ Δ``),

within an energy budget ``E`` (per joint, starting at 0): the wave power that reaches the slave is
``½ u_s'²``, so a ``u_s'`` smaller than ``u_s`` dissipates ``½ (u_s² − u_s'²) Ts``, which is added to
``E``; a larger one is allowed only as far as ``E`` pays for it:

    u_c² ≤ u_s²:  u_s' = u_c,                                  E⁺ = E + ½ (u_s² − u_c²) Ts
    else:         u_s' = sgn(u_c) √(min(u_c², u_s² + 2E/Ts)),  E⁺ = E − ½ (u_s'² − u_s²) Ts

so ``Σ ½ (u_s² − u_s'²) Ts = E ≥ 0`` at every sample: the correction never makes energy, and the
channel's energy is what the plain scheme stores plus ``E`` (:func:`drift_corrected_wave`).
It steers while a wave arrives, and at rest spends what it dissipated while moving; ``λ = 0`` is
the plain scheme.

The master also has ``−K̄_m q_m − B_loc q̇_m`` (the ismc master's spring to home and damping,
``B_loc = C̄_m − D_m`` so the master's total damping is eq. 5's): local and passive.
Gains are diagonal (one wave pair per joint); ``K_p = I`` (no position scaling).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from teleop_lab.shared.blocks.law import MASTER_OUT, SLAVE_OUT, StatelessMaster
from teleop_lab.shared.blocks.smallmat import mtv, task_force
from teleop_lab.shared.robots import Robot


@dataclass(frozen=True)
class WaveParams:
    """Per-joint vectors (n,).

    Attributes:
        b: Wave impedance.
        K_s, B_s: The slave's local PD.
        K_home, B_home: The master's local spring to home and damping.
        lam: The drift correction's rate ``λ`` (1/s, 0: none).
    """

    b: np.ndarray
    K_s: np.ndarray
    B_s: np.ndarray
    K_home: np.ndarray
    B_home: np.ndarray
    lam: np.ndarray


@njit(cache=True)
def _wave_master_kernel(b: np.ndarray, K_home: np.ndarray, B_home: np.ndarray, q: np.ndarray, dq: np.ndarray,
                        v_m: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = q.shape[0]
    u, tau_port, w = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        r = np.sqrt(2.0 * b[i])
        F_m = b[i] * dq[i] - r * v_m[i]
        w[i] = r * dq[i] - v_m[i]  # u_m = (b q̇ + F_m)/√(2b)
        tau_port[i] = -F_m
        u[i] = g[i] - F_m - K_home[i] * q[i] - B_home[i] * dq[i]
    return u, tau_port, w


def drift_rate(K_s: np.ndarray, B_s: np.ndarray) -> np.ndarray:
    """The drift correction's default rate, ``λ = 2 K_s / B_s`` per joint.

    The rule: a drift of the slave's position decays through two first-order lags in series, the
    correction's (``λ``) and the slave PD's following ``x_sd`` (``K_s / B_s``, its dominant pole for
    a light arm); with ``λ = 2 K_s / B_s`` the pair has the −3 dB bandwidth ``0.84 K_s / B_s``,
    within 20 % of the bandwidth the ismc slave's target impedance gives its position error,
    ``K̄_s / C̄_s`` (the defaults ``K_s = K̄_s``, ``B_s = C̄_s``), where ``λ = K_s / B_s`` would give
    0.64 of it. Faster buys little more (``cascade_bandwidth``: 0.91 at 3×, 1 only in the limit).
    """
    return 2.0 * np.asarray(K_s, float) / np.asarray(B_s, float)


def cascade_bandwidth(lam: float, a: float) -> float:
    """The −3 dB frequency (rad/s) of ``λ a / ((s + λ)(s + a))``: where ``(ω² + λ²)(ω² + a²) = 2 λ² a²``."""
    p = lam * lam + a * a
    return float(np.sqrt((-p + np.sqrt(p * p + 4.0 * lam * lam * a * a)) / 2.0))


@njit(cache=True)
def drift_corrected_wave(u_s: float, drift: float, lam: float, b: float, E: float, dt: float
                         ) -> tuple[float, float]:
    """The incoming wave after drift compensation and the budget after it, ``(u_s', E⁺)`` (module
    docstring): ``u_c = u_s − λ √(b/2) Δ``, taken where it carries no more energy than ``u_s``, and
    beyond that only as far as ``E`` pays."""
    u_c = u_s - lam * np.sqrt(0.5 * b) * drift
    if u_c * u_c <= u_s * u_s:
        return u_c, E + 0.5 * (u_s * u_s - u_c * u_c) * dt
    u2 = min(u_c * u_c, u_s * u_s + 2.0 * E / dt)
    return np.copysign(np.sqrt(u2), u_c), max(E - 0.5 * (u2 - u_s * u_s) * dt, 0.0)


@njit(cache=True)
def _wave_slave_kernel(b: np.ndarray, K_s: np.ndarray, B_s: np.ndarray, lam: np.ndarray, dt: float,
                       x_sd0: np.ndarray, E0: np.ndarray, y: np.ndarray, dq: np.ndarray, u_in: np.ndarray,
                       x_md: np.ndarray, g: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = y.shape[0]
    u, F, v, x_sd = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    u_s, E = np.empty(n), np.empty(n)
    for i in range(n):
        u_s[i], E[i] = drift_corrected_wave(u_in[i], x_sd0[i] - x_md[i], lam[i], b[i], E0[i], dt)
    for i in range(n):
        r = np.sqrt(2.0 * b[i])
        G = K_s[i] * dt + B_s[i]
        A = K_s[i] * (x_sd0[i] - y[i]) - B_s[i] * dq[i]
        F[i] = (b[i] * A + G * r * u_s[i]) / (b[i] + G)  # the implicit PD, solved
        xd = (r * u_s[i] - F[i]) / b[i]
        x_sd[i] = x_sd0[i] + dt * xd
        v[i] = u_s[i] - 2.0 * F[i] / r  # v_s = u_s − √(2/b) F_s
        u[i] = g[i] + F[i]
    return u, F, v, x_sd, E


CODE = 2


def _vector_gains(p: WaveParams) -> np.ndarray:
    # c = (b, K_s, B_s, K̄_m, B_home, λ), n entries each.
    return np.concatenate([p.b, p.K_s, p.B_s, p.K_home, p.B_home, p.lam]).astype(float)


class WaveMaster(StatelessMaster):
    """Master side: stateless (the waves' memory is the channel itself)."""

    code = CODE

    def __init__(self, robot: Robot, params: WaveParams) -> None:
        self.robot, self.params = robot, params
        self.G = np.zeros((0, 0, 0))
        self.c = _vector_gains(params)


@njit(cache=True)
def master_step(G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, q: np.ndarray, dq: np.ndarray,
                ddq: np.ndarray, f_h: np.ndarray, M: np.ndarray, h: np.ndarray, g: np.ndarray, J: np.ndarray,
                has_remote: bool, r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray, r_w: np.ndarray,
                r_e_in: np.ndarray) -> MASTER_OUT:
    n = q.shape[0]
    v_m = r_w if has_remote and r_w.shape[0] else np.zeros(n)
    u, tau_port, w = _wave_master_kernel(c[0:n], c[3 * n:4 * n], c[4 * n:5 * n], q, dq, v_m, g)
    return (X, u, mtv(J, f_h), np.zeros(n), ddq.copy(), tau_port, task_force(J, tau_port), w, np.zeros(0),
            np.zeros(0))


class WaveSlave:
    """Slave side: the state is the commanded position and the drift correction's budget, ``X = (x_sd, E)``."""

    code = CODE

    def __init__(self, robot: Robot, params: WaveParams, dt: float) -> None:
        self.robot, self.params, self.dt = robot, params, dt
        self.G = np.zeros((0, 0, 0))
        self.c = _vector_gains(params)

    def initial_state(self, y: np.ndarray) -> np.ndarray:
        # It starts as it restarts after a hold: where the slave stands, with an empty budget.
        y = np.asarray(y, float)
        return slave_restart(np.zeros((2, y.shape[0])), y)


@njit(cache=True)
def slave_restart(X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The state after a hold: from where the slave stands, not where the waves had left it, with
    an empty budget (what the correction dissipated before the hold is not spent after)."""
    out = np.zeros((2, y.shape[0]))
    out[0] = y
    return out


@njit(cache=True)
def slave_step(G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, y: np.ndarray, dq: np.ndarray,
               ddq: np.ndarray, f_e: np.ndarray, M: np.ndarray, h: np.ndarray, g: np.ndarray, J: np.ndarray,
               r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray, r_w: np.ndarray, r_e_in: np.ndarray,
               r_ddq: np.ndarray, r_tau_h: np.ndarray, r_tau_f: np.ndarray) -> SLAVE_OUT:
    n = y.shape[0]
    u_s = r_w if r_w.shape[0] else np.zeros(n)
    # Without a wave there is nothing to correct (u_s' = 0 whatever Δ): r_q is then unused.
    x_md = r_q if r_q.shape[0] == n else X[0]
    u, F, v, x_sd, E = _wave_slave_kernel(c[0:n], c[n:2 * n], c[2 * n:3 * n], c[5 * n:6 * n], dt, X[0], X[1], y,
                                          dq, u_s, x_md, g)
    X1 = np.empty_like(X)
    X1[0], X1[1] = x_sd, E
    return X1, u, x_sd, F, np.zeros(n), np.zeros(n), v, np.zeros(0), np.zeros(0)
