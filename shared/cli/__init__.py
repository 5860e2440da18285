"""``teleop``: one console script, one subcommand per program.

Each subcommand is a ``main(argv) -> int`` (``module`` or ``module:function``); they are imported
lazily so that ``teleop stability`` does not pay for importing Zenoh or viser.
"""

from __future__ import annotations

import importlib
import logging
import os
import subprocess
import sys
from pathlib import Path

COMMANDS: dict[str, tuple[str, str]] = {
    "experiment": ("teleop_lab.shared.experiment", "run a scenario in process on a simulated clock"),
    "reproduce": ("teleop_lab.shared.reproduce", "the paper's figures 3-14 and docs/results.md from simulation"),
    "sweep": ("teleop_lab.shared.sweep", "controllers x delays x seeds here or on a Dask cluster: CSVs, intervals"),
    "compare": ("teleop_lab.shared.compare", "every law x channel kind x operator over seeds: docs/compare.md"),
    "stability": ("teleop_lab.shared.analysis.stability", "Llewellyn absolute stability check (eq. 39)"),
    "demo": ("teleop_lab.shared.cli.demo", "router, master, slave, netem and web as processes on this machine"),
    "master": ("teleop_lab.master_app.service", "the master site service (1 kHz, over Zenoh)"),
    "slave": ("teleop_lab.slave_app.service", "the slave site service (1 kHz, over Zenoh)"),
    "netem": ("teleop_lab.netem.service", "the delay proxy between master and slave (delay, jitter, loss)"),
    "router": ("teleop_lab.shared.transport.router", "a Zenoh router in Python"),
    "web": ("teleop_lab.web.app", "the viser virtual operator and live visualizer"),
    "record": ("teleop_lab.shared.cli.records:record_main", "record a distributed run's Zenoh streams into MCAP"),
    "replay": ("teleop_lab.shared.cli.records:replay_main", "play an MCAP record into the web UI (slider, play/pause)"),
    "report": ("teleop_lab.shared.cli.records:report_main", "metrics.json and figures from an MCAP record"),
    "secure": ("teleop_lab.shared.cli.secure", "make a secured deployment's passwords and Zenoh files (init DIR)"),
}


# What an extra of the distribution brings (the services' image has none): module -> what to install.
OPTIONAL = {"matplotlib": "teleop-lab[analysis]"}

LONG_RUNNING = {"master", "slave", "netem", "router", "web", "record", "replay"}


def version() -> str:
    """``teleop-lab <version>``, plus the git commit when the code runs from a checkout."""
    import importlib.metadata  # here, not at the top: 30-60 ms that every service's start would pay

    try:
        text = f"teleop-lab {importlib.metadata.version('teleop-lab')}"
    except importlib.metadata.PackageNotFoundError:  # run from a tree that was never installed
        text = "teleop-lab (not installed)"
    root = Path(__file__).resolve().parents[2]  # shared/cli/__init__.py -> the repository's top
    if (root / ".git").exists():
        try:
            commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                                    text=True, timeout=5).stdout.strip()
        except (OSError, subprocess.TimeoutExpired):  # no git on the host: the version alone
            commit = ""
        if commit:
            text += f" (git {commit})"
    return text


def _usage() -> str:
    lines = ["usage: teleop [--version] COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<11} {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "teleop COMMAND --help for the options of one command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``teleop COMMAND ...``: run one command; its exit status (2: a usage or input error)."""
    try:
        rc = _main(argv)
        sys.stdout.flush()  # here, not at interpreter exit, so that a closed pipe is caught below
        return rc
    except BrokenPipeError:
        # Whoever read our output went away (``teleop -h | head``): not the command's error, and no
        # traceback. Python's own advice: point stdout at /dev/null so the exit's flush stays quiet.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    if argv[0] in ("-V", "--version"):
        print(version())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"teleop: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, _, function = COMMANDS[name][0].partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name not in OPTIONAL:
            raise
        print(f"teleop {name} needs {exc.name}, which is not installed: pip install '{OPTIONAL[exc.name]}'",
              file=sys.stderr)
        return 2
    rc = int(getattr(module, function or "main")(rest) or 0)
    if name in LONG_RUNNING:
        # The program has closed its Zenoh session and files; what is left is interpreter teardown
        # (module garbage collection: 0.4-1 s with numba and Pinocchio loaded), which would make
        # a clean stop look like a hang to whoever sent SIGTERM.
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    return rc

