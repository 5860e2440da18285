"""What an in-process run leaves behind, shared by the experiment, the sweep and the records.

A :class:`Result` is one run's scenario, series (:mod:`shared.analysis.series`), metrics and,
when kept, every message as the services encode them. :func:`jsonable` is the one rounding every
``metrics.json`` of the project goes through, so files written by different commands compare equal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleop_lab.shared.scenario import Scenario


class SimulationError(RuntimeError):
    """A non-finite value appeared: names the signal, the step and the time.

    Attributes:
        result: The run up to the chunk that held the value (``error`` set), for a caller that
            reports a diverged run rather than stopping (``teleop sweep``).
    """

    def __init__(self, message: str, result: Result | None = None) -> None:
        super().__init__(message)
        self.result = result


@dataclass
class Result:
    """One run of a scenario.

    Attributes:
        scenario: What ran.
        series: Named arrays, one row per tick (:class:`shared.analysis.series.Recorder`).
        metrics: What ``metrics.json`` holds.
        messages: Every tick's (master, slave, slave truth) messages as the services encode them (``keep_messages``),
            for a record with every field of every message; None: a record rebuilds them from the series.
        error: Why the run stopped early (a non-finite value); empty for a run that reached its end.
    """

    scenario: Scenario
    series: dict[str, np.ndarray]
    metrics: dict[str, object]
    messages: list[tuple[bytes, bytes, bytes]] | None = None
    error: str = ""


def jsonable(x: object) -> object:
    """``x`` with numpy scalars as Python ones, floats to 9 decimals and non-finite floats as None."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, float):
        return None if not np.isfinite(x) else round(x, 9)
    if isinstance(x, np.floating | np.integer | np.bool_):
        return jsonable(x.item())
    return x
