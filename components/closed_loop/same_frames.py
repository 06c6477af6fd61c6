"""Full matching on the very frames a run tracked: the in-loop estimate against the same frames matched in full.

A closed-loop run with tracking drives its own path, and a run with full matching another one (and drops
frames at 30-50 ms a match), so the two runs' in-loop errors are not errors of the same frames. This takes
the recording of a run (`objservo sim` attaches its configs and the taught model) and, for every camera
frame the estimator answered, matches the recorded image in full (`FeatureMatcher` with the run's matcher
config and model, no tracking state: each frame on its own) and estimates its pose (`PoseEstimator` with
the run's estimator config). Both poses are scored against the frame's ground truth as `objservo sim`
scores them (scoring.RunScore): the pose the loop estimated from the matcher's correspondences
(tracked, topped up or matched in full, as the run went) and the pose of full matching. Only frames where
both are valid are compared; the frames where one of them is not are counted.

It is a pure function of the recording: no process, no Zenoh, no clock.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Any

from components.closed_loop.replay_cores import recorded_attachments, recorded_messages
from components.closed_loop.scoring import RunScore
from components.estimator.config import EstimatorConfig
from components.estimator.node import PoseEstimator
from components.matcher.config import MatcherConfig
from components.matcher.core import FeatureMatcher, correspondences_message
from interfaces import messages as m
from interfaces.calibration_file import pinhole_camera
from interfaces.config import load_toml_config
from interfaces.images import image_array
from interfaces.reference_model import load_model

_NEEDED = ("config/estimator.toml", "config/matcher.toml")


def compare_on_recording(path: Path) -> dict[str, Any]:
    """The loop's pose and full matching's pose on the same recorded frames, against the truth (module doc)."""
    attachments = recorded_attachments(path)
    missing = [name for name in _NEEDED if name not in attachments]
    if missing:
        raise ValueError(f"{path}: attachments {missing} are missing (record with --attach DIR/config)")
    with tempfile.TemporaryDirectory() as folder:
        config_dir = Path(folder)
        for name, data in attachments.items():
            if name.startswith("config/"):
                (config_dir / name.removeprefix("config/")).write_bytes(data)
        estimator_config = load_toml_config(config_dir / "estimator.toml", EstimatorConfig)
        matcher_config = load_toml_config(config_dir / "matcher.toml", MatcherConfig)
        model = load_model(config_dir / Path(estimator_config.model).name)
    matcher = FeatureMatcher.for_model(model, matcher_config.matcher)
    estimator = PoseEstimator(model, estimator_config)

    # First pass: what the loop estimated, and the truths (small); the images are read in the second.
    loop_poses: dict[int, m.RelativePoseEstimate] = {}
    loop, full = RunScore(), RunScore()
    for topic, message in recorded_messages(path, ("sim/ground_truth", "estimator/pose")):
        if topic == "sim/ground_truth":
            loop.add_truth(message)  # type: ignore[arg-type]
            full.add_truth(message)  # type: ignore[arg-type]
        else:
            loop_poses[message.header.source_stamp_ns] = message  # type: ignore[union-attr]

    frames = only_loop = only_full = neither = 0
    camera = None
    for topic, message in recorded_messages(path, ("camera/image", "camera/calibration")):
        if topic == "camera/calibration":
            estimator.set_calibration(message)  # type: ignore[arg-type]
            camera = pinhole_camera(message)  # type: ignore[arg-type]
            continue
        assert isinstance(message, m.Image)
        stamp = message.header.source_stamp_ns or message.header.stamp_ns
        recorded = loop_poses.get(stamp)
        if recorded is None or camera is None:
            continue  # a frame the loop skipped (latest-only) or before the calibration: nothing to compare
        frames += 1
        result = matcher.match(image_array(message), camera)
        correspondences = correspondences_message(result, model, message, m.Header, stamp)
        estimate, problem = estimator.estimate(correspondences)
        if estimate is None or not recorded.valid:
            only_loop += int(recorded.valid)
            only_full += int(estimate is not None)
            neither += int(estimate is None and not recorded.valid)
            continue
        loop.add_pose(recorded)
        full.add_pose(estimator.pose_message(correspondences.header, correspondences, estimate, problem))
    loop_errors, full_errors = loop.estimate_error_summary(), full.estimate_error_summary()
    for summary in (loop_errors, full_errors):
        summary.pop("worst", None)
    return {"recording": str(path), "frames": frames, "compared": loop_errors["samples"],
            "only_loop_valid": only_loop, "only_full_valid": only_full, "neither_valid": neither,
            "loop": loop_errors, "full": full_errors}


def no_worse(comparison: dict[str, Any]) -> bool:
    """Is the loop's estimate no worse than full matching's at p50 and p99, in position and heading?"""
    loop, full = comparison["loop"], comparison["full"]
    if not loop["samples"]:
        return False
    return all(loop[f"position_mm_{q}"] <= full[f"position_mm_{q}"] and loop[f"heading_deg_{q}"] <= full[f"heading_deg_{q}"]
               for q in ("p50", "p99"))


def format_markdown(comparisons: list[dict[str, Any]]) -> str:
    """The table of the matcher's README: per recording, the loop's pose and full matching's, same frames."""
    lines = ["| run | pose | position p50 / p99 mm | heading p50 / p99 ° | frames |", "|---|---|---|---|---|"]
    for comparison in comparisons:
        name = Path(comparison["recording"]).parent.name
        for label, key in (("in the loop", "loop"), ("full matching, same frames", "full")):
            e = comparison[key]
            lines.append(f"| {name} | {label} | {_f(e['position_mm_p50'])} / {_f(e['position_mm_p99'])} | "
                         f"{_f(e['heading_deg_p50'], 3)} / {_f(e['heading_deg_p99'], 3)} | {e['samples']} |")
    lines.append("")
    for comparison in comparisons:
        lines.append(f"- {Path(comparison['recording']).parent.name}: {comparison['compared']} of "
                     f"{comparison['frames']} frames compared (valid only in the loop {comparison['only_loop_valid']}, "
                     f"only in full matching {comparison['only_full_valid']}); the loop no worse at p50 and p99 in "
                     f"position and heading: {'yes' if no_worse(comparison) else 'no'}")
    return "\n".join(lines)


def _f(value: float | None, digits: int = 2) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"
