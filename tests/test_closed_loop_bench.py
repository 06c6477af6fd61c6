"""`objservo bench pipeline`: the trace arithmetic (pure) and one short real run."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from components.closed_loop.bench import (
    POINTS,
    PipelineTrace,
    cpu_percent,
    cpu_seconds,
    matcher_split,
    matcher_time_split,
    mean_per_frame,
    scenario_at_frame_rate,
    toml_document,
)

MS = 1_000_000


def test_a_frame_traced_through_every_stage_gives_stage_and_end_to_end_latency() -> None:
    trace = PipelineTrace(recording=True)
    trace.frame_published(7, 1000 * MS)
    for offset_ms, point in zip((2, 12, 13, 14, 16), POINTS[1:]):
        trace.reached(point, 7, (1000 + offset_ms) * MS)
    summary = trace.summary()
    latency = {row["stage"]: row["p50_ms"] for row in summary["latency"]}
    assert latency == pytest.approx({"camera": 2.0, "matcher": 10.0, "estimator": 1.0, "controller": 1.0,
                                     "motor_driver": 2.0, "end_to_end": 16.0})
    assert summary["frames_dropped"] == {point: 0 for point in POINTS[1:]}


def test_frames_outside_the_window_are_not_traced_and_drops_are_counted_per_stage() -> None:
    trace = PipelineTrace()
    trace.frame_published(1, 10 * MS)  # before recording: ignored, and so are its later points
    trace.reached("image", 1, 11 * MS)
    trace.recording = True
    for stamp in (2, 3, 4):
        trace.frame_published(stamp, stamp * 100 * MS)
        trace.reached("image", stamp, stamp * 100 * MS + MS)
    trace.reached("correspondences", 2, 205 * MS)
    trace.reached("pose", 2, 206 * MS, valid=False)
    trace.reached("image", 2, 999 * MS)  # a second arrival of the same frame does not move its time
    counts = trace.counts()
    assert counts["published"] == 3 and counts["image"] == 3 and counts["pose"] == 1 and counts["valid_pose"] == 0
    assert trace.summary()["frames_dropped"]["correspondences"] == 2
    samples = trace.stage_samples()
    assert samples["camera"] == [MS, MS, MS] and samples["end_to_end"] == []
    with pytest.raises(ValueError, match="unknown point"):
        trace.reached("published", 2, 0)


def test_cpu_time_is_read_for_a_live_process_and_none_for_a_gone_one() -> None:
    mine = cpu_seconds(os.getpid())
    assert mine is not None and mine > 0.0
    assert cpu_seconds(2**22 + 12345) is None
    assert cpu_percent({"a": 1.0, "b": None}, {"a": 1.5, "b": 2.0}, 2.0) == {"a": 25.0, "b": None}


def test_a_scenario_at_another_frame_rate_is_the_same_scenario_with_only_its_camera_rate_changed(tmp_path: Path) -> None:
    from sim.scenario import load_scenario

    for name in ("start_far", "bed_pushed", "object_hidden"):
        original = load_scenario(name)
        copy = load_scenario(scenario_at_frame_rate(name, 60.0, tmp_path))
        assert copy.camera.frame_rate_hz == 60.0
        assert msgspec_replace_rate(copy, original.camera.frame_rate_hz) == original
    with pytest.raises(Exception, match="frame_rate_hz"):
        scenario_at_frame_rate("start_far", 5000.0, tmp_path)


def msgspec_replace_rate(scenario, rate: float):  # noqa: ANN001, ANN201 - a Scenario
    import msgspec

    return msgspec.structs.replace(scenario, camera=msgspec.structs.replace(scenario.camera, frame_rate_hz=rate))


def test_toml_document_round_trips_nested_tables_arrays_and_strings() -> None:
    import tomllib

    tables = {"a": {"name": "x \"quoted\" \\ ü", "n": 3, "f": 0.1, "flag": True,
                    "list": [1.5, 2], "inline": {"x": -1.0}, "rows": [{"t": 1}, {"t": 2}]}}
    assert tomllib.loads(toml_document(tables)) == tables


def test_the_matcher_split_is_the_counters_difference_over_the_window() -> None:
    before = {"mode:tracked": 10, "mode:full": 2, "frames": 12, "reanchored": 1}
    after = {"mode:tracked": 40, "mode:full": 3, "mode:topped_up": 4, "frames": 47, "reanchored": 3,
             "tracking:prediction_dropped": 5}
    assert matcher_split(before, after) == {"tracked": 30, "topped_up": 4, "full": 1, "reanchored": 2,
                                            "prediction_dropped": 5}


def test_the_matcher_time_split_is_mean_ms_a_frame_over_the_window() -> None:
    before = {"frames": 100, "time_us:queued": 5_000, "time_us:decode": 1_000, "time_us:match": 400_000}
    after = {"frames": 150, "time_us:queued": 30_000, "time_us:decode": 11_000, "time_us:match": 600_000,
             "time_us:publish": 2_500}
    after["time_us:match.track"] = 150_000
    after["time_us:background.reanchor"] = 100_000  # 2 ms a frame of the re-anchoring thread's CPU
    assert matcher_time_split(before, after) == {"queued": 0.5, "decode": 0.2, "match": 4.0, "publish": 0.05,
                                                 "background.reanchor": 2.0, "match.track": 3.0}
    assert matcher_time_split(after, after) == dict.fromkeys(("queued", "decode", "match", "publish",
                                                              "background.reanchor", "match.track"))


def test_a_per_frame_count_is_the_mean_over_the_window() -> None:
    before = {"frames": 100, "matches": 1000, "tracking:prediction_retracked": 7}
    after = {"frames": 150, "matches": 1000 + 50 * 250, "tracking:prediction_retracked": 7 + 12}
    assert mean_per_frame(before, after) == 250.0
    assert mean_per_frame(before, after, "tracking:prediction_retracked") == 0.24
    assert mean_per_frame(after, after) is None


@pytest.mark.e2e
@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.timeout(300)
def test_bench_pipeline_runs_the_system_and_reports_every_stage(tmp_path: Path) -> None:
    objservo = shutil.which("objservo", path=str(Path(sys.executable).parent)) or "objservo"
    # No --out: the run's teaching, configs and logs go to a scratch directory, removed at the end.
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    result = subprocess.run([objservo, "bench", "pipeline", "--json", "--seconds", "6", "--warmup", "1"],
                            capture_output=True, text=True, timeout=240, env={**os.environ, "TMPDIR": str(scratch)})
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert not any(scratch.iterdir()), sorted(path.name for path in scratch.iterdir())
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["bench"] == "pipeline" and report["resolution"] == "640x480"
    rows = {row["stage"]: row for row in report["latency"]}
    assert set(rows) == {"camera", "matcher", "estimator", "controller", "motor_driver", "end_to_end"}
    # What must hold of every sample, however busy the machine: each stage saw frames, and what
    # causality orders is positive — the camera stage (the probe receives a frame after it was
    # published) and the end to end (both ends stamped by their publishers). An inner stage is the
    # difference of two arrivals at the probe: a probe starved by the machine that reads one topic
    # late makes the next stage read short, even negative, so only its order is checked there.
    assert all(row["samples"] >= 1 and row["p50_ms"] <= row["p99_ms"] for row in rows.values()), rows
    assert rows["camera"]["p50_ms"] > 0.0 and rows["end_to_end"]["p50_ms"] > 0.0, rows
    frames = report["frames"]
    assert frames["published"] >= 1
    assert all(0 <= count <= frames["published"] for count in frames.values()), frames
    assert report["frames_dropped"] == {point: frames["published"] - frames[point]
                                        for point in report["frames_dropped"]}
    cpu = report["cpu_percent_of_one_core"]
    assert set(cpu) == {"sim", "camera", "matcher", "estimator", "controller", "motor_driver"}
    split = report["matcher_frames"]
    assert set(split) == {"tracked", "topped_up", "full", "reanchored", "prediction_dropped"} and \
        all(v >= 0 for v in split.values())
    assert split["tracked"] + split["topped_up"] + split["full"] >= 1 and report["tracking"] is True
    assert report["matcher_matches_per_frame"] > 0 and report["matcher_retracked_per_frame"] >= 0
    assert report["dropped_before_estimator"] == report["frames_dropped"]["pose"]
    errors = report["estimate_error"]
    assert errors["samples"] == 0 or 0.0 <= errors["position_mm_p50"] <= errors["position_mm_p99"]
    assert all(value is not None and value > 0.0 for value in cpu.values())


def test_tracking_settings_for_a_bench_run_are_read_as_toml_and_checked_against_the_matchers_defaults() -> None:
    from components.closed_loop.commands import _tracking_overrides

    assert _tracking_overrides(["reanchor_frames=30", "forward_backward_px = 0.5", "enabled=false"]) == {
        "reanchor_frames": 30, "forward_backward_px": 0.5, "enabled": False}
    assert _tracking_overrides(["min_inlier_fraction=1"]) == {"min_inlier_fraction": 1}  # an int for a float
    for bad in (["no_such_key=1"], ["reanchor_frames=0.5"], ["reanchor_frames"], ["window_px=eleven"],
                ["enabled=1"], ["reanchor_frames=true"]):
        with pytest.raises(SystemExit):
            _tracking_overrides(bad)
