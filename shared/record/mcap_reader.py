"""Reading records back, complete or cut short by a crash.

:func:`read_record` makes one pass over the file with the ``mcap`` library's ``StreamReader``
(front to back, so it needs neither the summary nor the footer) and stops cleanly at a truncated
tail: a recorder killed with SIGKILL leaves a file that reads up to its last flushed chunk.
"""

from __future__ import annotations

import json
import os
import struct
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
from mcap.exceptions import McapError
from mcap.records import Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from teleop_lab.shared.record.schema import codec_for, key_suffix

#: The first bytes of every MCAP file (the specification's magic: 0x89 "MCAP" "0" CR LF).
MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecordError(ValueError):
    """A file that is no record at all: missing, a folder, empty, not MCAP, cut inside its header.

    The message names the file and what is wrong, in one line.
    """


@dataclass
class RecordMessage:
    """One message of a record.

    Attributes:
        log_time: The sender's send time (ns).
        publish_time: When the recorder received it (ns).
        sequence: The MCAP sequence field (the sender's ``seq`` modulo 2^32).
        data: The JSON bytes.
    """

    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass
class Record:
    """A record in memory.

    Attributes:
        path: Where it was read from.
        library: The writer's library string (MCAP header).
        metadata: Metadata records by name (string values as stored).
        schemas: Topic -> schema name.
        messages: Topic -> messages in file order.
        finalized: The file has its footer (a clean stop); False after a crash.
        error: Why reading stopped early ('' if it read to the end).
    """

    path: Path
    library: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, str] = field(default_factory=dict)
    messages: dict[str, list[RecordMessage]] = field(default_factory=lambda: defaultdict(list))
    finalized: bool = False
    error: str = ""

    @property
    def kind(self) -> str:
        """``experiment`` or ``live`` (from the ``teleop`` metadata)."""
        return self.metadata.get("teleop", {}).get("kind", "")

    def meta(self, name: str, key: str, default: Any = None) -> Any:
        """A metadata value decoded from JSON where it is JSON, else the string."""
        raw = self.metadata.get(name, {}).get(key)
        if raw is None:
            return default
        try:
            return json.loads(raw)
        except ValueError:
            return raw

    def scenario(self) -> Any:
        """The :class:`shared.scenario.Scenario` stored in the ``scenario`` metadata, or None.

        Raises:
            shared.scenario.ScenarioError: the stored scenario no longer validates.
        """
        raw = self.metadata.get("scenario", {}).get("json")
        if raw is None:
            return None
        from teleop_lab.shared.scenario import convert_scenario  # only here: reading a record needs no scenario code

        return convert_scenario(json.loads(raw))

    def topics(self) -> list[str]:
        return sorted(self.messages)

    def json(self, topic: str) -> list[Any]:
        """The decoded JSON of every message of ``topic``."""
        dec = msgspec.json.decode
        return [dec(m.data) for m in self.messages.get(topic, ())]

    def structs(self, topic: str) -> list[msgspec.Struct]:
        """The messages of a control stream's topic as the structs of ``shared/messages.py``."""
        codec = codec_for(key_suffix(topic))
        if codec is None:
            raise ValueError(f"{topic} is not a control stream")
        return [codec.from_json(m.data) for m in self.messages.get(topic, ())]

    @property
    def start_ns(self) -> int:
        return min((ms[0].log_time for ms in self.messages.values() if ms), default=0)

    @property
    def end_ns(self) -> int:
        return max((ms[-1].log_time for ms in self.messages.values() if ms), default=0)


def read_record(path: str | Path, topics: Iterable[str] | None = None) -> Record:
    """Read a record (all topics, or only ``topics``), tolerating a truncated tail.

    A file cut after its header reads up to its last whole record (``error`` says why it stopped);
    one that holds no record at all is refused.

    Raises:
        RecordError: the file is missing, unreadable, a folder, empty, not MCAP, or cut before its
            first record ends.
    """
    path = Path(path)
    want = set(topics) if topics is not None else None
    rec = Record(path)
    channels: dict[int, str] = {}
    schema_names: dict[int, str] = {}
    try:
        f = path.open("rb")
    except FileNotFoundError:
        raise RecordError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise RecordError(f"{path}: is a folder, not an MCAP record") from None
    except OSError as exc:
        raise RecordError(f"{path}: cannot read ({exc.strerror})") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            raise RecordError(f"{path}: empty file (0 bytes), not an MCAP record")
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC[:size]:
            raise RecordError(f"{path}: not an MCAP record (it does not start with MCAP's magic bytes)")
        f.seek(0)
        records = StreamReader(f).records
        try:
            first = next(records)
        except (McapError, StopIteration, ValueError, struct.error):
            # The magic is there but not one whole record follows: a file cut at its very start.
            raise RecordError(f"{path}: truncated MCAP record ({size} bytes: it ends inside its header)") from None
        if isinstance(first, Header):
            rec.library = first.library
        in_summary = False
        try:
            for r in records:
                if isinstance(r, Message):
                    t = channels.get(r.channel_id)
                    if t is not None and (want is None or t in want):
                        rec.messages[t].append(RecordMessage(r.log_time, r.publish_time, r.sequence, r.data))
                elif isinstance(r, Channel):
                    channels[r.id] = r.topic
                    if not in_summary:
                        rec.schemas[r.topic] = schema_names.get(r.schema_id, "")
                elif isinstance(r, Schema):
                    schema_names[r.id] = r.name
                elif isinstance(r, Metadata):
                    rec.metadata[r.name] = dict(r.metadata)
                elif isinstance(r, DataEnd):
                    in_summary = True  # the summary repeats schemas and channels
                elif isinstance(r, Footer):
                    rec.finalized = True
        except Exception as exc:  # noqa: BLE001 - a crashed writer's tail can fail in many ways
            rec.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    rec.messages = dict(rec.messages)
    return rec
