"""python-can's socketcan interface and can-utils on a real vcan0.

Proves the bus the driver tests stand on: frames sent by python-can arrive, all
of them, in order and intact, at another python-can socket and at `candump`;
frames sent by `cansend` arrive at python-can.
"""

from __future__ import annotations

import queue
import re
import subprocess
import threading
from collections.abc import Iterator
from typing import IO

import can
import pytest

pytestmark = pytest.mark.vcan

FRAME_COUNT = 1000
# Standard ids of the numbered frames stay below 0x700, so these two are unambiguous.
PROBE_ID = 0x7FF
END_ID = 0x7FE
WAIT_S = 60.0

Frame = tuple[int, bool, bytes]  # arbitration id, extended id?, data

CANDUMP_LINE = re.compile(
    r"\((?P<stamp>\d+\.\d+)\) (?P<channel>\S+) (?P<id>[0-9A-F]{3}|[0-9A-F]{8})#(?P<data>(?:[0-9A-F]{2})*)"
)


def numbered_frame(index: int) -> can.Message:
    """Frame ``index`` of the burst: standard and extended ids alternate, lengths cycle 0..8."""
    extended = index % 2 == 1
    arbitration_id = 0x1ABC0000 + index if extended else index % 0x700
    data = bytes((index * 7 + k) & 0xFF for k in range(index % 9))
    return can.Message(arbitration_id=arbitration_id, is_extended_id=extended, data=data)


def frame_of(message: can.Message) -> Frame:
    return message.arbitration_id, message.is_extended_id, bytes(message.data)


def parse_candump_line(line: str, channel: str) -> Frame:
    """A frame from one line of ``candump -L`` (``(stamp) vcan0 123#DEADBEEF``)."""
    match = CANDUMP_LINE.fullmatch(line.strip())
    assert match is not None, f"not a candump -L line: {line!r}"
    assert match["channel"] == channel
    return int(match["id"], 16), len(match["id"]) == 8, bytes.fromhex(match["data"])


def lines_of(stream: IO[str]) -> queue.Queue[str]:
    """The lines of ``stream`` as they come, read by a background thread."""
    lines: queue.Queue[str] = queue.Queue()

    def read() -> None:
        for line in stream:
            lines.put(line)

    threading.Thread(target=read, daemon=True).start()
    return lines


def candump_frames(lines: queue.Queue[str], channel: str) -> Iterator[Frame]:
    while True:
        try:
            line = lines.get(timeout=WAIT_S)
        except queue.Empty:
            raise AssertionError(f"candump printed nothing for {WAIT_S:g} s") from None
        yield parse_candump_line(line, channel)


def wait_until_candump_listens(sender: can.BusABC, lines: queue.Queue[str], channel: str) -> None:
    """Send probe frames until candump shows one: it has no other sign of being ready."""
    for _ in range(int(WAIT_S / 0.1)):
        sender.send(can.Message(arbitration_id=PROBE_ID, is_extended_id=False, data=b"probe"))
        try:
            line = lines.get(timeout=0.1)
        except queue.Empty:
            continue
        assert parse_candump_line(line, channel)[0] == PROBE_ID
        return
    raise AssertionError(f"candump showed no probe frame within {WAIT_S:g} s")


def receive_until_end(bus: can.BusABC, into: list[can.Message]) -> None:
    while (message := bus.recv(timeout=WAIT_S)) is not None:
        if message.arbitration_id == END_ID and not message.is_extended_id:
            return
        if message.arbitration_id != PROBE_ID or message.is_extended_id:
            into.append(message)


def test_python_can_frames_arrive_complete_in_order_and_candump_captures_them(vcan_channel: str) -> None:
    sent = [numbered_frame(index) for index in range(FRAME_COUNT)]
    candump = subprocess.Popen(
        ["candump", "-L", vcan_channel], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert candump.stdout is not None
        lines = lines_of(candump.stdout)
        with (
            can.Bus(interface="socketcan", channel=vcan_channel) as sender,
            can.Bus(interface="socketcan", channel=vcan_channel) as receiver,
        ):
            wait_until_candump_listens(sender, lines, vcan_channel)
            received: list[can.Message] = []
            receiving = threading.Thread(target=receive_until_end, args=(receiver, received))
            receiving.start()
            for message in sent:
                sender.send(message, timeout=5.0)
            sender.send(can.Message(arbitration_id=END_ID, is_extended_id=False, data=b"end"))
            receiving.join(timeout=WAIT_S)
            assert not receiving.is_alive(), "the end frame never reached the receiving socket"

        dumped: list[Frame] = []
        for frame in candump_frames(lines, vcan_channel):
            if frame == (END_ID, False, b"end"):
                break
            if frame[:2] != (PROBE_ID, False):
                dumped.append(frame)
    finally:
        candump.terminate()
        candump.wait(timeout=10)

    expected = [frame_of(message) for message in sent]
    assert [frame_of(message) for message in received] == expected
    assert all(message.channel == vcan_channel for message in received)
    stamps = [message.timestamp for message in received]
    assert stamps == sorted(stamps)
    assert dumped == expected


def test_frames_from_cansend_reach_python_can(vcan_channel: str) -> None:
    commands = {
        "123#DEADBEEF": (0x123, False, bytes.fromhex("DEADBEEF")),
        "1ABCDEF0#0102030405060708": (0x1ABCDEF0, True, bytes(range(1, 9))),
        "7FF#": (0x7FF, False, b""),
    }
    with can.Bus(interface="socketcan", channel=vcan_channel) as receiver:
        for frame_text in commands:
            subprocess.run(["cansend", vcan_channel, frame_text], check=True, timeout=WAIT_S)
        received = [receiver.recv(timeout=WAIT_S) for _ in commands]
    assert all(message is not None for message in received)
    assert [frame_of(message) for message in received if message is not None] == list(commands.values())
