"""A scripted master: a thread publishing crafted ``MasterState`` messages (stale, duplicate, a
jump, a clock far off) where the slave reads its master, in real time."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import zenoh

from teleop_lab.shared.codec import encode
from teleop_lab.shared.messages import MasterState
from teleop_lab.shared.transport.publish import declare_control_publisher
from tests.harness.net import wait_for


@dataclass
class Injection:
    """One crafted message: ``seq_offset`` relative to the last regular seq, ``dq`` added to ``q``."""

    seq_offset: int
    dq: float
    t_offset: float = 0.0


class ScriptedMaster:
    """A thread that plays the master: ``MasterState`` at ``rate_hz`` on ``key`` holding ``q``.

    Regular messages number up from ``seq0``; :meth:`inject` puts a crafted one between two regular
    ones on the same publisher, so Zenoh's per-publisher ordering keeps the script's order.
    ``t_offset`` shifts every ``t_send`` (a master whose clock is off).
    """

    def __init__(self, session: zenoh.Session, key: str, q: np.ndarray, rate_hz: float = 250.0) -> None:
        self.q, self.m = np.asarray(q, float), 2
        self.pub = declare_control_publisher(session, key, block=True)
        self.period = 1.0 / rate_hz
        self.seq = int(time.time() * 1000) + 10_000  # above a real master's first_seq of now
        self.t_offset = 0.0
        self.sent = 0
        self._pending: list[Injection] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scripted master", daemon=True)

    def message(self, seq: int, q: np.ndarray, t_offset: float) -> bytes:
        z = [0.0] * self.m
        return encode(MasterState(seq=seq, t_send=time.time() + t_offset, q=list(q), dq=[0.0] * len(q),
                                  ddq=[0.0] * len(q), tau_h=[0.0] * len(q), tau_f=[0.0] * len(q), f_h=z,
                                  f_e_echo=z))

    def inject(self, *items: Injection) -> None:
        with self._lock:
            self._pending.extend(items)

    def start(self) -> ScriptedMaster:
        self._thread.start()
        return self

    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                pending, self._pending = self._pending, []
            for inj in pending:
                self.pub.put(self.message(self.seq + inj.seq_offset, self.q + inj.dq, self.t_offset + inj.t_offset))
            self.seq += 1
            self.pub.put(self.message(self.seq, self.q, self.t_offset))
            self.sent += 1
            nxt += self.period
            # Sleep, never spin: a spinning thread delays every Zenoh callback of the process (rtloop.py).
            self._stop.wait(max(0.0, nxt - time.monotonic()))
            if time.monotonic() - nxt > 0.5:
                nxt = time.monotonic()  # stalled (loaded machine): re-anchor rather than burst

    def wait_sent(self, n: int, timeout: float = 20.0) -> bool:
        target = self.sent + n
        return wait_for(lambda: self.sent >= target, timeout)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.pub.undeclare()
