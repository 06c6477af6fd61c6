"""`objservo replay-cores FILE`: a recorded run's inputs through the estimator and controller cores, offline.

The system harness (it imports two components' cores, as the simulated run
imports the simulator): from one recording alone — its exact channels and the
configs and model attached to it (`objservo sim` attaches DIR/config) — it

1. feeds every `matcher/correspondences` the estimator answered (matched by the
   camera stamp its pose carries) through `PoseEstimator.estimate`, with the
   calibrations in recorded order, and compares each result with the recorded
   `estimator/pose`: validity, status, and for a valid pose θ, t_x, t_y, the
   covariance, inliers and reprojection RMS, bit for bit;
2. runs the controller's law on the *replayed* poses in the order the recorded
   `controller/state` shows it ran (ControlLoop's rules: a reset after IDLE,
   STALE or LOST, dt from camera stamps, clamped), and compares each step's v, ω
   and mode with the recorded state, and every recorded `controller/cmd_vel`
   derived from a step with that step's command, bit for bit.

What is not replayed is what depends on the wall clock of the original
processes: which frames the latest-only subscriptions skipped and when the
controller declared a pose stale. Those decisions are read from the recording
(which correspondences got a pose, where the law was interrupted), and
everything computed from them is recomputed and compared.
"""

from __future__ import annotations

import math
import tempfile
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
from mcap.reader import make_reader

from components.controller.base import STOP, Command, Controller, ControllerInputError
from components.controller.config import ControllerConfig, build_law, check
from components.controller.loop import LoopTiming, step_law
from components.estimator.config import EstimatorConfig
from components.estimator.node import PoseEstimator
from interfaces import messages as m
from interfaces import wire
from interfaces.config import load_toml_config
from interfaces.frames import Pose2D, RelativePose
from interfaces.reference_model import load_model

HOLD_MODES = (m.ControllerMode.IDLE, m.ControllerMode.STALE, m.ControllerMode.LOST)


@dataclass
class CoreReplay:
    poses_compared: int = 0
    pose_mismatches: list[str] = field(default_factory=list)
    poses_without_input: int = 0
    steps_compared: int = 0
    step_mismatches: list[str] = field(default_factory=list)
    commands_compared: int = 0
    command_mismatches: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return not (self.pose_mismatches or self.step_mismatches or self.command_mismatches)

    def text(self) -> str:
        lines = [f"estimator: {self.poses_compared} poses replayed, {len(self.pose_mismatches)} differ"
                 + (f", {self.poses_without_input} without recorded input" if self.poses_without_input else ""),
                 f"controller: {self.steps_compared} law steps replayed, {len(self.step_mismatches)} differ; "
                 f"{self.commands_compared} velocity commands compared, {len(self.command_mismatches)} differ"]
        lines += [f"  {problem}" for problem in (self.pose_mismatches + self.step_mismatches
                                                 + self.command_mismatches)[:10]]
        return "\n".join(lines)


def recorded_messages(path: Path, topics: tuple[str, ...]) -> Iterator[tuple[str, msgspec.Struct]]:
    """The recording's exact (msgpack) messages on `topics` (a key's last two segments), in log order."""
    with open(path, "rb") as stream:
        for _schema, channel, message in make_reader(stream).iter_messages(log_time_order=True):
            topic = "/".join(channel.topic.split("/")[-2:])
            if channel.message_encoding != "msgpack" or topic not in topics:
                continue
            encoding = channel.metadata.get("zenoh_encoding", "")
            message_type = wire.message_type_for(encoding)
            if message_type is not None:
                yield topic, wire.decode(message.data, message_type, key=channel.topic, encoding=encoding)


def recorded_attachments(path: Path) -> dict[str, bytes]:
    """The recording's attachments by name (`objservo sim` attaches DIR/config)."""
    with open(path, "rb") as stream:
        return {attachment.name: attachment.data for attachment in make_reader(stream).iter_attachments()}


def _read(path: Path) -> tuple[dict[str, list[msgspec.Struct]], dict[str, bytes]]:
    by_topic: dict[str, list[msgspec.Struct]] = defaultdict(list)
    wanted = ("matcher/correspondences", "camera/calibration", "estimator/pose", "controller/state",
              "controller/cmd_vel")
    for topic, message in recorded_messages(path, wanted):
        by_topic[topic].append(message)
    return by_topic, recorded_attachments(path)


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


@dataclass(frozen=True)
class LawStep:
    """One step of the law as the recorded controller took it, replayed."""

    state: m.ControllerState  # the recorded step
    stamp: int  # the camera stamp of its pose
    command: Command
    mode: m.ControllerMode
    missing_pose: bool = False  # the recording has no valid pose for a step it shows (not replayed)


def replay_law(recorded: dict[str, list[msgspec.Struct]], law: Controller, controller_config: ControllerConfig,
               poses: dict[int, RelativePose], covariances: dict[int, tuple[float, ...]]) -> Iterator[LawStep]:
    """Step `law` on `poses` in the order the recorded `controller/state` shows the controller ran, with
    ControlLoop's rules: a reset after IDLE, STALE or LOST, dt from camera stamps, clamped; the odometry's
    motion as the recorded state says the controller used it (which driver samples had arrived is the
    wall clock's, so it is read from the recording, as the frames skipped are)."""
    timing = LoopTiming(max_pose_age_s=controller_config.max_pose_age_s, nominal_dt_s=controller_config.nominal_dt_s,
                        max_dt_s=controller_config.max_dt_s)  # as the controller's node builds it
    interrupted = True
    used_stamp: int | None = None
    for state in sorted(recorded["controller/state"], key=lambda s: s.header.seq):  # type: ignore[attr-defined]
        assert isinstance(state, m.ControllerState)
        stamp = state.header.source_stamp_ns
        rejected = state.mode is m.ControllerMode.LOST and state.detail.startswith("pose rejected by the law")
        if state.mode in HOLD_MODES and not rejected:
            interrupted = True
            continue
        pose = poses.get(stamp)
        if pose is None:
            yield LawStep(state, stamp, STOP, state.mode, missing_pose=True)
            interrupted = True
            continue
        if interrupted:
            law.reset()
            dt = timing.nominal_dt_s
        else:
            assert used_stamp is not None
            dt = min(max((stamp - used_stamp) * 1e-9, timing.min_dt_s), timing.max_dt_s)
        try:
            moved = (Pose2D(state.moved_x, state.moved_y, state.moved_yaw)
                     if state.odometry_used and not interrupted else None)
            command = step_law(law, pose, dt, covariances.get(stamp), moved)
            mode = law.mode
        except ControllerInputError:
            command, mode = STOP, m.ControllerMode.LOST
        if rejected:
            interrupted = True
        else:
            interrupted = False
            used_stamp = stamp
        yield LawStep(state, stamp, command, mode)


def law_from_attachments(attachments: dict[str, bytes],
                         edit: Callable[[ControllerConfig], ControllerConfig] = lambda config: config,
                         ) -> tuple[Controller, ControllerConfig, EstimatorConfig, Any]:
    """The recorded run's law as its controller node built it (with the taught model, for the keep-in-view
    guard), from the configs `objservo sim` attaches; `edit` may change the controller's config first.
    Also the estimator's config and the taught model."""
    needed = ("config/estimator.toml", "config/controller.toml")
    missing = [name for name in needed if name not in attachments]
    if missing:
        raise ValueError(f"attachments {missing} are missing (record with --attach DIR/config)")
    with tempfile.TemporaryDirectory() as folder:
        config_dir = Path(folder) / "config"
        config_dir.mkdir()
        for name, data in attachments.items():
            if name.startswith("config/"):
                (config_dir / name.removeprefix("config/")).write_bytes(data)
        estimator_config = load_toml_config(config_dir / "estimator.toml", EstimatorConfig)
        model = load_model(config_dir / Path(estimator_config.model).name)
        controller_config = edit(load_toml_config(config_dir / "controller.toml", ControllerConfig))
        check(controller_config)
        law = build_law(controller_config, str(config_dir / Path(controller_config.model).name)
                        if controller_config.model else "")
    return law, controller_config, estimator_config, model


def replay_cores(path: Path) -> CoreReplay:
    recorded, attachments = _read(path)
    try:
        law, controller_config, estimator_config, model = law_from_attachments(attachments)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
    result = CoreReplay()

    # --- estimator -----------------------------------------------------------------------
    estimator = PoseEstimator(model, estimator_config)
    inputs = {c.header.source_stamp_ns: c for c in recorded["matcher/correspondences"]}  # type: ignore[attr-defined]
    calibrations = list(recorded["camera/calibration"])
    if calibrations:
        estimator.set_calibration(calibrations[0])  # type: ignore[arg-type]
    # The controller is replayed from the poses it was given (the recorded ones), not from the
    # estimator's replay: each core answers for itself, and one correspondence message the
    # recording lacks costs one pose comparison, not the controller's whole replay after it.
    given: dict[int, RelativePose] = {}
    covariances: dict[int, tuple[float, ...]] = {}
    for pose in recorded["estimator/pose"]:
        assert isinstance(pose, m.RelativePoseEstimate)
        stamp = pose.header.source_stamp_ns
        if pose.valid:
            given[stamp] = RelativePose(pose.theta, pose.t_x, pose.t_y)
            covariances[stamp] = tuple(pose.covariance)  # what the controller's node passes on
        matches = inputs.get(stamp)
        if matches is None:
            result.poses_without_input += 1
            continue
        estimate, problem = estimator.estimate(matches)  # type: ignore[arg-type]
        result.poses_compared += 1
        where = f"pose of frame {stamp}"
        if (estimate is not None) != pose.valid:
            result.pose_mismatches.append(f"{where}: valid {estimate is not None}, recorded {pose.valid} "
                                          f"({problem or pose.status})")
            continue
        if estimate is None:
            if problem != pose.status:
                result.pose_mismatches.append(f"{where}: status {problem!r}, recorded {pose.status!r}")
            continue
        covariance = (tuple(float(c) for c in estimate.covariance.ravel()) if estimate.covariance is not None
                      else (0.0,) * 9)
        ours = (estimate.theta, estimate.t_x, estimate.t_y, *covariance, float(estimate.rms_reprojection_px))
        theirs = (pose.theta, pose.t_x, pose.t_y, *pose.covariance, pose.rms_reprojection_px)
        if not all(_same(float(a), float(b)) for a, b in zip(ours, theirs)) or estimate.n_inliers != pose.inliers:
            result.pose_mismatches.append(f"{where}: (θ, t_x, t_y) {ours[:3]} vs recorded {theirs[:3]}")

    # --- controller ----------------------------------------------------------------------
    commands_by_stamp: dict[int, tuple[float, float]] = {}
    for step in replay_law(recorded, law, controller_config, given, covariances):
        if step.missing_pose:
            result.step_mismatches.append(f"law step on frame {step.stamp}: no valid recorded pose for it")
            continue
        result.steps_compared += 1
        state, command, mode = step.state, step.command, step.mode
        commands_by_stamp[step.stamp] = (command.v, command.omega)
        if (command.v, command.omega, mode) != (state.v, state.omega, state.mode):
            result.step_mismatches.append(f"law step on frame {step.stamp}: ({command.v!r}, {command.omega!r}, "
                                          f"{mode.value}) vs recorded ({state.v!r}, {state.omega!r}, "
                                          f"{state.mode.value})")
    for command_message in recorded["controller/cmd_vel"]:
        assert isinstance(command_message, m.VelocityCommand)
        expected = commands_by_stamp.get(command_message.header.source_stamp_ns)
        if expected is None:
            continue
        result.commands_compared += 1
        if expected != (command_message.v, command_message.omega):
            result.command_mismatches.append(f"cmd_vel seq {command_message.header.seq}: "
                                             f"({command_message.v!r}, {command_message.omega!r}) vs replayed "
                                             f"{expected!r}")
    return result
