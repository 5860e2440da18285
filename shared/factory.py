"""A scenario's blocks: robots, gains, estimators and the control laws of :data:`CONTROLLERS`.

Every gain of a scenario file becomes an array here, checked against the robot it acts on; a value
that does not fit raises :class:`shared.scenario.ScenarioError` naming its field. The sites
(:mod:`shared.sites`) are built from these functions only, so the experiment, the services and the
web page build the same blocks from the same scenario.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from teleop_lab.shared import robots
from teleop_lab.shared.blocks import pd_controller, tdpa_controller, wave_controller
from teleop_lab.shared.blocks.channel import DelayProfile, read_trace
from teleop_lab.shared.blocks.ismc import IsmcMaster, IsmcSlave
from teleop_lab.shared.blocks.law import MasterLaw, SlaveLaw
from teleop_lab.shared.blocks.master_controller import MasterImpedanceParams
from teleop_lab.shared.blocks.observer import (
    Estimator,
    FiniteDifferenceEstimator,
    FiniteDifferenceParams,
    SuperTwistingObserver,
    SuperTwistingParams,
    levant_gains,
    levant_stage,
)
from teleop_lab.shared.blocks.operator import Operator, OperatorParams
from teleop_lab.shared.blocks.slave_controller import SlaveISMCParams
from teleop_lab.shared.robots import Robot
from teleop_lab.shared.scenario import MatrixSpec, RobotConfig, Scenario, ScenarioError, replace_tables

CONTROLLERS = ("ismc", "ismc-fd", "pd", "pf", "wave", "tdpa")


def make_robot(cfg: RobotConfig, where: str, base_dir: Path | None = None) -> Robot:
    """The robot a :class:`RobotConfig` names (paper values where a field is left empty)."""
    try:
        if cfg.kind == "1dof":
            kw = {"inertia": cfg.inertia[0]} if cfg.inertia else {}
            kw |= {"damping": cfg.damping[0]} if cfg.damping else {}
            robot = robots.one_dof(**kw)
        elif cfg.kind == "2dof":
            kw2: dict = {"lengths": cfg.lengths, "link_masses": cfg.link_masses}
            kw2 |= {"home_inertia": cfg.inertia} if cfg.inertia else {}
            kw2 |= {"damping": cfg.damping} if cfg.damping else {}
            robot = robots.planar_2dof(**kw2)
        else:
            path = Path(cfg.urdf)
            if base_dir is not None and not path.is_absolute():
                path = base_dir / path
            robot = robots.from_urdf(path, cfg.ee_frame or None, list(cfg.damping) or 0.05)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"{where}.robot", dataclasses.asdict(cfg), str(exc)) from None
    if cfg.q0 and len(cfg.q0) != robot.n:
        raise ScenarioError(f"{where}.robot.q0", list(cfg.q0), f"needs {robot.n} values")
    return robot


def matrix(spec: MatrixSpec, n: int, where: str) -> np.ndarray:
    """A gain as an ``n × n`` array: scalar → ``s I``, list → diagonal, list of lists → as is."""
    if isinstance(spec, float | int):
        return float(spec) * np.eye(n)
    A = np.asarray(spec, float)
    if A.ndim == 1:
        if A.shape[0] not in (1, n):
            raise ScenarioError(where, list(spec), f"needs 1 or {n} diagonal values")
        return np.diag(np.broadcast_to(A, (n,)))
    if A.shape != (n, n):
        raise ScenarioError(where, [list(r) for r in spec], f"needs shape {n}x{n}")
    return A


def vector(values: tuple[float, ...], n: int, where: str) -> np.ndarray:
    if len(values) not in (1, n):
        raise ScenarioError(where, list(values), f"needs 1 or {n} values")
    return np.broadcast_to(np.asarray(values, float), (n,)).copy()


def base_dir(scenario: Scenario) -> Path | None:
    return Path(scenario.source).parent if scenario.source else None


def make_operator(params: OperatorParams, m: int, joint_task: bool = False,
                  rest: np.ndarray | None = None) -> Operator:
    try:
        return Operator(params, m, joint_task, rest)
    except ValueError as exc:
        raise ScenarioError("operator", params.kind, str(exc)) from None


def estimator_kind(scenario: Scenario) -> str:
    """The slave's estimator: ``ismc-fd`` is the ISMC fed by finite differences, whatever the
    scenario's ``observer.kind``; every other law uses ``observer.kind``."""
    return "finite-difference" if scenario.controller == "ismc-fd" else scenario.observer.kind


def make_estimator(scenario: Scenario, kind: str, n: int) -> Estimator:
    o = scenario.observer
    if kind == "finite-difference":
        return FiniteDifferenceEstimator(FiniteDifferenceParams(o.fd_cutoff_hz), n, scenario.dt)
    return SuperTwistingObserver(observer_params(scenario), n, scenario.dt)


def observer_params(scenario: Scenario) -> SuperTwistingParams:
    """The super-twisting observer of a scenario: its gains (given, or Levant's rule on its
    ``bounds``), the encoder's cell half-width ``Δ/2`` and, for ``implicit-cell``, the recovery
    gains (Levant's rule on ``recovery_bound``) beyond ``recovery_counts`` counts off the cell."""
    o = scenario.observer
    for name in ("lam", "alpha"):
        if len(getattr(o, name)) not in (0, 3):
            raise ScenarioError(f"observer.{name}", list(getattr(o, name)), "needs 3 values, or none (Levant's rule)")
    lam, alpha = levant_gains(o.bounds)
    cpr = scenario.encoder.counts_per_rev
    cell = math.pi / cpr if cpr else 0.0
    far, recovery = 0.0, (0.0, 0.0)
    if o.recovery_bound > 0 and cell > 0:
        far = 2 * cell * o.recovery_counts
        recovery = levant_stage(o.recovery_bound)
    try:
        return SuperTwistingParams(o.lam or lam, o.alpha or alpha, o.eps, o.discretization, o.output, cell, far,
                                   recovery)
    except ValueError as exc:
        raise ScenarioError("observer", o.discretization, str(exc)) from None



def _diag(spec: MatrixSpec, default: MatrixSpec, n: int, where: str) -> np.ndarray:
    """A gain that may be left empty (then ``default``), as an n × n matrix."""
    return matrix(spec if spec != () else default, n, where)


def _require_unit_scaling(scenario: Scenario, n: int) -> None:
    if not np.allclose(matrix(scenario.slave.K_p, n, "slave.K_p"), np.eye(n)):
        raise ScenarioError("slave.K_p", scenario.slave.K_p, f"controller {scenario.controller!r} needs K_p = I")


def pd_params(scenario: Scenario, n: int) -> pd_controller.PDParams:
    """The P+d gains of a scenario; empty ones derived as :class:`shared.scenario.PDConfig` says."""
    c, m, s = scenario.pd, scenario.master, scenario.slave
    K = _diag(c.K, s.K_bar, n, "pd.K")
    B_m = (matrix(c.B_m, n, "pd.B_m") if c.B_m != ()
           else pd_controller.design_damping(K, c.delay_bound, matrix(m.C_bar, n, "master.C_bar")))
    B_s = (matrix(c.B_s, n, "pd.B_s") if c.B_s != ()
           else pd_controller.design_damping(K, c.delay_bound, matrix(s.C_bar, n, "slave.C_bar")))
    return pd_controller.PDParams(K, B_m, B_s, matrix(m.K_bar, n, "master.K_bar"))


def pf_slave_params(scenario: Scenario, n: int) -> pd_controller.PDParams:
    """``pf``'s slave: the P+d slave on the ismc slave's impedance, ``K = K̄_s``, ``B_s = C̄_s``."""
    s = scenario.slave
    K, B_s = matrix(s.K_bar, n, "slave.K_bar"), matrix(s.C_bar, n, "slave.C_bar")
    return pd_controller.PDParams(K, np.zeros((n, n)), B_s, np.zeros((n, n)))


def _master_local(scenario: Scenario, robot: Robot, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The ismc master's spring to home ``K̄_m`` and the damping that brings the master's total to
    ``C̄_m`` (eq. 5's), for the laws that have no impedance controller of their own."""
    K_home = matrix(scenario.master.K_bar, n, "master.K_bar")
    B_home = np.diag(np.maximum(np.diag(matrix(scenario.master.C_bar, n, "master.C_bar")) - robot.D, 0.0))
    return K_home, B_home


def wave_params(scenario: Scenario, robot: Robot, n: int) -> wave_controller.WaveParams:
    c, s = scenario.wave, scenario.slave
    K_home, B_home = _master_local(scenario, robot, n)
    K_s = np.diag(_diag(c.K_s, s.K_bar, n, "wave.K_s")).copy()
    B_s = np.diag(_diag(c.B_s, s.C_bar, n, "wave.B_s")).copy()
    if c.drift_rate != ():
        lam = np.diag(matrix(c.drift_rate, n, "wave.drift_rate")).copy()
    elif np.all(B_s > 0):
        lam = wave_controller.drift_rate(K_s, B_s)
    else:
        raise ScenarioError("wave.drift_rate", [], "its default 2 K_s / B_s needs wave.B_s > 0: set the rate "
                            "(1/s; 0: no drift compensation)")
    return wave_controller.WaveParams(np.diag(_diag(c.b, s.C_bar, n, "wave.b")).copy(), K_s, B_s,
                                      np.diag(K_home).copy(), np.diag(B_home).copy(), lam)


def tdpa_params(scenario: Scenario, robot: Robot, n: int, side: str) -> tdpa_controller.TDPAParams:
    c, s = scenario.tdpa, scenario.slave
    K, B = _diag(c.K, s.K_bar, n, "tdpa.K"), _diag(c.B, s.C_bar, n, "tdpa.B")
    if side == "master":
        K_home, B_home = _master_local(scenario, robot, n)
        return tdpa_controller.TDPAParams(K, B, B_home, K_home, c.enabled)
    return tdpa_controller.TDPAParams(K, B, matrix(c.B_s, n, "tdpa.B_s"), np.zeros((n, n)), c.enabled)


def make_master_law(scenario: Scenario, robot: Robot) -> MasterLaw:
    """The master block of the scenario's controller."""
    n, m, cfg = robot.n, robot.task_dim, scenario.master
    kind = scenario.controller
    if kind in ("ismc", "ismc-fd"):
        return IsmcMaster(robot, MasterImpedanceParams(
            matrix(cfg.M_bar, n, "master.M_bar"), matrix(cfg.C_bar, n, "master.C_bar"),
            matrix(cfg.K_bar, n, "master.K_bar"), matrix(cfg.K_f, m, "master.K_f")))
    _require_unit_scaling(scenario, n)
    if kind == "pd":
        return pd_controller.PDMaster(robot, pd_params(scenario, n))
    if kind == "pf":
        K_home, B_home = _master_local(scenario, robot, n)
        return pd_controller.PFMaster(robot, B_home, K_home, matrix(cfg.K_f, m, "master.K_f"))
    if kind == "wave":
        return wave_controller.WaveMaster(robot, wave_params(scenario, robot, n))
    if kind == "tdpa":
        return tdpa_controller.TDPAMaster(robot, tdpa_params(scenario, robot, n, "master"), scenario.dt)
    raise ScenarioError("controller", kind, f"must be one of {', '.join(CONTROLLERS)}")


def make_slave_law(scenario: Scenario, nominal: Robot) -> SlaveLaw:
    """The slave block of the scenario's controller (on the slave's nominal model)."""
    n, cfg, mcfg, dt = nominal.n, scenario.slave, scenario.master, scenario.dt
    kind = scenario.controller
    if kind in ("ismc", "ismc-fd"):
        return IsmcSlave(nominal, SlaveISMCParams(
            matrix(cfg.M_bar, n, "slave.M_bar"), matrix(cfg.C_bar, n, "slave.C_bar"),
            matrix(cfg.K_bar, n, "slave.K_bar"), matrix(cfg.K_p, n, "slave.K_p"),
            matrix(cfg.K_i, n, "slave.K_i"), matrix(cfg.K_g, n, "slave.K_g"),
            matrix(mcfg.M_bar, n, "master.M_bar"), matrix(mcfg.C_bar, n, "master.C_bar"),
            matrix(mcfg.K_bar, n, "master.K_bar"), scenario.feedforward), dt)
    _require_unit_scaling(scenario, n)
    if kind == "pd":
        return pd_controller.PDSlave(nominal, pd_params(scenario, n))
    if kind == "pf":
        return pd_controller.PDSlave(nominal, pf_slave_params(scenario, n))
    if kind == "wave":
        return wave_controller.WaveSlave(nominal, wave_params(scenario, nominal, n), dt)
    if kind == "tdpa":
        return tdpa_controller.TDPASlave(nominal, tdpa_params(scenario, nominal, n, "slave"), dt)
    raise ScenarioError("controller", kind, f"must be one of {', '.join(CONTROLLERS)}")


def delay_profile(scenario: Scenario) -> DelayProfile | None:
    """The channel's delay profile (``channel.profile``), None for a constant delay.

    Raises:
        ScenarioError: naming ``channel.profile`` and what is wrong (a trace file that cannot be read too).
    """
    p = scenario.channel.profile
    try:
        if p.kind == "constant":
            return None
        if p.kind == "sine":
            return DelayProfile("sine", amplitude=p.amplitude, frequency_hz=p.frequency_hz)
        if p.kind == "trace":
            if not p.file:
                raise ValueError("profile.file: a trace needs its file")
            base = Path(scenario.source).parent if scenario.source else Path.cwd()
            return read_trace(base / p.file)
        return DelayProfile("points", tuple(t for t, _ in p.points), tuple(d for _, d in p.points),
                            linear=p.kind == "ramps")
    except ValueError as exc:
        raise ScenarioError("channel.profile", dataclasses.asdict(p), str(exc)) from None


def force_scale(scenario: Scenario, task_dim: int) -> np.ndarray:
    """The force reflection a law intends, ``f_fb = −κ f_e^d``: ``K_f`` for ismc (eq. 5) and pf (which
    reflects ``f_e`` scaled as ismc does), ``I`` for the others (their coupling reflects the slave's
    force unscaled at rest)."""
    if scenario.controller in ("ismc", "ismc-fd", "pf"):
        return matrix(scenario.master.K_f, task_dim, "master.K_f")
    return np.eye(task_dim)


def with_controller(scenario: Scenario, kind: object, n: int) -> Scenario:
    """``scenario`` with the control law ``kind`` of :data:`CONTROLLERS`, for robots of ``n`` joints.

    Checked as a scenario file's ``controller`` is (one of the kinds), and as the laws' builders
    check it (the non-ISMC laws track ``q_m`` itself, so they need ``slave.K_p = I``), so that a
    site can refuse a change before it tears anything down, and the page before it sends one.

    Raises:
        ValueError: naming the setting (``controller = 'x': must be one of ...``); ``scenario``
            is unchanged.
    """
    merged = merge_tables(scenario, {"controller": kind})
    if merged.controller not in ("ismc", "ismc-fd"):
        try:
            _require_unit_scaling(merged, n)
        except ScenarioError as exc:
            raise ValueError(str(exc)) from None
    return merged


def merge_tables(scenario: Scenario, data: dict) -> Scenario:
    """``scenario`` with the tables of ``data`` changed, each validated like a scenario file.

    Only the changed tables are converted: this runs on a service's control thread.
    """
    try:
        return replace_tables(scenario, data)
    except ScenarioError as exc:
        raise ValueError(str(exc)) from None
