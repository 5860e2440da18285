"""The whole teleoperation loop in one process: both sites and both directions of the channel.

``teleop experiment`` clocks :class:`Teleop` on simulated time; the services run one site each with
Zenoh and the delay proxy in place of the :class:`shared.blocks.channel.DelayLine` pair.
"""

from __future__ import annotations

from dataclasses import dataclass

from teleop_lab.shared.blocks.channel import ChannelParams, DelayLine, direction
from teleop_lab.shared.messages import MasterState, SlaveState, SlaveTruth
from teleop_lab.shared.scenario import Scenario, ScenarioError
from teleop_lab.shared.sites import MasterSite, SlaveSite


@dataclass
class Teleop:
    """Both sites and both directions of the channel (one delay ``T`` for both directions: docs/paper-reading.md)."""

    master: MasterSite
    slave: SlaveSite
    down: DelayLine[MasterState]
    up: DelayLine[SlaveState]

    def step(self, t: float) -> tuple[MasterState, SlaveState, SlaveTruth]:
        """One sample: the master acts on what reached it, then the slave on what reached it.

        Returns the two sites' messages and the slave's ground truth of this tick (which never
        enters the channel).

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
        assert self.slave.truth is not None
        return m_msg, s_msg, self.slave.truth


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
