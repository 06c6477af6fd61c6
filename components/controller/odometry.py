"""The wheel odometry the motor driver publishes, kept for a few seconds: how the robot moved between two
camera frames, as the encoders measured it.

The pose filter predicts the relative pose from one frame to the next with the robot's motion in between.
The commands say what the robot was asked to do, a camera-to-wheel delay later that varies with load;
the encoders say what it did.  `motion_between(a, b)` is the body's displacement from stamp a to stamp b
(in the body frame at a), from the odometry samples around them: interpolated between two samples,
extrapolated with the last sample's (v, ω) for at most `max_extrapolation_s` past the newest (a frame's
pose can arrive before the encoder sample that covers its stamp), None when the samples do not cover it
(the driver is or was silent in between, or its clock is not the camera's: the filter then predicts with the
commands).  Stamps are the camera's and the driver's header stamps [ns], one clock on a robot (the
host's) and in the simulator (its epoch plus simulation time, which runs at wall speed).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from interfaces import diff_drive
from interfaces.frames import Pose2D, wrap_angle

__all__ = ["OdometryHistory", "OdometrySample"]


@dataclass(frozen=True)
class OdometrySample:
    stamp_ns: int
    pose: Pose2D  # in the driver's odom frame; only differences are used
    v: float  # [m/s]
    omega: float  # [rad/s]


class OdometryHistory:
    def __init__(self, keep_s: float = 5.0, max_gap_s: float = 0.1, max_extrapolation_s: float = 0.05,
                 max_silence_s: float = 1.0) -> None:
        if not (keep_s > 0 and max_gap_s > 0 and max_extrapolation_s >= 0 and max_silence_s >= max_gap_s):
            raise ValueError("odometry history: keep_s, max_gap_s > 0, max_extrapolation_s ≥ 0, "
                             "max_silence_s ≥ max_gap_s")
        self.keep_ns = int(keep_s * 1e9)
        self.max_gap_ns = int(max_gap_s * 1e9)  # interpolating a pose across a longer gap: not known
        # Between the two stamps a silence this long is taken for a driver that restarted (its odom frame
        # reset): a process start and a CAN bring-up take seconds.  A shorter one is a stall of the
        # publication: the driver's odom pose is cumulative, so the difference of the two is still the motion
        # (the suite's seed 36 fell back to the commands after a 0.8 s stall and acted on a pose 138 mm off
        # at a reversal).
        self.max_silence_ns = int(max_silence_s * 1e9)
        self.max_extrapolation_ns = int(max_extrapolation_s * 1e9)
        self._stamps: list[int] = []
        self._samples: list[OdometrySample] = []

    def add(self, sample: OdometrySample) -> None:
        """A sample from the driver; out of order or non-finite ones are ignored."""
        if not all(math.isfinite(v) for v in (*sample.pose, sample.v, sample.omega)):
            return
        if self._stamps and sample.stamp_ns <= self._stamps[-1]:
            return
        self._stamps.append(sample.stamp_ns)
        self._samples.append(sample)
        cut = bisect.bisect_left(self._stamps, sample.stamp_ns - self.keep_ns)
        if cut > 0:
            del self._stamps[:cut], self._samples[:cut]

    @property
    def newest_ns(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    def clear(self) -> None:
        self._stamps.clear()
        self._samples.clear()

    def pose_at(self, stamp_ns: int) -> Pose2D | None:
        """The odom-frame pose at `stamp_ns`, or None if the samples do not cover it."""
        if not self._stamps or stamp_ns < self._stamps[0]:
            return None
        index = bisect.bisect_right(self._stamps, stamp_ns)
        if index == len(self._stamps):  # after the newest sample: extrapolate a little
            last = self._samples[-1]
            ahead = stamp_ns - last.stamp_ns
            if ahead > self.max_extrapolation_ns:
                return None
            return last.pose.compose(diff_drive.arc_increment(last.v * ahead * 1e-9, last.omega * ahead * 1e-9))
        before, after = self._samples[index - 1], self._samples[index]
        span = after.stamp_ns - before.stamp_ns
        if span > self.max_gap_ns:
            return None  # the driver was silent here: no measurement of this stretch
        f = (stamp_ns - before.stamp_ns) / span
        a, b = before.pose, after.pose
        return Pose2D(a.x + f * (b.x - a.x), a.y + f * (b.y - a.y), wrap_angle(a.yaw + f * wrap_angle(b.yaw - a.yaw)))

    def motion_between(self, start_ns: int, end_ns: int) -> Pose2D | None:
        """The body's displacement from start_ns to end_ns, in its frame at start_ns (x forward, y left)."""
        if end_ns < start_ns:
            return None
        start, end = self.pose_at(start_ns), self.pose_at(end_ns)
        if start is None or end is None:
            return None
        # A silence inside the stretch may be a driver that restarted with its odom frame reset: the
        # difference of the two poses would then be no motion at all.
        first = bisect.bisect_right(self._stamps, start_ns)
        last = bisect.bisect_left(self._stamps, end_ns)
        inside = self._stamps[max(first - 1, 0):last + 1]
        if any(b - a > self.max_silence_ns for a, b in zip(inside, inside[1:])):
            return None
        return end.relative_to(start)
