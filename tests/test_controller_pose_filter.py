"""The pose filter of the practical and timed laws: a wild pose moves nothing, a moved object is followed.

Closed loop at 30 Hz with pose noise of σ = 2 mm / 0.05°; the robot is integrated exactly
(kinematics.integrate_unicycle) and the truth is `relative_camera_pose`, independent of the filter.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from components.controller.base import Command
from components.controller.kinematics import integrate_unicycle
from components.controller.pose_filter import DelayedPoseFilter, FilterParameters, PoseFilter, Verdict
from components.controller.practical import PracticalController, PracticalParameters
from components.controller.timed import TimedController, TimedParameters
from interfaces.frames import Pose2D, RelativePose, relative_camera_pose
from interfaces.messages import ControllerMode

DT = 1.0 / 30.0
SIGMA_XY, SIGMA_THETA = 0.002, math.radians(0.05)
# The robot here follows each command at once: both laws told so (no motion delay to predict through).
LAWS = {"practical": PracticalController, "timed": lambda: TimedController(TimedParameters(motion_delay_s=0.0))}
filtered_laws = pytest.mark.parametrize("law", sorted(LAWS))


def _run(goal_at, frames: int, corrupt=lambda k, pose: pose, seed: int = 0,
         start: Pose2D = Pose2D(-2.0, 0.4, 0.1), law: str = "practical"):  # noqa: ANN202
    """Robot world poses, frame by frame; `goal_at(k)` is the goal camera at frame k, `corrupt(k, pose)`
    may replace the measurement of frame k."""
    rng = np.random.default_rng(seed)
    controller = LAWS[law]()
    pose, poses = start, []
    for k in range(frames):
        true = relative_camera_pose(pose, goal_at(k))
        measured = RelativePose(true.theta + rng.normal(0, SIGMA_THETA), true.t_x + rng.normal(0, SIGMA_XY),
                                true.t_y + rng.normal(0, SIGMA_XY))
        pose = integrate_unicycle(pose, controller.step(corrupt(k, measured), DT), DT)
        poses.append(pose)
    return poses, controller


@filtered_laws
@pytest.mark.parametrize("outlier_frame", [45, 300, 1700])  # approaching, in Γ (practical) / closing in, parked
def test_a_one_metre_outlier_moves_the_robot_by_less_than_five_millimetres(outlier_frame: int, law: str) -> None:
    goal = Pose2D(0.0, 0.0, 0.0)
    clean, _ = _run(lambda k: goal, 1800, law=law)

    def outlier(k: int, pose: RelativePose) -> RelativePose:
        return RelativePose(pose.theta + 0.2, pose.t_x + 1.0, pose.t_y - 0.3) if k == outlier_frame else pose

    corrupted, controller = _run(lambda k: goal, 1800, outlier, law=law)
    deviation = max(math.hypot(a.x - b.x, a.y - b.y) for a, b in zip(clean, corrupted))
    assert deviation < 0.005
    assert controller.mode is ControllerMode.PARKED


@filtered_laws
def test_a_real_jump_of_thirty_centimetres_is_accepted_within_five_frames(law: str) -> None:
    # Parked, then the object jumps 0.3 m (a push) and stays there.
    old, new = Pose2D(0.0, 0.0, 0.0), Pose2D(0.3, 0.0, 0.0)
    push_frame = 500
    rng = np.random.default_rng(3)
    controller, pose = LAWS[law](), Pose2D(-1.0, 0.1, 0.05)
    estimates_after_push = []
    for k in range(push_frame + 20):
        goal = old if k < push_frame else new
        true = relative_camera_pose(pose, goal)
        measured = RelativePose(true.theta + rng.normal(0, SIGMA_THETA), true.t_x + rng.normal(0, SIGMA_XY),
                                true.t_y + rng.normal(0, SIGMA_XY))
        pose = integrate_unicycle(pose, controller.step(measured, DT), DT)
        if push_frame <= k < push_frame + 5:
            estimate = controller.estimate
            estimates_after_push.append(math.hypot(estimate.t_x - true.t_x, estimate.t_y - true.t_y))
    assert estimates_after_push[0] > 0.25  # the first frame of the jump is not believed yet
    assert estimates_after_push[-1] < 0.01  # five frames later it is
    # and the robot drives to the new goal (the timed law, parked, first waits 0.3 s for the object to be
    # still: a jump looks like a move until then)
    assert controller.mode is not ControllerMode.PARKED


@filtered_laws
def test_a_push_over_three_seconds_is_followed_frame_by_frame(law: str) -> None:
    # The bed pushed 0.3 m sideways and turned 10° with a smoothstep over 3 s (sim/scenarios/bed_pushed).
    def goal_at(k: int) -> Pose2D:
        s = min(max((k * DT - 10.0) / 3.0, 0.0), 1.0)
        s = s * s * (3.0 - 2.0 * s)
        return Pose2D(0.0, 0.3 * s, math.radians(10.0) * s)

    rng = np.random.default_rng(5)
    controller, pose, errors = LAWS[law](), Pose2D(-1.0, 0.1, 0.05), []
    for k in range(int(14.0 / DT)):
        true = relative_camera_pose(pose, goal_at(k))
        measured = RelativePose(true.theta + rng.normal(0, SIGMA_THETA), true.t_x + rng.normal(0, SIGMA_XY),
                                true.t_y + rng.normal(0, SIGMA_XY))
        pose = integrate_unicycle(pose, controller.step(measured, DT), DT)
        if k * DT > 9.0 and controller.estimate is not None:
            estimate = controller.estimate
            errors.append(math.hypot(estimate.t_x - true.t_x, estimate.t_y - true.t_y))
    assert max(errors) < 0.02  # never acts on a pose 2 cm from the truth, push or no push


@filtered_laws
def test_nothing_is_acted_on_before_three_consistent_poses(law: str) -> None:
    controller = LAWS[law]()
    wild = [RelativePose(0.0, 2.0, 0.0), RelativePose(0.5, 0.5, 1.0), RelativePose(0.0, 2.0, 0.0)]
    for pose in wild:  # no three agree: standing still
        assert controller.step(pose, DT) == Command(0.0, 0.0)
        assert controller.mode is ControllerMode.ACQUIRING
    for _ in range(3):
        controller.step(RelativePose(0.0, 2.0, 0.0), DT)
    assert controller.mode is not ControllerMode.ACQUIRING and controller.estimate is not None


def test_the_filter_averages_a_standing_object_and_uses_the_estimators_covariance() -> None:
    rng = np.random.default_rng(1)
    pose_filter, truth = PoseFilter(FilterParameters()), RelativePose(0.02, 1.5, -0.1)
    errors = []
    for _ in range(300):
        pose_filter.predict(Command(0.0, 0.0), DT)
        measured = RelativePose(truth.theta + rng.normal(0, SIGMA_THETA), truth.t_x + rng.normal(0, SIGMA_XY),
                                truth.t_y + rng.normal(0, SIGMA_XY))
        verdict = pose_filter.update(measured, np.diag([SIGMA_THETA**2, SIGMA_XY**2, SIGMA_XY**2]))
        assert verdict in (Verdict.ACCEPTED, Verdict.ACQUIRING)
        if pose_filter.estimate is not None:
            errors.append(math.hypot(pose_filter.estimate.t_x - truth.t_x, pose_filter.estimate.t_y - truth.t_y))
    # σ of the 2-D error of one sample is 2.5 mm (Rayleigh mean); the filter's is several times lower.
    assert float(np.mean(errors[-200:])) < 0.001
    # A sample its covariance calls ten times less certain barely moves the estimate.
    before = pose_filter.estimate
    pose_filter.predict(Command(0.0, 0.0), DT)
    pose_filter.update(RelativePose(truth.theta, truth.t_x + 0.02, truth.t_y),
                       np.diag([SIGMA_THETA**2, 0.02**2, 0.02**2]))
    assert abs(pose_filter.estimate.t_x - before.t_x) < 0.002


def test_strict_mode_acts_on_the_raw_pose() -> None:
    controller = PracticalController(PracticalParameters(strict=True))
    controller.step(RelativePose(0.1, 2.0, 0.3), DT)
    assert controller.estimate == RelativePose(0.1, 2.0, 0.3)


@filtered_laws
def test_a_fast_push_at_ten_hertz_is_followed_within_two_frames_of_its_motion(law: str) -> None:
    """The suite's hardest push: 0.5 m and 25° in 1.5 s (the goal camera moves up to ~1 m/s), 10 Hz camera.
    The estimate may lag the truth by what 2 frames of the push move it (the confirmation's price), never more."""
    dt = 0.1

    def goal_at(t: float) -> Pose2D:
        s = min(max((t - 10.0) / 1.5, 0.0), 1.0)
        s = s * s * (3.0 - 2.0 * s)
        return Pose2D(0.0, 0.5 * s, math.radians(25.0) * s).compose(Pose2D(1.5, 0.0, math.pi))

    rng = np.random.default_rng(5)
    controller, pose = LAWS[law](), Pose2D(2.7, 0.1, math.pi + 0.05)
    errors, steps = [], []
    for k in range(int(16.0 / dt)):
        t = k * dt
        true = relative_camera_pose(pose, goal_at(t))
        measured = RelativePose(true.theta + rng.normal(0, SIGMA_THETA), true.t_x + rng.normal(0, SIGMA_XY),
                                true.t_y + rng.normal(0, SIGMA_XY))
        pose = integrate_unicycle(pose, controller.step(measured, dt), dt)
        if t > 9.0:
            estimate = controller.estimate
            errors.append(math.hypot(estimate.t_x - true.t_x, estimate.t_y - true.t_y))
            before = relative_camera_pose(pose, goal_at(t - 2 * dt))
            steps.append(math.hypot(before.t_x - true.t_x, before.t_y - true.t_y))
    assert max(errors) < 0.06
    assert max(errors) < max(steps) + 0.01
    assert errors[-1] < 0.005  # and it settles on the new goal


def test_a_consistent_wrong_solution_far_from_the_estimate_is_not_taken_for_a_push() -> None:
    # The estimator held a pose 1.1 m and 43° off for 7 frames in a suite run: three consistent frames
    # make a pushed bed (0.3 m above), not a jump no bed makes; it is taken only if it persists until a
    # push at 1 m/s and 45°/s could have got there.
    rng = np.random.default_rng(2)
    pose_filter, truth = PoseFilter(FilterParameters()), RelativePose(0.05, 2.5, 0.3)
    wrong = RelativePose(truth.theta + math.radians(43.0), truth.t_x - 0.9, truth.t_y + 0.6)

    def noisy(pose: RelativePose) -> RelativePose:
        return RelativePose(pose.theta + rng.normal(0, SIGMA_THETA), pose.t_x + rng.normal(0, SIGMA_XY),
                            pose.t_y + rng.normal(0, SIGMA_XY))

    for _ in range(30):
        pose_filter.predict(Command(0.0, 0.0), DT)
        pose_filter.update(noisy(truth))
    verdicts = []
    for _ in range(7):
        pose_filter.predict(Command(0.0, 0.0), DT)
        verdicts.append(pose_filter.update(noisy(wrong)))
    assert verdicts == [Verdict.REJECTED] * 7
    assert abs(pose_filter.estimate.t_x - truth.t_x) < 0.005  # still the truth
    for _ in range(3):  # the truth again: taken at once
        pose_filter.predict(Command(0.0, 0.0), DT)
        assert pose_filter.update(noisy(truth)) is Verdict.ACCEPTED
    for _ in range(40):  # the other pose for well over a second: the object is there now
        pose_filter.predict(Command(0.0, 0.0), DT)
        verdict = pose_filter.update(noisy(wrong))
    assert verdict is Verdict.ACCEPTED and abs(pose_filter.estimate.t_x - wrong.t_x) < 0.01


@pytest.mark.parametrize("true_delay_s", [0.1, 0.2])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_reversal_at_three_metres_is_followed_when_the_wheels_act_later_or_sooner_than_modelled(
        true_delay_s: float, seed: int) -> None:
    # Seen in the suite (seed 12, 10 Hz): backing off, then turning in, 3 m from the goal; the filter
    # predicted the reversal 0.05 s off and, trusting its prediction at v ≈ 0, acted on poses 16-29 mm off
    # while the raw ones were within 11 mm.  The wheels here follow each command true_delay_s late, the
    # filter is told 0.15 s; poses σ = 8 mm / 0.05° with that covariance.
    dt, sigma_xy, sigma_theta, fine = 0.1, 0.008, math.radians(0.05), 0.001
    rng = np.random.default_rng(seed)
    covariance = np.diag([sigma_theta**2, sigma_xy**2, sigma_xy**2])
    delayed = DelayedPoseFilter(FilterParameters(), motion_delay_s=0.15)
    goal, robot = Pose2D(0.0, 0.0, 0.0), Pose2D(-3.0, 0.5, 0.2)
    sent: list[tuple[float, Command]] = []
    v, omega, errors = -0.4, 0.3, []
    for k in range(60):
        if k >= 20:  # reverse at 1 m/s², swing the camera the other way at 2 rad/s²
            v, omega = min(0.4, v + 1.0 * dt), max(-0.5, omega - 2.0 * dt)
        true = relative_camera_pose(robot, goal)
        delayed.step(RelativePose(true.theta + rng.normal(0, sigma_theta), true.t_x + rng.normal(0, sigma_xy),
                                  true.t_y + rng.normal(0, sigma_xy)), dt, covariance)
        if k > 5:
            errors.append(math.hypot(delayed.estimate.t_x - true.t_x, delayed.estimate.t_y - true.t_y))
        command = Command(v, omega)
        delayed.sent(command)
        sent.append((k * dt, command))
        for i in range(round(dt / fine)):
            acting_since = k * dt + i * fine - true_delay_s
            acting = next((c for since, c in reversed(sent) if since <= acting_since), Command(0.0, 0.0))
            robot = integrate_unicycle(robot, acting, fine)
    assert max(errors) < 0.02  # without the command-timing term: 60-75 mm in 5 of these 6 runs


def test_a_pose_the_estimator_itself_calls_too_uncertain_is_neither_acted_on_nor_acquired() -> None:
    # Seed 31 of the suite: 6.5 m from the bed on 13 matches the estimator gave poses 3 m and 50° off with
    # σ 0.12-0.19 m and 2-3°, consistent for frames on end; three of them were acquired and acted on.
    rng = np.random.default_rng(4)
    truth = RelativePose(0.05, 2.5, 0.3)
    wrong = RelativePose(truth.theta + math.radians(50.0), truth.t_x - 2.5, truth.t_y + 1.7)
    loose = np.diag([math.radians(2.5) ** 2, 0.15**2, 0.15**2])
    tight = np.diag([SIGMA_THETA**2, SIGMA_XY**2, SIGMA_XY**2])

    def noisy(pose: RelativePose) -> RelativePose:
        return RelativePose(pose.theta + rng.normal(0, SIGMA_THETA), pose.t_x + rng.normal(0, SIGMA_XY),
                            pose.t_y + rng.normal(0, SIGMA_XY))

    fresh = PoseFilter(FilterParameters())
    assert [fresh.update(noisy(wrong), loose) for _ in range(10)] == [Verdict.UNCERTAIN] * 10
    assert fresh.estimate is None  # ten consistent poses, none of them worth acting on
    pose_filter = PoseFilter(FilterParameters())
    for _ in range(30):
        pose_filter.predict(Command(0.0, 0.0), DT)
        pose_filter.update(noisy(truth), tight)
    for _ in range(60):  # two seconds of them: never taken for a push
        pose_filter.predict(Command(0.0, 0.0), DT)
        assert pose_filter.update(noisy(wrong), loose) is Verdict.UNCERTAIN
    assert math.hypot(pose_filter.estimate.t_x - truth.t_x, pose_filter.estimate.t_y - truth.t_y) < 0.005
    assert pose_filter.rejected_in_a_row == 60  # the law brakes after max_rejected of them


@pytest.mark.parametrize(("v", "omega"), [(0.3, 0.0), (-0.2, 0.3), (0.05, 0.8)])
def test_the_filter_expects_the_heading_error_the_floors_slip_gives_the_odometry(v: float, omega: float) -> None:
    """The simulator's floor (sim/robot.py: each wheel's ground distance a random walk in the distance it rolls,
    independent of this filter) against the encoders' account of the same 0.1 s: the filter's predicted heading
    variance is the spread the slip really gives, not the odometry_fraction share (0.02° at 0.3 m/s straight:
    it rejected the true pose after such a stretch, the slip being 0.07°)."""
    from interfaces.diff_drive import DiffDriveGeometry
    from sim.robot import DiffDriveRobot, DriveParams, MotorParams, OdometryNoise

    geometry = DiffDriveGeometry(wheel_radius_m=0.08, track_width_m=0.40)
    instant = MotorParams(time_constant_s=0.0, max_acceleration_turns_s2=1e9, max_velocity_turns_s=1e6)
    params = DriveParams(geometry, 10.0, 1, -1, instant)
    period = 0.1
    errors, arcs = [], []
    for seed in range(300):
        robot = DiffDriveRobot(params, Pose2D(0.0, 0.0, 0.0), OdometryNoise(slip_sigma_per_sqrt_m=0.002, seed=seed))
        robot.set_twist_setpoints(v, omega)
        robot.left.velocity_turns_s, robot.right.velocity_turns_s = robot.left.setpoint_turns_s, robot.right.setpoint_turns_s
        before = (robot.left.position_turns, robot.right.position_turns)
        robot.advance(period, 0.001)
        counted = geometry.pose_increment(params.wheel_rad(robot.left.position_turns - before[0], params.left_direction),
                                          params.wheel_rad(robot.right.position_turns - before[1], params.right_direction))
        errors.append(math.remainder(counted.yaw - robot.pose.yaw, math.tau))
        arcs.append(counted)
    measured_sigma = float(np.std(errors))
    assert measured_sigma > math.radians(0.01)  # the floor does slip: the check below is not vacuous

    flt = PoseFilter(FilterParameters(odometry_fraction=0.0, slip_sigma_per_sqrt_m=0.002, track_width_m=0.40,
                                      object_sigma_theta=1e-12, object_sigma_xy=1e-12, confirm_frames=1))
    flt.update(RelativePose(0.0, 1.0, 0.0), np.diag([1e-12, 1e-12, 1e-12]))
    before_variance = flt.covariance[0, 0]
    flt.predict_measured(arcs[0], period)
    predicted_sigma = math.sqrt(flt.covariance[0, 0] - before_variance)
    assert predicted_sigma == pytest.approx(measured_sigma, rel=0.2)
