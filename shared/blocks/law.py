"""The one interface every bilateral control law implements, at each site.

A law is a pair of blocks, one per site. Each block holds its gains as arrays (``G``, a stack of
square matrices padded to one size, and ``c``, scalars and vectors) and its state as one array
``X`` (a stack of joint vectors, possibly empty); its step is a compiled pure function of the
module that defines it, with the signature all laws share, so that the compiled site step
(:mod:`shared.site_step`) runs any of them by its ``code``:

    master_step(G, c, dt, X, q, q̇, q̈, f_h, M, h, g, J, has_remote, q_r, q̇_r, f_e_r, w_r, e_in_r)
        -> (X⁺, u, τ_h, τ_f, q̈_ref, τ_port, f_fb, w, e_in, e_out)                  (MASTER_OUT)
    slave_step(G, c, dt, X, y, q̇, q̈, f_e, M, h, g, J, q_m, q̇_m, f_e_echo, w_m, e_in_m, q̈_m, τ_h, τ_f)
        -> (X⁺, u, q_ref, τ_port, I_e, Ω, w, e_in, e_out)                           (SLAVE_OUT)

``M, h, g, J`` are the site's one rigid-body pass (:func:`shared.rigid_body.terms`): the master's at
its own state, the slave's on its nominal model at the measured position and estimated velocity.
The master block maps the master's state, the operator's force and the newest slave message to
``u_m``; the slave block maps the slave's measured position, estimated velocity/acceleration,
measured contact force and the newest master message to ``u_s``. Neither knows the delay ``T``.
The sites (:mod:`shared.sites`) own everything else: plants, sensors, the estimator, the slave's
safety (watchdog hold, velocity braking, torque limit), which apply to every law alike.

``tau_port`` is the torque the law's coupling to the remote side applies to its robot; the
evaluation integrates ``−τ_port · q̇`` at both ports into the energy of the two-port between
the robots (Ryu & Hannaford's passivity observer, offline): a passive channel keeps it ≥ 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

#: What a master step returns (for the reader: numba does not read annotations).
MASTER_OUT = Any
#: What a slave step returns.
SLAVE_OUT = Any


def gain_stack(mats: Sequence[np.ndarray]) -> np.ndarray:
    """Square gain matrices as one ``(k, d, d)`` array, each zero-padded to the largest size ``d``
    (a law slices ``G[i, :n, :n]`` or ``G[i, :m, :m]``)."""
    d = max((a.shape[0] for a in mats), default=0)
    G = np.zeros((len(mats), d, d))
    for i, a in enumerate(mats):
        G[i, : a.shape[0], : a.shape[1]] = a
    return G


class MasterLaw(Protocol):
    """Master block: gains, code and its initial state (its step is its module's ``master_step``)."""

    code: int
    G: np.ndarray
    c: np.ndarray

    def initial_state(self) -> np.ndarray: ...


class StatelessMaster:
    """A master block without state (``X`` has no rows): what ismc, pd, pf and wave masters share.

    A subclass sets ``code`` and, in its ``__init__``, ``robot``, ``G`` and ``c`` (none: ``np.zeros(0)``).
    """

    code: int
    robot: Any  # shared.robots.Robot (imported there, not here: blocks import this module)
    G: np.ndarray
    c: np.ndarray = np.zeros(0)

    def initial_state(self) -> np.ndarray:
        return np.zeros((0, self.robot.n))


class SlaveLaw(Protocol):
    """Slave block: ``dq``/``ddq`` of its step are the estimator's, never the simulator's.

    What survives a watchdog hold is the law's compiled ``slave_restart(X, y)`` (each law's module;
    :func:`shared.site_step.slave_restart` dispatches on ``code`` when master messages return).
    """

    code: int
    G: np.ndarray
    c: np.ndarray

    def initial_state(self, y: np.ndarray) -> np.ndarray: ...
