"""The proxy as the owner of the lockstep clock (``teleop netem --clock lockstep``).

The protocol is :mod:`shared.transport.lockstep`'s. Per step ``k`` at ``t = k * dt``: what the
slave→master line releases at ``t`` goes to the master with the step; the master's state of ``k``
enters the master→slave line at ``t``; what that line releases at ``t`` goes to the slave with the
step; the slave's state of ``k`` enters the slave→master line at ``t``. This is the in-process
loop's order (:meth:`shared.loop.Teleop.step`) with the same :class:`DelayLine` and the same
seeded draws, so both compute the same run. While the delay is positive nothing sent at ``k`` is
due at ``k``, and both sites get their step at once.

Released payloads are also published on the link keys, as in real time, for whoever watches them
(the web page, ``teleop record``); the sites themselves take their inputs from the step only.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import asdict

import zenoh

from teleop_lab.shared.blocks.channel import ChannelParams, DelayLine, DelayProfile
from teleop_lab.shared.codec import DecodeError, peek_header
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.lockstep import RESEND_S, TIMEOUT_S, Inbox, Step, encode_step, step_publisher
from teleop_lab.shared.transport.publish import declare_control_publisher
from teleop_lab.shared.transport.rtloop import ms_summary

log = logging.getLogger("teleop.netem")
SITES = ("master", "slave")
#: A paced run more than this behind its schedule (a participant was waited for, the host was slow)
#: starts a new schedule rather than running the owed steps in a burst a person would see as a jump.
PACE_SLACK_S = 0.1


def check_pace(pace: float) -> float:
    """``pace`` as a float if it is a number >= 0 (0: unpaced); ValueError naming it otherwise."""
    if isinstance(pace, bool) or not isinstance(pace, int | float) or not (math.isfinite(pace) and pace >= 0):
        raise ValueError(f"pace = {pace!r}: must be a number >= 0 (simulated s per wall s; 0: as fast as possible)")
    return float(pace)


class LockstepDirection:
    """One direction's delay line on simulated time; settings change between steps only."""

    def __init__(self, session: zenoh.Session, dst: str, params: ChannelParams,
                 profile: DelayProfile | None = None) -> None:
        # A profile given at start runs on the run's own time, from step 0 (as the experiment's).
        self.line: DelayLine[bytes] = DelayLine(params, profile, 0.0)
        self._pending: ChannelParams | None = None
        self._pending_profile: tuple[DelayProfile | None] | None = None
        self._lock = threading.Lock()  # pending settings and the stats samples (the stats thread reads)
        self._holds: list[float] = []
        self._pub = declare_control_publisher(session, dst, block=True)

    def configure(self, params: ChannelParams) -> None:
        with self._lock:
            self._pending = params  # applied at the next step: a step sees one set of settings

    def set_profile(self, profile: DelayProfile | None) -> None:
        with self._lock:
            self._pending_profile = (profile,)  # from the next step on, its time counted from that step

    def begin_step(self, t: float) -> None:
        with self._lock:
            if self._pending is not None:
                self.line.configure(**asdict(self._pending))
                self._pending = None
            if self._pending_profile is not None:
                self.line.set_profile(self._pending_profile[0], t)
                self._pending_profile = None

    def push(self, t: float, payload: bytes) -> None:
        self.line.push(t, payload)

    def release(self, t: float) -> list[bytes]:
        """Pop what is due at ``t``, publish it on the link key (for observers) and return it."""
        due = self.line.pop(t)
        for _, payload in due:
            self._pub.put(payload)
        with self._lock:
            self._holds += [t - pushed for pushed, _ in due]
        return [payload for _, payload in due]

    def stats(self) -> dict:
        """As the real-time proxy's, with holds and ages in simulated time (they are the same)."""
        with self._lock:
            holds, self._holds = self._holds, []
            c = self.line.counts
            counts = {"received": c.received, "released": c.released, "dropped": c.dropped, "held": c.held}
        return {**counts, "undecodable": 0, "window_released": len(holds), "hold_ms": ms_summary(holds),
                "age_ms": ms_summary(holds), "wake_late_ms": ms_summary([]), "release_ms": ms_summary([])}

    def stop(self) -> None:
        pass


class ProxyClock:
    """Steps the run: announces each step, hands over what the lines release, waits for the states.

    Args:
        session: The proxy's session.
        keys: The deployment's keys.
        down, up: The master→slave and slave→master directions.
        dt: The step's period (the scenarios' ``dt``; a site with another refuses to run).
        steps: Stop stepping after this many (None: until stopped); the proxy stays up.
        timeout_s: Wall-clock seconds without a state before it says whom it waits for.
        wait_for: Other participants (liveliness names, e.g. ``record``, ``demo``) that must be up
            before the first step, so that they miss none.
        pace: Simulated seconds per wall-clock second at most (1: real time, for a person driving the
            run from the web page); 0: as fast as the participants answer. Pacing only delays the
            start of a step, so it never changes what a step computes.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, down: LockstepDirection, up: LockstepDirection,
                 dt: float, steps: int | None = None, timeout_s: float = TIMEOUT_S,
                 wait_for: tuple[str, ...] = (), pace: float = 0.0) -> None:
        self.session, self.keys, self.down, self.up = session, keys, down, up
        self.wait_for = set(SITES) | set(wait_for)
        self.dt, self.steps, self.timeout_s = dt, steps, timeout_s
        self.k = 0  # the step under way (or the next one)
        self.waiting_for: str | None = None
        self.resends = 0
        self.repeats = 0  # a site's answer to a repeated step: not forwarded again
        self.other = 0  # forwarded payloads that were not the awaited state (another seq, another sender)
        self.undecodable = 0
        self._last: dict[str, bytes | None] = dict.fromkeys(SITES)
        self._stepped = time.monotonic()  # when the last step completed (wall clock)
        self._pace_lock = threading.Lock()
        self._pace = check_pace(pace)
        self._anchor: tuple[float, int] | None = None  # (wall clock, step) the paced schedule starts from
        self._window = (time.monotonic(), 0)  # (wall clock, step) of the last status: the window's factor
        self.done = threading.Event()
        self._inbox = {"master": Inbox(session, keys.master_state), "slave": Inbox(session, keys.slave_state)}
        self._pub = {s: step_publisher(session, keys.step(s)) for s in SITES}

    @property
    def pace(self) -> float:
        return self._pace

    def set_pace(self, pace: float) -> None:
        """Change the pace from the next step on (a new schedule starts there); ValueError names a bad one."""
        with self._pace_lock:
            self._pace, self._anchor = check_pace(pace), None

    def _wait_pace(self, k: int, stop: threading.Event) -> None:
        """Hold step ``k`` until its time on the paced schedule (nothing when the pace is 0)."""
        with self._pace_lock:
            pace = self._pace
            if pace <= 0.0:
                return
            now = time.monotonic()
            if self._anchor is None:
                self._anchor = (now, k)
            wall0, k0 = self._anchor
            due = wall0 + (k - k0) * self.dt / pace
            if now - due > PACE_SLACK_S:
                self._anchor, due = (now, k), now
        if due > now:
            stop.wait(due - now)

    def status(self) -> dict:
        """The clock's state for the stats; ``realtime_factor``: simulated over wall time since the last call."""
        now, k = time.monotonic(), self.k
        wall0, k0 = self._window
        self._window = (now, k)
        factor = (k - k0) * self.dt / (now - wall0) if now > wall0 else 0.0
        return {"kind": "lockstep", "dt": self.dt, "step": self.k, "steps": self.steps,
                "pace": self._pace, "realtime_factor": round(factor, 3),
                "waiting_for": self.waiting_for, "waiting_s": round(time.monotonic() - self._stepped, 3),
                "resends": self.resends, "repeats": self.repeats, "other": self.other,
                "undecodable": self.undecodable, "done": self.done.is_set()}

    def run(self, stop: threading.Event) -> None:
        first = self._ready(stop)
        if first is None:
            return
        self.k = k = first
        log.info("lockstep: stepping from step %d at dt = %g s%s", k, self.dt,
                 f" to step {self.steps}" if self.steps is not None else "")
        while not stop.is_set() and (self.steps is None or k < self.steps):
            self._wait_pace(k, stop)
            if stop.is_set():
                return
            t = k * self.dt
            self.down.begin_step(t)
            self.up.begin_step(t)
            m_step = self._send("master", k, self.up.release(t))
            # A positive delay: nothing the master sends at k is due at k, so the slave need not wait.
            parallel = not self.down.line.due_at_once(t)
            s_step = self._send("slave", k, self.down.release(t)) if parallel else None
            if (m := self._await("master", k, m_step, stop)) is None:
                return
            for payload in m:
                self.down.push(t, payload)
            if s_step is None:
                s_step = self._send("slave", k, self.down.release(t))
            if (s := self._await("slave", k, s_step, stop)) is None:
                return
            for payload in s:
                self.up.push(t, payload)
            self.k = k = k + 1
            self._stepped = time.monotonic()
        if not stop.is_set():
            self.done.set()
            log.info("lockstep: %d steps done (%.3f s simulated)", k, k * self.dt)

    def _send(self, site: str, k: int, inputs: list[bytes]) -> bytes:
        payload = encode_step(Step(k, self.dt, inputs))
        self._pub[site].put(payload)
        return payload

    def _await(self, site: str, k: int, step: bytes, stop: threading.Event) -> list[bytes] | None:
        """What entered ``site``'s state key up to its state ``seq = k``, in arrival order; None if stopped.

        The step is sent again while that state does not come. Anything else published there (a
        scripted or rogue sender, garbage) is forwarded with it, as the real-time proxy forwards
        everything; only a repeat of the site's last state (its answer to a repeated step) is not.
        """
        self.waiting_for = site
        taken: list[bytes] = []
        inbox, start = self._inbox[site], time.monotonic()
        last_send = warned = start
        while not stop.is_set():
            payload = inbox.get(0.1)
            now = time.monotonic()
            if payload is None:
                if now - last_send >= RESEND_S:
                    self._pub[site].put(step)
                    self.resends += 1
                    last_send = now
                if now - warned >= self.timeout_s:
                    log.warning("lockstep: step %d has waited %.0f s for the %s's state (alive: %s)", k,
                                now - start, site, ", ".join(sorted(self._alive())) or "none")
                    warned = now
                continue
            if payload == self._last[site]:
                self.repeats += 1
                continue
            taken.append(payload)
            try:
                seq = peek_header(payload).seq
            except DecodeError:
                self.undecodable += 1
                continue
            if seq == k:
                self.waiting_for, self._last[site] = None, payload
                return taken
            self.other += 1
        return None

    def _alive(self) -> set[str]:
        replies = self.session.liveliness().get(self.keys.all_alive, timeout=1.0)
        return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}

    def _ready(self, stop: threading.Event) -> int | None:
        """Wait until both sites answer their ``last_step`` queryable (declared after their step
        subscriber: then a step reaches them) and the ``wait_for`` participants have declared their
        liveliness tokens; returns the first step (0 for a new run, after the last step both sites
        answered for a restarted proxy), or None if stopped.

        A queryable, not the sites' tokens: a proxy joining two sites' routers as a peer sees each
        site's queryables, but a liveliness query of it is answered by one router only."""
        start = warned = time.monotonic()
        others = self.wait_for - set(SITES)
        while not stop.is_set():
            last: dict[str, int] = {}
            for site in SITES:
                for r in self.session.get(self.keys.last_step(site), timeout=1.0):
                    if r.ok is not None:
                        last[site] = max(last.get(site, -1), int(r.ok.payload.to_string()))
            missing = (set(SITES) - set(last)) | (others - self._alive() if others else set())
            if not missing:
                # After the last step both sites answered: a proxy that died between handing a step to
                # one site and to the other must hand it again, and the site that answered it already
                # repeats its answer (SiteClock); starting after the later one would skip a step there.
                return min(last.values()) + 1
            if time.monotonic() - warned >= self.timeout_s:
                log.warning("lockstep: waited %.0f s for %s", time.monotonic() - start, ", ".join(sorted(missing)))
                warned = time.monotonic()
            stop.wait(0.05)
        return None
