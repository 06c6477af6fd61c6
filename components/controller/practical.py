"""The paper's controller (Algorithm 1, paper.py) made to work in discrete time on noisy poses.

Algorithm 1 is continuous-time. At 10–30 Hz with a noisy pose its exact-zero tests
never fire, the set Γ shrinks like (κ0 z0)^(2ε) so noise moves the state in and
out of it, the cube-root branches overshoot when one sample's step is larger than
the remaining error (a limit cycle), and nothing ever stops (DESIGN.md §2).
`PracticalController` keeps the paper's structure and gains, and deviates from
the paper in these ways, each for the reason given:

1. Pose filter (pose_filter.py).  A Kalman filter over (θ, t_x, t_y) with the
   exact motion prediction of the command actually sent, the estimator's
   covariance as the measurement noise, and object motion as process noise
   that adapts to the innovations.  A pose beyond its χ² gate is ignored (one
   wild pose moves nothing); `confirm_frames` (3) consistent poses beyond it
   mean the object moved, and the estimate jumps to them.  Nothing is acted
   on before 3 consistent poses (ACQUIRING); after 15 rejected poses in a row
   the robot brakes and waits.  The paper feeds the raw estimate to the law.
2. Noise-aware zeros.  Every "= 0" of Algorithm 1 becomes "within zero_xy /
   zero_theta", 3σ of the filtered estimate (at least 0.1 mm / 0.005°):
   z1 = z2 = 0 → |(z1, z2)| ≤ zero_xy;  z0 = z1 = 0 → |z0| ≤ zero_theta and
   |z1| ≤ zero_xy;  ψ's z2 ≠ 0 → |z2| > zero_xy;  "u0 = 0" → |z1| ≤ zero_xy
   outside Γ (u0 = −κ1 z1/ψ) or |z0| ≤ zero_theta inside Γ (u0 = −κ0 z0).  The
   last one also keeps the Riccati branch's P2·z1/u0, whose gain grows like
   1/z0 in Γ, from amplifying noise.
3. Hysteresis on Γ.  The state enters Γ when V < δ(κ0 z0)^(2ε), as printed, but
   leaves it only when V > 4·δ(κ0 z0)^(2ε) + V_noise, V_noise being V of a
   noise-sized (z1, z2) = (zero_xy, zero_xy).  (The paper switches both ways
   on the same test.)  The two terminal branches have hysteresis too: the
   final rotation is entered at |(z1, z2)| ≤ zero_xy, ends PARKED at
   |z0| ≤ zero_theta within goal_xy, and is left above restart_factor·goal_xy
   (above goal_xy once the heading is done: turning on the spot does not move
   the camera, so a position change then is the estimate's, not the robot's);
   the straight drive along the singularity line is entered at |z0| ≤
   zero_theta, |z1| ≤ zero_xy and left above goal_theta or goal_xy.
4. Per-sample step limit on the cube-root branches.  Instead of holding
   −z^(1/3) for a whole period, the command is the rate that takes z exactly to
   the continuous finite-time solution of ż = −z^(1/3) one period later,
   z(t+dt) = sign(z)·max(0, |z|^(2/3) − 2dt/3)^(3/2), so |u·dt| ≤ |z| and a
   sample never overshoots.  It is further capped by the braking curve
   √(2·½a_max·|z|) so the acceleration limit can always stop it in time.  In the
   final rotation v = 0 exactly (the paper's v = u1 + z1 u0 is 0 only when z1 =
   z2 = 0 exactly); on the line ω = 0 exactly (the paper's u0 = −κ0 z0 with z0 = 0).
5. Goal tolerance and stop.  Within zero_xy and zero_theta the command is zero
   and the mode is PARKED; it restarts only when the error exceeds
   restart_factor (2) times the goal tolerance goal_xy / goal_theta for
   `dwell_s` (the object moved, not one estimate at the tolerance's edge).  The terminal branches (final rotation, straight drive on the
   line) close at most 1/settle_periods (4) of the remaining error per period
   instead of all of it: with a camera-to-wheel delay of 2–3 periods the
   one-period step overshot, and the robot toggled between parked and
   rotating several times before it settled (4–6 entries into PARKED in the
   simulated runs' logs).  tests/test_controller_practical.py simulates a
   3-period delay with motor lag: at most 3 entries from the shipped starts.  Default
   tolerances are twice the zero thresholds.  The paper's law never stops; it
   converges.
6. Limits.  |v| ≤ v_max and |ω| ≤ omega_max by one common factor (the path's
   curvature is kept, base.limit_velocity), then |Δv| ≤ accel_max·dt and |Δω| ≤
   alpha_max·dt (base.limit_acceleration).  The paper has velocity bounds only in
   its cases 3–4 and does not say how it applies them.

7. Keeping the object in view: backing off.  Algorithm 1 knows nothing of the
   camera's field of view; from a pose with a large sideways error and little
   room before the goal (the object pushed sideways when the robot is nearly
   parked) its path turns the camera away from the object — 136° in the
   worst case of the "bed pushed" scenario — and the object is lost.  (The
   thresholds 1.0 / 0.4 / 0.1 m leave the shipped starts, up to 0.75 to the
   side per metre behind, to the law alone.)  When the
   robot, seen from the goal, is farther to the side than
   `backoff_enter_ratio`·(its distance behind the goal) + `backoff_margin`, it
   first reverses at `backoff_speed`, turning its heading onto the goal's
   (ω = −`backoff_turn_gain`·θ; the goal's optical axis goes through the
   object, so the object stays in view), until the ratio is
   `backoff_exit_ratio` or for `backoff_max` metres (room behind a robot is not
   unlimited), then the law resumes from a pose like the shipped starts.  It
   backs off once per goal: again only after parking or a move of the object.  `backoff=False` turns this off; the paper-cases study, which
   has no camera, runs without it.

`PracticalParameters(strict=True)` gives the strict paper mode instead: Algorithm 1
evaluated on each raw sample, exactly as printed, with the velocity limits only.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

from interfaces.chained import ChainedInput, ChainedState, chained_state_from_pose, command_from_chained_input
from interfaces.frames import Pose2D, RelativePose, goal_in_current_camera, wrap_angle

from .adapters import strict_paper_controller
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
from .paper import PaperParameters, gamma_bound, guarded_ratio, lyapunov_v, sign_zero_positive
from .pose_filter import (
    DelayedPoseFilter,
    FilterParameters,
    PoseFilter,
    Verdict,
    covariance_matrix,
    filter_parameters_for,
)
from .view import ViewModel, keep_in_view

__all__ = ["PracticalController", "PracticalParameters", "PracticalPhase", "PracticalThresholds", "finite_time_rate"]


class PracticalPhase(enum.Enum):
    """What the practical controller is doing; `mode` is the published ControllerMode."""

    IDLE = "idle"
    ACQUIRING = "acquiring"  # the filter has not yet seen confirm_frames consistent poses: standing still
    WAITING = "waiting"  # the filter rejected max_rejected poses in a row: braking, waiting for agreement
    APPROACHING = "approaching"  # outside Γ: u0 = −κ1 z1/ψ(z2), towards the singularity line
    IN_GAMMA = "in_gamma"  # in Γ: u0 = −κ0 z0, Riccati u1
    ON_LINE = "on_line"  # on the singularity line S_s,c (part of Γ): straight, finite time
    FINAL_ROTATION = "final_rotation"  # at the goal position: rotate on the spot, finite time
    BACKING_OFF = "backing_off"  # reversing straight for room, the object kept in view (deviation 7)
    PARKED = "parked"


_PUBLISHED_MODE = {
    PracticalPhase.IDLE: ControllerMode.IDLE,
    PracticalPhase.ACQUIRING: ControllerMode.ACQUIRING,
    PracticalPhase.WAITING: ControllerMode.ACQUIRING,
    PracticalPhase.APPROACHING: ControllerMode.APPROACHING,
    PracticalPhase.IN_GAMMA: ControllerMode.IN_GAMMA,
    PracticalPhase.ON_LINE: ControllerMode.IN_GAMMA,
    PracticalPhase.FINAL_ROTATION: ControllerMode.FINAL_ROTATION,
    PracticalPhase.BACKING_OFF: ControllerMode.BACKING_OFF,
    PracticalPhase.PARKED: ControllerMode.PARKED,
}


class PracticalThresholds(NamedTuple):
    zero_xy: float
    zero_theta: float
    goal_xy: float
    goal_theta: float


@dataclass(frozen=True)
class PracticalParameters:
    """Tuning of the practical controller (units: m, rad, s).  Defaults suit a pose with
    σ = 2 mm on t_x, t_y and 0.05° on θ at 10–30 Hz."""

    paper: PaperParameters = field(default_factory=PaperParameters)
    strict: bool = False
    v_max: float = 1.0
    omega_max: float = 1.0
    accel_max: float = 1.0
    alpha_max: float = 2.0
    noise_xy: float = 0.002
    noise_theta: float = math.radians(0.05)
    filter_gain: float = 0.1
    zero_sigmas: float = 3.0
    min_zero_xy: float = 1e-4
    min_zero_theta: float = math.radians(0.005)
    goal_xy: float | None = None  # None: 2·zero_xy
    goal_theta: float | None = None  # None: 2·zero_theta
    restart_factor: float = 2.0
    gamma_exit_factor: float = 4.0
    filter: FilterParameters | None = None  # None: from noise_xy / noise_theta
    view: ViewModel | None = None  # the object's points and the image (view.py); None: no view keeping
    motion_delay_s: float = 0.0  # from computing a command to the wheels following it (latency + motor lag)
    max_rejected: int = 15  # poses rejected in a row before the robot brakes and waits
    dwell_s: float = 1.0  # the least time between a switch into and out of Γ (mode dwell)
    braking_fraction: float = 0.5
    settle_periods: float = 4.0
    backoff: bool = True
    backoff_enter_ratio: float = 1.0
    backoff_exit_ratio: float = 0.4
    backoff_margin: float = 0.1
    backoff_speed: float = 0.2
    backoff_max: float = 2.0
    backoff_turn_gain: float = 0.5

    def __post_init__(self) -> None:
        positive = (self.v_max, self.omega_max, self.accel_max, self.alpha_max, self.zero_sigmas, self.min_zero_xy,
                    self.min_zero_theta, self.gamma_exit_factor, self.max_rejected)  # fmt: skip
        if not all(value > 0 for value in positive):
            raise ValueError(f"limits, thresholds and factors must be positive: {self}")
        if not (0.0 < self.filter_gain <= 1.0):
            raise ValueError(f"filter_gain must be in (0, 1], got {self.filter_gain}")
        if not (0.0 < self.backoff_exit_ratio < self.backoff_enter_ratio and self.backoff_margin >= 0.0
                and self.backoff_speed > 0.0 and self.backoff_max > 0.0):
            raise ValueError("backing off needs 0 < backoff_exit_ratio < backoff_enter_ratio, backoff_margin ≥ 0, "
                             "backoff_speed > 0 and backoff_max > 0")
        if self.noise_xy < 0 or self.noise_theta < 0:
            raise ValueError("noise levels must be ≥ 0")
        if not (self.restart_factor >= 1.0 and 0.0 < self.braking_fraction <= 1.0 and self.gamma_exit_factor >= 1.0):
            raise ValueError("restart_factor and gamma_exit_factor must be ≥ 1, braking_fraction in (0, 1]")
        t = self.thresholds
        if t.goal_xy < 1.5 * t.zero_xy or t.goal_theta < 1.5 * t.zero_theta:
            raise ValueError(
                f"goal tolerance {t.goal_xy:.2e} m / {math.degrees(t.goal_theta):.3f}° is too tight for the "
                f"measurement noise: it must be ≥ 1.5× the zero thresholds {t.zero_xy:.2e} m / "
                f"{math.degrees(t.zero_theta):.3f}° (3σ of the filtered pose)"
            )

    @cached_property
    def filter_parameters(self) -> FilterParameters:
        return filter_parameters_for(self.filter, self.noise_xy, self.noise_theta)

    @cached_property
    def filtered_noise_factor(self) -> float:
        """σ of the filtered estimate / σ of a sample that the zero thresholds assume: √(K/(2−K)), that of
        a fixed gain K = filter_gain on white noise (the Kalman filter's steady-state gain at rest is lower)."""
        k = self.filter_gain
        return math.sqrt(k / (2.0 - k))

    @cached_property
    def thresholds(self) -> PracticalThresholds:
        zero_xy = max(self.min_zero_xy, self.zero_sigmas * self.noise_xy * self.filtered_noise_factor)
        zero_theta = max(self.min_zero_theta, self.zero_sigmas * self.noise_theta * self.filtered_noise_factor)
        goal_xy = 2.0 * zero_xy if self.goal_xy is None else self.goal_xy
        goal_theta = 2.0 * zero_theta if self.goal_theta is None else self.goal_theta
        return PracticalThresholds(zero_xy, zero_theta, goal_xy, goal_theta)

    @property
    def limits(self) -> VelocityLimits:
        return VelocityLimits(self.v_max, self.omega_max)


def robot_seen_from_goal(pose: RelativePose) -> tuple[float, float]:
    """(distance behind the goal along its optical axis, distance to its side) [m] of the current
    camera, in the goal camera's frame (behind > 0: the object is farther ahead than the goal)."""
    current_in_goal = goal_in_current_camera(pose).inverse()
    return -current_in_goal.x, current_in_goal.y


def finite_time_rate(z: float, dt: float, rate_cap: float = math.inf) -> float:
    """The rate that brings z to where ż = −z^(1/3) would have it after dt, |rate| ≤ rate_cap.

    It never overshoots zero: |rate·dt| ≤ |z|.
    """
    remaining = abs(z) ** (2.0 / 3.0) - 2.0 * dt / 3.0
    target = math.copysign(remaining**1.5, z) if remaining > 0.0 else 0.0
    rate = (target - z) / dt
    return max(-rate_cap, min(rate_cap, rate))


class PracticalController:
    """Algorithm 1 for a real loop: filtered pose, noise-aware branches, hysteresis, step limits,
    goal tolerance, velocity and acceleration limits (see the module docstring).

    `step(pose, dt)`: pose = the latest relative pose measurement (frames.py), dt = the
    time since the previous step (the period the previous command was held).
    """

    accepts_covariance = True  # step(pose, dt, covariance, moved): the loop passes the estimator's and the odometry

    def __init__(self, params: PracticalParameters = PracticalParameters()) -> None:
        self.params = params
        self.name = "paper" if params.strict else "paper_practical"
        self._strict = strict_paper_controller(params.paper, params.limits) if params.strict else None
        self.reset()

    # --- state -------------------------------------------------------------------------

    def reset(self) -> None:
        self._backed_off_m = 0.0
        self._backoff_spent = False
        self._delayed = DelayedPoseFilter(self.params.filter_parameters, self.params.motion_delay_s)
        self._filter = self._delayed.filter
        self._estimate: RelativePose | None = None
        self._previous = STOP
        self._phase = PracticalPhase.IDLE
        self._phase_age_s = 0.0
        self._outside_since_s: float | None = None
        self._clock_s = 0.0
        self.verdict: Verdict | None = None
        self.detail = ""
        if self._strict is not None:
            self._strict.reset()

    @property
    def mode(self) -> ControllerMode:
        if self._strict is not None:
            return self._strict.mode
        return _PUBLISHED_MODE[self._phase]

    @property
    def phase(self) -> PracticalPhase:
        """The finer mode (it tells the straight drive on the line from the rest of Γ)."""
        return self._phase

    @property
    def estimate(self) -> RelativePose | None:
        """The filtered relative pose the last command was computed from (None: not yet acquired)."""
        return self._estimate

    @property
    def pose_filter(self) -> PoseFilter:
        return self._filter

    # --- the loop ----------------------------------------------------------------------

    def step(self, pose: RelativePose, dt: float, covariance: object = None, moved: Pose2D | None = None) -> Command:
        """`covariance`: the estimator's 3×3 (θ, t_x, t_y) covariance, row-major (9 numbers), or None;
        `moved`: the body's motion since the previous pose as the wheel odometry measured it, or None
        (the filter then predicts with the commands it sent, `motion_delay_s` late)."""
        pose = validate_pose(pose)
        dt = validate_dt(dt)
        if self._strict is not None:
            command = self._strict.step(pose, dt)
            self.detail = self._strict.detail
            self._estimate = pose
            return command
        self._phase_age_s += dt
        self._clock_s += dt
        self.verdict = self._delayed.step(pose, dt, covariance_matrix(covariance), moved)  # type: ignore[arg-type]
        self._estimate = self._filter.estimate
        if self.verdict is Verdict.MOVED:
            self._backoff_spent = False  # a new goal: room to back off again
        if self._estimate is None:
            desired = self._enter(PracticalPhase.ACQUIRING, STOP)
        elif self._filter.rejected_in_a_row >= self.params.max_rejected:
            desired = self._enter(PracticalPhase.WAITING, STOP)
            self.detail = f"{self._filter.rejected_in_a_row} poses in a row disagree with the estimate"
        else:
            backing_off = self._backing_off(self._estimate, dt)
            if backing_off is not None:
                desired = backing_off
            else:
                desired = self._desired_command(chained_state_from_pose(self._estimate), dt)
                if self.params.view is not None and self._phase in (PracticalPhase.APPROACHING,
                                                                    PracticalPhase.IN_GAMMA):
                    desired, shaped = keep_in_view(self.params.view, self._estimate, desired)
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
        if self._strict is None:
            self._delayed.halt(after_s)
            self._previous = STOP

    def _desired_command(self, state: ChainedState, dt: float) -> Command:
        p, t = self.params, self.params.thresholds
        z0, z1, z2 = state
        position = math.hypot(z1, z2)
        phase = self._phase

        if phase is PracticalPhase.PARKED:
            if position <= p.restart_factor * t.goal_xy and abs(z0) <= p.restart_factor * t.goal_theta:
                self._outside_since_s = None
                return STOP
            # Dwell: restart only when the error stays outside the tolerance for dwell_s (the object moved),
            # not for one estimate near its edge.
            if self._outside_since_s is None:
                self._outside_since_s = self._clock_s
            if self._clock_s - self._outside_since_s < p.dwell_s:
                return STOP
            self._outside_since_s = None
        # Parked once within the zero thresholds: the terminal branches settle over a few periods
        # (settle_periods), so stopping at the goal tolerance would park at its edge.
        if position <= t.zero_xy and abs(z0) <= t.zero_theta:
            return self._enter(PracticalPhase.PARKED, STOP)

        # Dwell: a terminal branch just entered is kept while the error stays within the restart tolerance.
        dwelling = self._phase_age_s < p.dwell_s
        restart_xy, restart_theta = p.restart_factor * t.goal_xy, p.restart_factor * t.goal_theta
        rotating = phase is PracticalPhase.FINAL_ROTATION
        if rotating and abs(z0) <= t.zero_theta and position <= t.goal_xy:
            return self._enter(PracticalPhase.PARKED, STOP)  # rotated, within the goal tolerance: parked
        # The final rotation turns on the spot, so a position that changes while it turns is the estimate
        # changing with the view (the θ–t_y ambiguity of a distant object), not the robot moving: it is left only
        # for an error that would also restart a parked robot, or once the heading is done with the position
        # still beyond the goal tolerance (that needs the law).
        if position <= t.zero_xy or (rotating and (
                position <= t.goal_xy or (position <= restart_xy and abs(z0) > t.zero_theta))):
            cap = min(p.omega_max, math.sqrt(2.0 * p.braking_fraction * p.alpha_max * abs(z0)),
                      abs(z0) / (p.settle_periods * dt))
            u0 = finite_time_rate(z0, dt, cap)
            return self._enter(PracticalPhase.FINAL_ROTATION, Command(0.0, -u0))

        on_line = abs(z0) <= t.zero_theta and abs(z1) <= t.zero_xy
        stays_on_line = phase is PracticalPhase.ON_LINE and (
            (abs(z0) <= t.goal_theta and abs(z1) <= t.goal_xy)
            or (dwelling and abs(z0) <= restart_theta and abs(z1) <= restart_xy))
        if on_line or stays_on_line:
            cap = min(p.v_max, math.sqrt(2.0 * p.braking_fraction * p.accel_max * abs(z2)),
                      abs(z2) / (p.settle_periods * dt))
            u1 = finite_time_rate(z2, dt, cap)
            return self._enter(PracticalPhase.ON_LINE, Command(u1, 0.0))

        return self._paper_law(state)

    def _backing_off(self, pose: RelativePose, dt: float) -> Command | None:
        """Deviation 7: reverse straight while the robot is too far to the side for the room it has."""
        p = self.params
        if not p.backoff:
            return None
        behind, sideways = robot_seen_from_goal(pose)
        room = max(behind, 0.0)
        if self._phase is PracticalPhase.BACKING_OFF:
            self._backed_off_m += abs(self._previous.v) * dt
            if abs(sideways) <= p.backoff_exit_ratio * room or self._backed_off_m >= p.backoff_max:
                # Once per goal (until parked, or the object moves): backing off again and again as the law's
                # path swings out is chatter; from here the law and the view guard do what they can.
                self._backoff_spent = True
                return None
            return self._backing_command(pose)
        if self._phase is PracticalPhase.PARKED:
            self._backoff_spent = False
            return None
        if not self._backoff_spent and abs(sideways) > p.backoff_enter_ratio * room + p.backoff_margin:
            self._backed_off_m = 0.0
            return self._enter(PracticalPhase.BACKING_OFF, self._backing_command(pose))
        return None

    def _backing_command(self, pose: RelativePose) -> Command:
        """Reverse, turning the heading onto the goal's (θ → 0): its optical axis goes through the
        object, so the object stays in view, and the reversing moves away from the goal's side less."""
        p = self.params
        return Command(-p.backoff_speed, -p.backoff_turn_gain * wrap_angle(pose.theta))

    def _paper_law(self, state: ChainedState) -> Command:
        """Algorithm 1's Γ / outside-Γ branches with noise-aware zeros and Γ hysteresis."""
        p, t = self.params, self.params.thresholds
        paper, gains = p.paper, p.paper.gains
        z0, z1, z2 = state
        v = lyapunov_v(state, paper.kappa0, gains)
        bound = gamma_bound(z0, paper.kappa0, paper.epsilon, paper.delta)
        if self._phase is PracticalPhase.IN_GAMMA:
            noise_v = t.zero_xy**2 * (gains.P1 + 2.0 * abs(gains.P2 * paper.kappa0 * z0) + gains.P3 * (paper.kappa0 * z0) ** 2)
            inside = v <= p.gamma_exit_factor * bound + noise_v
        else:
            inside = v < bound
        if (self._phase in (PracticalPhase.IN_GAMMA, PracticalPhase.APPROACHING, PracticalPhase.ON_LINE)
                and self._phase_age_s < p.dwell_s):
            # Dwell: no switch back and forth on noise (the singularity line is part of Γ).
            inside = self._phase is not PracticalPhase.APPROACHING

        if inside:
            u0 = -paper.kappa0 * z0
            u0_is_zero = abs(z0) <= t.zero_theta
        else:
            psi = z2 if abs(z2) > t.zero_xy else sign_zero_positive(z0 * z1)
            u0 = -gains.kappa1 * guarded_ratio(z1, psi)
            u0_is_zero = abs(z1) <= t.zero_xy
        if u0_is_zero or u0 == 0.0:
            u1 = -paper.kappa2 * z2
        else:
            u1 = -gains.P2 * guarded_ratio(z1, u0) - gains.P3 * z2
        phase = PracticalPhase.IN_GAMMA if inside else PracticalPhase.APPROACHING
        return self._enter(phase, command_from_chained_input(state, ChainedInput(u0, u1)))

    def _enter(self, phase: PracticalPhase, command: Command) -> Command:
        if phase is not self._phase:
            self._phase_age_s = 0.0
        self._phase = phase
        self.detail = phase.value
        return command
