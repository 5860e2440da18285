"""The communication channel: a delay line with constant delay ``T``, optional jitter and loss.

Only the channel knows ``T``: it is unknown to both controllers (the paper's premise). The same class is the
in-process channel of ``teleop experiment`` (``t`` is simulated time) and the hold queue of the
``netem`` proxy (``t`` is the proxy's monotonic clock), so the two can never disagree on what a
delay means.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, replace
from typing import Generic, TypeVar

from teleop_lab.shared.seeds import stream_seed

Item = TypeVar("Item")

# Release times are compared with a tolerance so that a delay of exactly k samples releases on
# the k-th tick despite float rounding of k * Ts.
_EPS = 1e-9


@dataclass(frozen=True)
class ChannelParams:
    """Settings of one direction of the channel.

    Attributes:
        delay: Constant one-way delay ``T`` in seconds (>= 0).
        jitter: Extra delay drawn uniformly from ``[0, jitter]`` seconds per message (>= 0).
            Order is kept: a message is never released before the one sent ahead of it.
        loss: Probability in ``[0, 1]`` that a message is dropped.
        seed: Seed of the jitter and loss draws.
    """

    delay: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("delay", "jitter"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
                raise ValueError(f"{name} = {value!r}: must be a finite number of seconds")
            if value < 0:
                raise ValueError(f"{name} = {value!r}: must be >= 0 s")
        if not isinstance(self.loss, int | float) or not 0.0 <= self.loss <= 1.0:
            raise ValueError(f"loss = {self.loss!r}: must be a probability in [0, 1]")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"seed = {self.seed!r}: must be an integer")


def direction(params: ChannelParams, stream: str) -> ChannelParams:
    """The settings of one direction (``down``: master -> slave, ``up``: slave -> master): the
    channel's, with that direction's own draws (:func:`shared.seeds.stream_seed`), so that the two
    never drop or jitter in step."""
    return replace(params, seed=stream_seed(params.seed, stream))


def directions(params: ChannelParams, forward: float | None = None, back: float | None = None
               ) -> tuple[ChannelParams, ChannelParams]:
    """Both directions' settings, ``(down, up)``: :func:`direction` of each, ``down`` delayed by
    ``T1 = forward`` and ``up`` by ``T2 = back`` (None: ``params.delay``, the same both ways).

    Raises:
        ValueError: naming ``delay`` for a negative or non-finite ``forward`` or ``back``.
    """
    down, up = direction(params, "down"), direction(params, "up")
    return (down if forward is None else replace(down, delay=forward),
            up if back is None else replace(up, delay=back))


@dataclass
class ChannelCounts:
    """What the delay line has done since it was made."""

    received: int = 0
    released: int = 0
    dropped: int = 0

    @property
    def held(self) -> int:
        return self.received - self.released - self.dropped


class DelayLine(Generic[Item]):
    """A FIFO that releases each item ``T`` (+ jitter) after it was pushed, order kept.

    Its state is the queue of ``(release_time, push_time, item)``; ``push`` and ``pop`` are the
    only methods that change it.
    """

    def __init__(self, params: ChannelParams | None = None) -> None:
        self._params = params or ChannelParams()
        self._rng = random.Random(self._params.seed)
        self._queue: deque[tuple[float, float, Item]] = deque()
        self._last_release = -math.inf
        self.counts = ChannelCounts()

    @property
    def params(self) -> ChannelParams:
        return self._params

    def configure(self, **changes: float | int) -> ChannelParams:
        """Change settings at run time; items already held keep their release times.

        Raises:
            ValueError: naming the setting; nothing is changed then.
        """
        new = replace(self._params, **changes)
        if new.seed != self._params.seed:
            self._rng = random.Random(new.seed)
        self._params = new
        return new

    def push(self, t: float, item: Item) -> bool:
        """Offer ``item`` at time ``t``. Returns False when the loss draw dropped it."""
        p = self._params
        self.counts.received += 1
        if p.loss > 0.0 and self._rng.random() < p.loss:
            self.counts.dropped += 1
            return False
        release = t + p.delay
        if p.jitter > 0.0:
            release += self._rng.uniform(0.0, p.jitter)
        # Order kept: a message never overtakes the one sent before it.
        release = max(release, self._last_release)
        self._last_release = release
        self._queue.append((release, t, item))
        return True

    def next_release(self) -> float | None:
        """Release time of the oldest held item, or None when empty."""
        return self._queue[0][0] if self._queue else None

    def pop(self, t: float) -> list[tuple[float, Item]]:
        """Remove and return ``(push_time, item)`` for every item due at or before ``t``, in order."""
        out: list[tuple[float, Item]] = []
        q = self._queue
        while q and q[0][0] <= t + _EPS:
            _, pushed, item = q.popleft()
            out.append((pushed, item))
        self.counts.released += len(out)
        return out

    def __len__(self) -> int:
        return len(self._queue)
