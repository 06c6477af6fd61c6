"""Metrics a run's live scorer did not compute yet, from the run's recording (`objservo sim-suite --rescore`).

The scorer (scorer.py) writes summary.json as the run ends; a metric added to RunScore later is
then missing from the runs already made. A `--record`ed run keeps the ground truth and the
controller's state in DIR/run.mcap, so the same RunScore is fed again from it, up to the
simulation time the live scorer ended at, and only the missing keys are filled in: the live
scorer's own figures are never replaced.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from components.closed_loop.scoring import RunScore

# What a recording can fill in (its keys in summary.json), from the ground truth and the controller's state.
RESCORABLE = ("object_out_of_view_s", "object_out_of_view_unsearched_s")
_TOPICS = ("sim/ground_truth", "controller/state")


def rescored_metrics(recording: Path, until_s: float | None) -> dict[str, Any]:
    """RESCORABLE's values for the recorded run, scored on its frames up to `until_s` [s of simulation]."""
    from components.closed_loop.replay_cores import recorded_messages

    score = RunScore()
    for topic, message in recorded_messages(recording, _TOPICS):
        if topic == "sim/ground_truth":
            if until_s is not None and score.samples and score.sim_time_s >= until_s:
                break
            score.add_truth(message)  # type: ignore[arg-type]
        else:
            score.add_controller_state(message)  # type: ignore[arg-type]
    if not score.samples:
        raise ValueError(f"{recording}: no sim/ground_truth to score")
    summary = score.summary(can_transport="")
    return {key: summary[key] for key in RESCORABLE}


def fill_in(summary: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """`summary` with the RESCORABLE keys it lacks, from run_dir/run.mcap (unchanged when it has them all or
    there is no recording); the keys filled in are listed under "rescored_from_recording"."""
    missing = [key for key in RESCORABLE if key not in summary]
    recording = run_dir / "run.mcap"
    if not missing or "converged" not in summary or not recording.exists():
        return summary
    values = rescored_metrics(recording, summary.get("sim_time_s"))
    return {**summary, **{key: values[key] for key in missing},
            "rescored_from_recording": sorted({*summary.get("rescored_from_recording", []), *missing})}
