"""``teleop slave``: the slave site as a 1 kHz service over Zenoh.

Reads the delayed master state (``<prefix>/link/master/state``, after the proxy) and run-time
settings (``<prefix>/slave/config``: wall, estimator, controller, reset); publishes its state on
``<prefix>/slave/state``. The control scheme is :class:`shared.sites.SlaveSite`, unchanged; the
watchdog there judges freshness by site arrival time, never by the sender's clock. The clock
(real time or lockstep) is :func:`run_service`'s.
"""

from __future__ import annotations

import sys

from teleop_lab.shared.codec import master_state_decoder
from teleop_lab.shared.factory import estimator_kind
from teleop_lab.shared.messages import SlaveState, SlaveTruth
from teleop_lab.shared.sites import SlaveSite
from teleop_lab.shared.transport.publish import PayloadQueue
from teleop_lab.shared.transport.service import ServiceContext, configure, feed, first_seq, run_service, service_parser


class SlaveAdapter:
    """The slave site between its queues and its published state."""

    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx, self.site = ctx, SlaveSite(ctx.scenario)
        self.site.seq = first_seq()
        self.input_key, self.output_key = ctx.keys.link_master_state, ctx.keys.slave_state
        # The simulator's truth, on a stream of its own (a real slave's driver would have none).
        self.evaluation_key: str | None = ctx.keys.slave_truth
        self.configs = PayloadQueue(ctx.session, ctx.keys.slave_config, maxlen=64)
        self.decode_master = master_state_decoder(self.site.robot.n, self.site.robot.task_dim).decode
        ctx.counters.update(published=0, master_accepted=0, master_stale=0, holds=0, configs=0, resets=0)
        self._report()

    def _report(self) -> None:
        sc = self.site.scenario
        self.ctx.info.update(controller=sc.controller, observer=estimator_kind(sc))

    def evaluation(self) -> SlaveTruth | None:
        return self.site.truth

    def step(self, t: float, inputs: list[tuple[float, bytes]], seq: int | None) -> SlaveState:
        ctx, counters = self.ctx, self.ctx.counters
        applied = counters["configs"]
        self.site = configure(ctx, self.configs, self.site, t, "slave config")
        if counters["configs"] != applied:
            self._report()
        site = self.site
        feed(ctx, inputs, self.decode_master, site.receive, "master")
        if seq is not None:
            site.seq = seq
        counters["published"] += 1
        return site.step(t)

    def sync_counters(self) -> None:
        """Copy the site's own counts into the stats' counters (once a stats window, not per tick)."""
        c = self.site.counters
        self.ctx.counters.update(holds=c.holds, jumps=c.jumps, ahead=c.ahead, resyncs=c.resyncs)


def main(argv: list[str] | None = None) -> int:
    args = service_parser("slave", __doc__.splitlines()[0]).parse_args(argv)
    return run_service("slave", args, SlaveAdapter)


if __name__ == "__main__":
    sys.exit(main())
