"""Finding the object again after it was lost: wait, turn towards where it was, back off, then give up.

Pure: the caller (loop.ControlLoop) says how long the object has been lost and how the robot
moved since it was last seen (wheel odometry from the motor driver, or the loop's own dead
reckoning of the commands it sent).  Where the object was comes from the last pose acted
on and the object's centre in the goal camera's frame (the taught model's points).

1. WAITING, `wait_s`: stopped.  Most losses are a passing occlusion.  When the object was
   comfortably in view at its last sighting (at least `in_view_fraction` of its taught points inside
   the image with a margin, view.py), nothing took it out of the view but something in front of it
   or its removal: turning and backing off cannot see past an occluder, and the way back costs a
   re-approach (the suite's seed 0 backed off 0.9 m during a 7 s occlusion of a bed it was parking
   at, then spent 3.8 s coming back), so the wait is `occluded_wait_s`.  A bed pushed out of the
   view leaves it edge first: its last sighting is partly outside, and the search starts after
   `wait_s`.
2. TURNING: on the spot towards the bearing of the last sighting, at most `max_turn`.
   The object is most likely still there (an occlusion that lasts) or near it (pushed
   out of the narrow view), and the camera sees ±31° around its axis.
3. BACKING_OFF: reversing straight away from the last sighting, keeping the camera on it,
   for at most `backoff_distance` and no farther than `max_object_distance` from it (the
   perception range: beyond it the estimator's poses are not worth acting on): the view
   widens with distance, so a bed pushed sideways out of the view comes back into it.  Near the goal this is backing along
   the goal's optical axis (which goes through the object).
4. FAILED: stopped, with the reason; the loop resumes if the object is seen again.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from interfaces.frames import Pose2D, RelativePose, goal_in_current_camera

from .base import STOP, Command

__all__ = ["Search", "SearchParameters", "SearchPhase"]


class SearchPhase(enum.Enum):
    WAITING = "waiting"
    TURNING = "turning"
    BACKING_OFF = "backing_off"
    FAILED = "failed"


@dataclass(frozen=True)
class SearchParameters:
    enabled: bool = True
    wait_s: float = 1.0
    occluded_wait_s: float = 6.0  # the wait when the object was comfortably in view at its last sighting
    in_view_fraction: float = 0.8
    turn_rate: float = 0.4  # [rad/s]
    turn_gain: float = 1.5  # ω = gain·bearing, up to turn_rate
    max_turn: float = math.radians(120.0)
    aligned: float = math.radians(3.0)  # the turn ends once the last sighting is this close to the axis
    backoff_speed: float = 0.15  # [m/s]
    backoff_distance: float = 1.0  # [m]
    max_search_s: float = 30.0  # everything together at most this long
    max_object_distance: float = 5.0  # [m] backing off ends this far from the last sighting

    def __post_init__(self) -> None:
        values = (self.turn_rate, self.turn_gain, self.max_turn, self.aligned, self.backoff_speed, self.max_search_s,
                  self.max_object_distance)
        if not (all(v > 0 and math.isfinite(v) for v in values) and self.wait_s >= 0 and self.backoff_distance >= 0
                and self.occluded_wait_s >= 0 and 0.0 < self.in_view_fraction <= 1.0):
            raise ValueError(f"search: rates, gains, angles and times must be positive and finite: {self}")


@dataclass(frozen=True)
class SearchStep:
    command: Command
    phase: SearchPhase
    detail: str


class Search:
    """One search, from the loss on.  `object_in_goal`: the object's centre (x forward, y left) [m] in
    the goal camera's planar frame; `in_view_at_loss`: the fraction of the object's taught points that were
    inside the image at the last sighting (None: not known)."""

    def __init__(self, params: SearchParameters, last_pose: RelativePose, object_in_goal: tuple[float, float],
                 started_s: float, in_view_at_loss: float | None = None) -> None:
        self.params = params
        self.occluded = in_view_at_loss is not None and in_view_at_loss >= params.in_view_fraction
        self.wait_s = params.occluded_wait_s if self.occluded else params.wait_s
        goal = goal_in_current_camera(last_pose)
        c, s = math.cos(goal.yaw), math.sin(goal.yaw)
        ox, oy = object_in_goal
        # Where the object was, in the frame of the camera that last saw it (x forward, y left).
        self.sighting = (goal.x + c * ox - s * oy, goal.y + s * ox + c * oy)
        self.started_s = started_s
        self.phase = SearchPhase.WAITING
        self._turn_start: float | None = None
        self._backoff_start: Pose2D | None = None
        self.turned = 0.0
        self.backed_off = 0.0

    def sighting_after(self, moved: Pose2D) -> tuple[float, float]:
        """Where the last sighting is (x forward, y left) [m] after the robot moved by `moved`."""
        x, y = moved.inverse().compose(Pose2D(self.sighting[0], self.sighting[1], 0.0))[:2]
        return x, y

    def bearing(self, moved: Pose2D) -> float:
        """The last sighting's bearing [rad] (left positive) after the robot moved by `moved`."""
        x, y = self.sighting_after(moved)
        return math.atan2(y, x)

    def step(self, now_s: float, moved: Pose2D) -> SearchStep:
        """`moved`: the robot's displacement since the object was last seen, in the body frame then."""
        p = self.params
        elapsed = now_s - self.started_s
        if self.phase is SearchPhase.FAILED:
            return SearchStep(STOP, self.phase, self.reason)
        if elapsed > p.max_search_s:
            return self._fail(f"search took longer than {p.max_search_s:.0f} s")
        bearing = self.bearing(moved)
        if self.phase is SearchPhase.WAITING:
            if elapsed < self.wait_s:
                why = "in view when lost: occluded? " if self.occluded else ""
                return SearchStep(STOP, self.phase, f"object lost {elapsed:.1f} s ago; {why}waiting")
            self.phase, self._turn_start = SearchPhase.TURNING, moved.yaw
        if self.phase is SearchPhase.TURNING:
            assert self._turn_start is not None
            self.turned = abs(math.remainder(moved.yaw - self._turn_start, math.tau))
            if abs(bearing) > p.aligned and self.turned < p.max_turn:
                omega = math.copysign(min(p.turn_rate, p.turn_gain * abs(bearing)), bearing)
                return SearchStep(Command(0.0, omega), self.phase,
                                  f"turning towards the last sighting, {math.degrees(bearing):+.0f}° off")
            self.phase, self._backoff_start = SearchPhase.BACKING_OFF, moved
        assert self._backoff_start is not None
        self.backed_off = math.hypot(moved.x - self._backoff_start.x, moved.y - self._backoff_start.y)
        distance = math.hypot(*self.sighting_after(moved))
        if self.backed_off < p.backoff_distance and distance < p.max_object_distance:
            omega = max(-p.turn_rate, min(p.turn_rate, p.turn_gain * bearing))
            return SearchStep(Command(-p.backoff_speed, omega), self.phase,
                              f"backing off from the last sighting, {self.backed_off:.2f} m")
        if self.backed_off < p.backoff_distance:
            return self._fail(f"backed off to {distance:.1f} m from the last sighting, the perception range")
        return self._fail("searched its bounds")

    def _fail(self, why: str) -> SearchStep:
        self.phase = SearchPhase.FAILED
        self.reason = (f"object not found: {why} (waited {self.wait_s:.1f} s, turned "
                       f"{math.degrees(self.turned):.0f}°, backed off {self.backed_off:.2f} m)")
        return SearchStep(STOP, self.phase, self.reason)
