"""Declaring the control streams with the right QoS, and subscribers that only enqueue.

Control publishers drop rather than block (``CongestionControl.DROP``: a stale sample is worth
less than a late tick), go first (``Priority.REAL_TIME``) and are not batched (``express``: batching
holds small 1 kHz messages back). Subscribers never touch controller state: a Zenoh callback runs on
its own thread, so it only stores the payload; the control tick reads it with ``take``/``drain``.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

import msgspec
import zenoh


def declare_control_publisher(session: zenoh.Session, key: str, *, block: bool = False) -> zenoh.Publisher:
    """Publisher for a 1 kHz control stream (DROP, REAL_TIME, express).

    Args:
        session: An open session.
        key: Key expression to publish on.
        block: Use ``CongestionControl.BLOCK`` instead of DROP: for the proxy, whose contract is to
            drop nothing it was not told to, and whose release thread may wait where a control tick
            may not. (A release after a stall is a burst that can overflow Zenoh's small real-time
            queue, and DROP then loses messages silently: seen in testing.)
    """
    cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
    return session.declare_publisher(
        key,
        congestion_control=cc,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )


class LatestValue:
    """Keeps only the newest payload of ``key`` (a ``RingChannel(1)``: no Python callback at all).

    Read it from the control tick with :meth:`take`, which never blocks.
    """

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(1))

    def take(self) -> bytes | None:
        """The newest payload received since the last call, or None."""
        sample = self._sub.try_recv()
        return None if sample is None else sample.payload.to_bytes()

    def undeclare(self) -> None:
        self._sub.undeclare()


class TickQueue:
    """Every payload of a 1 kHz stream, for a tick to take: Zenoh keeps them in a ``RingChannel``
    (a Rust queue; no Python runs per message), and :meth:`drain` empties it.

    A minimal 1 kHz service took 11–13 % of a core so, 18 % with a Python callback subscriber. The
    arrival time of what a drain returns is the drain's own (the tick that reads it: at most one
    period after the message came). Beyond ``capacity`` held payloads Zenoh drops the oldest; a site
    sees that as a gap in ``seq``.
    """

    def __init__(self, session: zenoh.Session, key: str, capacity: int = 4096,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self._clock = clock

    def drain(self) -> list[tuple[float, bytes]]:
        """Remove and return every held ``(arrival_time, payload)``, oldest first."""
        out: list[tuple[float, bytes]] = []
        sample = self._sub.try_recv()
        if sample is None:
            return out
        t = self._clock()
        while sample is not None:
            out.append((t, sample.payload.to_bytes()))
            sample = self._sub.try_recv()
        return out

    def undeclare(self) -> None:
        self._sub.undeclare()


class PayloadQueue:
    """Keeps every payload of ``key`` (up to ``maxlen``, oldest dropped) with its arrival time.

    For streams where each message counts (commands, evaluation logs). The callback only appends to a
    deque, which is thread-safe for one appender and one popper.

    Args:
        session: An open session.
        key: Key expression to subscribe to.
        maxlen: Bound on the backlog; beyond it the oldest are dropped and counted in ``overflow``.
        clock: Arrival clock, called in the callback (e.g. ``time.time``); None: no timestamp (0.0).
    """

    def __init__(self, session: zenoh.Session, key: str, maxlen: int = 4096,
                 clock: Callable[[], float] | None = None) -> None:
        self._q: deque[tuple[float, bytes]] = deque(maxlen=maxlen)
        self._clock = clock
        self._lock = threading.Lock()  # only guards the overflow counter
        self.overflow = 0
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        t = self._clock() if self._clock is not None else 0.0
        if len(self._q) == self._q.maxlen:
            with self._lock:
                self.overflow += 1
        self._q.append((t, sample.payload.to_bytes()))

    def take_overflow(self) -> int:
        """How many payloads the backlog bound dropped since the last call."""
        if not self.overflow:  # the usual case, without the lock: a count raised meanwhile is taken next call
            return 0
        with self._lock:
            lost, self.overflow = self.overflow, 0
        return lost

    def drain(self) -> list[tuple[float, bytes]]:
        """Remove and return every queued ``(arrival_time, payload)``, oldest first."""
        out = []
        q = self._q
        while q:
            out.append(q.popleft())
        return out

    def __len__(self) -> int:
        return len(self._q)

    def undeclare(self) -> None:
        self._sub.undeclare()


def stats_publisher(session: zenoh.Session, key: str) -> Callable[[msgspec.Struct], None]:
    """A function publishing a stats Struct (e.g. ``LoopStats``) as JSON on ``key``.

    JSON rather than msgpack: statistics are for people and generic tools (``z_sub``), once a second.
    Pass it as ``RtLoop.run(..., on_stats=stats_publisher(session, keys.stats("master")))``.
    """
    pub = session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON)
    encode_json = msgspec.json.Encoder().encode

    def publish(stats: msgspec.Struct) -> None:
        pub.put(encode_json(stats))

    return publish
