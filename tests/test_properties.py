"""Property-based bad input (hypothesis): decoding, the proxy's settings, scenario files.

Whatever arrives, the only outcome is a value or the one documented error type with a message;
never another exception, never a hang.
"""

from __future__ import annotations

import json
import math

import msgspec
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from teleop_lab.netem.service import parse_settings
from teleop_lab.shared.blocks.channel import ChannelParams
from teleop_lab.shared.codec import DecodeError, MessageDecoder, encode
from teleop_lab.shared.messages import MasterState, OperatorCommand, SlaveState
from teleop_lab.shared.scenario import ScenarioError, convert_scenario

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
DECODERS = [MessageDecoder(MasterState, 2), MessageDecoder(SlaveState, 2), MessageDecoder(OperatorCommand, 2)]

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)


def _valid_master(seq: int) -> bytes:
    z = [0.0, 0.0]
    return encode(MasterState(seq=seq, t_send=1.0, q=z, dq=z, ddq=z, tau_h=z, tau_f=z, f_h=z, f_e_echo=z, u=z))


@FAST
@given(st.binary(max_size=300))
def test_random_bytes_decode_or_raise_decode_error(payload: bytes) -> None:
    for dec in DECODERS:
        try:
            msg = dec.decode(payload)
        except DecodeError as exc:
            assert exc.kind in {"malformed", "schema", "version", "nonfinite", "length"} and str(exc)
        else:
            assert msg.version == 1


@FAST
@given(st.integers(0, 2**40), st.integers(0, 154), st.binary(min_size=1, max_size=4))
def test_truncated_or_corrupted_valid_messages(seq: int, cut: int, junk: bytes) -> None:
    good = _valid_master(seq)
    for payload in (good[:cut], good[:cut] + junk + good[cut:]):
        try:
            msg = DECODERS[0].decode(payload)
        except DecodeError:
            continue
        # What decodes is a full, finite message of the right shape, never a half one.
        assert len(msg.q) == 2 and all(math.isfinite(v) for v in msg.q)


@FAST
@given(json_values)
def test_netem_settings_accept_or_name_the_problem(value: object) -> None:
    current = ChannelParams(delay=0.1)
    try:
        text = json.dumps(value)
    except ValueError:
        return
    try:
        new = parse_settings(text, current)
    except ValueError as exc:
        assert str(exc)
        return
    assert new.delay >= 0 and new.jitter >= 0 and 0 <= new.loss <= 1


@FAST
@given(st.dictionaries(st.sampled_from(["duration", "dt", "seed", "channel", "slave", "wall", "observer", "extra"]),
                       json_values, max_size=4))
def test_scenario_data_loads_or_raises_one_line_scenario_error(data: dict) -> None:
    try:
        convert_scenario(data)
    except ScenarioError as exc:
        assert " = " in str(exc) and "\n" not in str(exc)


def test_a_valid_message_round_trips() -> None:
    msg = DECODERS[0].decode(_valid_master(7))
    assert msg.seq == 7 and msgspec.structs.asdict(msg)["q"] == [0.0, 0.0]
