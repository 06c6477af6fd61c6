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

One recording is one path, and its p99 is its worst few frames: two recordings of the same scenario with
the same code gave differences of opposite signs. So the verdict pools the frames of every recording of a
scenario and says how sure it is (`compare_scenarios`): the difference of the two poses' quantiles (loop −
full) on the pooled frames, with a 95 % interval from a paired moving-block bootstrap (Künsch 1989: the
frames of a run are resampled in blocks of a second, because a frame's error is correlated with its
neighbours' - the view changes little between them - and the loop's and full matching's errors of a frame
stay together). The loop is *worse* at a quantile when the whole interval is above zero, *better* when it
is below, and the same within what the frames resolve otherwise.

Replayed (`tracking`: `objservo same-frames --replay [--tracking KEY=VALUE ...]`), the loop's column is not
the recorded poses but the same frames (those the loop answered, in order) run again through the tracker
(`TrackingMatcher` with the run's matcher config, its [tracking] table changed by the given keys, and
re-anchoring inline so that a replay is the same every time) and estimated: a tracker setting weighed on
the very frames of a recorded run, against full matching on them, without recording again. The replay's
tracker sees the frames at once, not at the camera's pace, and its re-anchoring is merged in the frame it
started on; the recorded loop merged it some frames later.

It is a pure function of the recordings: no process, no Zenoh, no clock.
"""

from __future__ import annotations

import math
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import numpy.typing as npt

from components.closed_loop.replay_cores import recorded_attachments, recorded_messages
from components.closed_loop.scoring import RunScore
from components.estimator.config import EstimatorConfig
from components.estimator.node import PoseEstimator
from components.matcher.config import MatcherConfig
from components.matcher.core import FeatureMatcher, correspondences_message
from components.matcher.tracking import TrackingMatcher, TrackingSettings
from interfaces import messages as m
from interfaces.calibration_file import pinhole_camera
from interfaces.config import load_toml_config
from interfaces.images import image_array
from interfaces.reference_model import load_model

_NEEDED = ("config/estimator.toml", "config/matcher.toml")


def compare_on_recording(path: Path, tracking: dict[str, Any] | None = None) -> dict[str, Any]:
    """The loop's pose and full matching's pose on the same recorded frames, against the truth (module doc).
    `tracking`: the loop's column replayed through the tracker with these [tracking] keys changed ({}: none);
    None: the poses the loop recorded."""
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
    matcher = FeatureMatcher.for_model(model, matcher_config.matcher, matcher_config.alignment)
    estimator = PoseEstimator(model, estimator_config)
    replay: tuple[TrackingMatcher, PoseEstimator] | None = None
    if tracking is not None:
        try:
            settings = msgspec.convert({**msgspec.to_builtins(matcher_config.tracking), **tracking,
                                        "reanchor_in_background": False}, TrackingSettings)
        except msgspec.ValidationError as error:
            raise ValueError(f"tracking settings: {error}") from None
        replay = (TrackingMatcher(FeatureMatcher.for_model(model, matcher_config.matcher, matcher_config.alignment),
                                  settings), PoseEstimator(model, estimator_config))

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
            if replay is not None:
                replay[1].set_calibration(message)  # type: ignore[arg-type]
            camera = pinhole_camera(message)  # type: ignore[arg-type]
            continue
        assert isinstance(message, m.Image)
        stamp = message.header.source_stamp_ns or message.header.stamp_ns
        recorded = loop_poses.get(stamp)
        if recorded is None or camera is None:
            continue  # a frame the loop skipped (latest-only) or before the calibration: nothing to compare
        frames += 1
        loop_pose: m.RelativePoseEstimate | None = recorded if recorded.valid else None
        if replay is not None:
            loop_pose = _replayed(replay, image_array(message), camera, model, message, stamp)
        full_pose = _pose(estimator, matcher.match(image_array(message), camera), model, message, stamp)
        if full_pose is None or loop_pose is None:
            only_loop += int(loop_pose is not None)
            only_full += int(full_pose is not None)
            neither += int(full_pose is None and loop_pose is None)
            continue
        loop.add_pose(loop_pose)
        full.add_pose(full_pose)
    loop_errors, full_errors = loop.estimate_error_summary(), full.estimate_error_summary()
    for summary in (loop_errors, full_errors):
        summary.pop("worst", None)
    # Both scores took a pose on exactly the same frames, in the same order: row i is one frame.
    loop_rows, full_rows = (np.array(score.estimate_errors).reshape(-1, 2) for score in (loop, full))
    return {"recording": str(path), "loop_source": "recorded" if tracking is None else f"replayed, tracking {tracking}",
            "frames": frames, "compared": loop_errors["samples"],
            "only_loop_valid": only_loop, "only_full_valid": only_full, "neither_valid": neither,
            "loop": loop_errors, "full": full_errors,
            "paired_errors": np.column_stack((loop_rows[:, 0] * 1e3, full_rows[:, 0] * 1e3,
                                              np.degrees(loop_rows[:, 1]), np.degrees(full_rows[:, 1])))}


def _replayed(replay: tuple[TrackingMatcher, PoseEstimator], image: npt.NDArray[Any], camera: Any,
              model: Any, message: m.Image, stamp: int) -> m.RelativePoseEstimate | None:
    """The pose of one frame through the replayed tracker, as the matcher node and estimator would give it
    (None: no pose)."""
    tracker, estimator = replay
    result = tracker.match(image, camera, stamp * 1e-9)  # its stamp, as the node passes it
    pose = _pose(estimator, result, model, message, stamp)
    tracker.between_frames()  # as the node does once the frame is published
    return pose


def _pose(estimator: PoseEstimator, result: Any, model: Any, message: m.Image,
          stamp: int) -> m.RelativePoseEstimate | None:
    """One frame's matches estimated as the estimator node does (None: no pose)."""
    correspondences = correspondences_message(result, model, message, m.Header, stamp)
    estimate, problem = estimator.estimate(correspondences)
    if estimate is None:
        return None
    return estimator.pose_message(correspondences.header, correspondences, estimate, problem)


def no_worse(comparison: dict[str, Any]) -> bool:
    """Is the loop's estimate no worse than full matching's at p50 and p99, in position and heading?"""
    loop, full = comparison["loop"], comparison["full"]
    if not loop["samples"]:
        return False
    return all(loop[f"position_mm_{q}"] <= full[f"position_mm_{q}"] and loop[f"heading_deg_{q}"] <= full[f"heading_deg_{q}"]
               for q in ("p50", "p99"))


BLOCK_FRAMES = 30  # a second at the shipped camera's rate: frames further apart than this see other views
RESAMPLES = 2000
QUANTILES = (50, 99)
METRICS = (("position_mm", 0), ("heading_deg", 2))  # column of the loop's error; full matching's is the next


def scenario_name(recording: str | Path) -> str:
    """The scenario of a recording: `objservo sim S --out DIR` leaves DIR/run.mcap, and DIR is named after S
    (r1/start_left/run.mcap, r2/start_left/run.mcap: two recordings of start_left)."""
    return Path(recording).parent.name


def quantile_differences(recordings: list[npt.NDArray[np.float64]], *, block: int = BLOCK_FRAMES,
                         resamples: int = RESAMPLES, seed: int = 0) -> dict[str, dict[str, Any]]:
    """Loop − full at each quantile of the pooled paired errors, with its 95 % moving-block bootstrap interval.

    Each array is one recording's frames in order, columns (loop position mm, full position mm, loop heading
    °, full heading °) as compare_on_recording's `paired_errors`. A resample draws, in every recording, blocks
    of `block` consecutive frames at random starts until it has as many frames as the recording, the same
    frames for both poses; the quantiles are taken over all recordings' resampled frames together.
    """
    recordings = [np.asarray(r, dtype=np.float64).reshape(-1, 4) for r in recordings if len(r)]
    if not recordings:
        raise ValueError("no compared frames")
    rng = np.random.default_rng(seed)
    indices = []
    offset = 0
    for errors in recordings:
        n = len(errors)
        width = min(block, n)
        blocks = -(-n // width)
        starts = rng.integers(0, n - width + 1, size=(resamples, blocks))
        drawn = (starts[:, :, None] + np.arange(width)).reshape(resamples, -1)[:, :n]
        indices.append(drawn + offset)
        offset += n
    pooled = np.concatenate(recordings)
    drawn_frames = np.concatenate(indices, axis=1)  # (resamples, frames): rows of `pooled`
    result: dict[str, dict[str, Any]] = {}
    for metric, column in METRICS:
        for q in QUANTILES:
            loop, full = np.percentile(pooled[:, column], q), np.percentile(pooled[:, column + 1], q)
            spread = (np.percentile(pooled[:, column][drawn_frames], q, axis=1)
                      - np.percentile(pooled[:, column + 1][drawn_frames], q, axis=1))
            low, high = np.percentile(spread, (2.5, 97.5))
            result[f"{metric}_p{q}"] = {"loop": float(loop), "full": float(full), "difference": float(loop - full),
                                        "low": float(low), "high": float(high),
                                        "verdict": "worse" if low > 0 else "better" if high < 0 else "same"}
    return result


def compare_scenarios(comparisons: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per scenario, its recordings' frames pooled: quantile_differences, and whether the loop is no worse
    (at no quantile of position or heading is the whole interval above zero)."""
    grouped: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for comparison in comparisons:
        grouped[scenario_name(comparison["recording"])].append(comparison)
    verdicts = {}
    for name, group in sorted(grouped.items()):
        frames = sum(c["compared"] for c in group)
        # No frame compared is no evidence: never "no worse".
        differences = quantile_differences([c["paired_errors"] for c in group]) if frames else {}
        verdicts[name] = {"recordings": len(group), "frames": frames, "quantiles": differences,
                          "no_worse": bool(differences) and all(d["verdict"] != "worse" for d in differences.values())}
    return verdicts


def format_markdown(comparisons: list[dict[str, Any]]) -> str:
    """The table of the matcher's README: per recording, the loop's pose and full matching's, same frames."""
    lines = ["| run | pose | position p50 / p99 mm | heading p50 / p99 ° | frames |", "|---|---|---|---|---|"]
    for comparison in comparisons:
        name = Path(comparison["recording"]).parent.name
        loop_label = "in the loop" if comparison.get("loop_source", "recorded") == "recorded" else "tracking, replayed"
        for label, key in ((loop_label, "loop"), ("full matching, same frames", "full")):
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


def format_scenarios_markdown(verdicts: dict[str, dict[str, Any]]) -> str:
    """Per scenario, every recording's frames pooled: the loop against full matching, difference and interval."""
    lines = ["| scenario | recordings, frames | quantile | loop | full matching | loop − full [95 % interval] | loop is |",
             "|---|---|---|---|---|---|---|"]
    for name, verdict in verdicts.items():
        for key, d in verdict["quantiles"].items():
            metric, q = key.rsplit("_", 1)
            unit, digits = ("mm", 2) if metric == "position_mm" else ("°", 3)
            lines.append(f"| {name} | {verdict['recordings']}, {verdict['frames']} | {metric.split('_')[0]} {q} | "
                         f"{d['loop']:.{digits}f} {unit} | {d['full']:.{digits}f} {unit} | "
                         f"{d['difference']:+.{digits}f} [{d['low']:+.{digits}f}, {d['high']:+.{digits}f}] | "
                         f"{d['verdict']} |")
    lines.append("")
    worse = [name for name, verdict in verdicts.items() if not verdict["no_worse"]]
    lines.append("The loop no worse than full matching at p50 and p99, position and heading, on every scenario: "
                 + ("yes" if not worse else "no (" + ", ".join(worse) + ")"))
    return "\n".join(lines)


def _f(value: float | None, digits: int = 2) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"
