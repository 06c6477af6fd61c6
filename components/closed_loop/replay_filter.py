"""`objservo replay-filter FILE... [--set NAME=VALUE]`: a recorded run's poses through its law with other filter settings.

The pose the law acts on is its pose filter's estimate (components/controller/pose_filter.py); how good
that is depends on the filter's noise model of the robot (its odometry, its floor's slip, the estimator's
covariance).  This replays a recording (`objservo sim` attaches its configs and the taught model) through
the law the run's controller built, as `objservo replay-cores` steps it (replay_cores.replay_law: the
recorded poses, their covariances and the odometry's motion the controller used, the recorded order and
interruptions), once as recorded and once with the `[timed.filter]` / `[practical.filter]` fields changed,
and scores each step's estimate against the simulator's truth of the same frame as `objservo sim` scores
the acted-on pose (scoring.RunScore): over all frames, and over the frames the object stood still.

What it answers exactly: the estimate the law would have acted on *at the recorded robot path*.  Where the
changed filter would have made the law command something else the path would differ; the recorded truth
cannot say what it would have been (that takes `objservo sim`).  The replay with the settings as recorded
must give the recorded acted-on poses bit for bit (`as_recorded_identical`): otherwise the replay is not
the run's law and nothing it says counts.

Pure: no process, no Zenoh, no clock.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgspec

from components.closed_loop.replay_cores import (
    law_from_attachments,
    recorded_attachments,
    recorded_messages,
    replay_law,
)
from components.closed_loop.scoring import RunScore
from interfaces import messages as m
from interfaces.frames import RelativePose

_TOPICS = ("sim/ground_truth", "estimator/pose", "controller/acted_pose", "controller/state")


def parse_setting(text: str) -> tuple[str, float | int | bool]:
    """NAME=VALUE of a FilterParameters field: a number (int for an integer literal) or true/false."""
    name, separator, value = text.partition("=")
    if not separator or not name.strip():
        raise ValueError(f"--set {text!r}: expected NAME=VALUE, e.g. slip_sigma_per_sqrt_m=0.002")
    value = value.strip()
    if value.lower() in ("true", "false"):
        return name.strip(), value.lower() == "true"
    try:
        return name.strip(), int(value)
    except ValueError:
        pass
    try:
        number = float(value)
    except ValueError:
        raise ValueError(f"--set {text!r}: {value!r} is not a number") from None
    if not math.isfinite(number):
        raise ValueError(f"--set {text!r}: not finite")
    return name.strip(), number


def _with_filter(config: Any, settings: dict[str, Any]) -> Any:
    """The controller's config (replay_cores.law_from_attachments reads it) with its law's filter table changed."""
    if not settings:
        return config
    section = "timed" if config.law == "timed" else "practical" if config.law == "practical" else None
    if section is None:
        raise ValueError(f"the run's law is {config.law!r}: it has no pose filter to change")
    table = dict(getattr(config, section))
    table["filter"] = {**dict(table.get("filter") or {}), **settings}
    return msgspec.structs.replace(config, **{section: table})


def _scored(truth: Sequence[m.GroundTruth], acted: Sequence[m.RelativePoseEstimate] = (),
            estimated: Sequence[m.RelativePoseEstimate] = ()) -> dict[str, Any]:
    """RunScore's summary, fed as the scorer node is: each pose after the truth of its frame and before later
    frames' (whether the object stood still is judged from the truth up to the pose's frame)."""
    score = RunScore()
    events: list[tuple[int, int, Any]] = [(frame.header.stamp_ns, 0, frame) for frame in truth]
    events += [(pose.header.source_stamp_ns, 1, pose) for pose in acted]
    events += [(pose.header.source_stamp_ns, 2, pose) for pose in estimated]
    for _, kind, message in sorted(events, key=lambda event: event[:2]):
        (score.add_truth, score.add_acted_pose, score.add_pose)[kind](message)
    return score.summary(can_transport="")


def _acted_errors(summary: dict[str, Any]) -> dict[str, Any]:
    return {"all": summary["acted_on_error"], "object_still": summary["acted_on_error_object_still"]}


def _as_message(state: m.ControllerState, estimate: RelativePose) -> m.RelativePoseEstimate:
    header = m.Header(stamp_ns=state.header.stamp_ns, source_stamp_ns=state.header.source_stamp_ns)
    return m.RelativePoseEstimate(header=header, theta=estimate.theta, t_x=estimate.t_x, t_y=estimate.t_y,
                                  covariance=(0.0,) * 9, inliers=0, matches=0, rms_reprojection_px=0.0,
                                  method="replay-filter")


def replay_filter(path: Path, settings: dict[str, Any]) -> dict[str, Any]:
    """The acted-on error of the recorded run, of its law replayed as recorded, and replayed with `settings`."""
    recorded: dict[str, list[Any]] = defaultdict(list)
    for topic, message in recorded_messages(path, _TOPICS):
        recorded[topic].append(message)
    if not recorded["sim/ground_truth"]:
        raise ValueError(f"{path}: no sim/ground_truth: only a simulated run can be scored")
    attachments = recorded_attachments(path)
    poses = {p.header.source_stamp_ns: RelativePose(p.theta, p.t_x, p.t_y) for p in recorded["estimator/pose"] if p.valid}
    covariances = {p.header.source_stamp_ns: tuple(p.covariance) for p in recorded["estimator/pose"] if p.valid}
    truth = sorted(recorded["sim/ground_truth"], key=lambda frame: frame.header.stamp_ns)

    def acted_poses(edit_settings: dict[str, Any]) -> list[m.RelativePoseEstimate]:
        law, config, _, _ = law_from_attachments(attachments, lambda config: _with_filter(config, edit_settings))
        acted = []
        for step in replay_law(recorded, law, config, poses, covariances):
            estimate = getattr(law, "estimate", None)
            if not step.missing_pose and estimate is not None:
                acted.append(_as_message(step.state, estimate))
        return acted

    as_recorded = acted_poses({})
    recorded_acted = {p.header.source_stamp_ns: (p.theta, p.t_x, p.t_y) for p in recorded["controller/acted_pose"]}
    identical = len(as_recorded) == len(recorded_acted) and all(
        recorded_acted.get(p.header.source_stamp_ns) == (p.theta, p.t_x, p.t_y) for p in as_recorded)
    recorded_score = _scored(truth, list(recorded["controller/acted_pose"]), list(recorded["estimator/pose"]))
    return {"file": str(path), "settings": settings, "as_recorded_identical": identical,
            "estimate_error": recorded_score["estimate_error"], "recorded": _acted_errors(recorded_score),
            "replayed": _acted_errors(_scored(truth, acted_poses(settings)))}


def format_markdown(results: list[dict[str, Any]]) -> str:
    lines = ["| recording | pose | frames | position p50 / p99 / max [mm] | heading p50 / p99 / max [°] |",
             "|---|---|---:|---|---|"]

    def row(name: str, where: str, error: dict[str, Any]) -> str:
        if not error.get("samples"):
            return f"| {name} | {where} | 0 | – | – |"
        return (f"| {name} | {where} | {error['samples']} | {error['position_mm_p50']:.2f} / "
                f"{error['position_mm_p99']:.2f} / {error['position_mm_max']:.2f} | {error['heading_deg_p50']:.3f} / "
                f"{error['heading_deg_p99']:.3f} / {error['heading_deg_max']:.3f} |")

    for result in results:
        name = Path(result["file"]).parent.name or result["file"]
        settings = ", ".join(f"{k}={v}" for k, v in result["settings"].items()) or "as recorded"
        lines.append(row(name, "estimator's (raw)", result["estimate_error"]))
        lines.append(row(name, "acted on, recorded", result["recorded"]["all"]))
        lines.append(row(name, f"acted on, replayed ({settings})", result["replayed"]["all"]))
        lines.append(row(name, "… object standing, recorded", result["recorded"]["object_still"]))
        lines.append(row(name, f"… object standing, replayed ({settings})", result["replayed"]["object_still"]))
        if not result["as_recorded_identical"]:
            lines.append(f"| {name} | **the replay as recorded differs from the recorded acted-on poses: "
                         "not this run's law (another version?)** | | | |")
    return "\n".join(lines)
