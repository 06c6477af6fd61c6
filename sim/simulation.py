"""The simulation core: world, robot and camera advanced in simulation time — no Zenoh, no CAN.

Time is integer nanoseconds of simulation time from the start of the run.
Physics advances in steps of `physics.step_s` (the last one shorter, to land
exactly on a frame time or on a command's arrival).  Camera frame k is taken at
t_k = round(k · 1e9 / frame_rate) ns.

Rendering is split from stepping so a process can render in another thread:
`frame_state()` captures everything a frame depends on (a small immutable
value) and `render(state)` is a pure function of that state and the static
world, so the same scenario and seed give byte-identical frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from interfaces.frames import Pose2D
from interfaces.messages import CameraCalibration, Header

from sim.renderer import CameraPose, Intrinsics, Renderer
from sim.robot import DiffDriveRobot, DriveParams
from sim.scenario import Scenario
from sim.sensor import Sensor, SensorSettings
from sim.truth import Truth, ground_truth
from sim.world import World

NS_PER_S = 1_000_000_000
# Frame indices at and above this are not run frames: their noise streams never collide with a run's.
SNAPSHOT_FRAME_INDEX = 1 << 40


@dataclass(frozen=True)
class FrameState:
    """What frame `index` depends on, captured at its time."""

    index: int
    time_ns: int
    robot: Pose2D
    v: float
    omega: float
    object_pose: Pose2D
    object_hidden: bool


@dataclass(frozen=True, eq=False)
class Frame:
    state: FrameState
    image: npt.NDArray[np.uint8]  # as delivered: H×W×3 BGR, or H×W mono
    depth_m: npt.NDArray[np.float32] | None
    object_mask: npt.NDArray[np.uint8] | None
    truth: Truth


def calibration_message(intrinsics: Intrinsics, header: Header) -> CameraCalibration:
    return CameraCalibration(header=header, width=intrinsics.width, height=intrinsics.height,
                             fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx, cy=intrinsics.cy,
                             distortion=list(intrinsics.distortion), distortion_model="plumb_bob")


class Simulation:
    """One scenario's world, robot and camera."""

    def __init__(self, scenario: Scenario, *, world: World | None = None) -> None:
        self.scenario = scenario
        self.world = world if world is not None else World.from_scenario(scenario)
        self.drive = DriveParams.from_config(scenario.robot, scenario.motor)
        self.robot = DiffDriveRobot(self.drive, scenario.robot.start.pose())
        mount = scenario.camera.mount
        self.camera_in_body = Pose2D(float(mount.forward_m), float(mount.left_m), 0.0)
        self.camera_height_m = float(mount.height_m)
        self.intrinsics = Intrinsics.from_config(scenario.camera)
        self.renderer = Renderer(self.intrinsics)
        self.sensor = Sensor(SensorSettings.from_config(scenario.camera), scenario.scenario.seed,
                             self.intrinsics.width, self.intrinsics.height)
        self.step_ns = max(1, round(scenario.physics.step_s * NS_PER_S))
        self.frame_rate_hz = float(scenario.camera.frame_rate_hz)
        self.duration_ns = round(scenario.scenario.duration_s * NS_PER_S)
        self.time_ns = 0
        self.frame_index = 0

    # --- time ----------------------------------------------------------------------

    def frame_time_ns(self, index: int) -> int:
        return round(index * NS_PER_S / self.frame_rate_hz)

    def next_frame_time_ns(self) -> int:
        return self.frame_time_ns(self.frame_index)

    @property
    def finished(self) -> bool:
        return self.time_ns >= self.duration_ns

    def advance_to(self, target_ns: int) -> None:
        """Step the physics up to simulation time target_ns (no-op if it is not ahead)."""
        while self.time_ns < target_ns:
            dt_ns = min(self.step_ns, target_ns - self.time_ns)
            self.robot.step(dt_ns / NS_PER_S)
            self.time_ns += dt_ns

    # --- frames --------------------------------------------------------------------

    def frame_state(self) -> FrameState:
        """The state of the next frame, taken now (call at its time), and move on to the one after."""
        t_s = self.time_ns / NS_PER_S
        v, omega = self.robot.twist()
        state = FrameState(self.frame_index, self.time_ns, self.robot.pose, v, omega,
                           self.world.object_pose(t_s), self.world.track.hidden_at(t_s))
        self.frame_index += 1
        return state

    def camera_pose(self, robot: Pose2D) -> CameraPose:
        return CameraPose(robot.compose(self.camera_in_body), self.camera_height_m)

    def render(self, state: FrameState, *, depth: bool = False, object_mask: bool = False,
               exposure_ev: float | None = None) -> Frame:
        """The delivered frame for `state` (pure: the same state gives the same bytes)."""
        camera = self.camera_pose(state.robot)
        result = self.renderer.render(camera, self.world.background, self.world.object_boxes,
                                      None if state.object_hidden else state.object_pose,
                                      depth=depth, object_mask=object_mask)
        image = self.sensor.expose(result.colour, state.index, yaw_rate_rad_s=state.omega,
                                   fx=self.intrinsics.fx, exposure_ev=exposure_ev)
        truth = ground_truth(state.robot, self.camera_in_body, state.object_pose,
                             self.world.goal_camera_in_object,
                             object_visible=not state.object_hidden and result.object_pixels > 0)
        return Frame(state, image, result.depth, result.object_mask, truth)

    def goal_robot_pose(self, t_s: float = 0.0) -> Pose2D:
        """The robot pose that puts the camera at the goal (object pose at t_s)."""
        return self.world.goal_camera(t_s).compose(self.camera_in_body.inverse())

    def snapshot_goal(self, *, exposure_ev: float | None = None) -> Frame:
        """The frame at the goal pose with the object where it starts: the teach image, with depth and mask."""
        robot = self.goal_robot_pose(0.0)
        state = FrameState(SNAPSHOT_FRAME_INDEX, 0, robot, 0.0, 0.0, self.world.object_pose(0.0), False)
        return self.render(state, depth=True, object_mask=True, exposure_ev=exposure_ev)
