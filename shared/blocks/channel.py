"""The communication channel: a delay line with delay ``T`` (constant, or a profile ``T(t)``),
optional jitter and loss.

Only the channel knows ``T``: it is unknown to both controllers (the paper's premise). The same class is the
in-process channel of ``teleop experiment`` (``t`` is simulated time) and the hold queue of the
``netem`` proxy (``t`` is the proxy's monotonic clock), so the two can never disagree on what a
delay means.
"""

from __future__ import annotations

import bisect
import math
import random
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Generic, TypeVar

from teleop_lab.shared.seeds import stream_seed

Item = TypeVar("Item")

# Release times are compared with a tolerance so that a delay of exactly k samples releases on
# the k-th tick despite float rounding of k * Ts.
_EPS = 1e-9


@dataclass(frozen=True)
class DelayProfile:
    """A delay that changes in time, ``T(t)`` (s), ``t`` from the start of the profile.

    ``kind = "points"``: through the points ``(times[i], delays[i])``, held before the first and after
    the last, between them linear or (``linear = False``) held from each point to the next (steps; a
    replayed trace of measured one-way delays). ``kind = "sine"``: ``base + amplitude sin(2π f t)``
    about the channel's own delay ``base``.

    Raises:
        ValueError: naming the attribute that is wrong.
    """

    kind: str = "points"
    times: tuple[float, ...] = ()
    delays: tuple[float, ...] = ()
    linear: bool = True
    amplitude: float = 0.0
    frequency_hz: float = 0.0

    def __post_init__(self) -> None:
        if self.kind == "points":
            if not self.times or len(self.times) != len(self.delays):
                raise ValueError(f"profile: {len(self.times)} times and {len(self.delays)} delays: needs one "
                                 "delay per time, at least one")
            # The first wrong value by its index: a trace may hold many thousands.
            for name, values in (("times", self.times), ("delays", self.delays)):
                for i, v in enumerate(values):
                    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                        raise ValueError(f"profile.{name}[{i}] = {v!r}: must be a finite number of seconds >= 0")
            for i in range(1, len(self.times)):
                if self.times[i] <= self.times[i - 1]:
                    raise ValueError(f"profile.times[{i}] = {self.times[i]!r}: must be later than the one before "
                                     f"({self.times[i - 1]!r})")
        elif self.kind == "sine":
            for name in ("amplitude", "frequency_hz"):
                v = getattr(self, name)
                if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                    raise ValueError(f"profile.{name} = {v!r}: must be a finite number >= 0")
        else:
            raise ValueError(f"profile.kind = {self.kind!r}: must be 'points' or 'sine'")

    def at(self, t: float, base: float) -> float:
        """``T(t)``; ``base`` is the channel's delay (the sine's mean). Never below 0."""
        if self.kind == "sine":
            return max(0.0, base + self.amplitude * math.sin(2.0 * math.pi * self.frequency_hz * t))
        times, delays = self.times, self.delays
        if t <= times[0]:
            return delays[0]
        if t >= times[-1]:
            return delays[-1]
        i = bisect.bisect_right(times, t) - 1  # times[i] <= t < times[i + 1]
        if not self.linear:
            return delays[i]
        w = (t - times[i]) / (times[i + 1] - times[i])
        return delays[i] + w * (delays[i + 1] - delays[i])

    def as_dict(self) -> dict:
        """The profile as netem's settings and records carry it (JSON)."""
        if self.kind == "sine":
            return {"kind": "sine", "amplitude": self.amplitude, "frequency_hz": self.frequency_hz}
        return {"kind": "points", "points": [[a, b] for a, b in zip(self.times, self.delays, strict=True)],
                "linear": self.linear}


def profile_from_dict(d: dict) -> DelayProfile:
    """A :class:`DelayProfile` from its JSON form (:meth:`DelayProfile.as_dict`); ValueError naming what is wrong."""
    if not isinstance(d, dict):
        raise ValueError(f"profile = {d!r}: must be an object with a kind")
    known = {"points": {"kind", "points", "linear"}, "sine": {"kind", "amplitude", "frequency_hz"}}
    kind = d.get("kind")
    if kind not in known:
        raise ValueError(f"profile.kind = {kind!r}: must be 'points' or 'sine'")
    if unknown := sorted(set(d) - known[kind]):
        raise ValueError(f"profile.{unknown[0]}: unknown for kind {kind!r} (known: {', '.join(sorted(known[kind]))})")
    if kind == "sine":
        return DelayProfile("sine", amplitude=d.get("amplitude", 0.0), frequency_hz=d.get("frequency_hz", 0.0))
    points = d.get("points")
    if not isinstance(points, list) or not all(isinstance(p, list | tuple) and len(p) == 2 for p in points):
        raise ValueError(f"profile.points = {points!r}: must be a list of [t, delay] pairs (s)")
    linear = d.get("linear", True)
    if not isinstance(linear, bool):
        raise ValueError(f"profile.linear = {linear!r}: must be true or false")
    return DelayProfile("points", tuple(p[0] for p in points), tuple(p[1] for p in points), linear)


def read_trace(path: str | Path) -> DelayProfile:
    """A trace of measured one-way delays, replayed: a CSV file of ``t, delay`` rows (s; ``#`` comments
    and a header row are skipped), each delay held until the next row's time.

    Raises:
        ValueError: naming the file and the line that is wrong (or that it cannot be read).
    """
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"trace {path}: cannot read ({exc})") from None
    times, delays, first = [], [], True
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        cells = [c.strip() for c in line.split(",")]
        try:
            t, T = (float(c) for c in cells)
        except ValueError:
            if first:  # a header row
                first = False
                continue
            raise ValueError(f"trace {path}, line {n}: {line!r}: must be two numbers, t and delay (s)") from None
        first = False
        times.append(t)
        delays.append(T)
    try:
        return DelayProfile("points", tuple(times), tuple(delays), linear=False)
    except ValueError as exc:
        raise ValueError(f"trace {path}: {exc}") from None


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

    def __init__(self, params: ChannelParams | None = None, profile: DelayProfile | None = None,
                 t0: float = 0.0) -> None:
        self._params = params or ChannelParams()
        #: ``T(t − t0)`` instead of ``params.delay`` (None: the constant delay).
        self._profile, self._t0 = profile, t0
        self._rng = random.Random(self._params.seed)
        self._queue: deque[tuple[float, float, Item]] = deque()
        self._last_release = -math.inf
        self.counts = ChannelCounts()

    @property
    def params(self) -> ChannelParams:
        return self._params

    @property
    def profile(self) -> DelayProfile | None:
        return self._profile

    def set_profile(self, profile: DelayProfile | None, t0: float) -> None:
        """Delay what is pushed from now on by ``profile`` (its time from ``t0``), or by the constant
        delay (None); items already held keep their release times."""
        self._profile, self._t0 = profile, t0

    def delay_at(self, t: float) -> float:
        """The delay an item pushed at ``t`` gets, before jitter."""
        p = self._params
        return p.delay if self._profile is None else self._profile.at(t - self._t0, p.delay)

    def due_at_once(self, t: float) -> bool:
        """Whether an item pushed at ``t`` can be due at ``t`` already (a delay of 0, to the tolerance
        :meth:`pop` compares with): a lockstep step must then deliver it within the same step."""
        return self.delay_at(t) <= _EPS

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
        release = t + self.delay_at(t)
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
