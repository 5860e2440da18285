"""``teleop master``: the master site as a 1 kHz service over Zenoh.

Reads the operator's commands (``<prefix>/operator/command``), run-time settings
(``<prefix>/master/config``: ``{"controller": "pd"}``, ``{"reset": true}``) and the delayed slave state
(``<prefix>/link/slave/state``, after the proxy); publishes its own state on
``<prefix>/master/state``. The control scheme is :class:`shared.sites.MasterSite`, unchanged;
this module only moves bytes; the clock (real time or lockstep) is :func:`run_service`'s.
"""

from __future__ import annotations

import sys

from teleop_lab.shared.codec import DecodeError, operator_command_decoder, slave_state_decoder
from teleop_lab.shared.messages import MasterState
from teleop_lab.shared.sites import MasterSite
from teleop_lab.shared.transport.publish import PayloadQueue
from teleop_lab.shared.transport.service import (
    ServiceContext,
    configure,
    drain,
    feed,
    first_seq,
    run_service,
    service_parser,
)


class MasterAdapter:
    """The master site between its queues and its published state."""

    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx, self.site = ctx, MasterSite(ctx.scenario)
        self.site.seq = first_seq()
        n, m = self.site.robot.n, self.site.robot.task_dim
        self.input_key, self.output_key = ctx.keys.link_slave_state, ctx.keys.master_state
        self.evaluation_key: str | None = None  # the master's state is its truth: nothing kept apart
        self.commands = PayloadQueue(ctx.session, ctx.keys.operator_command, maxlen=64)
        self.configs = PayloadQueue(ctx.session, ctx.keys.master_config, maxlen=16)
        self.decode_slave = slave_state_decoder(n, m).decode
        self.decode_command = operator_command_decoder(m).decode
        ctx.counters.update(published=0, slave_accepted=0, slave_stale=0, commands=0, configs=0, resets=0)
        ctx.info["controller"] = self.site.scenario.controller

    def evaluation(self) -> None:
        return None

    def sync_counters(self) -> None:
        """Nothing to copy: the master's counts are kept in ``ctx.counters`` as they happen."""

    def step(self, t: float, inputs: list[tuple[float, bytes]], seq: int | None) -> MasterState:
        ctx, counters = self.ctx, self.ctx.counters
        applied = counters["configs"]
        self.site = configure(ctx, self.configs, self.site, t, "master config")
        if counters["configs"] != applied:
            ctx.info["controller"] = self.site.scenario.controller
        site = self.site
        for _, payload in drain(ctx, self.commands, "operator command"):
            try:
                site.command(t, self.decode_command(payload))
                counters["commands"] += 1
            except (DecodeError, ValueError) as exc:
                ctx.drops.drop(getattr(exc, "kind", "command"), f"operator command: {exc}")
        feed(ctx, inputs, self.decode_slave, site.receive, "slave")
        if seq is not None:
            site.seq = seq
        counters["published"] += 1
        return site.step(t)


def main(argv: list[str] | None = None) -> int:
    args = service_parser("master", __doc__.splitlines()[0]).parse_args(argv)
    return run_service("master", args, MasterAdapter)


if __name__ == "__main__":
    sys.exit(main())
