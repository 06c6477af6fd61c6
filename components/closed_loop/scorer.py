"""The scorer's process: watches ground truth, poses and CAN sends; writes summary.json and the plot.

It ends the run (the launcher's --until process): when the robot has been parked
within tolerance for `hold_s` of simulation time after `not_before_s` (the
scenario's last event), when the controller has been FAILED that long after it, when it has said
PARKED with the robot at rest for `docked_hold_s` after it (a law that stops outside the tolerance
by design, or one stuck outside it, would not move again: the rest of the scenario is wall time
spent on nothing; RunScore.docked_for_s), when the robot has stood still for `stuck_hold_s` after it
in any mode (a law that lost the object for good and does not search: the world no longer changes, nor
does the outcome), when simulation
time reaches `duration_s`, or when no ground truth arrived for `silence_s` of wall time (the
simulator is gone; before the first frame, `startup_s` more: the world's clock waits for every
component to be ready). Its exit
status is 0 when the run converged, 1 when it did not, 2 when it saw no frames.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from components.closed_loop.plot import write_trajectory_plot
from components.closed_loop.scoring import RunScore, Tolerance
from interfaces.keys import (
    CONTROLLER_ACTED_POSE,
    CONTROLLER_STATE,
    DRIVER_WHEEL_COMMAND,
    ESTIMATOR_POSE,
    SIM_GROUND_TRUTH,
)
from interfaces.node import Node
from interfaces.session import ZenohSettings


@dataclass(frozen=True)
class ScorerOptions:
    out: Path
    robot_id: str
    duration_s: float
    not_before_s: float = 0.0
    hold_s: float = 3.0
    # Longer than any wait of our own laws standing in PARKED before they act again (timed.py: an error
    # outside the band for restart_dwell_s, 0.4 s; an object still moving, at most max_moving_hold_s, 8 s):
    # a run this ends would have ended the same.
    docked_hold_s: float = 15.0
    # Longer than anything our own control loop waits at rest: lost in plain view it searches after 6 s,
    # a bed still moving is waited for 8 s at most (a run this ends would have ended the same).
    stuck_hold_s: float = 30.0
    silence_s: float = 20.0
    startup_s: float = 300.0
    tolerance: Tolerance = Tolerance()
    can_transport: str = "unknown"
    title: str = "objservo simulated run"


def run_ending(score: RunScore, options: ScorerOptions) -> str | None:
    """Why the run is over by simulation time (the module doc), or None; the simulator's silence aside."""
    now_s = score.sim_time_s
    if now_s >= options.duration_s:
        return "duration reached"
    if now_s < options.not_before_s:
        return None
    mode = score.mode_log[-1][1] if score.mode_log else "none"
    held = ((score.parked_for_s(), options.hold_s, "parked for {:.1f} s"),
            (score.failed_for_s(), options.hold_s, "controller failed for {:.1f} s"),
            (score.docked_for_s(since_s=options.not_before_s), options.docked_hold_s, "parked by its law, at rest for {:.1f} s (outside the tolerance)"),
            (score.at_rest_for_s(since_s=options.not_before_s), options.stuck_hold_s,
             "at rest for {:.1f} s after the last event, not parked (mode " + mode + ")"))
    return next((text.format(seconds) for seconds, needed, text in held if seconds >= needed), None)


def run_scorer(options: ScorerOptions, settings: ZenohSettings) -> int:
    score = RunScore(tolerance=options.tolerance)
    lock = threading.Lock()
    last_truth = time.monotonic()
    seen_truth = False

    def on_truth(message: object) -> None:
        nonlocal last_truth, seen_truth
        with lock:
            score.add_truth(message)  # type: ignore[arg-type]
            last_truth = time.monotonic()
            seen_truth = True

    def locked(method):  # noqa: ANN001, ANN202
        def call(message: object) -> None:
            with lock:
                method(message)
        return call

    reason = "stopped"
    with Node("scorer", options.robot_id, settings) as node:
        node.subscribe(SIM_GROUND_TRUTH, on_truth)
        node.subscribe(ESTIMATOR_POSE, locked(score.add_pose))
        node.subscribe(DRIVER_WHEEL_COMMAND, locked(score.add_wheel_command))
        node.subscribe(CONTROLLER_ACTED_POSE, locked(score.add_acted_pose))
        node.subscribe(CONTROLLER_STATE, locked(score.add_controller_state))
        node.mark_ready("watching ground truth, poses, commands and the controller's state")
        while not node.wait(0.2):
            with lock:
                ending = run_ending(score, options)
                silent = time.monotonic() - last_truth
                allowed_silence = options.silence_s + (0.0 if seen_truth else options.startup_s)
            if ending is not None:
                reason = ending
                break
            if silent > allowed_silence:
                reason = f"no ground truth for {silent:.0f} s"
                break
        with lock:
            summary = score.summary(options.can_transport)
    summary["ended"] = reason
    options.out.mkdir(parents=True, exist_ok=True)
    (options.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    write_trajectory_plot(score, options.out / "trajectory.png", options.title)
    print(json.dumps(summary), flush=True)
    if not summary["frames"]:
        return 2
    return 0 if summary["converged"] else 1
