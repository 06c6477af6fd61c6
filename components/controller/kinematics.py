"""Exact unicycle motion under a constant (v, ω) held for dt: world integration and
the prediction of the relative pose it causes.

A frame helper added here (not in interfaces/frames.py) because only the
controller and its simulation study need it.  The camera sits on the
wheel-axis midpoint (the paper's assumption), so the camera's planar motion is
the body's.
"""

from __future__ import annotations

from interfaces import diff_drive
from interfaces.frames import Pose2D, RelativePose, goal_in_current_camera, relative_pose_from_goal_in_current

from .base import Command

__all__ = ["arc_increment", "integrate_unicycle", "predict_relative_pose", "relative_pose_after"]

def arc_increment(command: Command, dt: float) -> Pose2D:
    """The body's displacement, in its own starting frame, after (v, ω) held for dt (exact arc)."""
    return diff_drive.arc_increment(command.v * dt, command.omega * dt)


def integrate_unicycle(pose: Pose2D, command: Command, dt: float) -> Pose2D:
    """World pose after holding `command` for dt from `pose` (exact, no discretisation error)."""
    return diff_drive.integrate_unicycle(pose, command.v, command.omega, dt)


def predict_relative_pose(pose: RelativePose, command: Command, dt: float) -> RelativePose:
    """The relative pose after the robot holds `command` for dt, the goal camera standing still.

    The goal seen from the current camera is `goal_in_current_camera(pose)` (frames.py);
    after the body moves by the arc Δ it is Δ⁻¹ ⊕ that.
    """
    return relative_pose_after(pose, arc_increment(command, dt))


def relative_pose_after(pose: RelativePose, moved: Pose2D) -> RelativePose:
    """The relative pose after the body moved by `moved` (in its frame before the motion: x forward,
    y left), the goal camera standing still."""
    return relative_pose_from_goal_in_current(moved.inverse().compose(goal_in_current_camera(pose)))
