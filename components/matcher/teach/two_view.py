"""Depth from two views a known planar motion apart: a robot with one camera teaches itself.

The robot stands at the goal pose (view F*), then drives straight back a
distance d measured by wheel odometry (view F′).  In the paper's frame
(interfaces/frames.py) a point P* = X*(1, x*, y*) is, from F′, at
X′ = X* + d, Y′ = Y*, Z′ = Z*, so

    y′ = Z*/(X* + d) = y*X*/(X* + d)   ⇒   X* = d·y′/(y* − y′),
    x′ = Y*/(X* + d)                   ⇒   X* = d·x′/(x* − x′).

Each is singular where its coordinate is 0 (y* ≈ 0: a point at the camera's
height; x* ≈ 0: on the optical axis), and its precision falls with the
parallax |a* − a′|.  Both are used, as the least squares of their two linear
equations X*(a* − a′) = d·a′, weighted by f_a² (the equations' residuals
have variance σ_px²(X*² + X′²)/f_a², the same factor for both): in pixel
offsets p = f·a from the principal point,

    X* = d · Σ_a p′_a (p*_a − p′_a) / Σ_a (p*_a − p′_a)²,

the radial expansion away from the focus of expansion (the principal point for
straight-back motion).  A point then has a depth unless it is at the centre
of the image.

Wheel odometry rarely gives an exactly straight line, so the solver takes any
planar motion of the camera, (θ, t_x, t_y) with P′ = R(θ)P* + T (paper eq.
(eqeq1)); straight back by d is (0, d, 0) and reduces to the formula above.
With r = R(θ)(1, x*, y*):

    X*(x′r₁ − r₂) = t_y − x′t_x,     X*(y′r₁ − r₃) = −y′t_x,

solved the same way.  Its standard deviation σ_X* = σ_px·√(X*² + X′²)/√Σ f_a²A_a²
and the residual of the reprojection into F′ (the component across the
epipolar line, the one the depth cannot absorb) decide what is kept.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from interfaces.frames import Pose2D, RelativePose, relative_camera_pose, rotation_about_camera_z, wrap_angle

FloatArray = npt.NDArray[np.float64]


class BaselineError(ValueError):
    """A baseline that cannot give depth: too short, or odometry that does not cover the views."""


@dataclass(frozen=True)
class TwoViewDepth:
    depths: FloatArray  # (N,) X* [m] (may be ≤ 0 or huge for bad matches: check `valid`)
    sigma_m: FloatArray  # (N,) standard deviation of X* from the pixel noise
    residual_px: FloatArray  # (N,) reprojection error in the second view at that depth
    parallax_px: FloatArray  # (N,) how far the point moved between the views


def straight_back(distance_m: float) -> RelativePose:
    """The camera motion of driving straight back `distance_m`: (θ, t_x, t_y) = (0, d, 0)."""
    return RelativePose(0.0, float(distance_m), 0.0)


def depth_straight_back_y(y_star: FloatArray, y_back: FloatArray, distance_m: float) -> FloatArray:
    """The textbook form X* = d·y′/(y* − y′) (vertical coordinates only): for reference and tests."""
    y_star, y_back = np.asarray(y_star, float), np.asarray(y_back, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return distance_m * y_back / (y_star - y_back)


def triangulate_planar(reference_xy: FloatArray, second_xy: FloatArray, motion: RelativePose,
                       fx: float, fy: float, pixel_sigma: float = 0.5) -> TwoViewDepth:
    """Depth X* of each reference point (N, 2 normalised) seen again at second_xy after `motion`."""
    reference_xy = np.asarray(reference_xy, dtype=float)
    second_xy = np.asarray(second_xy, dtype=float)
    if reference_xy.shape != second_xy.shape or reference_xy.ndim != 2 or reference_xy.shape[1] != 2:
        raise ValueError(f"point arrays must both be (N, 2), got {reference_xy.shape} and {second_xy.shape}")
    if math.hypot(motion.t_x, motion.t_y) <= 0.0:
        raise BaselineError("the two views are at the same place: no parallax, no depth")
    n = len(reference_xy)
    bearings = np.column_stack((np.ones(n), reference_xy))
    r = bearings @ rotation_about_camera_z(motion.theta).T
    x2, y2 = second_xy[:, 0], second_xy[:, 1]
    a_x, b_x = x2 * r[:, 0] - r[:, 1], motion.t_y - x2 * motion.t_x
    a_y, b_y = y2 * r[:, 0] - r[:, 2], -y2 * motion.t_x
    wx, wy = fx * fx, fy * fy
    information = wx * a_x**2 + wy * a_y**2
    with np.errstate(divide="ignore", invalid="ignore"):
        depths = (wx * a_x * b_x + wy * a_y * b_y) / information
    depths = np.where(information > 0, depths, 0.0)
    points_second = depths[:, None] * r + np.array([motion.t_x, motion.t_y, 0.0])
    with np.errstate(divide="ignore", invalid="ignore"):
        predicted = points_second[:, 1:] / points_second[:, :1]
        residual = np.hypot(fx * (predicted[:, 0] - x2), fy * (predicted[:, 1] - y2))
        sigma = pixel_sigma * np.sqrt(depths**2 + points_second[:, 0] ** 2) / np.sqrt(information)
    residual = np.where(np.isfinite(residual) & (points_second[:, 0] > 0), residual, np.inf)
    sigma = np.where(np.isfinite(sigma), sigma, np.inf)
    parallax = np.hypot(fx * (reference_xy[:, 0] - x2), fy * (reference_xy[:, 1] - y2))
    return TwoViewDepth(depths, sigma, residual, parallax)


# --- the live "drive back" procedure's arithmetic -----------------------------------


def motion_from_epipolar_model(e: Sequence[float], odometry: RelativePose) -> RelativePose | None:
    """The camera's planar motion a planar-motion epipolar model says, with the odometry's baseline length.

    geometry.verify_planar_motion fits e = (t_y, −t_x, t_x sinθ − t_y cosθ, t_x cosθ + t_y sinθ) up to
    scale and sign: t ∝ (−e₂, e₁), and (t_x − i t_y)·e^{iθ} = e₄ + i e₃ gives θ whatever the scale. The
    images fix the rotation and the direction of travel; only the length, which no pair of images can
    give, is the odometry's (its sign picks the direction along ±t). Wheel odometry misses a yaw
    that the wheels' slip puts in: the simulator's drive back turned the camera 0.05–0.45° while its
    odometry said 0.01°, and at 0.45° the depths triangulated with the odometry's motion were 0.2 m off
    at p50 (258 points kept of ~1600). None when e has no translation to read (|t| ≈ 0).
    """
    e1, e2, e3, e4 = (float(v) for v in e)
    direction = complex(-e2, e1)
    if abs(direction) < 1e-9 * max(1.0, abs(complex(e3, e4))):
        return None
    theta = float(np.angle(complex(e4, e3) / direction.conjugate()))
    length = math.hypot(odometry.t_x, odometry.t_y)
    unit = direction / abs(direction)
    if unit.real * odometry.t_x + unit.imag * odometry.t_y < 0.0:
        unit = -unit
    return RelativePose(theta, length * unit.real, length * unit.imag)


def odometry_pose_at(stamps_ns: Sequence[int], poses: Sequence[Pose2D], stamp_ns: int) -> Pose2D:
    """The odometry pose at `stamp_ns`, linearly interpolated between the two samples around it.

    stamps_ns must be increasing; a stamp outside their span is refused (a
    BaselineError), not extrapolated.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    if len(stamps) == 0 or len(stamps) != len(poses):
        raise BaselineError("no odometry (or stamps and poses differ in number)")
    if (np.diff(stamps) <= 0).any():
        raise BaselineError("odometry stamps must be strictly increasing")
    if stamp_ns < stamps[0] or stamp_ns > stamps[-1]:
        raise BaselineError(f"image stamp {stamp_ns} is outside the odometry's span "
                            f"[{stamps[0]}, {stamps[-1]}]")
    k = int(np.searchsorted(stamps, stamp_ns))
    if stamps[k] == stamp_ns:
        return poses[k]
    a, b = poses[k - 1], poses[k]
    w = (stamp_ns - stamps[k - 1]) / (stamps[k] - stamps[k - 1])
    return Pose2D(a.x + w * (b.x - a.x), a.y + w * (b.y - a.y),
                  wrap_angle(a.yaw + w * wrap_angle(b.yaw - a.yaw)))


def camera_motion_from_odometry(body_at_goal: Pose2D, body_back: Pose2D,
                                camera_mount: Pose2D = Pose2D(0.0, 0.0, 0.0)) -> RelativePose:
    """The camera motion (θ, t_x, t_y) between the two views from two odometry body poses.

    camera_mount: the camera's pose in the body frame (the paper puts it above
    the wheel axis' midpoint: the default).  The result maps goal-view points to
    the second view: P′ = R(θ)P* + T.
    """
    return relative_camera_pose(body_back.compose(camera_mount), body_at_goal.compose(camera_mount))


def check_baseline(motion: RelativePose, *, min_baseline_m: float = 0.05, max_yaw_rad: float = 0.2) -> None:
    """Refuse a baseline too short for depth, or a turn large enough to lose the object."""
    length = math.hypot(motion.t_x, motion.t_y)
    if length < min_baseline_m:
        raise BaselineError(f"baseline {length:.3f} m is shorter than {min_baseline_m} m")
    if abs(motion.theta) > max_yaw_rad:
        raise BaselineError(f"the camera turned {math.degrees(motion.theta):.1f}° between the views "
                            f"(at most {math.degrees(max_yaw_rad):.1f}°): drive straight back")
