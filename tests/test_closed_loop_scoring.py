"""Scoring a simulated run from ground truth (components/closed_loop/scoring.py), on synthetic messages."""

from __future__ import annotations

import math

import msgspec
import pytest

from components.closed_loop.scoring import RunScore
from interfaces.messages import GroundTruth, Header, Pose2DMsg, RelativePoseEstimate, WheelCommand

FRAME_NS = 33_333_333
ORIGIN = Pose2DMsg(x=0.0, y=0.0, yaw=0.0)


def truth(index: int, x: float, error_m: float, *, visible: bool = True, object_y: float = 0.0,
          wall_ns: int = 0) -> GroundTruth:
    stamp = (index + 1) * FRAME_NS
    return GroundTruth(header=Header(stamp_ns=stamp, seq=index, source_stamp_ns=stamp, frame_id="world"),
                       robot=Pose2DMsg(x=x, y=0.0, yaw=0.0), camera=Pose2DMsg(x=x, y=0.0, yaw=0.0),
                       object=Pose2DMsg(x=0.0, y=object_y, yaw=0.0), goal_camera=ORIGIN,
                       theta=0.0, t_x=error_m, t_y=0.0, z0=0.0, z1=0.0, z2=-error_m,
                       object_visible=visible, wall_stamp_ns=wall_ns)


def pose(index: int, t_x: float, theta: float = 0.0, valid: bool = True) -> RelativePoseEstimate:
    stamp = (index + 1) * FRAME_NS
    return RelativePoseEstimate(header=Header(stamp_ns=stamp, seq=index, source_stamp_ns=stamp, frame_id="camera"),
                                theta=theta, t_x=t_x, t_y=0.0, covariance=[0.0] * 9, inliers=50, matches=60,
                                rms_reprojection_px=0.5, method="robust+refine", valid=valid)


def test_a_run_that_reaches_the_goal_and_stays_is_converged_from_the_first_frame_in_tolerance() -> None:
    score = RunScore()
    for i in range(100):  # 1 m/s·(frame) towards the goal, in tolerance from frame 60 on
        error = max(0.0, 0.6 - 0.01 * i) + 0.002
        score.add_truth(truth(i, error, error))
    summary = score.summary("test")
    assert summary["converged"] is True
    assert summary["time_to_park_s"] == pytest.approx(60 * FRAME_NS * 1e-9 - 0.0, abs=2 * FRAME_NS * 1e-9)
    assert summary["final_position_error_m"] == pytest.approx(0.002)
    assert summary["path_length_m"] == pytest.approx(0.6, abs=1e-9)


def test_a_run_that_leaves_the_tolerance_at_the_end_has_not_converged() -> None:
    score = RunScore()
    for i in range(50):
        score.add_truth(truth(i, 0.0, 0.002 if i < 49 else 0.05))
    assert score.summary("test")["converged"] is False and score.time_to_park_s() is None


def test_time_to_park_counts_from_the_objects_last_move() -> None:
    score = RunScore()
    for i in range(90):
        object_y = 0.0 if i < 30 else min(0.3, 0.01 * (i - 30))  # pushed from frame 30 to 60
        score.add_truth(truth(i, 0.0, 0.002, object_y=object_y))
    assert score.last_object_motion_s() == pytest.approx(60 * FRAME_NS * 1e-9)  # y reaches 0.3 at frame 60
    assert score.time_to_park_s() == pytest.approx(60 * FRAME_NS * 1e-9)


def test_latency_is_the_first_can_send_of_each_frame_against_that_frames_publication() -> None:
    score = RunScore()
    score.add_truth(truth(0, 1.0, 1.0, wall_ns=10_000_000))
    score.add_truth(truth(1, 1.0, 1.0, wall_ns=43_000_000))
    header = lambda index, stamp_ns: Header(stamp_ns=stamp_ns, seq=0, source_stamp_ns=(index + 1) * FRAME_NS)  # noqa: E731
    score.add_wheel_command(WheelCommand(header=header(0, 60_000_000), left_rad_s=1.0, right_rad_s=1.0))
    score.add_wheel_command(WheelCommand(header=header(0, 99_000_000), left_rad_s=1.0, right_rad_s=1.0))  # repeat
    score.add_wheel_command(WheelCommand(header=header(1, 80_000_000), left_rad_s=1.0, right_rad_s=1.0))
    score.add_wheel_command(WheelCommand(header=header(7, 80_000_000), left_rad_s=1.0, right_rad_s=1.0))  # unknown
    assert score.latencies_ms == pytest.approx([50.0, 37.0])


def test_estimate_errors_compare_each_valid_pose_with_the_truth_of_its_own_frame() -> None:
    score = RunScore()
    for i in range(3):
        score.add_truth(truth(i, 1.0 - 0.1 * i, 1.0 - 0.1 * i))
    score.add_pose(pose(0, 1.003))
    score.add_pose(pose(1, 0.9, theta=math.radians(0.2)))
    score.add_pose(pose(2, 5.0, valid=False))  # not valid: not an estimate to judge
    score.add_pose(pose(9, 0.0))  # no truth for that frame
    errors = score.estimate_error_summary()
    assert errors["samples"] == 2
    assert errors["position_mm_max"] == pytest.approx(3.0)
    assert errors["heading_deg_max"] == pytest.approx(0.2)
    assert score.summary("t")["frames_with_object_matched"] == 3


def test_the_stop_after_a_loss_is_timed_from_the_frame_the_object_disappears() -> None:
    score = RunScore()
    x = 0.0
    for i in range(60):
        hidden = 20 <= i < 40
        speed = 0.3 if i < 24 else 0.0  # the robot keeps going 4 frames after the loss, then stops
        x += speed * FRAME_NS * 1e-9
        score.add_truth(truth(i, x, 1.0, visible=not hidden))
    (delay,) = score.stop_delays_after_loss_s()
    assert score.speeds_at_loss_m_s() == pytest.approx([0.3])
    assert delay == pytest.approx(4 * FRAME_NS * 1e-9, abs=1.5 * FRAME_NS * 1e-9)


def test_first_motion_is_when_the_robot_first_moves_in_ground_truth() -> None:
    score = RunScore()
    for i in range(40):  # still for 25 frames, then 0.5 m/s
        x = 1.0 - max(0, i - 25) * 0.5 * FRAME_NS * 1e-9
        score.add_truth(truth(i, x, x))
    assert score.first_motion_s() == pytest.approx(25 * FRAME_NS * 1e-9)
    standing = RunScore()
    for i in range(40):
        standing.add_truth(truth(i, 1.0, 1.0))
    assert standing.summary("test")["first_motion_s"] is None
def _state(mode: str, detail: str = ""):
    from interfaces.messages import ControllerMode, ControllerState

    return ControllerState(header=Header(stamp_ns=1), law="paper_practical", mode=ControllerMode(mode), z0=0.0,
                           z1=0.0, z2=0.0, v=0.0, omega=0.0, detail=detail)


def test_modes_searches_chatter_and_the_acted_on_error_are_scored_against_the_truth() -> None:
    score = RunScore(event_settle_s=1.0)
    plan = {0: "acquiring", 3: "approaching", 30: "in_gamma", 40: "final_rotation", 45: "in_gamma",
            50: "final_rotation", 60: "parked",  # in_gamma and final_rotation revisited: 2 of chatter
            100: "lost", 130: "searching", 160: "acquiring", 165: "approaching", 200: "parked"}
    for i in range(260):
        hidden = 100 <= i < 160  # one loss event: its mode changes are not chatter
        score.add_truth(truth(i, 0.0, 0.3 if i < 60 else 0.001, visible=not hidden))
        if i in plan:
            score.add_controller_state(_state(plan[i]))
        if not hidden:
            score.add_acted_pose(pose(i, (0.3 if i < 60 else 0.001) + (0.004 if i == 20 else 0.0)))
    summary = score.summary("test")
    assert summary["mode_changes"] == len(plan) - 1
    assert summary["mode_changes_outside_events"] == 2
    assert summary["searches"] == 1
    assert summary["object_in_view_fraction"] == pytest.approx(200 / 260)
    assert summary["acted_on_error"]["position_mm_max"] == pytest.approx(4.0)
    assert summary["acted_on_error"]["samples"] == 200
    assert summary["failure_reason"] is None


def test_a_failed_search_is_the_failure_reason_and_the_wheels_stop_after_it() -> None:
    score = RunScore()
    score.add_controller_state(_state("approaching"))
    for i in range(120):
        x = 1.0 - 0.01 * min(i, 60)  # drives until frame 60, then stands still
        score.add_truth(truth(i, x, x, visible=i < 30))
        if i == 30:
            score.add_controller_state(_state("lost"))
        if i == 60:
            score.add_controller_state(_state("failed", "object not found: searched its bounds"))
        if i == 90:
            score.add_controller_state(_state("stale", "newest pose is 1.0 s old"))  # the run ended around it
    summary = score.summary("test")
    assert summary["failure_reason"].startswith("controller failed: object not found")
    assert summary["stop_after_failed_s"] == pytest.approx(0.0, abs=2 * FRAME_NS * 1e-9)


def test_the_reference_time_is_turn_drive_turn_from_the_start_and_the_ratio_counts_from_there() -> None:
    score = RunScore()
    # The camera 2 m straight behind the goal, facing it: no turns; 2 m at 0.4 m/s with 1 m/s² takes
    # 2/0.4 + 0.4/1 = 5.4 s.  It reaches the goal after 10.8 s (30 frames a second): twice the floor.
    frames = int(round(10.8 / (FRAME_NS * 1e-9)))
    for i in range(frames + 30):
        x = -2.0 + min(1.0, i / frames) * 2.0
        score.add_truth(truth(i, x, abs(x) + 0.001))
    summary = score.summary("test")
    assert summary["reference_time_s"] == pytest.approx(5.4)
    assert summary["time_to_park_over_reference"] == pytest.approx(2.0, abs=0.05)


def test_the_acted_on_error_with_the_object_standing_leaves_out_the_second_after_each_move() -> None:
    # Pushed from frame 30 to 60 (y 0 → 0.3 m); the acted-on pose lags the truth by 5 cm while the bed
    # moves and for 10 frames after, then agrees to 1 mm.
    score = RunScore()
    for i in range(150):
        object_y = 0.0 if i < 30 else min(0.3, 0.01 * (i - 30))
        score.add_truth(truth(i, 0.0, 0.002, object_y=object_y))
        score.add_acted_pose(pose(i, 0.002 + (0.05 if 31 <= i < 70 else 0.001)))
    summary = score.summary("test")
    assert summary["acted_on_error"]["position_mm_max"] == pytest.approx(50.0)
    still = summary["acted_on_error_object_still"]
    # Frames 0-30 (the first move is at frame 31) and those more than 1 s (30 frames) after the last, at
    # frame 60: 31 + 59.
    assert still["samples"] == 31 + (150 - 91)
    assert still["position_mm_max"] == pytest.approx(1.0)


def test_time_to_rest_is_when_the_robot_stopped_for_good_after_the_objects_last_move() -> None:
    score = RunScore()
    for i in range(120):  # moves 1 cm a frame until frame 40, stands, moves again 60-70, then stands
        x = min(i, 40) * 0.01 + min(max(i - 60, 0), 10) * 0.01
        score.add_truth(truth(i, x, 0.02))
    assert score.time_to_rest_s() == pytest.approx(70 * FRAME_NS * 1e-9)
    moving = RunScore()
    for i in range(50):
        moving.add_truth(truth(i, 0.01 * i, 0.02))
    assert moving.time_to_rest_s() is None


def test_the_ratio_after_the_last_event_counts_from_the_objects_reappearance_too() -> None:
    # Standing 0.6 m behind the goal until frame 90 (hidden 30-60), then 1 cm a frame onto it: parked at
    # frame 150. From the start the floor is that of 0.6 m; from the reappearance (frame 60) the same.
    score = RunScore()
    for i in range(200):
        x = -0.6 + 0.01 * min(max(i - 90, 0), 60)
        sample = truth(i, x, abs(x) + 0.002, visible=not 30 <= i < 60)
        sample = msgspec.structs.replace(sample, object_hidden=30 <= i < 60,
                                         camera=Pose2DMsg(x=x, y=0.0, yaw=0.0))
        score.add_truth(sample)
    assert score.last_object_motion_s() == 0.0
    assert score.last_event_s() == pytest.approx(60 * FRAME_NS * 1e-9)  # the first frame seen again
    from interfaces.frames import Pose2D
    from interfaces.reference_time import MotionLimits, turn_drive_turn

    floor = turn_drive_turn(Pose2D(-0.6, 0.0, 0.0), Pose2D(0.0, 0.0, 0.0), MotionLimits()).total_s
    parked = score.time_to_park_s()
    assert parked == pytest.approx(150 * FRAME_NS * 1e-9, abs=2 * FRAME_NS * 1e-9)
    assert score.park_time_ratio_after_event() == pytest.approx((parked - 60 * FRAME_NS * 1e-9) / floor)
    assert score.park_time_ratio() == pytest.approx(parked / floor)


def test_a_robot_that_stayed_parked_through_the_last_hiding_is_timed_from_the_last_move() -> None:
    score = RunScore()
    for i in range(200):  # parks at frame 60, the object hidden 100-130 while it stays parked
        x = -0.6 + 0.01 * min(i, 60)
        sample = truth(i, x, abs(x) + 0.002, visible=not 100 <= i < 130)
        score.add_truth(msgspec.structs.replace(sample, object_hidden=100 <= i < 130,
                                                camera=Pose2DMsg(x=x, y=0.0, yaw=0.0)))
    assert score.time_to_park_s() < score.last_event_s()
    assert score.park_time_ratio_after_event() == pytest.approx(score.park_time_ratio())


def test_docked_is_parked_by_the_law_and_at_rest_throughout_whatever_the_tolerance_says() -> None:
    score = RunScore()
    plan = {0: "approaching", 40: "parked", 70: "approaching", 75: "parked"}
    for i in range(150):  # drives 1 cm a frame to frame 40, 5 cm short; nudged again at frames 70-80
        x = 0.05 + max(0, 40 - i) * 0.01 + (0.002 * min(max(i - 70, 0), 10) if i >= 70 else 0.0)
        score.add_truth(truth(i, x, x))
        if i in plan:
            score.add_controller_state(_state(plan[i]))
        if i == 60:
            docked_at_60 = score.docked_for_s()
        if i == 77:
            assert score.docked_for_s() == 0.0  # parked again, still moving
    assert docked_at_60 == pytest.approx(20 * FRAME_NS * 1e-9, abs=1.5 * FRAME_NS * 1e-9)
    # Parked since frame 75, at rest since frame 80: docked from the later of the two.
    assert score.docked_for_s() == pytest.approx(69 * FRAME_NS * 1e-9, abs=1.5 * FRAME_NS * 1e-9)
    assert score.time_to_park_s() is None  # 5 cm off: docked, not parked within the tolerance
    score.add_controller_state(_state("approaching"))
    assert score.docked_for_s() == 0.0


def test_at_rest_counts_from_the_later_of_the_robots_last_motion_and_the_given_time() -> None:
    score = RunScore()
    for i in range(100):  # moves 1 cm a frame until frame 30, then stands
        score.add_truth(truth(i, 0.01 * min(i, 30), 0.5))
    frame_s = FRAME_NS * 1e-9
    # Frame i is at i frames from the first: at rest from frame 30, now frame 99.
    assert score.at_rest_for_s() == pytest.approx(69 * frame_s, abs=1.5 * frame_s)
    assert score.at_rest_for_s(since_s=80 * frame_s) == pytest.approx(19 * frame_s, abs=0.5 * frame_s)
    score.add_truth(truth(100, 0.5, 0.5))  # moves again
    assert score.at_rest_for_s() == 0.0


def test_a_run_ends_when_a_law_rests_parked_outside_the_tolerance_or_any_law_rests_long_enough() -> None:
    from pathlib import Path

    from components.closed_loop.scorer import ScorerOptions, run_ending

    frame_s = FRAME_NS * 1e-9
    options = ScorerOptions(out=Path("unused"), robot_id="r", duration_s=1000.0, not_before_s=20 * frame_s,
                            hold_s=10 * frame_s, docked_hold_s=30 * frame_s, stuck_hold_s=60 * frame_s)
    docked, stuck, converged = RunScore(), RunScore(), RunScore()
    endings: dict[str, list[tuple[int, str | None]]] = {"docked": [], "stuck": [], "converged": []}
    for i in range(120):  # every robot stands from frame 0; 5 cm off (docked, stuck) or 2 mm (converged)
        for name, score, error, mode in (("docked", docked, 0.05, "parked"), ("stuck", stuck, 0.05, "lost"),
                                         ("converged", converged, 0.002, "parked")):
            score.add_truth(truth(i, 1.0, error))
            if i == 0:
                score.add_controller_state(_state(mode))
            endings[name].append((i, run_ending(score, options)))
    first = {name: next((i, why) for i, why in found if why is not None) for name, found in endings.items()}
    # Within the tolerance since frame 0, longer than hold_s once the last event (frame 20) is past: at once.
    assert first["converged"][0] == 20 and first["converged"][1].startswith("parked for")
    # At rest (and PARKED) since frame 0, counted from the last event (frame 20): hold 30 and 60 frames later.
    assert first["docked"][0] == 50 and "parked by its law" in first["docked"][1]
    assert first["stuck"][0] == 80 and "not parked (mode lost)" in first["stuck"][1]


def test_out_of_view_time_leaves_out_hidden_frames_and_is_told_apart_when_searched() -> None:
    score = RunScore()
    # Frames 10-19: out of view, no search (the approach lost it); 40-59: hidden, then out of view from 50
    # while the controller searches from 55; 80-89: hidden only (an occlusion: not out of view).
    plan = {0: "approaching", 55: "searching", 62: "approaching"}
    for i in range(100):
        drawn = not (10 <= i < 20 or 40 <= i < 60 or 80 <= i < 90)
        hidden = 40 <= i < 50 or 80 <= i < 90
        frame = msgspec.structs.replace(truth(i, 0.0, 0.1, visible=drawn), object_hidden=hidden)
        score.add_truth(frame)
        if i in plan:
            score.add_controller_state(_state(plan[i]))
    episodes = score.out_of_view_episodes()
    assert [(round(e["start_s"] / (FRAME_NS * 1e-9)), round(e["end_s"] / (FRAME_NS * 1e-9)), e["searched"])
            for e in episodes] == [(10, 20, False), (40, 60, True), (80, 90, False)]
    summary = score.summary("test")
    assert summary["object_out_of_view_s"] == pytest.approx(20 * FRAME_NS * 1e-9)
    assert summary["object_out_of_view_unsearched_s"] == pytest.approx(10 * FRAME_NS * 1e-9)
