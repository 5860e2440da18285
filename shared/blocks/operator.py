"""The virtual human operator: the force ``f_h`` applied at the master's end effector (eq. 1).

Each signal is a pure function of time and the master's task-space state. ``coupling`` is what the
web gizmo drives: a spring-damper between the end effector and a target the operator moves.

By default the operator is a pure force source: ``f_h`` is the signal. With ``hand.kind = "arm"``
the signal is the force the operator *intends*, ``f*``, and it reaches the master through the
hand's passive impedance, as the two-port analyses of teleoperation (Llewellyn's criterion, eq. 39)
assume of an operator: ``f_h = f* − b (ẋ) − k (x − x_rest)``, with the hand's mass ``m`` moving
with the end effector (the master's plant carries ``m Jᵀ J``, :func:`hand_inertia`; the
master's law does not know it).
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
class HandParams:
    """The operator's hand and arm at posture as a mass-damper-spring (``kind = "arm"``).

    The default values are one participant's fit of that model to the arm holding a haptic
    device in posture, M = 0.554 kg, B = 6.45 N s/m, K = 135 N/m ("Haptic perception of force
    magnitude and its relation to postural arm dynamics in 3D", Scientific Reports 5, 18004,
    2015, Fig. 3); the same study and the haptics literature find all three rising with grip
    force and varying several-fold between people and directions, so they are a setting.

    Attributes:
        kind: ``none`` (the signal is ``f_h``: a pure force source) or ``arm``.
        mass, damping, stiffness: Per task axis, in kg, N s/m, N/m. On a joint task space (the
            1-DOF joint) the hand holds the joint at ``lever`` from its axis, so they act as
            ``mass lever²`` (kg m²), ``damping lever²`` (N m s/rad), ``stiffness lever²`` (N m/rad).
        lever: That distance (m).
    """

    kind: Literal["none", "arm"] = "none"
    mass: NonNeg = 0.554
    damping: NonNeg = 6.45
    stiffness: NonNeg = 135.0
    lever: Positive = 0.1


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
        hand: The operator's hand (:class:`HandParams`); with ``arm`` the signal is the intended
            force and ``coupling`` keeps its own spring-damper as the hand's (only the mass is added).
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
    hand: HandParams = HandParams()
    components: Annotated[int, Check(ge=1)] = field(default=24, repr=False)


class Operator:
    """``f_h(t, x, ẋ)`` for one :class:`OperatorParams` (pure: no state changes).

    Args:
        params: What the operator does.
        task_dim: The master's task-space size.
        joint_task: The task space is the joints' (the hand's values then act at ``hand.lever``).
        rest: Where the hand's spring is at rest (``hand.kind = "arm"``): the end effector's start.
    """

    def __init__(self, params: OperatorParams, task_dim: int, joint_task: bool = False,
                 rest: np.ndarray | None = None) -> None:
        self.params = params
        self.m = task_dim
        hp = params.hand
        self.arm = hp.kind == "arm"
        scale = hp.lever**2 if joint_task else 1.0
        #: The hand's mass, damping and stiffness in the task space's units (0 without the arm).
        self.hand_m, self.hand_b, self.hand_k = ((hp.mass * scale, hp.damping * scale, hp.stiffness * scale)
                                                 if self.arm else (0.0, 0.0, 0.0))
        self.joint_task = joint_task
        self.rest = np.zeros(task_dim) if rest is None else np.array(rest, float).reshape(-1)
        if self.rest.shape != (task_dim,):
            raise ValueError(f"hand rest = {self.rest.tolist()}: needs {task_dim} components")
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
        #: The operator as one array, for :func:`operator_force` (the master's compiled step takes it).
        self.coefficients = self._pack()

    def force(self, t: float, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        """``f_h`` at the end effector: the signal, through the hand with ``hand.kind = "arm"``
        (:func:`operator_force` on :attr:`coefficients`, as the master's compiled step calls it)."""
        return operator_force(self.coefficients, t, np.asarray(x, float), np.asarray(dx, float))

    def hand_inertia(self, J: np.ndarray) -> np.ndarray | None:
        """``m Jᵀ J``: the hand's mass seen in the master's joint space (None without the arm)."""
        return hand_inertia(self.hand_m, np.ascontiguousarray(J, float)) if self.arm else None

    def signal(self, t: float, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
        """What the operator does: the force itself, or with the arm the intended force ``f*``."""
        return operator_signal(self.coefficients, t, np.asarray(x, float), np.asarray(dx, float))

    def _pack(self) -> np.ndarray:
        """:attr:`coefficients`: the operator as one array (layout: :func:`_unpack`)."""
        p, m = self.params, self.m
        code = _CODES[p.kind]
        # The chirp's sweep rate, as its phase uses it (f0 τ + ½ rate τ²).
        rate = (p.frequency_end_hz - p.frequency_hz) / max(p.duration_s, 1e-9)
        through_hand = self.arm and p.kind != "coupling"  # coupling keeps its own spring-damper as the hand's
        if p.kind == "random":
            f, w, phi = self._f, self._w, self._phi
        else:
            f, w, phi = np.zeros(0), np.zeros((m, 0)), np.zeros((m, 0))
        target = self.target if self.target is not None and self.target.shape == (m,) else np.zeros(m)
        head = [float(code), p.start_s, p.stop_s, p.frequency_hz, rate, p.stiffness, p.damping,
                1.0 if through_hand else 0.0, self.hand_b, self.hand_k, float(m), float(f.shape[0])]
        return np.concatenate((np.array(head, float), self.A, self.phase, target, self.rest, f, w.ravel(),
                               phi.ravel()))


#: The signal kinds as :func:`operator_signal` knows them (``coefficients[0]``).
_CODES = {"off": 0, "coupling": 1, "sine": 2, "step": 3, "chirp": 4, "random": 5}
_HEAD = 12  # scalars before the vectors in ``coefficients`` (Operator._pack)


@njit(cache=True)
def task_axes(c: np.ndarray) -> int:
    """The operator's task-space dimension ``m`` (``c``: :attr:`Operator.coefficients`)."""
    return int(c[10])


@njit(cache=True)
def _unpack(c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                    np.ndarray]:
    """``A, phase, target, rest`` (m each), the random signal's ``f`` (k) and ``w, φ`` (m × k)."""
    m, k = task_axes(c), int(c[11])
    at = _HEAD
    A, phase, target, rest = c[at:at + m], c[at + m:at + 2 * m], c[at + 2 * m:at + 3 * m], c[at + 3 * m:at + 4 * m]
    at += 4 * m
    f = c[at:at + k]
    w = c[at + k:at + k + m * k].reshape((m, k))
    phi = c[at + k + m * k:at + k + 2 * m * k].reshape((m, k))
    return A, phase, target, rest, f, w, phi


@njit(cache=True)
def operator_signal(c: np.ndarray, t: float, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """The operator's signal at ``t`` (``c``: :attr:`Operator.coefficients`): the force itself, or
    with the arm the intended force ``f*``. Outside ``[start_s, stop_s)`` (and for ``off``): zero."""
    code, start, stop = int(c[0]), c[1], c[2]
    A, phase, target, _, f, w, phi = _unpack(c)
    m = A.shape[0]
    out = np.zeros(m)
    if code == 0 or t < start or (stop > 0.0 and t >= stop):
        return out
    if code == 1:  # coupling: a spring-damper to the target
        for i in range(m):
            out[i] = c[5] * (target[i] - x[i]) - c[6] * dx[i]
        return out
    tau = t - start
    if code == 2:  # sine
        arg = 2.0 * math.pi * c[3] * tau
        for i in range(m):
            out[i] = A[i] * math.sin(arg + phase[i])
    elif code == 3:  # step
        out[:] = A
    elif code == 4:  # chirp from frequency_hz at the sweep rate c[4]
        v = math.sin(2.0 * math.pi * (c[3] * tau + 0.5 * c[4] * tau * tau))
        for i in range(m):
            out[i] = A[i] * v
    else:  # random: band-limited, a sum of sines with seeded phases (Operator.__init__)
        out = _sum_of_sines(A, w, f, phi, tau)
    return out


@njit(cache=True)
def operator_force(c: np.ndarray, t: float, x: np.ndarray, dx: np.ndarray) -> np.ndarray:
    """``f_h`` at the end effector: :func:`operator_signal`, through the hand (:func:`hand_force`)
    with ``hand.kind = "arm"`` unless the signal is a coupling."""
    f = operator_signal(c, t, x, dx)
    if c[7] != 0.0:
        return hand_force(f, x, dx, _unpack(c)[3], c[8], c[9])
    return f


@njit(cache=True)
def hand_force(f_star: np.ndarray, x: np.ndarray, dx: np.ndarray, rest: np.ndarray, b: float,
               k: float) -> np.ndarray:
    """``f_h = f* − b ẋ − k (x − x_rest)``: the intended force through the hand's damper and spring."""
    return f_star - b * dx - k * (x - rest)


@njit(cache=True)
def hand_inertia(m: float, J: np.ndarray) -> np.ndarray:
    """``m Jᵀ J``: a hand of mass ``m`` at the end effector, seen in the joint space."""
    n = J.shape[1]
    out = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(J.shape[0]):
                acc += J[k, i] * J[k, j]
            out[i, j] = m * acc
    return out


@njit(cache=True)
def _sum_of_sines(A: np.ndarray, w: np.ndarray, f: np.ndarray, phi: np.ndarray, tau: float) -> np.ndarray:
    out = np.zeros(A.shape[0])
    for i in range(A.shape[0]):
        acc = 0.0
        for k in range(f.shape[0]):
            acc += w[i, k] * math.sin(2.0 * math.pi * f[k] * tau + phi[i, k])
        out[i] = A[i] * acc
    return out
