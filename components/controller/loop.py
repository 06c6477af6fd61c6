"""The controller component's core: when to run the parking law, and when to stop.

The parking laws (paper.py, practical.py, ...) map one pose to one command.
Around them a robot needs rules the paper does not state, kept here, pure and
clocked by the caller so they can be tested without middleware:

- no pose yet → IDLE, zero;
- the newest pose is older than `max_pose_age_s` (wall clock since it was
  received: the estimator died, frames stopped) → STALE, zero;
- the estimator says the object is lost (too few matches, no valid pose) → LOST, zero;
- when poses come back after STALE or LOST, the law restarts from a clean state
  (its filters must not mix the old goal with the new one);
- otherwise the law runs once per new pose, with dt from the poses' own stamps
  (camera time: simulation time in simulation, the host clock on a robot), so
  the law's acceleration limits act in the robot's time even when a simulation
  runs faster than real time;
- between poses the last command is held; it is re-sent at the node's tick so the
  motor driver's command timeout stays fed only while poses are fresh.

A moved object simply moves the goal: the pose is relative to the object, and the
practical law's gate resets its filter on a jump; once PARKED the law holds zero
and restarts by itself when the pose leaves its tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

from components.controller.base import STOP, Command, Controller, ControllerInputError
from interfaces.frames import RelativePose
from interfaces.messages import ControllerMode


@dataclass(frozen=True)
class PoseSample:
    """What the loop needs from one RelativePoseEstimate."""

    pose: RelativePose
    valid: bool
    camera_stamp_ns: int  # the camera frame it derives from
    received_s: float  # caller's monotonic clock when it arrived
    detail: str = ""


@dataclass(frozen=True)
class Decision:
    command: Command
    mode: ControllerMode
    detail: str
    camera_stamp_ns: int  # of the pose the command derives from (0: none)
    new: bool  # True when the law ran on a new pose this tick


@dataclass(frozen=True)
class LoopTiming:
    max_pose_age_s: float = 0.25
    # dt from camera stamps is clamped to this range (a dropped frame doubles dt;
    # a stamp glitch must not make the law take a huge step).
    min_dt_s: float = 1e-3
    max_dt_s: float = 0.2
    nominal_dt_s: float = 1.0 / 30.0

    def __post_init__(self) -> None:
        if not (0 < self.min_dt_s <= self.nominal_dt_s <= self.max_dt_s and self.max_pose_age_s > 0):
            raise ValueError(f"inconsistent loop timing: {self}")


class ControlLoop:
    def __init__(self, law: Controller, timing: LoopTiming = LoopTiming()) -> None:
        self.law = law
        self.timing = timing
        self._latest: PoseSample | None = None
        self._used_stamp: int | None = None
        self._last_command = STOP
        self._last_mode = ControllerMode.IDLE
        self._interrupted = True  # the law starts (and restarts) from reset()

    def on_pose(self, sample: PoseSample) -> None:
        if self._latest is not None and sample.camera_stamp_ns < self._latest.camera_stamp_ns:
            return  # out of order: an older frame's pose never replaces a newer one
        self._latest = sample

    def tick(self, now_s: float) -> Decision:
        sample = self._latest
        if sample is None:
            return self._hold_still(ControllerMode.IDLE, "no pose received yet", 0)
        if now_s - sample.received_s > self.timing.max_pose_age_s:
            age = now_s - sample.received_s
            return self._hold_still(ControllerMode.STALE, f"newest pose is {age:.2f} s old", 0)
        if not sample.valid:
            return self._hold_still(ControllerMode.LOST, sample.detail or "object lost",
                                    sample.camera_stamp_ns)
        if sample.camera_stamp_ns == self._used_stamp:
            return Decision(self._last_command, self._last_mode, "holding until the next pose",
                            sample.camera_stamp_ns, new=False)
        if self._interrupted:
            self.law.reset()
            dt = self.timing.nominal_dt_s
            self._interrupted = False
        else:
            assert self._used_stamp is not None
            dt = (sample.camera_stamp_ns - self._used_stamp) * 1e-9
            dt = min(max(dt, self.timing.min_dt_s), self.timing.max_dt_s)
        try:
            command = self.law.step(sample.pose, dt)
        except ControllerInputError as error:
            return self._hold_still(ControllerMode.LOST, f"pose rejected by the law: {error}",
                                    sample.camera_stamp_ns)
        self._used_stamp = sample.camera_stamp_ns
        self._last_command = command
        self._last_mode = self.law.mode
        return Decision(command, self._last_mode, "", sample.camera_stamp_ns, new=True)

    def _hold_still(self, mode: ControllerMode, detail: str, stamp: int) -> Decision:
        self._interrupted = True
        self._last_command = STOP
        self._last_mode = mode
        return Decision(STOP, mode, detail, stamp, new=False)
