"""The rendering side of a simulation: the textured world, the camera and its sensor.

`Simulation.render(state)` is a pure function of a `FrameState` (sim/physics.py)
and the static world, so the same scenario and seed give byte-identical frames,
and a process can render in one thread while another advances the physics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from interfaces.frames import Pose2D
from interfaces.messages import CameraCalibration, Header
from sim.physics import NS_PER_S, FrameState, ObjectTrack, Physics
from sim.renderer import CameraPose, Intrinsics, Renderer
from sim.scenario import Scenario
from sim.sensor import Sensor, SensorSettings
from sim.truth import Truth, ground_truth
from sim.world import Box, World

# Frame indices at and above this are not run frames: their noise streams never collide with a run's.
SNAPSHOT_FRAME_INDEX = 1 << 40


@dataclass(frozen=True, eq=False)
class Frame:
    state: FrameState
    image: npt.NDArray[np.uint8]  # as delivered: H×W×3 BGR, or H×W mono
    depth_m: npt.NDArray[np.float32] | None  # X along the optical axis [m]
    object_mask: npt.NDArray[np.uint8] | None  # 255 on the object
    truth: Truth


def calibration_message(intrinsics: Intrinsics, header: Header) -> CameraCalibration:
    return CameraCalibration(header=header, width=intrinsics.width, height=intrinsics.height,
                             fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx, cy=intrinsics.cy,
                             distortion=list(intrinsics.distortion), distortion_model="plumb_bob")


@dataclass(frozen=True, eq=False)
class OtherObject:
    """An object in the same world that is another robot's: its boxes and where it is when."""

    boxes: tuple[Box, ...]
    track: ObjectTrack

    def placed_at(self, time_ns: int) -> tuple[tuple[Box, ...], Pose2D] | None:
        """(boxes, pose) at that simulation time; None while it is hidden (it is not there)."""
        t_s = time_ns / NS_PER_S
        return None if self.track.hidden_at(t_s) else (self.boxes, self.track.pose_at(t_s))


class Simulation:
    """One scenario: its physics (`.physics`) and everything needed to render its frames; in a world
    shared with other robots (sim/shared_world.py), their objects too (`others`: drawn, never scored)."""

    def __init__(self, scenario: Scenario, *, world: World | None = None,
                 others: tuple[OtherObject, ...] = ()) -> None:
        self.scenario = scenario
        self.physics = Physics(scenario)
        self.world = world if world is not None else World.from_scenario(scenario)
        self.others = others
        self.intrinsics = Intrinsics.from_config(scenario.camera)
        self.renderer = Renderer(self.intrinsics)
        self.sensor = Sensor(SensorSettings.from_config(scenario.camera), scenario.scenario.seed,
                             self.intrinsics.width, self.intrinsics.height)

    def camera_pose(self, robot: Pose2D) -> CameraPose:
        return CameraPose(robot.compose(self.physics.camera_in_body), self.physics.camera_height_m)

    def render(self, state: FrameState, *, depth: bool = False, object_mask: bool = False,
               exposure_ev: float | None = None) -> Frame:
        """The delivered frame for `state` (pure: the same state gives the same bytes)."""
        camera = self.camera_pose(state.robot)
        others = [placed for other in self.others if (placed := other.placed_at(state.time_ns)) is not None]
        result = self.renderer.render(camera, self.world.background, self.world.object_boxes,
                                      None if state.object_hidden else state.object_pose,
                                      depth=depth, object_mask=object_mask, others=others)
        image = self.sensor.expose(result.colour, state.index, yaw_rate_rad_s=state.omega,
                                   fx=self.intrinsics.fx, exposure_ev=exposure_ev)
        truth = ground_truth(state.robot, self.physics.camera_in_body, state.object_pose,
                             self.physics.goal_camera_in_object,
                             object_visible=not state.object_hidden and result.object_pixels > 0,
                             object_hidden=state.object_hidden)
        return Frame(state, image, result.depth, result.object_mask, truth)

    def snapshot_goal(self, *, exposure_ev: float | None = None, back_m: float = 0.0,
                      robot: Pose2D | None = None) -> Frame:
        """The frame at the goal pose with the object where it starts: the teach image, with depth and mask.

        back_m > 0: the robot backed straight away from the goal by that distance (the second view of
        two-view teaching, components/matcher/teach/two_view.py); robot: render from this pose instead
        (where a robot that backed under its own driver really stopped, `objservo sim-teach-back`).
        A second view's frame index differs, so its noise does too.
        """
        physics = self.physics
        second_view = back_m != 0.0 or robot is not None
        if robot is None:
            robot = physics.goal_robot_pose(0.0).compose(Pose2D(-back_m, 0.0, 0.0))
        index = SNAPSHOT_FRAME_INDEX + (1 if second_view else 0)
        state = FrameState(index, 0, robot, 0.0, 0.0, physics.object_pose(0.0), False)
        return self.render(state, depth=True, object_mask=True, exposure_ev=exposure_ev)
