"""Losing the object and finding it again: the control loop's search, in a pure closed loop.

The world: a unicycle robot (kinematics.integrate_unicycle) with a camera on its axis whose
horizontal field of view is that of the simulator's camera (640 px, f = 525 px: ±31.4°); a bed,
2.1 m × 1 m, whose foot is the object frame's origin; the goal camera 1.5 m in front of its
foot, facing it (sim/config/defaults.toml).  The estimator is modelled as: the true relative
pose with noise while at least 15 % of the bed's outline points are inside the view,
"lost" otherwise.  Odometry is the true motion.  Time is the loop's clock.
"""

from __future__ import annotations

import math

import numpy as np

from components.controller.kinematics import integrate_unicycle
from components.controller.loop import ControlLoop, LoopTiming, PoseSample
from components.controller.practical import PracticalController, PracticalParameters
from components.controller.search import SearchParameters
from components.controller.view import ViewModel
from interfaces.frames import Pose2D, RelativePose, relative_camera_pose
from interfaces.messages import CameraCalibration, ControllerMode, Header

DT = 1.0 / 30.0
HALF_FOV = math.atan2(320.0, 525.0)
GOAL_IN_OBJECT = Pose2D(1.5, 0.0, math.pi)
BED = [(x, y) for x in np.linspace(-2.1, 0.0, 8) for y in np.linspace(-0.5, 0.5, 5)]
OBJECT_IN_GOAL = (1.5 + 1.05, 0.0)  # the bed's centre, 1.05 m beyond its foot, seen from the goal
CAMERA_HEIGHT = 0.65


def _taught_view() -> ViewModel:
    """What teaching gives the controller: the bed's points in the goal camera frame (x forward, y right,
    z down), heights 0–0.6 m, and the calibration."""
    points = []
    for x, y in BED:
        in_goal = GOAL_IN_OBJECT.inverse().compose(Pose2D(x, y, 0.0))
        points += [(in_goal.x, -in_goal.y, CAMERA_HEIGHT - z) for z in (0.1, 0.35, 0.6)]
    calibration = CameraCalibration(header=Header(stamp_ns=0), width=640, height=480, fx=525.0, fy=525.0,
                                    cx=319.5, cy=239.5)
    return ViewModel(points, calibration)


def _in_view(robot: Pose2D, bed: Pose2D) -> bool:
    seen = 0
    for x, y in BED:
        point = robot.inverse().compose(bed.compose(Pose2D(x, y, 0.0)))
        seen += int(point.x > 0.3 and abs(math.atan2(point.y, point.x)) < HALF_FOV - math.radians(2.0))
    return seen >= 0.15 * len(BED)  # the matcher needs a dozen matches, not the whole bed


def _run(bed_at, seconds: float, start: Pose2D, seed: int = 0, loop_sees_the_view: bool = False,
         hidden: tuple[float, float] = (math.inf, math.inf)):
    """`loop_sees_the_view`: the loop knows the taught points (it tells an occlusion from a move out of view)."""
    rng = np.random.default_rng(seed)
    loop = ControlLoop(PracticalController(PracticalParameters(view=_taught_view())), LoopTiming(),
                       SearchParameters(), OBJECT_IN_GOAL, view=_taught_view() if loop_sees_the_view else None)
    robot, log = start, []
    for k in range(int(seconds / DT)):
        t = k * DT
        bed = bed_at(t)
        visible = _in_view(robot, bed) and not (hidden[0] <= t < hidden[1])
        true = relative_camera_pose(robot, bed.compose(GOAL_IN_OBJECT))
        measured = RelativePose(true.theta + rng.normal(0, 5e-4), true.t_x + rng.normal(0, 1e-3),
                                true.t_y + rng.normal(0, 1e-3))
        loop.on_odometry(robot, t)
        loop.on_pose(PoseSample(measured, visible, int(round(t * 1e9)) + 1, t,
                                "" if visible else "lost: 3 inliers < 12"))
        decision = loop.tick(t)
        log.append((t, decision.mode, decision.command, visible, decision.detail))
        robot = integrate_unicycle(robot, decision.command, DT)
    return robot, log, loop


def _modes(log) -> list[ControllerMode]:
    return [mode for k, (_, mode, *_rest) in enumerate(log) if k == 0 or mode != log[k - 1][1]]


def _error(robot: Pose2D, bed: Pose2D) -> tuple[float, float]:
    goal = bed.compose(GOAL_IN_OBJECT)
    return math.hypot(robot.x - goal.x, robot.y - goal.y), abs(math.degrees(math.remainder(robot.yaw - goal.yaw,
                                                                                           math.tau)))


START = Pose2D(3.3, 1.0, math.radians(195.0))  # sim/scenarios/start_left.toml


def test_after_parking_a_bed_pushed_out_of_view_is_searched_for_found_and_parked_at_again() -> None:
    old, new = Pose2D(0.0, 0.0, 0.0), Pose2D(0.0, 1.8, math.radians(-25.0))  # out of view from the goal

    def bed_at(t: float) -> Pose2D:
        return old if t < 60.0 else new  # pushed while the robot is parked

    robot, log, loop = _run(bed_at, 150.0, START)
    parked_before = [mode for t, mode, *_ in log if t < 60.0][-1]
    assert parked_before is ControllerMode.PARKED
    assert not log[int(60.5 / DT)][3]  # the push took the bed out of view
    modes = _modes([entry for entry in log if entry[0] >= 59.0])
    assert modes[:3] == [ControllerMode.PARKED, ControllerMode.LOST, ControllerMode.SEARCHING]
    assert ControllerMode.FAILED not in modes and modes[-1] is ControllerMode.PARKED
    position, heading = _error(robot, new)
    assert position < 0.005 and heading < 0.3
    assert loop.searches == 1


def test_the_object_taken_away_for_good_stops_searches_within_bounds_then_fails_with_wheels_at_zero() -> None:
    params = SearchParameters()

    def bed_at(t: float) -> Pose2D:
        return Pose2D(0.0, 0.0, 0.0) if t < 10.0 else Pose2D(60.0, 0.0, 0.0)  # gone: behind the robot, far

    robot, log, loop = _run(bed_at, 60.0, START)
    lost_at = next(k for k, entry in enumerate(log) if entry[0] >= 10.0)
    # Stopped at once (the command is zero from the first frame without the object) ...
    assert log[lost_at][1] is ControllerMode.LOST and tuple(log[lost_at][2]) == (0.0, 0.0)
    # ... waits, then searches, then fails, and stays failed with the wheels at zero.
    modes = _modes(log[lost_at:])
    assert modes == [ControllerMode.LOST, ControllerMode.SEARCHING, ControllerMode.FAILED]
    searching = [k for k in range(lost_at, len(log)) if log[k][1] is ControllerMode.SEARCHING]
    assert (searching[0] - lost_at) * DT >= params.wait_s - DT
    failed = searching[-1] + 1
    assert all(tuple(entry[2]) == (0.0, 0.0) for entry in log[failed:])
    assert "object not found" in log[failed][4] and "backed off" in log[failed][4]
    # Within its bounds: the search lasted at most max_search_s and backed off at most backoff_distance.
    assert (failed - searching[0]) * DT <= params.max_search_s
    assert loop.search is not None and loop.search.backed_off <= params.backoff_distance + 0.01
    assert loop.search.turned <= params.max_turn + 0.05


def test_a_short_occlusion_is_waited_out_without_searching() -> None:
    hidden = (30.0, 30.6)

    def bed_at(t: float) -> Pose2D:
        return Pose2D(0.0, 0.0, 0.0)

    rng = np.random.default_rng(2)
    loop = ControlLoop(PracticalController(PracticalParameters(view=_taught_view())), LoopTiming(),
                       SearchParameters(), OBJECT_IN_GOAL)
    robot = START
    modes = []
    for k in range(int(90.0 / DT)):
        t = k * DT
        visible = _in_view(robot, bed_at(t)) and not (hidden[0] <= t < hidden[1])
        true = relative_camera_pose(robot, GOAL_IN_OBJECT)
        measured = RelativePose(true.theta + rng.normal(0, 5e-4), true.t_x + rng.normal(0, 1e-3),
                                true.t_y + rng.normal(0, 1e-3))
        loop.on_odometry(robot, t)
        loop.on_pose(PoseSample(measured, visible, int(round(t * 1e9)) + 1, t))
        decision = loop.tick(t)
        modes.append(decision.mode)
        robot = integrate_unicycle(robot, decision.command, DT)
    assert ControllerMode.LOST in modes and ControllerMode.SEARCHING not in modes
    assert modes[-1] is ControllerMode.PARKED
    assert _error(robot, Pose2D(0.0, 0.0, 0.0))[0] < 0.005


def test_backing_off_ends_at_the_perception_range_with_the_reason() -> None:
    # Straight ahead 4.6 m: backing off 1 m would take the camera to 5.6 m from the object, where the
    # estimator's poses are not worth acting on (seed 31 of the suite, 6.5 m: 3 m wrong, σ 0.15 m).
    from components.controller.search import Search, SearchPhase

    params = SearchParameters(wait_s=0.0, backoff_distance=1.0, max_object_distance=5.0)
    goal_seen = RelativePose(0.0, 4.6 - OBJECT_IN_GOAL[0], 0.0)  # the goal camera 2.05 m ahead of the camera
    search = Search(params, goal_seen, OBJECT_IN_GOAL, started_s=0.0)
    moved, t, phases = Pose2D(0.0, 0.0, 0.0), 0.0, []
    while t < 20.0:
        step = search.step(t, moved)
        phases.append(step.phase)
        if step.phase is SearchPhase.FAILED:
            break
        moved = integrate_unicycle(moved, step.command, DT)
        t += DT
    assert phases[-1] is SearchPhase.FAILED and SearchPhase.BACKING_OFF in phases
    assert "perception range" in search.reason
    assert 0.38 <= search.backed_off <= 0.42  # 4.6 → 5.0 m, not the full metre


def test_lost_in_plain_view_it_waits_longer_before_searching_and_a_long_occlusion_costs_no_search() -> None:
    # Parked, the bed hidden for 4 s (a person in front of it): knowing the object was comfortably in view,
    # the loop waits it out; without that knowledge it searches after wait_s and has to come back.
    params = SearchParameters()

    def bed_at(t: float) -> Pose2D:
        return Pose2D(0.0, 0.0, 0.0)

    hidden = (60.0, 64.0)
    robot, log, loop = _run(bed_at, 90.0, START, loop_sees_the_view=True, hidden=hidden)
    during = _modes([entry for entry in log if entry[0] >= 59.0])
    assert during[:3] == [ControllerMode.PARKED, ControllerMode.LOST, ControllerMode.ACQUIRING], during
    assert ControllerMode.SEARCHING not in during and during[-1] is ControllerMode.PARKED, during
    assert loop.searches == 1 and loop.search is None  # the loss was one "search" that never left waiting
    assert any("occluded" in entry[4] for entry in log if hidden[0] <= entry[0] < hidden[1])
    assert _error(robot, Pose2D(0.0, 0.0, 0.0))[0] < 0.005
    _, blind_log, _ = _run(bed_at, 90.0, START, loop_sees_the_view=False, hidden=hidden)
    assert ControllerMode.SEARCHING in [entry[1] for entry in blind_log if entry[0] >= hidden[0]]
    # Taken away in plain view: the search starts after occluded_wait_s, then fails within its bounds.

    def gone(t: float) -> Pose2D:
        return Pose2D(0.0, 0.0, 0.0) if t < 60.0 else Pose2D(60.0, 0.0, 0.0)

    _, log, _ = _run(gone, 110.0, START, loop_sees_the_view=True)
    lost_at = next(k for k, entry in enumerate(log) if entry[0] >= 60.0)
    searching = [k for k in range(lost_at, len(log)) if log[k][1] is ControllerMode.SEARCHING]
    assert params.occluded_wait_s - DT <= (searching[0] - lost_at) * DT <= params.occluded_wait_s + 2 * DT
    assert _modes(log[lost_at:]) == [ControllerMode.LOST, ControllerMode.SEARCHING, ControllerMode.FAILED]
    assert "waited 6.0 s" in log[-1][4]
