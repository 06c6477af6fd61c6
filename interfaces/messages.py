"""Every message type the system carries, as msgspec Structs.

Conventions (see interfaces/frames.py for frames and units):
- every message starts with a `Header`: its own stamp, a per-publisher sequence
  number, and the stamp of the camera frame it derives from, so end-to-end
  latency can be traced from any message back to the image that caused it;
- stamps are integer nanoseconds; in simulation they are simulation time, on a
  robot they are the host's CLOCK_REALTIME;
- floats that must be finite are typed `Finite` (NaN and ±Inf are rejected on
  decode, and `wire.encode` refuses to send them);
- arrays are lists of fixed-length tuples, so their shape is checked on decode,
  and carry a maximum length, so an absurd size is rejected before it is used.

Adding a message: define the Struct here with `tag=True` (its class name is its
type name on the wire), give it a `header: Header` first, and add it to
`MESSAGE_TYPES` at the bottom.
"""

from __future__ import annotations

import enum
from typing import Annotated

import msgspec

# ±1e15 m, rad, m/s... is beyond any physical value this system handles, and
# the bound is what makes msgspec reject NaN and ±Inf at decode time.
FINITE_LIMIT = 1e15
Finite = Annotated[
    float,
    msgspec.Meta(ge=-FINITE_LIMIT, le=FINITE_LIMIT, description="a finite number"),
]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0, le=FINITE_LIMIT)]
Stamp = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
Count = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
Text = Annotated[str, msgspec.Meta(max_length=4096)]
Name = Annotated[str, msgspec.Meta(max_length=128)]

MAX_IMAGE_BYTES = 64 * 1024 * 1024  # a 4K RGB frame is 25 MB
MAX_IMAGE_SIDE = 16384
MAX_POINTS = 20000  # features per frame; ORB on 4K gives a few thousand

Pixel2 = tuple[Finite, Finite]
Point2List = Annotated[list[Pixel2], msgspec.Meta(max_length=MAX_POINTS)]
IndexList = Annotated[
    list[Annotated[int, msgspec.Meta(ge=0, lt=2**31)]], msgspec.Meta(max_length=MAX_POINTS)
]
Covariance3 = tuple[Finite, Finite, Finite, Finite, Finite, Finite, Finite, Finite, Finite]


class Header(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Stamps and sequence of one message.

    stamp_ns: when this message's content was produced (ns).
    seq: per-publisher counter, +1 each message; a gap means a lost message.
    source_stamp_ns: stamp of the camera frame this message derives from
        (the frame's own stamp for an image; 0 when it derives from none).
    frame_id: the frame its geometric content is expressed in ("camera", "body",
        "world", "odom"), or "" when it has none.
    """

    stamp_ns: Stamp
    seq: Count = 0
    source_stamp_ns: Stamp = 0
    frame_id: Name = ""


class _Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag=True):
    """Base of every message: tagged with its class name so a decoder can check the type."""


# --- camera -------------------------------------------------------------------------


class PixelEncoding(enum.StrEnum):
    MONO8 = "mono8"
    BGR8 = "bgr8"
    RGB8 = "rgb8"


_CHANNELS = {PixelEncoding.MONO8: 1, PixelEncoding.BGR8: 3, PixelEncoding.RGB8: 3}


class Image(_Message, frozen=True):
    """A raw image, row-major, `step` bytes per row (as sensor_msgs/Image)."""

    header: Header
    width: Annotated[int, msgspec.Meta(ge=1, le=MAX_IMAGE_SIDE)]
    height: Annotated[int, msgspec.Meta(ge=1, le=MAX_IMAGE_SIDE)]
    encoding: PixelEncoding
    data: Annotated[bytes, msgspec.Meta(max_length=MAX_IMAGE_BYTES)]
    exposure_ev: Finite = 0.0

    @property
    def channels(self) -> int:
        return _CHANNELS[self.encoding]

    @property
    def step(self) -> int:
        return self.width * self.channels

    def __post_init__(self) -> None:
        expected = self.step * self.height
        if len(self.data) != expected:
            raise ValueError(
                f"image data has {len(self.data)} bytes, {self.width}x{self.height} "
                f"{self.encoding.value} needs {expected}"
            )


class CompressedImage(_Message, frozen=True):
    header: Header
    format: Annotated[str, msgspec.Meta(pattern="^(jpeg|png)$")]
    data: Annotated[bytes, msgspec.Meta(min_length=1, max_length=MAX_IMAGE_BYTES)]


class CameraCalibration(_Message, frozen=True):
    """Pinhole intrinsics and OpenCV distortion, in pixels (as sensor_msgs/CameraInfo).

    In the paper's camera frame: u = fx·Y/X + cx, v = fy·Z/X + cy (frames.py).
    distortion: OpenCV order (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, τx, τy]]]]),
    0, 4, 5, 8, 12 or 14 coefficients.
    """

    header: Header
    width: Annotated[int, msgspec.Meta(ge=1, le=MAX_IMAGE_SIDE)]
    height: Annotated[int, msgspec.Meta(ge=1, le=MAX_IMAGE_SIDE)]
    fx: Annotated[float, msgspec.Meta(gt=0.0, le=FINITE_LIMIT)]
    fy: Annotated[float, msgspec.Meta(gt=0.0, le=FINITE_LIMIT)]
    cx: Finite
    cy: Finite
    distortion: Annotated[list[Finite], msgspec.Meta(max_length=14)] = []
    distortion_model: Name = "plumb_bob"

    def __post_init__(self) -> None:
        if len(self.distortion) not in (0, 4, 5, 8, 12, 14):
            raise ValueError(
                f"distortion has {len(self.distortion)} coefficients; OpenCV takes 0, 4, 5, 8, 12 or 14"
            )


# --- perception ---------------------------------------------------------------------


class FeatureCorrespondences(_Message, frozen=True):
    """Matches between the current frame and the reference model.

    reference_indices[k] is the index of the matched point in the reference model
    `model_id`; pixels[k] is where it was seen in the current frame (u, v) and
    normalized[k] = (x, y) = (Y/X, Z/X) the undistorted normalised coordinates.
    lost: fewer matches survived than the matcher needs; the lists may be empty.
    """

    header: Header
    model_id: Name
    reference_indices: IndexList
    pixels: Point2List
    normalized: Point2List
    keypoints_detected: Count = 0
    lost: bool = False

    def __post_init__(self) -> None:
        n = len(self.reference_indices)
        if len(self.pixels) != n or len(self.normalized) != n:
            raise ValueError(
                f"reference_indices, pixels and normalized must have one length; got "
                f"{n}, {len(self.pixels)}, {len(self.normalized)}"
            )


class RelativePoseEstimate(_Message, frozen=True):
    """The paper's (θ, t_x, t_y), P = R(θ)P* + T (frames.py), with its uncertainty.

    covariance: 3×3 row-major over (θ [rad], t_x [m], t_y [m]).
    valid: False when no pose could be estimated this frame (then the numbers
    are the last ones and must not be used for control); `status` says why.
    """

    header: Header
    theta: Finite
    t_x: Finite
    t_y: Finite
    covariance: Covariance3
    inliers: Count
    matches: Count
    rms_reprojection_px: NonNegative
    method: Name
    valid: bool = True
    status: Text = ""


class ChainedState(_Message, frozen=True):
    """The chained-form error state (z0, z1, z2) of the paper's eq. (state)."""

    header: Header
    z0: Finite
    z1: Finite
    z2: Finite


# --- control and actuation ----------------------------------------------------------


class VelocityCommand(_Message, frozen=True):
    """Body-frame command: v [m/s] forward, omega [rad/s] counter-clockwise (turns left)."""

    header: Header
    v: Finite
    omega: Finite


class ControllerMode(enum.StrEnum):
    APPROACHING = "approaching"
    IN_GAMMA = "in_gamma"
    FINAL_ROTATION = "final_rotation"
    BACKING_OFF = "backing_off"  # reversing for room, the object kept in view
    PARKED = "parked"
    LOST = "lost"
    STALE = "stale"
    IDLE = "idle"
    ACQUIRING = "acquiring"  # poses arrive; not yet enough consistent ones to act on (standing still)
    SEARCHING = "searching"  # the object was lost: turning towards where it was, then backing off
    FAILED = "failed"  # the search ended without finding the object: stopped, ControllerState.detail says why


class ControllerState(_Message, frozen=True):
    header: Header
    law: Name
    mode: ControllerMode
    z0: Finite
    z1: Finite
    z2: Finite
    v: Finite
    omega: Finite
    detail: Text = ""
    # The body's motion since the previous pose the law was given, as the wheel odometry measured it
    # (x forward, y left [m], yaw [rad]), when the law's filter predicted with it (odometry_used).
    odometry_used: bool = False
    moved_x: Finite = 0.0
    moved_y: Finite = 0.0
    moved_yaw: Finite = 0.0


class WheelCommand(_Message, frozen=True):
    """Wheel angular velocities [rad/s] at the wheel (after gearing), robot convention:
    positive drives the robot forward on both sides."""

    header: Header
    left_rad_s: Finite
    right_rad_s: Finite


class AxisReport(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One motor controller axis as last heard on the bus."""

    node_id: Annotated[int, msgspec.Meta(ge=0, le=63)]
    axis_state: Annotated[int, msgspec.Meta(ge=0, lt=2**32)]
    axis_error: Annotated[int, msgspec.Meta(ge=0, lt=2**32)]
    position_turns: Finite
    velocity_turns_s: Finite
    heartbeat_age_s: NonNegative
    encoder_age_s: NonNegative


class WheelState(_Message, frozen=True):
    header: Header
    left: AxisReport
    right: AxisReport
    left_rad_s: Finite
    right_rad_s: Finite


class Odometry(_Message, frozen=True):
    """Wheel odometry: body pose in the odom frame, and body-frame velocities."""

    header: Header
    x: Finite
    y: Finite
    yaw: Finite
    v: Finite
    omega: Finite


class EmergencyStop(_Message, frozen=True):
    """engaged=True latches an e-stop; only engaged=False with reset=True releases it."""

    header: Header
    engaged: bool
    reset: bool = False
    reason: Text = ""


# --- health -------------------------------------------------------------------------


class ComponentHealth(enum.StrEnum):
    STARTING = "starting"
    OK = "ok"
    DEGRADED = "degraded"
    ERROR = "error"
    STOPPING = "stopping"


class ComponentStatus(_Message, frozen=True):
    """Periodic heartbeat of a component, with its counters (messages in/out, rejected...)."""

    header: Header
    component: Name
    health: ComponentHealth
    detail: Text = ""
    counters: Annotated[dict[Name, Count], msgspec.Meta(max_length=256)] = {}
    pid: Count = 0
    # True once the component's expensive start-up is done (interfaces/keys.py, "ready").
    ready: bool = False


# --- simulation ---------------------------------------------------------------------


class Pose2DMsg(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A planar pose in the world frame (frames.Pose2D on the wire)."""

    x: Finite
    y: Finite
    yaw: Finite


class GroundTruth(_Message, frozen=True):
    """The simulator's truth, every frame: for scoring, never for control."""

    header: Header
    robot: Pose2DMsg
    camera: Pose2DMsg
    object: Pose2DMsg
    goal_camera: Pose2DMsg
    theta: Finite
    t_x: Finite
    t_y: Finite
    z0: Finite
    z1: Finite
    z2: Finite
    object_visible: bool
    # Host clock (ns) when this frame was published: maps simulation-time stamps
    # back to wall time, so latency can be measured under a speed-up factor.
    wall_stamp_ns: Stamp = 0
    # The scenario hides the object in this frame (an occlusion, or taken away); object_visible is
    # also False when it is merely outside the camera's view.
    object_hidden: bool = False


MESSAGE_TYPES: tuple[type[msgspec.Struct], ...] = (
    Image,
    CompressedImage,
    CameraCalibration,
    FeatureCorrespondences,
    RelativePoseEstimate,
    ChainedState,
    VelocityCommand,
    ControllerState,
    WheelCommand,
    WheelState,
    Odometry,
    EmergencyStop,
    ComponentStatus,
    GroundTruth,
)
