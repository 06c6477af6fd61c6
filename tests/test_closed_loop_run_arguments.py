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
