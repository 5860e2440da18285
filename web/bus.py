"""The web UI's Zenoh side: what it receives, what it sends, and nothing else.

The page is one more participant on the bus. Receiving never runs Python on Zenoh's threads for the
1 kHz streams: they land in ``RingChannel`` buffers (bounded, never block the network, drop the
oldest when full) that the UI thread drains at ~30 Hz. The low-rate streams (stats JSON,
liveliness, commands seen on the bus) use tiny callbacks that only store bytes. Sending happens on
GUI callback threads: a ``put`` for the operator, the master's and the slave's settings, a ``get`` for
the proxy's settings. The simulated slave's ground truth (``slave/truth``) is read for the plots only.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import zenoh

from teleop_lab.shared.codec import (
    DecodeError,
    encode,
    master_state_decoder,
    peek_header,
    slave_state_decoder,
    slave_truth_decoder,
)
from teleop_lab.shared.messages import MasterState, OperatorCommand, SlaveState, SlaveTruth
from teleop_lab.shared.transport.keys import Keys


@dataclass(frozen=True)
class Reply:
    """The outcome of a request to a service.

    Attributes:
        ok: True if the service accepted it.
        text: What to show: the reply body, or why it failed.
        data: The reply's JSON, if it had one.
    """

    ok: bool
    text: str
    data: dict | None = None


@dataclass
class StreamCounter:
    """Rate and losses of one sequenced stream, as seen by this process.

    A sequence number going backwards means the sender restarted (or was reset): counted in
    ``restarts`` and not as a loss.
    """

    total: int = 0
    missed: int = 0
    undecodable: int = 0
    restarts: int = 0
    last_seq: int = -1
    _window: deque[tuple[float, int]] = field(default_factory=lambda: deque(maxlen=64))

    def add(self, seq: int) -> None:
        if self.last_seq >= 0:
            if seq > self.last_seq + 1:
                self.missed += seq - self.last_seq - 1
            elif seq <= self.last_seq:
                self.restarts += 1
        self.last_seq = seq
        self.total += 1

    def mark(self, now: float) -> None:
        """Remember the count at ``now`` (called once per UI tick) for :meth:`rate`."""
        self._window.append((now, self.total))

    def rate(self, span: float = 1.0) -> float:
        """Messages per second over about the last ``span`` seconds (nan before enough data)."""
        if len(self._window) < 2:
            return math.nan
        t1, n1 = self._window[-1]
        for t0, n0 in self._window:
            if t1 - t0 <= span:
                return (n1 - n0) / (t1 - t0) if t1 > t0 else math.nan
        return math.nan


@dataclass(frozen=True)
class Drained:
    """What one UI tick took out of the receive buffers.

    Attributes:
        master, slave: The newest valid message of each stream (None if none arrived).
        n_master, n_slave: How many arrived since the last tick.
        truth: The newest ground truth of a simulated slave (None if none arrived: a real slave).
    """

    master: MasterState | None
    slave: SlaveState | None
    n_master: int
    n_slave: int
    truth: SlaveTruth | None = None


class Bus:
    """Subscriptions and publishers of the web UI on one open session.

    Args:
        session: An open Zenoh session (closed by its owner).
        keys: The deployment's keys.
        n: Joint count of the robots, to validate vector lengths (None: any).
        ring: Capacity of each 1 kHz receive buffer (4096: four seconds of slack for the UI).
        query_timeout: Seconds to wait for the proxy's reply.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, n: int | None = None, ring: int = 4096,
                 query_timeout: float = 2.0) -> None:
        self.session, self.keys, self.query_timeout = session, keys, query_timeout
        ring_handler = zenoh.handlers.RingChannel
        # The raw keys: the master as the operator's side sees it now, the slave as the remote site
        # sees it now. The delay is visible in what each carries (q_ref, f_e_echo), not in when the
        # page gets them.
        self._master = session.declare_subscriber(keys.master_state, ring_handler(ring))
        self._slave = session.declare_subscriber(keys.slave_state, ring_handler(ring))
        # The simulator's truth, for the plots only (a real slave publishes none).
        self._truth = session.declare_subscriber(keys.slave_truth, ring_handler(ring))
        self._decode_master = master_state_decoder(n).decode
        self._decode_slave = slave_state_decoder(n).decode
        self._decode_truth = slave_truth_decoder(n).decode
        self.master_counter = StreamCounter()
        self.slave_counter = StreamCounter()
        self.truth_counter = StreamCounter()
        self._lock = threading.Lock()
        self._stats: dict[str, tuple[float, bytes]] = {}
        self._alive: dict[str, bool] = {}
        self._replay_clock: tuple[float, bytes] | None = None
        self._subs = [
            session.declare_subscriber(keys.all_stats, self._on_stats),
            # A player (teleop replay) under this prefix announces itself by its clock (10 Hz).
            session.declare_subscriber(keys.replay_clock, self._on_replay_clock),
            session.liveliness().declare_subscriber(keys.all_alive, self._on_alive, history=True),
        ]
        self._command_pub = session.declare_publisher(keys.operator_command)
        self._slave_config_pub = session.declare_publisher(
            keys.slave_config, encoding=zenoh.Encoding.APPLICATION_JSON)
        self._master_config_pub = session.declare_publisher(
            keys.master_config, encoding=zenoh.Encoding.APPLICATION_JSON)
        self._replay_control_pub = session.declare_publisher(
            keys.replay_control, encoding=zenoh.Encoding.APPLICATION_JSON)
        self._seq = 0
        self._seq_lock = threading.Lock()

    # --- callbacks: store bytes only ---------------------------------------------------------

    def _on_stats(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        service = key[len(self.keys.prefix) + 1:].rsplit("/", 1)[0]
        payload = sample.payload.to_bytes()
        with self._lock:
            self._stats[service] = (time.time(), payload)

    def _on_replay_clock(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self._lock:
            self._replay_clock = (time.monotonic(), payload)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        service = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            self._alive[service] = sample.kind == zenoh.SampleKind.PUT

    # --- reading (UI thread) -----------------------------------------------------------------

    def drain(self) -> Drained:
        """Empty the receive buffers: count every message, keep the newest valid one of each."""
        now = time.time()
        master, n_m = self._drain_one(self._master, self._decode_master, self.master_counter)
        slave, n_s = self._drain_one(self._slave, self._decode_slave, self.slave_counter)
        truth, _ = self._drain_one(self._truth, self._decode_truth, self.truth_counter)
        self.master_counter.mark(now)
        self.slave_counter.mark(now)
        return Drained(master, slave, n_m, n_s, truth)

    @staticmethod
    def _drain_one(sub, decode, counter: StreamCounter):  # noqa: ANN205 - (message or None, count)
        payloads = []
        while (sample := sub.try_recv()) is not None:
            payloads.append(sample.payload.to_bytes())
        for payload in payloads:
            # Counting needs only the header; a full validated decode is kept for the newest.
            try:
                counter.add(peek_header(payload).seq)
            except DecodeError:
                counter.undecodable += 1
        for payload in reversed(payloads):
            try:
                return decode(payload), len(payloads)
            except DecodeError:
                counter.undecodable += 1
        return None, len(payloads)

    def stats(self, service: str) -> tuple[float, dict] | None:
        """The newest stats JSON of ``service`` with its arrival time, or None."""
        with self._lock:
            entry = self._stats.get(service)
        if entry is None:
            return None
        try:
            return entry[0], json.loads(entry[1])
        except ValueError:
            return None

    def replay_clock(self) -> tuple[float, dict] | None:
        """The newest replay clock (``time.monotonic()`` of its arrival, its JSON), or None."""
        with self._lock:
            entry = self._replay_clock
        if entry is None:
            return None
        try:
            clock = json.loads(entry[1])
        except ValueError:
            return None
        return (entry[0], clock) if isinstance(clock, dict) else None

    def services(self) -> list[str]:
        """Services that published stats so far."""
        with self._lock:
            return sorted(self._stats)

    def alive(self) -> dict[str, bool]:
        """Liveliness of each service seen so far (True: its token is declared)."""
        with self._lock:
            return dict(self._alive)

    # --- sending (GUI threads) ---------------------------------------------------------------

    def send_command(self, kind: str, *, target: tuple[float, ...] = (), amplitude: tuple[float, ...] = (),
                     frequency_hz: float = 0.5, seed: int = 0) -> OperatorCommand:
        """Publish an :class:`OperatorCommand` to the master; returns what was sent."""
        with self._seq_lock:
            self._seq += 1
            seq = self._seq
        cmd = OperatorCommand(seq=seq, t_send=time.time(), kind=kind, target=list(target),  # type: ignore[arg-type]
                              amplitude=list(amplitude), frequency_hz=float(frequency_hz), seed=int(seed))
        self._command_pub.put(encode(cmd))
        return cmd

    def configure_master(self, changes: dict) -> None:
        """Put run-time settings on ``<prefix>/master/config`` (``{"reset": true}``)."""
        self._master_config_pub.put(json.dumps(changes))

    def configure_slave(self, changes: dict) -> None:
        """Put run-time settings on ``<prefix>/slave/config`` (the slave only logs refusals)."""
        self._slave_config_pub.put(json.dumps(changes))

    def replay_control(self, command: dict) -> None:
        """Put a command for the player on ``<prefix>/replay/control`` (``{"seek": 12.5}``...)."""
        self._replay_control_pub.put(json.dumps(command))

    def netem(self, changes: dict | None = None) -> Reply:
        """Query the proxy's settings; with ``changes``, ask it to apply them first.

        Returns the proxy's reply (its settings after the change) or its error, or a Reply saying
        nobody answered.
        """
        payload = None if changes is None else json.dumps(changes)
        try:
            replies = list(self.session.get(self.keys.netem_config, payload=payload,
                                            timeout=self.query_timeout))
        except zenoh.ZError as exc:
            return Reply(False, f"query failed: {exc}")
        if not replies:
            return Reply(False, f"no reply from the netem proxy on {self.keys.netem_config} "
                                f"within {self.query_timeout:g} s (is it running?)")
        r = replies[0]
        body = (r.ok.payload if r.ok is not None else r.err.payload).to_string()
        try:
            data = json.loads(body)
        except ValueError:
            data = None
        if r.ok is None:
            text = data.get("error", body) if isinstance(data, dict) else body
            return Reply(False, f"the proxy refused: {text}", data)
        return Reply(True, body, data)

    def close(self) -> None:
        """Undeclare everything (the session itself is closed by its owner)."""
        for sub in (self._master, self._slave, self._truth, *self._subs):
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass

