"""Two (or more) ODrive axes as the motor driver sees them on the CAN bus: ODrive CANSimple, emulated.

A pure state machine, no socket: the shell feeds it every received frame with
`handle(frame, wall_now)` and sends what `due_frames(wall_now)` returns.  Frames
are encoded and decoded only through interfaces/odrive_can.py (the DBC).

What is emulated (firmware 0.6 behaviour, DESIGN.md §5):
- Set_Axis_State: IDLE always succeeds; CLOSED_LOOP_CONTROL succeeds unless an
  error is active (then the axis stays idle, procedure_result DISARMED); other
  states (calibrations...) are not emulated: counted, ignored.  Entering closed
  loop zeroes the velocity input and feeds the watchdog.
- Set_Input_Vel: the velocity input [turns/s at the motor] becomes the motor's
  setpoint, only in closed loop (otherwise counted and ignored); it feeds the
  watchdog.  torque_ff is accepted and ignored (a velocity loop here).
- Watchdog: in closed loop, no Set_Input_Vel for watchdog_timeout_s (wall time)
  → error WATCHDOG_TIMER_EXPIRED, axis idle, motor setpoint 0.  0 disables it.
- Estop → error ESTOP_REQUESTED, idle, setpoint 0.  Clear_Errors clears errors
  (the axis stays idle until asked for closed loop again).
- Heartbeat every heartbeat_period_s (error, state, procedure result,
  trajectory_done = 1), Get_Encoder_Estimates every encoder_period_s (wall
  time); an RTR request for either is answered at once.
- An idle axis does not drive its motor: its setpoint is 0 (the model then
  slows the motor with its own lag; a real idle motor would coast).
- Frames for other node ids are not ours: ignored.  Frames on our ids that do
  not decode (wrong length, extended id, unknown command, non-finite float),
  and axis-to-host frames sent to us, are counted and ignored.

Time is wall time in seconds (any monotonic clock), passed in by the caller.
"""

from __future__ import annotations

import enum
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

from interfaces import odrive_can as oc
from interfaces.odrive_can import AxisError, AxisState


class ProcedureResult(enum.IntEnum):
    """ODrive 0.6 ProcedureResult values the emulation reports."""

    SUCCESS = 0
    BUSY = 1
    CANCELLED = 2
    DISARMED = 3


class RawFrame(NamedTuple):
    """A CAN frame as the bus hands it over (python-can's Message, without python-can)."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool = False
    is_remote_frame: bool = False


class VelocityMotor(Protocol):
    """What an axis drives: sim.robot.Motor."""

    setpoint_turns_s: float
    velocity_turns_s: float
    position_turns: float


@dataclass(frozen=True)
class AxisTiming:
    heartbeat_period_s: float = 0.1
    encoder_period_s: float = 0.01
    watchdog_timeout_s: float = 0.5  # 0: no watchdog

    def __post_init__(self) -> None:
        for name in ("heartbeat_period_s", "encoder_period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive, got {value}")
        if not (math.isfinite(self.watchdog_timeout_s) and self.watchdog_timeout_s >= 0.0):
            raise ValueError(f"watchdog_timeout_s must be >= 0, got {self.watchdog_timeout_s}")


class _Schedule:
    """A periodic send time: due at start, start + period, ...; skips (and counts) missed periods."""

    def __init__(self, period_s: float, start_s: float) -> None:
        self.period_s = period_s
        self.next_s = start_s
        self.skipped = 0

    def take(self, now_s: float) -> bool:
        if now_s < self.next_s:
            return False
        self.next_s += self.period_s
        if self.next_s <= now_s:  # more than one period late: resynchronise, do not burst
            missed = int((now_s - self.next_s) // self.period_s) + 1
            self.skipped += missed
            self.next_s += missed * self.period_s
        return True


class EmulatedAxis:
    """One ODrive axis (node id) driving one motor."""

    def __init__(self, node_id: int, motor: VelocityMotor, timing: AxisTiming, wall_now: float,
                 *, max_velocity_turns_s: float = math.inf) -> None:
        if not 0 <= node_id <= oc.MAX_NODE_ID:
            raise ValueError(f"node id {node_id} is outside 0..{oc.MAX_NODE_ID}")
        self.node_id = node_id
        self.motor = motor
        self.timing = timing
        self.max_velocity_turns_s = max_velocity_turns_s
        self.state = AxisState.IDLE
        self.error = AxisError.NONE
        self.procedure_result = ProcedureResult.SUCCESS
        self.input_vel_turns_s = 0.0
        self.last_feed_s = wall_now
        self.counters: Counter[str] = Counter()
        self._heartbeat = _Schedule(timing.heartbeat_period_s, wall_now)
        self._encoder = _Schedule(timing.encoder_period_s, wall_now)
        self.motor.setpoint_turns_s = 0.0

    # --- commands ------------------------------------------------------------------

    def handle(self, frame: oc.Frame, wall_now: float) -> None:
        """Apply one decoded host command (the frame's node id must be this axis')."""
        self.poll(wall_now)
        if isinstance(frame, oc.SetInputVel):
            self._set_input_vel(frame.velocity_turns_s, wall_now)
        elif isinstance(frame, oc.SetAxisState):
            self._set_axis_state(frame.requested_state, wall_now)
        elif isinstance(frame, oc.Estop):
            self.counters["estop"] += 1
            self._disarm(AxisError.ESTOP_REQUESTED)
        elif isinstance(frame, oc.ClearErrors):
            self.counters["clear_errors"] += 1
            self.error = AxisError.NONE
        else:  # Heartbeat / EncoderEstimates: axis-to-host frames, not commands
            self.counters["unexpected"] += 1

    def _set_input_vel(self, velocity: float, wall_now: float) -> None:
        if self.state is not AxisState.CLOSED_LOOP_CONTROL:
            self.counters["velocity_ignored"] += 1
            return
        self.counters["velocity"] += 1
        self.last_feed_s = wall_now
        limit = self.max_velocity_turns_s
        self.input_vel_turns_s = min(max(velocity, -limit), limit)
        self.motor.setpoint_turns_s = self.input_vel_turns_s

    def _set_axis_state(self, requested: int, wall_now: float) -> None:
        if requested == AxisState.IDLE:
            self.counters["state_idle"] += 1
            self._go_idle()
            self.procedure_result = ProcedureResult.SUCCESS
        elif requested == AxisState.CLOSED_LOOP_CONTROL:
            if self.error:
                self.counters["closed_loop_refused"] += 1
                self._go_idle()
                self.procedure_result = ProcedureResult.DISARMED
                return
            self.counters["state_closed_loop"] += 1
            if self.state is not AxisState.CLOSED_LOOP_CONTROL:
                self.input_vel_turns_s = 0.0
                self.motor.setpoint_turns_s = 0.0
            self.state = AxisState.CLOSED_LOOP_CONTROL
            self.last_feed_s = wall_now
            self.procedure_result = ProcedureResult.SUCCESS
        else:
            self.counters["state_unsupported"] += 1

    def _go_idle(self) -> None:
        self.state = AxisState.IDLE
        self.input_vel_turns_s = 0.0
        self.motor.setpoint_turns_s = 0.0

    def _disarm(self, error: AxisError) -> None:
        self.error |= error
        self._go_idle()
        self.procedure_result = ProcedureResult.DISARMED

    # --- time ----------------------------------------------------------------------

    def poll(self, wall_now: float) -> None:
        """Run the watchdog."""
        timeout = self.timing.watchdog_timeout_s
        if (self.state is AxisState.CLOSED_LOOP_CONTROL and timeout > 0.0
                and wall_now - self.last_feed_s > timeout):
            self.counters["watchdog_expired"] += 1
            self._disarm(AxisError.WATCHDOG_TIMER_EXPIRED)

    def heartbeat(self) -> oc.Heartbeat:
        return oc.Heartbeat(self.node_id, axis_error=int(self.error), axis_state=int(self.state),
                            procedure_result=int(self.procedure_result), trajectory_done=1)

    def encoder_estimates(self) -> oc.EncoderEstimates:
        return oc.EncoderEstimates(self.node_id, float(self.motor.position_turns),
                                   float(self.motor.velocity_turns_s))

    def due_frames(self, wall_now: float) -> list[oc.Frame]:
        self.poll(wall_now)
        frames: list[oc.Frame] = []
        if self._heartbeat.take(wall_now):
            frames.append(self.heartbeat())
        if self._encoder.take(wall_now):
            frames.append(self.encoder_estimates())
        return frames

    def next_due_s(self) -> float:
        """Wall time of the next periodic frame or watchdog deadline."""
        due = min(self._heartbeat.next_s, self._encoder.next_s)
        if self.state is AxisState.CLOSED_LOOP_CONTROL and self.timing.watchdog_timeout_s > 0.0:
            due = min(due, self.last_feed_s + self.timing.watchdog_timeout_s)
        return due

    @property
    def skipped_periods(self) -> int:
        return self._heartbeat.skipped + self._encoder.skipped


class OdriveEmulator:
    """The axes on one bus: decodes what arrives, dispatches by node id, encodes what is due."""

    def __init__(self, axes: Sequence[EmulatedAxis]) -> None:
        ids = [axis.node_id for axis in axes]
        if len(set(ids)) != len(ids):
            raise ValueError(f"node ids must differ, got {ids}")
        self.axes = {axis.node_id: axis for axis in axes}
        self.counters: Counter[str] = Counter()
        self.last_invalid = ""

    def handle(self, frame: RawFrame, wall_now: float) -> list[tuple[int, bytes]]:
        """Apply one received frame; returns frames to send at once (answers to RTR requests)."""
        node_id = frame.arbitration_id >> 5 if not frame.is_extended_id else -1
        axis = self.axes.get(node_id)
        if axis is None:
            if frame.is_extended_id and frame.arbitration_id >> 5 in self.axes:
                self._invalid(f"extended id {frame.arbitration_id:#x}")
            else:
                self.counters["other_node"] += 1
            return []
        if frame.is_remote_frame:
            return self._answer_remote(axis, frame.arbitration_id & 0x1F, wall_now)
        try:
            decoded = oc.decode(frame.arbitration_id, frame.data, is_extended_id=frame.is_extended_id)
        except oc.CanFrameError as error:
            self._invalid(str(error))
            return []
        self.counters["received"] += 1
        axis.handle(decoded, wall_now)
        return []

    def _answer_remote(self, axis: EmulatedAxis, cmd_id: int, wall_now: float) -> list[tuple[int, bytes]]:
        axis.poll(wall_now)
        if cmd_id == oc.Command.GET_ENCODER_ESTIMATES:
            self.counters["rtr_answered"] += 1
            return [oc.encode(axis.encoder_estimates())]
        if cmd_id == oc.Command.HEARTBEAT:
            self.counters["rtr_answered"] += 1
            return [oc.encode(axis.heartbeat())]
        self._invalid(f"node {axis.node_id}: remote request for command {cmd_id:#04x} not supported")
        return []

    def _invalid(self, reason: str) -> None:
        self.counters["invalid"] += 1
        self.last_invalid = reason

    def due_frames(self, wall_now: float) -> list[tuple[int, bytes]]:
        """Encoded (arbitration id, payload) of every periodic frame due by wall_now."""
        frames: list[tuple[int, bytes]] = []
        for axis in self.axes.values():
            frames.extend(oc.encode(frame) for frame in axis.due_frames(wall_now))
        return frames

    def next_due_s(self) -> float:
        return min(axis.next_due_s() for axis in self.axes.values())

    def all_counters(self) -> dict[str, int]:
        """Bus counters plus per-axis ones as `axis<id>.<name>`."""
        counters = dict(self.counters)
        for node_id, axis in self.axes.items():
            counters.update({f"axis{node_id}.{name}": value for name, value in axis.counters.items()})
            counters[f"axis{node_id}.skipped_periods"] = axis.skipped_periods
        return counters
