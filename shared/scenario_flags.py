"""The command-line flags of every program that takes a scenario (experiment, services, sweep).

Kept apart from :mod:`shared.experiment` so that a 1 kHz service parsing them imports neither the
plotting nor the progress-bar libraries.
"""

from __future__ import annotations

import argparse


def add_override_flags(ap: argparse.ArgumentParser, *, scenario_required: bool = True) -> None:
    """Flags shared by every command that takes a scenario."""
    if scenario_required:
        ap.add_argument("--scenario", required=True, help="a built-in name or a TOML file")
    else:
        ap.add_argument("--scenario", default="paper-2dof-sine",
                        help="a built-in name or a TOML file (default: %(default)s)")
    ap.add_argument("--delay", type=float, help="one-way delay T in seconds (both directions)")
    ap.add_argument("--duration", type=float, help="simulated seconds")
    ap.add_argument("--seed", type=int, help="seed of sensors, channel and random signals")
    ap.add_argument("--controller", help="control law of both sites (default: the scenario's)")
    ap.add_argument("--observer", help="super-twisting | finite-difference")


def overrides_from(args: argparse.Namespace) -> dict[str, object]:
    """The scenario overrides the flags of :func:`add_override_flags` give (unset ones left out)."""
    pairs = {"channel.delay": args.delay, "duration": args.duration, "seed": args.seed,
             "controller": args.controller, "observer.kind": args.observer}
    return {k: v for k, v in pairs.items() if v is not None}
