"""The 3D scene: master and slave side by side, the slave's wall, force arrows, a ghost.

Robots are drawn from the same Pinocchio models the services use: the built-in 1-DOF joint and
2-DOF arm as boxes (links) and cylinders (joints) placed by forward kinematics; a URDF robot with
``viser.extras.ViserUrdf`` when ``yourdfpy`` is installed, else with the same simple drawing.
Everything is sized from the robot's reach, so a 10 cm rotor and a 1 m arm both look right.

World layout (z up): the master's base at ``-x``, the slave's at ``+x``; each robot's task space is
expressed in its own base frame, so positions and targets here are base-relative.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import viser

from teleop_lab.shared import robots
from teleop_lab.shared.blocks.environment import WallParams
from teleop_lab.shared.robots import Robot

MASTER_COLOR = (45, 110, 220)
SLAVE_COLOR = (235, 120, 30)
GHOST_COLOR = (120, 120, 120)
WALL_COLOR = (200, 50, 50)
F_OPERATOR_COLOR = (30, 160, 70)
F_CONTACT_COLOR = (210, 30, 30)
F_REFLECTED_COLOR = (140, 50, 200)


def wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix → viser quaternion (w, x, y, z); Pinocchio's coeffs() are x, y, z, w."""
    x, y, z, w = pin.Quaternion(np.asarray(R, float)).coeffs()
    return np.array([w, x, y, z])


def x_to(v: np.ndarray) -> np.ndarray:
    """Quaternion turning the x axis onto the direction of ``v`` (identity for a zero vector)."""
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    q = pin.Quaternion.FromTwoVectors(np.array([1.0, 0.0, 0.0]), np.asarray(v, float) / n)
    return np.array([q.w, q.x, q.y, q.z])


def reach(robot: Robot) -> float:
    """Sum of the robot's segment lengths: the scale of everything drawn for it."""
    total = sum(float(np.linalg.norm(s.vector)) for s in segments(robot))
    return total if total > 1e-6 else 0.1


@dataclass(frozen=True)
class Segment:
    """A rigid piece between two points of one body, drawn as a box.

    Attributes:
        joint: Index of the joint whose frame carries it (0: the base).
        vector: From that joint's origin to the next joint's (or the end effector's), in that frame.
    """

    joint: int
    vector: np.ndarray


def segments(robot: Robot) -> list[Segment]:
    """Every link of the kinematic tree, plus the last link out to the end-effector frame."""
    model = robot.model
    out = []
    for child in range(1, model.njoints):
        v = model.jointPlacements[child].translation.copy()
        if np.linalg.norm(v) > 1e-6:
            out.append(Segment(int(model.parents[child]), v))
    ee = model.frames[robot.ee_frame]
    v = ee.placement.translation.copy()
    if np.linalg.norm(v) > 1e-6:
        out.append(Segment(int(ee.parentJoint), v))
    return out


def task_point(robot: Robot, q: np.ndarray) -> np.ndarray:
    """Where to draw the end effector and its forces (base frame, 3-D)."""
    return robots.oMee(robot, np.asarray(q, float)).translation.copy()


def task_force_vector(robot: Robot, q: np.ndarray, f: np.ndarray) -> np.ndarray:
    """A task-space force as a 3-D arrow direction at the end effector.

    The 1-DOF joint's task is the joint itself, so its "force" is a torque: drawn as the tangential
    force at the end effector that would make it (``τ / r``, perpendicular to the link).
    """
    f = np.asarray(f, float)
    if robot.task == "planar":
        return np.array([f[0], f[1], 0.0])
    if robot.task == "cartesian":
        return f[:3].copy()
    p = task_point(robot, q)
    r = float(np.linalg.norm(p[:2]))
    if r < 1e-9:
        return np.zeros(3)
    tangent = np.array([-p[1], p[0], 0.0]) / r
    return tangent * float(f[0])


class RobotView:
    """One robot in the scene, posed from its joint vector.

    Args:
        server: The viser server.
        robot: The Pinocchio robot (its ``data`` is used as scratch: give each view its own copy).
        root: Scene name of the robot's base frame, e.g. ``/master``.
        color: RGB of the links.
        opacity: None for solid, else the ghost's translucency.
        size: The robot's reach, which sets link thickness.
    """

    EPS_RAD = 1e-4  # joint motion below this is not redrawn (invisible: 0.006 degrees)

    def __init__(self, server: viser.ViserServer, robot: Robot, root: str, color: tuple[int, int, int],
                 opacity: float | None = None, size: float = 0.4) -> None:
        self.server, self.robot, self.root = server, robot, root
        self._last_q: np.ndarray | None = None
        self.model = robot.model
        self.data = robot.model.createData()  # own scratch data: the UI thread is its only user
        self._urdf = _try_viser_urdf(server, robot, root, color, opacity)
        self._frames: dict[int, viser.FrameHandle] = {}
        if self._urdf is not None:
            return
        w = 0.06 * size
        segs = segments(robot)
        for j in sorted({s.joint for s in segs} | set(range(1, self.model.njoints))):
            self._frames[j] = server.scene.add_frame(f"{root}/j{j}", show_axes=False)
        for i, s in enumerate(segs):
            length = float(np.linalg.norm(s.vector))
            server.scene.add_box(f"{root}/j{s.joint}/link{i}", color=color, dimensions=(length, w, w * 0.8),
                                 position=tuple(s.vector / 2), wxyz=tuple(x_to(s.vector)), opacity=opacity,
                                 cast_shadow=opacity is None)
        for j in range(1, self.model.njoints):
            if robot.urdf is None:  # built-in robots: revolute z joints, drawn as motor cylinders
                server.scene.add_cylinder(f"{root}/j{j}/motor", radius=0.75 * w, height=1.4 * w,
                                          color=_darker(color), opacity=opacity, cast_shadow=opacity is None)
            else:
                server.scene.add_icosphere(f"{root}/j{j}/motor", radius=0.6 * w, color=_darker(color),
                                           opacity=opacity)
        self._ee = server.scene.add_icosphere(f"{root}/ee", radius=0.5 * w, color=_darker(color),
                                              opacity=opacity)

    def update(self, q: np.ndarray) -> None:
        """Pose every link for the joint vector ``q`` (nothing is sent if it did not move).

        Skipping still poses matters beyond bandwidth: every scene message makes the browser
        render for a while, and a robot at rest should leave the page idle.
        """
        q = np.asarray(q, float)
        if self._last_q is not None and np.max(np.abs(q - self._last_q)) < self.EPS_RAD:
            return
        self._last_q = q.copy()
        if self._urdf is not None:
            self._urdf[0].update_cfg(q[self._urdf[1]])
            return
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.robot.ee_frame)
        for j, frame in self._frames.items():
            M = self.data.oMi[j]
            frame.position = M.translation.copy()
            frame.wxyz = wxyz(M.rotation)
        self._ee.position = self.data.oMf[self.robot.ee_frame].translation.copy()

    @property
    def visible(self) -> bool:
        return next(iter(self._frames.values())).visible if self._frames else True

    @visible.setter
    def visible(self, value: bool) -> None:
        for frame in self._frames.values():
            frame.visible = value
        if self._urdf is None:
            self._ee.visible = value


def _darker(color: tuple[int, int, int]) -> tuple[int, int, int]:
    r, g, b = color
    return (int(r * 0.6), int(g * 0.6), int(b * 0.6))


def _try_viser_urdf(server: viser.ViserServer, robot: Robot, root: str, color: tuple[int, int, int],
                    opacity: float | None):  # noqa: ANN202 - (ViserUrdf, index map) or None
    """A ViserUrdf for a URDF robot if ``yourdfpy`` is there and the file loads, else None."""
    if robot.urdf is None:
        return None
    try:
        import yourdfpy
        from viser.extras import ViserUrdf

        # Bytes: lxml refuses a str that carries an XML encoding declaration, as URDF files do.
        urdf = yourdfpy.URDF.load(io.BytesIO(robot.urdf.encode()), load_meshes=True, build_scene_graph=True)
        rgba = (*[c / 255 for c in color], opacity if opacity is not None else 1.0)
        view = ViserUrdf(server, urdf, root_node_name=root, mesh_color_override=rgba)
        names = list(view.get_actuated_joint_names())
        # ViserUrdf orders joints as yourdfpy does; Pinocchio's q is in model order.
        index = np.array([robot.model.getJointId(name) - 1 for name in names], int)
        if len(index) != robot.model.nq or not np.all(index >= 0):
            return None
        return view, index
    except Exception:  # noqa: BLE001 - any failure here falls back to the simple drawing
        return None


class Arrow:
    """A force arrow that hides itself when the force is negligible.

    Args:
        server: The viser server.
        name: Scene name.
        color: RGB.
        scale: Metres of arrow per unit of force.
        size: The robot's reach (sets the arrow's thickness).
    """

    def __init__(self, server: viser.ViserServer, name: str, color: tuple[int, int, int], scale: float,
                 size: float) -> None:
        self.scale, self.size = scale, size
        self._h = server.scene.add_arrows(name, np.zeros((1, 2, 3)), color, shaft_radius=0.012 * size,
                                          head_radius=0.03 * size, head_length=0.07 * size, visible=False)
        self._visible = False  # viser sends every property write: only send changes
        self._points: np.ndarray | None = None

    def update(self, start: np.ndarray, force: np.ndarray) -> None:
        d = np.asarray(force, float) * self.scale
        length = float(np.linalg.norm(d))
        if length < 0.04 * self.size:  # shorter than its own head: noise, not a force worth a glance
            if self._visible:
                self._h.visible = self._visible = False
            return
        points = np.array([[start, start + d]], np.float32)
        if self._points is None or np.max(np.abs(points - self._points)) > 2e-3 * self.size:
            self._h.points = self._points = points
        if not self._visible:
            self._h.visible = self._visible = True


def wall_box(wall: WallParams, robot: Robot, size: float) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float]]:
    """Where to draw the wall (base frame): (position, wxyz, box dimensions).

    Planar and Cartesian tasks: a thin slab on the plane ``n · x = position``, thin along ``n``.
    The 1-DOF joint: the wall is an angle, so a radial plate (an end stop) at that angle.
    """
    n = np.asarray(wall.normal, float)
    n = n / (np.linalg.norm(n) or 1.0)
    t = 0.02 * size
    if robot.task == "joint":
        angle = float(wall.position) * float(np.sign(n[0]) or 1.0)
        radial = np.array([math.cos(angle), math.sin(angle), 0.0])
        centre = radial * 0.7 * size
        return centre, x_to(radial), (1.0 * size, t, 0.5 * size)
    n3 = np.array([n[0], n[1], 0.0]) if robot.task == "planar" else n[:3]
    centre = n3 * float(wall.position)
    return centre, x_to(n3), (t, 2.2 * size, 0.5 * size)
