"""The slave's environment: a wall, a spring-damper that only pushes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from teleop_lab.shared.constraints import NonNeg


@dataclass(frozen=True)
class WallParams:
    """A half-space in task space: contact when ``normal · x > position``.

    Attributes:
        enabled: False for free motion.
        normal: Outward direction into the wall, in task space (normalised on use).
        position: Where the wall surface is along ``normal`` (rad for the 1-DOF joint, m else).
        stiffness: Spring constant (N m/rad or N/m).
        damping: Damper constant, acting only while in contact and only while pushing.
    """

    enabled: bool = False
    normal: tuple[float, ...] = (1.0,)
    position: float = 0.5
    stiffness: NonNeg = 10.0
    damping: NonNeg = 0.0


class Wall:
    """``f_e = n · max(0, k δ + b δ̇)`` for penetration ``δ = n·x − position > 0``, else 0.

    ``f_e`` is the force the slave exerts on the wall (eq. 2 subtracts ``J^T f_e``); a wall never
    pulls, so the damper is clipped with the spring.
    """

    def __init__(self, params: WallParams, task_dim: int) -> None:
        n = np.asarray(params.normal, float)
        if n.shape != (task_dim,):
            raise ValueError(f"wall.normal = {list(params.normal)}: needs {task_dim} components")
        norm = float(np.linalg.norm(n))
        if norm == 0.0:
            raise ValueError("wall.normal = 0: must be a non-zero direction")
        self.params = params
        self.n = n / norm
        #: ``(enabled, position, stiffness, damping)`` as floats, for :func:`wall_force`.
        self.coefficients = np.array([float(params.enabled), params.position, params.stiffness, params.damping])

    def force(self, x: np.ndarray, J: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Contact force at task position ``x``, task velocity ``J q̇`` (computed only in contact)."""
        return wall_force(self.n, self.coefficients, np.asarray(x, float), np.asarray(J, float), np.asarray(dq, float))


@njit(cache=True)
def wall_force(normal: np.ndarray, c: np.ndarray, x: np.ndarray, J: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """``f_e = n · max(0, k δ + b n·(J q̇))`` for ``δ = n·x − position > 0``, else 0
    (``c = (enabled, position, k, b)``)."""
    m = normal.shape[0]
    f = np.zeros(m)
    if c[0] == 0.0:
        return f
    depth = 0.0
    for i in range(m):
        depth += normal[i] * x[i]
    depth -= c[1]
    if depth <= 0.0:
        return f
    v = 0.0
    for i in range(m):
        acc = 0.0
        for j in range(dq.shape[0]):
            acc += J[i, j] * dq[j]
        v += normal[i] * acc
    push = c[2] * depth + c[3] * v
    if push > 0.0:
        for i in range(m):
            f[i] = normal[i] * push
    return f
