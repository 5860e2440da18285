"""The compiled step of each site: a site's control law, estimator, sensors, safety and plant
in one or two calls a tick, on the site's rigid-body passes (:mod:`shared.rigid_body`), which
these calls compute themselves.

Nothing here is new math: every function called is the one block that defines its equation
(the law's ``master_step``/``slave_step``, :func:`shared.blocks.observer.estimate`, the sensors,
the wall, :func:`shared.blocks.limits.limit_torque`, :func:`shared.blocks.plant.semi_implicit_euler`);
these functions only put them in the order the sites' docstrings state, in compiled code, so a
tick costs a few Python calls instead of dozens (docs/bench-core.md).
"""

from __future__ import annotations

import operator
from collections.abc import Callable

import numpy as np
from numba import njit

from teleop_lab.shared.blocks import ismc, pd_controller, tdpa_controller, wave_controller
from teleop_lab.shared.blocks.environment import wall_force
from teleop_lab.shared.blocks.law import MASTER_OUT, SLAVE_OUT
from teleop_lab.shared.blocks.limits import limit_torque
from teleop_lab.shared.blocks.observer import FINITE_DIFFERENCE, estimate
from teleop_lab.shared.blocks.operator import hand_inertia, operator_force, task_axes
from teleop_lab.shared.blocks.plant import semi_implicit_euler
from teleop_lab.shared.blocks.sensors import encoder_reading, force_reading
from teleop_lab.shared.blocks.smallmat import mtv
from teleop_lab.shared.rigid_body import pass_size, state_pass, terms, unpack


@njit(cache=True)
def master_law(code: int, G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, q: np.ndarray, dq: np.ndarray,
               ddq: np.ndarray, f_h: np.ndarray, M: np.ndarray, h: np.ndarray, g: np.ndarray, J: np.ndarray,
               has_remote: bool, r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray, r_w: np.ndarray,
               r_e_in: np.ndarray) -> MASTER_OUT:
    """The master step of the law ``code`` (:mod:`shared.blocks.law` has the signature)."""
    if code == ismc.CODE:
        return ismc.master_step(G, c, dt, X, q, dq, ddq, f_h, M, h, g, J, has_remote, r_q, r_dq, r_f_e, r_w, r_e_in)
    if code == pd_controller.CODE:
        return pd_controller.master_step(G, c, dt, X, q, dq, ddq, f_h, M, h, g, J, has_remote, r_q, r_dq, r_f_e,
                                         r_w, r_e_in)
    if code == pd_controller.CODE_PF:
        return pd_controller.master_step_pf(G, c, dt, X, q, dq, ddq, f_h, M, h, g, J, has_remote, r_q, r_dq, r_f_e,
                                            r_w, r_e_in)
    if code == wave_controller.CODE:
        return wave_controller.master_step(G, c, dt, X, q, dq, ddq, f_h, M, h, g, J, has_remote, r_q, r_dq, r_f_e,
                                           r_w, r_e_in)
    return tdpa_controller.master_step(G, c, dt, X, q, dq, ddq, f_h, M, h, g, J, has_remote, r_q, r_dq, r_f_e,
                                       r_w, r_e_in)


@njit(cache=True)
def slave_law(code: int, G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, y: np.ndarray, dq: np.ndarray,
              ddq: np.ndarray, f_e: np.ndarray, M: np.ndarray, h: np.ndarray, g: np.ndarray, J: np.ndarray,
              r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray, r_w: np.ndarray, r_e_in: np.ndarray,
              r_ddq: np.ndarray, r_tau_h: np.ndarray, r_tau_f: np.ndarray) -> SLAVE_OUT:
    """The slave step of the law ``code`` (:mod:`shared.blocks.law` has the signature)."""
    if code == ismc.CODE:
        return ismc.slave_step(G, c, dt, X, y, dq, ddq, f_e, M, h, g, J, r_q, r_dq, r_f_e, r_w, r_e_in, r_ddq,
                               r_tau_h, r_tau_f)
    if code == pd_controller.CODE:
        return pd_controller.slave_step(G, c, dt, X, y, dq, ddq, f_e, M, h, g, J, r_q, r_dq, r_f_e, r_w, r_e_in,
                                        r_ddq, r_tau_h, r_tau_f)
    if code == wave_controller.CODE:
        return wave_controller.slave_step(G, c, dt, X, y, dq, ddq, f_e, M, h, g, J, r_q, r_dq, r_f_e, r_w, r_e_in,
                                          r_ddq, r_tau_h, r_tau_f)
    return tdpa_controller.slave_step(G, c, dt, X, y, dq, ddq, f_e, M, h, g, J, r_q, r_dq, r_f_e, r_w, r_e_in,
                                      r_ddq, r_tau_h, r_tau_f)


@njit(cache=True)
def slave_restart(code: int, X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The slave law ``code``'s state after a hold, the slave at ``y`` (each law's ``slave_restart``)."""
    if code == ismc.CODE:
        return ismc.slave_restart(X, y)
    if code == pd_controller.CODE:
        return pd_controller.slave_restart(X, y)
    if code == wave_controller.CODE:
        return wave_controller.slave_restart(X, y)
    return tdpa_controller.slave_restart(X, y)


@njit(cache=True)
def master_tick(code: int, G: np.ndarray, c: np.ndarray, dt: float, X: np.ndarray, q: np.ndarray, dq: np.ndarray,
                ddq: np.ndarray, t: float, op_c: np.ndarray, P: np.ndarray, D: np.ndarray, hand_m: float,
                chain: np.ndarray, has_remote: bool, r_q: np.ndarray, r_dq: np.ndarray, r_f_e: np.ndarray,
                r_w: np.ndarray, r_e_in: np.ndarray) -> np.ndarray:
    """The operator's force ``f_h`` at time ``t`` on the end effector's state of the pass ``P``
    (:func:`shared.blocks.operator.operator_force` on ``op_c``, the operator's coefficients), the
    master's law, then its plant (eq. 1 with ``J^T f_h``) on the pass ``P`` at ``(q, q̇)``, then the
    pass at the new state, which the next tick starts from (:func:`shared.rigid_body.state_pass`
    on ``chain``): one pass a tick.

    The plant's inertia is ``M``, plus the operator's hand mass ``m Jᵀ J`` when the hand is
    modelled (``hand_m`` > 0, :func:`shared.blocks.operator.hand_inertia`); the law uses ``M``, its
    model of the master.

    The law's state ``X`` is updated in place; everything else comes back in one array
    (:data:`MASTER_FIELDS`, after the header ``(len w, len e_in)``).
    """
    M, nle, g, x, dx, J = unpack(P, q.shape[0], task_axes(op_c))
    f_h = operator_force(op_c, t, x, dx)
    h = nle + D * dq
    X1, u, tau_h, tau_f, ddq_ref, tau_port, f_fb, w, e_in, e_out = master_law(
        code, G, c, dt, X, q, dq, ddq, f_h, M, h, g, J, has_remote, r_q, r_dq, r_f_e, r_w, r_e_in)
    X[:] = X1
    M_plant = M + hand_inertia(hand_m, J) if hand_m > 0.0 else M
    q1, dq1, ddq1 = semi_implicit_euler(M_plant, h, u + tau_h, q, dq, dt)
    head = np.array([float(w.shape[0]), float(e_in.shape[0])])
    return np.concatenate((head, f_h, u, tau_h, tau_f, ddq_ref, tau_port, f_fb, w, e_in, e_out, q1, dq1, ddq1,
                           state_pass(chain, q1, dq1)))


#: The master's outputs in the array of :func:`master_tick` (first the operator's force): name,
#: size (n joints, m task axes, w or e the law's wave or energy vectors, p a pass of
#: :func:`shared.rigid_body.state_pass`); after the new state, the pass at it, for the next tick.
MASTER_FIELDS = (("f_h", "m"), ("u", "n"), ("tau_h", "n"), ("tau_f", "n"), ("ddq_ref", "n"), ("tau_port", "n"),
                 ("f_fb", "m"), ("w", "w"), ("e_in", "e"), ("e_out", "e"), ("q", "n"), ("dq", "n"), ("ddq", "n"),
                 ("pass", "p"))
#: The slave's sensed values, as :func:`slave_sense` returns them.
SENSE_FIELDS = (("y", "n"), ("f_e_true", "m"), ("f_e", "m"), ("dq_hat", "n"), ("ddq_hat", "n"), ("dq_fd", "n"),
                ("converged", "1"))
#: The slave's outputs in the array of :func:`slave_act`.
#: After the new state, the true pass at it, for the next tick.
ACT_FIELDS = (("u", "n"), ("q_ref", "n"), ("tau_port", "n"), ("I_e", "n"), ("Omega", "n"), ("w", "w"),
                ("e_in", "e"), ("e_out", "e"), ("q", "n"), ("dq", "n"), ("ddq", "n"), ("pass", "p"))
#: The slave's outputs in the array of :func:`slave_tick`: what it sensed, then what it did.
SLAVE_FIELDS = SENSE_FIELDS + ACT_FIELDS


class Layout:
    """Where each field of a compiled step's output array lies, for one site (``n`` joints, ``m``
    task axes); :meth:`views` makes the slices once per size of the law's wave and energy vectors."""

    def __init__(self, fields: tuple[tuple[str, str], ...], n: int, m: int) -> None:
        self.fields, self.n, self.m = fields, n, m
        # Per size of the wave and energy vectors, all the slices of one output array.
        self._getters: dict[tuple[int, int], Callable[[np.ndarray], tuple[np.ndarray, ...]]] = {}

    def slices(self, w: int, e: int) -> tuple[slice, ...]:
        sizes = {"n": self.n, "m": self.m, "1": 1, "w": w, "e": e, "p": pass_size(self.n, self.m)}
        at, parts = 2, []  # after the header (len w, len e_in)
        for _, size in self.fields:
            parts.append(slice(at, at + sizes[size]))
            at += sizes[size]
        return tuple(parts)

    def views(self, out: np.ndarray) -> tuple[np.ndarray, ...]:
        """The fields of one output array as views (no copies), in ``fields`` order."""
        key = (int(out[0]), int(out[1]))
        getter = self._getters.get(key)
        if getter is None:
            # All the slices in one C call (a third less than slicing them one by one in Python).
            getter = self._getters[key] = operator.itemgetter(*self.slices(*key))
        return getter(out)


@njit(cache=True)
def jumped(q: np.ndarray, q_last: np.ndarray, v_max: np.ndarray, span: float) -> bool:
    """True if some joint moved more than ``v_max · span`` between two master messages."""
    for i in range(q.shape[0]):
        if abs(q[i] - q_last[i]) > v_max[i] * span:
            return True
    return False


@njit(cache=True)
def slave_sense(q: np.ndarray, dq: np.ndarray, P: np.ndarray, encoder_noise: np.ndarray, resolution: float,
                force_noise: np.ndarray, wall_normal: np.ndarray, wall_c: np.ndarray, est_code: int,
                est_c: np.ndarray, XE: np.ndarray, base_c: np.ndarray, XB: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What the slave's sensors and estimators make of the true state: the wall's force on the
    true pass ``P``, the encoder ``y``, the force sensor, the estimator and the finite-difference
    baseline (their states ``XE``, ``XB`` updated in place). Returns the :data:`SENSE_FIELDS`."""
    _, _, _, x, _, J = unpack(P, q.shape[0], force_noise.shape[0])
    f_e_true = wall_force(wall_normal, wall_c, x, J, dq)
    y = encoder_reading(q, encoder_noise, resolution)
    f_e = force_reading(f_e_true, force_noise)
    XE1, _, dq_hat, ddq_hat, converged = estimate(est_code, est_c, XE, y)
    XB1, _, dq_fd, _, _ = estimate(FINITE_DIFFERENCE, base_c, XB, y)
    XE[:] = XE1
    XB[:] = XB1
    return y, f_e_true, f_e, dq_hat, ddq_hat, dq_fd, np.array([1.0 if converged else 0.0])


@njit(cache=True)
def hold_torque(h: np.ndarray, y: np.ndarray, dq: np.ndarray, q_hold: np.ndarray, stiffness: float,
                damping: float) -> np.ndarray:
    """A spring to where the slave stopped, damping, and the nominal bias torque ``ĥ(y, dq̂)``."""
    return h + stiffness * (q_hold - y) - damping * dq


@njit(cache=True)
def slave_act(code: int, G: np.ndarray, c: np.ndarray, dt: float, XC: np.ndarray, holding: bool, blend: float,
              y: np.ndarray, dq_hat: np.ndarray, ddq_hat: np.ndarray, f_e: np.ndarray, chain_n: np.ndarray,
              D_n: np.ndarray, r_q: np.ndarray, r_dq: np.ndarray, r_ddq: np.ndarray, r_f_e: np.ndarray,
              r_w: np.ndarray, r_e_in: np.ndarray, r_tau_h: np.ndarray, r_tau_f: np.ndarray, q_cmd: np.ndarray,
              hold_c: np.ndarray, q_hold: np.ndarray, last_Omega: np.ndarray, last_w: np.ndarray,
              last_e_in: np.ndarray, last_e_out: np.ndarray, y_prev: np.ndarray, limits: np.ndarray, P: np.ndarray,
              D: np.ndarray, chain: np.ndarray, f_e_true: np.ndarray, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """The slave's law (or its hold) on the nominal model's pass at the measured state, the
    limits, then the plant (eq. 2 with ``−J^T f_e``) on the true pass ``P`` at ``(q, q̇)``, then
    the true pass at the new state, which the next tick starts from.

    ``chain_n`` and ``chain`` are the nominal and the true model (:func:`shared.rigid_body.pack`);
    ``hold_c = (stiffness, damping)``; ``limits = (v_max, K_v, τ_max)`` as a 3 × n array;
    ``blend`` < 1 mixes the law's torque with the hold's while resuming. The law's state ``XC``
    and the rate-limited reference ``q_cmd`` are updated in place (``q_cmd`` not while holding).
    Returns :data:`SLAVE_FIELDS` after the header ``(len w, len e_in)``.
    """
    v_max, K_v, tau_max = limits[0], limits[1], limits[2]
    n = y.shape[0]
    # The law's and the hold's model: the nominal one, where the slave is measured to be.
    Mn, nle_n, gn, _, Jn = terms(chain_n, y, dq_hat)
    hn = nle_n + D_n * dq_hat  # ĥ(y, dq̂) of the nominal model
    if holding:
        # The law does not run; what it last reported (energies, waves) is kept, the torque and
        # the port torque are the hold's.
        u = hold_torque(hn, y, dq_hat, q_hold, hold_c[0], hold_c[1])
        q_ref, tau_port, I_e = q_hold.copy(), np.zeros(n), np.zeros(n)
        Omega, w, e_in, e_out = last_Omega, last_w, last_e_in, last_e_out
    else:
        # Maximum commanded velocity: the tracked reference moves towards the master's at most
        # v_max·dt per tick (the site starts it after a hold from where the slave stopped).
        dq_m, ddq_m = r_dq, r_ddq
        step = np.empty(n)
        clipped = False
        for i in range(n):
            lim = v_max[i] * dt
            d = r_q[i] - q_cmd[i]
            step[i] = min(max(d, -lim), lim)
            clipped = clipped or abs(d) > lim
        if clipped:
            dq_m, ddq_m = step / dt, np.zeros(r_ddq.shape[0])
        q_cmd[:] = q_cmd + step
        X1, u, q_ref, tau_port, I_e, Omega, w, e_in, e_out = slave_law(
            code, G, c, dt, XC, y, dq_hat, ddq_hat, f_e, Mn, hn, gn, Jn, q_cmd, dq_m, r_f_e, r_w, r_e_in, ddq_m,
            r_tau_h, r_tau_f)
        XC[:] = X1
        if blend < 1.0:
            u = blend * u + (1.0 - blend) * hold_torque(hn, y, dq_hat, q_hold, hold_c[0], hold_c[1])
    # The safety every law gets: braking above the velocity limit, then the torque limit. The
    # braking judges the encoder's own backward difference, not the estimator's velocity: an
    # observer tuned for a motion bound lags a motion beyond it (a jump of the reference at full
    # torque), and the limit must hold whatever the estimator does; at the limit (20 rad/s)
    # the difference's quantisation error (Δ / Ts = 0.05 rad/s on 17 bits) does not matter.
    u = limit_torque(u, (y - y_prev) / dt, v_max, K_v, tau_max)
    M, nle, _, _, _, J = unpack(P, n, f_e_true.shape[0])
    q1, dq1, ddq1 = semi_implicit_euler(M, nle + D * dq, u - mtv(J, f_e_true), q, dq, dt)
    head = np.array([float(w.shape[0]), float(e_in.shape[0])])
    return np.concatenate((head, u, q_ref, tau_port, I_e, Omega, w, e_in, e_out, q1, dq1, ddq1,
                           state_pass(chain, q1, dq1)))


@njit(cache=True)
def slave_tick(code: int, G: np.ndarray, c: np.ndarray, dt: float, XC: np.ndarray, holding: bool, enter_hold: bool,
               resume: bool, blend: float, q: np.ndarray, dq: np.ndarray, P: np.ndarray, encoder_noise: np.ndarray,
               resolution: float, force_noise: np.ndarray, wall_normal: np.ndarray, wall_c: np.ndarray,
               est_code: int, est_c: np.ndarray, XE: np.ndarray, base_c: np.ndarray, XB: np.ndarray,
               chain_n: np.ndarray, D_n: np.ndarray, r_q: np.ndarray, r_dq: np.ndarray, r_ddq: np.ndarray,
               r_f_e: np.ndarray, r_w: np.ndarray, r_e_in: np.ndarray, r_tau_h: np.ndarray, r_tau_f: np.ndarray,
               q_cmd: np.ndarray, hold_c: np.ndarray, q_hold: np.ndarray, last_Omega: np.ndarray,
               last_w: np.ndarray, last_e_in: np.ndarray, last_e_out: np.ndarray, y_prev: np.ndarray,
               limits: np.ndarray, D: np.ndarray, chain: np.ndarray) -> np.ndarray:
    """The slave's tick in one call: :func:`slave_sense`, the watchdog's state changes that need the
    measurement, then :func:`slave_act`.

    The site decides from the clock alone whether the link was lost; ``enter_hold`` (the hold
    starts this tick) holds where the encoder reads (``q_hold``), ``resume`` (it ends) restarts
    the law's state ``XC`` at the reading (:func:`slave_restart`) and starts the rate-limited
    reference ``q_cmd`` from it; both in place. Returns :data:`SLAVE_FIELDS` after the header
    ``(len w, len e_in)``.
    """
    y, f_e_true, f_e, dq_hat, ddq_hat, dq_fd, converged = slave_sense(
        q, dq, P, encoder_noise, resolution, force_noise, wall_normal, wall_c, est_code, est_c, XE, base_c, XB)
    if enter_hold:
        q_hold[:] = y
    if resume:
        XC[:] = slave_restart(code, XC, y)
        q_cmd[:] = y
    act = slave_act(code, G, c, dt, XC, holding, blend, y, dq_hat, ddq_hat, f_e, chain_n, D_n, r_q, r_dq, r_ddq,
                    r_f_e, r_w, r_e_in, r_tau_h, r_tau_f, q_cmd, hold_c, q_hold, last_Omega, last_w, last_e_in,
                    last_e_out, y_prev, limits, P, D, chain, f_e_true, q, dq)
    return np.concatenate((act[0:2], y, f_e_true, f_e, dq_hat, ddq_hat, dq_fd, converged, act[2:]))
