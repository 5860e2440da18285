"""Recording a distributed run's Zenoh streams into an MCAP record.

One subscriber on ``<prefix>/**`` takes every stream of the deployment (raw and link states,
operator commands, settings, every service's stats) plus the liveliness of ``<prefix>/alive/*``.

Zenoh's receive thread never waits for Python: the subscriber is a ``FifoChannel`` (a Rust queue,
no Python callback, so no GIL on Zenoh's side). A receiver thread blocks on it with the GIL
released, stamps each sample's receive time and appends ``(time, key, payload)`` to a deque; a
writer thread drains that every ``period`` seconds, turns msgpack into JSON, writes, counts
sequence gaps and flushes the open chunk at least every ``flush_interval`` seconds. A Python
callback instead made Zenoh's thread wait for the GIL whenever the writer held it; the backlog then
grew in the router, which drops ``CongestionControl.DROP`` streams when its queue to a slow
receiver is full (measured on a loaded 2-core machine: a few slave/state messages per 5 s that the
proxy had received were missing from the record).
"""

from __future__ import annotations

import base64
import json
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from teleop_lab.shared.record.mcap_writer import RecordWriter
from teleop_lab.shared.record.schema import SEQUENCED, UNDECODABLE_SCHEMA, codec_for, json_encode, topic_name
from teleop_lab.shared.transport.keys import Keys

log = logging.getLogger("teleop.record")

STATS_TOPIC = "/record/stats"
UNDECODABLE_TOPIC = "/record/undecodable"
ALIVE_TOPIC = "/alive"

# Never recorded: the recorder's own stop key and stats, a replay's clock and control (recording a
# replayed run keeps its streams, not the player's controls), and the lockstep clock's steps (their
# inputs are the link streams' messages, recorded as such).
_SKIP_PREFIXES = ("record/", "replay/", "clock/")


@dataclass
class StreamCounts:
    """Per-stream bookkeeping of what the recorder saw."""

    received: int = 0
    first_seq: int | None = None
    last_seq: int | None = None
    gaps: int = 0  # messages missing between consecutive seqs
    backwards: int = 0  # seq not above the last (a restarted sender, or reordering)

    def see(self, seq: int) -> None:
        self.received += 1
        if self.last_seq is None:
            self.first_seq = seq
        elif seq > self.last_seq + 1:
            self.gaps += seq - self.last_seq - 1
        elif seq <= self.last_seq:
            self.backwards += 1
        self.last_seq = seq


@dataclass
class RecorderStats:
    streams: dict[str, StreamCounts] = field(default_factory=dict)
    other: dict[str, int] = field(default_factory=dict)  # JSON streams: messages per topic
    undecodable: int = 0
    overflow: int = 0  # dropped by the recorder's own queue (it was too slow)
    written: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {"written": self.written, "overflow": self.overflow, "undecodable": self.undecodable,
                "streams": {k: dict(vars(v)) for k, v in self.streams.items()},
                "other": dict(self.other)}


class LiveRecorder:
    """Records ``keys.prefix``'s streams into ``writer`` until :meth:`stop`.

    Args:
        session: An open Zenoh session.
        keys: The deployment's keys (its prefix).
        writer: The record.
        period: Seconds between two drains of the receive queue.
        maxlen: Bound of the receive queue (at 4 kHz, 100 000 is 25 s of backlog).
    """

    def __init__(self, session: zenoh.Session, keys: Keys, writer: RecordWriter, *, period: float = 0.02,
                 maxlen: int = 100_000) -> None:
        self.session, self.keys, self.writer, self.period = session, keys, writer, period
        self.stats = RecorderStats()
        self._q: deque[tuple[float, str, bytes]] = deque(maxlen=maxlen)
        self._alive: deque[tuple[float, str, bool]] = deque(maxlen=10_000)
        self._overflow_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="record-writer", daemon=True)
        self._strip = len(keys.prefix) + 1
        self._fifo_capacity = maxlen
        self._stop_key = f"{keys.prefix}/record/stop-{id(self):x}"
        self.t_start = time.time()

    # --- Zenoh side: only enqueue ----------------------------------------------------------------

    def _receive(self) -> None:
        """Receiver thread: take samples from Zenoh's FIFO (GIL released while waiting), stamp, queue."""
        q, recv, clock, stop_key = self._q, self._sub.recv, time.time, self._stop_key
        while True:
            try:
                sample = recv()
            except zenoh.ZError:  # the subscriber was closed
                return
            t = clock()
            key = str(sample.key_expr)
            if key == stop_key:
                return
            if len(q) == q.maxlen:
                with self._overflow_lock:
                    self.stats.overflow += 1
            q.append((t, key, sample.payload.to_bytes()))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._alive.append((time.time(), str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def start(self) -> None:
        """Subscribe and start the receiver and writer threads."""
        self._sub = self.session.declare_subscriber(f"{self.keys.prefix}/**",
                                                    zenoh.handlers.FifoChannel(self._fifo_capacity))
        self._alive_sub = self.session.liveliness().declare_subscriber(self.keys.all_alive, self._on_alive,
                                                                       history=True)
        self._receiver = threading.Thread(target=self._receive, name="record-receiver", daemon=True)
        self._receiver.start()
        self._thread.start()

    def stop(self) -> None:
        """Unsubscribe, write what is queued and the last stats (the caller closes the writer)."""
        # The receiver blocks in recv(); undeclaring under it is refused by zenoh-python, so wake it
        # with a sample of our own (a session delivers its puts to its own subscribers).
        self.session.put(self._stop_key, b"")
        self._receiver.join(timeout=2.0)
        for sub in (self._sub, self._alive_sub):
            try:
                sub.undeclare()
            except (zenoh.ZError, RuntimeError):
                pass
        self._stop.set()
        self._thread.join()

    # --- writer thread ---------------------------------------------------------------------------

    def _run(self) -> None:
        last_stats = time.monotonic()
        while not self._stop.wait(self.period):
            self._drain()
            if time.monotonic() - last_stats >= 1.0:
                last_stats = time.monotonic()
                self._write_stats()
            self.writer.maybe_flush()
        self._drain()
        self._write_stats()

    def _drain(self) -> None:
        q = self._q
        while q:
            t_recv, key, payload = q.popleft()
            try:
                self._write_one(t_recv, key, payload)
            except Exception as exc:  # noqa: BLE001 - one bad sample must not end the recording
                self._write_undecodable(t_recv, key, payload, f"{type(exc).__name__}: {exc}")
        alive = self._alive
        while alive:
            t, key, up = alive.popleft()
            ns = int(t * 1e9)
            service = key.rsplit("/", 1)[-1]
            self.writer.write(ALIVE_TOPIC, json_encode({"service": service, "alive": up, "key": key}),
                              log_time_ns=ns, publish_time_ns=ns)
            self.stats.written += 1

    def _write_one(self, t_recv: float, key: str, payload: bytes) -> None:
        suffix = key[self._strip:]
        if suffix.startswith(_SKIP_PREFIXES):
            return
        recv_ns = int(t_recv * 1e9)
        topic = topic_name(suffix)
        codec = codec_for(suffix)
        if codec is not None:
            try:
                msg, data = codec.payload_to_json(payload)
            except msgspec.DecodeError as exc:
                self._write_undecodable(t_recv, key, payload, str(exc))
                return
            seq = msg.seq  # type: ignore[attr-defined]
            if suffix in SEQUENCED:
                self.stats.streams.setdefault(suffix, StreamCounts()).see(seq)
            else:
                self.stats.other[suffix] = self.stats.other.get(suffix, 0) + 1
            t_send = msg.t_send  # type: ignore[attr-defined]
            send_ns = int(t_send * 1e9) if t_send == t_send and abs(t_send) < 1e12 else recv_ns
            self.writer.write(topic, data, log_time_ns=send_ns, publish_time_ns=recv_ns, sequence=seq)
        else:
            try:
                obj = json.loads(payload)
            except ValueError as exc:
                self._write_undecodable(t_recv, key, payload, f"not JSON: {exc}")
                return
            if not isinstance(obj, dict):
                obj = {"value": obj}
                payload = json_encode(obj)
            t_send = _json_time(obj)
            send_ns = int(t_send * 1e9) if t_send is not None else recv_ns
            self.writer.write(topic, payload, log_time_ns=send_ns, publish_time_ns=recv_ns)
            self.stats.other[suffix] = self.stats.other.get(suffix, 0) + 1
        self.stats.written += 1

    def _write_undecodable(self, t_recv: float, key: str, payload: bytes, reason: str) -> None:
        self.writer.channel(UNDECODABLE_TOPIC, UNDECODABLE_SCHEMA)
        ns = int(t_recv * 1e9)
        data = json_encode({"topic": key, "reason": reason, "payload_b64": base64.b64encode(payload).decode()})
        self.writer.write(UNDECODABLE_TOPIC, data, log_time_ns=ns, publish_time_ns=ns)
        self.stats.undecodable += 1

    def _write_stats(self) -> None:
        now = time.time()
        ns = int(now * 1e9)
        d = {"t": now, "elapsed_s": now - self.t_start, "queued": len(self._q), **self.stats.as_dict()}
        payload = json_encode(d)
        self.writer.write(STATS_TOPIC, payload, log_time_ns=ns, publish_time_ns=ns)
        # Also on the bus (not recorded: record/ keys are skipped), for whoever waits for the record
        # to hold a run (teleop demo --lockstep --record).
        self.session.put(self.keys.stats("record"), payload)


def _json_time(obj: dict[str, Any]) -> float | None:
    """The sender's time stamp of a JSON payload (``t``, or ``loop.t`` of a service's stats)."""
    for cand in (obj.get("t"), (obj.get("loop") or {}).get("t") if isinstance(obj.get("loop"), dict) else None):
        if isinstance(cand, int | float) and 1e8 < cand < 1e11:  # seconds since the epoch, plausibly
            return float(cand)
    return None


def query_netem(session: zenoh.Session, keys: Keys, timeout: float = 2.0) -> dict[str, Any]:
    """The delay proxy's settings, asked on ``netem/config`` (``{}`` if no proxy answered)."""
    try:
        for reply in session.get(keys.netem_config, timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_string())
    except (zenoh.ZError, ValueError) as exc:
        log.warning("netem/config query failed: %s", exc)
    return {}


class LiveRecording:
    """One live record from start to stop: the MCAP file, its metadata and the recorder.

    What ``teleop record`` and the web UI's record button both run, so that a record made from
    either has the same channels, schemas and metadata (``teleop``, ``versions``, ``hosts``,
    ``scenario``/``parameters``/``controller`` when a scenario is known, ``channel`` from the
    proxy's answer, ``record_stats`` at a clean stop).

    Args:
        session: An open Zenoh session (owned by the caller).
        keys: The deployment's keys.
        path: The ``.mcap`` file to write.
        source: What made the record (``teleop record``, ``teleop web``), stored in ``teleop``.
        scenario: The scenario the services were started with, if known (metadata only).
        note: Free text for the ``teleop`` metadata.
        connect: The Zenoh endpoints the session was told to connect to (metadata only).
        flush_interval: Seconds between chunk flushes, at most 1 (crash safety).
        role: The ``hosts`` metadata role of this process.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, path: str | Path, *, source: str,
                 scenario: Any = None, note: str = "", connect: list[str] | tuple[str, ...] = (),
                 flush_interval: float = 0.5, role: str = "recorder") -> None:
        if not 0 < flush_interval <= 1.0:
            raise ValueError(f"flush interval {flush_interval}: must be in (0, 1] s")
        self.session, self.keys, self.path = session, keys, Path(path)
        self.source, self.scenario, self.note, self.connect = source, scenario, note, list(connect)
        self.flush_interval, self.role = flush_interval, role
        self.writer: RecordWriter | None = None
        self.recorder: LiveRecorder | None = None
        self.stats: dict[str, Any] = {}

    def start(self) -> None:
        """Create the file, write the metadata, subscribe, ask the proxy for its settings.

        Blocks for up to two seconds (the proxy's query): call it off any Zenoh callback and off
        a UI's update loop. Raises OSError if the file cannot be created.
        """
        from teleop_lab.shared.record.experiment_record import scenario_metadata
        from teleop_lab.shared.record.mcap_writer import hosts, record_info, versions

        writer = RecordWriter(self.path, flush_interval=self.flush_interval)
        self.writer = writer
        info = self.session.info
        writer.metadata("teleop", record_info("live", prefix=self.keys.prefix, note=self.note, source=self.source,
                                              zenoh_zid=str(info.zid()),
                                              zenoh_routers=[str(z) for z in info.routers_zid()],
                                              zenoh_peers=[str(z) for z in info.peers_zid()],
                                              connect=self.connect, t_start_unix_s=time.time()))
        writer.metadata("versions", versions())
        writer.metadata("hosts", hosts(self.role))
        if self.scenario is not None:
            scenario_metadata(writer, self.scenario)  # its "channel" record is replaced by the proxy's below
        rec = LiveRecorder(self.session, self.keys, writer)
        self.recorder = rec
        rec.start()  # subscribe before asking the proxy, so nothing sent meanwhile is missed
        settings = query_netem(self.session, self.keys)
        writer.metadata("channel", {"delay_s": settings.get("delay"), "jitter_s": settings.get("jitter"),
                                    "loss": settings.get("loss"), "seed": settings.get("seed"),
                                    "source": "netem/config query at start" if settings else "no proxy answered",
                                    "note": "for evaluation only: the controllers never read it"})
        writer.flush()

    def stop(self) -> dict[str, Any]:
        """Unsubscribe, write what is queued and ``record_stats``, close the file; returns the stats."""
        rec, writer = self.recorder, self.writer
        if rec is not None:
            rec.stop()
            self.stats = rec.stats.as_dict()
        if writer is not None and not writer.closed:
            if rec is not None:
                writer.metadata("record_stats", {"duration_s": time.time() - rec.t_start, **self.stats})
            writer.close()
        return self.stats

    def control_messages(self) -> int:
        """Messages of the control streams (the sites' and the link's states) received so far."""
        rec = self.recorder
        # The writer thread adds streams while this reads: copy the values, never iterate the dict.
        return 0 if rec is None else sum(c.received for c in list(rec.stats.streams.values()))

    def summary(self) -> str:
        """One line: messages written, per stream received and gaps, overflow (after :meth:`stop`)."""
        s = self.stats
        streams = ", ".join(f"{k} {v['received']} (gaps {v['gaps']})" for k, v in s.get("streams", {}).items())
        return (f"{s.get('written', 0)} messages; {streams or 'no control streams'}; "
                f"recorder overflow {s.get('overflow', 0)}, undecodable {s.get('undecodable', 0)}")
