"""The command lines `objservo sim` builds for the processes it starts (components/closed_loop/run.py)."""

from __future__ import annotations

import argparse

import pytest

from components.closed_loop.run import pose_arguments
from sim.commands import _configure_sim_world


def sim_world_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="objservo sim-world", exit_on_error=False)
    _configure_sim_world(parser)
    return parser


@pytest.mark.parametrize("pose", [(2.1138333069095374, -1.7364792605707973e-05, -0.14793982297013597),
                                  (-3.5, 1e-9, -179.99), (0.0, -0.0, 0.0), (1e3, -2.5e-7, 5e-6)])
def test_a_snapshot_pose_with_tiny_negative_numbers_reaches_sim_world_as_numbers(pose) -> None:  # noqa: ANN001
    # Two-view teaching in an e2e pass failed here: the robot backed 17 µm to the right, str() wrote
    # -1.7364792605707973e-05, and argparse took it for an option ("--snapshot-pose: expected 3 arguments").
    args = sim_world_parser().parse_args(["start_left", "--snapshot-goal", "out", "--snapshot-pose",
                                          *pose_arguments(*pose)])
    assert args.snapshot_pose == pytest.approx(list(pose), abs=1e-12)


def test_written_with_str_the_same_pose_is_refused() -> None:
    """The cause, kept: argparse's negative-number pattern has no exponent."""
    with pytest.raises((argparse.ArgumentError, SystemExit)):
        sim_world_parser().parse_args(["start_left", "--snapshot-goal", "out", "--snapshot-pose",
                                       "2.11", str(-1.7364792605707973e-05), "-0.15"])


def _recorder_exclusions(options) -> tuple[str, ...]:  # noqa: ANN001 - SimRunOptions
    """What the recorder `objservo sim` starts would leave out, read by the recorder's own parser."""
    from components.closed_loop.run import SIM_LAUNCH, with_recorder
    from components.launcher.spec import load_launch
    from components.recorder.commands import _options, _recorder_arguments

    variables = {"out": "/tmp/run", "scenario": "start_far", "robot": options.robot_id, "speed": "1.0",
                 "can_interface": "udp_multicast", "can_channel": "239.0.0.1", "duration": "60",
                 "not_before": "0", "transport": "udp_multicast:netns-lo", "drive": "odrive"}
    (recorder,) = [p for p in with_recorder(load_launch(SIM_LAUNCH, variables), options).processes
                   if p.name == "recorder"]
    command = list(recorder.command)
    assert command[:3] == ["objservo", "run", "recorder"]
    parser = argparse.ArgumentParser(exit_on_error=False)
    _recorder_arguments(parser, recording=True)
    return _options(parser.parse_args(command[3:]), recording=True).exclude


@pytest.mark.parametrize("record_images", [True, False])
def test_a_run_recorded_without_images_leaves_out_the_camera_frames_and_nothing_else(record_images: bool,
                                                                                   tmp_path) -> None:  # noqa: ANN001
    import zenoh

    from components.closed_loop.run import SimRunOptions

    options = SimRunOptions(scenario="start_far", out=tmp_path, robot_id="bot7", record_images=record_images)
    patterns = [zenoh.KeyExpr(expression) for expression in _recorder_exclusions(options)]

    def excluded(key: str) -> bool:
        return any(pattern.includes(zenoh.KeyExpr(key)) for pattern in patterns)

    assert excluded("objservo/bot7/sim/camera_frame")  # the simulator's copy: never recorded
    assert excluded("objservo/bot7/camera/image") is not record_images
    for kept in ("objservo/bot7/camera/calibration", "objservo/bot7/estimator/pose", "objservo/bot7/controller/state",
                 "objservo/bot7/sim/ground_truth", "objservo/bot7/matcher/correspondences",
                 "objservo/bot7/motor_driver/odometry"):
        assert not excluded(kept), kept


@pytest.mark.parametrize("law", ["timed", "practical", "paper", "park_kuipers", "park_kuipers_ours", "reconstruction"])
def test_every_closed_loop_law_writes_a_controller_config_that_builds_it(tmp_path, law) -> None:  # noqa: ANN001
    """The config `objservo sim --law L` writes is read by the controller's own loader and builds the law;
    park_kuipers_ours is Nav2's law held to the timed law's own velocity limits."""
    from components.closed_loop.run import write_configs
    from components.controller.config import ControllerConfig, build_law
    from components.controller.park_kuipers import NavDockingController
    from components.controller.timed import TimedParameters
    from interfaces.config import load_toml_config

    write_configs(tmp_path, "robot1", "virtual", "objservo", law=law)
    config = load_toml_config(tmp_path / "controller.toml", ControllerConfig)
    built = build_law(config)
    expected_names = {"park_kuipers_ours": "park_kuipers"}
    assert config.law == expected_names.get(law, law)
    if law.startswith("park_kuipers"):
        assert isinstance(built, NavDockingController)
        timed = TimedParameters()
        expected = (timed.v_max, timed.omega_max) if law == "park_kuipers_ours" else (0.5, 1.0)
        assert (built.params.v_max, built.params.omega_max) == expected


def test_an_unknown_closed_loop_law_is_refused_by_name() -> None:
    from components.closed_loop.laws import controller_law_config

    with pytest.raises(ValueError, match="park_kuipers_ours"):
        controller_law_config("nav2")
