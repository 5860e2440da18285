"""The virtual human operator: the force ``f_h`` applied at the master's end effector (eq. 1).

Each signal is a pure function of time and the master's task-space state. ``coupling`` is what the
web gizmo drives: a spring-damper between the end effector and a target the operator moves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
from numba import njit

from teleop_lab.shared.constraints import Check, NonNeg, Positive

SignalKind = Literal["off", "coupling", "sine", "random", "step", "chirp"]


@dataclass(frozen=True)
class OperatorParams:
    """What the operator does.

    Attributes:
        kind: ``off``, ``coupling`` (to ``target``), ``sine``, ``random`` (band-limited, seeded),
            ``step`` (at ``start_s``) or ``chirp`` (``frequency_hz`` to ``frequency_end_hz`` over
            the run's ``duration_s``).
        amplitude: Force amplitude per task axis (N m for the 1-DOF joint, N else); for
            ``random`` it is the RMS.
        frequency_hz: Sine frequency, chirp start, or the random signal's upper band edge.
        frequency_end_hz: Chirp end frequency.
        phase: Phase per axis (rad), so a 2-D sine can trace an ellipse.
        start_s: Time the signal starts (before it: no force).
        stop_s: Time it stops (0: never), so a ``step`` can be a push of a few seconds.
        duration_s: Chirp sweep length.
        seed: Seed of the random signal.
        target: Coupling target in task space.
        stiffness, damping: Coupling spring-damper (N/m, N s/m or per radian for the joint).
    """

    kind: SignalKind = "off"
    amplitude: tuple[float, ...] = (0.0,)
    frequency_hz: Positive = 0.5
    frequency_end_hz: Positive = 2.0
    phase: tuple[float, ...] = ()
    start_s: NonNeg = 0.0
    stop_s: NonNeg = 0.0
    duration_s: Positive = 20.0
    seed: int = 0
    target: tuple[float, ...] = ()
    stiffness: NonNeg = 20.0
    damping: NonNeg = 1.0
    components: Annotated[int, Check(ge=1)] = field(default=24, repr=False)


class Operator:
    """``f_h(t, x, ẋ)`` for one :class:`OperatorParams` (pure: no state changes)."""

    def __init__(self, params: OperatorParams, task_dim: int) -> None:
        self.params = params
        self.m = task_dim
        self.A = np.broadcast_to(np.asarray(params.amplitude, float), (task_dim,)).copy()
        phase = np.asarray(params.phase or (0.0,) * task_dim, float)
        self.phase = np.broadcast_to(phase, (task_dim,)).copy()
        self.target = np.asarray(params.target, float) if params.target else None
        if params.kind == "coupling" and (self.target is None or self.target.shape != (task_dim,)):
            raise ValueError(f"operator.target = {list(params.target)}: needs {task_dim} components")
        if params.kind == "random":
            # Band-limited random: a sum of sinusoids with seeded random phases on a frequency
            # grid up to frequency_hz, scaled to unit RMS per axis; smooth and reproducible.
            rng = np.random.default_rng(params.seed)
            k = params.components
            self._f = np.linspace(params.frequency_hz / k, params.frequency_hz, k)
            self._phi = rng.uniform(0, 2 * math.pi, size=(task_dim, k))
            self._w = rng.uniform(0.5, 1.0, size=(task_dim, k))
            self._w *= math.sqrt(2.0) / np.linalg.norm(self._w, axis=1, keepdims=True)
        self._zero = np.zeros(task_dim)

    def force(self, t: float, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        p = self.params
        if p.kind == "off" or t < p.start_s or (p.stop_s > 0.0 and t >= p.stop_s):
            return self._zero
        if p.kind == "coupling":
            assert self.target is not None
            return p.stiffness * (self.target - x) - p.damping * dx
        tau = t - p.start_s
        if p.kind == "sine":
            return self.A * np.sin(2 * math.pi * p.frequency_hz * tau + self.phase)
        if p.kind == "step":
            return self.A
        if p.kind == "chirp":
            rate = (p.frequency_end_hz - p.frequency_hz) / max(p.duration_s, 1e-9)
            return self.A * math.sin(2 * math.pi * (p.frequency_hz * tau + 0.5 * rate * tau * tau))
        return _sum_of_sines(self.A, self._w, self._f, self._phi, tau)


@njit(cache=True)
def _sum_of_sines(A: np.ndarray, w: np.ndarray, f: np.ndarray, phi: np.ndarray, tau: float) -> np.ndarray:
    out = np.zeros(A.shape[0])
    for i in range(A.shape[0]):
        acc = 0.0
        for k in range(f.shape[0]):
            acc += w[i, k] * math.sin(2.0 * math.pi * f[k] * tau + phi[i, k])
        out[i] = A[i] * acc
    return out
