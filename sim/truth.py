"""Ground truth of a simulated frame: poses, the true relative pose and the true chained state.

For scoring only, never for control.  The relative pose is the paper's
(θ, t_x, t_y) with P = R(θ)P* + T (interfaces/frames.py, `relative_camera_pose`),
from the current camera to the goal camera, which is fixed to the object.
"""

from __future__ import annotations

from typing import NamedTuple

from interfaces.chained import ChainedState, chained_state_from_pose
from interfaces.frames import Pose2D, RelativePose, relative_camera_pose
from interfaces.messages import GroundTruth, Header, Pose2DMsg


class Truth(NamedTuple):
    robot: Pose2D
    camera: Pose2D
    object: Pose2D
    goal_camera: Pose2D
    relative: RelativePose
    chained: ChainedState
    object_visible: bool
    object_hidden: bool = False


def ground_truth(robot: Pose2D, camera_in_body: Pose2D, object_pose: Pose2D, goal_camera_in_object: Pose2D,
                 object_visible: bool, object_hidden: bool = False) -> Truth:
    camera = robot.compose(camera_in_body)
    goal_camera = object_pose.compose(goal_camera_in_object)
    relative = relative_camera_pose(camera, goal_camera)
    return Truth(robot, camera, object_pose, goal_camera, relative,
                 chained_state_from_pose(relative), object_visible, object_hidden)


def _pose_msg(pose: Pose2D) -> Pose2DMsg:
    return Pose2DMsg(x=float(pose.x), y=float(pose.y), yaw=float(pose.yaw))


def truth_message(truth: Truth, header: Header, wall_stamp_ns: int = 0) -> GroundTruth:
    """`wall_stamp_ns`: the wall clock when the frame was published, for latency (the header is sim time)."""
    return GroundTruth(
        header=header,
        wall_stamp_ns=wall_stamp_ns,
        robot=_pose_msg(truth.robot),
        camera=_pose_msg(truth.camera),
        object=_pose_msg(truth.object),
        goal_camera=_pose_msg(truth.goal_camera),
        theta=float(truth.relative.theta),
        t_x=float(truth.relative.t_x),
        t_y=float(truth.relative.t_y),
        z0=float(truth.chained.z0),
        z1=float(truth.chained.z1),
        z2=float(truth.chained.z2),
        object_visible=bool(truth.object_visible),
        object_hidden=bool(truth.object_hidden),
    )
