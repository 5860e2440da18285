"""``teleop``: one console script, one subcommand per program.

Each subcommand is a ``main(argv) -> int`` (``module`` or ``module:function``); they are imported
lazily so that ``teleop stability`` does not pay for importing Zenoh or viser.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "experiment": ("shared.experiment", "run a scenario in process on a simulated clock"),
    "reproduce": ("shared.reproduce", "regenerate the paper's figures 3-14 and docs/results.md from simulation"),
    "sweep": ("shared.sweep", "controllers x delays x seeds in parallel: CSV and plots against delay"),
    "stability": ("shared.analysis.stability", "Llewellyn absolute stability check (eq. 39)"),
    "demo": ("shared.cli.demo", "router, master, slave, netem and web as processes on this machine"),
    "master": ("master_app.service", "the master site service (1 kHz, over Zenoh)"),
    "slave": ("slave_app.service", "the slave site service (1 kHz, over Zenoh)"),
    "netem": ("netem.service", "the constant-delay proxy between master and slave"),
    "router": ("shared.transport.router", "a Zenoh router in Python"),
    "web": ("web.app", "the viser virtual operator and live visualizer"),
    "record": ("shared.cli.records:record_main", "record a distributed run's Zenoh streams into MCAP"),
    "replay": ("shared.cli.records:replay_main", "play an MCAP record into the web UI (slider, play/pause)"),
    "report": ("shared.cli.records:report_main", "metrics.json and figures from an MCAP record"),
}


LONG_RUNNING = {"master", "slave", "netem", "router", "web", "record", "replay"}


def _usage() -> str:
    lines = ["usage: teleop COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<11} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "teleop COMMAND --help for the options of one command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"teleop: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, _, function = COMMANDS[name][0].partition(":")
    rc = int(getattr(importlib.import_module(module_name), function or "main")(rest) or 0)
    if name in LONG_RUNNING:
        # The program has closed its Zenoh session and files; what is left is interpreter teardown
        # (module garbage collection: 0.4-1 s with numba and Pinocchio loaded), which would make
        # a clean stop look like a hang to whoever sent SIGTERM.
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    return rc

