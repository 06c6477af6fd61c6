"""What reaches the motors from a velocity command: limits, ramps and the command timeout.

`CommandShaper` holds the latest command (the target) and the twist actually sent
(the output); time is always passed in, so every behaviour is testable with a
fake clock:

- velocity limits: the target is scaled down until |v| ≤ max_linear, |ω| ≤
  max_angular and both motors ≤ max_motor_turns_s.  The same factor applies to
  v and ω, so the path's curvature is kept (clipping them separately would
  change the arc the controller asked for);
- acceleration limits: the output moves towards the target by at most
  a·dt (linear) and α·dt (angular) per update, dt being the time since the
  previous update, capped at one command period so a gap never allows a jump;
  slowing down (towards zero) uses the braking limits instead, which may be
  higher: a stop, a lost object, must not wait for a gentle ramp;
- command timeout: with no command for `timeout_s` the output is zero at once
  (a stop must not wait for a ramp), and the next command ramps up from zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from components.motor_driver.kinematics import WheelMapping


class CommandRejected(ValueError):
    """A command that must not move the robot (a NaN or an infinity)."""


@dataclass(frozen=True)
class MotionLimits:
    max_linear_m_s: float
    max_angular_rad_s: float
    max_linear_accel_m_s2: float
    max_angular_accel_rad_s2: float
    max_motor_turns_s: float
    max_linear_decel_m_s2: float | None = None  # None: the acceleration limit
    max_angular_decel_rad_s2: float | None = None

    def __post_init__(self) -> None:
        if self.max_linear_decel_m_s2 is None:
            object.__setattr__(self, "max_linear_decel_m_s2", self.max_linear_accel_m_s2)
        if self.max_angular_decel_rad_s2 is None:
            object.__setattr__(self, "max_angular_decel_rad_s2", self.max_angular_accel_rad_s2)
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value}")


class Twist(NamedTuple):
    v: float
    omega: float


ZERO = Twist(0.0, 0.0)


@dataclass(frozen=True)
class ShapedOutput:
    """One update of the shaper: the twist to send and why it is what it is."""

    twist: Twist
    fresh: bool  # a command younger than the timeout is being followed
    source_stamp_ns: int  # camera-frame stamp of the command being followed (0 if none)
    limited: bool  # the target was scaled down by a velocity limit


def _step_towards(current: float, target: float, max_step: float) -> float:
    return current + max(-max_step, min(max_step, target - current))


def _ramp(current: float, target: float, accel_step: float, decel_step: float) -> float:
    """One update towards target: speeding up by at most accel_step, slowing down by at most
    decel_step; a reversal slows to zero first, then speeds up the other way."""
    if current == 0.0 or (target * current > 0.0 and abs(target) >= abs(current)):
        return _step_towards(current, target, accel_step)
    slowed = _step_towards(current, target if target * current > 0.0 else 0.0, decel_step)
    return 0.0 if abs(slowed) < 1e-12 else slowed  # a rounding residue is stopped, not still moving


class CommandShaper:
    def __init__(self, limits: MotionLimits, mapping: WheelMapping, timeout_s: float,
                 max_dt_s: float) -> None:
        if not (timeout_s > 0 and max_dt_s > 0):
            raise ValueError("timeout_s and max_dt_s must be positive")
        self.limits = limits
        self.mapping = mapping
        self.timeout_s = timeout_s
        self.max_dt_s = max_dt_s
        self._target: Twist | None = None
        self._target_time = 0.0
        self._target_source_ns = 0
        self._limited = False
        self._current = ZERO
        self._last_update: float | None = None

    def limit(self, v: float, omega: float) -> tuple[Twist, bool]:
        """(v, ω) scaled into the velocity and motor limits, and whether it had to be."""
        scale = 1.0
        if abs(v) > self.limits.max_linear_m_s:
            scale = min(scale, self.limits.max_linear_m_s / abs(v))
        if abs(omega) > self.limits.max_angular_rad_s:
            scale = min(scale, self.limits.max_angular_rad_s / abs(omega))
        scale = min(scale, self.mapping.motor_scale_for(v, omega, self.limits.max_motor_turns_s))
        return Twist(v * scale, omega * scale), scale < 1.0

    def set_target(self, v: float, omega: float, now: float, source_stamp_ns: int = 0) -> Twist:
        """Follow (v, ω) from `now` on; returns the limited target. Non-finite → CommandRejected."""
        if not (math.isfinite(v) and math.isfinite(omega)):
            raise CommandRejected(f"non-finite command v={v!r}, omega={omega!r}")
        self._target, self._limited = self.limit(v, omega)
        self._target_time = now
        self._target_source_ns = source_stamp_ns
        return self._target

    def clear(self, now: float) -> None:
        """Forget the target and stop at once (e-stop, axis fault, bus down)."""
        self._target = None
        self._current = ZERO
        self._last_update = now

    def is_fresh(self, now: float) -> bool:
        return self._target is not None and now - self._target_time <= self.timeout_s

    def expires_at(self) -> float:
        """When the command being followed goes stale (inf when there is none)."""
        return math.inf if self._target is None else self._target_time + self.timeout_s

    @property
    def current(self) -> Twist:
        return self._current

    def update(self, now: float) -> ShapedOutput:
        """The twist to send at `now`."""
        dt = 0.0 if self._last_update is None else min(max(now - self._last_update, 0.0), self.max_dt_s)
        self._last_update = now
        if not self.is_fresh(now):
            self._target = None
            self._current = ZERO
            return ShapedOutput(ZERO, False, 0, False)
        assert self._target is not None
        limits = self.limits
        assert limits.max_linear_decel_m_s2 is not None and limits.max_angular_decel_rad_s2 is not None
        v = _ramp(self._current.v, self._target.v, limits.max_linear_accel_m_s2 * dt,
                  limits.max_linear_decel_m_s2 * dt)
        omega = _ramp(self._current.omega, self._target.omega, limits.max_angular_accel_rad_s2 * dt,
                      limits.max_angular_decel_rad_s2 * dt)
        # v and ω ramp independently, so an intermediate twist can need more from a
        # motor than either end does: the motor limit is applied again (it only shrinks).
        scale = self.mapping.motor_scale_for(v, omega, self.limits.max_motor_turns_s)
        self._current = Twist(v * scale, omega * scale)
        return ShapedOutput(self._current, True, self._target_source_ns, self._limited)
