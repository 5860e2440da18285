"""The one interface every bilateral control law implements, at each site.

A law is a pair of blocks, one per site, each with a typed state and a pure ``step``: the master
block maps the master's state, the operator's force and the newest slave message to ``u_m``; the
slave block maps the slave's measured position, estimated velocity/acceleration, measured contact
force and the newest master message to ``u_s``. Neither knows the delay ``T``. The sites
(:mod:`shared.sites`) own everything else: plants, sensors, the estimator, the slave's safety
(watchdog hold, velocity braking, torque limit), which apply to every law alike.

``tau_port`` is the torque the law's coupling to the remote side applies to its robot; the
evaluation integrates ``−τ_port · q̇`` at both ports into the energy of the two-port between
the robots (Ryu & Hannaford's passivity observer, offline): a passive channel keeps it ≥ 0.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import numpy as np

EMPTY = np.zeros(0)


class Remote(NamedTuple):
    """What a site has received from the other one (all delayed by the unknown ``T``).

    Attributes:
        q, dq: The remote robot's position and velocity (the slave sends its estimate).
        f_e: The slave's measured contact force (task space) as last received.
        w: The remote wave variable (empty if the remote law sends none).
        e_in: The remote port's input energy per joint (empty if none).
        ddq, tau_h, tau_f: Master only: acceleration, ``J^T f_h``, ``J^T K_f f_e^d`` (eq. 9).
    """

    q: np.ndarray
    dq: np.ndarray
    f_e: np.ndarray
    w: np.ndarray = EMPTY
    e_in: np.ndarray = EMPTY
    ddq: np.ndarray = EMPTY
    tau_h: np.ndarray = EMPTY
    tau_f: np.ndarray = EMPTY


class MasterOutput(NamedTuple):
    """One master tick: torque and what goes into the master's message."""

    u: np.ndarray
    tau_h: np.ndarray  # J^T f_h
    tau_f: np.ndarray  # J^T K_f f_e^d
    ddq_ref: np.ndarray  # the acceleration the law expects (eq. 5 for ismc; the plant's else)
    tau_port: np.ndarray
    f_fb: np.ndarray  # force reflected to the operator, task space
    w: np.ndarray = EMPTY
    e_in: np.ndarray = EMPTY
    e_out: np.ndarray = EMPTY


class SlaveOutput(NamedTuple):
    """One slave tick: torque (before the site's limits) and what goes into the slave's message."""

    u: np.ndarray
    q_ref: np.ndarray  # the position the law steers the slave to
    tau_port: np.ndarray
    I_e: np.ndarray  # ismc's residual (eq. 7); zeros for the others
    Omega: np.ndarray  # ismc's Ω (eq. 11); zeros for the others
    w: np.ndarray = EMPTY
    e_in: np.ndarray = EMPTY
    e_out: np.ndarray = EMPTY


class MasterLaw(Protocol):
    """Master block: ``step`` returns the next state and the output; the old state is untouched."""

    def initial_state(self) -> Any: ...

    def step(self, x: Any, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, f_h: np.ndarray, J: np.ndarray,
             remote: Remote | None) -> tuple[Any, MasterOutput]: ...


class SlaveLaw(Protocol):
    """Slave block: ``dq``/``ddq`` are the estimator's, never the simulator's.

    ``restart`` gives the state to resume with after a watchdog hold (the site calls it when
    master messages return): a law chooses what survives the hold.
    """

    def initial_state(self, y: np.ndarray) -> Any: ...

    def restart(self, x: Any, y: np.ndarray) -> Any: ...

    def step(self, x: Any, y: np.ndarray, dq: np.ndarray, ddq: np.ndarray, f_e: np.ndarray,
             remote: Remote) -> tuple[Any, SlaveOutput]: ...


def task_force(J: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """The task-space force ``f`` with ``J^T f = τ`` (least squares away from singularities)."""
    if J.shape[0] == J.shape[1]:
        try:
            return np.linalg.solve(J.T, tau)
        except np.linalg.LinAlgError:
            pass
    return np.linalg.lstsq(J.T, tau, rcond=None)[0]


def gravity(robot: Any, q: np.ndarray) -> np.ndarray:
    """``g(q)`` of eq. 1–2 (zero for the paper's horizontal robots; not for a URDF arm)."""
    import pinocchio as pin

    return pin.computeGeneralizedGravity(robot.model, robot.data, q).copy()
