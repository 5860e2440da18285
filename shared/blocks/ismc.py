"""The paper's control law as a pair of :mod:`shared.blocks.law` blocks, beside the baselines'.

:class:`IsmcMaster` is the master's impedance controller (eq. 3, closed loop eq. 5);
:class:`IsmcSlave` the slave's integral sliding-mode impedance controller (eq. 8–11, nominal form
eq. 24), fed by the site's estimator. They adapt :mod:`shared.blocks.master_controller` and
:mod:`shared.blocks.slave_controller` to the interface every law of :mod:`shared.factory` shares.
"""

from __future__ import annotations

import numpy as np

from teleop_lab.shared import robots
from teleop_lab.shared.blocks.law import MasterOutput, Remote, SlaveOutput
from teleop_lab.shared.blocks.master_controller import MasterImpedance, MasterImpedanceParams
from teleop_lab.shared.blocks.slave_controller import MasterReference, SlaveISMC, SlaveISMCParams, SlaveISMCState
from teleop_lab.shared.robots import Robot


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
