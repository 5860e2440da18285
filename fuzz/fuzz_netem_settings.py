"""Fuzz target: the delay proxy's run-time settings parser (``netem.service.parse_settings``).

What arrives on ``<prefix>/netem/config`` (a put or a query's payload) must give valid channel
settings or a ``ValueError`` naming the problem (the proxy replies it and keeps its settings).
"""

from __future__ import annotations

import math
import sys

import atheris

with atheris.instrument_imports(include=["teleop_lab.netem", "teleop_lab.shared.blocks.channel"]):
    from teleop_lab.netem.service import parse_settings
    from teleop_lab.shared.blocks.channel import ChannelParams

CURRENT = ChannelParams(delay=0.25, jitter=0.01, loss=0.0, seed=1)


def TestOneInput(data: bytes) -> None:  # noqa: N802 - the name atheris looks for
    for payload in (data, data.decode("utf-8", "replace")):  # Zenoh gives bytes; tools send str
        try:
            p = parse_settings(payload, CURRENT)
        except ValueError as exc:
            assert str(exc), "an error without a message"
            continue
        # Accepted settings are ones a DelayLine can run with.
        assert math.isfinite(p.delay) and p.delay >= 0 and math.isfinite(p.jitter) and p.jitter >= 0, p
        assert 0.0 <= p.loss <= 1.0 and isinstance(p.seed, int) and not isinstance(p.seed, bool), p


if __name__ == "__main__":
    atheris.Setup(sys.argv, TestOneInput)
    atheris.Fuzz()
