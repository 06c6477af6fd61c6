"""The CANSimple codec against the DBC and against hand-packed bytes (DESIGN.md §5)."""

from __future__ import annotations

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from interfaces import odrive_can as oc


def test_frame_ids_are_node_shifted_by_five() -> None:
    assert oc.frame_id(3, oc.Command.SET_INPUT_VEL) == (3 << 5) | 0x0D
    assert oc.split_frame_id(0x06D) == (3, 0x0D)
    with pytest.raises(ValueError):
        oc.frame_id(64, oc.Command.HEARTBEAT)


def test_layouts_match_the_protocol_little_endian() -> None:
    assert oc.encode(oc.SetInputVel(1, 2.5, 0.25)) == (0x2D, struct.pack("<ff", 2.5, 0.25))
    assert oc.encode(oc.SetAxisState(2, oc.AxisState.CLOSED_LOOP_CONTROL)) == (0x47, struct.pack("<I", 8))
    assert oc.encode(oc.Estop(1)) == (0x22, b"")
    assert oc.encode(oc.ClearErrors(1)) == (0x38, b"")
    heartbeat = struct.pack("<IBBBx", 0x800000, 8, 0, 1)
    assert oc.decode(0x21, heartbeat) == oc.Heartbeat(1, 0x800000, 8, 0, 1)
    assert oc.decode(0x29, struct.pack("<ff", -1.5, 0.5)) == oc.EncoderEstimates(1, -1.5, 0.5)


@pytest.mark.parametrize("frame", [
    oc.Heartbeat(5, 0, 1), oc.Estop(0), oc.SetAxisState(63, 1), oc.EncoderEstimates(7, 123.5, -4.0),
    oc.SetInputVel(9, -3.25, 0.0), oc.ClearErrors(4)])
def test_round_trip(frame: oc.Frame) -> None:
    assert oc.decode(*oc.encode(frame)) == frame


def test_non_finite_is_refused_both_ways() -> None:
    with pytest.raises(ValueError, match="finite"):
        oc.encode(oc.SetInputVel(1, math.nan))
    with pytest.raises(oc.CanFrameError, match="finite"):
        oc.decode(0x2D, struct.pack("<ff", math.inf, 0.0))


def test_bad_frames_are_rejected() -> None:
    with pytest.raises(oc.CanFrameError, match="command"):
        oc.decode(0x23, b"")  # cmd 0x03 unused
    with pytest.raises(oc.CanFrameError, match="bytes"):
        oc.decode(0x2D, b"\x00" * 4)
    with pytest.raises(oc.CanFrameError, match="extended"):
        oc.decode(0x2D, b"\x00" * 8, is_extended_id=True)


@settings(max_examples=2000, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_random_frames_decode_or_raise(arbitration_id: int, data: bytes) -> None:
    try:
        frame = oc.decode(arbitration_id, data)
    except oc.CanFrameError:
        return
    for value in vars(frame).values():
        assert not isinstance(value, float) or math.isfinite(value)
