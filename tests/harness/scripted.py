"""Crafted master messages (stale, duplicate, a jump, a clock far off) for the slave service: a
thread publishing them where the slave reads its master in real time (:class:`ScriptedMaster`), or
handed to a lockstep slave step by step, the test playing the proxy (:class:`ScriptedProxy`)."""

from __future__ import annotations

import threading
import time

import numpy as np
import zenoh

from teleop_lab.shared.codec import encode, peek_header
from teleop_lab.shared.messages import MasterState
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.lockstep import Inbox, Step, encode_step, step_publisher
from teleop_lab.shared.transport.publish import declare_control_publisher
from tests.harness.net import wait_for


class ScriptedMaster:
    """A thread that plays the master: ``MasterState`` at ``rate_hz`` on ``key`` holding ``q``.

    Messages number up from above a real master's first ``seq`` of now; ``t_offset`` shifts every
    ``t_send`` (a master whose clock is off).
    """

    def __init__(self, session: zenoh.Session, key: str, q: np.ndarray, rate_hz: float = 250.0) -> None:
        self.q, self.m = np.asarray(q, float), 2
        self.pub = declare_control_publisher(session, key, block=True)
        self.period = 1.0 / rate_hz
        self.seq = int(time.time() * 1000) + 10_000  # above a real master's first_seq of now
        self.t_offset = 0.0
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scripted master", daemon=True)

    def message(self, seq: int, q: np.ndarray, t_offset: float) -> bytes:
        return master_message(seq, time.time() + t_offset, q, self.m)

    def start(self) -> ScriptedMaster:
        self._thread.start()
        return self

    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            self.seq += 1
            self.pub.put(self.message(self.seq, self.q, self.t_offset))
            self.sent += 1
            nxt += self.period
            # Sleep, never spin: a spinning thread delays every Zenoh callback of the process (rtloop.py).
            self._stop.wait(max(0.0, nxt - time.monotonic()))
            if time.monotonic() - nxt > 0.5:
                nxt = time.monotonic()  # stalled (loaded machine): re-anchor rather than burst

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.pub.undeclare()


def master_message(seq: int, t_send: float, q: np.ndarray, m: int = 2) -> bytes:
    """A ``MasterState`` at rest at ``q`` (no force, nothing echoed), encoded as a master would."""
    z, zn = [0.0] * m, [0.0] * len(q)
    return encode(MasterState(seq=seq, t_send=t_send, q=list(q), dq=zn, ddq=zn, tau_h=zn, tau_f=zn, f_h=z,
                              f_e_echo=z))


class ScriptedProxy:
    """The test plays the lockstep proxy for one site: it hands step ``k`` with crafted inputs and
    waits for the site's state ``k``. Nothing depends on the host's speed: the site steps only when
    told, at ``t = k·dt``, on exactly the inputs given.

    Args:
        session: The test's session (a client of the stack's router).
        keys: The stack's keys.
        site: ``slave`` (or ``master``).
        dt: The site's period.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, site: str, dt: float) -> None:
        self.dt, self.site = dt, site
        self._pub = step_publisher(session, keys.step(site))
        self._states = Inbox(session, keys.slave_state if site == "slave" else keys.master_state)
        assert wait_for(lambda: self._pub.matching_status, 30.0), f"the {site} does not listen for steps"

    def step(self, k: int, inputs: list[bytes], timeout: float = 60.0) -> bytes:
        """Hand step ``k``; returns the site's state ``k`` (resent after 1 s of silence, as the proxy)."""
        payload, end = encode_step(Step(k=k, dt=self.dt, inputs=inputs)), time.monotonic() + timeout
        self._pub.put(payload)
        while time.monotonic() < end:
            got = self._states.get(1.0)
            if got is None:
                self._pub.put(payload)  # lost on the way (the first puts after matching can be)
            elif peek_header(got).seq == k:
                return got
        raise AssertionError(f"the {self.site} did not answer step {k} in {timeout:.0f} s")

    def close(self) -> None:
        self._states.undeclare()
        self._pub.undeclare()
