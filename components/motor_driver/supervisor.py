"""One ODrive axis's life as the driver sees it: bring-up, confirmation, faults, recovery.

`AxisSupervisor` is a state machine fed with heartbeats and the time, that
answers with the CANSimple frames to send.  The policy:

- bring-up: Clear_Errors, then Set_Axis_State(CLOSED_LOOP_CONTROL); the axis is
  ready only once a heartbeat received after the request says closed loop with
  no error.  Without that within `confirm_s`, the attempt failed and is retried
  after a backoff that doubles from `retry_initial_s` up to `retry_max_s` (and
  goes back to `retry_initial_s` once the axis has stayed ready for
  `retry_max_s`).  An axis heard again after a silence is retried at once;
- an axis that reports an error, leaves closed loop, or is not heard for
  `heartbeat_timeout_s` is no longer ready (the driver then stops both wheels);
- recovery: errors in `auto_clear_mask` (a watchdog expiry after a bus outage,
  say) are cleared by the next bring-up attempt; any other error (a driver
  fault, an e-stop nobody here asked for...) latches a FAULT that only
  `reset()` — an explicit operator reset — releases;
- `estop()` and `stop()` park the axis (ESTOPPED, IDLE) until `reset()` or
  `start()`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from interfaces.odrive_can import AxisError, AxisState, ClearErrors, Frame, Heartbeat, SetAxisState


class AxisPhase(enum.StrEnum):
    WAITING = "waiting"  # before a bring-up attempt (at start, or backing off after a failure)
    BRINGING_UP = "bringing_up"  # requested closed loop, waiting for a heartbeat to confirm it
    READY = "ready"  # confirmed in closed loop, no error, heard recently
    FAULT = "fault"  # an error the driver does not clear by itself: needs reset()
    IDLE = "idle"  # stopped on request
    ESTOPPED = "estopped"  # e-stop latched: needs reset()


@dataclass(frozen=True)
class SupervisorPolicy:
    confirm_s: float = 1.0
    retry_initial_s: float = 0.5
    retry_max_s: float = 5.0
    heartbeat_timeout_s: float = 0.5
    auto_clear_mask: int = 0

    def __post_init__(self) -> None:
        if not (0 < self.retry_initial_s <= self.retry_max_s and self.confirm_s > 0
                and self.heartbeat_timeout_s > 0):
            raise ValueError(f"inconsistent supervisor policy {self}")


@dataclass(frozen=True)
class AxisStatus:
    node_id: int
    name: str
    phase: AxisPhase
    detail: str
    axis_state: int | None  # last heard; None if never heard
    axis_error: int
    heartbeat_age_s: float | None
    attempts: int


def describe_errors(mask: int) -> str:
    """ODrive error flags by name, unknown bits in hex: 'WATCHDOG_TIMER_EXPIRED|0x80000000'."""
    if mask == 0:
        return "no error"
    names = [flag.name for flag in AxisError if flag.value and mask & flag.value and flag.name]
    unknown = mask & ~sum(flag.value for flag in AxisError)
    if unknown:
        names.append(f"{unknown:#x}")
    return "|".join(names)


def describe_state(state: int | None) -> str:
    if state is None:
        return "never heard"
    try:
        return AxisState(state).name
    except ValueError:
        return f"state {state}"


class AxisSupervisor:
    def __init__(self, node_id: int, name: str, policy: SupervisorPolicy, now: float) -> None:
        self.node_id = node_id
        self.name = name
        self.policy = policy
        self._phase = AxisPhase.WAITING
        self._retry_at = now
        self._backoff = policy.retry_initial_s
        self._attempts = 0
        self._attempt_started = now
        self._ready_since = now
        self._last_heartbeat: Heartbeat | None = None
        self._last_heartbeat_time: float | None = None
        self._reason = "starting"

    # --- inputs -----------------------------------------------------------------------

    def on_heartbeat(self, heartbeat: Heartbeat, now: float) -> None:
        was_silent = not self._heard(now)
        self._last_heartbeat, self._last_heartbeat_time = heartbeat, now
        healthy = heartbeat.axis_error == 0 and heartbeat.axis_state == AxisState.CLOSED_LOOP_CONTROL
        if self._phase is AxisPhase.BRINGING_UP and healthy:
            self._phase = AxisPhase.READY
            self._ready_since = now
            self._reason = ""
        elif self._phase is AxisPhase.READY and not healthy:
            if heartbeat.axis_error:
                self._fail(now, f"reported {describe_errors(heartbeat.axis_error)}",
                           heartbeat.axis_error)
            else:
                self._fail(now, f"left closed loop ({describe_state(heartbeat.axis_state)})", 0)
        elif self._phase is AxisPhase.WAITING and was_silent and self._attempts:
            self._retry_at = now  # it is back: no reason to sit out the backoff

    def tick(self, now: float) -> list[Frame]:
        """Advance the time; the frames to send now (a bring-up attempt, or none)."""
        if self._phase is AxisPhase.READY:
            if not self._heard(now):
                self._fail(now, f"not heard for over {self.policy.heartbeat_timeout_s:g} s", 0)
            elif now - self._ready_since >= self.policy.retry_max_s:
                self._backoff = self.policy.retry_initial_s
        elif self._phase is AxisPhase.BRINGING_UP and now - self._attempt_started >= self.policy.confirm_s:
            heartbeat = self._last_heartbeat
            heard_since = self._last_heartbeat_time is not None and \
                self._last_heartbeat_time >= self._attempt_started
            if heartbeat is not None and heard_since and heartbeat.axis_error:
                self._fail(now, f"bring-up refused: {describe_errors(heartbeat.axis_error)}",
                           heartbeat.axis_error)
            elif heard_since and heartbeat is not None:
                self._fail(now, f"not in closed loop after {self.policy.confirm_s:g} s "
                                f"({describe_state(heartbeat.axis_state)})", 0)
            else:
                self._fail(now, f"no heartbeat within {self.policy.confirm_s:g} s of the request", 0)
        if self._phase is AxisPhase.WAITING and now >= self._retry_at:
            self._phase = AxisPhase.BRINGING_UP
            self._attempts += 1
            self._attempt_started = now
            return [ClearErrors(self.node_id),
                    SetAxisState(self.node_id, AxisState.CLOSED_LOOP_CONTROL)]
        return []

    def estop(self) -> None:
        self._phase = AxisPhase.ESTOPPED
        self._reason = "e-stop latched"

    def stop(self) -> list[Frame]:
        """Go idle and stay there until start() or reset()."""
        self._phase = AxisPhase.IDLE
        self._reason = "stopped"
        return [SetAxisState(self.node_id, AxisState.IDLE)]

    def start(self, now: float) -> None:
        """Bring up again after stop(); a latched FAULT or ESTOP stays (that needs reset())."""
        if self._phase is AxisPhase.IDLE:
            self._schedule_now(now)

    def reset(self, now: float) -> None:
        """The operator's reset: release a latched fault or e-stop and bring the axis up again."""
        if self._phase in (AxisPhase.FAULT, AxisPhase.ESTOPPED, AxisPhase.IDLE, AxisPhase.WAITING):
            self._backoff = self.policy.retry_initial_s
            self._schedule_now(now)

    # --- outputs ----------------------------------------------------------------------

    @property
    def phase(self) -> AxisPhase:
        return self._phase

    @property
    def ready(self) -> bool:
        return self._phase is AxisPhase.READY

    @property
    def last_heartbeat(self) -> Heartbeat | None:
        return self._last_heartbeat

    def heartbeat_age(self, now: float) -> float | None:
        return None if self._last_heartbeat_time is None else max(0.0, now - self._last_heartbeat_time)

    def status(self, now: float) -> AxisStatus:
        heartbeat = self._last_heartbeat
        detail = {
            AxisPhase.READY: "ready",
            AxisPhase.BRINGING_UP: f"bringing up (attempt {self._attempts})",
            AxisPhase.WAITING: (f"retrying after: {self._reason}"
                                if self._attempts else "waiting to bring up"),
            AxisPhase.FAULT: f"fault latched, needs reset: {self._reason}",
            AxisPhase.IDLE: "idle",
            AxisPhase.ESTOPPED: "e-stopped",
        }[self._phase]
        if not self._heard(now) and self._phase is not AxisPhase.READY:
            detail += "; never heard" if self._last_heartbeat_time is None else "; not heard"
        return AxisStatus(self.node_id, self.name, self._phase, detail,
                          None if heartbeat is None else heartbeat.axis_state,
                          0 if heartbeat is None else heartbeat.axis_error,
                          self.heartbeat_age(now), self._attempts)

    # --- internals --------------------------------------------------------------------

    def _heard(self, now: float) -> bool:
        return (self._last_heartbeat_time is not None
                and now - self._last_heartbeat_time <= self.policy.heartbeat_timeout_s)

    def _schedule_now(self, now: float) -> None:
        self._phase = AxisPhase.WAITING
        self._retry_at = now
        self._reason = "reset"

    def _fail(self, now: float, reason: str, errors: int) -> None:
        self._reason = reason
        if errors & ~self.policy.auto_clear_mask:
            self._phase = AxisPhase.FAULT
            return
        self._phase = AxisPhase.WAITING
        self._retry_at = now + self._backoff
        self._backoff = min(2.0 * self._backoff, self.policy.retry_max_s)
