"""The controller's process: poses in, velocity commands and the controller's state out.

A thin shell around loop.ControlLoop: Zenoh delivers RelativePoseEstimate on
the estimator's key; a tick at `tick_rate_hz` asks the loop what to command and
publishes VelocityCommand (express, high priority) and ControllerState. The
command's header carries the camera stamp of the pose it derives from.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

from components.controller.config import (
    ControllerConfig,
    build_law,
    check,
    object_in_goal,
    resolve_model,
    search_parameters,
    view_model_for,
)
from components.controller.loop import ControlLoop, LoopTiming, PoseSample
from interfaces.chained import chained_state_from_pose
from interfaces.config import ConfigError, load_toml_config
from interfaces.frames import Pose2D, RelativePose
from interfaces.keys import CONTROLLER_ACTED_POSE, CONTROLLER_CMD_VEL, CONTROLLER_STATE, DRIVER_ODOMETRY, ESTIMATOR_POSE
from interfaces.messages import (
    ComponentHealth,
    ControllerMode,
    ControllerState,
    Odometry,
    RelativePoseEstimate,
    VelocityCommand,
)
from interfaces.node import Node
from interfaces.session import ZenohSettings


def run_controller(config_path: Path, settings: ZenohSettings) -> int:
    config = load_toml_config(config_path, ControllerConfig)
    try:
        check(config)
        model_path = resolve_model(config.model, str(config_path))
        law = build_law(config, model_path)
        search = search_parameters(config)
        object_centre = object_in_goal(config.model, str(config_path))
        view = view_model_for(model_path)
    except (ValueError, OSError) as error:
        raise ConfigError(f"{config_path}: {error}") from None
    loop = ControlLoop(law, LoopTiming(max_pose_age_s=config.max_pose_age_s, nominal_dt_s=config.nominal_dt_s,
                                       max_dt_s=config.max_dt_s), search=search, object_in_goal=object_centre,
                       view=view)
    lock = threading.Lock()
    pose_arrived = threading.Event()
    last_pose = RelativePose(0.0, 0.0, 0.0)

    with Node("controller", config.robot_id, settings, status_period_s=config.status_period_s) as node:
        commands = node.publisher(CONTROLLER_CMD_VEL)
        states = node.publisher(CONTROLLER_STATE)
        acted = node.publisher(CONTROLLER_ACTED_POSE)

        def on_odometry(odometry: Odometry) -> None:
            with lock:
                loop.on_odometry(Pose2D(odometry.x, odometry.y, odometry.yaw), time.monotonic(),
                                 odometry.header.stamp_ns, odometry.v, odometry.omega)

        def on_pose(estimate: RelativePoseEstimate) -> None:
            nonlocal last_pose
            pose = RelativePose(estimate.theta, estimate.t_x, estimate.t_y)
            with lock:
                if estimate.valid:
                    last_pose = pose
                loop.on_pose(PoseSample(pose, estimate.valid, estimate.header.source_stamp_ns,
                                        time.monotonic(), estimate.status, tuple(estimate.covariance)))
            pose_arrived.set()  # decide now, not at the next tick: a tick's wait is pure latency

        def on_upstream_gone(component: str) -> None:
            with lock:
                loop.on_upstream_gone(component)
            node.log.warning("the %s has ended: stopping until its poses come back", component)
            pose_arrived.set()  # stop now, not at the next tick

        node.subscribe(ESTIMATOR_POSE, on_pose)
        node.on_component_gone(("camera", "matcher", "estimator"), on_upstream_gone)
        node.subscribe(DRIVER_ODOMETRY, on_odometry)
        node.mark_ready(f"law {law.name}")
        period = 1.0 / config.tick_rate_hz
        next_tick = time.monotonic()
        previous_mode: ControllerMode | None = None
        while not node.stop_requested:
            pose_arrived.clear()  # before the tick: a pose arriving during it wakes the next one
            with lock:
                decision = loop.tick(time.monotonic())
                pose = last_pose
            commands.publish(VelocityCommand(
                header=commands.header(source_stamp_ns=decision.camera_stamp_ns, frame_id="body"),
                v=decision.command.v, omega=decision.command.omega))
            if decision.new and decision.acted_on is not None:
                covariance = getattr(getattr(law, "pose_filter", None), "covariance", None)
                acted.publish(RelativePoseEstimate(
                    header=acted.header(source_stamp_ns=decision.camera_stamp_ns, frame_id="camera"),
                    theta=decision.acted_on.theta, t_x=decision.acted_on.t_x, t_y=decision.acted_on.t_y,
                    covariance=tuple(float(v) for v in covariance.ravel()) if covariance is not None else (0.0,) * 9,  # type: ignore[arg-type]
                    inliers=0, matches=0, rms_reprojection_px=0.0, method=law.name))
            if decision.new or decision.mode != previous_mode:
                if decision.acted_on is not None:
                    pose = decision.acted_on
                z = chained_state_from_pose(pose)
                moved = decision.moved or Pose2D(0.0, 0.0, 0.0)  # recorded for replay-cores (0 when not used)
                states.publish(ControllerState(
                    header=states.header(source_stamp_ns=decision.camera_stamp_ns), law=law.name,
                    mode=decision.mode, z0=z.z0, z1=z.z1, z2=z.z2, v=decision.command.v,
                    omega=decision.command.omega, detail=decision.detail,
                    odometry_used=decision.moved is not None, moved_x=moved.x, moved_y=moved.y, moved_yaw=moved.yaw))
                if decision.mode != previous_mode:
                    node.log.info("mode %s %s", decision.mode.value, decision.detail)
                    if decision.mode is ControllerMode.FAILED:
                        node.set_health(ComponentHealth.DEGRADED, decision.detail)
                    elif previous_mode is ControllerMode.FAILED:
                        node.set_health(ComponentHealth.OK, f"law {law.name}")
                previous_mode = decision.mode
            node.count(f"mode:{decision.mode.value}")
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -period:  # fell behind (a pause): do not burst to catch up
                next_tick = time.monotonic() + period
                delay = period
            if delay < 0.0:
                continue
            # The next tick, or a new pose, whichever comes first; the tick keeps staleness and
            # the command stream going when poses stop.
            if pose_arrived.wait(delay):
                next_tick = time.monotonic()
        commands.publish(VelocityCommand(header=commands.header(frame_id="body"), v=0.0, omega=0.0))
    return 0
