"""The whole teleoperation loop in one process: both sites and both directions of the channel.

``teleop experiment`` clocks :class:`Teleop` on simulated time; the services run one site each with
Zenoh and the delay proxy in place of the :class:`shared.blocks.channel.DelayLine` pair.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from teleop_lab.shared.blocks.channel import ChannelParams, DelayLine, directions
from teleop_lab.shared.factory import delay_profile
from teleop_lab.shared.messages import MasterState, SlaveState, SlaveTruth
from teleop_lab.shared.scenario import Scenario, ScenarioError, load
from teleop_lab.shared.site_step import master_tick, slave_tick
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
    # T1 on the master's messages, T2 on the slave's (each direction draws from its own stream).
    down_params, up_params = directions(params, c.forward, c.back)
    # A delay profile replaces channel.delay, in the directions without their own delay.
    profile = delay_profile(scenario)
    down = DelayLine[MasterState](down_params, profile if c.delay_forward is None else None)
    up = DelayLine[SlaveState](up_params, profile if c.delay_back is None else None)
    return Teleop(master, slave, down, up)


def warm_up() -> tuple[float, bool]:
    """Run both sites' compiled steps once, so that no site's first tick has to compile them.

    Numba caches what it compiles (:mod:`shared` says where: a folder per version of the sources):
    the first run of a version on a machine compiles the steps (about 90 s on a 2-core host),
    every later one loads them in about a second. A service calls this before it starts its clock.

    Returns:
        ``(seconds, compiled)``: how long it took, and whether it compiled (no cache yet).
    """
    start = time.monotonic()
    # Random operator, no delay: every compiled function of a tick runs (the operator's sum of
    # sines, the slave's freshness checks on the second master message, law and hold).
    scenario = load("paper-2dof-random", {"duration": 0.01, "channel.delay": 0.0})
    loop = build(scenario)
    for k in range(3):
        loop.step(k * scenario.dt)
    compiled = any(sum(f.stats.cache_misses.values()) for f in (master_tick, slave_tick))
    return time.monotonic() - start, compiled
