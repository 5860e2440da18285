"""The teleoperation loop, wired once: the master site, the slave site, and the channel between.

``teleop experiment`` composes ``MasterSite → DelayLine → SlaveSite → DelayLine → MasterSite`` on a
simulated clock; the services run one site each with Zenoh in place of the delay lines. Both build
their sites with ``MasterSite(scenario)`` and ``SlaveSite(scenario)``, so the control scheme exists
once. A site's ``receive``/``command`` only queue what arrived; ``step`` is the only thing that
advances its blocks.

The control law of both sites is the scenario's ``controller`` (:data:`CONTROLLERS`), built by
:func:`make_master_law` and :func:`make_slave_law` behind the interface of
:mod:`shared.blocks.law`; the slave's safety (watchdog hold, velocity braking, torque limit) is
the site's and applies to every law. A service switches the law at run time through the sites'
``configure`` (``{"controller": "pd"}``), which restarts the site from rest with the new law.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from shared import robots
from shared.blocks import pd_controller, tdpa_controller, wave_controller
from shared.blocks.channel import ChannelParams, DelayLine, direction
from shared.blocks.environment import Wall
from shared.blocks.law import MasterLaw, MasterOutput, Remote, SlaveLaw, SlaveOutput
from shared.blocks.master_controller import MasterImpedance, MasterImpedanceParams
from shared.blocks.observer import (
    Estimator,
    FiniteDifferenceEstimator,
    FiniteDifferenceParams,
    SuperTwistingObserver,
    SuperTwistingParams,
)
from shared.blocks.operator import Operator, OperatorParams
from shared.blocks.plant import Plant
from shared.blocks.sensors import Encoder, ForceSensor
from shared.blocks.slave_controller import MasterReference, SlaveISMC, SlaveISMCParams, SlaveISMCState
from shared.messages import MasterState, OperatorCommand, SlaveState
from shared.robots import Robot
from shared.scenario import MatrixSpec, RobotConfig, Scenario, ScenarioError, replace_tables
from shared.seeds import stream_seed

# --- scenario → blocks ---------------------------------------------------------------------------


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


def _base_dir(scenario: Scenario) -> Path | None:
    return Path(scenario.source).parent if scenario.source else None


def _operator(params: OperatorParams, m: int) -> Operator:
    try:
        return Operator(params, m)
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
    return SuperTwistingObserver(
        SuperTwistingParams(o.lam, o.alpha, o.eps, o.discretization, o.output), n, scenario.dt
    )


# --- the control laws ------------------------------------------------------------------------------

CONTROLLERS = ("ismc", "ismc-fd", "pd", "wave", "tdpa")


class IsmcMaster:
    """The paper's master: the impedance controller of eq. 3 (closed loop eq. 5), stateless."""

    def __init__(self, robot: Robot, params: MasterImpedanceParams) -> None:
        self.impedance = MasterImpedance(robot, params)
        self.K_f = params.K_f
        self._zero_m = np.zeros(robot.task_dim)

    def initial_state(self) -> None:
        return None

    def step(self, x: None, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray, f_h: np.ndarray, J: np.ndarray,
             remote: Remote | None) -> tuple[None, MasterOutput]:
        f_e_d = remote.f_e if remote is not None else self._zero_m
        cmd = self.impedance.step(q, dq, f_h, f_e_d, J)
        # The channel's torque on the master is the reflected force −J^T K_f f_e^d of eq. 5.
        return None, MasterOutput(cmd.u, cmd.tau_h, cmd.tau_f, cmd.ddq_ref, -cmd.tau_f, -(self.K_f @ f_e_d))


class IsmcSlave:
    """The paper's slave: ISMC, eq. 8–11 (nominal form eq. 24), fed by the site's estimator."""

    def __init__(self, nominal: Robot, params: SlaveISMCParams, dt: float) -> None:
        self.ismc = SlaveISMC(nominal, params, dt)
        self.robot = nominal

    def initial_state(self, y: np.ndarray) -> SlaveISMCState:
        return self.ismc.initial_state()

    def restart(self, x: SlaveISMCState, y: np.ndarray) -> SlaveISMCState:
        # The sliding-mode states restart from zero after a hold: their integrals refer to a
        # reference the slave was not following.
        return self.ismc.initial_state()

    def step(self, x: SlaveISMCState, y: np.ndarray, dq: np.ndarray, ddq: np.ndarray, f_e: np.ndarray,
             remote: Remote) -> tuple[SlaveISMCState, SlaveOutput]:
        mref = MasterReference(np.asarray(remote.q), np.asarray(remote.dq), np.asarray(remote.ddq),
                               np.asarray(remote.tau_h), np.asarray(remote.tau_f))
        x, cmd = self.ismc.step(x, y, dq, ddq, f_e, mref)
        # Port torque: u_s less the nominal model's own compensation (ĥ_s and J^T f_e of eq. 8),
        # i.e. the part of u_s that the master's reference drives.
        tau_port = cmd.u - robots.h(self.robot, y, dq) - robots.J(self.robot, y).T @ f_e
        return x, SlaveOutput(cmd.u, cmd.q_ref, tau_port, cmd.I_e, x.Omega)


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


def _master_local(scenario: Scenario, robot: Robot, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The ismc master's spring to home ``K̄_m`` and the damping that brings the master's total to
    ``C̄_m`` (eq. 5's), for the laws that have no impedance controller of their own."""
    K_home = matrix(scenario.master.K_bar, n, "master.K_bar")
    B_home = np.diag(np.maximum(np.diag(matrix(scenario.master.C_bar, n, "master.C_bar")) - robot.D, 0.0))
    return K_home, B_home


def wave_params(scenario: Scenario, robot: Robot, n: int) -> wave_controller.WaveParams:
    c, s = scenario.wave, scenario.slave
    K_home, B_home = _master_local(scenario, robot, n)
    return wave_controller.WaveParams(
        np.diag(_diag(c.b, s.C_bar, n, "wave.b")).copy(), np.diag(_diag(c.K_s, s.K_bar, n, "wave.K_s")).copy(),
        np.diag(_diag(c.B_s, s.C_bar, n, "wave.B_s")).copy(), np.diag(K_home).copy(), np.diag(B_home).copy())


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
    if kind == "wave":
        return wave_controller.WaveSlave(nominal, wave_params(scenario, nominal, n), dt)
    if kind == "tdpa":
        return tdpa_controller.TDPASlave(nominal, tdpa_params(scenario, nominal, n, "slave"), dt)
    raise ScenarioError("controller", kind, f"must be one of {', '.join(CONTROLLERS)}")


def force_scale(scenario: Scenario, task_dim: int) -> np.ndarray:
    """The force reflection a law intends, ``f_fb = −κ f_e^d``: ``K_f`` for ismc (eq. 5), ``I`` for
    the others (their coupling reflects the slave's force unscaled at rest)."""
    if scenario.controller in ("ismc", "ismc-fd"):
        return matrix(scenario.master.K_f, task_dim, "master.K_f")
    return np.eye(task_dim)


# --- the master site -----------------------------------------------------------------------------


class MasterSite:
    """Operator, master plant (eq. 1) and the master block of the scenario's control law (eq. 3
    for ismc); talks only in messages."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        cfg = scenario.master
        self.robot = make_robot(cfg.robot, "master", _base_dir(scenario))
        m = self.robot.task_dim
        self.controller = make_master_law(scenario, self.robot)
        self.xc = self.controller.initial_state()
        self.plant = Plant(self.robot, scenario.dt)
        self.operator = _operator(scenario.operator, m)
        self.x = self.plant.initial_state(np.asarray(cfg.robot.q0) if cfg.robot.q0 else None)
        self.seq = 0
        self._f_e_d = np.zeros(m)
        self._remote: Remote | None = None
        self._echo: tuple[int, float] = (-1, math.nan)

    def receive(self, t: float, msg: SlaveState) -> bool:
        """Take a slave message (the newest wins; older or repeated ones are ignored)."""
        if msg.seq <= self._echo[0]:
            return False
        self._f_e_d = np.asarray(msg.f_e, float)
        self._remote = Remote(np.asarray(msg.q, float), np.asarray(msg.dq_hat, float), self._f_e_d,
                              np.asarray(msg.w, float), np.asarray(msg.e_in, float))
        self._echo = (msg.seq, msg.t_send)
        return True

    def configure(self, t: float, payload: bytes | str) -> MasterSite:
        """Apply run-time settings, JSON: ``{"controller": "pd", "reset": true}``.

        Either key restarts the site from rest (a fresh site, the scenario's operator), with the
        new control law for ``controller``; the message numbering goes on from this site's, so the
        slave's freshness check (``seq`` must increase) takes the new stream at once.

        Returns:
            The site to use from now on (``self`` if nothing restarts it, e.g. ``{}``).

        Raises:
            ValueError: naming the setting; nothing changes then.
        """
        changes = parse_config(payload, ("controller", "reset"))
        scenario = self.scenario
        if "controller" in changes:
            scenario = with_controller(scenario, changes["controller"], self.robot.n)
        if not (changes.get("reset") or "controller" in changes):
            return self
        fresh = MasterSite(scenario)
        fresh.seq = self.seq
        return fresh

    def command(self, t: float, cmd: OperatorCommand) -> None:
        """Switch the operator's signal from local time ``t`` on (called between ticks).

        Raises:
            ValueError: naming what is wrong (a target of the wrong size, ...); nothing changes.
        """
        changes: dict = {"kind": cmd.kind, "start_s": t, "stop_s": 0.0, "seed": cmd.seed,
                         "frequency_hz": cmd.frequency_hz}
        if cmd.target:
            changes["target"] = tuple(cmd.target)
        if cmd.amplitude:
            changes["amplitude"] = tuple(cmd.amplitude)
        if not cmd.frequency_hz > 0:
            raise ValueError(f"frequency_hz = {cmd.frequency_hz!r}: must be > 0")
        self.operator = Operator(dataclasses.replace(self.operator.params, **changes), self.robot.task_dim)

    def step(self, t: float) -> MasterState:
        r, x = self.robot, self.x
        x_task, Jq = robots.kinematics(r, x.q)
        f_h = self.operator.force(t, x_task, Jq @ x.dq)
        self.xc, cmd = self.controller.step(self.xc, x.q, x.dq, x.ddq, f_h, Jq, self._remote)
        msg = MasterState(
            seq=self.seq, t_send=t, q=x.q, dq=x.dq, ddq=cmd.ddq_ref, tau_h=cmd.tau_h, tau_f=cmd.tau_f,
            f_h=f_h, f_e_echo=self._f_e_d, u=cmd.u, echo_seq=self._echo[0], echo_t_send=self._echo[1],
            w=cmd.w, e_in=cmd.e_in, e_out=cmd.e_out, tau_port=cmd.tau_port, f_fb=cmd.f_fb,
        )
        self.x = self.plant.step(x, cmd.u, cmd.tau_h)
        self.seq += 1
        return msg


# --- the slave site ------------------------------------------------------------------------------


@dataclass
class SlaveCounters:
    accepted: int = 0
    stale: int = 0
    holds: int = 0
    jumps: int = 0  # refused: q too far from the last accepted one for the master time between them
    ahead: int = 0  # refused: seq further ahead than a sender numbering one per tick could be
    resyncs: int = 0  # a new sender's lower numbering taken after a hold


class SlaveSite:
    """Slave plant (eq. 2), wall, sensors, estimator, the slave block of the scenario's control law
    (ISMC, eq. 8–11, for ismc), watchdog and limits.

    Safety that holds whatever the controller computes: ``u_s`` is saturated at the torque
    limit; above the velocity limit a braking torque takes over; when master messages stop for
    ``watchdog_s`` the slave holds its position with damping and says so (``hold``), and when they
    return the sliding-mode states restart from zero and the torque blends back over
    ``RESUME_S``.
    """

    RESUME_S = 0.5
    # Slack of the "seq ahead" rule: a burst of delayed messages may arrive faster than they were sent,
    # by up to the channel's jitter; a restarted sender numbers from its wall clock (ms), never faster.
    AHEAD_SLACK_S = 1.0

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        cfg, dt = scenario.slave, scenario.dt
        self.nominal = make_robot(cfg.robot, "slave", _base_dir(scenario))
        self.robot = robots.scaled(self.nominal, 1.0 + cfg.mass_mismatch) if cfg.mass_mismatch else self.nominal
        n, m = self.robot.n, self.robot.task_dim
        self.controller = make_slave_law(scenario, self.nominal)
        self.plant = Plant(self.robot, dt)
        self.estimator = make_estimator(scenario, estimator_kind(scenario), n)
        self.baseline = make_estimator(scenario, "finite-difference", n)
        self.encoder = Encoder(scenario.encoder, n, seed=stream_seed(scenario.seed, "encoder"))
        self.force_sensor = ForceSensor(scenario.force_sensor, m, seed=stream_seed(scenario.seed, "force_sensor"))
        try:
            self.wall = Wall(scenario.wall, m)
        except ValueError as exc:
            raise ScenarioError("wall", list(scenario.wall.normal), str(exc)) from None
        self.tau_max = vector(cfg.torque_limit, n, "slave.torque_limit")
        self.v_max = vector(cfg.velocity_limit, n, "slave.velocity_limit")
        self.K_v = self.tau_max / (0.1 * self.v_max)  # full braking torque at 10 % over the limit
        self.x = self.plant.initial_state(np.asarray(cfg.robot.q0) if cfg.robot.q0 else None)
        y0 = self.encoder.measure(self.x.q)
        self.xe = self.estimator.initial_state(y0)
        self.xb = self.baseline.initial_state(y0)
        self.xc = self.controller.initial_state(y0)
        self.seq = 0
        self.counters = SlaveCounters()
        self.hold = True
        self._q_hold = self.x.q.copy()
        self._resume_t = -math.inf
        self._ref: MasterState | None = None
        self._last_rx = -math.inf
        self._q_cmd: np.ndarray | None = None  # the rate-limited reference actually tracked
        self._resync: tuple[int, float] | None = None  # (seq, first arrival) of a run refused as stale
        self._zero_n = np.zeros(n)
        self._out = SlaveOutput(self._zero_n, self._q_hold, self._zero_n, self._zero_n, self._zero_n)

    def _hold_torque(self, y: np.ndarray, dq: np.ndarray) -> np.ndarray:
        # A spring to where the slave stopped, damping, and the nominal bias torque.
        cfg = self.scenario.slave
        return robots.h(self.nominal, y, dq) + cfg.hold_stiffness * (self._q_hold - y) - cfg.hold_damping * dq

    def receive(self, t: float, msg: MasterState) -> bool:
        """Take a master message received at local time ``t``.

        Refused (and counted): a stale or repeated ``seq``; a ``seq`` further ahead than a sender
        numbering one per tick could be (``ahead``); a ``q`` further from the last accepted one than
        ``v_max`` allows in the master time between them plus the watchdog's slack (``jumps``).
        While holding, a run of increasing messages below the last accepted ``seq`` that lasts
        ``watchdog_s`` is a new sender (restarted with a clock behind): it is taken (``resyncs``).
        """
        ref, dt, wd = self._ref, self.scenario.dt, self.scenario.slave.watchdog_s
        if ref is not None and msg.seq <= ref.seq:
            run = self._resync
            if not (self.hold and t - self._last_rx > wd and run is not None and msg.seq > run[0]
                    and t - run[1] >= wd):
                self.counters.stale += 1
                if self.hold and t - self._last_rx > wd:
                    self._resync = (msg.seq, t if run is None or msg.seq <= run[0] else run[1])
                return False
            self.counters.resyncs += 1
        elif ref is not None and not (self.hold and t - self._last_rx > wd):
            # Only while the link is live: after the watchdog has given up on the old stream, a
            # restarted master numbers from its wall clock, which may be far ahead of a slow old one's
            # tick count, and the reference is rate-limited from where the slave stopped anyway.
            # Master time between the two, from its tick count: no clock of the sender's involved.
            elapsed = (msg.seq - ref.seq) * dt
            if elapsed > (t - self._last_rx) + self.AHEAD_SLACK_S:
                self.counters.ahead += 1
                return False
            if np.any(np.abs(np.asarray(msg.q, float) - np.asarray(ref.q, float)) > self.v_max * (elapsed + wd)):
                self.counters.jumps += 1
                return False
        self._ref, self._last_rx, self._resync = msg, t, None
        self.counters.accepted += 1
        return True

    def configure(self, t: float, payload: bytes | str) -> SlaveSite:
        """Apply run-time settings, JSON: ``{"wall": {...}, "observer": "...", "controller": "...",
        "reset": true}``.

        ``wall`` and ``observer`` change the running site (a new estimator starts from the current
        measurement). ``controller`` and ``reset`` restart it from rest with the merged scenario,
        the new law for ``controller``: holding until the master's next message, then blending
        in over :attr:`RESUME_S`, and numbering its messages on from this site's ``seq``.

        Returns:
            The site to use from now on (a fresh one after ``reset`` or ``controller``).

        Raises:
            ValueError: naming the setting; nothing changes then.
        """
        changes = parse_config(payload, ("controller", "observer", "reset", "wall"))
        data = {"wall": changes["wall"]} if "wall" in changes else {}
        if "observer" in changes:
            data["observer"] = {"kind": changes["observer"]}
        merged = _with(self.scenario, data)
        if "controller" in changes:
            merged = with_controller(merged, changes["controller"], self.robot.n)
        wall = Wall(merged.wall, self.robot.task_dim) if "wall" in changes else self.wall
        if changes.get("reset") or "controller" in changes:
            fresh = SlaveSite(merged)
            fresh.seq = self.seq
            return fresh
        self.scenario, self.wall = merged, wall
        if "observer" in changes:
            self.estimator = make_estimator(merged, estimator_kind(merged), self.robot.n)
            self.xe = self.estimator.initial_state(self.encoder.measure(self.x.q))
        return self

    def step(self, t: float) -> SlaveState:
        r, x, cfg = self.robot, self.x, self.scenario.slave
        x_task, Jq = robots.kinematics(r, x.q)
        f_e_true = self.wall.force(x_task, Jq, x.dq)
        y = self.encoder.measure(x.q)
        f_e = self.force_sensor.measure(f_e_true)
        self.xe, est = self.estimator.step(self.xe, y)
        self.xb, base = self.baseline.step(self.xb, y)

        ref = self._ref
        lost = ref is None or t - self._last_rx > cfg.watchdog_s
        if lost and not self.hold:
            self.hold, self._q_hold = True, y.copy()
            self.counters.holds += 1
        elif not lost and self.hold:
            self.hold, self._resume_t = False, t
            self.xc = self.controller.restart(self.xc, y)
        if self.hold:
            # The law does not run; what it last reported (energies, waves) is kept, the torque
            # and the port torque are the hold's.
            u = self._hold_torque(y, est.dq)
            out = self._out._replace(u=u, q_ref=self._q_hold, tau_port=self._zero_n, I_e=self._zero_n)
        else:
            assert ref is not None
            # Maximum commanded velocity: the tracked reference moves towards the master's at most
            # v_max·dt per tick, starting after a hold from where the slave stopped.
            q_m, dq_m, ddq_m = np.asarray(ref.q, float), np.asarray(ref.dq, float), np.asarray(ref.ddq, float)
            if self._q_cmd is None or self._resume_t == t:
                self._q_cmd = y.copy() if self._resume_t == t else q_m.copy()
            lim = self.v_max * self.scenario.dt
            step = np.clip(q_m - self._q_cmd, -lim, lim)
            if np.any(np.abs(q_m - self._q_cmd) > lim):
                dq_m, ddq_m = step / self.scenario.dt, np.zeros_like(ddq_m)
            self._q_cmd = self._q_cmd + step
            remote = Remote(self._q_cmd, dq_m, np.asarray(ref.f_e_echo), np.asarray(ref.w),
                            np.asarray(ref.e_in), ddq_m, np.asarray(ref.tau_h), np.asarray(ref.tau_f))
            self.xc, out = self.controller.step(self.xc, y, est.dq, est.ddq, f_e, remote)
            u = out.u
            blend = (t - self._resume_t) / self.RESUME_S
            if blend < 1.0:
                u = blend * u + (1.0 - blend) * self._hold_torque(y, est.dq)
        self._out = out
        # The safety every law gets: braking above the velocity limit, then the torque limit.
        u = limit_torque(u, est.dq, self.v_max, self.K_v, self.tau_max)

        msg = SlaveState(
            seq=self.seq, t_send=t, q=y, f_e=f_e, hold=self.hold, q_ref=out.q_ref, dq_hat=est.dq,
            ddq_hat=est.ddq, dq_fd=base.dq, u=u, I_e=out.I_e, Omega=out.Omega,
            observer_converged=est.converged, eval_q=x.q,
            eval_dq=x.dq, eval_ddq=x.ddq, eval_f_e=f_e_true,
            echo_seq=ref.seq if ref is not None else -1,
            echo_t_send=ref.t_send if ref is not None else math.nan,
            w=out.w, e_in=out.e_in, e_out=out.e_out, tau_port=out.tau_port,
        )
        self.x = self.plant.step(x, u, -(Jq.T @ f_e_true))
        self.seq += 1
        return msg


def parse_config(payload: bytes | str, known: tuple[str, ...]) -> dict:
    """A site's run-time settings: a JSON object of ``known`` keys, ``reset`` true or false.

    Only the envelope is checked here; each value is validated by the scenario's own rules
    (:func:`_with`, :func:`with_controller`) when it is applied.

    Raises:
        ValueError: naming what is wrong (``config.<key>`` for a key).
    """
    try:
        changes = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"config: not JSON ({exc})") from None
    except RecursionError:  # json recurses per nesting level: [[[[... deep enough would end the tick
        raise ValueError("config: not JSON (nested too deeply)") from None
    if not isinstance(changes, dict):
        raise ValueError(f"config = {changes!r}: must be a JSON object")
    unknown = set(changes) - set(known)
    if unknown:
        raise ValueError(f"config.{sorted(unknown)[0]}: unknown setting (known: {', '.join(sorted(known))})")
    if not isinstance(changes.get("reset", False), bool):
        raise ValueError(f"config.reset = {changes['reset']!r}: must be true or false")
    return changes


def with_controller(scenario: Scenario, kind: object, n: int) -> Scenario:
    """``scenario`` with the control law ``kind`` of :data:`CONTROLLERS`, for robots of ``n`` joints.

    Checked as a scenario file's ``controller`` is (one of the kinds), and as the laws' builders
    check it (the non-ISMC laws track ``q_m`` itself, so they need ``slave.K_p = I``), so that a
    site can refuse a change before it tears anything down, and the page before it sends one.

    Raises:
        ValueError: naming the setting (``controller = 'x': must be one of ...``); ``scenario``
            is unchanged.
    """
    merged = _with(scenario, {"controller": kind})
    if merged.controller not in ("ismc", "ismc-fd"):
        try:
            _require_unit_scaling(merged, n)
        except ScenarioError as exc:
            raise ValueError(str(exc)) from None
    return merged


def _with(scenario: Scenario, data: dict) -> Scenario:
    """``scenario`` with the tables of ``data`` changed, each validated like a scenario file.

    Only the changed tables are converted: this runs on a service's control thread.
    """
    try:
        return replace_tables(scenario, data)
    except ScenarioError as exc:
        raise ValueError(str(exc)) from None


@njit(cache=True)
def limit_torque(u: np.ndarray, dq: np.ndarray, v_max: np.ndarray, K_v: np.ndarray,
                 tau_max: np.ndarray) -> np.ndarray:
    """The limits that hold whatever the controller asked: braking above ``v_max``, then ``|u| <= tau_max``."""
    out = np.empty_like(u)
    for i in range(u.shape[0]):
        excess = dq[i] - v_max[i] if dq[i] > v_max[i] else (dq[i] + v_max[i] if dq[i] < -v_max[i] else 0.0)
        out[i] = min(max(u[i] - K_v[i] * excess, -tau_max[i]), tau_max[i])
    return out


# --- the whole loop in one process ---------------------------------------------------------------


@dataclass
class Teleop:
    """Both sites and both directions of the channel (``T1 = T2``, CONTROL.md)."""

    master: MasterSite
    slave: SlaveSite
    down: DelayLine[MasterState]
    up: DelayLine[SlaveState]

    def step(self, t: float) -> tuple[MasterState, SlaveState]:
        """One sample: the master acts on what reached it, then the slave on what reached it.

        With ``T = 0`` the slave sees this tick's master message and the master sees the
        slave's of the previous tick: the loop's one unavoidable sample of causality.
        """
        for _, s_msg in self.up.pop(t):
            self.master.receive(t, s_msg)
        m_msg = self.master.step(t)
        self.down.push(t, m_msg)
        for _, msg in self.down.pop(t):
            self.slave.receive(t, msg)
        s_msg = self.slave.step(t)
        self.up.push(t, s_msg)
        return m_msg, s_msg


def build(scenario: Scenario) -> Teleop:
    """The in-process loop of a scenario. Raises :class:`ScenarioError` for what cannot run."""
    master, slave = MasterSite(scenario), SlaveSite(scenario)
    if master.robot.n != slave.robot.n:
        raise ScenarioError("slave.robot", slave.robot.name, f"has {slave.robot.n} joints, the master {master.robot.n}")
    c = scenario.channel
    params = ChannelParams(c.delay, c.jitter, c.loss, scenario.seed)
    down = DelayLine[MasterState](direction(params, "down"))
    up = DelayLine[SlaveState](direction(params, "up"))
    return Teleop(master, slave, down, up)
