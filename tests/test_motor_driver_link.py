"""The CAN link survives its bus failing: open errors, send and receive errors, bus-off.

Faults are injected by a wrapper around python-can's in-process virtual bus
that raises what python-can raises when a SocketCAN interface is missing or
down; a fake clock drives the reopen backoff.
"""

from __future__ import annotations

import itertools

import can
import pytest

from components.motor_driver.can_link import (
    CAN_ERR_BUSOFF,
    CAN_ERR_CRTL,
    CanLink,
    LinkState,
    describe_error_frame,
    to_message,
)
from components.motor_driver.config import CanSection
from interfaces import odrive_can as oc

_channels = itertools.count()


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


class Faults:
    """What the next bus operations do; shared by every bus the factory made."""

    def __init__(self) -> None:
        self.open_error: Exception | None = None
        self.send_error: Exception | None = None
        self.recv_error: Exception | None = None
        self.opens = 0
        self.open_times: list[float] = []
        self.sent: list[can.Message] = []  # every frame sent through any bus made


class FlakyBus:
    def __init__(self, inner: can.BusABC, faults: Faults) -> None:
        self.inner, self.faults, self.closed = inner, faults, False

    def send(self, message: can.Message, timeout: float | None = None) -> None:
        if self.faults.send_error is not None:
            raise self.faults.send_error
        self.inner.send(message, timeout)
        self.faults.sent.append(message)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.faults.recv_error is not None:
            raise self.faults.recv_error
        return self.inner.recv(timeout)

    def shutdown(self) -> None:
        self.closed = True
        self.inner.shutdown()


@pytest.fixture()
def rig():  # noqa: ANN201
    channel = f"link-{next(_channels)}"
    faults, clock = Faults(), Clock()
    buses: list[FlakyBus] = []

    def factory() -> FlakyBus:
        faults.opens += 1
        faults.open_times.append(clock.now)
        if faults.open_error is not None:
            raise faults.open_error
        bus = FlakyBus(can.Bus(interface="virtual", channel=channel), faults)
        buses.append(bus)
        return bus

    section = CanSection(interface="virtual", channel=channel, reopen_initial_s=0.2, reopen_max_s=1.0)
    link = CanLink(section, factory=factory, clock=clock)  # type: ignore[arg-type]
    peer = can.Bus(interface="virtual", channel=channel)
    yield link, faults, clock, peer, buses
    link.close()
    peer.shutdown()


def heartbeat_message() -> can.Message:
    return to_message(oc.Heartbeat(0, 0, 8))


def test_frames_flow_both_ways_and_the_link_comes_up(rig) -> None:  # noqa: ANN001
    link, _faults, _clock, peer, _ = rig
    assert link.status().state is LinkState.DOWN and "not opened" in link.status().detail
    assert link.receive(0.0) is None
    assert link.status().state is LinkState.PROBING
    assert link.send(to_message(oc.SetInputVel(1, 2.5)))
    assert link.status().up and link.status().detail == ""
    received = peer.recv(timeout=1.0)
    assert received is not None and oc.decode(received.arbitration_id, bytes(received.data)) == oc.SetInputVel(1, 2.5)
    peer.send(heartbeat_message())
    message = link.receive(1.0)
    assert message is not None and message.arbitration_id == 0x01
    assert link.frames_sent == 1 and link.frames_received == 1


def test_an_interface_that_cannot_be_opened_is_retried_with_backoff(rig) -> None:  # noqa: ANN001
    link, faults, clock, _peer, _ = rig
    faults.open_error = OSError(19, "No such device")
    for _ in range(400):
        link.receive(0.0)
        clock.now += 0.01
    status = link.status()
    assert status.state is LinkState.DOWN and "cannot open" in status.detail and "No such device" in status.detail
    assert status.faults == 1  # one fault, however many failed reopens
    gaps = [round(b - a, 2) for a, b in zip(faults.open_times, faults.open_times[1:])]
    assert gaps[:3] == [0.2, 0.4, 0.8] and set(gaps[3:]) == {1.0}
    assert not link.send(to_message(oc.Estop(0)))
    faults.open_error = None
    clock.now += 1.0
    link.receive(0.0)
    assert link.send(to_message(oc.Estop(0))) and link.status().up


def test_a_send_failure_takes_the_link_down_and_a_reopen_brings_it_back(rig) -> None:  # noqa: ANN001
    link, faults, clock, peer, buses = rig
    link.receive(0.0)
    assert link.send(to_message(oc.Estop(0)))
    faults.send_error = can.CanOperationError("Failed to transmit: Network is down", 100)
    assert not link.send(to_message(oc.Estop(0)))
    status = link.status()
    assert status.state is LinkState.DOWN and "Network is down" in status.detail and status.faults == 1
    assert not link.send(to_message(oc.Estop(0)))  # no retry storm while the fault is pending
    link.receive(0.0)  # the receive thread closes the failed bus
    assert buses[0].closed
    faults.send_error = None
    clock.now += 0.25
    link.receive(0.0)  # ... and reopens it after the backoff
    assert faults.opens == 2 and link.status().state is LinkState.PROBING
    peer.send(heartbeat_message())
    assert link.receive(1.0) is not None and link.status().up


def test_a_receive_failure_takes_the_link_down(rig) -> None:  # noqa: ANN001
    link, faults, clock, _peer, buses = rig
    link.receive(0.0)
    link.send(to_message(oc.Estop(0)))
    faults.recv_error = can.CanOperationError("Failed to receive: Network is down", 100)
    assert link.receive(0.0) is None
    assert link.status().state is LinkState.DOWN and "receive failed" in link.status().detail
    assert buses[0].closed


def test_error_frames_are_reported_and_bus_off_is_a_fault(rig) -> None:  # noqa: ANN001
    link, _faults, clock, peer, _ = rig
    link.receive(0.0)
    link.send(to_message(oc.Estop(0)))
    passive = can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True, data=bytes([0, 0x20, 0, 0, 0, 0, 0, 0]))
    peer.send(passive)
    assert link.receive(1.0) is None  # error frames are not data
    status = link.status()
    assert status.up and status.recent_bus_errors == "controller problem (tx passive)" and link.error_frames == 1
    clock.now += 5.0
    assert link.status().recent_bus_errors == ""
    peer.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)))
    link.receive(1.0)
    assert link.status().state is LinkState.DOWN and "bus-off" in link.status().detail


def test_error_frames_in_words() -> None:
    assert describe_error_frame(0x040, bytes(8)) == "bus-off"
    assert describe_error_frame(0x024, bytes([0, 0x08, 0, 0, 0, 0, 0, 0])) == "controller problem (tx warning), no ACK"
