"""Golden outputs of the in-process loop: every field of every message, for every built-in
scenario with each control law, on short runs.

``python -m tests.harness.golden`` records them into ``tests/data/golden.npz`` (once, before a
refactor of the step); ``tests/test_golden.py`` runs the loop again and compares every field.
"""

from __future__ import annotations

import sys
from pathlib import Path

import msgspec
import numpy as np

from teleop_lab.shared.factory import CONTROLLERS
from teleop_lab.shared.loop import build
from teleop_lab.shared.messages import MasterState, SlaveState, SlaveTruth
from teleop_lab.shared.scenario import ScenarioError, builtin_names, load

PATH = Path(__file__).resolve().parents[1] / "data" / "golden.npz"
DURATION = 0.4  # s: long enough for the slave to leave its start-up hold and every law to act
DELAY = 0.05  # s: the channel's delay in these runs (the scenarios' own T = 2 s would leave the slave idle)


def golden_scenario(name: str, controller: str):  # noqa: ANN201 - a Scenario
    """The scenario a golden run uses: ``name`` with ``controller``, shortened, T = ``DELAY``."""
    return load(name, {"duration": DURATION, "channel.delay": DELAY, "controller": controller})


def cases() -> list[tuple[str, str]]:
    """Every (scenario, controller) pair that builds (some laws need ``slave.K_p = I``)."""
    out = []
    for name in builtin_names():
        for c in CONTROLLERS:
            try:
                build(golden_scenario(name, c))
            except ScenarioError:
                continue
            out.append((name, c))
    return out


def run_messages(name: str, controller: str) -> tuple[list[MasterState], list[SlaveState], list[SlaveTruth]]:
    """The messages of one golden run (and the slave's ground truth), in order."""
    sc = golden_scenario(name, controller)
    loop = build(sc)
    ms, ss, ts = [], [], []
    for k in range(int(round(sc.duration / sc.dt))):
        m, s, truth = loop.step(k * sc.dt)
        ms.append(m)
        ss.append(s)
        ts.append(truth)
    return ms, ss, ts


def fields_of(msgs: list, prefix: str) -> dict[str, np.ndarray]:
    """Per field, every message's values concatenated (``<prefix>.<field>``) and each message's
    count of them (``<prefix>.<field>#n``: a vector may be empty in some ticks, e.g. during a hold)."""
    out = {}
    for f in msgspec.structs.fields(type(msgs[0])):
        parts = [np.atleast_1d(np.asarray(getattr(m, f.name), float)) for m in msgs]
        out[f"{prefix}.{f.name}"] = np.concatenate(parts)
        out[f"{prefix}.{f.name}#n"] = np.array([len(p) for p in parts])
    return out


def arrays(name: str, controller: str) -> dict[str, np.ndarray]:
    ms, ss, ts = run_messages(name, controller)
    return fields_of(ms, "m") | fields_of(ss, "s") | fields_of(ts, "t")


def record(path: Path = PATH) -> None:
    data: dict[str, np.ndarray] = {}
    for name, c in cases():
        for k, v in arrays(name, c).items():
            data[f"{name}|{c}|{k}"] = v
        print(f"{name} {c}", file=sys.stderr)
    np.savez_compressed(path, **data)


if __name__ == "__main__":
    record(Path(sys.argv[1]) if len(sys.argv) > 1 else PATH)
