"""The timed law (issue 14): parks within 1 cm / 0.5° with the object in view, in less than twice the
turn–drive–turn time, with pose noise and a camera-to-wheel delay; its mechanisms one by one."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from components.controller.base import ControllerInputError, ControllerMode
from components.controller.config import ControllerConfig, build_law
from components.controller.kinematics import integrate_unicycle
from components.controller.paper_cases import PAPER_CASES, make_controller, run_metrics, simulate
from components.controller.parking_bench import (
    CAMERA_HALF_FOV_DEG,
    OUR_LIMITS,
    SHIPPED_STARTS,
    BenchConditions,
    make_law,
    pushed_starts,
    random_starts,
    simulate_parking,
)
from components.controller.timed import TimedController, TimedParameters, TimedPhase, rest_to_rest_rate
from interfaces.frames import Pose2D, RelativePose, relative_camera_pose
from interfaces.reference_time import turn_drive_turn

GOAL = Pose2D(0.0, 0.0, 0.0)
CONDITIONS = BenchConditions(duration_s=30.0)  # 30 Hz, 2 periods of delay, 50 ms motor lag, σ 2 mm / 0.05°


def _park(law: str, start: Pose2D, seed: int = 0, conditions: BenchConditions = CONDITIONS) -> dict:
    controller, limits = make_law(law, conditions)
    return simulate_parking(controller, limits, start, GOAL, conditions, seed=seed)


@pytest.mark.parametrize("name", sorted(SHIPPED_STARTS))
@pytest.mark.parametrize("seed", [0, 1])
def test_parks_the_shipped_starts_in_view_within_twice_the_floor(name: str, seed: int) -> None:
    start = SHIPPED_STARTS[name]
    run = _park("timed", start, seed)
    reference = turn_drive_turn(start, GOAL, OUR_LIMITS).total_s
    assert run["park_s"] is not None and run["final_xy_mm"] < 10.0 and run["final_heading_deg"] < 0.5
    assert run["park_s"] <= 2.0 * reference
    assert run["worst_object_bearing_deg"] < CAMERA_HALF_FOV_DEG
    assert run["stopped_s"] < CONDITIONS.duration_s - 1.0  # it stopped: parked, not dithering


def _spread() -> dict[str, Pose2D]:
    return {**SHIPPED_STARTS, **dict(list(random_starts(40).items())[:12])}


def test_over_a_spread_of_starts_p90_is_within_twice_the_floor_and_all_park_in_view() -> None:
    ratios = []
    for start in _spread().values():
        run = _park("timed", start)
        assert run["park_s"] is not None and run["worst_object_bearing_deg"] < CAMERA_HALF_FOV_DEG
        ratios.append(run["park_s"] / turn_drive_turn(start, GOAL, OUR_LIMITS).total_s)
    assert np.percentile(ratios, 90) <= 2.0


def test_at_ten_hertz_with_a_quarter_second_of_delay_every_start_of_the_spread_parks_in_view() -> None:
    # random31 (from the side, the object at the view's edge) once drove in at 37° off the goal's heading: its
    # bearing to the goal point was within the steering tolerance, the heading it would arrive with was not.
    conditions = BenchConditions(rate_hz=10.0, delay_periods=2, duration_s=40.0)
    for seed, start in enumerate(random_starts(40).values()):
        run = _park("timed", start, seed, conditions)
        assert run["park_s"] is not None and run["worst_object_bearing_deg"] < CAMERA_HALF_FOV_DEG, (seed, run)


def test_a_pushed_start_is_the_old_goal_seen_from_the_goal_of_the_moved_object() -> None:
    for start in pushed_starts(30, seed=3).values():
        # The new goal in the old goal's frame (where the parked robot stands): the inverse of the start.
        c, s = math.cos(start.yaw), math.sin(start.yaw)
        goal_x, goal_y, goal_yaw = -(c * start.x + s * start.y), s * start.x - c * start.y, -start.yaw
        # The object's centre is 1.5 m ahead of its goal: it moved 5-50 cm from (1.5, 0), turned at most 25°.
        centre = (goal_x + 1.5 * math.cos(goal_yaw), goal_y + 1.5 * math.sin(goal_yaw))
        assert 0.05 <= math.hypot(centre[0] - 1.5, centre[1]) <= 0.5 + 1e-9
        assert abs(math.degrees(goal_yaw)) <= 25.0 + 1e-9


@pytest.mark.parametrize("rate_hz, delay_periods", [(10.0, 1), (30.0, 2)])
def test_after_a_push_it_parks_again_in_view_at_p50_within_twice_the_floor(rate_hz: float, delay_periods: int) -> None:
    # Corrections after a push are where the view costs most (backing off for room): the suite's slowest.
    conditions = BenchConditions(rate_hz=rate_hz, delay_periods=delay_periods, duration_s=30.0)
    ratios = []
    for seed, start in enumerate(pushed_starts(16, seed=5).values()):
        run = _park("timed", start, seed, conditions)
        assert run["park_s"] is not None and run["final_xy_mm"] < 10.0 and run["final_heading_deg"] < 0.5
        assert run["worst_object_bearing_deg"] < CAMERA_HALF_FOV_DEG
        ratios.append(run["park_s"] / turn_drive_turn(start, GOAL, OUR_LIMITS).total_s)
    # (200 such starts at 10 Hz, `objservo bench parking --rate 10 --delay 1 --laws timed --starts 0 --pushes 200
    # --seed 7`: p50 / p90 1.71 / 2.03; 16 spread wider)
    assert np.percentile(ratios, 50) <= 2.0 and np.percentile(ratios, 90) <= 3.0


def test_more_accurate_than_park_kuipers_and_faster_than_nav2s_docking() -> None:
    timed_s, nav2_s = [], []
    for start in _spread().values():
        timed = _park("timed", start)
        ours, nav2 = _park("park_kuipers_ours", start), _park("park_kuipers_nav2", start)
        # Park–Kuipers stops within 5 cm, by design; at our speed never within 1 cm and 0.5° together.
        assert ours["park_s"] is None
        assert timed["park_s"] is not None and timed["final_xy_mm"] < 10.0 and timed["final_heading_deg"] < 0.5
        timed_s.append(timed["park_s"])
        nav2_s.append(nav2["stopped_s"])  # when Nav2's docking stopped (5 cm out, now and then closer)
    assert np.median(timed_s) < np.median(nav2_s)


@pytest.mark.parametrize("case", PAPER_CASES, ids=lambda c: f"case{c.number}")
def test_the_paper_cases_converge_without_reversing_in_a_fraction_of_the_papers_time(case) -> None:
    run = simulate(case, make_controller("timed", case, None), 0.01, 40.0)
    metrics = run_metrics(run)
    assert metrics["converge_time_s"] is not None and metrics["converge_time_s"] < 20.0  # the paper's: 57–63 s
    assert metrics["v_sign_changes"] == 0
    assert run.modes[-1] == ControllerMode.PARKED.value


def test_limits_hold_and_it_stays_parked_under_noise() -> None:
    params = TimedParameters(motion_delay_s=0.0)
    controller, dt = TimedController(params), 1.0 / 30.0
    rng = np.random.default_rng(3)
    pose, previous, commands, modes = SHIPPED_STARTS["start_left"], (0.0, 0.0), [], []
    for _ in range(int(25.0 / dt)):
        true = relative_camera_pose(pose, GOAL)
        measured = RelativePose(true.theta + rng.normal(0.0, math.radians(0.05)), true.t_x + rng.normal(0.0, 0.002),
                                true.t_y + rng.normal(0.0, 0.002))
        command = controller.step(measured, dt)
        assert abs(command.v) <= params.v_max + 1e-12 and abs(command.omega) <= params.omega_max + 1e-12
        assert abs(command.v - previous[0]) <= params.accel_max * dt + 1e-12
        assert abs(command.omega - previous[1]) <= params.alpha_max * dt + 1e-12
        previous = command
        commands.append(command)
        modes.append(controller.mode)
        pose = integrate_unicycle(pose, command, dt)
    first_parked = modes.index(ControllerMode.PARKED)
    assert set(modes[first_parked:]) == {ControllerMode.PARKED}
    final = relative_camera_pose(pose, GOAL)
    assert math.hypot(final.t_x, final.t_y) < 0.006 and abs(math.degrees(final.theta)) < 0.3


def test_a_sideways_push_near_the_goal_backs_off_in_view_and_parks_again() -> None:
    # The bed pushed 0.3 m and turned 10° while the robot was nearly parked: 0.54 m to the side, 0.1 m behind.
    start = Pose2D(-0.1, -0.54, math.radians(-12.0))
    phases = []
    controller, limits = make_law("timed", CONDITIONS)
    run = simulate_parking(controller, limits, start, GOAL, CONDITIONS,
                           on_step=lambda t, pose, command: phases.append(controller.phase))
    assert TimedPhase.BACKING_OFF in phases
    assert run["park_s"] is not None and run["worst_object_bearing_deg"] < CAMERA_HALF_FOV_DEG


def test_the_final_rotation_never_overshoots() -> None:
    controller, dt = TimedController(TimedParameters(noise_xy=0.0, noise_theta=0.0, motion_delay_s=0.0)), 1.0 / 30.0
    pose, yaws = Pose2D(0.0, 0.0, 0.6), []
    for _ in range(150):
        command = controller.step(relative_camera_pose(pose, GOAL), dt)
        assert command.v == 0.0
        pose = integrate_unicycle(pose, command, dt)
        yaws.append(pose.yaw)
    assert controller.phase is TimedPhase.PARKED and min(yaws) >= 0.0 and pose.yaw < math.radians(0.15)


@given(error=st.floats(-10.0, 10.0), rate_max=st.floats(1e-3, 5.0), decel=st.floats(1e-3, 5.0),
       horizon=st.floats(1e-3, 2.0))
def test_the_rest_to_rest_step_never_overshoots(error: float, rate_max: float, decel: float, horizon: float) -> None:
    rate = rest_to_rest_rate(error, rate_max, decel, horizon)
    assert abs(rate) <= rate_max
    # Held for the horizon, it covers at most the error (compared as a rate: error·(1/horizon) for a subnormal
    # error would round the product up by an ulp).
    assert abs(rate) <= abs(error) / horizon * (1 + 1e-12)
    assert rate == 0.0 or math.copysign(1.0, rate) == math.copysign(1.0, error)


@pytest.mark.parametrize("rate_hz, delay_periods, median_ratio", [(10.0, 1, 1.35), (30.0, 2, 1.15)])
def test_the_last_stretch_drives_in_steering_instead_of_stopping_to_re_aim(rate_hz: float, delay_periods: int,
                                                                          median_ratio: float) -> None:
    # 0.38 m behind the goal, 2 cm aside, heading 5.6° off: one aim on the spot, then in, steering on the way.
    # Stopping to re-aim whenever the sideways miss exceeded 1.5 mm (the filtered pose's noise), the median of
    # ten noise seeds was 1.45× the floor at 10 Hz and 1.25× at 30 Hz.
    start = Pose2D(-0.38, 0.021, math.radians(5.6))
    conditions = BenchConditions(rate_hz=rate_hz, delay_periods=delay_periods, duration_s=12.0)
    floor = turn_drive_turn(start, GOAL, OUR_LIMITS).total_s
    ratios = []
    for seed in range(10):
        run = _park("timed", start, seed, conditions)
        assert run["park_s"] is not None and run["final_xy_mm"] < 10.0 and run["final_heading_deg"] < 0.5, run
        assert run["v_sign_changes"] == 0  # never past the goal and back
        ratios.append(run["park_s"] / floor)
    assert np.median(ratios) <= median_ratio, ratios


@pytest.mark.parametrize("rate_hz", [10.0, 30.0])
@pytest.mark.parametrize(("start", "name"), [(Pose2D(0.0, 0.0, math.radians(12.0)), "a 12° final rotation"),
                                             (Pose2D(-0.16, 0.0, 0.0), "the last 16 cm straight in")])
def test_the_terminal_branches_are_fast_at_ten_hertz_and_never_overshoot(rate_hz: float, start: Pose2D,
                                                                         name: str) -> None:
    """The terminal branches close at most error/horizon per step, the horizon a period plus the delay's
    variation: with the commands acting two periods and the motors' lag late (modelled), a 12° turn or a
    16 cm drive ends in the tolerance without crossing the goal; the turn in under twice the turn–drive–turn
    time at 10 Hz as at 30 Hz (closing a quarter per period, 10 Hz took 1.8 s, 2.8× its floor of 0.65 s)."""
    conditions = BenchConditions(rate_hz=rate_hz, duration_s=8.0)
    controller, limits = make_law("timed", conditions)
    signs = []
    run = simulate_parking(controller, limits, start, GOAL, conditions, seed=3,
                           on_step=lambda t, pose, command: signs.append(
                               (relative_camera_pose(pose, GOAL).theta, relative_camera_pose(pose, GOAL).t_x)))
    assert run["park_s"] is not None and run["final_xy_mm"] < 10.0 and run["final_heading_deg"] < 0.5, run
    if start.yaw != 0.0:  # the turn; the last centimetres straight in are paced by the pose noise at 10 Hz
        reference = turn_drive_turn(start, GOAL, OUR_LIMITS).total_s
        assert run["park_s"] <= 2.0 * reference + 3.0 / rate_hz, (name, run["park_s"], reference)
    # Never across the goal by more than the parking tolerance (the pose noise is 2 mm / 0.05°).
    theta0, tx0 = relative_camera_pose(start, GOAL).theta, relative_camera_pose(start, GOAL).t_x
    assert all(theta * math.copysign(1.0, theta0) > -math.radians(0.15) for theta, _ in signs if theta0 != 0.0)
    assert all(tx * math.copysign(1.0, tx0) > -0.003 for _, tx in signs if tx0 != 0.0)


def test_selected_by_the_config_and_bad_input_is_a_clear_error() -> None:
    law = build_law(ControllerConfig(law="timed", timed={"v_max": 0.3}))
    assert isinstance(law, TimedController) and law.params.v_max == 0.3 and law.name == "timed"
    with pytest.raises(ValueError, match="unknown keys"):
        build_law(ControllerConfig(law="timed", timed={"v_mx": 0.3}))
    with pytest.raises(ValueError, match="timed"):
        build_law(ControllerConfig(law="practical", timed={"v_max": 0.3}))
    with pytest.raises(ControllerInputError):
        law.step(RelativePose(math.nan, 1.0, 0.0), 1.0 / 30.0)


def test_the_filter_table_sets_the_robots_noise_model_and_keeps_the_laws_pose_noise() -> None:
    law = build_law(ControllerConfig(law="timed", timed={"noise_theta": 0.003,
                                                         "filter": {"track_width_m": 0.55, "slip_sigma_per_sqrt_m": 0.004}}))
    assert isinstance(law, TimedController)
    used = law.params.filter_parameters
    assert (used.track_width_m, used.slip_sigma_per_sqrt_m, used.noise_theta) == (0.55, 0.004, 0.003)
    for bad, message in (({"track_widht_m": 0.5}, "unknown keys"), ({"track_width_m": -0.5}, "positive"),
                         ({"slip_sigma_per_sqrt_m": "wet"}, "timed.filter"), (0.5, "a table")):
        with pytest.raises(ValueError, match=message):
            build_law(ControllerConfig(law="timed", timed={"filter": bad}))
    with pytest.raises(ControllerInputError):
        law.step(RelativePose(0.0, 1.0, 0.0), 0.0)
    with pytest.raises(ValueError):
        TimedParameters(view_half_angle=math.radians(95.0))
    law.step(RelativePose(0.0, 1.0, 0.0), 1.0 / 30.0)
    law.reset()
    assert law.mode is ControllerMode.IDLE and law.estimate is None


def test_it_is_called_parked_only_at_rest_on_the_goal_and_then_it_stays_parked() -> None:
    """The law stops on the pose predicted through the commands in flight, and a drive that does not follow
    the delay model exactly leaves the robot short of it. Parked is said once nothing is in flight and the
    pose stayed on the goal (settling, published as the final rotation): over the spread no park is followed
    by a move (before settling, random06 left its park 0.4 s later and parked again), all in view."""
    left = []
    for seed, (name, start) in enumerate({**SHIPPED_STARTS, **random_starts(40)}.items()):
        controller, limits = make_law("timed", CONDITIONS)
        modes: list[ControllerMode] = []
        run = simulate_parking(controller, limits, start, GOAL, CONDITIONS, seed=seed,
                               on_step=lambda t, pose, command: modes.append(controller.mode))
        assert run["park_s"] is not None and run["worst_object_bearing_deg"] < CAMERA_HALF_FOV_DEG, name
        assert ControllerMode.PARKED in modes, name
        if set(modes[modes.index(ControllerMode.PARKED):]) != {ControllerMode.PARKED}:
            left.append(name)
    assert left == []


def test_every_start_near_the_goal_parks_without_a_limit_cycle() -> None:
    # 0.1–1 m behind the goal, 0.3–0.8 m to either side, heading at the object ±30°: where the view's
    # clamp brings the robot in beside the goal and it must re-approach (twice as far each time).
    failed = []
    for x, y, off in itertools.product((-0.1, -0.3, -0.6, -1.0), (-0.8, -0.5, -0.3, 0.3, 0.5, 0.8), (-30, 0, 30)):
        start = Pose2D(x, y, math.atan2(-y, 1.5 - x) + math.radians(off))
        controller, limits = make_law("timed", CONDITIONS)
        run = simulate_parking(controller, limits, start, GOAL, CONDITIONS)
        if run["park_s"] is None:
            failed.append(((x, y, off), round(run["final_xy_mm"], 1)))
    assert failed == []


def test_backing_off_for_room_never_takes_the_camera_beyond_the_perception_range() -> None:
    # The push of the test above, with the perception range just beyond where it starts (1.69 m from the
    # object): the law backs off up to it, not beyond as it does unbounded, and still parks in view.
    from dataclasses import replace

    start = Pose2D(-0.1, -0.54, math.radians(-12.0))
    default, limits = make_law("timed", CONDITIONS)
    assert isinstance(default, TimedController)

    def farthest_while_backing_off(controller: TimedController) -> tuple[float, dict]:
        distances: list[float] = []

        def watch(t: float, pose: Pose2D, command: object) -> None:
            if controller.phase is TimedPhase.BACKING_OFF:
                distances.append(math.hypot(pose.x - 1.5, pose.y))  # the object 1.5 m ahead of GOAL
        run = simulate_parking(controller, limits, start, GOAL, CONDITIONS, on_step=watch)
        assert distances, "it backed off"
        return max(distances), run

    unbounded, _ = farthest_while_backing_off(default)
    bounded, run = farthest_while_backing_off(TimedController(replace(default.params, max_object_distance=1.85)))
    assert unbounded > 1.95  # the bound below bites
    assert bounded < 1.85 + 0.02  # a frame's travel and the commands in flight
    assert run["park_s"] is not None and run["worst_object_bearing_deg"] < CAMERA_HALF_FOV_DEG


@pytest.mark.parametrize("dwell", [0.0, 0.4])
def test_parked_it_moves_again_only_after_the_pose_stayed_beyond_the_restart_thresholds_for_the_dwell(
        dwell: float) -> None:
    # At rest on the goal, then nudged: the camera drifts 12 mm sideways over 1 s and stays there.
    params = TimedParameters(motion_delay_s=0.0, restart_dwell_s=dwell)
    controller, dt = TimedController(params), 1.0 / 30.0
    for _ in range(60):
        controller.step(RelativePose(0.0, 0.0, 0.0), dt)
    assert controller.phase is TimedPhase.PARKED
    beyond_since, restarted_at = None, None
    for k in range(90):
        t = k * dt
        offset = 0.012 * min(t / 1.0, 1.0)
        command = controller.step(RelativePose(0.0, 0.0, offset), dt)
        estimate = controller.estimate
        assert estimate is not None
        if beyond_since is None and math.hypot(estimate.t_x, estimate.t_y) > params.thresholds.goal_xy:
            beyond_since = t
        if controller.phase is not TimedPhase.PARKED:
            restarted_at = t
            break
        assert command == (0.0, 0.0)
    assert beyond_since is not None and restarted_at is not None
    assert dwell - 1e-9 <= restarted_at - beyond_since <= dwell + 2 * dt


@pytest.mark.parametrize("hold", [True, False])
def test_parked_it_waits_while_the_object_is_being_moved_and_then_parks_at_the_new_goal(hold: bool) -> None:
    # Parked; the bed is pushed 0.3 m sideways and turned 10° over 3 s (smoothstep, as the simulator eases
    # its keyframes), the robot at rest meanwhile unless it does not wait.
    params = TimedParameters(motion_delay_s=0.0, max_moving_hold_s=8.0 if hold else 0.0)
    controller, dt = TimedController(params), 1.0 / 30.0
    rng = np.random.default_rng(4)
    old_goal, new_goal = Pose2D(0.0, 0.0, 0.0), Pose2D(0.05, 0.3, math.radians(10.0))

    def goal_at(t: float) -> Pose2D:
        s = min(max((t - 2.0) / 3.0, 0.0), 1.0)
        s = s * s * (3.0 - 2.0 * s)
        return Pose2D(old_goal.x + s * (new_goal.x - old_goal.x), old_goal.y + s * (new_goal.y - old_goal.y),
                      old_goal.yaw + s * (new_goal.yaw - old_goal.yaw))

    robot, moved_during_push, first_motion = Pose2D(0.0, 0.0, 0.0), 0.0, None
    for k in range(int(40.0 / dt)):
        t = k * dt
        true = relative_camera_pose(robot, goal_at(t))
        measured = RelativePose(true.theta + rng.normal(0.0, math.radians(0.02)), true.t_x + rng.normal(0.0, 0.001),
                                true.t_y + rng.normal(0.0, 0.001))
        command = controller.step(measured, dt)
        if t < 2.0:
            assert command == (0.0, 0.0)
        if 2.0 <= t < 5.0:
            moved_during_push += abs(command.v) * dt + abs(command.omega) * dt
        if first_motion is None and command != (0.0, 0.0):
            first_motion = t
        robot = integrate_unicycle(robot, command, dt)
    final = relative_camera_pose(robot, new_goal)
    assert controller.phase is TimedPhase.PARKED
    assert math.hypot(final.t_x, final.t_y) < 0.01 and abs(math.degrees(final.theta)) < 0.5
    if hold:
        # Still until the bed has (nearly) stopped: the eased push's last 0.3 s move it less than 5 mm.
        assert moved_during_push == 0.0 and first_motion is not None and 4.7 <= first_motion <= 5.5
    else:
        assert moved_during_push > 0.05  # without the wait it starts on a goal that is still moving


GOAL_IN_BED = Pose2D(1.5, 0.0, math.pi)  # the goal camera 1.5 m in front of the bed's foot, facing it


@pytest.mark.parametrize("push", [(0.2511, 0.0794, -22.736), (0.0, 0.3, 10.0), (-0.0377, -0.1767, -14.099),
                                  (-0.4103, -0.1322, -4.54)])
def test_after_a_push_it_leaves_the_park_as_a_fresh_approach_within_twice_the_floor(
        push: tuple[float, float, float]) -> None:
    # Pushes of the suite (bed frame: x, y [m], yaw [°]) eased over 4 s while the robot is parked. From the
    # park the law once went straight to a re-approach beside the new goal and then had to back off for
    # room anyway (seed 5: 2.26× the floor here); decided afresh, room first, it backs off once.
    new_goal = GOAL_IN_BED.inverse().compose(Pose2D(push[0], push[1], math.radians(push[2])).compose(GOAL_IN_BED))
    controller, dt = TimedController(TimedParameters(motion_delay_s=0.0)), 1.0 / 30.0
    rng = np.random.default_rng(1)

    def goal_at(t: float) -> Pose2D:
        s = min(max((t - 2.0) / 4.0, 0.0), 1.0)
        s = s * s * (3.0 - 2.0 * s)
        return Pose2D(s * new_goal.x, s * new_goal.y, s * new_goal.yaw)

    robot, parked_at, phases = Pose2D(0.0, 0.0, 0.0), None, []
    for k in range(int(40.0 / dt)):
        t = k * dt
        true = relative_camera_pose(robot, goal_at(t))
        measured = RelativePose(true.theta + rng.normal(0.0, math.radians(0.02)), true.t_x + rng.normal(0.0, 0.001),
                                true.t_y + rng.normal(0.0, 0.001))
        robot = integrate_unicycle(robot, controller.step(measured, dt), dt)
        phases.append(controller.phase)
        final = relative_camera_pose(robot, new_goal)
        within = math.hypot(final.t_x, final.t_y) < 0.01 and abs(math.degrees(final.theta)) < 0.5
        parked_at = (parked_at if parked_at is not None else t) if within and t >= 6.0 else None
    assert parked_at is not None and controller.phase is TimedPhase.PARKED
    floor = turn_drive_turn(Pose2D(0.0, 0.0, 0.0), new_goal, OUR_LIMITS).total_s
    assert (parked_at - 6.0) / floor <= 2.0
    assert TimedPhase.REAPPROACH not in phases


def test_parked_a_small_jump_the_filter_calls_a_move_still_waits_the_dwell_and_a_large_one_does_not() -> None:
    def first_motion_after_jump(jump_m: float) -> float:
        controller, dt = TimedController(TimedParameters(motion_delay_s=0.0)), 1.0 / 30.0
        rng = np.random.default_rng(2)
        for k in range(int(6.0 / dt)):
            offset = jump_m if k * dt >= 3.0 else 0.0
            command = controller.step(RelativePose(rng.normal(0.0, 1e-4), rng.normal(0.0, 5e-4),
                                                   offset + rng.normal(0.0, 5e-4)), dt)
            if k * dt < 3.0:
                assert controller.phase is TimedPhase.PARKED or k * dt < 1.0
            elif command != (0.0, 0.0):
                return k * dt - 3.0
        return math.inf

    small, large = first_motion_after_jump(0.008), first_motion_after_jump(0.05)
    assert small >= TimedParameters().restart_dwell_s  # 8 mm: beyond the restart threshold, within 2×
    assert large < small  # 5 cm: a move, no dwell (only the wait for the object to be still)


def test_in_the_parking_bench_the_paper_cases_park_without_a_camera_to_lose() -> None:
    # No camera in the paper's cases: the pose noise stays σ 2 mm / 0.05° from their 7-11 m (grown as a
    # camera's it would be beyond what the filter acts on, and the law would never start).
    from components.controller.parking_bench import run_bench

    results = run_bench(laws=("timed",), random_count=0, include_paper_cases=True)
    cases = [r for r in results if r.start.startswith("paper_case")]
    assert len(cases) == 4 and all(r.park_s is not None and r.final_xy_mm < 10.0 for r in cases)
