"""One valid instance of every message type, for round-trip and fuzz tests."""

from __future__ import annotations

import msgspec

from interfaces import messages as m

H = m.Header(stamp_ns=1_700_000_000_123_456_789, seq=7, source_stamp_ns=1_700_000_000_000_000_000,
             frame_id="camera")
AXIS = m.AxisReport(node_id=1, axis_state=8, axis_error=0, position_turns=12.5,
                    velocity_turns_s=-0.25, heartbeat_age_s=0.05, encoder_age_s=0.004)
POSE = m.Pose2DMsg(x=1.0, y=-2.0, yaw=0.5)


def samples() -> dict[type[msgspec.Struct], msgspec.Struct]:
    return {
        m.Image: m.Image(header=H, width=4, height=3, encoding=m.PixelEncoding.BGR8,
                         data=bytes(range(36)), exposure_ev=-1.0),
        m.CompressedImage: m.CompressedImage(header=H, format="jpeg", data=b"\xff\xd8\xff"),
        m.CameraCalibration: m.CameraCalibration(header=H, width=640, height=480, fx=600.0, fy=600.0,
                                                 cx=320.0, cy=240.0,
                                                 distortion=[0.1, -0.05, 0.001, 0.0, 0.01]),
        m.FeatureCorrespondences: m.FeatureCorrespondences(
            header=H, model_id="bed", reference_indices=[3, 9],
            pixels=[(100.0, 200.0), (310.5, 220.25)], normalized=[(-0.3, -0.05), (0.01, -0.03)],
            keypoints_detected=500),
        m.RelativePoseEstimate: m.RelativePoseEstimate(
            header=H, theta=0.1, t_x=-1.5, t_y=0.2,
            covariance=(1e-4, 0, 0, 0, 1e-3, 0, 0, 0, 1e-3), inliers=40, matches=50,
            rms_reprojection_px=0.8, method="robust+refined"),
        m.ChainedState: m.ChainedState(header=H, z0=-0.1, z1=0.2, z2=1.5),
        m.VelocityCommand: m.VelocityCommand(header=H, v=0.3, omega=-0.2),
        m.ControllerState: m.ControllerState(header=H, law="practical", mode=m.ControllerMode.IN_GAMMA,
                                             z0=0.1, z1=0.0, z2=1.0, v=0.1, omega=0.0, odometry_used=True,
                                             moved_x=0.013, moved_y=0.0, moved_yaw=0.002),
        m.WheelCommand: m.WheelCommand(header=H, left_rad_s=3.0, right_rad_s=2.5),
        m.WheelState: m.WheelState(header=H, left=AXIS, right=AXIS, left_rad_s=1.0, right_rad_s=1.0),
        m.Odometry: m.Odometry(header=H, x=1.0, y=2.0, yaw=0.3, v=0.1, omega=0.0),
        m.EmergencyStop: m.EmergencyStop(header=H, engaged=True, reason="test"),
        m.ComponentStatus: m.ComponentStatus(header=H, component="estimator", health=m.ComponentHealth.OK,
                                             counters={"received:matcher/correspondences": 10}, pid=42),
        m.GroundTruth: m.GroundTruth(header=H, robot=POSE, camera=POSE, object=POSE, goal_camera=POSE,
                                     theta=0.1, t_x=1.0, t_y=0.5, z0=-0.1, z1=0.5, z2=-1.0,
                                     object_visible=True),
    }
