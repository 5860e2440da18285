"""Wire format of the control streams: msgpack via msgspec, validated on receipt.

``encode`` turns a message (fields may hold numpy arrays) into bytes; a :class:`MessageDecoder`
turns bytes back into a message or raises :class:`DecodeError` saying why. A service never acts on a
payload that did not pass: it counts it with a :class:`DropCounter` and goes on.

Validation beyond msgspec's type check: the schema version, finiteness of every float (a float
field may be NaN only where NaN is its default, meaning "none", like ``echo_t_send``) and,
optionally, the length ``n`` of every vector field (an empty vector is allowed where the default is
empty, like ``OperatorCommand.target``).
"""

from __future__ import annotations

import itertools
import logging
import math
import operator
import threading
import time
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import msgspec

from teleop_lab.shared.messages import SCHEMA_VERSION, MasterState, OperatorCommand, SlaveState, SlaveTruth

M = TypeVar("M", bound=msgspec.Struct)
_isfinite = math.isfinite
_chain = itertools.chain.from_iterable


class DecodeError(ValueError):
    """A payload that must not be acted on.

    Attributes:
        kind: Short reason for counting: ``malformed``, ``schema``, ``version``, ``nonfinite``,
            ``length``.
    """

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind


def _enc_hook(obj: Any) -> Any:
    # numpy arrays and scalars are what the control core produces; msgspec knows neither. Both have
    # tolist (a scalar's gives its Python value); asking first costs a 1 kHz site a test per field.
    try:
        return obj.tolist()
    except AttributeError:
        raise NotImplementedError(f"cannot encode {type(obj).__name__}") from None


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)  # one encoder: no per-message setup


def encode(msg: msgspec.Struct) -> bytes:
    """Encode a message (MasterState, SlaveState, OperatorCommand, LoopStats...) to msgpack."""
    return _ENCODER.encode(msg)


class Header(msgspec.Struct, array_like=True):
    """The first three fields every message starts with; decoding skips the rest unread."""

    version: int
    seq: int
    t_send: float


_HEADER = msgspec.msgpack.Decoder(Header)


def peek_header(payload: bytes) -> Header:
    """Read ``version, seq, t_send`` only (the proxy's stats); raises DecodeError if unreadable."""
    try:
        return _HEADER.decode(payload)
    except msgspec.DecodeError as e:
        raise DecodeError("malformed", str(e)) from None


# Vectors in task space (forces, targets); every other vector is in joint space.
TASK_FIELDS = frozenset({"f_h", "f_e_echo", "f_e", "target", "amplitude"})


def _fields_getter(names: list[str]) -> Callable[[Any], tuple[Any, ...]]:
    """The fields ``names`` of a message as a tuple, in one C call (``attrgetter`` gives a bare value for one
    name, and needs at least one)."""
    if len(names) > 1:
        return operator.attrgetter(*names)
    return lambda msg: tuple(getattr(msg, name) for name in names)


class MessageDecoder(Generic[M]):
    """Validating decoder for one message type.

    Args:
        cls: The message Struct type.
        n: Required length of every joint-space vector field (None: any length).
        m: Required length of the task-space fields (``TASK_FIELDS``); None: the same as ``n``.
    """

    def __init__(self, cls: type[M], n: int | None = None, m: int | None = None) -> None:
        self.cls = cls
        self.n = n
        self.m = n if m is None else m
        self._decoder = msgspec.msgpack.Decoder(cls)
        self._vectors: list[tuple[str, int | None, bool]] = []  # (name, required length, may be empty)
        self._floats: list[str] = []
        for f in msgspec.structs.fields(cls):
            if f.type is float and not (isinstance(f.default, float) and math.isnan(f.default)):
                self._floats.append(f.name)
            elif getattr(f.type, "__args__", None) == (float,):
                self._vectors.append((f.name, self.m if f.name in TASK_FIELDS else self.n, f.default == ()))
        self._valid_lengths: tuple[int, ...] | None = None  # the vector lengths last found valid
        # Every checked field in one C call per message (a 1 kHz site decodes one message a tick).
        self._get_floats = _fields_getter(self._floats)
        self._get_vectors = _fields_getter([name for name, _, _ in self._vectors])

    def decode(self, payload: bytes) -> M:
        """Decode and validate ``payload``.

        Raises:
            DecodeError: with the reason (kind and message naming the field).
        """
        try:
            msg = self._decoder.decode(payload)
        except msgspec.DecodeError as e:
            # A newer or older sender may have another layout: report the version, not the layout.
            try:
                version = _HEADER.decode(payload).version
            except msgspec.DecodeError:
                version = SCHEMA_VERSION
            if version != SCHEMA_VERSION:
                raise DecodeError("version", f"version {version} != {SCHEMA_VERSION}") from None
            kind = "schema" if isinstance(e, msgspec.ValidationError) else "malformed"
            raise DecodeError(kind, f"{self.cls.__name__}: {e}") from None
        if msg.version != SCHEMA_VERSION:
            raise DecodeError("version", f"version {msg.version} != {SCHEMA_VERSION}")
        floats = self._get_floats(msg)
        # A sum is finite when every term is: one C call for the usual case; only a sum that is not
        # (a non-finite term, or finite terms that overflowed) is looked at term by term.
        if not _isfinite(sum(floats)):
            for name, x in zip(self._floats, floats, strict=True):
                if not _isfinite(x):
                    raise DecodeError("nonfinite", f"{self.cls.__name__}.{name} is not finite")
        vectors = self._get_vectors(msg)
        lengths = tuple(map(len, vectors))
        if lengths != self._valid_lengths:  # a sender's messages all have the same lengths
            for (name, n, may_be_empty), v in zip(self._vectors, vectors, strict=True):
                if n is not None and len(v) != n and not (may_be_empty and not v):
                    raise DecodeError("length", f"{self.cls.__name__}.{name} has {len(v)} elements, not {n}")
            self._valid_lengths = lengths
        if not _isfinite(sum(_chain(vectors))):
            for (name, _, _), v in zip(self._vectors, vectors, strict=True):
                if not all(map(_isfinite, v)):
                    raise DecodeError("nonfinite", f"{self.cls.__name__}.{name} holds a non-finite value")
        return msg


def master_state_decoder(n: int | None = None, m: int | None = None) -> MessageDecoder[MasterState]:
    """Decoder of ``MasterState`` with ``n`` joints and task dimension ``m`` (default ``n``)."""
    return MessageDecoder(MasterState, n, m)


def slave_state_decoder(n: int | None = None, m: int | None = None) -> MessageDecoder[SlaveState]:
    """Decoder of ``SlaveState`` with ``n`` joints and task dimension ``m`` (default ``n``)."""
    return MessageDecoder(SlaveState, n, m)


def slave_truth_decoder(n: int | None = None, m: int | None = None) -> MessageDecoder[SlaveTruth]:
    """Decoder of ``SlaveTruth`` with ``n`` joints and task dimension ``m`` (default ``n``)."""
    return MessageDecoder(SlaveTruth, n, m)


def operator_command_decoder(n: int | None = None) -> MessageDecoder[OperatorCommand]:
    """Decoder of ``OperatorCommand`` with task-space vector length ``n``."""
    return MessageDecoder(OperatorCommand, n)


class DropCounter:
    """Counts dropped payloads by reason and logs them at most once per ``interval``.

    Thread-safe: Zenoh callbacks and the control tick may both report drops. A flood of garbage
    costs one log line per second (with the counts), never one per message.

    Args:
        service: Name shown in the log line.
        interval: Minimum seconds between two log lines.
        logger: Where to log (default: the ``teleop.drops`` logger).
        clock: Monotonic clock (injectable for tests).
    """

    def __init__(
        self,
        service: str,
        interval: float = 1.0,
        logger: logging.Logger | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.service = service
        self.interval = interval
        self._log = logger or logging.getLogger("teleop.drops")
        self._clock = clock
        self._lock = threading.Lock()
        self.totals: dict[str, int] = {}
        self._pending: dict[str, int] = {}
        self._last_reason = ""
        self._last_log = -math.inf

    def drop(self, reason: str, detail: str = "") -> None:
        """Count one drop; ``detail`` (e.g. the DecodeError text) is shown in the next log line."""
        with self._lock:
            self.totals[reason] = self.totals.get(reason, 0) + 1
            self._pending[reason] = self._pending.get(reason, 0) + 1
            self._last_reason = detail or reason
        self.flush()

    def flush(self, force: bool = False) -> bool:
        """Log pending counts if the interval has passed (or ``force``). Returns True if it logged."""
        with self._lock:
            now = self._clock()
            if not self._pending or (not force and now - self._last_log < self.interval):
                return False
            counts = ", ".join(f"{k}={v}" for k, v in sorted(self._pending.items()))
            last, self._pending, self._last_log = self._last_reason, {}, now
        self._log.warning("%s dropped %s (last: %s)", self.service, counts, last)
        return True

    @property
    def total(self) -> int:
        """All drops since creation."""
        with self._lock:
            return sum(self.totals.values())
