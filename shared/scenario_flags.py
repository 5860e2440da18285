"""The command-line flags of every program that takes a scenario (experiment, services, sweep).

Kept apart from :mod:`shared.experiment` so that a 1 kHz service parsing them imports neither the
plotting nor the progress-bar libraries; and the plain-text help formatter every command uses.
"""

from __future__ import annotations

import argparse
import os
import re
from pathlib import Path

# RST markup of the docstrings that the commands' descriptions come from: ``code`` and :role:`target`.
_RST = re.compile(r"``([^`]+)``|:(?:mod|func|class|meth|data|attr):`~?([^`]+)`")


def plain(text: str) -> str:
    """``text`` without RST markup (double backticks, ``:mod:`` roles): what a terminal shows."""
    return _RST.sub(lambda m: m.group(1) or m.group(2), text)


class PlainHelpFormatter(argparse.HelpFormatter):
    """argparse's formatter, with descriptions and help strings shown as plain text.

    The commands' descriptions are their modules' docstrings, written in RST for the API docs.
    """

    def _format_text(self, text: str) -> str:
        return super()._format_text(plain(text))

    def _expand_help(self, action: argparse.Action) -> str:
        return plain(super()._expand_help(action))


def parser(prog: str, description: str | None) -> argparse.ArgumentParser:
    """An :class:`argparse.ArgumentParser` whose help is plain text (:class:`PlainHelpFormatter`)."""
    return argparse.ArgumentParser(prog=prog, description=description, formatter_class=PlainHelpFormatter)


def out_dir_problem(out: Path) -> str:
    """Why ``out`` cannot be made the output folder ('' if it can), without creating anything.

    Checked before a run, so that a bad ``--out`` fails at once rather than after the run.
    """
    if out.exists():
        return "" if out.is_dir() and os.access(out, os.W_OK) else ("not a folder" if not out.is_dir()
                                                                    else "not writable")
    parent = out.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        return f"{parent} is not a folder"
    return "" if os.access(parent, os.W_OK | os.X_OK) else f"cannot create it ({parent} is not writable)"


def add_override_flags(ap: argparse.ArgumentParser, *, scenario_required: bool = True) -> None:
    """Flags shared by every command that takes a scenario."""
    # Here, not at the top: the proxy uses this module's formatter and needs no scenario code.
    from teleop_lab.shared.scenario import CONTROLLERS, OBSERVER_KINDS

    if scenario_required:
        ap.add_argument("--scenario", required=True, help="a built-in name or a TOML file")
    else:
        ap.add_argument("--scenario", default="paper-2dof-sine",
                        help="a built-in name or a TOML file (default: %(default)s)")
    ap.add_argument("--delay", type=float, help="one-way delay T in seconds (both directions)")
    ap.add_argument("--duration", type=float, help="simulated seconds")
    ap.add_argument("--seed", type=int, help="seed of the sensors' noise and the channel's jitter and loss "
                                                   "(the operator's random force has its own: operator.seed)")
    # Checked with the scenario (not by argparse's choices), so that a wrong name is reported with
    # every other mistake of the scenario at once.
    ap.add_argument("--controller", metavar="LAW",
                    help=f"control law of both sites: {', '.join(CONTROLLERS)} (default: the scenario's)")
    ap.add_argument("--observer", metavar="KIND",
                    help=f"the slave's estimator: {', '.join(OBSERVER_KINDS)} (default: the scenario's)")


def overrides_from(args: argparse.Namespace) -> dict[str, object]:
    """The scenario overrides the flags of :func:`add_override_flags` give (unset ones left out)."""
    pairs = {"channel.delay": args.delay, "duration": args.duration, "seed": args.seed,
             "controller": args.controller, "observer.kind": args.observer}
    return {k: v for k, v in pairs.items() if v is not None}
