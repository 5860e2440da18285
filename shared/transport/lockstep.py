"""The lockstep clock: a distributed run that computes exactly what the in-process loop computes.

With ``--clock lockstep`` no participant waits on a wall-clock deadline. The proxy owns time: it
tells each site that step ``k`` is due and hands it, in the same message, the payloads its delay
line releases for that site at ``t = k * dt``; the site steps once at that ``t`` and publishes its
state as usual; the proxy waits for both states of ``k`` before step ``k + 1``. The order within a
step is the in-process loop's (:meth:`shared.loop.Teleop.step`): the master acts on what reached
it, then the slave on what reached it, so with ``T = 0`` the slave gets this step's master message.
When the delay is positive nothing a site sends at ``k`` can be due at ``k``, so both sites step at
once (one round trip per step instead of two).

Keys (docs/transport.md): ``<prefix>/clock/<site>`` carries :class:`Step` (proxy → site);
``<prefix>/clock/<site>/last`` is each site's queryable of the last step it did, so that a
restarted proxy continues after it. A participant that hears nothing for ``timeout_s`` of wall
time says whom it is waiting for and keeps waiting (a restarted service resumes the run).
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable

import msgspec
import zenoh

from teleop_lab.shared.codec import DecodeError, peek_header
from teleop_lab.shared.transport.publish import declare_control_publisher

log = logging.getLogger("teleop.lockstep")

CLOCKS = ("realtime", "lockstep")
#: Wall-clock seconds without progress before a participant says whom it waits for.
TIMEOUT_S = 10.0
#: Wall-clock seconds after which the proxy sends a step again (a message lost on the way, or a
#: site that restarted and never got it); a site answers a repeated step with the state it sent.
RESEND_S = 1.0


def add_clock_argument(ap: argparse.ArgumentParser, help: str | None = None) -> None:
    """``--clock realtime|lockstep`` (default: ``TELEOP_CLOCK``, else ``realtime``); ``help``: what it means there."""
    ap.add_argument("--clock", choices=CLOCKS, default=None,
                    help=help or "realtime: tick at the scenario's dt on this host's clock; lockstep: step only when "
                                 "the proxy (netem --clock lockstep) says a step is due (default: env TELEOP_CLOCK, "
                                 "else realtime)")


def clock_from(args: argparse.Namespace) -> str:
    """The clock of ``--clock`` or ``TELEOP_CLOCK``. Raises ValueError naming a bad value."""
    clock = args.clock or os.environ.get("TELEOP_CLOCK") or "realtime"
    if clock not in CLOCKS:
        raise ValueError(f"TELEOP_CLOCK={clock!r}: must be one of {', '.join(CLOCKS)}")
    return clock


class Step(msgspec.Struct, array_like=True):
    """Step ``k`` is due (proxy → site).

    Attributes:
        k: The step: the site steps at ``t = k * dt`` and numbers its message ``seq = k``.
        dt: The proxy's period; a site whose scenario has another refuses to run.
        inputs: The payloads released for this site at ``t``, in order (the other site's states).
    """

    k: int
    dt: float
    inputs: list[bytes]


_encode = msgspec.msgpack.Encoder().encode
_decode = msgspec.msgpack.Decoder(Step).decode


def encode_step(step: Step) -> bytes:
    return _encode(step)


def decode_step(payload: bytes) -> Step:
    """Raises ``msgspec.DecodeError`` (a ``ValueError``) for a payload that is not a Step."""
    return _decode(payload)


class SeqStream:
    """A site's messages by ``seq``, as an observer of a lockstep run receives them (a Zenoh callback).

    A site answers a repeated step with the message it already sent: such repeats are counted. A
    message for a step that differs from the one seen first is recorded in ``conflicts`` and kept in
    its place: it happens only when a site died right after publishing a step that reached this
    observer but not the proxy, which then hands that step again to the restarted site, whose
    answer is the one the run goes on from.
    """

    def __init__(self) -> None:
        self.by_seq: dict[int, bytes] = {}
        self.repeats = 0
        self.undecodable = 0
        self.conflicts: list[int] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        self.add(sample.payload.to_bytes())

    def add(self, payload: bytes) -> None:
        """One message, however it came (a Zenoh sample's payload, a probe's line)."""
        try:
            seq = peek_header(payload).seq
        except DecodeError:
            self.undecodable += 1
            return
        first = self.by_seq.setdefault(seq, payload)
        if first is not payload:
            self.repeats += 1
            if first != payload:
                self.conflicts.append(seq)
                self.by_seq[seq] = payload

    def messages(self) -> list[bytes]:
        """In ``seq`` order."""
        return [self.by_seq[k] for k in sorted(self.by_seq)]

    def __len__(self) -> int:
        return len(self.by_seq)


class Inbox:
    """Every payload of ``key``, waited for with a timeout (a Python callback into a deque).

    Lockstep participants block here between steps: ``get`` waits on a condition, never spins.
    """

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self._q: deque[bytes] = deque()
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self._cond:
            self._q.append(payload)
            self._cond.notify()

    def get(self, timeout: float) -> bytes | None:
        """The oldest payload not yet taken, waiting up to ``timeout`` s; None if none came."""
        with self._cond:
            if not self._q:
                self._cond.wait(timeout)
            return self._q.popleft() if self._q else None

    def undeclare(self) -> None:
        self._sub.undeclare()


class SiteClock:
    """A site's side of the lockstep clock: wait for a step, run it, publish, answer repeats.

    Args:
        session: The site's open session.
        step_key: Where its steps arrive (``Keys.step(site)``).
        last_key: Its queryable of the last step done (``Keys.last_step(site)``).
        dt: The site's period (its scenario's); a step with another is refused (``ValueError``).
        name: The site, for messages.
        timeout_s: Wall-clock seconds without a step before it says it is waiting for the proxy.
    """

    def __init__(self, session: zenoh.Session, step_key: str, last_key: str, dt: float, name: str,
                 timeout_s: float = TIMEOUT_S) -> None:
        self.dt, self.name, self.timeout_s = dt, name, timeout_s
        self.last_k = -1
        self.repeats = 0  # steps received again (resends), answered with the state already sent
        self.stale = 0  # steps older than the last one done, ignored
        self.undecodable = 0
        self._last_out: bytes | None = None
        self._inbox = Inbox(session, step_key)
        self._queryable = session.declare_queryable(last_key, self._on_query)
        self._last_key = last_key

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            query.reply(self._last_key, str(self.last_k))

    def run(self, step: Callable[[float, int, list[bytes]], bytes], publish: Callable[[bytes], None],
            stop: threading.Event, on_idle: Callable[[], None] | None = None) -> None:
        """Until ``stop``: for each new step, ``publish(step(t, k, inputs))``.

        ``on_idle`` is called about once a second while no step comes (stats); a participant silent for
        ``timeout_s`` is named in the log, once per ``timeout_s``.
        """
        waited, last_idle = 0.0, time.monotonic()
        while not stop.is_set():
            payload = self._inbox.get(0.2)
            if payload is None:
                # Only while no step comes: a stepping site's stats go out with its steps' windows.
                now = time.monotonic()
                if on_idle is not None and now - last_idle >= 1.0:
                    on_idle()
                    last_idle = now
                waited += 0.2
                if waited >= self.timeout_s:
                    log.warning("%s: no step from the proxy (netem --clock lockstep) for %.0f s after step %d: "
                                "waiting", self.name, waited, self.last_k)
                    waited = 0.0
                continue
            waited = 0.0
            try:
                s = decode_step(payload)
            except ValueError as exc:
                self.undecodable += 1
                log.warning("%s: undecodable step dropped: %s", self.name, exc)
                continue
            if s.dt != self.dt:
                raise ValueError(f"the proxy steps at dt = {s.dt!r} s, this {self.name}'s scenario has "
                                 f"dt = {self.dt!r} s: give netem --dt {self.dt!r}")
            if s.k == self.last_k and self._last_out is not None:
                self.repeats += 1
                publish(self._last_out)
                continue
            if s.k < self.last_k:
                self.stale += 1
                continue
            out = step(s.k * self.dt, s.k, s.inputs)
            self.last_k, self._last_out = s.k, out
            publish(out)

    def close(self) -> None:
        self._queryable.undeclare()
        self._inbox.undeclare()


def step_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """The proxy's publisher of steps: BLOCK, since a lost step would only cost a resend's wait."""
    return declare_control_publisher(session, key, block=True)
