"""A parking law chosen for time under the robot's real limits (`law = "timed"`).

Algorithm 1's structure is kept — approach the goal's optical axis (the singularity
line S_s,c, eq. (singsta)), close in along it, rotate on the spot at the end, each
terminal branch in finite time — but the approach is redesigned, for three reasons
measured in the controller's README ("A law chosen for time"):

- Outside Γ the paper's u0 = −κ1·z1/ψ(z2) turns the camera onto the goal *point*
  (z1 → 0), so from a start to the side it drives at the goal and arrives with the
  heading error it started the line of sight with (the object 44° off the optical
  axis from `start_right` in `objservo bench parking`): it leaves the ±31° view.
- Inside Γ, z0 closes at κ0 (0.1 s⁻¹); everything else must be faster than κ0 for
  z2 ∝ ż1/z0 to converge, so the whole end game runs on a 10 s time constant, and the
  velocity limits only ever slow it further.  Scaling the law's speed up along its
  own orbits (a positive factor keeps the path) does not fix the view and, near the
  end, amplifies the noise of P2·z1/(κ0 z0).
- The two finite-time branches are already fast; the time goes into Γ.

The law, with the robot seen from the goal camera (x along the goal's optical axis
towards the object, y to the left, heading φ; the goal at the origin):

1. Pursue a point on the singularity line ahead of the robot (a "carrot"):
   C = (min(0, x + max(L_min, ρ·(−x))), 0).  With L = ρ·|x| the lateral error
   obeys dy/dx = y/(ρx), so y ∝ |x|^(1/ρ): with ρ = 1/2 the path is a parabola onto
   the axis, tangent to it at the goal, and the heading error falls with the
   lateral error.  Once L_min reaches the goal the carrot *is* the goal: the
   paper's outside-Γ branch (point the camera at the goal, z1 → 0), from a pose
   that is already almost on the line.
2. Keep the object in view: the heading asked for is clamped to within
   `view_half_angle` of the direction to the object (taken as a point
   `object_distance` ahead of the goal on its axis).  Fastest paths under a
   field-of-view bound follow its edge (Bhattacharya, Murrieta-Cid & Hutchinson,
   IEEE T-RO 2007); the clamp does that.
3. Speed for time: v = v_max, cut by the braking curve √(2·b·a_max·d) on the
   distance d to the goal, by d/horizon (for a turn the period plus
   `settle_margin_s`, at least two periods) so the last steps never overshoot with
   the loop's delay, by cos²(heading error) so it turns before it drives, and, closing
   in, by `pursuit_margin`·k·d so the pursued point's bearing (turning at v·sin e/d)
   stays within what the heading loop follows; ω = k·(heading error), capped the same
   way, k = min(k_heading, heading_delay_margin/(motion_delay_s + dt)).  Backwards
   when the goal is behind the camera (the robot is past it).
4. Terminal branches: in the last `steer_min_distance` (0.45 m) the robot aims on the spot
   while the sideways miss is more than half the zero threshold and the goal's bearing more than
   `steer_bearing_tolerance` (2°), then drives straight, steering onto the point
   (turn–drive–turn in the small: pursuing the goal point from close in arrives at twice its
   bearing, which the view cannot allow from 0.3 m behind and 0.1 m aside, and the law
   re-approached twice, 8.8 s in `objservo bench parking`'s loop, 3.5 s this way); a miss within
   what a parked robot tolerates (`restart_factor`·`park_xy`) that no view-keeping aim can fix is
   accepted and the robot turns onto the heading where it stands; the final rotation on the spot once the position is
   within the zero threshold (`park_xy`, or 3σ of the filtered pose if larger),
   rest-to-rest and never overshooting; stopped within the thresholds, it settles (published as the
   final rotation) and is parked once no command is in flight and the pose stayed within them for
   `settling_s` (the stop is decided on the pose predicted through the commands in flight: a drive
   slower than `motion_delay_s` leaves it short, and settling finishes the turn first); restarted beyond
   `restart_factor` times them for `restart_dwell_s` (at once when the filter says the object moved).
5. Room: at the start of an approach (after a reset, a park or a jump of the pose),
   if the robot, heading as steeply towards the axis as the view allows, would meet the
   axis less than `backoff_enter_slack` behind the goal (counting `slack_object_weight`
   of the object's angle, which shrinks on the way in) and it is more than
   `backoff_min_side` to the side, it reverses at up to `backoff_speed` with the camera
   as close to the goal's heading as the view allows, until that slack is
   `backoff_exit_slack` (the practical law's deviation 7, with a test of room instead of
   a fixed ratio), for at most `backoff_max` and never beyond `max_object_distance` from
   the object (the perception range: farther, the poses are not worth acting on); once under way only a lack of room worse by `backoff_late_margin`
   turns it back.  Level with the goal but beside it (the view's edge kept it from
   turning in), it reverses `reapproach_factor` times the miss (at least
   `reapproach_min`), turning away from the goal's side as a parallel park does, and
   comes in again.
6. The pose it acts on: the practical law's Kalman filter (pose_filter.py: the
   estimator's covariance, the commanded motion `motion_delay_s` late, object motion
   as adaptive process noise; a pose beyond its gate is ignored, three consistent ones
   mean the object moved; nothing is acted on before three consistent poses,
   ACQUIRING; after `max_rejected` rejected in a row the robot brakes and waits), and
   the law is evaluated at the pose predicted through the commands still in flight (a
   Smith predictor): with 2–3 periods of delay a law tuned for time otherwise
   overshoots its last centimetres.

The paper's properties it keeps or loses are measured in the claims table of
`objservo paper-cases` (the controller's README).
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

from interfaces.frames import Pose2D, RelativePose, goal_in_current_camera, wrap_angle

from .base import (
    STOP,
    Command,
    ControllerMode,
    VelocityLimits,
    limit_acceleration,
    limit_velocity,
    validate_dt,
    validate_pose,
)
from .kinematics import predict_relative_pose
from .pose_filter import (
    DelayedPoseFilter,
    FilterParameters,
    Verdict,
    covariance_matrix,
    filter_parameters_for,
    filter_parameters_from_table,
)
from .view import ViewModel, keep_in_view

__all__ = [
    "TimedController",
    "TimedParameters",
    "TimedPhase",
    "object_bearing",
    "rest_to_rest_rate",
    "timed_controller_from_overrides",
]


class TimedPhase(enum.Enum):
    IDLE = "idle"
    ACQUIRING = "acquiring"  # the filter has not yet seen three consistent poses: standing still
    WAITING = "waiting"  # the filter rejected max_rejected poses in a row: braking, waiting for agreement
    APPROACHING = "approaching"  # pursuing a point on the goal's axis ahead of the robot
    CLOSING_IN = "closing_in"  # the pursued point is the goal: on (almost) the singularity line
    FINAL_ROTATION = "final_rotation"
    BACKING_OFF = "backing_off"
    REAPPROACH = "reapproach"  # missed the goal sideways by millimetres: reverse a little, aim again
    SETTLING = "settling"  # stopped on the goal: parked once the robot is at rest there (published as final rotation)
    PARKED = "parked"


_PUBLISHED_MODE = {
    TimedPhase.IDLE: ControllerMode.IDLE,
    TimedPhase.ACQUIRING: ControllerMode.ACQUIRING,
    TimedPhase.WAITING: ControllerMode.ACQUIRING,
    TimedPhase.APPROACHING: ControllerMode.APPROACHING,
    TimedPhase.CLOSING_IN: ControllerMode.IN_GAMMA,  # the singularity line lies inside Γ
    TimedPhase.FINAL_ROTATION: ControllerMode.FINAL_ROTATION,
    TimedPhase.BACKING_OFF: ControllerMode.BACKING_OFF,
    TimedPhase.REAPPROACH: ControllerMode.BACKING_OFF,
    TimedPhase.SETTLING: ControllerMode.FINAL_ROTATION,
    TimedPhase.PARKED: ControllerMode.PARKED,
}


class TimedThresholds(NamedTuple):
    zero_xy: float
    zero_theta: float
    goal_xy: float
    goal_theta: float


@dataclass(frozen=True)
class TimedParameters:
    """Units m, rad, s.  Limits default to the robot's (0.4 m/s, 0.8 rad/s, 1 m/s², 2 rad/s²);
    the noise is the pose's near the goal (σ = 2 mm, 0.05°), used when the estimator gives no covariance."""

    v_max: float = 0.4
    omega_max: float = 0.8
    accel_max: float = 1.0
    alpha_max: float = 2.0
    braking_fraction: float = 0.5
    # A command is held until the next pose's command acts: one period, longer by the variation of the loop's
    # delay (the filter's delay_sigma_s is 50 ms: 2σ) or by a frame dropped before the estimator (two
    # periods).  Each step closes at most error/horizon, so a command that acts that much longer still
    # stops short.  In periods this was 4 whatever the frame rate: at 10 Hz the turns closed a quarter of
    # the error per 0.1 s, a 0.4 s time constant where 0.2 s is as safe (suite seed 2: 1.7 s of final
    # rotation for 12°).
    settle_margin_s: float = 0.1
    # A drive's horizon is at least this many periods.  At four, a 10 Hz drive-in crept its last 16 cm at
    # 2.5 s⁻¹ (the five runs of 40 beyond 2× turn–drive–turn in the suite at 648f5b6 were all 10 Hz;
    # `objservo bench parking --rate 10 --delay 1 --laws timed --starts 0 --pushes 200 --seed 7`: ratio
    # p50 / p90 1.83 / 2.19 at four, 1.71 / 2.03 at two, before steer_bearing_tolerance).  Four had come from a 10 Hz run that
    # ran 10 mm past the goal with two, before the control loop read the odometry on its own clock (the
    # camera's clock then slipped under it: ClockOffset).  Raise it for a drive that brakes later than
    # motion_delay_s says.
    drive_settle_periods: float = 2.0
    k_heading: float = 4.0
    heading_delay_margin: float = 0.5
    pursuit_margin: float = 0.5
    carrot_fraction: float = 0.5
    carrot_min: float = 0.35
    steer_min_distance: float = 0.45
    # In the last stretch the robot drives straight at the goal once the goal point's bearing is within this
    # (or its sideways miss within half the zero threshold), and aims on the spot again beyond twice it:
    # driving, it steers onto the point, which costs at most twice the bearing in the final rotation.  With
    # the miss alone (1.5 mm, the filtered pose's noise) it stopped to re-aim again and again: from 0.38 m
    # behind and 2 cm aside the median of ten runs took 1.45× turn–drive–turn at 10 Hz, 1.25× at 30 Hz;
    # tests/test_controller_timed.py holds it to 1.35× and 1.15×.
    steer_bearing_tolerance: float = math.radians(2.0)
    # Closer than this a pursuit cannot keep up (its bearing turns at v·sin e/d): an aim that would lose the
    # view is replaced by a re-approach; farther, by the pursuit (which turns while it drives).
    pursuit_min_distance: float = 0.05
    aim_max: float = math.radians(30.0)
    aim_view_slack: float = math.radians(5.0)
    reapproach_min: float = 0.15
    reapproach_max: float = 1.0
    reapproach_factor: float = 10.0
    view: bool = True
    view_half_angle: float = math.radians(25.0)
    object_distance: float = 1.5
    park_xy: float = 0.003
    park_theta: float = math.radians(0.15)
    noise_xy: float = 0.002
    noise_theta: float = math.radians(0.05)
    restart_factor: float = 2.0
    # Parked, the pose must stay beyond the restart thresholds this long before the robot moves again: the
    # filtered pose of a robot at rest still crosses them for a frame or two (the suite's seed 4 went
    # parked → in Γ → final rotation → parked three times in 0.5 s), a moved bed stays beyond them (and
    # the filter's MOVED restarts at once).
    restart_dwell_s: float = 0.4
    # On the goal, the robot is stopped and "parked" only once no command is in flight and the pose stayed on
    # the goal for settling_s more: the law stops on the pose predicted through the commands in flight, and a
    # drive slower than motion_delay_s says leaves the robot short of it (suite seed 32: stopped at 0.64°
    # predicted to reach 0°, at rest at 0.35°, beyond the restart threshold: parked → in Γ → final rotation
    # → parked 0.5 s later, in 4 runs of 40). Settling finishes the turn before it is called parked.
    settling_s: float = 0.1
    # Parked, while the object is being moved (its pose changed by more than moving_xy / moving_theta over
    # moving_window_s, the robot at rest) the robot waits for it to stop, for at most max_moving_hold_s: a
    # plan made against a bed on the move is made for a goal that is not there (suite seed 5 chose a
    # re-approach 0.3 s into a 4 s push and took 15 s after it ended; from where it stood once the bed
    # stopped, the law parks in 9 s).
    moving_window_s: float = 0.3
    moving_xy: float = 0.005
    moving_theta: float = math.radians(0.3)
    max_moving_hold_s: float = 8.0
    filter: FilterParameters | None = None  # None: pose_filter's defaults with noise_xy / noise_theta
    # The taught points and the image (view.py): a command about to take them out of the image is reshaped.
    view_model: ViewModel | None = None
    motion_delay_s: float = 0.1  # from computing a command to the wheels following it (latency + motor lag)
    max_rejected: int = 15  # poses rejected in a row before the robot brakes and waits
    backoff: bool = True
    backoff_enter_slack: float = 0.0
    backoff_exit_slack: float = 0.2
    backoff_min_side: float = 0.1
    backoff_late_margin: float = 0.3
    slack_object_weight: float = 0.5
    backoff_speed: float = 0.4
    backoff_max: float = 2.0
    backoff_turn_gain: float = 0.5
    # Backing off stops once the camera is this far from the object [m]: beyond it the estimator has too
    # few matches for a pose worth acting on (the suite's seed 31 backed off to 6.5 m, where 13 inliers gave
    # poses 3 m off with σ 0.12-0.19 m).  The controller's config sets it (`perception_range_m`).
    max_object_distance: float = 5.0

    def __post_init__(self) -> None:
        if not (self.moving_window_s > 0 and self.moving_xy > 0 and self.moving_theta > 0
                and 0 <= self.max_moving_hold_s < math.inf):
            raise ValueError("moving_window_s, moving_xy, moving_theta > 0; max_moving_hold_s ≥ 0 and finite")
        positive = (self.v_max, self.omega_max, self.accel_max, self.alpha_max, self.settle_margin_s, self.drive_settle_periods, self.k_heading,
                    self.carrot_fraction, self.carrot_min, self.view_half_angle, self.object_distance,
                    self.park_xy, self.park_theta, self.backoff_speed, self.backoff_max, self.max_rejected,
                    self.max_object_distance)  # fmt: skip
        if not all(value > 0 and math.isfinite(value) for value in positive):
            raise ValueError(f"limits, gains and thresholds must be positive and finite: {self}")
        if not 0.0 < self.braking_fraction <= 1.0:
            raise ValueError("braking_fraction must be in (0, 1]")
        if self.view_half_angle >= math.pi / 2:
            raise ValueError("view_half_angle must be below 90°")
        if not (0.0 <= self.motion_delay_s <= 2.0 and self.steer_min_distance >= 0 and self.pursuit_min_distance >= 0
                and 0.0 <= self.steer_bearing_tolerance < math.pi / 4
                and self.restart_factor >= 1.0
                and 0.0 <= self.restart_dwell_s < math.inf and 0.0 <= self.settling_s < math.inf):
            raise ValueError("motion_delay_s in [0, 2] s, steer_min_distance and pursuit_min_distance ≥ 0, "
                             "steer_bearing_tolerance in [0, 45°), "
                             "restart_factor ≥ 1, restart_dwell_s and settling_s ≥ 0 and finite")
        if self.noise_xy < 0 or self.noise_theta < 0:
            raise ValueError("noise levels must be ≥ 0")
        if not self.backoff_exit_slack > self.backoff_enter_slack:
            raise ValueError("backing off needs backoff_exit_slack > backoff_enter_slack (hysteresis)")

    @cached_property
    def thresholds(self) -> TimedThresholds:
        """Parked within park_xy / park_theta (at rest the filter averages the pose to a fraction of its
        noise: 3 mm / 0.15° is 1.5σ / 3σ of one raw pose at the goal); restarted beyond restart_factor
        times that."""
        return TimedThresholds(self.park_xy, self.park_theta, self.restart_factor * self.park_xy,
                               self.restart_factor * self.park_theta)

    @cached_property
    def filter_parameters(self) -> FilterParameters:
        return filter_parameters_for(self.filter, self.noise_xy, self.noise_theta)

    @property
    def limits(self) -> VelocityLimits:
        return VelocityLimits(self.v_max, self.omega_max)


def robot_in_goal_frame(pose: RelativePose) -> Pose2D:
    """The current camera seen from the goal camera: x along its optical axis (towards the object),
    y to its left, yaw = heading error."""
    return goal_in_current_camera(pose).inverse()


def object_bearing(pose: RelativePose, object_distance: float) -> float:
    """Bearing [rad, left > 0] from the current camera's optical axis to the point `object_distance`
    ahead of the goal camera on its optical axis (where the taught object is)."""
    goal = goal_in_current_camera(pose)
    x = goal.x + object_distance * math.cos(goal.yaw)
    y = goal.y + object_distance * math.sin(goal.yaw)
    return math.atan2(y, x)


def rest_to_rest_rate(error: float, rate_max: float, decel: float, horizon_s: float) -> float:
    """The rate that closes `error` as fast as the limits allow and never overshoots it: at most
    rate_max, the braking curve √(2·decel·|error|), and |error|/horizon_s, horizon_s being the longest
    the command may act before a later one takes over (TimedController._turn_horizon_s, _drive_horizon_s)."""
    magnitude = min(rate_max, math.sqrt(2.0 * decel * abs(error)), abs(error) / horizon_s)
    return math.copysign(magnitude, error)


class TimedController:
    """See the module docstring.  `step(pose, dt)`: the latest relative pose (frames.py) and the time
    since the previous step."""

    name = "timed"
    accepts_covariance = True  # step(pose, dt, covariance, moved): the loop passes the estimator's and the odometry

    def __init__(self, params: TimedParameters = TimedParameters()) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        self._delayed = DelayedPoseFilter(self.params.filter_parameters, self.params.motion_delay_s)
        self._estimate: RelativePose | None = None
        self.verdict: Verdict | None = None
        self._previous = STOP
        self._phase = TimedPhase.IDLE
        self._backed_off_m = 0.0
        self._backoff_spent = False
        self._reapproach_left_m = 0.0
        self._reapproaches = 0  # since the last park or reset
        self._driving_straight = False
        self._fresh_approach = True
        self._beyond_parked_s = 0.0  # how long the parked robot's pose has been beyond the restart thresholds
        self._settled_s = 0.0  # settling: how long the robot has been on the goal with no command in flight
        self._parked_clock_s = 0.0
        self._parked_poses: deque[tuple[float, RelativePose]] = deque()  # (clock, estimate) while parked
        self._moving_hold_s = 0.0
        self.detail = ""

    @property
    def mode(self) -> ControllerMode:
        return _PUBLISHED_MODE[self._phase]

    @property
    def phase(self) -> TimedPhase:
        return self._phase

    @property
    def estimate(self) -> RelativePose | None:
        """The filtered relative pose at the last measurement's time."""
        return self._estimate

    # --- the loop ----------------------------------------------------------------------

    def step(self, pose: RelativePose, dt: float, covariance: object = None, moved: Pose2D | None = None) -> Command:
        """`covariance`: the estimator's 3×3 (θ, t_x, t_y) covariance, row-major (9 numbers), or None;
        `moved`: the body's motion since the previous pose as the wheel odometry measured it, or None
        (the filter then predicts with the commands it sent, `motion_delay_s` late)."""
        pose = validate_pose(pose)
        dt = validate_dt(dt)
        before = self._estimate
        self.verdict = self._delayed.step(pose, dt, covariance_matrix(covariance), moved)  # type: ignore[arg-type]
        self._estimate = self._delayed.estimate
        if self.verdict is Verdict.MOVED:
            self._fresh_approach = True  # a new goal: decide again whether there is room
            t = self.params.thresholds
            if before is None or self._estimate is None or (
                    math.hypot(self._estimate.t_x - before.t_x, self._estimate.t_y - before.t_y) > 2.0 * t.goal_xy
                    or abs(wrap_angle(self._estimate.theta - before.theta)) > 2.0 * t.goal_theta):
                self._beyond_parked_s = math.inf  # and no dwell before leaving the old one
            # (a "move" within twice the restart thresholds is as likely the filter taking the robot's own last
            # turn for one: suite seed 18 went parked → final rotation → parked twice in 0.8 s)
            self._backoff_spent = False
            # Not a reason to forget the re-approaches: the filter can take the robot's own reversing and
            # turning for a small move, and the same short re-approach then repeated for 70 s (bed_pushed).
        if self._estimate is None:
            desired = self._enter(TimedPhase.ACQUIRING, STOP)
            if self.verdict is Verdict.UNCERTAIN:
                self.detail = "acquiring: the pose is too uncertain to act on"
        elif self._delayed.filter.rejected_in_a_row >= self.params.max_rejected:
            desired = self._enter(TimedPhase.WAITING, STOP)
            self.detail = (f"{self._delayed.filter.rejected_in_a_row} poses in a row disagree with the estimate "
                           f"or are too uncertain")
        elif self._phase is TimedPhase.PARKED and self._object_moving(self._estimate, dt):
            desired = self._enter(TimedPhase.PARKED, STOP)
            self.detail = "parked; the object is moving: waiting for it to stop"
        else:
            acting = self._predicted(self._estimate)
            if self._phase is TimedPhase.PARKED and not self._stays_parked(acting, dt):
                # Leaving the park for a goal that moved: the approach is decided afresh, room first (from
                # the park the law went straight to a re-approach beside the new goal, then had to back off
                # for room anyway: suite seed 5, 15.6 s after the push where a fresh start takes 9 s).
                self._phase = TimedPhase.APPROACHING
                self._fresh_approach = True
            backing_off = self._backing_off(acting, dt)
            if backing_off is not None:
                desired = backing_off
            else:
                desired = self._law(acting, dt)
                if self.params.view_model is not None and self._phase in (TimedPhase.APPROACHING,
                                                                          TimedPhase.CLOSING_IN):
                    # The clamp above keeps a point (the object's centre) in view; the taught points
                    # themselves, projected along the command's arc, are the check (item 2 of the
                    # robust-parking issue: in view by construction, whatever the object's extent).
                    desired, shaped = keep_in_view(self.params.view_model, acting, desired)
                    if shaped:
                        self.detail = f"{self._phase.value}; {shaped}"
        command = limit_velocity(desired, self.params.limits)
        command = limit_acceleration(command, self._previous, dt, self.params.accel_max, self.params.alpha_max)
        self._previous = command
        self._delayed.sent(command)
        return command

    def halt(self, after_s: float) -> None:
        """The loop stopped the robot `after_s` after the last pose (it went stale): the filter's motion
        prediction, and the acceleration limit, continue from a standstill from then on."""
        self._delayed.halt(after_s)
        self._previous = STOP

    def _predicted(self, estimate: RelativePose) -> RelativePose:
        """The pose when the next command starts to act: through the commands still in flight."""
        pose = estimate
        for duration, command in self._delayed.in_flight():
            pose = predict_relative_pose(pose, command, duration)
        return pose

    def _heading_gain(self, dt: float) -> float:
        """The heading loop's gain, bounded so the camera-to-wheel delay cannot make it ring."""
        p = self.params
        return min(p.k_heading, p.heading_delay_margin / (p.motion_delay_s + dt))

    def _turn_horizon_s(self, dt: float) -> float:
        """The longest a turn sent now may act before the next one takes over (settle_margin_s)."""
        return max(dt + self.params.settle_margin_s, 2.0 * dt)

    def _drive_horizon_s(self, dt: float) -> float:
        """The same for a drive, at least settle_periods (drive_settle_periods) periods."""
        return max(self._turn_horizon_s(dt), self.params.drive_settle_periods * dt)

    # --- the law -------------------------------------------------------------------------

    def _law(self, pose: RelativePose, dt: float) -> Command:
        p, t = self.params, self.params.thresholds
        robot = robot_in_goal_frame(pose)
        position = math.hypot(pose.t_x, pose.t_y)
        heading = abs(pose.theta)
        phase = self._phase

        if phase is TimedPhase.PARKED:
            return self._enter(TimedPhase.PARKED, STOP)  # step() lets it leave (_stays_parked)
        turning_on_goal = phase in (TimedPhase.FINAL_ROTATION, TimedPhase.SETTLING) and position <= t.goal_xy
        if heading <= t.zero_theta and (position <= t.zero_xy or turning_on_goal):
            return self._settle(dt)

        if position <= t.zero_xy or turning_on_goal:
            return self._final_rotation(pose, dt)

        along = -robot.x  # distance behind the goal on its axis
        carrot_x = min(0.0, robot.x + max(p.carrot_min, p.carrot_fraction * max(along, 0.0)))
        closing_in = carrot_x == 0.0
        # Forwards while the goal is ahead of the camera, backwards once past it (no half-turns).
        forwards = pose.t_x >= 0.0 or not closing_in
        travel = math.atan2(-robot.y, carrot_x - robot.x)
        heading_wanted = travel if forwards else wrap_angle(travel - math.pi)  # where the camera should point
        if p.view:
            to_object = math.atan2(-robot.y, p.object_distance - robot.x)
            heading_wanted = min(max(heading_wanted, to_object - p.view_half_angle), to_object + p.view_half_angle)
        heading_error = wrap_angle(heading_wanted - robot.yaw)
        k_heading = self._heading_gain(dt)
        if phase is TimedPhase.REAPPROACH:
            self._reapproach_left_m -= abs(self._previous.v) * dt
            if self._reapproach_left_m > t.zero_xy:
                speed = rest_to_rest_rate(self._reapproach_left_m, p.v_max, p.braking_fraction * p.accel_max,
                                          self._drive_horizon_s(dt))  # fmt: skip
                # Reversing with the camera turned away from the goal's side (within the view) moves the robot
                # back towards the axis, as a parallel park does; the next approach then needs less turning in.
                to_object = math.atan2(-robot.y, p.object_distance - robot.x)
                wanted = to_object + math.copysign(0.5 * p.view_half_angle, robot.y)
                error = wrap_angle(wanted - robot.yaw)
                omega = rest_to_rest_rate(error, min(p.omega_max, k_heading * abs(error)),
                                          p.braking_fraction * p.alpha_max, self._turn_horizon_s(dt))  # fmt: skip
                return self._enter(TimedPhase.REAPPROACH, Command(-speed, omega))
        beside = abs(pose.t_y) > t.zero_xy and abs(pose.t_x) * math.tan(p.aim_max) < abs(pose.t_y)
        if closing_in and beside and position <= t.goal_xy:
            # On the goal but a few millimetres to its side, within what a parked robot tolerates before it
            # moves again: a re-approach for that cost 3 s in the suite (seed 18, after a push straight
            # back); turn onto the heading where it stands.
            return self._final_rotation(pose, dt)
        if closing_in and beside:
            # Level with the goal but to its side (the view's edge kept it from turning in, or the object
            # moved): no turn on the spot fixes that.  Back up, turning onto the goal's heading, and come in
            # again; from `reapproach_factor` times the miss the goal is a few degrees off the heading.
            self._reapproach_left_m = self._reapproach_distance(abs(pose.t_y))
            self._driving_straight = False
            return self._enter(TimedPhase.REAPPROACH, STOP)
        steer = self._small_steer(pose, robot, position, closing_in, dt) if position < p.steer_min_distance else None
        if isinstance(steer, Command):
            return steer
        if steer is not None:
            # Straight at the point, its bearing held near zero on the way (the aim's own turn goes on for the
            # loop's delay after it is called off: over 0.4 m uncorrected that missed by 5 mm); in the last
            # centimetres the bearing is mostly noise, and is left alone.
            heading_error = steer if position > 2.0 * t.goal_xy else 0.0
            distance = pose.t_x
            pursuing = False  # straight ahead: no pursued bearing to outpace
        else:
            self._driving_straight = False
            distance = position if forwards else -position
            pursuing = closing_in

        decel = p.braking_fraction * p.accel_max
        speed = rest_to_rest_rate(distance, p.v_max, decel, self._drive_horizon_s(dt))
        if pursuing:
            # Pursuing a point: its bearing turns at v·sin(e)/d, which the heading loop must outpace.
            k_effective = min(k_heading, 1.0 / self._drive_horizon_s(dt))
            speed = math.copysign(min(abs(speed), p.pursuit_margin * k_effective * abs(distance)), speed)
        speed *= max(0.0, math.cos(heading_error)) ** 2
        omega = rest_to_rest_rate(heading_error, min(p.omega_max, k_heading * abs(heading_error)),
                                  p.braking_fraction * p.alpha_max, self._turn_horizon_s(dt))  # fmt: skip
        return self._enter(TimedPhase.CLOSING_IN if closing_in else TimedPhase.APPROACHING, Command(speed, omega))

    def _settle(self, dt: float) -> Command:
        """Stopped on the goal: parked once nothing is in flight and the pose stayed there settling_s more."""
        in_flight = any(command != STOP for _, command in self._delayed.in_flight())
        if self._phase is not TimedPhase.SETTLING or in_flight:
            self._settled_s = 0.0
        else:
            self._settled_s += dt
        if self._settled_s >= self.params.settling_s and not in_flight:
            return self._enter(TimedPhase.PARKED, STOP)
        return self._enter(TimedPhase.SETTLING, STOP)

    def _stays_parked(self, pose: RelativePose, dt: float) -> bool:
        """Parked within the restart thresholds, or beyond them for less than restart_dwell_s."""
        p, t = self.params, self.params.thresholds
        if math.hypot(pose.t_x, pose.t_y) <= t.goal_xy and abs(pose.theta) <= t.goal_theta:
            self._beyond_parked_s = 0.0
            return True
        self._beyond_parked_s += dt
        return self._beyond_parked_s < p.restart_dwell_s

    def _object_moving(self, estimate: RelativePose, dt: float) -> bool:
        """Parked (at rest, so the pose changes only with the object): has the object moved by more than
        moving_xy / moving_theta over the last moving_window_s, and has the robot waited less than
        max_moving_hold_s for it?"""
        p = self.params
        self._parked_clock_s += dt
        now = self._parked_clock_s
        self._parked_poses.append((now, estimate))
        while len(self._parked_poses) > 2 and self._parked_poses[1][0] <= now - p.moving_window_s:
            self._parked_poses.popleft()
        then, before = self._parked_poses[0]
        moving = now - then >= p.moving_window_s and (
            math.hypot(estimate.t_x - before.t_x, estimate.t_y - before.t_y) > p.moving_xy
            or abs(wrap_angle(estimate.theta - before.theta)) > p.moving_theta)
        if not moving:
            self._moving_hold_s = 0.0
            return False
        self._moving_hold_s += dt
        return self._moving_hold_s <= p.max_moving_hold_s

    def _small_steer(self, pose: RelativePose, robot: Pose2D, position: float, closing_in: bool,
                     dt: float) -> Command | float | None:
        """The last stretch (`steer_min_distance`), turn–drive–turn in the small: a pursuit this close needs a
        heading loop faster than v/d and arrives at twice the bearing, so aim on the spot while the sideways
        miss is more than half the tolerance, then drive straight (the bearing's noise is σ/d: 0.1° at 0.45 m
        with the filtered σ ≈ 1 mm).  Returns the command when aiming (or giving up on aiming), the heading
        error to hold when driving straight, or None where the aim cannot keep the object in view and a
        pursuit still can (farther than `pursuit_min_distance`): the pursuit turns while it drives."""
        p, t = self.params, self.params.thresholds
        if not closing_in:
            return None
        straight = self._phase is TimedPhase.CLOSING_IN and self._driving_straight
        bearing = math.atan2(-pose.t_y, pose.t_x)
        aim = bearing if pose.t_x >= 0.0 else wrap_angle(bearing - math.pi)
        heading = robot.yaw + aim  # the heading it drives in with, and arrives at the goal with
        cone = p.view_half_angle + p.aim_view_slack  # turning on the spot moves the object least
        aligned = abs(pose.t_y) <= (t.zero_xy if straight else 0.5 * t.zero_xy)
        if not aligned and abs(aim) <= (2.0 if straight else 1.0) * p.steer_bearing_tolerance:
            # Near enough on the point to steer onto it on the way, if the heading it arrives with keeps the
            # object in view (bench parking at 10 Hz: a start from the side drove in at 37° and lost it).
            aligned = not p.view or abs(wrap_angle(heading)) <= cone
        if aligned:
            self._driving_straight = True
            return aim
        if p.view:
            to_object = math.atan2(-robot.y, p.object_distance - robot.x)
            # In view here, and at the goal, where the robot arrives with this heading and the object is
            # straight ahead of the goal's axis (from 0.34 m aside an aim of 34° was in view where it was
            # decided and took the object to the image's edge at the goal).
            if abs(wrap_angle(heading - to_object)) > cone or abs(wrap_angle(heading)) > cone:
                if position >= p.pursuit_min_distance:
                    return None
                if position <= t.goal_xy:  # within what a parked robot tolerates: as above
                    return self._final_rotation(pose, dt)
                self._driving_straight = False
                self._reapproach_left_m = self._reapproach_distance(abs(pose.t_y))
                return self._enter(TimedPhase.REAPPROACH, STOP)
        self._driving_straight = False
        omega = rest_to_rest_rate(aim, p.omega_max, p.braking_fraction * p.alpha_max, self._turn_horizon_s(dt))
        return self._enter(TimedPhase.CLOSING_IN, Command(0.0, omega))

    def _final_rotation(self, pose: RelativePose, dt: float) -> Command:
        """On the spot onto the goal's heading, rest to rest."""
        p = self.params
        decel = p.braking_fraction * p.alpha_max
        omega = rest_to_rest_rate(-wrap_angle(pose.theta), p.omega_max, decel, self._turn_horizon_s(dt))
        return self._enter(TimedPhase.FINAL_ROTATION, Command(0.0, omega))

    def _reapproach_distance(self, miss: float) -> float:
        """How far to reverse before coming in again: `reapproach_factor` times the sideways miss, doubled
        for every re-approach since the last park or new goal (the same short one can end beside the goal
        again: a limit cycle seen in the suite), at most `reapproach_max`."""
        p = self.params
        if self._phase is not TimedPhase.REAPPROACH:
            self._reapproaches += 1
        distance = max(p.reapproach_min, p.reapproach_factor * miss) * 2.0 ** (self._reapproaches - 1)
        return min(p.reapproach_max, distance)

    def _approach_slack(self, robot: Pose2D) -> float:
        """How far behind the goal the robot would meet its axis, heading as steeply towards the axis as
        the view allows [m] (< 0: it would meet it past the goal: no room for an approach in view)."""
        p = self.params
        steepest = math.radians(80.0)
        if p.view:
            to_object = math.atan2(-robot.y, p.object_distance - robot.x)
            # The object's direction turns towards the axis on the way in, and the view's edge with it:
            # count half of today's angle to the object.
            steepest = min(steepest, p.slack_object_weight * abs(to_object) + p.view_half_angle)
        return -robot.x - abs(robot.y) / math.tan(steepest)

    def _backing_off(self, pose: RelativePose, dt: float) -> Command | None:
        """Reverse while there is no room to meet the axis before the goal with the object in view (item 5)."""
        p = self.params
        if not p.backoff:
            return None
        robot = robot_in_goal_frame(pose)
        slack = self._approach_slack(robot)
        if self._phase is TimedPhase.BACKING_OFF:
            self._backed_off_m += abs(self._previous.v) * dt
            if slack >= p.backoff_exit_slack:
                return None
            if self._backed_off_m >= p.backoff_max or self._beyond_perception(robot):
                self._backoff_spent = True
                return None
            return self._backing_command(robot, dt)
        if self._phase is TimedPhase.PARKED:
            self._backoff_spent = False
            self._fresh_approach = True
            return None
        near_the_end = self._phase in (TimedPhase.FINAL_ROTATION, TimedPhase.SETTLING, TimedPhase.REAPPROACH)
        # Decided at the start of an approach (after a reset, a park or a jump of the pose); once under way,
        # only a hopeless lack of room turns it back (the view's edge curves the path, so the slack shrinks).
        threshold = p.backoff_enter_slack - (0.0 if self._fresh_approach else p.backoff_late_margin)
        self._fresh_approach = False
        if (not self._backoff_spent and not near_the_end and slack < threshold
                and abs(robot.y) > p.backoff_min_side and not self._beyond_perception(robot)):
            self._backed_off_m = 0.0
            return self._enter(TimedPhase.BACKING_OFF, self._backing_command(robot, dt))
        return None

    def _beyond_perception(self, robot: Pose2D) -> bool:
        """Is the camera at least `max_object_distance` from the object (on the goal's axis,
        `object_distance` ahead of the goal)?"""
        p = self.params
        return math.hypot(p.object_distance - robot.x, robot.y) >= p.max_object_distance

    def _backing_command(self, robot: Pose2D, dt: float) -> Command:
        """Reverse with the camera as close to the goal's heading as the view allows: that gains room along
        the axis fastest, and the object stays in view."""
        p = self.params
        heading_wanted = 0.0
        if p.view:
            to_object = math.atan2(-robot.y, p.object_distance - robot.x)
            heading_wanted = min(max(0.0, to_object - p.view_half_angle), to_object + p.view_half_angle)
        heading_error = wrap_angle(heading_wanted - robot.yaw)
        k_heading = self._heading_gain(dt)
        omega = rest_to_rest_rate(heading_error, min(p.omega_max, k_heading * abs(heading_error)),
                                  p.braking_fraction * p.alpha_max, self._turn_horizon_s(dt))  # fmt: skip
        return Command(-p.backoff_speed * max(0.0, math.cos(heading_error)) ** 2, omega)

    def _enter(self, phase: TimedPhase, command: Command) -> Command:
        if phase is TimedPhase.PARKED:
            self._reapproaches = 0
            if self._phase is not TimedPhase.PARKED:
                self._beyond_parked_s = 0.0
                self._parked_poses.clear()
                self._moving_hold_s = 0.0
        self._phase = phase
        self.detail = phase.value
        return command


def timed_controller_from_overrides(overrides: dict[str, object], view_model: ViewModel | None = None,
                                    object_distance: float | None = None) -> TimedController:
    """The controller of `[timed]` in the controller's config: TimedParameters fields by name; the taught
    model's view and object distance (unless the config sets it) from the caller."""
    known = set(TimedParameters.__dataclass_fields__) - {"view_model"}
    unknown = set(overrides) - known
    if unknown:
        raise ValueError(f"timed: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    values = dict(overrides)
    if "filter" in values:  # [timed.filter]: FilterParameters fields by name (the robot's track, its floor)
        defaults = TimedParameters()
        values["filter"] = filter_parameters_from_table(values["filter"], "timed.filter",
                                                        float(values.get("noise_xy", defaults.noise_xy)),  # type: ignore[arg-type]
                                                        float(values.get("noise_theta", defaults.noise_theta)))  # type: ignore[arg-type]
    if object_distance is not None:
        values.setdefault("object_distance", object_distance)
    try:
        return TimedController(TimedParameters(**values, view_model=view_model))  # type: ignore[arg-type]
    except TypeError as error:  # a value of the wrong type in the config file
        raise ValueError(f"timed: {error}") from None
