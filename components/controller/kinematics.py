"""Exact unicycle motion under a constant (v, ω) held for dt: world integration and
the prediction of the relative pose it causes.

A frame helper added here (not in interfaces/frames.py) because only the
controller and its simulation study need it.  The camera sits on the
wheel-axis midpoint (the paper's assumption), so the camera's planar motion is
the body's.
"""

from __future__ import annotations

import math

from interfaces.frames import Pose2D, RelativePose, wrap_angle

from .base import Command

__all__ = ["arc_increment", "integrate_unicycle", "predict_relative_pose"]

# Below this |ω·dt| the sin/cos ratios are evaluated by their series (no 0/0).
_SMALL_TURN = 1e-6


def arc_increment(command: Command, dt: float) -> Pose2D:
    """The body's displacement, in its own starting frame, after (v, ω) held for dt (exact arc)."""
    turn = command.omega * dt
    if abs(turn) < _SMALL_TURN:
        sin_ratio = 1.0 - turn * turn / 6.0  # sin(a)/a
        cos_ratio = turn / 2.0 - turn**3 / 24.0  # (1 − cos a)/a
    else:
        sin_ratio = math.sin(turn) / turn
        cos_ratio = (1.0 - math.cos(turn)) / turn
    distance = command.v * dt
    return Pose2D(distance * sin_ratio, distance * cos_ratio, wrap_angle(turn))


def integrate_unicycle(pose: Pose2D, command: Command, dt: float) -> Pose2D:
    """World pose after holding `command` for dt from `pose` (exact, no discretisation error)."""
    return pose.compose(arc_increment(command, dt))


def predict_relative_pose(pose: RelativePose, command: Command, dt: float) -> RelativePose:
    """The relative pose after the robot holds `command` for dt, the goal camera standing still.

    The goal seen from the current camera is Pose2D(t_x, −t_y, −θ) (frames.py);
    after the body moves by the arc Δ it is Δ⁻¹ ⊕ that.
    """
    goal_in_current = Pose2D(pose.t_x, -pose.t_y, -pose.theta)
    moved = arc_increment(command, dt).inverse().compose(goal_in_current)
    return RelativePose(theta=wrap_angle(-moved.yaw), t_x=moved.x, t_y=-moved.y)
