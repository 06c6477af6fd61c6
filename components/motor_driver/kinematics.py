"""Body twist ↔ motor turns/s, with the gearbox and each motor's mounting direction.

interfaces/diff_drive.py owns the kinematics (body twist ↔ wheel rad/s, positive
forward on both sides); this adds what lies between a wheel and its motor: the
gear ratio (motor turns per wheel turn) and the direction sign (the right motor
is usually mounted mirrored, so it turns backwards to drive its wheel forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from interfaces.diff_drive import DiffDriveGeometry

TWO_PI = 2.0 * math.pi


class Wheels(NamedTuple):
    """A (left, right) pair of anything per wheel."""

    left: float
    right: float


@dataclass(frozen=True)
class WheelMapping:
    geometry: DiffDriveGeometry
    gear_ratio: float = 1.0  # motor turns per wheel turn
    left_direction: int = 1  # motor sign that drives the left wheel forward
    right_direction: int = -1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gear_ratio) and self.gear_ratio > 0):
            raise ValueError(f"gear_ratio must be a positive finite number, got {self.gear_ratio}")
        for name in ("left_direction", "right_direction"):
            if getattr(self, name) not in (1, -1):
                raise ValueError(f"{name} must be +1 or -1, got {getattr(self, name)}")

    def motor_turns_s(self, v: float, omega: float) -> Wheels:
        """Motor velocities [turns/s] (Set_Input_Vel values) for body twist (v, ω)."""
        left, right = self.geometry.wheel_speeds(v, omega)
        scale = self.gear_ratio / TWO_PI
        return Wheels(left * scale * self.left_direction, right * scale * self.right_direction)

    def wheel_rad(self, motor_turns: Wheels) -> Wheels:
        """Wheel angles or rates [rad, rad/s], positive forward, from motor turns or turns/s."""
        scale = TWO_PI / self.gear_ratio
        return Wheels(motor_turns.left * scale * self.left_direction,
                      motor_turns.right * scale * self.right_direction)

    def body_twist(self, motor_turns_s: Wheels) -> tuple[float, float]:
        """(v, ω) of the body from motor velocities [turns/s]."""
        left, right = self.wheel_rad(motor_turns_s)
        return self.geometry.body_twist(left, right)

    def motor_scale_for(self, v: float, omega: float, max_motor_turns_s: float) -> float:
        """The factor in (0, 1] that brings both motors of (v, ω) within ±max_motor_turns_s."""
        left, right = self.motor_turns_s(v, omega)
        fastest = max(abs(left), abs(right))
        return 1.0 if fastest <= max_motor_turns_s else max_motor_turns_s / fastest
