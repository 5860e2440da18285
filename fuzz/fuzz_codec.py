"""Fuzz target: the control streams' decoders (shared/codec.py).

Every payload must give a valid message or :class:`DecodeError` (the documented, counted drop);
a decoded message must be what a service may act on: the schema version, finite floats, vectors of
the declared length. Run through ``fuzz/run.py`` (seeds, bounds) or directly with libFuzzer flags:
``python fuzz/fuzz_codec.py -runs=10000 CORPUS_DIR``.
"""

from __future__ import annotations

import math
import sys

import atheris

# Instrument only our code: coverage feedback comes from the Python validation after msgspec's
# (compiled, uninstrumented) parse; numpy/msgspec would only slow every run.
with atheris.instrument_imports(include=["teleop_lab.shared"]):
    from teleop_lab.shared.codec import TASK_FIELDS, DecodeError, MessageDecoder, peek_header
    from teleop_lab.shared.messages import SCHEMA_VERSION, MasterState, OperatorCommand, SlaveState

N = 2  # the paper's 2-DOF arms: what the services decode with
DECODERS = [MessageDecoder(cls, n) for cls in (MasterState, SlaveState, OperatorCommand) for n in (N, None)]
KINDS = {"malformed", "schema", "version", "nonfinite", "length"}


def check(dec: MessageDecoder, msg: object) -> None:
    """What passed the decoder must be safe to act on (else: an AssertionError, a finding)."""
    assert msg.version == SCHEMA_VERSION
    for name in dec._floats:
        assert math.isfinite(getattr(msg, name)), name
    for name, _, may_be_empty in dec._vectors:
        v = getattr(msg, name)
        n = dec.m if name in TASK_FIELDS else dec.n  # its own reading of the lengths, not the decoder's
        assert n is None or len(v) == n or (may_be_empty and not v), name
        assert all(math.isfinite(x) for x in v), name


def TestOneInput(data: bytes) -> None:  # noqa: N802 - the name atheris looks for
    for dec in DECODERS:
        try:
            msg = dec.decode(data)
        except DecodeError as exc:
            assert exc.kind in KINDS and str(exc), exc  # the documented error, with a reason
        else:
            check(dec, msg)
    try:
        peek_header(data)  # the proxy's header read: same rule
    except DecodeError:
        pass


if __name__ == "__main__":
    atheris.Setup(sys.argv, TestOneInput)
    atheris.Fuzz()
