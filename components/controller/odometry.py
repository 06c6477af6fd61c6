"""The wheel odometry the motor driver publishes, kept for a few seconds: how the robot moved between two
camera frames, as the encoders measured it.

The pose filter predicts the relative pose from one frame to the next with the robot's motion in between.
The commands say what the robot was asked to do, a camera-to-wheel delay later that varies with load;
the encoders say what it did.  `motion_between(a, b)` is the body's displacement from stamp a to stamp b
(in the body frame at a), from the odometry samples around them: interpolated between two samples,
extrapolated with the last sample's (v, ω) for at most `max_extrapolation_s` past the newest (a frame's
pose can arrive before the encoder sample that covers its stamp), None when the samples do not cover it
(the driver is or was silent in between: the filter then predicts with the commands).  Stamps are the
camera's and the driver's header stamps [ns], one clock on a robot whose camera and driver share a host.

Two clocks otherwise (`ClockOffset`): the simulator's camera stamps are simulation time, which stands
still while its renderer catches up (the "clock slip" of sim/device.py: 0.7–39 s over a run of the
40-seed suite with two runs on two cores), while the driver stamps odometry on the host's clock; a
camera and a driver on two hosts without a common clock are the same case.  The offset between the two
is read from when their messages arrive here: the smallest (arrival − stamp) of each stream over the
last `window_s` is its clock's offset plus its quickest transport, and the difference of the two is the
offset between the clocks plus the camera pipeline's quickest latency (taken as `pipeline_latency_s`).
The clocks are one (offset 0: exact on a robot, where the difference is the pipeline's quickest latency,
6–12 ms here) until the difference strays more than 30 ms from that latency, and one again once back
within 15 ms (a fixed 20 ms limit flipped under load and dropped the odometry for frames at a time).
Apart, the estimate is used, uncertain by the spread of that latency (a few ms: a shift δ of a stretch
changes its motion by Δv·δ, the change of speed within it), once it has been seen for a second and
only while it drifts by less than 5 % (a simulator that slips all the time, or runs faster than real
time, is a clock at another rate: its stretches are not the odometry's).  Before this the controller
read the odometry at the camera's stamps up to 0.25 s of difference and dropped it beyond: 81 ms of
slip made the odometry's motion a frame late as the robot turned out of a reversal, and the filter
rejected the true pose for two frames and acted on one 48 mm and 1.3° off (suite seed 17); after a
search, with the odometry dropped, on one 186 mm off (seed 22).
"""

from __future__ import annotations

import bisect
import collections
import math
from dataclasses import dataclass

from interfaces import diff_drive
from interfaces.frames import Pose2D, wrap_angle

__all__ = ["ClockOffset", "OdometryHistory", "OdometrySample"]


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


class ClockOffset:
    """The odometry clock's offset from the camera clock, from when their messages arrive (module docstring).

    `odometry_arrived` / `pose_arrived` with each message's stamp [ns] and its arrival on one local clock
    [s]; `offset_ns()`: add it to a camera stamp for the odometry clock's stamp of the same moment; 0 while
    the clocks agree (hysteresis: apart once they differ by more than `apart_s` beyond the pipeline's
    latency, one again below `together_s`); None before both streams have been seen within `window_s`, and
    while apart if the offset has not been seen for `rate_span_s` yet or changed by more than
    `max_drift` of that span in it (two clocks at two rates: a simulation run faster than real time, or
    a replay; a slip moves the offset in steps).
    """

    def __init__(self, window_s: float = 0.5, apart_s: float = 0.03, together_s: float = 0.015,
                 pipeline_latency_s: float = 0.008, rate_span_s: float = 1.0, max_drift: float = 0.05) -> None:
        values = (window_s, apart_s, together_s, pipeline_latency_s, rate_span_s, max_drift)
        if not (all(math.isfinite(v) and v >= 0 for v in values) and window_s > 0 and rate_span_s > 0
                and 0 < together_s < apart_s):
            raise ValueError("clock offset: window_s, rate_span_s > 0, 0 < together_s < apart_s, the rest ≥ 0, finite")
        self.window_s, self.apart_s, self.together_s = window_s, apart_s, together_s
        self.pipeline_latency_s, self.rate_span_s, self.max_drift = pipeline_latency_s, rate_span_s, max_drift
        self._odometry: collections.deque[tuple[float, float]] = collections.deque()  # (arrival, arrival − stamp)
        self._poses: collections.deque[tuple[float, float]] = collections.deque()
        self._differences: collections.deque[tuple[float, float]] = collections.deque()  # (arrival, difference)
        self.apart = False

    def odometry_arrived(self, stamp_ns: int, received_s: float) -> None:
        self._add(self._odometry, stamp_ns, received_s)

    def pose_arrived(self, camera_stamp_ns: int, received_s: float) -> None:
        self._add(self._poses, camera_stamp_ns, received_s)
        difference = self._difference()
        if difference is None:
            return
        self._differences.append((received_s, difference))
        while self._differences and self._differences[0][0] < received_s - 2.0 * self.rate_span_s:
            self._differences.popleft()
        beyond = abs(difference - self.pipeline_latency_s)
        self.apart = beyond > (self.together_s if self.apart else self.apart_s)

    def _add(self, stream: collections.deque[tuple[float, float]], stamp_ns: int, received_s: float) -> None:
        lag = received_s - stamp_ns * 1e-9
        if not math.isfinite(lag):
            return
        stream.append((received_s, lag))
        while stream and stream[0][0] < received_s - self.window_s:
            stream.popleft()

    def _difference(self) -> float | None:
        """(arrival − camera stamp) − (arrival − odometry stamp), each its smallest over the window: the
        odometry clock minus the camera clock, plus the camera pipeline's quickest latency."""
        if not self._odometry or not self._poses:
            return None
        newest = max(self._odometry[-1][0], self._poses[-1][0])
        if min(self._odometry[-1][0], self._poses[-1][0]) < newest - self.window_s:
            return None  # one of them has been silent for a window
        return min(lag for _, lag in self._poses) - min(lag for _, lag in self._odometry)

    def offset_ns(self) -> int | None:
        difference = self._difference()
        if difference is None:
            return None
        if not self.apart:
            return 0
        newest_s, newest = self._differences[-1]  # apart: set by pose_arrived, which recorded a difference
        earlier_s, earlier = next((t, d) for t, d in self._differences if t >= newest_s - self.rate_span_s)
        span = newest_s - earlier_s
        if span < 0.8 * self.rate_span_s or abs(newest - earlier) > self.max_drift * span:
            return None  # not yet seen long enough to tell an offset from another rate, or another rate
        return int(round((difference - self.pipeline_latency_s) * 1e9))
