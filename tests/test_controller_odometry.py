"""The wheel odometry in the controller: how the robot moved between two camera frames (odometry.py), and
the pose filter predicting with it.

The truth is the robot integrated exactly (kinematics.integrate_unicycle) at 1 ms and the relative pose
from interfaces.frames.relative_camera_pose; the odometry samples are that truth at 50 Hz, as the motor
driver publishes them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from components.controller.base import Command
from components.controller.kinematics import integrate_unicycle
from components.controller.loop import ControlLoop, LoopTiming, PoseSample
from components.controller.odometry import ClockOffset, OdometryHistory, OdometrySample
from components.controller.pose_filter import DelayedPoseFilter, FilterParameters
from components.controller.timed import TimedController, TimedParameters
from interfaces.frames import Pose2D, RelativePose, relative_camera_pose

MS = 1_000_000


def _drive(start: Pose2D, command_at, seconds: float, step_s: float = 0.001) -> list[tuple[int, Pose2D, Command]]:
    """(stamp ns, world pose, command held) every step_s."""
    pose, out = start, []
    for k in range(round(seconds / step_s) + 1):
        command = command_at(k * step_s)
        out.append((k * round(step_s * 1e9), pose, command))
        pose = integrate_unicycle(pose, command, step_s)
    return out


def _curve(t: float) -> Command:
    return Command(0.3 + 0.1 * math.sin(2.0 * t), 0.6 * math.sin(1.3 * t))


def test_the_motion_between_two_stamps_is_the_true_one_within_a_fraction_of_a_millimetre() -> None:
    truth = _drive(Pose2D(1.0, -0.5, 0.4), _curve, 3.0)
    history = OdometryHistory()
    for stamp, pose, command in truth[::20]:  # 50 Hz, in the odom frame (here the world: only differences count)
        history.add(OdometrySample(stamp, pose, command.v, command.omega))
    for a_ms, b_ms in ((100, 133), (517, 617), (1003, 2011), (2950, 2990)):
        moved = history.motion_between(a_ms * MS, b_ms * MS)
        expected = truth[b_ms][1].relative_to(truth[a_ms][1])
        assert moved is not None
        assert math.hypot(moved.x - expected.x, moved.y - expected.y) < 2e-4
        assert abs(moved.yaw - expected.yaw) < 2e-4


def test_past_the_newest_sample_it_extrapolates_a_little_and_otherwise_says_it_does_not_know() -> None:
    truth = _drive(Pose2D(0.0, 0.0, 0.0), lambda t: Command(0.4, 0.5), 1.0)
    history = OdometryHistory(max_gap_s=0.1, max_extrapolation_s=0.05)
    for stamp, pose, command in truth[:801:20]:  # samples up to 0.8 s
        history.add(OdometrySample(stamp, pose, command.v, command.omega))
    ahead = history.motion_between(700 * MS, 840 * MS)  # 40 ms past the newest sample
    expected = truth[840][1].relative_to(truth[700][1])
    assert ahead is not None and math.hypot(ahead.x - expected.x, ahead.y - expected.y) < 1e-6
    assert history.motion_between(700 * MS, 870 * MS) is None  # 70 ms past it
    assert history.motion_between(-10 * MS, 100 * MS) is None  # before the first
    assert history.motion_between(500 * MS, 400 * MS) is None  # backwards
    stalled = OdometryHistory(max_gap_s=0.1, max_silence_s=1.0)
    for stamp, pose, command in truth[0:200:20] + truth[500:801:20]:  # silent from 0.18 s to 0.5 s: a stall
        stalled.add(OdometrySample(stamp, pose, command.v, command.omega))
    bridged = stalled.motion_between(100 * MS, 600 * MS)  # the odom pose is cumulative: still the motion
    expected = truth[600][1].relative_to(truth[100][1])
    assert bridged is not None and math.hypot(bridged.x - expected.x, bridged.y - expected.y) < 1e-6
    assert stalled.motion_between(100 * MS, 300 * MS) is None  # 0.3 s is inside the silence: not known
    restarted = OdometryHistory(max_gap_s=0.1, max_silence_s=0.2)
    for stamp, pose, command in truth[0:200:20] + truth[500:801:20]:  # silent longer than a restart takes
        restarted.add(OdometrySample(stamp, pose, command.v, command.omega))
    assert restarted.motion_between(100 * MS, 600 * MS) is None
    history.add(OdometrySample(900 * MS, Pose2D(math.nan, 0.0, 0.0), 0.0, 0.0))  # ignored, as is the past
    history.add(OdometrySample(100 * MS, Pose2D(5.0, 0.0, 0.0), 0.0, 0.0))
    assert history.newest_ns == 800 * MS


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_with_the_odometry_the_filter_averages_the_pose_while_the_wheels_lag_by_a_varying_delay(seed: int) -> None:
    # 10 Hz poses 2.5-3.5 m from the goal, σ 8 mm / 0.05°, while the robot weaves at up to 0.4 m/s and its
    # wheels follow each command 50-250 ms late (a loaded machine): with the measured motion the filter's
    # error is well below a pose's; with the commands alone it cannot know the delay.
    rng = np.random.default_rng(seed)
    dt, sigma_xy, sigma_theta = 0.1, 0.008, math.radians(0.05)
    covariance = np.diag([sigma_theta**2, sigma_xy**2, sigma_xy**2])
    goal = Pose2D(0.0, 0.0, 0.0)
    delays = rng.uniform(0.05, 0.25, size=200)

    def acting(t: float) -> Command:  # the command of frame k acts from k·dt + its delay on
        k = max((j for j in range(int(t / dt) + 1) if j * dt + delays[j] <= t), default=None)
        return Command(0.0, 0.0) if k is None else _curve(k * dt + 7.0 * seed)

    truth = _drive(Pose2D(-3.0, 0.3, 0.1), acting, 12.0)
    history = OdometryHistory(keep_s=15.0)  # the whole run, given up front
    for stamp, pose, command in truth[::20]:
        history.add(OdometrySample(stamp, pose, command.v, command.omega))
    results = {}
    for use_odometry in (True, False):
        delayed = DelayedPoseFilter(FilterParameters(), motion_delay_s=0.15)
        noise = np.random.default_rng(seed + 10)
        errors, raw = [], []
        for k in range(int(12.0 / dt)):
            stamp_ms = round(k * dt * 1000)
            true = relative_camera_pose(truth[stamp_ms][1], goal)
            measured = RelativePose(true.theta + noise.normal(0, sigma_theta), true.t_x + noise.normal(0, sigma_xy),
                                    true.t_y + noise.normal(0, sigma_xy))
            moved = history.motion_between(round((k - 1) * dt * 1000) * MS, stamp_ms * MS) if k else None
            delayed.step(measured, dt, covariance, moved if use_odometry else None)
            delayed.sent(_curve(k * dt + 7.0 * seed))
            if k >= 20:
                errors.append(math.hypot(delayed.estimate.t_x - true.t_x, delayed.estimate.t_y - true.t_y))
                raw.append(math.hypot(measured.t_x - true.t_x, measured.t_y - true.t_y))
        results[use_odometry] = (float(np.percentile(errors, 99)), float(np.percentile(raw, 99)))
    with_odometry, raw_p99 = results[True]
    assert with_odometry < 0.5 * raw_p99  # averaged: the measured motion carries the estimate between poses
    assert with_odometry < 0.8 * results[False][0]  # 0.47-0.57 of it on these seeds


def test_the_loop_gives_the_law_the_odometrys_motion_and_ignores_a_driver_on_another_clock() -> None:
    law = TimedController(TimedParameters(motion_delay_s=0.1))
    loop = ControlLoop(law, LoopTiming())
    truth = _drive(Pose2D(-2.0, 0.2, 0.0), lambda t: Command(0.2, 0.1), 1.0)
    for stamp, pose, command in truth[:400:20]:
        loop.on_odometry(pose, stamp * 1e-9, stamp, command.v, command.omega)
    pose_at = {ms: relative_camera_pose(truth[ms][1], Pose2D(0.0, 0.0, 0.0)) for ms in (300, 333)}
    loop.on_pose(PoseSample(pose_at[300], True, 300 * MS, 0.30))
    assert loop.tick(0.30).moved is None  # the first pose: nothing to predict over
    loop.on_pose(PoseSample(pose_at[333], True, 333 * MS, 0.34))
    decision = loop.tick(0.34)
    expected = truth[333][1].relative_to(truth[300][1])
    assert decision.new and decision.moved is not None
    assert math.hypot(decision.moved.x - expected.x, decision.moved.y - expected.y) < 1e-4
    # A driver whose stamps are a second ahead of the camera's, seen for two poses only: which of its samples
    # are this frame's motion is not known yet.
    other = ControlLoop(TimedController(TimedParameters(motion_delay_s=0.1)), LoopTiming())
    for stamp, pose, command in truth[:400:20]:
        other.on_odometry(pose, stamp * 1e-9, stamp + 1_000 * MS, command.v, command.omega)
    for ms, now in ((300, 0.30), (333, 0.34)):
        other.on_pose(PoseSample(pose_at[ms], True, ms * MS, now))
        assert other.tick(now).moved is None


def _two_clocks(camera_behind_s: float, camera_rate: float, seed: int = 0) -> list[tuple[Pose2D, Pose2D]]:
    """A loop fed as the nodes feed it: odometry at 50 Hz stamped on the driver's clock (1-3 ms to arrive),
    poses at 30 Hz stamped on a camera clock `camera_behind_s` behind it and running at camera_rate (8-30 ms
    to arrive); the motion the loop hands the law and the true motion between the two frames."""
    rng = np.random.default_rng(seed)
    truth = _drive(Pose2D(-2.0, 0.2, 0.0), lambda t: Command(0.3 * math.sin(2.0 * t), 0.8 * math.cos(1.3 * t)), 3.0)
    loop = ControlLoop(TimedController(TimedParameters(motion_delay_s=0.1)), LoopTiming())
    events = [(ms * 1e-3 + rng.uniform(0.001, 0.003), "odometry", ms) for ms in range(0, 3000, 20)]
    events += [(ms * 1e-3 + rng.uniform(0.008, 0.030), "pose", ms) for ms in range(0, 3000, 33)]
    pairs, previous = [], None
    for arrived, kind, ms in sorted(events):
        stamp, pose, command = truth[ms]
        if kind == "odometry":
            loop.on_odometry(pose, arrived, stamp, command.v, command.omega)
            continue
        camera_ns = int((ms * 1e-3 * camera_rate - camera_behind_s) * 1e9)
        loop.on_pose(PoseSample(relative_camera_pose(pose, Pose2D(0.0, 0.0, 0.0)), True, camera_ns, arrived))
        decision = loop.tick(arrived)
        if previous is not None and ms >= 1000:
            pairs.append((decision.moved, pose.relative_to(truth[previous][1])))
        previous = ms
    return pairs


@pytest.mark.parametrize("behind_s", [0.0, 0.08, 1.3, 39.0])
def test_a_camera_clock_that_slipped_behind_the_drivers_is_read_on_the_drivers_clock(behind_s: float) -> None:
    """The simulator's camera clock stands still while its renderer catches up (0.7-39 s over a suite run):
    the odometry's motion between two frames is still the true one, to a few tenths of a millimetre."""
    pairs = _two_clocks(behind_s, 1.0)
    assert len(pairs) > 50 and all(moved is not None for moved, _ in pairs)
    errors = [math.hypot(moved.x - true.x, moved.y - true.y) for moved, true in pairs]
    heading = [abs(moved.yaw - true.yaw) for moved, true in pairs]
    assert max(errors) < 1e-3 and max(heading) < math.radians(0.1)


def test_a_camera_clock_at_another_rate_is_not_mistaken_for_an_offset() -> None:
    """A simulation run at 2× real time: its frames' stretches are not the odometry's, whatever the offset."""
    assert all(moved is None for moved, _ in _two_clocks(5.0, 2.0))


def test_the_clock_offset_is_zero_on_one_clock_and_the_offset_beyond_it() -> None:
    clock = ClockOffset()
    assert clock.offset_ns() is None  # nothing seen yet
    for k in range(150):
        t = 10.0 + 0.01 * k
        clock.odometry_arrived(int((t - 0.002) * 1e9), t)
        if k % 3 == 0:
            clock.pose_arrived(int((t - 0.012) * 1e9), t)
    assert clock.offset_ns() == 0  # one clock: the pipeline's latency is not an offset
    slipped = ClockOffset()
    for k in range(150):
        t = 10.0 + 0.01 * k
        slipped.odometry_arrived(int((t - 0.002) * 1e9), t)
        if k % 3 == 0:
            slipped.pose_arrived(int((t - 0.012 - 2.0) * 1e9), t)
    offset = slipped.offset_ns()
    assert offset is not None and abs(offset - 2.0e9) < 5e6


def test_one_clock_under_load_stays_one_clock_and_a_clock_losing_time_is_not_used() -> None:
    """A loaded pipeline (poses 20-45 ms late) on one clock: offset 0 throughout, no flipping to an estimate
    (it once flipped at 20 ms and dropped the odometry for frames at a time). A camera clock that loses
    10 % (a simulator slipping all the time) is another rate: its stretches are not the odometry's."""
    rng = np.random.default_rng(4)
    loaded, losing = ClockOffset(), ClockOffset()
    offsets, losing_offsets = [], []
    for k in range(600):
        t = 5.0 + 0.01 * k
        for clock in (loaded, losing):
            clock.odometry_arrived(int((t - rng.uniform(0.001, 0.02)) * 1e9), t)
        if k % 3 == 0:
            loaded.pose_arrived(int((t - rng.uniform(0.020, 0.045)) * 1e9), t)
            losing.pose_arrived(int((5.0 + 0.9 * (t - 5.0) - 0.3 - rng.uniform(0.008, 0.03)) * 1e9), t)
            offsets.append(loaded.offset_ns())
            losing_offsets.append(losing.offset_ns())
    assert all(offset == 0 for offset in offsets[5:])
    assert all(offset is None for offset in losing_offsets[120:])
