"""The master site and the slave site: what runs at each end of the channel.

Each site holds its blocks (:mod:`shared.factory` builds them from the scenario) and talks only in
messages (:mod:`shared.messages`): ``receive``/``command``/``configure`` only take what arrived;
``step`` is the only thing that advances its blocks. The in-process loop (:mod:`shared.loop`) and
the services (``teleop master``, ``teleop slave``) run these same classes.

The control law of both sites is the scenario's ``controller`` (:data:`shared.factory.CONTROLLERS`);
the slave's safety (watchdog hold, velocity braking, torque limit) is the site's and applies to
every law. A site's ``configure`` (``{"controller": "pd"}``) restarts it from rest with the new law.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from teleop_lab.shared import robots
from teleop_lab.shared.blocks.environment import Wall
from teleop_lab.shared.blocks.operator import Operator
from teleop_lab.shared.blocks.plant import Plant, PlantState
from teleop_lab.shared.blocks.sensors import Encoder, ForceSensor
from teleop_lab.shared.config import parse_object
from teleop_lab.shared.factory import (
    base_dir,
    estimator_kind,
    make_estimator,
    make_master_law,
    make_operator,
    make_robot,
    make_slave_law,
    merge_tables,
    vector,
    with_controller,
)
from teleop_lab.shared.messages import MasterState, OperatorCommand, SlaveState, SlaveTruth
from teleop_lab.shared.rigid_body import pass_slices, state_pass
from teleop_lab.shared.scenario import Scenario, ScenarioError
from teleop_lab.shared.seeds import stream_seed
from teleop_lab.shared.site_step import MASTER_FIELDS, SLAVE_FIELDS, Layout, jumped, master_tick, slave_tick

# An empty vector the compiled steps may take (writable: numba compiles read-only arrays apart).
_NONE = np.zeros(0)
# What a holding slave that never heard its master passes for the master message's 8 vectors.
_NO_MASTER = (_NONE,) * 8
_asarray = np.asarray

class _PlantSite:
    """What both sites share: the plant's state ``x`` and the rigid-body pass at it
    (:func:`shared.rigid_body.state_pass` of ``robot``, the true model), which each tick's compiled
    step returns for the next; setting ``x`` from outside (a test, a reset) computes it anew."""

    robot: robots.Robot
    _x: PlantState
    _pass: np.ndarray

    @property
    def x(self) -> PlantState:
        return self._x

    @x.setter
    def x(self, state: PlantState) -> None:
        self._x, self._pass = state, state_pass(self.robot.chain, state.q, state.dq)


# --- the master site -----------------------------------------------------------------------------


class MasterSite(_PlantSite):
    """Operator, master plant (eq. 1) and the master block of the scenario's control law (eq. 3
    for ismc); talks only in messages."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        cfg = scenario.master
        self.robot = make_robot(cfg.robot, "master", base_dir(scenario))
        m = self.robot.task_dim
        self.controller = make_master_law(scenario, self.robot)
        self.xc = self.controller.initial_state()
        self.plant = Plant(self.robot, scenario.dt)
        self.x = self.plant.initial_state(np.asarray(cfg.robot.q0) if cfg.robot.q0 else None)
        # The hand (operator.hand = arm) rests where the end effector starts.
        x_at, _ = pass_slices(self.robot.n, m)
        self.operator = make_operator(scenario.operator, m, self.robot.task == "joint", self._pass[x_at].copy())
        self.seq = 0
        self._f_e_d = np.zeros(m)
        self._has_remote = False
        # The newest slave message's q, dq̂, f_e, w, e_in, as the compiled step takes them.
        self._remote: tuple[np.ndarray, ...] = (_NONE, _NONE, self._f_e_d, _NONE, _NONE)
        self._echo: tuple[int, float] = (-1, math.nan)
        self._layout = Layout(MASTER_FIELDS, self.robot.n, m)

    def receive(self, t: float, msg: SlaveState) -> bool:
        """Take a slave message (the newest wins; older or repeated ones are ignored)."""
        if msg.seq <= self._echo[0]:
            return False
        self._f_e_d = _asarray(msg.f_e, float)
        self._remote = (_asarray(msg.q, float), _asarray(msg.dq_hat, float), self._f_e_d,
                        _asarray(msg.w, float), _asarray(msg.e_in, float))
        self._has_remote = True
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
        changes = parse_settings(payload, ("controller", "reset"))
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
        op = self.operator
        self.operator = Operator(dataclasses.replace(op.params, **changes), self.robot.task_dim, op.joint_task, op.rest)

    def step(self, t: float) -> MasterState:
        """One tick at site time ``t``: the operator on the pass at the current state, the law, the
        plant and the pass at the new state in one compiled call (:func:`shared.site_step.master_tick`)."""
        x, law, r, op = self.x, self.controller, self.robot, self.operator
        # The hand's mass moves with the end effector: the plant's, not the law's (it cannot know it).
        out = master_tick(law.code, law.G, law.c, self.scenario.dt, self.xc, x.q, x.dq, x.ddq, t, op.coefficients,
                          self._pass, r.D, op.hand_m, r.chain, self._has_remote, *self._remote)
        (f_h, u, tau_h, tau_f, ddq_ref, tau_port, f_fb, w, e_in, e_out, q1, dq1, ddq1,
         self._pass) = self._layout.views(out)
        msg = MasterState(
            seq=self.seq, t_send=t, q=x.q, dq=x.dq, ddq=ddq_ref, tau_h=tau_h, tau_f=tau_f,
            f_h=f_h, f_e_echo=self._f_e_d, u=u, echo_seq=self._echo[0], echo_t_send=self._echo[1],
            w=w, e_in=e_in, e_out=e_out, tau_port=tau_port, f_fb=f_fb,
        )
        self._x = PlantState(q1, dq1, ddq1)  # its pass came with it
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


class SlaveSite(_PlantSite):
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
        self.nominal = make_robot(cfg.robot, "slave", base_dir(scenario))
        # The plant's true model and the controller's nominal one each get their own scratch data:
        # both are evaluated every tick, at different states.
        self.robot = (robots.scaled(self.nominal, 1.0 + cfg.mass_mismatch) if cfg.mass_mismatch
                      else robots.with_own_data(self.nominal))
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
        self._limits = np.stack([self.v_max, self.K_v, self.tau_max])
        self._hold_c = np.array([cfg.hold_stiffness, cfg.hold_damping], float)
        self.x = self.plant.initial_state(np.asarray(cfg.robot.q0) if cfg.robot.q0 else None)
        y0 = self.encoder.measure(self.x.q)
        #: The estimator's and the baseline's states, each stacked in one array (observer.estimate).
        # observer.initial_error: the slave starts at rest, the estimate off it (the same for the
        # baseline, so that both converge from the same error).
        dq0 = vector(scenario.observer.initial_error, n, "observer.initial_error") \
            if scenario.observer.initial_error else None
        self.xe = self.estimator.stacked(self.estimator.initial_state(y0, dq0))
        self.xb = self.baseline.stacked(self.baseline.initial_state(y0, dq0))
        self.xc = self.controller.initial_state(y0)
        self.seq = 0
        self.counters = SlaveCounters()
        self.hold = True
        self._q_hold = self.x.q.copy()
        self._resume_t = -math.inf
        self._ref: MasterState | None = None
        # The accepted master message's q, dq, ddq, f_e_echo, w, e_in, tau_h, tau_f as arrays.
        self._r: tuple[np.ndarray, ...] = ()
        self._last_rx = -math.inf
        # The rate-limited reference actually tracked (started from the reading when a hold ends).
        self._q_cmd = y0.copy()
        self._y_prev = y0  # the last encoder reading: the braking's velocity (site_step.slave_act)
        self._resync: tuple[int, float] | None = None  # (seq, first arrival) of a run refused as stale
        zero = np.zeros(n)
        # What the law last reported (Ω, w, e_in, e_out): a hold keeps it.
        self._last: tuple[np.ndarray, ...] = (zero, _NONE, _NONE, _NONE)
        self._layout = Layout(SLAVE_FIELDS, n, m)
        #: The ground truth of the last :meth:`step` (its evaluation output; None before the first).
        self.truth: SlaveTruth | None = None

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
            if jumped(_asarray(msg.q, float), self._r[0], self.v_max, elapsed + wd):
                self.counters.jumps += 1
                return False
        self._ref, self._last_rx, self._resync = msg, t, None
        self._r = (_asarray(msg.q, float), _asarray(msg.dq, float), _asarray(msg.ddq, float),
                   _asarray(msg.f_e_echo, float), _asarray(msg.w, float), _asarray(msg.e_in, float),
                   _asarray(msg.tau_h, float), _asarray(msg.tau_f, float))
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
        changes = parse_settings(payload, ("controller", "observer", "reset", "wall"))
        data = {"wall": changes["wall"]} if "wall" in changes else {}
        if "observer" in changes:
            data["observer"] = {"kind": changes["observer"]}
        merged = merge_tables(self.scenario, data)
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
            self.xe = self.estimator.stacked(self.estimator.initial_state(self.encoder.measure(self.x.q)))
        return self

    def step(self, t: float) -> SlaveState:
        """One tick at site time ``t``: the message a real slave would publish; the simulator's
        truth of the same tick is left in :attr:`truth`.

        One compiled call (:func:`shared.site_step.slave_tick`: the sensors and estimators, then the
        law or the hold, the limits and the plant), before it only the watchdog's decision, which
        needs the clock alone; two passes over the rigid-body model inside it: the nominal model at
        the measured position and estimated velocity (for the law and the hold), and the true model
        at the new state (for the next tick's wall and plant).
        """
        x, cfg, law, est, r, wall = self.x, self.scenario.slave, self.controller, self.estimator, self.robot, self.wall
        ref = self._ref
        lost = ref is None or t - self._last_rx > cfg.watchdog_s
        enter_hold, resume = lost and not self.hold, not lost and self.hold
        if enter_hold:
            self.hold = True
            self.counters.holds += 1
        elif resume:
            self.hold, self._resume_t = False, t
        blend = (t - self._resume_t) / self.RESUME_S
        nominal = self.nominal
        out = slave_tick(law.code, law.G, law.c, self.scenario.dt, self.xc, self.hold, enter_hold, resume, blend,
                         x.q, x.dq, self._pass, self.encoder.noise(), self.encoder.resolution,
                         self.force_sensor.noise(), wall.n, wall.coefficients, est.code, est.coefficients, self.xe,
                         self.baseline.coefficients, self.xb, nominal.chain, nominal.D, *(self._r or _NO_MASTER),
                         self._q_cmd, self._hold_c, self._q_hold, *self._last, self._y_prev, self._limits, r.D,
                         r.chain)
        (y, f_e_true, f_e, dq_hat, ddq_hat, dq_fd, converged, u, q_ref, tau_port, I_e, Omega, w, e_in, e_out, q1, dq1,
         ddq1, self._pass) = self._layout.views(out)
        self._last = (Omega, w, e_in, e_out)
        self._y_prev = y
        converged = bool(converged[0])

        msg = SlaveState(
            seq=self.seq, t_send=t, q=y, f_e=f_e, hold=self.hold, q_ref=q_ref, dq_hat=dq_hat,
            ddq_hat=ddq_hat, dq_fd=dq_fd, u=u, I_e=I_e, Omega=Omega,
            observer_converged=converged,
            echo_seq=ref.seq if ref is not None else -1,
            echo_t_send=ref.t_send if ref is not None else math.nan,
            w=w, e_in=e_in, e_out=e_out, tau_port=tau_port,
        )
        # The simulator's truth, kept off the message a real slave would send (an output of its own).
        self.truth = SlaveTruth(seq=self.seq, t_send=t, q=x.q, dq=x.dq, ddq=x.ddq, f_e=f_e_true)
        self._x = PlantState(q1, dq1, ddq1)  # its pass came with it
        self.seq += 1
        return msg


def parse_settings(payload: bytes | str, known: tuple[str, ...]) -> dict:
    """A site's run-time settings: a JSON object of ``known`` keys, ``reset`` true or false.

    Only the envelope is checked here; each value is validated by the scenario's own rules
    (:func:`shared.factory.merge_tables`, :func:`shared.factory.with_controller`) when it is applied.

    Raises:
        ValueError: naming what is wrong (``config.<key>`` for a key).
    """
    changes = parse_object(payload, known, "config")
    if not isinstance(changes.get("reset", False), bool):
        raise ValueError(f"config.reset = {changes['reset']!r}: must be true or false")
    return changes
