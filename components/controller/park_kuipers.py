"""Baseline 2: the smooth control law of Park & Kuipers (ICRA 2011), as Nav2's docking
server (opennav_docking, via nav2_graceful_controller's SmoothControlLaw) uses it.
It is what a ROS user would pick instead of the paper's controller.

Ego-polar coordinates of the target seen from the robot (Nav2's
EgocentricPolarCoordinates): r = distance to the target, φ = target heading −
line-of-sight angle, δ = robot heading − line-of-sight angle, both wrapped.

    κ = −(1/r)·[k_δ(δ − atan(−k_φ φ)) + (1 + k_φ/(1 + (k_φ φ)²))·sin δ]
    v = v_max/(1 + β|κ|^λ),  then v = min(v, v_max·r/slowdown_radius),
    v clamped to [v_min, v_max],  ω = κ·v,
    ω clamped to ±ω_max and v = ω/κ (curvature kept).

Defaults: k_φ = 3, k_δ = 2, β = 0.4, λ = 2 (DESIGN.md §3), v_min = 0.1 m/s and
slowdown_radius = 0.25 m (Nav2's docking controller).  v_max defaults to 1 m/s
here (Nav2's docking default is 0.25 m/s) to run at the speed of the paper's
cases; ω_max is unbounded unless a limit is given.

What happens at r → 0 (the law is singular there): Nav2's docking server does
not aim at the dock itself.  It moves the controller's target 0.25 m beyond the
dock along the dock's heading ("the control law can get jittery when close to
the end when atan2's can explode"), and it stops when the robot is within the
docking threshold of the dock (SimpleChargingDock's docking_threshold, 0.05 m)
in x-y; heading is not checked.  `NavDockingController` does exactly that, and
then stays stopped (the docking action has ended).  Its final heading and
position errors are what they are; the study reports them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

from interfaces.frames import RelativePose, wrap_angle

from .base import STOP, Command, ControllerMode, validate_dt, validate_pose

__all__ = [
    "EgoPolar",
    "NavDockingController",
    "ParkKuipersParameters",
    "ego_polar_coordinates",
    "park_kuipers_command",
    "park_kuipers_curvature",
]


@dataclass(frozen=True)
class ParkKuipersParameters:
    k_phi: float = 3.0
    k_delta: float = 2.0
    beta: float = 0.4
    lam: float = 2.0
    v_max: float = 1.0
    v_min: float = 0.1
    omega_max: float = math.inf
    slowdown_radius: float = 0.25
    # Nav2 docking server: target projected beyond the dock, stop on an x-y threshold.
    target_projection: float = 0.25
    docking_threshold: float = 0.05

    def __post_init__(self) -> None:
        if not (self.k_phi > 0 and self.k_delta > 0 and self.beta > 0 and self.lam >= 1):
            raise ValueError(f"Park–Kuipers needs k_φ, k_δ, β > 0 and λ ≥ 1; got {self}")
        if not (0 <= self.v_min <= self.v_max and self.omega_max > 0 and self.slowdown_radius >= 0):
            raise ValueError(f"bad speed limits: {self}")
        if self.target_projection < 0 or self.docking_threshold < 0:
            raise ValueError(f"projection and threshold must be ≥ 0: {self}")


class EgoPolar(NamedTuple):
    r: float
    phi: float
    delta: float


def ego_polar_coordinates(pose: RelativePose, target_projection: float = 0.0) -> EgoPolar:
    """(r, φ, δ) of the goal pose seen from the current one, the goal moved `target_projection`
    metres forward along its own heading first (Nav2's backward projection)."""
    # Goal in the current body frame (x forward, y left): (t_x, −t_y), heading −θ (frames.py).
    goal_yaw = -pose.theta
    dx = pose.t_x + target_projection * math.cos(goal_yaw)
    dy = -pose.t_y + target_projection * math.sin(goal_yaw)
    line_of_sight = math.atan2(dy, dx)
    return EgoPolar(math.hypot(dx, dy), wrap_angle(goal_yaw - line_of_sight), wrap_angle(-line_of_sight))


def park_kuipers_curvature(coords: EgoPolar, params: ParkKuipersParameters) -> float:
    """κ(r, φ, δ) of Park & Kuipers' eq. (14)."""
    k_phi_phi = params.k_phi * coords.phi
    proportional = params.k_delta * (coords.delta - math.atan(-k_phi_phi))
    feedback = (1.0 + params.k_phi / (1.0 + k_phi_phi * k_phi_phi)) * math.sin(coords.delta)
    return -(proportional + feedback) / coords.r


def park_kuipers_command(pose: RelativePose, params: ParkKuipersParameters = ParkKuipersParameters()) -> Command:
    """Nav2's SmoothControlLaw::calculateRegularVelocity towards the (projected) goal."""
    coords = ego_polar_coordinates(pose, params.target_projection)
    if coords.r < 1e-12:  # Nav2 returns a zero twist below machine epsilon too
        return STOP
    curvature = park_kuipers_curvature(coords, params)
    if not math.isfinite(curvature):
        return STOP
    try:
        v = params.v_max / (1.0 + params.beta * abs(curvature) ** params.lam)
    except OverflowError:
        v = 0.0
    if params.slowdown_radius > 0.0 and coords.r < params.slowdown_radius:
        v = min(v, params.v_max * coords.r / params.slowdown_radius)
    v = min(max(v, params.v_min), params.v_max)
    omega = curvature * v
    if abs(omega) > params.omega_max:
        omega = math.copysign(params.omega_max, omega)
        v = omega / curvature
    return Command(v, omega)


class NavDockingController:
    """Park–Kuipers as Nav2's docking server runs it: projected target, stop within the
    docking threshold (x-y only), then stay stopped until reset."""

    name = "park_kuipers"

    def __init__(self, params: ParkKuipersParameters = ParkKuipersParameters()) -> None:
        self.params = params
        self._docked = False

    @property
    def mode(self) -> ControllerMode:
        return ControllerMode.PARKED if self._docked else ControllerMode.APPROACHING

    def reset(self) -> None:
        self._docked = False

    def step(self, pose: RelativePose, dt: float) -> Command:
        pose = validate_pose(pose)
        validate_dt(dt)
        if self._docked or math.hypot(pose.t_x, pose.t_y) < self.params.docking_threshold:
            self._docked = True
            return STOP
        return park_kuipers_command(pose, self.params)
