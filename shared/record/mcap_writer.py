"""Writing records: an MCAP file, one channel per stream, JSON messages, metadata; crash-safe.

:class:`RecordWriter` wraps the official ``mcap`` library's ``Writer``. Crash safety comes from two
choices: the file is written without a user-space buffer (every record the library emits reaches
the kernel at once, so a killed process leaves whole records behind), and :meth:`maybe_flush`
closes the open chunk at least every ``flush_interval`` seconds. A recorder killed with SIGKILL
therefore loses at most the messages of the last interval; the file then lacks its summary and
footer, which MCAP readers handle by reading it front to back (``read_record`` does,
``mcap recover`` rewrites it with an index).
"""

from __future__ import annotations

import getpass
import importlib.metadata
import json
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from teleop_lab.shared.record.schema import (
    GENERIC_SCHEMA,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    STRUCT_TOPICS,
    schema_bytes,
    struct_schema,
    topic_name,
)

RECORD_FORMAT_VERSION = 1


class _DirectFile:
    """A binary file without a user-space buffer: what ``write`` is given is in the kernel on return.

    The mcap ``Writer`` emits whole records per ``write``; with a buffered file a SIGKILL could
    leave half a record in the file and the rest in a lost buffer. (It is not a ``RawIOBase`` on
    purpose: the library would wrap that in a ``BufferedWriter``.)
    """

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass  # nothing buffered here; durability against power loss is fsync's job (see sync)

    def sync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        os.close(self._fd)


class RecordWriter:
    """An MCAP record being written; thread-safe.

    Args:
        path: File to create (parents are made).
        chunk_size: Bytes after which a chunk is closed anyway (the mcap default is 1 MiB; smaller
            chunks cost compression ratio, bought back by zstd).
        flush_interval: :meth:`maybe_flush` closes the open chunk when this many seconds passed
            since the last one (None: only at ``chunk_size``, for files written in one go).
        compression: Chunk compression (zstd: what the mcap CLI and Foxglove write by default).
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 256 * 1024, flush_interval: float | None = 0.5,
                 compression: CompressionType = CompressionType.ZSTD) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = _DirectFile(self.path)
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression)  # type: ignore[arg-type]
        self._writer.start(profile="", library=f"teleop-lab {_version('teleop-lab')}; {LIBRARY_IDENTIFIER}")
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._interval = flush_interval
        self._last_flush = time.monotonic()
        self.messages = 0
        self.closed = False

    # --- channels and messages -----------------------------------------------------------------

    def channel(self, topic: str, schema: dict[str, Any] | None = None, *,
                metadata: dict[str, str] | None = None) -> int:
        """The id of ``topic``'s channel, registered on first use with ``schema`` (JSON Schema).

        Args:
            topic: MCAP topic, e.g. ``/master/state``.
            schema: JSON Schema of its messages; default: the message struct's for a control
                stream, else a generic object schema.
            metadata: Channel metadata (e.g. the Zenoh key).
        """
        with self._lock:
            cid = self._channels.get(topic)
            if cid is not None:
                return cid
            if schema is None:
                cls = STRUCT_TOPICS.get(topic.lstrip("/"))
                schema = struct_schema(cls) if cls is not None else GENERIC_SCHEMA
            name = str(schema.get("title", "json"))
            data = schema_bytes(schema)
            sid = self._schemas.get(data.decode())
            if sid is None:
                sid = self._writer.register_schema(name=name, encoding=SCHEMA_ENCODING, data=data)
                self._schemas[data.decode()] = sid
            cid = self._writer.register_channel(topic=topic, message_encoding=MESSAGE_ENCODING, schema_id=sid,
                                                metadata=dict(metadata or {}))
            self._channels[topic] = cid
            return cid

    def write(self, topic: str, data: bytes, *, log_time_ns: int, publish_time_ns: int, sequence: int = 0) -> None:
        """Append one JSON message to ``topic`` (registered with its default schema if new).

        Args:
            topic: MCAP topic.
            data: The message as JSON bytes.
            log_time_ns: The message's send time (ns since the epoch, or since the start of an
                in-process run).
            publish_time_ns: When the recorder received it (ns, same clock as above).
            sequence: The sender's ``seq`` (the MCAP field is uint32: taken modulo 2^32).
        """
        cid = self._channels.get(topic)
        if cid is None:
            cid = self.channel(topic)
        with self._lock:
            self._writer.add_message(channel_id=cid, log_time=max(0, log_time_ns), data=data,
                                     publish_time=max(0, publish_time_ns), sequence=sequence & 0xFFFFFFFF)
            self.messages += 1

    def metadata(self, name: str, values: dict[str, Any]) -> None:
        """A metadata record; values that are not strings are written as JSON."""
        data = {str(k): v if isinstance(v, str) else json.dumps(v, default=str) for k, v in values.items()}
        with self._lock:
            self._writer.add_metadata(name, data)

    # --- durability ----------------------------------------------------------------------------

    def flush(self) -> None:
        """Close the open chunk and hand everything to the kernel (survives a killed process)."""
        with self._lock:
            self._writer.flush()
            self._last_flush = time.monotonic()

    def maybe_flush(self) -> bool:
        """:meth:`flush` if ``flush_interval`` has passed since the last; returns True if it did."""
        if self._interval is None or time.monotonic() - self._last_flush < self._interval:
            return False
        self.flush()
        return True

    def close(self, *, sync: bool = True) -> None:
        """Write the summary (indexes, statistics) and footer, and close the file."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.finish()
            if sync:
                self._file.sync()
            self._file.close()

    def __enter__(self) -> RecordWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- metadata every record carries ---------------------------------------------------------------


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def _git_describe() -> str:
    """The source tree's commit (``+dirty`` if modified), or '' outside a git checkout."""
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return ""
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=2).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=2).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
    return head + ("+dirty" if dirty and head else "")


def versions() -> dict[str, str]:
    """Versions of what produced a record (from the installed distributions: nothing is imported)."""
    out = {"python": platform.python_version(), "teleop-lab": _version("teleop-lab"),
           "numpy": _version("numpy"), "pinocchio": _version("pin"), "zenoh": _version("eclipse-zenoh"),
           "msgspec": _version("msgspec"), "mcap": _version("mcap")}
    if commit := _git_describe():
        out["teleop-lab-commit"] = commit
    return out


def hosts(role: str = "recorder") -> dict[str, str]:
    """Where the record was written."""
    return {role: socket.gethostname(), f"{role}_platform": platform.platform(),
            f"{role}_user": _user()}


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return ""


def record_info(kind: str, **extra: Any) -> dict[str, Any]:
    """The ``teleop`` metadata record: what kind of record this is and how it was made."""
    return {"kind": kind, "format_version": RECORD_FORMAT_VERSION, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command": " ".join(sys.argv), **extra}


def topic(key_suffix: str) -> str:
    """Re-export of :func:`shared.record.schema.topic_name` for writers."""
    return topic_name(key_suffix)
