"""The random streams of a run, each seeded from the scenario's one ``seed``.

Every draw of a run (sensor noise, the channel's jitter and loss in each direction) comes from its
own stream, so changing one (e.g. a lossier channel) never shifts another's draws; the in-process
loop and the delay proxy derive them here, so a distributed run draws what the experiment draws.
"""

from __future__ import annotations

STREAMS = ("encoder", "force_sensor", "down", "up")  # down: master -> slave; up: slave -> master


def stream_seed(seed: int, stream: str) -> int:
    """The seed of ``stream`` (one of :data:`STREAMS`) in a run seeded with ``seed``."""
    return seed * 7919 + STREAMS.index(stream) + 1
