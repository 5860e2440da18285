"""The rigid-body terms of eq. 1-2 for a chain of revolute and prismatic joints, compiled.

Pinocchio builds every robot and stays the reference (tests/test_rigid_body.py checks these
functions against ``computeAllTerms``, its frame placement and frame Jacobian at random states of
every built-in robot). What a tick needs of the model, ``M(q)``, ``C(q, q̇) q̇ + g(q)``, ``g(q)``,
the task position and Jacobian, is computed here instead, because a tick's compiled steps can
call these functions themselves: on the 2-DOF arm Pinocchio's pass costs 0.9 µs, and reaching
it from Python and back (three bindings, the results as views) 1.4 µs more, three times a tick.

A robot is packed once into one float64 array (:func:`pack`), a row per joint and a last row
for the task frame, so that a compiled call takes it as one argument. All vectors are in the
world frame; the joints are in Pinocchio's order (a parent before its children).
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from numba import njit

# Columns of a joint's row.
KIND, PARENT, AXIS, R_PLACE, P_PLACE, MASS, LEVER, INERTIA, ARMATURE = 0, 1, 2, 5, 14, 17, 18, 21, 30
WIDTH = 31
REVOLUTE, PRISMATIC = 0.0, 1.0
# Columns of the last row (the task frame): its joint in PARENT, its placement in R_PLACE and
# P_PLACE (as a joint's), the task in KIND and the world's gravity in AXIS.
TASK_JOINT, TASK_PLANAR, TASK_CARTESIAN = 0.0, 1.0, 2.0
_TASKS = {"joint": TASK_JOINT, "planar": TASK_PLANAR, "cartesian": TASK_CARTESIAN}


def pack(model: pin.Model, frame: int, task: str) -> np.ndarray:
    """``model`` and its task frame as one array for the compiled functions here.

    Raises:
        ValueError: naming a joint that is neither revolute nor prismatic (one degree of freedom).
    """
    n = model.nv
    chain = np.zeros((n + 1, WIDTH))
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    for i in range(1, model.njoints):
        joint = model.joints[i]
        S = np.asarray(data.joints[i].S).reshape(6, -1)
        linear, angular = S[:3, 0], S[3:, 0]
        if joint.nq != 1 or joint.nv != 1 or joint.idx_v != i - 1 or (linear.any() and angular.any()):
            raise ValueError(f"joint {model.names[i]!r} ({joint.shortname()}): only revolute and prismatic "
                             "joints are supported")
        row = chain[i - 1]
        row[KIND] = PRISMATIC if linear.any() else REVOLUTE
        row[PARENT] = model.parents[i] - 1
        row[AXIS:AXIS + 3] = linear if linear.any() else angular
        placement = model.jointPlacements[i]
        row[R_PLACE:R_PLACE + 9] = placement.rotation.ravel()
        row[P_PLACE:P_PLACE + 3] = placement.translation
        inertia = model.inertias[i]
        row[MASS] = inertia.mass
        row[LEVER:LEVER + 3] = inertia.lever
        row[INERTIA:INERTIA + 9] = np.asarray(inertia.inertia).ravel()
        row[ARMATURE] = model.armature[i - 1]
    last, f = chain[n], model.frames[frame]
    last[KIND] = _TASKS[task]
    last[PARENT] = f.parentJoint - 1
    last[AXIS:AXIS + 3] = model.gravity.linear
    last[R_PLACE:R_PLACE + 9] = f.placement.rotation.ravel()
    last[P_PLACE:P_PLACE + 3] = f.placement.translation
    return chain


# 3-vectors are tuples of floats in the compiled code below (no array allocated per product);
# a rotation is 3 × 3 of an array.


@njit(cache=True)
def _cross(a: tuple, b: tuple) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(cache=True)
def _add(a: tuple, b: tuple) -> tuple:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@njit(cache=True)
def _sub(a: tuple, b: tuple) -> tuple:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@njit(cache=True)
def _scale(s: float, a: tuple) -> tuple:
    return (s * a[0], s * a[1], s * a[2])


@njit(cache=True)
def _dot(a: tuple, b: tuple) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _row3(A: np.ndarray, i: int, col: int) -> tuple:
    return (A[i, col], A[i, col + 1], A[i, col + 2])


@njit(cache=True)
def _set3(A: np.ndarray, i: int, col: int, v: tuple) -> None:
    A[i, col], A[i, col + 1], A[i, col + 2] = v


@njit(cache=True)
def _mat3(A: np.ndarray, i: int, col: int, v: tuple) -> tuple:
    """The 3 × 3 matrix stored row-major at ``A[i, col:col + 9]``, times ``v``."""
    return (A[i, col] * v[0] + A[i, col + 1] * v[1] + A[i, col + 2] * v[2],
            A[i, col + 3] * v[0] + A[i, col + 4] * v[1] + A[i, col + 5] * v[2],
            A[i, col + 6] * v[0] + A[i, col + 7] * v[1] + A[i, col + 8] * v[2])


# Columns of the kinematics array (a row per joint, from :func:`placements`): world rotation,
# origin, axis, the link's centre of mass and its inertia about it (both matrices row-major).
K_R, K_P, K_A, K_C, K_I, K_WIDTH = 0, 9, 12, 15, 18, 27
# Columns of Newton-Euler's work array: angular velocity and acceleration, the origin's linear
# acceleration, the force and the moment about the origin that the joint transmits.
W_W, W_DW, W_ACC, W_F, W_N, W_WIDTH = 0, 3, 6, 9, 12, 15


@njit(cache=True)
def placements(chain: np.ndarray, q: np.ndarray, K: np.ndarray) -> None:
    """Forward kinematics into ``K`` (n × ``K_WIDTH``): each joint's world rotation, origin and
    axis, its link's centre of mass and inertia about it."""
    n = chain.shape[0] - 1
    pre = np.empty(9)
    for i in range(n):
        row = chain[i]
        parent = int(row[PARENT])
        # The joint's frame before its motion: the parent's, then the joint's placement.
        for r in range(3):
            for k in range(3):
                if parent < 0:
                    pre[3 * r + k] = row[R_PLACE + 3 * r + k]
                else:
                    pre[3 * r + k] = (K[parent, K_R + 3 * r] * row[R_PLACE + k]
                                      + K[parent, K_R + 3 * r + 1] * row[R_PLACE + 3 + k]
                                      + K[parent, K_R + 3 * r + 2] * row[R_PLACE + 6 + k])
        offset = _row3(chain, i, P_PLACE)
        origin = offset if parent < 0 else _add(_row3(K, parent, K_P), _mat3(K, parent, K_R, offset))
        x, y, z = _row3(chain, i, AXIS)
        for r in range(3):
            K[i, K_A + r] = pre[3 * r] * x + pre[3 * r + 1] * y + pre[3 * r + 2] * z
        if row[KIND] == REVOLUTE:
            # R = pre · Rot(axis, q) (Rodrigues).
            s, co = math.sin(q[i]), math.cos(q[i])
            t = 1.0 - co
            rot = ((co + t * x * x, t * x * y - s * z, t * x * z + s * y),
                   (t * x * y + s * z, co + t * y * y, t * y * z - s * x),
                   (t * x * z - s * y, t * y * z + s * x, co + t * z * z))
            for r in range(3):
                for k in range(3):
                    K[i, K_R + 3 * r + k] = (pre[3 * r] * rot[0][k] + pre[3 * r + 1] * rot[1][k]
                                             + pre[3 * r + 2] * rot[2][k])
        else:
            K[i, K_R:K_R + 9] = pre
            origin = _add(origin, _scale(q[i], _row3(K, i, K_A)))
        _set3(K, i, K_P, origin)
        _set3(K, i, K_C, _add(origin, _mat3(K, i, K_R, _row3(chain, i, LEVER))))
        # I = R Ic Rᵀ
        for r in range(3):
            for k in range(3):
                acc = 0.0
                for u in range(3):
                    for v in range(3):
                        acc += K[i, K_R + 3 * r + u] * row[INERTIA + 3 * u + v] * K[i, K_R + 3 * k + v]
                K[i, K_I + 3 * r + k] = acc


@njit(cache=True)
def bias(chain: np.ndarray, K: np.ndarray, dq: np.ndarray, base_acc: tuple, W: np.ndarray, out: np.ndarray) -> None:
    """``C(q, q̇) q̇ + g(q)`` into ``out``: Newton-Euler with ``q̈ = 0`` and the base accelerating at
    ``base_acc`` (``-gravity``), on the kinematics ``K``; ``W`` (n × ``W_WIDTH``) is scratch."""
    n = chain.shape[0] - 1
    zero = (0.0, 0.0, 0.0)
    for i in range(n):
        row = chain[i]
        parent = int(row[PARENT])
        if parent < 0:
            w_p, dw_p, acc_i = zero, zero, base_acc
        else:
            r = _sub(_row3(K, i, K_P), _row3(K, parent, K_P))
            w_p, dw_p = _row3(W, parent, W_W), _row3(W, parent, W_DW)
            acc_i = _add(_row3(W, parent, W_ACC), _add(_cross(dw_p, r), _cross(w_p, _cross(w_p, r))))
        motion = _scale(dq[i], _row3(K, i, K_A))
        if row[KIND] == REVOLUTE:
            w_i, dw_i = _add(w_p, motion), _add(dw_p, _cross(w_p, motion))
        else:
            w_i, dw_i = w_p, dw_p
            acc_i = _add(acc_i, _scale(2.0, _cross(w_p, motion)))
        rho = _sub(_row3(K, i, K_C), _row3(K, i, K_P))
        f = _scale(row[MASS], _add(acc_i, _add(_cross(dw_i, rho), _cross(w_i, _cross(w_i, rho)))))
        # Moment about the joint's origin: the link's about its centre of mass, plus rho × f.
        nm = _add(_add(_mat3(K, i, K_I, dw_i), _cross(w_i, _mat3(K, i, K_I, w_i))), _cross(rho, f))
        _set3(W, i, W_W, w_i)
        _set3(W, i, W_DW, dw_i)
        _set3(W, i, W_ACC, acc_i)
        _set3(W, i, W_F, f)
        _set3(W, i, W_N, nm)
    for i in range(n - 1, -1, -1):  # children come after parents: accumulate towards the base
        row = chain[i]
        axis, Fi = _row3(K, i, K_A), _row3(W, i, W_F)
        out[i] = _dot(axis, _row3(W, i, W_N)) if row[KIND] == REVOLUTE else _dot(axis, Fi)
        parent = int(row[PARENT])
        if parent >= 0:
            moment = _add(_row3(W, i, W_N), _cross(_sub(_row3(K, i, K_P), _row3(K, parent, K_P)), Fi))
            for k in range(3):
                W[parent, W_F + k] += Fi[k]
                W[parent, W_N + k] += moment[k]


@njit(cache=True)
def point_jacobian(chain: np.ndarray, K: np.ndarray, joint: int, point: tuple, Jv: np.ndarray,
                   Jw: np.ndarray) -> None:
    """Linear and angular Jacobian (3 × n each, world-aligned) of ``point`` moving with ``joint``,
    into ``Jv``, ``Jw`` (zero where the point does not depend on a joint)."""
    Jv[:] = 0.0
    Jw[:] = 0.0
    j = joint
    while j >= 0:
        axis = _row3(K, j, K_A)
        if chain[j, KIND] == REVOLUTE:
            col = _cross(axis, _sub(point, _row3(K, j, K_P)))
            for k in range(3):
                Jv[k, j], Jw[k, j] = col[k], axis[k]
        else:
            for k in range(3):
                Jv[k, j] = axis[k]
        j = int(chain[j, PARENT])


@njit(cache=True)
def inertia_matrix(chain: np.ndarray, K: np.ndarray, Jv: np.ndarray, Jw: np.ndarray, M: np.ndarray) -> None:
    """``M(q) = Σ m Jvᵀ Jv + Jwᵀ I Jw`` over the links' centres of mass, plus the rotor inertia,
    into ``M``; ``Jv``, ``Jw`` (3 × n) are scratch."""
    n = chain.shape[0] - 1
    M[:] = 0.0
    for i in range(n):
        point_jacobian(chain, K, i, _row3(K, i, K_C), Jv, Jw)
        mass = chain[i, MASS]
        for r in range(n):
            for k in range(r, n):
                acc = mass * (Jv[0, r] * Jv[0, k] + Jv[1, r] * Jv[1, k] + Jv[2, r] * Jv[2, k])
                for u in range(3):
                    acc += Jw[u, r] * (K[i, K_I + 3 * u] * Jw[0, k] + K[i, K_I + 3 * u + 1] * Jw[1, k]
                                       + K[i, K_I + 3 * u + 2] * Jw[2, k])
                M[r, k] += acc
    for r in range(n):
        M[r, r] += chain[r, ARMATURE]
        for k in range(r + 1, n):
            M[k, r] = M[r, k]


@njit(cache=True)
def terms(chain: np.ndarray, q: np.ndarray, dq: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Everything a tick needs of the model at ``(q, q̇)``, from one kinematic pass: ``M`` (eq.
    1-2, with the rotor inertia), ``C q̇ + g``, ``g``, the task position ``x`` and the task
    Jacobian ``J`` (task_dim × n, world-aligned: the joints, the end effector's ``xy`` or ``xyz``).
    """
    n = chain.shape[0] - 1
    K, W = np.empty((n, K_WIDTH)), np.empty((n, W_WIDTH))
    Jv, Jw = np.empty((3, n)), np.empty((3, n))
    placements(chain, q, K)
    M, nle, g = np.empty((n, n)), np.empty(n), np.empty(n)
    inertia_matrix(chain, K, Jv, Jw, M)
    task = chain[n]
    base_acc = (-task[AXIS], -task[AXIS + 1], -task[AXIS + 2])
    bias(chain, K, dq, base_acc, W, nle)
    bias(chain, K, np.zeros(n), base_acc, W, g)
    if task[KIND] == TASK_JOINT:
        return M, nle, g, q.copy(), np.eye(n)
    joint = int(task[PARENT])
    m = 2 if task[KIND] == TASK_PLANAR else 3
    if joint < 0:  # a frame on the world: it never moves
        return M, nle, g, task[P_PLACE:P_PLACE + m].copy(), np.zeros((m, n))
    point = _add(_row3(K, joint, K_P), _mat3(K, joint, K_R, _row3(chain, n, P_PLACE)))
    point_jacobian(chain, K, joint, point, Jv, Jw)
    x = np.empty(m)
    for k in range(m):
        x[k] = point[k]
    return M, nle, g, x, Jv[:m].copy()


@njit(cache=True)
def state_pass(chain: np.ndarray, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """:func:`terms` at ``(q, q̇)`` and the task velocity ``ẋ = J q̇``, in one flat array (``M`` and
    ``J`` row by row): what a site's compiled step returns for the next tick (:func:`unpack`)."""
    M, nle, g, x, J = terms(chain, q, dq)
    m, n = J.shape
    dx = np.zeros(m)
    for i in range(m):
        for j in range(n):
            dx[i] += J[i, j] * dq[j]
    return np.concatenate((M.ravel(), nle, g, x, dx, J.ravel()))


@njit(cache=True)
def unpack(P: np.ndarray, n: int, m: int
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``M, nle, g, x, ẋ, J`` of a :func:`state_pass` array, as views (``n`` joints, ``m`` task axes)."""
    a = n * n
    M = P[:a].reshape((n, n))
    nle, g = P[a:a + n], P[a + n:a + 2 * n]
    a += 2 * n
    x, dx = P[a:a + m], P[a + m:a + 2 * m]
    a += 2 * m
    return M, nle, g, x, dx, P[a:a + m * n].reshape((m, n))


def pass_slices(n: int, m: int) -> tuple[slice, slice]:
    """Where ``x`` and ``ẋ`` lie in a :func:`state_pass` array, for Python (the operator reads them)."""
    a = n * n + 2 * n
    return slice(a, a + m), slice(a + m, a + 2 * m)


def pass_size(n: int, m: int) -> int:
    """The length of a :func:`state_pass` array: ``J`` after ``ẋ``."""
    return pass_slices(n, m)[1].stop + m * n
