"""A Kalman filter over the relative pose that tracks a moved object and ignores a wild pose.

State x = (θ, t_x, t_y), the paper's relative pose (interfaces/frames.py), covariance P.

Prediction: the robot moved by an arc since the previous measurement, so the goal camera seen
from the current camera moves by its inverse (kinematics.py).  The arc is the one the wheel
odometry measured between the two camera stamps when the control loop has it (odometry.py:
known to `odometry_fraction`, no delay to model), else the exact unicycle arcs of the commands
the robot was following (`DelayedPoseFilter`: sent `motion_delay_s` earlier).  That map
is affine in x (θ' = θ + Δφ; (t_x, t_y) rotated by Δφ and shifted), so the prediction of
P is exact: P' = F P Fᵀ + Q with F = [[1, 0, 0], [0, c, −s], [0, s, c]], c, s of Δφ.
Q has two parts:

- robot motion: the wheels do not do exactly what was commanded (motor lag, slip): σ =
  `motion_fraction` of the commanded translation and rotation (`odometry_fraction` of the
  measured one), the rotation error also swinging the goal's position by |t|·δφ; and the
  floor's slip under each wheel, a random walk in the distance it rolls (σ =
  `slip_sigma_per_sqrt_m` · √|d_wheel|, the two wheels independent): over one camera period
  it is a larger share of the motion than of a metre (0.35 mm of 3 cm against 2 mm of 1 m),
  and in heading it is √(σ_L² + σ_R²)/`track_width_m` — 0.07° per 0.1 s of driving at 0.3 m/s,
  four times the share above, measured between the encoders and the simulator's truth
  (the filter trusted the odometry's heading to 0.02° and rejected the true pose after it);
- predicting with the commands, when the command acted: the camera-to-wheel delay varies (load, motor lag) by
  `delay_sigma_s`; over an interval in which the command changed from c₀ to c₁ the motion
  is uncertain by σ_τ·|c₁ − c₀| (reversing or swinging the camera at 3 m, the prediction
  was 30-50 mm off when this term was missing, and the filter trusted it);
- object motion: a random walk of the goal, σ_xy, σ_θ per √s, scaled by q ≥ 1, which
  adapts to the innovations (covariance matching, Mehra 1972): the normalised innovation
  squared NIS = yᵀS⁻¹y has mean 3 (three components) when the filter's model is right.
  Its running mean above `nis_high` says the object moves (q ×4), below 3 that it stands
  (q ×0.7, down to 1).  With q high the gain approaches 1 and the filter follows a
  pushed bed frame by frame; with q = 1 it averages the estimator's noise.

Update: the measurement covariance R is the estimator's own (RelativePoseEstimate
.covariance), floored at `min_sigma_*` (the estimator's first-order covariance is
optimistic when it has many matches) and `covariance_scale` times it.  A measurement with
NIS above `gate_chi2` (χ² with 3 degrees of freedom, 99.9 %: 16.3) is rejected: it does
not touch the state, so one wild pose moves nothing.  A measurement whose own σ exceeds `max_sigma_xy` / `max_sigma_theta` is not used at all
(UNCERTAIN): a dozen matches far away give such poses, and sometimes a consistent wrong one.
Rejected measurements start a
candidate track (same prediction, object process noise of a bed pushed at
`candidate_speed`); when `confirm_frames` measurements in a row agree with the candidate,
the object has really moved faster than the main track could follow: the candidate
becomes the estimate and q goes to its maximum (the object is moving) to decay again as
the innovations settle.  The same rule starts the filter: nothing is acted on until
`confirm_frames` consistent poses have been seen (acquisition).

Why not a fixed gain with a gate that resets (the previous filter): a reset takes one
wild pose as the truth.  Why not the estimator's σ alone (an earlier attempt): with a
still-object model the gain falls to 0.01 and a pushed bed is never followed; the
adaptive object noise is what lets the same filter average a standing bed and follow a
moving one.
"""

from __future__ import annotations

import collections
import dataclasses
import enum
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from interfaces.frames import Pose2D, RelativePose, wrap_angle

from .base import STOP, Command
from .kinematics import arc_increment, relative_pose_after

__all__ = ["DelayedPoseFilter", "FilterParameters", "PoseFilter", "Verdict", "covariance_matrix",
           "filter_parameters_for", "filter_parameters_from_table"]

FloatArray = npt.NDArray[np.float64]


class Verdict(enum.Enum):
    """What the filter did with one measurement."""

    ACQUIRING = "acquiring"  # no estimate yet: collecting consistent poses
    ACCEPTED = "accepted"  # fused into the estimate
    REJECTED = "rejected"  # beyond the gate: ignored (an outlier, or the start of a move)
    MOVED = "moved"  # a candidate confirmed: the object moved, the estimate jumped to it
    UNCERTAIN = "uncertain"  # the estimator's own σ is beyond what is worth acting on: not used at all


@dataclass(frozen=True)
class FilterParameters:
    noise_xy: float = 0.002  # measurement σ [m] when the estimator gives no covariance
    noise_theta: float = math.radians(0.05)
    min_sigma_xy: float = 0.0005  # floor on the estimator's σ [m]
    min_sigma_theta: float = math.radians(0.01)
    covariance_scale: float = 1.0
    motion_fraction: float = 0.05  # σ of the executed motion, per unit of commanded motion (slip, lag; the delay: below)
    # σ of the moment a command starts to act [s] (the camera-to-wheel latency varies with load, the motors
    # lag): where the command changes within an interval, the motion over it is uncertain by σ·Δv, σ·Δω.
    delay_sigma_s: float = 0.05
    # σ of the encoders' account of the motion, per unit of it (wheel radii, 50 Hz samples interpolated)
    odometry_fraction: float = 0.01
    # The floor's slip under each wheel [m per √m rolled] (a random walk: sim/robot.py's model, whose
    # default is the same 2 mm after 1 m) and the distance between the wheels it turns the robot by
    # (the motor driver's geometry.track_width_m).
    slip_sigma_per_sqrt_m: float = 0.002
    track_width_m: float = 0.40
    object_sigma_xy: float = 0.001  # random walk of a standing object [m/√s] (q = 1)
    object_sigma_theta: float = math.radians(0.02)  # [rad/√s]
    q_max: float = 1e6  # q at most: σ_xy·√q_max = 1 m/√s (a bed pushed 0.5 m and 25° in 1.5 s)
    nis_high: float = 6.0
    nis_smoothing: float = 0.3
    gate_chi2: float = 16.3  # χ²(3), 99.9 %
    candidate_speed: float = 1.0  # [m/s] a push the candidate track keeps up with (the goal camera moves
    candidate_turn_rate: float = math.radians(45.0)  # [rad/s]   with the bed's turn times 1.5 m, too)
    confirm_frames: int = 3
    # A candidate farther from the estimate than this is a different solution, not a push (a bed moves, it
    # does not jump): it must persist until a push at candidate_speed / candidate_turn_rate could have
    # carried the object there.  The suite saw the estimator hold a pose 1.1 m and 43° off for 7 frames.
    max_jump_xy: float = 0.5
    max_jump_theta: float = math.radians(25.0)
    # A pose whose own σ is beyond these is not acted on, nor counted towards acquiring or a move: far away
    # on a dozen matches the estimator gives them, and a wrong solution with them (the suite saw one 3 m and
    # 50° off, σ 0.12-0.19 m and 1.9-3°, three frames in a row).  A true pose at 5 m from the bed: σ ≈ 0.02 m.
    max_sigma_xy: float = 0.06
    max_sigma_theta: float = math.radians(1.0)

    def __post_init__(self) -> None:
        positive = (self.noise_xy, self.noise_theta, self.min_sigma_xy, self.min_sigma_theta, self.covariance_scale,
                    self.object_sigma_xy, self.object_sigma_theta, self.q_max, self.nis_high, self.gate_chi2,
                    self.candidate_speed, self.candidate_turn_rate, self.max_jump_xy, self.max_jump_theta,
                    self.max_sigma_xy, self.max_sigma_theta, self.track_width_m)  # fmt: skip
        if not all(value > 0 and math.isfinite(value) for value in positive):
            raise ValueError(f"filter noise levels, gates and speeds must be positive and finite: {self}")
        if not (self.motion_fraction >= 0 and self.delay_sigma_s >= 0 and self.odometry_fraction >= 0
                and self.slip_sigma_per_sqrt_m >= 0 and math.isfinite(self.slip_sigma_per_sqrt_m)
                and 0 < self.nis_smoothing <= 1 and self.q_max >= 1
                and self.confirm_frames >= 1):
            raise ValueError(f"filter: motion_fraction, delay_sigma_s, odometry_fraction, slip_sigma_per_sqrt_m ≥ 0, "
                             f"nis_smoothing in (0, 1], q_max ≥ 1, confirm_frames ≥ 1: {self}")


def filter_parameters_for(given: FilterParameters | None, noise_xy: float, noise_theta: float) -> FilterParameters:
    """A law's filter: `given`, or the defaults with the law's pose noise (for poses without a covariance;
    floored so a noise-free law still has a filter)."""
    if given is not None:
        return given
    return FilterParameters(noise_xy=max(noise_xy, 1e-6), noise_theta=max(noise_theta, 1e-8))


def filter_parameters_from_table(table: object, where: str, noise_xy: float, noise_theta: float) -> FilterParameters:
    """A config file's filter table (FilterParameters fields by name, angles in radians), checked; the fields
    it leaves out as filter_parameters_for gives them (the law's pose noise for poses without a covariance)."""
    if isinstance(table, FilterParameters):
        return table
    if not isinstance(table, dict):
        raise ValueError(f"{where}: a table of FilterParameters fields, got {table!r}")
    known = set(FilterParameters.__dataclass_fields__)
    unknown = set(table) - known
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    try:
        return dataclasses.replace(filter_parameters_for(None, noise_xy, noise_theta), **table)
    except TypeError as error:  # a value of the wrong type
        raise ValueError(f"{where}: {error}") from None


def covariance_matrix(flat: tuple[float, ...] | list[float] | None) -> FloatArray | None:
    """The 3×3 row-major (θ, t_x, t_y) covariance of a RelativePoseEstimate, or None if unusable."""
    if flat is None:
        return None
    matrix = np.asarray(flat, dtype=float).reshape(3, 3)
    if not np.all(np.isfinite(matrix)) or np.any(np.diag(matrix) < 0):
        return None
    return 0.5 * (matrix + matrix.T)


def _vector(pose: RelativePose) -> FloatArray:
    return np.array([pose.theta, pose.t_x, pose.t_y], dtype=float)


def _pose(x: FloatArray) -> RelativePose:
    return RelativePose(wrap_angle(float(x[0])), float(x[1]), float(x[2]))


def _difference(a: RelativePose, b: RelativePose) -> FloatArray:
    return np.array([wrap_angle(a.theta - b.theta), a.t_x - b.t_x, a.t_y - b.t_y])


class _Track:
    """One Gaussian over the relative pose, predicted with the commanded motion."""

    def __init__(self, pose: RelativePose, covariance: FloatArray) -> None:
        self.pose = pose
        self.covariance = covariance
        self.frames = 1
        self.age_s = 0.0  # since its first measurement

    def predict(self, arc: Pose2D, dt: float, object_q: FloatArray, motion_fraction: float,
                slip: tuple[float, float] = (0.0, 1.0)) -> None:
        """The body moved by `arc` (its frame before: x forward, y left) over dt, known to motion_fraction,
        on a floor that slips by slip = (σ per √m rolled per wheel, track width)."""
        c, s = math.cos(arc.yaw), math.sin(arc.yaw)
        f = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        distance = math.hypot(arc.x, arc.y)
        slip_sigma, track = slip
        # The wheels rolled d ∓ φ·b/2; their slips' variances add, σ² ∝ the distance each rolled.
        rolled = abs(distance - 0.5 * arc.yaw * track) + abs(distance + 0.5 * arc.yaw * track)
        slip_variance = slip_sigma**2 * rolled
        sigma_d = math.sqrt((motion_fraction * distance) ** 2 + 0.25 * slip_variance)
        sigma_phi = math.sqrt((motion_fraction * abs(arc.yaw)) ** 2 + slip_variance / track**2)
        self.pose = relative_pose_after(self.pose, arc)
        self.covariance = f @ self.covariance @ f.T + object_q
        self.add_motion_noise(sigma_d, sigma_phi)
        self.age_s += dt

    def add_motion_noise(self, sigma_d: float, sigma_phi: float) -> None:
        """The robot's own motion was uncertain by σ_d in position [m] and σ_φ in heading [rad]: a heading
        error also swings the goal's position by |t|·δφ."""
        swing = np.array([1.0, -self.pose.t_y, self.pose.t_x])  # ∂(θ, t_x, t_y)/∂Δφ
        self.covariance = (self.covariance + np.diag([0.0, sigma_d**2, sigma_d**2])
                           + sigma_phi**2 * np.outer(swing, swing))

    def innovation(self, measured: RelativePose, noise: FloatArray) -> tuple[FloatArray, FloatArray, float]:
        y = _difference(measured, self.pose)
        s = self.covariance + noise
        try:
            nis = float(y @ np.linalg.solve(s, y))
        except np.linalg.LinAlgError:  # absurd poses (1e9 m) leave S singular in floating point
            nis = math.inf
        if not math.isfinite(nis):
            nis = math.inf  # outside every gate: never fused (tests/test_controller_properties.py found it)
        return y, s, nis

    def update(self, y: FloatArray, s: FloatArray) -> None:
        try:
            gain = np.linalg.solve(s, self.covariance).T  # P Sᵀ⁻¹ = P S⁻¹ (both symmetric)
        except np.linalg.LinAlgError:
            return  # nothing to learn from a measurement whose uncertainty is not a covariance
        if not np.isfinite(gain).all():
            return
        self.pose = _pose(_vector(self.pose) + gain @ y)
        i_k = np.eye(3) - gain
        self.covariance = i_k @ self.covariance @ i_k.T + gain @ (s - self.covariance) @ gain.T  # Joseph form
        self.frames += 1


class PoseFilter:
    """See the module docstring.  `predict(command, dt)` then `update(pose, covariance)` per frame."""

    def __init__(self, params: FilterParameters = FilterParameters()) -> None:
        self.params = params
        self.reset()

    def reset(self) -> None:
        self._track: _Track | None = None
        self._candidate: _Track | None = None
        self.q_scale = 1.0
        self.nis_mean = 3.0
        self.rejected_in_a_row = 0
        self.last_nis = 0.0

    @property
    def estimate(self) -> RelativePose | None:
        return None if self._track is None else self._track.pose

    @property
    def covariance(self) -> FloatArray | None:
        return None if self._track is None else self._track.covariance.copy()

    def _object_q(self, dt: float, scale: float) -> FloatArray:
        p = self.params
        return scale * dt * np.diag([p.object_sigma_theta**2, p.object_sigma_xy**2, p.object_sigma_xy**2])

    def _candidate_q(self, dt: float) -> FloatArray:
        p = self.params
        step_xy, step_theta = p.candidate_speed * dt, p.candidate_turn_rate * dt
        return np.diag([step_theta**2, step_xy**2, step_xy**2])

    def measurement_noise(self, covariance: FloatArray | None) -> FloatArray:
        p = self.params
        floor = np.diag([p.min_sigma_theta**2, p.min_sigma_xy**2, p.min_sigma_xy**2])
        if covariance is None:
            return np.diag([p.noise_theta**2, p.noise_xy**2, p.noise_xy**2])
        noise = p.covariance_scale * covariance
        # Floor the diagonal, keep the correlations the estimator found.
        sigma = np.sqrt(np.maximum(np.diag(noise), 1e-300))
        floored = np.sqrt(np.maximum(np.diag(noise), np.diag(floor)))
        correlation = noise / np.outer(sigma, sigma)
        np.fill_diagonal(correlation, 1.0)
        return correlation * np.outer(floored, floored)

    def predict(self, command: Command, dt: float) -> None:
        """The robot held `command` for dt since the previous measurement."""
        with np.errstate(all="ignore"):
            self._predict(command, dt)

    def command_changed(self, before: Command, after: Command) -> None:
        """Within the interval just predicted the command went from `before` to `after`: when the change
        acted is known to delay_sigma_s, so the motion is uncertain by that times the change (the motion
        over [a, b] with delay τ is ∫ v from a−τ to b−τ; its derivative in τ is v(a−τ) − v(b−τ))."""
        sigma_t = self.params.delay_sigma_s
        with np.errstate(all="ignore"):  # absurd poses overflow here; update() drops a non-finite track
            for track in (self._track, self._candidate):
                if track is not None:
                    track.add_motion_noise(sigma_t * abs(after.v - before.v),
                                           sigma_t * abs(after.omega - before.omega))

    def predict_measured(self, moved: Pose2D, dt: float) -> None:
        """The encoders say the body moved by `moved` (its frame before) over dt since the previous
        measurement (odometry.py): no delay to model, known to odometry_fraction."""
        with np.errstate(all="ignore"):
            self._predict_arc(moved, dt, self.params.odometry_fraction)

    def _predict(self, command: Command, dt: float) -> None:
        self._predict_arc(arc_increment(command, dt), dt, self.params.motion_fraction)

    def _predict_arc(self, arc: Pose2D, dt: float, fraction: float) -> None:
        slip = (self.params.slip_sigma_per_sqrt_m, self.params.track_width_m)
        if self._track is not None:
            self._track.predict(arc, dt, self._object_q(dt, self.q_scale), fraction, slip)
        if self._candidate is not None:
            self._candidate.predict(arc, dt, self._candidate_q(dt), fraction, slip)

    def update(self, measured: RelativePose, covariance: FloatArray | None = None) -> Verdict:
        with np.errstate(all="ignore"):  # absurd inputs (±1e300) give inf/NaN: handled below, not warned
            verdict = self._update(measured, covariance)
        for track in ("_track", "_candidate"):
            current = getattr(self, track)
            if current is not None and not (np.all(np.isfinite(current.covariance))
                                            and all(math.isfinite(v) for v in current.pose)):
                setattr(self, track, None)  # overflowed: start again from the next measurement
        return verdict

    def too_uncertain(self, covariance: FloatArray | None) -> bool:
        """Is the estimator's own σ beyond what is worth acting on (max_sigma_xy, max_sigma_theta)?"""
        if covariance is None:
            return False
        p = self.params
        return not (covariance[0, 0] <= p.max_sigma_theta**2
                    and max(covariance[1, 1], covariance[2, 2]) <= p.max_sigma_xy**2)

    def _update(self, measured: RelativePose, covariance: FloatArray | None) -> Verdict:
        p = self.params
        if self.too_uncertain(covariance):
            if self._track is not None:
                self.rejected_in_a_row += 1  # the estimate coasts on the commands meanwhile: bounded the same
            return Verdict.UNCERTAIN
        noise = self.measurement_noise(covariance)
        if self._track is not None:
            y, s, nis = self._track.innovation(measured, noise)
            self.last_nis = nis
            if nis <= p.gate_chi2:
                self._track.update(y, s)
                self._candidate = None
                self.rejected_in_a_row = 0
                self._adapt(nis)
                return Verdict.ACCEPTED
            self.rejected_in_a_row += 1
        if self._follow_candidate(measured, noise):
            assert self._candidate is not None
            acquired = self._track is None
            self._track, self._candidate = self._candidate, None
            self.rejected_in_a_row = 0
            self.nis_mean = 3.0
            self.q_scale = 1.0 if acquired else p.q_max
            return Verdict.ACCEPTED if acquired else Verdict.MOVED
        return Verdict.ACQUIRING if self._track is None else Verdict.REJECTED

    def _follow_candidate(self, measured: RelativePose, noise: FloatArray) -> bool:
        """Feed a measurement the main track did not take to the candidate; True once it is confirmed."""
        if self._candidate is not None:
            y, s, nis = self._candidate.innovation(measured, noise)
            if nis <= self.params.gate_chi2:
                self._candidate.update(y, s)
            else:
                self._candidate = None
        if self._candidate is None:
            self._candidate = _Track(measured, noise.copy())
        return self._candidate.frames >= self.params.confirm_frames and self._plausible_move(self._candidate)

    def _plausible_move(self, candidate: _Track) -> bool:
        """Could a pushed object have got from the estimate to the candidate in the candidate's lifetime?"""
        if self._track is None:
            return True  # acquisition: any three consistent poses
        p = self.params
        jump = _difference(candidate.pose, self._track.pose)
        return (math.hypot(jump[1], jump[2]) <= p.max_jump_xy + p.candidate_speed * candidate.age_s
                and abs(jump[0]) <= p.max_jump_theta + p.candidate_turn_rate * candidate.age_s)

    def _adapt(self, nis: float) -> None:
        p = self.params
        self.nis_mean += p.nis_smoothing * (nis - self.nis_mean)
        if self.nis_mean > p.nis_high:
            self.q_scale = min(p.q_max, 4.0 * self.q_scale)
        elif self.nis_mean < 3.0:
            self.q_scale = max(1.0, 0.7 * self.q_scale)


class DelayedPoseFilter:
    """A PoseFilter whose motion prediction uses the commands the wheels were following.

    A command computed now moves the wheels `motion_delay_s` later (the camera-to-wheel
    latency plus the motors' lag), so between two measurements the robot followed the
    commands sent `motion_delay_s` earlier, each held until the next.  The laws record
    every command they send (`sent`) and step the filter once per measurement (`step`);
    `in_flight` gives the commands already sent but not yet acting, for a law that evaluates
    itself at the pose they will lead to (a Smith predictor).
    """

    def __init__(self, params: FilterParameters, motion_delay_s: float) -> None:
        if not (motion_delay_s >= 0.0 and math.isfinite(motion_delay_s)):
            raise ValueError(f"motion_delay_s must be finite and ≥ 0, got {motion_delay_s}")
        self.params = params
        self.motion_delay_s = motion_delay_s
        self.reset()

    def reset(self) -> None:
        self.filter = PoseFilter(self.params)
        self._clock_s = 0.0
        self._sent: collections.deque[tuple[float, Command]] = collections.deque([(-math.inf, STOP)])

    @property
    def estimate(self) -> RelativePose | None:
        return self.filter.estimate

    def step(self, measured: RelativePose, dt: float, covariance: FloatArray | None,
             moved: Pose2D | None = None) -> Verdict:
        """dt since the previous measurement: predict over it with the motion the encoders measured
        (`moved`, odometry.py) or, without it, the delayed commands; then update."""
        start, self._clock_s = self._clock_s - self.motion_delay_s, self._clock_s + dt
        end = self._clock_s - self.motion_delay_s
        while len(self._sent) > 1 and self._sent[1][0] <= start:
            self._sent.popleft()
        if moved is not None:
            self.filter.predict_measured(moved, dt)
        else:
            pieces = self._pieces(start, end)
            for piece, command in pieces:
                self.filter.predict(command, piece)
            if pieces:
                self.filter.command_changed(pieces[0][1], pieces[-1][1])
        return self.filter.update(measured, covariance)

    def sent(self, command: Command) -> None:
        """The command the law just sent (it acts from now + motion_delay_s)."""
        self._sent.append((max(self._clock_s, self._sent[-1][0]), command))  # after a halt: in order

    def halt(self, after_s: float) -> None:
        """The robot was stopped `after_s` after the last measurement (the loop held it: poses went stale)."""
        self._sent.append((self._clock_s + max(0.0, after_s), STOP))

    def in_flight(self) -> list[tuple[float, Command]]:
        """(duration, command) pieces from the last measurement's acting command to the newest one sent,
        over the next motion_delay_s: what moves the robot before the next command acts."""
        return self._pieces(self._clock_s - self.motion_delay_s, self._clock_s)

    def _pieces(self, start: float, end: float) -> list[tuple[float, Command]]:
        sent = list(self._sent)
        pieces: list[tuple[float, Command]] = []
        for index, (since, command) in enumerate(sent):
            until = sent[index + 1][0] if index + 1 < len(sent) else math.inf
            piece = min(until, end) - max(since, start)
            if piece > 0.0:
                pieces.append((piece, command))
            if until >= end:
                break
        return pieces
