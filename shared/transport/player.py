"""Playing a record back onto Zenoh, at its recorded pace, under its own prefix.

The player republishes the recorded control streams (re-encoded to the same msgpack the services
send, floats exact) and JSON streams under ``--prefix`` (default ``replay``, so a replay never
mixes with a live run), in log-time (send-time) order; a web UI started with the same prefix shows
it as if it were live. It is driven through Zenoh as well, so any UI can offer the controls:

- ``<prefix>/replay/clock`` (JSON, 10 Hz): ``{"t", "duration", "playing", "speed", "file"}``;
- ``<prefix>/replay/control`` (JSON put): ``{"play": bool, "seek": seconds, "speed": x}`` (any
  subset), e.g. ``z_put -k replay/replay/control -v '{"seek": 12.5}'``.

The web UI (:mod:`web.replay`) shows these controls whenever it sees a clock under its prefix;
``teleop replay`` starts one for the record unless ``--no-gui``.
"""

from __future__ import annotations

import bisect
import json
import logging
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import zenoh

from teleop_lab.shared.record.mcap_reader import Record
from teleop_lab.shared.record.schema import codec_for, key_suffix
from teleop_lab.shared.transport.keys import Keys
from teleop_lab.shared.transport.publish import declare_control_publisher

log = logging.getLogger("teleop.replay")

#: What is republished by default: what the live views show. Commands and settings are not, so a
#: replay can never steer a service that happens to run under the replay prefix.
DEFAULT_TOPICS = ("/master/state", "/slave/state", "/slave/truth", "/link/master/state", "/link/slave/state")
STATS_SUFFIX = "/stats"


#: Log times below this (2001-09-09, 1e9 s after the epoch) are a run's own time, not the wall clock's.
WALL_CLOCK_NS = 10**18


def on_wall_clock(record: Record, topics: Iterable[str]) -> bool:
    """Whether the newest message of ``topics`` was logged on the wall clock (not a run's own time)."""
    return max((ms[-1].log_time for t in topics if (ms := record.messages.get(t))), default=0) >= WALL_CLOCK_NS


def default_topics(record: Record) -> list[str]:
    """The state streams and every service's stats present in ``record``.

    A lockstep run's states are logged at their step's time (seconds from 0), its stats at the wall
    clock's (they carry no step): played on one time axis, the replay would last ~1.8e9 s. So
    when the states are on the run's own time and the stats on the wall's, only the states play.
    """
    states = [t for t in record.topics() if t in DEFAULT_TOPICS]
    stats = [t for t in record.topics() if t.endswith(STATS_SUFFIX) and not t.startswith("/record/")]
    if states and stats and on_wall_clock(record, stats) != on_wall_clock(record, states):
        return states
    return states + stats


@dataclass(frozen=True)
class Event:
    t: float  # seconds since the record's start (log time)
    key: str  # key suffix, e.g. master/state
    payload: bytes  # as the live service published it


def events_of(record: Record, topics: Iterable[str]) -> list[Event]:
    """The messages of ``topics``, as wire payloads, in log-time order, timed from the first of them."""
    topics = list(topics)
    t0 = min((ms[0].log_time for t in topics if (ms := record.messages.get(t))), default=record.start_ns)
    out: list[Event] = []
    for topic in topics:
        suffix = key_suffix(topic)
        codec = codec_for(suffix)
        for m in record.messages.get(topic, ()):
            payload = codec.to_msgpack(m.data) if codec is not None else bytes(m.data)
            out.append(Event((m.log_time - t0) * 1e-9, suffix, payload))
    out.sort(key=lambda e: e.t)  # stable: equal times keep topic order
    return out


class Player:
    """Publishes events at their pace; play, pause, seek and speed are thread-safe.

    Args:
        session: An open Zenoh session.
        keys: Keys of the replay prefix.
        events: What to play (from :func:`events_of`).
        name: Shown in the clock messages (the file's name).
        loop: Start over at the end instead of pausing.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, events: list[Event], *, name: str = "",
                 loop: bool = False) -> None:
        self.session, self.keys, self.events, self.name, self.loop = session, keys, events, name, loop
        self._times = [e.t for e in events]
        self.duration = self._times[-1] if events else 0.0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._playing = False
        self._speed = 1.0
        self._pos = 0.0  # record time at the anchor
        self._anchor = time.monotonic()
        self._index = 0
        self.published = 0
        self.finished = threading.Event()
        # BLOCK, not DROP: a replay may burst after a seek and nothing waits on its ticks.
        self._pubs: dict[str, zenoh.Publisher] = {}
        for key in sorted({e.key for e in events}):
            full = f"{keys.prefix}/{key}"
            if codec_for(key) is not None:
                self._pubs[key] = declare_control_publisher(session, full, block=True)
            else:
                self._pubs[key] = session.declare_publisher(full, encoding=zenoh.Encoding.APPLICATION_JSON)
        self._clock_pub = session.declare_publisher(keys.replay_clock,
                                                    encoding=zenoh.Encoding.APPLICATION_JSON)
        self._control = session.declare_subscriber(keys.replay_control, self._on_control)

    # --- controls --------------------------------------------------------------------------------

    @property
    def position(self) -> float:
        """The record time being played (s since its start)."""
        with self._lock:
            return self._position_locked()

    def _position_locked(self) -> float:
        if not self._playing:
            return self._pos
        return min(self.duration, self._pos + (time.monotonic() - self._anchor) * self._speed)

    @property
    def playing(self) -> bool:
        return self._playing

    @property
    def speed(self) -> float:
        return self._speed

    def play(self, on: bool = True) -> None:
        with self._lock:
            if on and self._pos >= self.duration and not self._playing:
                self._pos, self._index = 0.0, 0  # play at the end starts over
            self._pos, self._anchor = self._position_locked(), time.monotonic()
            self._playing = on
        self._wake.set()

    def seek(self, t: float) -> None:
        """Jump to record time ``t`` (what was sent before it is not republished)."""
        with self._lock:
            self._pos = min(max(0.0, float(t)), self.duration)
            self._anchor = time.monotonic()
            self._index = bisect.bisect_left(self._times, self._pos)
        self._wake.set()

    def set_speed(self, speed: float) -> None:
        if not speed > 0:
            raise ValueError(f"speed {speed}: must be > 0")
        with self._lock:
            self._pos, self._anchor = self._position_locked(), time.monotonic()
            self._speed = float(speed)
        self._wake.set()

    def _on_control(self, sample: zenoh.Sample) -> None:
        try:
            cmd = json.loads(sample.payload.to_string())
            if "speed" in cmd:
                self.set_speed(float(cmd["speed"]))
            if "seek" in cmd:
                self.seek(float(cmd["seek"]))
            if "play" in cmd:
                self.play(bool(cmd["play"]))
        except (ValueError, TypeError, AttributeError) as exc:
            log.warning("replay/control: ignored %r: %s", sample.payload.to_string()[:200], exc)

    def clock(self) -> dict[str, Any]:
        return {"t": round(self.position, 4), "duration": self.duration, "playing": self._playing,
                "speed": self._speed, "file": self.name}

    # --- the loop --------------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Play until ``stop`` is set (or the end, if ``stop_at_end``)."""
        next_clock = 0.0
        while not stop.is_set():
            now = time.monotonic()
            if now >= next_clock:
                self._clock_pub.put(json.dumps(self.clock()))
                next_clock = now + 0.1
            with self._lock:
                pos = self._position_locked()
                due: list[Event] = []
                while self._index < len(self.events) and self.events[self._index].t <= pos:
                    due.append(self.events[self._index])
                    self._index += 1
                    if len(due) >= 2000:  # bound a burst after a seek at high speed
                        break
                at_end = self._index >= len(self.events) and self._playing
                next_t = self.events[self._index].t if self._index < len(self.events) else None
                playing, speed = self._playing, self._speed
            for e in due:
                self._pubs[e.key].put(e.payload)
            self.published += len(due)
            if at_end:
                if self.loop:
                    self.seek(0.0)
                    continue
                self.play(False)
                self.finished.set()
            if due and len(due) >= 2000:
                continue
            wait = 0.1 if not playing or next_t is None else max(0.0, min(0.1, (next_t - pos) / speed))
            self._wake.wait(wait)
            self._wake.clear()

    def close(self) -> None:
        self._control.undeclare()
        for pub in self._pubs.values():
            pub.undeclare()
        self._clock_pub.undeclare()
