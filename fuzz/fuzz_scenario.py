"""Fuzz target: scenario files (``shared.scenario.load``: TOML, ``base =``, the CLI's overrides).

Whatever a user's file holds must give a :class:`Scenario` or one :class:`ScenarioError` (a
``ValueError`` with a one-line message naming the field), never another exception or a hang.
The input is the file's bytes; its length picks one of the override sets the command-line flags
produce (``--delay``, ``--duration``, ``--seed``, ``--controller``, ``--observer``), so a file and
flags that disagree are fuzzed too.
"""

from __future__ import annotations

import os
import sys
import tempfile

import atheris

with atheris.instrument_imports(include=["teleop_lab.shared.scenario"]):
    from teleop_lab.shared.scenario import Scenario, ScenarioError, load

# What shared.scenario_flags.overrides_from can give, valid and not.
OVERRIDES = [{}, {"channel.delay": 0.1}, {"observer.kind": "finite-difference"},
             {"duration": 1.0, "seed": 3, "controller": "pd"}, {"channel.delay": -1.0, "observer.kind": "nope"}]
_DIR = tempfile.mkdtemp(prefix="fuzz-scenario-")
_PATH = os.path.join(_DIR, "fuzzed.toml")  # .toml: load reads it as a file, never as a built-in name


def TestOneInput(data: bytes) -> None:  # noqa: N802 - the name atheris looks for
    with open(_PATH, "wb") as f:
        f.write(data)
    try:
        scenario = load(_PATH, OVERRIDES[len(data) % len(OVERRIDES)])
    except ScenarioError as exc:
        text = str(exc)
        assert text and "\n" not in text, repr(text)  # one line, for the CLI's "error: ..."
    else:
        assert isinstance(scenario, Scenario)


if __name__ == "__main__":
    atheris.Setup(sys.argv, TestOneInput)
    atheris.Fuzz()
