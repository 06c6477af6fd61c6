"""Wheel odometry from the axes' encoder estimates.

Positions are absolute (turns since the axis booted), so the pose is integrated
from position *differences*: no drift from summing velocities.  The two wheels'
estimates arrive as separate frames; a step is integrated only once both
wheels have a sample newer than the last step, so each step pairs samples of
the same instant (integrating one wheel at a time would zig-zag the heading,
and that error does not cancel: about 2 mm per metre at 10 ms samples).  Each
step is an exact arc (DiffDriveGeometry.pose_increment), exact for constant
wheel speeds over the step.

A wheel step larger than `max_wheel_step_rad` is a glitch, not motion (an axis
that rebooted starts again at 0 turns): it is dropped and counted, and the new
position becomes the reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from components.motor_driver.kinematics import WheelMapping, Wheels
from interfaces.frames import Pose2D

# Beyond these an encoder estimate is garbage, whatever the robot: refused, not integrated.
PLAUSIBLE_POSITION_TURNS = 1e9
PLAUSIBLE_VELOCITY_TURNS_S = 1e4


@dataclass(frozen=True)
class EncoderSample:
    position_turns: float
    velocity_turns_s: float
    time: float


@dataclass(frozen=True)
class OdometryEstimate:
    pose: Pose2D
    v: float
    omega: float
    time: float | None  # time of the newest sample integrated; None before the first step
    steps: int


class WheelOdometry:
    def __init__(self, mapping: WheelMapping, max_wheel_step_rad: float) -> None:
        self.mapping = mapping
        self.max_wheel_step_rad = max_wheel_step_rad
        self._latest: dict[str, EncoderSample] = {}
        self._fresh: set[str] = set()
        self._reference: Wheels | None = None  # motor positions [turns] at the last step
        self._pose = Pose2D(0.0, 0.0, 0.0)
        self._twist = (0.0, 0.0)
        self._time: float | None = None
        self._steps = 0
        self.glitches = 0
        self.implausible = 0

    def reset(self, pose: Pose2D = Pose2D(0.0, 0.0, 0.0)) -> None:
        self._pose = pose

    def latest(self, side: str) -> EncoderSample | None:
        return self._latest.get(side)

    def on_encoder(self, side: str, position_turns: float, velocity_turns_s: float, now: float) -> bool:
        """Record one wheel's estimate ('left' or 'right'); True when a step was integrated."""
        if side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        if not (math.isfinite(position_turns) and math.isfinite(velocity_turns_s)
                and abs(position_turns) <= PLAUSIBLE_POSITION_TURNS
                and abs(velocity_turns_s) <= PLAUSIBLE_VELOCITY_TURNS_S):
            self.implausible += 1
            return False
        self._latest[side] = EncoderSample(position_turns, velocity_turns_s, now)
        self._fresh.add(side)
        if len(self._fresh) < 2:
            return False
        self._fresh.clear()
        left, right = self._latest["left"], self._latest["right"]
        positions = Wheels(left.position_turns, right.position_turns)
        self._twist = self.mapping.body_twist(Wheels(left.velocity_turns_s, right.velocity_turns_s))
        self._time = max(left.time, right.time)
        if self._reference is None:
            self._reference = positions
            return False
        delta = self.mapping.wheel_rad(Wheels(positions.left - self._reference.left,
                                              positions.right - self._reference.right))
        self._reference = positions
        if max(abs(delta.left), abs(delta.right)) > self.max_wheel_step_rad:
            self.glitches += 1
            return False
        self._pose = self._pose.compose(self.mapping.geometry.pose_increment(delta.left, delta.right))
        self._steps += 1
        return True

    def estimate(self) -> OdometryEstimate:
        return OdometryEstimate(self._pose, self._twist[0], self._twist[1], self._time, self._steps)
