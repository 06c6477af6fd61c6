"""Every message type round-trips, and every decoder survives fuzzing with DecodeError only."""

from __future__ import annotations

import math

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from interfaces import messages as m
from interfaces import wire
from tests.message_samples import samples

SAMPLES = samples()


def test_every_message_type_has_a_sample() -> None:
    assert set(SAMPLES) == set(m.MESSAGE_TYPES)


@pytest.mark.parametrize("message_type", m.MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_round_trip(message_type: type[msgspec.Struct]) -> None:
    message = SAMPLES[message_type]
    payload = wire.encode(message)
    decoded = wire.decode(payload, message_type, key="k", encoding=wire.encoding_for(message_type))
    assert decoded == message
    assert wire.message_type_for(wire.encoding_for(message_type)) is message_type


def test_encoding_names_the_type() -> None:
    assert wire.encoding_for(m.VelocityCommand) == "application/msgpack;objservo/VelocityCommand"
    assert wire.message_type_for("application/json") is None


def test_wrong_type_is_rejected_naming_key_and_problem() -> None:
    payload = wire.encode(SAMPLES[m.VelocityCommand])
    with pytest.raises(wire.DecodeError) as error:
        wire.decode(payload, m.ChainedState, key="objservo/r1/estimator/chained")
    assert "objservo/r1/estimator/chained" in str(error.value)
    assert "ChainedState" in str(error.value)
    with pytest.raises(wire.DecodeError, match="encoding"):
        wire.decode(payload, m.VelocityCommand, key="k", encoding=wire.encoding_for(m.ChainedState))


def test_missing_field_is_rejected() -> None:
    raw = msgspec.msgpack.encode({"type": "VelocityCommand", "header": {"stamp_ns": 1}, "v": 1.0})
    with pytest.raises(wire.DecodeError, match="omega"):
        wire.decode(raw, m.VelocityCommand, key="k")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_is_rejected_on_decode_and_refused_on_encode(bad: float) -> None:
    raw = msgspec.msgpack.encode({"type": "VelocityCommand", "header": {"stamp_ns": 1}, "v": bad,
                                  "omega": 0.0})
    with pytest.raises(wire.DecodeError, match="finite"):
        wire.decode(raw, m.VelocityCommand, key="k")
    with pytest.raises(wire.EncodeError, match="finite"):
        wire.encode(m.VelocityCommand(header=m.Header(stamp_ns=1), v=bad, omega=0.0))


def test_wrong_shapes_and_sizes_are_rejected() -> None:
    good = msgspec.to_builtins(SAMPLES[m.FeatureCorrespondences], builtin_types=(bytes,))
    three = dict(good, pixels=[(1.0, 2.0, 3.0), (1.0, 2.0, 3.0)])
    with pytest.raises(wire.DecodeError, match="length 2"):
        wire.decode(msgspec.msgpack.encode(three), m.FeatureCorrespondences, key="k")
    ragged = dict(good, pixels=good["pixels"][:1])
    with pytest.raises(wire.DecodeError, match="one length"):
        wire.decode(msgspec.msgpack.encode(ragged), m.FeatureCorrespondences, key="k")
    huge = dict(good, reference_indices=list(range(m.MAX_POINTS + 1)))
    with pytest.raises(wire.DecodeError, match="length"):
        wire.decode(msgspec.msgpack.encode(huge), m.FeatureCorrespondences, key="k")
    image = msgspec.to_builtins(SAMPLES[m.Image], builtin_types=(bytes,))
    short = dict(image, data=image["data"][:-1])
    with pytest.raises(wire.DecodeError, match="needs 36"):
        wire.decode(msgspec.msgpack.encode(short), m.Image, key="k")
    with pytest.raises(wire.DecodeError, match="exceeds"):
        wire.decode(b"\x00" * (wire.MAX_PAYLOAD_BYTES + 1), m.Image, key="k")


def _all_floats_finite(value: object) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_all_floats_finite(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return all(_all_floats_finite(v) for v in value)
    return True


_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20), st.binary(max_size=40),
)
_values = st.recursive(_leaf, lambda inner: st.one_of(
    st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12)


def _paths(value: object, prefix: tuple = ()) -> list[tuple]:
    paths = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            paths += _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value[:3]):
            paths += _paths(v, prefix + (i,))
    return paths


def _replace(value: object, path: tuple, new: object) -> object:
    if not path:
        return new
    head, rest = path[0], path[1:]
    if isinstance(value, dict):
        return {k: (_replace(v, rest, new) if k == head else v) for k, v in value.items()}
    assert isinstance(value, list)
    return [(_replace(v, rest, new) if i == head else v) for i, v in enumerate(value)]


def _fuzz_payloads(message_type: type[msgspec.Struct]) -> st.SearchStrategy[bytes]:
    valid = msgspec.to_builtins(SAMPLES[message_type], builtin_types=(bytes,))
    valid_bytes = msgspec.msgpack.encode(valid)
    paths = _paths(valid)
    mutated = st.builds(
        lambda path, new: msgspec.msgpack.encode(_replace(valid, path, new)),
        st.sampled_from(paths), _values)
    dropped = st.sampled_from([p for p in paths if len(p) == 1]).map(
        lambda p: msgspec.msgpack.encode({k: v for k, v in valid.items() if k != p[0]}))
    truncated = st.integers(min_value=0, max_value=len(valid_bytes) - 1).map(lambda n: valid_bytes[:n])
    flipped = st.tuples(st.integers(0, len(valid_bytes) - 1), st.integers(0, 255)).map(
        lambda t: valid_bytes[: t[0]] + bytes([t[1]]) + valid_bytes[t[0] + 1:])
    return st.one_of(st.binary(max_size=200), mutated, dropped, truncated, flipped)


@pytest.mark.parametrize("message_type", m.MESSAGE_TYPES, ids=lambda t: t.__name__)
def test_fuzzed_payloads_decode_or_raise_decode_error(message_type: type[msgspec.Struct]) -> None:
    @settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(_fuzz_payloads(message_type))
    def check(payload: bytes) -> None:
        try:
            message = wire.decode(payload, message_type, key="fuzz")
        except wire.DecodeError as error:
            assert error.key == "fuzz" and error.problem
            return
        # Whatever got through is a well-formed message: finite, and sendable again.
        assert isinstance(message, message_type)
        assert _all_floats_finite(msgspec.to_builtins(message))
        wire.encode(message)

    check()


def test_numpy_scalars_are_sent_as_numbers_and_nan_still_refused() -> None:
    import numpy as np

    message = m.VelocityCommand(header=m.Header(stamp_ns=1), v=np.float64(0.5), omega=np.float32(-0.25))
    decoded = wire.decode(wire.encode(message), m.VelocityCommand)
    assert decoded.v == 0.5 and decoded.omega == -0.25 and type(decoded.v) is float
    with pytest.raises(wire.EncodeError, match="finite"):
        wire.encode(m.VelocityCommand(header=m.Header(stamp_ns=1), v=np.float64("nan"), omega=0.0))
    with pytest.raises(wire.EncodeError, match="cannot encode"):
        wire.encode(m.VelocityCommand(header=m.Header(stamp_ns=1), v=object(), omega=0.0))  # type: ignore[arg-type]


@pytest.mark.parametrize("message_type", [t for t in m.MESSAGE_TYPES if "header" in t.__struct_fields__],
                         ids=lambda t: t.__name__)
def test_decode_header_reads_the_header_alone_and_checks_the_type(message_type: type[msgspec.Struct]) -> None:
    message = SAMPLES[message_type]
    payload = wire.encode(message)
    assert wire.decode_header(payload, message_type) == message.header
    other = m.Image if message_type is not m.Image else m.WheelCommand
    with pytest.raises(wire.DecodeError, match="invalid"):
        wire.decode_header(payload, other)
    with pytest.raises(wire.DecodeError):
        wire.decode_header(b"\xc1garbage", message_type)
