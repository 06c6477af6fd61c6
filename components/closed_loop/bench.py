"""`objservo bench pipeline`: per-stage and end-to-end latency of the running system, CPU per component.

The whole simulated system runs as in `objservo sim` (every component its own
process, the same launch file, the same CAN transport choice), without the
scorer; a probe subscribes to every stage's topic and traces each camera frame
through it by its stamp (header.source_stamp_ns):

    frame published (GroundTruth.wall_stamp_ns, the simulator's wall clock)
      → camera/image arrives at the probe
      → matcher/correspondences arrives
      → estimator/pose arrives
      → controller/cmd_vel arrives
      → its Set_Input_Vel pair on the bus (WheelCommand.header.stamp_ns, the driver's wall clock)

A stage's latency is the difference between consecutive points for the same
frame; each arrival includes the one Zenoh hop to the probe (≈ 0.3 ms here),
which cancels between stages but for the last.  On a machine so busy that the
probe itself is starved, it may read a topic late and the next stage then reads
short, even negative: the camera stage and the end to end cannot (causality
orders them), the inner stages can.  End to end is frame
publication → CAN send, the figure `objservo sim` reports as latency_ms.
CPU is each process's user + system time over the window, in % of one core.
Frames dropped: frames rendered in the window that never reached a stage.
The estimate error: each valid pose in the window against the ground truth of its
frame (position and heading, p50/p99, as `objservo sim` scores them).
The matcher's split: how many of its frames in the window were tracked, topped up
or matched in full (its status counters `mode:*`, components/matcher/tracking.py).
`--frame-rate HZ` runs the scenario with its camera at that rate (a copy of the
scenario file in the run folder); `--no-tracking` matches every frame in full.

`PipelineTrace` is the pure part (fed messages, returns the figures).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from interfaces import wire
from interfaces.messages import Image

STAGES = ("camera", "matcher", "estimator", "controller", "motor_driver")
# Each stage's point in a frame's trace; the first point is the frame's publication.
POINTS = ("published", "image", "correspondences", "pose", "command", "can_send")
PIPELINE_PROCESSES = ("sim", "camera", "matcher", "estimator", "controller", "motor_driver")


def percentile_ms(samples_ns: list[int], q: float) -> float | None:
    return None if not samples_ns else float(np.percentile(np.asarray(samples_ns, dtype=float), q)) * 1e-6


@dataclass
class PipelineTrace:
    """Times [ns, wall clock] at which each frame reached each point, keyed by the frame's stamp.

    Only frames published while `recording` is set are traced; later points of
    a traced frame are taken whenever they come (the first one for each point).
    """

    recording: bool = False
    points: dict[int, dict[str, int]] = field(default_factory=dict)
    valid_poses: set[int] = field(default_factory=set)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def frame_published(self, frame_stamp_ns: int, wall_ns: int) -> None:
        if not self.recording or wall_ns <= 0:
            return
        with self._lock:
            self.points.setdefault(frame_stamp_ns, {"published": wall_ns})

    def reached(self, point: str, frame_stamp_ns: int, wall_ns: int, *, valid: bool = True) -> None:
        if point not in POINTS[1:]:
            raise ValueError(f"unknown point {point!r}; one of {POINTS[1:]}")
        with self._lock:
            trace = self.points.get(frame_stamp_ns)
            if trace is None:
                return
            trace.setdefault(point, wall_ns)
            if point == "pose" and valid:
                self.valid_poses.add(frame_stamp_ns)

    def stage_samples(self) -> dict[str, list[int]]:
        """Per stage (and "end_to_end"), the latencies [ns] of the frames that went through it."""
        with self._lock:
            traces = [dict(trace) for trace in self.points.values()]
        samples: dict[str, list[int]] = {stage: [] for stage in STAGES}
        samples["end_to_end"] = []
        for trace in traces:
            for stage, start, end in zip(STAGES, POINTS[:-1], POINTS[1:]):
                if start in trace and end in trace:
                    samples[stage].append(trace[end] - trace[start])
            if "can_send" in trace:
                samples["end_to_end"].append(trace["can_send"] - trace["published"])
        return samples

    def counts(self) -> dict[str, int]:
        """How many traced frames reached each point (and poses marked valid)."""
        with self._lock:
            traces = list(self.points.values())
            valid = len(self.valid_poses)
        counts = {point: sum(1 for trace in traces if point in trace) for point in POINTS}
        counts["valid_pose"] = valid
        return counts

    def summary(self) -> dict[str, object]:
        samples = self.stage_samples()
        counts = self.counts()
        published = counts["published"]
        rows = [{"stage": stage, "samples": len(values), "p50_ms": percentile_ms(values, 50),
                 "p99_ms": percentile_ms(values, 99)} for stage, values in samples.items()]
        return {
            "latency": rows,
            "frames": counts,
            "frames_dropped": {point: published - counts[point] for point in POINTS[1:]},
        }


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process so far [s] (/proc/PID/stat), None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_percent(before: dict[str, float | None], after: dict[str, float | None], wall_s: float) -> dict[str, float | None]:
    return {name: (None if before.get(name) is None or after.get(name) is None
                   else round(100.0 * (after[name] - before[name]) / wall_s, 1))  # type: ignore[operator]
            for name in after}


@dataclass(frozen=True)
class BenchOptions:
    scenario: str = "start_far"
    seconds: float = 20.0
    warmup_s: float = 3.0
    out: Path | None = None
    as_json: bool = False
    markdown: bool = False  # the README's table and summary instead of the plain table
    verbose: bool = False
    frame_rate_hz: float | None = None  # None: the scenario's
    tracking: bool = True  # False: the matcher matches every frame in full
    tracking_overrides: dict[str, object] = field(default_factory=dict)  # the matcher's [tracking] keys


def toml_document(tables: dict[str, object]) -> str:
    """A TOML document of nested tables, every table inline (enough for a scenario's tables)."""

    def value(item: object) -> str:
        if isinstance(item, bool):
            return "true" if item else "false"
        if isinstance(item, (int, float)):
            return repr(item)
        if isinstance(item, str):
            return json.dumps(item)  # a TOML basic string: the same escapes
        if isinstance(item, (list, tuple)):
            return "[" + ", ".join(value(v) for v in item) + "]"
        if isinstance(item, dict):
            return "{ " + ", ".join(f"{json.dumps(str(k))} = {value(v)}" for k, v in item.items()) + " }"
        raise TypeError(f"cannot write {type(item).__name__} to TOML")

    return "".join(f"{json.dumps(str(key))} = {value(item)}\n" for key, item in tables.items())


def scenario_at_frame_rate(scenario: str, frame_rate_hz: float, folder: Path) -> Path:
    """A copy of the scenario file with its camera at `frame_rate_hz`, written in `folder`."""
    import tomllib

    from sim.scenario import load_scenario, resolve_scenario_path

    source = resolve_scenario_path(scenario)
    tables = tomllib.loads(source.read_text())
    camera = dict(tables.get("camera", {}))
    camera["frame_rate_hz"] = float(frame_rate_hz)
    tables["camera"] = camera
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{source.stem}_{frame_rate_hz:g}hz.toml"
    path.write_text(toml_document(tables))
    load_scenario(path)  # a bad rate is named now, not by the simulator's process
    return path


class _Probe:
    """The probe node: feeds a PipelineTrace from the topics of every stage.

    Images are read for their header only (a 900 KB frame decoded in full by a
    probe that cannot keep up would queue up in Zenoh and measure the probe).
    """

    def __init__(self, robot_id: str, trace: PipelineTrace) -> None:
        from components.closed_loop.scoring import RunScore
        from interfaces import keys
        from interfaces.node import Node

        self.trace = trace
        self.first_valid_pose = threading.Event()
        # The estimates in the window against the truth of their frames, scored as `objservo sim` does.
        self.score = RunScore()
        self._score_lock = threading.Lock()
        self.node = Node("bench_probe", robot_id, install_signal_handlers=False)
        self.node.subscribe(keys.SIM_GROUND_TRUTH, self._on_truth)
        def on_image(sample) -> None:  # noqa: ANN001 - zenoh.Sample
            arrived = time.time_ns()
            try:
                header = wire.decode_header(sample.payload.to_bytes(), Image)
            except wire.DecodeError:
                return
            trace.reached("image", header.source_stamp_ns, arrived)

        self._image_subscriber = self.node.session.declare_subscriber(keys.CAMERA_IMAGE.key(robot_id), on_image)
        self.node.subscribe(keys.MATCHER_CORRESPONDENCES, self._arrival("correspondences"))
        self.node.subscribe(keys.ESTIMATOR_POSE, self._on_pose)
        self.node.subscribe(keys.CONTROLLER_CMD_VEL, self._arrival("command"))
        self.node.subscribe(keys.DRIVER_WHEEL_COMMAND,
                            lambda m: trace.reached("can_send", m.header.source_stamp_ns, m.header.stamp_ns))
        self.matcher_counters: dict[str, int] = {}
        self.node.subscribe(keys.status_topic("matcher"), self._on_matcher_status)

    def _on_matcher_status(self, message) -> None:  # noqa: ANN001 - ComponentStatus
        self.matcher_counters = dict(message.counters)

    def _arrival(self, point: str):  # noqa: ANN202 - a Zenoh callback
        def on_message(message) -> None:  # noqa: ANN001 - any stamped message
            self.trace.reached(point, message.header.source_stamp_ns, time.time_ns())
        return on_message

    def _on_truth(self, message) -> None:  # noqa: ANN001 - GroundTruth
        self.trace.frame_published(message.header.stamp_ns, message.wall_stamp_ns)
        with self._score_lock:
            self.score.add_truth(message)

    def _on_pose(self, message) -> None:  # noqa: ANN001 - RelativePoseEstimate
        self.trace.reached("pose", message.header.source_stamp_ns, time.time_ns(), valid=message.valid)
        if self.trace.recording:
            with self._score_lock:
                self.score.add_pose(message)
        if message.valid:
            self.first_valid_pose.set()

    def close(self) -> None:
        self._image_subscriber.undeclare()
        self.node.close()


def _measure(options: BenchOptions, supervisor, trace: PipelineTrace, probe: _Probe,  # noqa: ANN001
             result: dict[str, object]) -> None:
    """The probe thread: wait for the pipeline to run, record the window, stop the launch."""
    try:
        if not probe.first_valid_pose.wait(timeout=120.0):
            result["error"] = "no valid pose within 120 s: the pipeline did not come up"
            return
        time.sleep(options.warmup_s)
        pids = supervisor.pids()
        missing = [name for name in PIPELINE_PROCESSES if name not in pids]
        if missing:
            result["error"] = f"processes not running: {', '.join(missing)}"
            return
        before = {name: cpu_seconds(pid) for name, pid in pids.items()}
        modes_before = probe.matcher_counters
        load_before = os.getloadavg()[0]
        start = time.monotonic()
        trace.recording = True
        time.sleep(options.seconds)
        trace.recording = False
        wall = time.monotonic() - start
        after = {name: cpu_seconds(pid) for name, pid in pids.items()}
        modes_after = probe.matcher_counters
        time.sleep(1.0)  # let the last traced frames reach the driver
        result.update(trace.summary())
        dropped = result["frames_dropped"]
        result["dropped_before_estimator"] = dropped["pose"]  # type: ignore[index]
        result["cpu_percent_of_one_core"] = cpu_percent(before, after, wall)
        result["matcher_frames"] = matcher_split(modes_before, modes_after)
        result["matcher_time_ms_per_frame"] = matcher_time_split(modes_before, modes_after)
        result["matcher_matches_per_frame"] = mean_per_frame(modes_before, modes_after)
        result["matcher_retracked_per_frame"] = mean_per_frame(modes_before, modes_after,
                                                                  "tracking:prediction_retracked")
        with probe._score_lock:  # noqa: SLF001 - the probe's own lock
            errors = probe.score.estimate_error_summary()
        result["estimate_error"] = errors  # with the worst five poses, for diagnosis
        result["window_s"] = round(wall, 2)
        result["load_average_1min"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    except Exception as error:  # noqa: BLE001 - reported, and the launch is stopped either way
        result["error"] = f"probe failed: {error!r}"
    finally:
        supervisor.request_stop()


def matcher_split(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    """The matcher's frames in the window by how they were matched (its status counters mode:*), the
    re-anchorings merged meanwhile (full matching in the background, `reanchored`), and the tracked frames whose
    motion prediction was dropped for the whole pyramid (`tracking:prediction_dropped`, tracking.py)."""
    split = {mode: after.get(f"mode:{mode}", 0) - before.get(f"mode:{mode}", 0)
             for mode in ("tracked", "topped_up", "full")}
    for name, counter in (("reanchored", "reanchored"), ("prediction_dropped", "tracking:prediction_dropped")):
        split[name] = after.get(counter, 0) - before.get(counter, 0)
    return split


MATCHER_STEPS = ("queued", "decode", "match", "publish")


def matcher_time_split(before: dict[str, int], after: dict[str, int]) -> dict[str, float | None]:
    """Where the matcher's time went, mean ms a frame over the window (its status counters time_us:*):
    waiting for its thread after Zenoh handed the image over, decoding it, matching, publishing, and after
    the frame was out the tracker's checks and merge (between.*, not in the frame's latency), and the CPU of
    the re-anchorings' full matching in their thread (background.*)."""
    frames = after.get("frames", 0) - before.get("frames", 0)
    # The matching's own steps (its timings: track, describe, top_up, verify; full matching's detect, ...).
    substeps = sorted(key.removeprefix("time_us:") for key in after
                      if key.startswith(("time_us:match.", "time_us:between.", "time_us:background.")))
    return {step: (None if frames <= 0 else
                   round((after.get(f"time_us:{step}", 0) - before.get(f"time_us:{step}", 0)) / frames / 1000, 2))
            for step in (*MATCHER_STEPS, *substeps)}


def mean_per_frame(before: dict[str, int], after: dict[str, int], counter: str = "matches") -> float | None:
    """The matcher's mean of a per-frame count over the window: its correspondences (status counter `matches`),
    or another counter of things in its frames (the tracks followed again without the motion prediction,
    `tracking:prediction_retracked`)."""
    frames = after.get("frames", 0) - before.get("frames", 0)
    return None if frames <= 0 else round((after.get(counter, 0) - before.get(counter, 0)) / frames, 2)


def run_bench(options: BenchOptions, argv: list[str]) -> int:
    from components.closed_loop.run import (
        SIM_LAUNCH,
        SimRunOptions,
        choose_transport,
        prepare_run,
        reexec_in_namespace,
    )
    from components.launcher.spec import load_launch
    from components.launcher.supervisor import Supervisor
    from sim.scenario import load_scenario

    transport = choose_transport("auto")
    if transport == "udp_multicast-netns":
        # Its notice goes to stderr: stdout is for the figures (one JSON object with --json).
        with contextlib.redirect_stdout(sys.stderr):
            return reexec_in_namespace(argv)
    if options.out is None:
        # Its teaching, configs and logs are scratch unless asked for (--out): each run left 0.3 MB in /tmp.
        with tempfile.TemporaryDirectory(prefix="objservo-bench-pipeline-") as scratch:
            return run_bench(dataclasses.replace(options, out=Path(scratch)), argv)
    out = options.out
    scenario_name = options.scenario
    if options.frame_rate_hz is not None:
        scenario_name = str(scenario_at_frame_rate(options.scenario, options.frame_rate_hz, out / "scenario"))
    scenario = load_scenario(scenario_name)
    run_options = SimRunOptions(scenario=scenario_name, out=out)
    with contextlib.redirect_stdout(sys.stderr):  # stdout is for the figures (one JSON object with --json)
        prepared = prepare_run(run_options, transport)
    tracking = {**options.tracking_overrides, **({} if options.tracking else {"enabled": False})}
    if tracking:
        with (out / "config" / "matcher.toml").open("a") as config:
            config.write("\n[tracking]\n" + toml_document(tracking))
    spec = load_launch(SIM_LAUNCH, prepared.variables)
    spec = dataclasses.replace(spec, processes=tuple(p for p in spec.processes if p.name in PIPELINE_PROCESSES))

    log_lines: list[str] = []

    def printer(line: str) -> None:
        log_lines.append(line)
        if options.verbose:
            print(line, flush=True)

    supervisor = Supervisor(spec, printer=printer)
    trace = PipelineTrace()
    probe = _Probe(prepared.variables["robot"], trace)
    result: dict[str, object] = {
        "bench": "pipeline",
        "scenario": scenario.scenario.name,
        "resolution": f"{scenario.camera.width}x{scenario.camera.height}",
        "frame_rate_hz": scenario.camera.frame_rate_hz,
        "tracking": options.tracking,
        "tracking_overrides": options.tracking_overrides,
        "can_transport": prepared.transport_label,
        "setup": "every component its own process (deploy/launch/sim.toml) on this host; Zenoh peers on "
                 "127.0.0.1; a probe process subscribes to every stage",
        "cpus": os.cpu_count(),
    }
    measurer = threading.Thread(target=_measure, args=(options, supervisor, trace, probe, result), daemon=True)
    measurer.start()
    try:
        supervisor.run()
    finally:
        measurer.join(timeout=10.0)
        probe.close()
    if "error" in result:
        print(f"objservo bench pipeline: {result['error']}", file=sys.stderr)
        print("\n".join(log_lines[-40:]), file=sys.stderr)
        return 1
    if options.as_json:
        print(json.dumps(result))
    elif options.markdown:
        print(format_markdown(result))
    else:
        print(format_table(result))
    return 0


def _ms(value: object) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.1f}"


STAGE_LABELS = {"camera": "camera", "matcher": "matcher", "estimator": "estimator", "controller": "controller",
                "motor_driver": "motor driver", "end_to_end": "end to end"}


def _tracking_label(result: dict[str, object]) -> str:
    """'on', 'off', or 'on, reanchor_frames = 30' for a run with --tracking settings."""
    overrides = result.get("tracking_overrides") or {}
    label = "on" if result.get("tracking", True) else "off"
    return ", ".join([label, *(f"{key} = {value}" for key, value in overrides.items())])  # type: ignore[union-attr]


def format_markdown(result: dict[str, object]) -> str:
    """The README's pipeline table and the sentence under it, from one run's result."""
    lines = ["| stage | p50 ms | p99 ms | frames |", "|---|---|---|---|"]
    for row in result["latency"]:  # type: ignore[union-attr]
        lines.append(f"| {STAGE_LABELS.get(row['stage'], row['stage'])} | {_ms(row['p50_ms'])} | "
                     f"{_ms(row['p99_ms'])} | {row['samples']} |")
    frames = result["frames"]
    cpu = ", ".join(f"{k} {v:g} %" for k, v in result["cpu_percent_of_one_core"].items()  # type: ignore[union-attr]
                    if v is not None)
    split = result.get("matcher_frames") or {}
    errors = result.get("estimate_error") or {}
    load = result.get("load_average_1min")
    text = (f"{result['resolution']} at {result['frame_rate_hz']:g} frames/s, {result['window_s']} s of "
            f"`{result['scenario']}`, {result['cpus']} CPUs (load average {load[0]:g}–{load[1]:g}), "  # type: ignore[index]
            f"CAN {result['can_transport']}, tracking {_tracking_label(result)}. "
            f"CPU, % of one core: {cpu}. Of {frames['published']} frames published, "  # type: ignore[index]
            f"{frames['pose']} reached the estimator and {frames['can_send']} the bus "  # type: ignore[index]
            f"({result.get('dropped_before_estimator')} dropped before the estimator). Matcher frames: "
            f"{split.get('tracked', 0)} tracked, {split.get('topped_up', 0)} topped up, "
            f"{split.get('full', 0)} matched in full; {split.get('reanchored', 0)} re-anchorings merged; "
            f"{split.get('prediction_dropped', 0)} tracked without the motion prediction.")
    steps = result.get("matcher_time_ms_per_frame") or {}
    if all(steps.get(step) is not None for step in MATCHER_STEPS):
        text += (" In the matcher, mean ms a frame: " +
                 ", ".join(f"{step} {steps[step]:.2f}" for step in MATCHER_STEPS) + " (of which " +
                 ", ".join(f"{step.removeprefix('match.')} {value:.2f}" for step, value in steps.items()
                           if step.startswith("match.") and value) + ")")
        between = {step.removeprefix("between."): value for step, value in steps.items()
                   if step.startswith("between.") and value is not None}
        text += ("; after the frame was published, " + ", ".join(f"{step} {value:.2f}" for step, value in
                                                                 between.items()) if between else "")
        background = {step.removeprefix("background."): value for step, value in steps.items()
                      if step.startswith("background.") and value is not None}
        text += ("; in the re-anchoring thread (its CPU), " + ", ".join(
            f"{step} {value:.2f}" for step, value in background.items()) if background else "")
        matches = result.get("matcher_matches_per_frame")
        text += f"; {matches:g} matches a frame" if matches is not None else ""
        retracked = result.get("matcher_retracked_per_frame")
        text += (f", {retracked:g} of them followed again with the whole pyramid (the motion prediction's "
                 "correction too large)." if retracked is not None else ".")
    if errors.get("samples"):
        text += (f" Estimate error against ground truth: position p50 {errors['position_mm_p50']:.2f} mm, "
                 f"p99 {errors['position_mm_p99']:.2f} mm; heading p50 {errors['heading_deg_p50']:.3f}°, "
                 f"p99 {errors['heading_deg_p99']:.3f}°.")
    return "\n".join(lines) + "\n\n" + text


def format_table(result: dict[str, object]) -> str:
    lines = [f"pipeline at {result['resolution']}, {result['frame_rate_hz']:g} frames/s, scenario "
             f"{result['scenario']}, CAN {result['can_transport']}, {result['window_s']} s window, "
             f"{result['cpus']} CPUs",
             f"{'stage':<14}{'p50 ms':>9}{'p99 ms':>9}{'frames':>8}"]
    for row in result["latency"]:  # type: ignore[union-attr]
        lines.append(f"{row['stage']:<14}{_ms(row['p50_ms']):>9}{_ms(row['p99_ms']):>9}{row['samples']:>8}")
    frames = result["frames"]
    dropped = result["frames_dropped"]
    lines.append("frames: " + ", ".join(f"{k} {v}" for k, v in frames.items()))  # type: ignore[union-attr]
    lines.append("dropped before: " + ", ".join(f"{k} {v}" for k, v in dropped.items()))  # type: ignore[union-attr]
    cpu = result["cpu_percent_of_one_core"]
    lines.append("CPU, % of one core: " + ", ".join(f"{k} {v}" for k, v in cpu.items()))  # type: ignore[union-attr]
    split = result.get("matcher_frames", {})
    lines.append("matcher frames: " + ", ".join(f"{k} {v}" for k, v in split.items())  # type: ignore[union-attr]
                 + f" (tracking {_tracking_label(result)})")
    steps = result.get("matcher_time_ms_per_frame") or {}
    lines.append("matcher, mean ms a frame: " + ", ".join(f"{k} {v}" for k, v in steps.items()))  # type: ignore[union-attr]
    errors = result.get("estimate_error") or {}
    if errors.get("samples"):
        lines.append(f"estimate error against ground truth ({errors['samples']} poses): position p50 "  # type: ignore[index]
                     f"{errors['position_mm_p50']:.2f} mm, p99 {errors['position_mm_p99']:.2f} mm; heading p50 "
                     f"{errors['heading_deg_p50']:.3f}°, p99 {errors['heading_deg_p99']:.3f}°")
    lines.append(f"load average (1 min) at start and end of the window: {result.get('load_average_1min')}")
    return "\n".join(lines)
