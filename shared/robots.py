"""Robots on Pinocchio: the paper's 1-DOF joint (Table 1), its 2-DOF planar arm (Table 2), any URDF.

Algorithms are free functions over a :class:`Robot` (a Pinocchio ``(model, data)`` pair plus the
physical viscous damping ``D`` and a task-space map), named as in the equations: ``M``, ``h``
(``C q̇ + g + D q̇``), ``J``, ``oMee``.

Task space is where forces live: ``f_h`` (operator) and ``f_e`` (environment) in eq. 1–2 enter
the joints as ``J^T f``. For the 1-DOF joint the task is the joint itself (``J = 1``, the paper's
convention, forces are torques); for the planar arm it is the end effector's ``(x, y)``; for a
URDF it is the end effector's ``(x, y, z)``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import pinocchio as pin

from teleop_lab.shared import rigid_body

TaskKind = Literal["joint", "planar", "cartesian"]


@dataclass(frozen=True)
class Robot:
    """A rigid-body model with damping and a task-space map.

    Attributes:
        name: What the robot is (for plots and the UI).
        model: Pinocchio model; gravity as built (the paper's robots are horizontal: none).
        data: Pinocchio scratch data (the only mutable part; algorithms write into it).
        D: Physical viscous damping per joint (Tables 1–2 ``c_m``, ``c_s``), N m s/rad.
        ee_frame: Id of the end-effector frame.
        task: Which task space forces and the wall are expressed in.
        urdf: The URDF text the model was built from, for the web UI (None for built-in robots).
    """

    name: str
    model: pin.Model
    data: pin.Data
    D: np.ndarray
    ee_frame: int
    task: TaskKind
    urdf: str | None = None

    @functools.cached_property
    def n(self) -> int:
        return self.model.nv

    @functools.cached_property
    def task_dim(self) -> int:
        return {"joint": self.model.nv, "planar": 2, "cartesian": 3}[self.task]

    @functools.cached_property
    def chain(self) -> np.ndarray:
        """The model and its task frame packed for the compiled passes (:func:`shared.rigid_body.pack`)."""
        return rigid_body.pack(self.model, self.ee_frame, self.task)

    @property
    def q0(self) -> np.ndarray:
        return pin.neutral(self.model)


def _revolute_link(model: pin.Model, parent: int, placement: pin.SE3, name: str, inertia: pin.Inertia) -> int:
    joint = model.addJoint(parent, pin.JointModelRZ(), placement, name)
    model.appendBodyToJoint(joint, inertia, pin.SE3.Identity())
    return joint


def one_dof(inertia: float = 0.0006, damping: float = 0.0658, length: float = 0.1) -> Robot:
    """The paper's 1-DOF rotary joint (Table 1: ``m = 0.0006 kg m^2``, ``c = 0.0658 N m s``).

    A horizontal rotor about z; ``length`` only places the end-effector frame for drawing.
    """
    model = pin.Model()
    model.name = "one_dof"
    rotor = pin.Inertia(1e-6, np.zeros(3), np.diag([inertia, inertia, inertia]))
    joint = _revolute_link(model, 0, pin.SE3.Identity(), "joint1", rotor)
    ee = model.addFrame(pin.Frame("ee", joint, 0, pin.SE3(np.eye(3), np.array([length, 0, 0])), pin.OP_FRAME))
    return Robot("1-DOF joint", model, model.createData(), np.array([damping]), ee, "joint")


def planar_2dof(
    home_inertia: tuple[float, float] = (0.02, 0.06),
    damping: tuple[float, float] = (0.05, 0.05),
    lengths: tuple[float, float] = (0.2, 0.2),
    link_masses: tuple[float, float] = (0.05, 0.05),
    elbow: float = math.pi / 2,
) -> Robot:
    """The paper's 2-DOF planar arm (Table 2), horizontal, two z-axis revolute joints.

    Table 2 gives ``M_s = diag(0.02, 0.06)``: a serial arm's link inertia alone can never have
    ``M22 > M11``, so the table is read as the arm's joint-space inertia at home (q = 0), where
    motor rotor inertia (Pinocchio's ``armature``) dominates; the light uniform links add the
    configuration-dependent coupling. ``q = 0`` is the elbow bent by ``elbow`` (an L shape), so that
    the impedance's rest pose (``K̄ q`` pulls to 0) is far from the stretched-arm singularity.

    Raises:
        ValueError: if the links alone already exceed ``home_inertia``.
    """
    model = pin.Model()
    model.name = "planar_2dof"
    parent, placement = 0, pin.SE3.Identity()
    for i, (length, mass) in enumerate(zip(lengths, link_masses, strict=True)):
        rod = pin.Inertia(mass, np.array([length / 2, 0, 0]), _rod_inertia_x(mass, length))
        parent = _revolute_link(model, parent, placement, f"joint{i + 1}", rod)
        placement = pin.SE3(pin.utils.rotate("z", elbow), np.array([length, 0, 0]))
    placement = pin.SE3(np.eye(3), np.array([lengths[-1], 0, 0]))
    ee = model.addFrame(pin.Frame("ee", parent, 0, placement, pin.OP_FRAME))
    data = model.createData()
    M_links = pin.crba(model, data, pin.neutral(model))
    armature = np.asarray(home_inertia) - np.diag(M_links)
    if np.any(armature < 0):
        raise ValueError(f"home_inertia = {home_inertia}: below the links' own inertia {np.diag(M_links)}")
    model.armature = armature
    return Robot("2-DOF planar arm", model, model.createData(), np.asarray(damping, float), ee, "planar")


def _rod_inertia_x(mass: float, length: float) -> np.ndarray:
    # A thin uniform rod along x about its centre: m l^2 / 12 about y and z.
    i = mass * length**2 / 12.0
    return np.diag([1e-9, i, i])


def from_urdf(path: str | Path, ee_frame: str | None = None, damping: float | list[float] = 0.05) -> Robot:
    """Any URDF; the end effector is ``ee_frame`` or the last frame of the tree.

    Raises:
        ValueError: naming the file when it does not exist or does not load.
    """
    path = Path(path)
    try:
        text = path.read_text()
        model = pin.buildModelFromXML(text)
    except (OSError, ValueError, RuntimeError) as exc:
        raise ValueError(f"urdf = {str(path)!r}: does not load ({exc})") from None
    if model.nq != model.nv:
        # nq == nv is also what lets the compiled plant integrate q ⊕ v dt as q + v dt.
        raise ValueError(f"urdf = {str(path)!r}: only joints with nq == nv are supported")
    if ee_frame is None:
        frame = model.nframes - 1
    elif model.existFrame(ee_frame):
        frame = model.getFrameId(ee_frame)
    else:
        raise ValueError(f"ee_frame = {ee_frame!r}: no such frame in {path.name}")
    D = np.broadcast_to(np.asarray(damping, float), (model.nv,)).copy()
    return Robot(model.name or path.stem, model, model.createData(), D, frame, "cartesian", urdf=text)


def scaled(robot: Robot, factor: float) -> Robot:
    """The same robot with every mass, rotational inertia and rotor inertia times ``factor``.

    Used for the uncertain-parameter case (eq. 24): the true slave is ``scaled(nominal, 1 + δ)``.
    """
    model = robot.model.copy()
    for i in range(1, model.njoints):
        inertia = model.inertias[i]
        model.inertias[i] = pin.Inertia(inertia.mass * factor, inertia.lever.copy(), inertia.inertia * factor)
    model.armature = robot.model.armature * factor
    return Robot(robot.name, model, model.createData(), robot.D.copy(), robot.ee_frame, robot.task, robot.urdf)


# --- algorithms over (model, data), names as in eq. 1-2 ---------------------------------------


def M(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Joint-space inertia ``M(q)`` (with rotor inertia); Pinocchio >= 3 fills both triangles."""
    return pin.crba(robot.model, robot.data, q).copy()


def h(robot: Robot, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Bias torque ``C(q, q̇) q̇ + g(q) + D q̇`` (the left side of eq. 1–2 without ``M q̈``)."""
    return pin.nonLinearEffects(robot.model, robot.data, q, dq) + robot.D * dq


def forward_dynamics(robot: Robot, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """``q̈`` from eq. 1–2; ``aba`` ignores ``model.damping``, so ``−D q̇`` is added here."""
    return pin.aba(robot.model, robot.data, q, dq, tau - robot.D * dq)


def oMee(robot: Robot, q: np.ndarray) -> pin.SE3:
    """World placement of the end effector (a copy, safe to keep)."""
    pin.framesForwardKinematics(robot.model, robot.data, q)
    return pin.SE3(robot.data.oMf[robot.ee_frame])


def x_task(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Task-space position: the joints (1-DOF), end-effector ``xy`` (planar) or ``xyz``."""
    if robot.task == "joint":
        return np.array(q, dtype=float)
    p = oMee(robot, q).translation
    return p[:2].copy() if robot.task == "planar" else p.copy()


def J(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Task Jacobian ``J(q)`` (task_dim × n), world-aligned at the end effector."""
    if robot.task == "joint":
        return _eye(robot.n)
    Jq = pin.computeFrameJacobian(robot.model, robot.data, q, robot.ee_frame, pin.LOCAL_WORLD_ALIGNED)
    return Jq[: robot.task_dim].copy()


_EYES: dict[int, np.ndarray] = {}


def _eye(n: int) -> np.ndarray:
    eye = _EYES.get(n)
    if eye is None:
        eye = _EYES[n] = np.eye(n)
        eye.flags.writeable = False
    return eye


class Dynamics(NamedTuple):
    """Everything a tick needs of the rigid-body model at one ``(q, q̇)``, from one pass.

    Attributes:
        M: Joint-space inertia ``M(q)`` of eq. 1–2 (both triangles).
        nle: ``C(q, q̇) q̇ + g(q)``; the bias torque ``h`` of eq. 1–2 adds the damping ``D q̇``.
        g: Gravity torque ``g(q)``.
        x: Task-space position (joints, end-effector ``xy`` or ``xyz``).
        J: Task Jacobian (task_dim × n), world-aligned at the end effector.
    """

    M: np.ndarray
    nle: np.ndarray
    g: np.ndarray
    x: np.ndarray
    J: np.ndarray


def dynamics(robot: Robot, q: np.ndarray, dq: np.ndarray) -> Dynamics:
    """``M``, ``C q̇ + g``, ``g``, ``x_task`` and ``J`` at ``(q, q̇)`` from one pass of
    :func:`shared.rigid_body.terms` (checked against Pinocchio's ``computeAllTerms``), for Python
    callers; the sites' compiled steps call ``terms`` and ``state_pass`` themselves, and each tick's
    plant, control law and hold torque read one such pass.
    """
    return Dynamics(*rigid_body.terms(robot.chain, np.asarray(q, float), np.asarray(dq, float)))


def with_own_data(robot: Robot) -> Robot:
    """The same robot with scratch data of its own (two passes per tick on one model must not
    share it: the arrays of :func:`dynamics` are Pinocchio's own)."""
    return Robot(robot.name, robot.model, robot.model.createData(), robot.D, robot.ee_frame, robot.task, robot.urdf)

