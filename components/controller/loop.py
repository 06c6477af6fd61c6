"""The controller component's core: when to run the parking law, and when to stop.

The parking laws (paper.py, practical.py, ...) map one pose to one command.
Around them a robot needs rules the paper does not state, kept here, pure and
clocked by the caller so they can be tested without middleware:

- no pose yet → IDLE, zero;
- the newest pose is older than `max_pose_age_s` (wall clock since it was
  received: the estimator died, frames stopped) → STALE, zero;
- the estimator says the object is lost (too few matches, no valid pose) → LOST, zero
  at once; then, with a `SearchParameters`, the search of search.py: after `wait_s`
  SEARCHING (turn towards the last sighting, back off), and after its bounds FAILED,
  zero, with the reason in the detail.  The robot's motion since the last sighting
  comes from the motor driver's odometry (`on_odometry`), or, when none arrives, from
  integrating the commands the loop gave;
- when poses come back after LOST, or after STALE that lasted longer than
  `stale_reset_s`, the law restarts from a clean state (its filters must not mix the old
  goal with the new one); after a shorter STALE (a loaded machine delays a pose or two)
  the law is told when the robot was stopped (`halt`, if it has one) and keeps its
  estimate, so a hiccup is not a new acquisition; the robot stops at once, and the mode
  reads STALE once it lasts `stale_dwell_s`;
- otherwise the law runs once per new pose, with dt from the poses' own stamps
  (camera time: simulation time in simulation, the host clock on a robot), so
  the law's acceleration limits act in the robot's time even when a simulation
  runs faster than real time;
- the law's pose filter predicts from one pose to the next with the robot's motion between their
  camera stamps as the wheel odometry measured it (odometry.py; the driver's samples are stamped on
  the same clock), and with the commands it sent when the odometry does not cover that stretch (no
  driver, or its newest sample more than `ODOMETRY_CLOCK_TOLERANCE_S` from the pose's stamp on the
  odometry's clock, whose offset from the camera's `ClockOffset` estimates when they differ);
- between poses the last command is held; it is re-sent at the node's tick so the
  motor driver's command timeout stays fed only while poses are fresh.

A moved object simply moves the goal: the pose is relative to the object, and the
practical law's gate resets its filter on a jump; once PARKED the law holds zero
and restarts by itself when the pose leaves its tolerance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from components.controller.base import STOP, Command, Controller, ControllerInputError
from components.controller.kinematics import integrate_unicycle
from components.controller.odometry import ClockOffset, OdometryHistory, OdometrySample
from components.controller.search import Search, SearchParameters, SearchPhase
from components.controller.view import ViewModel
from interfaces.frames import Pose2D, RelativePose
from interfaces.messages import ControllerMode


@dataclass(frozen=True)
class PoseSample:
    """What the loop needs from one RelativePoseEstimate."""

    pose: RelativePose
    valid: bool
    camera_stamp_ns: int  # the camera frame it derives from
    received_s: float  # caller's monotonic clock when it arrived
    detail: str = ""
    covariance: tuple[float, ...] | None = None  # the estimator's 3×3 (θ, t_x, t_y), row-major


@dataclass(frozen=True)
class Decision:
    command: Command
    mode: ControllerMode
    detail: str
    camera_stamp_ns: int  # of the pose the command derives from (0: none)
    new: bool  # True when the law ran on a new pose this tick
    acted_on: RelativePose | None = None  # the pose the law acted on (its filtered estimate), when new
    moved: Pose2D | None = None  # the odometry's motion since the previous pose the law was given, when new


@dataclass(frozen=True)
class LoopTiming:
    max_pose_age_s: float = 0.25
    # dt from camera stamps is clamped to this range (a stamp glitch must not make the law take a huge
    # step) — but no lower than stale_reset_s: frames dropped before the estimator make real gaps
    # (0.5 s at 10 Hz was seen), and a filter that predicts a shorter time than the robot moved
    # rejects the next true pose (it did, by 11 cm).
    min_dt_s: float = 1e-3
    max_dt_s: float = 1.0
    nominal_dt_s: float = 1.0 / 30.0
    stale_reset_s: float = 1.0
    stale_dwell_s: float = 0.5

    def __post_init__(self) -> None:
        if not (0 < self.min_dt_s <= self.nominal_dt_s <= self.max_dt_s and self.max_pose_age_s > 0):
            raise ValueError(f"inconsistent loop timing: {self}")


_SEARCH_MODE = {SearchPhase.WAITING: ControllerMode.LOST, SearchPhase.TURNING: ControllerMode.SEARCHING,
                SearchPhase.BACKING_OFF: ControllerMode.SEARCHING, SearchPhase.FAILED: ControllerMode.FAILED}
ODOMETRY_MAX_AGE_S = 0.5
# The newest odometry sample and a pose's camera stamp, one clock: a pose arrives within max_pose_age_s of
# its frame, so a wider gap means the clocks differ (a simulation run faster than real time, a replay).
ODOMETRY_CLOCK_TOLERANCE_S = 0.25


class ControlLoop:
    def __init__(self, law: Controller, timing: LoopTiming = LoopTiming(),
                 search: SearchParameters | None = None, object_in_goal: tuple[float, float] = (1.5, 0.0),
                 view: ViewModel | None = None) -> None:
        self.law = law
        self.view = view  # the taught points and the image: was the object in view when it was lost?
        self.timing = timing
        self.search_params = search
        self.object_in_goal = object_in_goal
        self._latest: PoseSample | None = None
        self._used_stamp: int | None = None
        self._last_command = STOP
        self._last_mode = ControllerMode.IDLE
        self._interrupted = True  # the law starts (and restarts) from reset()
        self._sighting: RelativePose | None = None
        self._odometry: Pose2D | None = None
        self._odometry_s = -math.inf
        self._odometry_at_sighting: Pose2D | None = None
        self.odometry_history = OdometryHistory()
        self.clock_offset = ClockOffset()
        self._reckoned = Pose2D(0.0, 0.0, 0.0)  # the loop's own dead reckoning of its commands
        self._reckoned_at_sighting = self._reckoned
        self._reckoned_s: float | None = None
        self.search: Search | None = None
        self.searches = 0
        self._stale_since: float | None = None
        self._upstream_gone: str | None = None

    def on_odometry(self, pose: Pose2D, received_s: float, stamp_ns: int | None = None, v: float = 0.0,
                    omega: float = 0.0) -> None:
        """The motor driver's odometry (its odom frame; only differences are used); with its header's
        stamp it also measures the motion between poses for the law's filter."""
        self._odometry, self._odometry_s = pose, received_s
        if stamp_ns is not None:
            self.odometry_history.add(OdometrySample(stamp_ns, pose, v, omega))
            self.clock_offset.odometry_arrived(stamp_ns, received_s)

    def _measured_motion(self, since_ns: int, until_ns: int) -> Pose2D | None:
        """The odometry's motion between two camera stamps, read on the odometry's clock (odometry.py
        ClockOffset: one clock on a robot; the simulator's camera clock stands still when it slips)."""
        offset = self.clock_offset.offset_ns()
        newest = self.odometry_history.newest_ns
        if offset is None or newest is None or abs(newest - (until_ns + offset)) > ODOMETRY_CLOCK_TOLERANCE_S * 1e9:
            return None
        return self.odometry_history.motion_between(since_ns + offset, until_ns + offset)

    def on_pose(self, sample: PoseSample) -> None:
        if self._latest is not None and sample.camera_stamp_ns < self._latest.camera_stamp_ns:
            return  # out of order: an older frame's pose never replaces a newer one
        self._latest = sample
        self._upstream_gone = None
        self.clock_offset.pose_arrived(sample.camera_stamp_ns, sample.received_s)

    def on_upstream_gone(self, component: str) -> None:
        """A component the poses come from has ended (its liveliness token went): the newest pose is
        stale now, not max_pose_age_s from now — the wheels stop at once."""
        self._upstream_gone = component

    def tick(self, now_s: float) -> Decision:
        self._reckon(now_s)
        decision = self._decide(now_s)
        self._last_command = decision.command
        return decision

    def _reckon(self, now_s: float) -> None:
        if self._reckoned_s is not None:
            dt = min(max(now_s - self._reckoned_s, 0.0), self.timing.max_dt_s)
            self._reckoned = integrate_unicycle(self._reckoned, self._last_command, dt)
        self._reckoned_s = now_s

    def _moved_since_sighting(self, now_s: float) -> Pose2D:
        if (self._odometry is not None and self._odometry_at_sighting is not None
                and now_s - self._odometry_s <= ODOMETRY_MAX_AGE_S):
            return self._odometry.relative_to(self._odometry_at_sighting)
        return self._reckoned.relative_to(self._reckoned_at_sighting)

    def _decide(self, now_s: float) -> Decision:
        sample = self._latest
        if sample is None:
            return self._hold_still(ControllerMode.IDLE, "no pose received yet", 0)
        if now_s - sample.received_s > self.timing.max_pose_age_s or self._upstream_gone is not None:
            age = now_s - sample.received_s
            if self._stale_since is None:
                self._stale_since = now_s
                halt = getattr(self.law, "halt", None)
                if halt is not None and not self._interrupted:
                    halt(age)
            stale_for = now_s - self._stale_since
            long_stale = stale_for > self.timing.stale_reset_s
            # Stopped at once; published as STALE after stale_dwell_s (a loaded machine's late pose is not
            # a mode change).
            mode = ControllerMode.STALE if stale_for >= self.timing.stale_dwell_s else self._last_mode
            why = (f"stopped: the {self._upstream_gone} has ended" if self._upstream_gone is not None
                   else f"stopped: newest pose is {age:.2f} s old")
            decision = self._hold_still(mode, why, 0, reset=long_stale or not hasattr(self.law, "halt"))
            return decision
        self._stale_since = None
        if not sample.valid:
            return self._lost(now_s, sample)
        if sample.camera_stamp_ns == self._used_stamp:
            return Decision(self._last_command, self._last_mode, "holding until the next pose",
                            sample.camera_stamp_ns, new=False)
        moved = None
        if self._interrupted:
            self.law.reset()
            dt = self.timing.nominal_dt_s
            self._interrupted = False
        else:
            assert self._used_stamp is not None
            dt = (sample.camera_stamp_ns - self._used_stamp) * 1e-9
            dt = min(max(dt, self.timing.min_dt_s), self.timing.max_dt_s)
            moved = self._measured_motion(self._used_stamp, sample.camera_stamp_ns)
        try:
            command = step_law(self.law, sample.pose, dt, sample.covariance, moved)
        except ControllerInputError as error:
            return self._hold_still(ControllerMode.LOST, f"pose rejected by the law: {error}",
                                    sample.camera_stamp_ns)
        self._used_stamp = sample.camera_stamp_ns
        self._last_mode = self.law.mode
        acted_on = getattr(self.law, "estimate", sample.pose)
        if acted_on is not None or self._sighting is None:
            self._note_sighting(acted_on if acted_on is not None else sample.pose)
        if self.search is not None and self._last_mode not in (ControllerMode.ACQUIRING, ControllerMode.IDLE):
            self.search = None  # found and acquired: the search is over
        return Decision(command, self._last_mode, getattr(self.law, "detail", ""), sample.camera_stamp_ns,
                        new=True, acted_on=acted_on, moved=moved)

    def _note_sighting(self, pose: RelativePose) -> None:
        self._sighting = pose
        self._odometry_at_sighting = self._odometry
        self._reckoned_at_sighting = self._reckoned

    def _lost(self, now_s: float, sample: PoseSample) -> Decision:
        reason = sample.detail or "object lost"
        if self.search_params is None or not self.search_params.enabled or self._sighting is None:
            return self._hold_still(ControllerMode.LOST, reason, sample.camera_stamp_ns)
        if self.search is None:
            in_view = None if self.view is None else self.view.fraction(self._sighting)
            self.search = Search(self.search_params, self._sighting, self.object_in_goal, now_s, in_view)
            self.searches += 1
        step = self.search.step(now_s, self._moved_since_sighting(now_s))
        self._interrupted = True
        self._last_mode = _SEARCH_MODE[step.phase]
        detail = step.detail if step.phase is not SearchPhase.WAITING else f"{reason}; {step.detail}"
        return Decision(step.command, self._last_mode, detail, sample.camera_stamp_ns, new=False)

    def _hold_still(self, mode: ControllerMode, detail: str, stamp: int, reset: bool = True) -> Decision:
        self._interrupted = self._interrupted or reset
        self._last_command = STOP
        self._last_mode = mode
        return Decision(STOP, mode, detail, stamp, new=False)


def step_law(law: Controller, pose: RelativePose, dt: float, covariance: tuple[float, ...] | None,
             moved: Pose2D | None = None) -> Command:
    """One step of a law, with the estimator's covariance and the odometry's motion where the law's filter
    uses them (the practical and timed laws'); the one place the loop and the recorded-run replay step a law."""
    if getattr(law, "accepts_covariance", False):
        return law.step(pose, dt, covariance, moved)  # type: ignore[call-arg]
    return law.step(pose, dt)
