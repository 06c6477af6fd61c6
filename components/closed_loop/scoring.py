"""Scoring a simulated parking run from the simulator's ground truth (never from the estimate).

Pure: the scorer node feeds it messages, tests feed it synthetic ones.

- position error: distance between the camera and the goal camera, |(t_x, t_y)|
  of the true relative pose; heading error: |θ|; both at the last frame;
- time to park: the first simulation time after which both errors stay within
  the tolerance until the end (None: never), measured from the scenario's start,
  or from the last time the object moved for a re-convergence;
- path length: the robot's travelled distance from ground-truth positions;
- frames: ground-truth frames seen; frames with the object matched: poses the
  estimator marked valid;
- latency: from the camera frame's publication (wall clock, GroundTruth.wall_stamp_ns)
  to the motor driver's CAN send of a command derived from it
  (WheelCommand.header.stamp_ns, wall clock), matched by the camera stamp;
- estimate error: each valid pose against the true relative pose of its own
  frame (matched by the camera stamp): how good the estimator is in the loop;
- acted-on error: the same for the pose the controller's law acted on (controller/acted_pose,
  its filtered estimate), so a filter that smooths or rejects is judged against the truth;
  also over the frames within `near_goal_m` of the goal, where it decides the parking;
- modes: every change of the controller's published mode (controller/state), how many of
  them fall outside the object's events (moving or out of view, and `event_settle_s` after),
  how many searches began, and the reason of a failure (the controller's FAILED detail, or
  the mode it ended in);
- object in view: the fraction of frames in which the object was drawn (not hidden, on screen); the time
  it was out of the camera's view without being hidden, in all and in the stretches without a search (the
  approach lost it, where a law that keeps it in view by construction has 0);
- stop after loss: for each window in which the object was hidden, how long
  after the loss no wheel moved faster than `stopped_speed` (|v| + |ω|·r, r the
  half track; simulation time), and the speed it braked from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from interfaces.frames import Pose2D
from interfaces.messages import ControllerMode, ControllerState, GroundTruth, RelativePoseEstimate, WheelCommand
from interfaces.reference_time import MotionLimits, turn_drive_turn


@dataclass(frozen=True)
class Tolerance:
    position_m: float = 0.01
    heading_deg: float = 0.5


@dataclass
class TrajectorySample:
    t_s: float
    x: float
    y: float
    yaw: float
    object_x: float
    object_y: float
    object_yaw: float
    goal_x: float
    goal_y: float
    goal_yaw: float
    position_error_m: float
    heading_error_deg: float
    visible: bool
    camera_x: float = 0.0  # the robot's camera, as the goal camera is one (world frame)
    camera_y: float = 0.0
    camera_yaw: float = 0.0
    hidden: bool = False  # the scenario hides the object (not merely out of the camera's view)


def _object_moved(previous: TrajectorySample, sample: TrajectorySample) -> bool:
    return (abs(sample.object_x - previous.object_x) + abs(sample.object_y - previous.object_y)
            + abs(sample.object_yaw - previous.object_yaw)) > 1e-9


@dataclass
class RunScore:
    """Accumulates one run. `t_s` is simulation time since the first ground-truth frame."""

    tolerance: Tolerance = field(default_factory=Tolerance)
    stopped_speed_m_s: float = 0.01
    # "Stopped": no wheel faster than stopped_speed, the wheels this far from the centre
    # (the simulated robot's half track): |v| + |ω|·r below it.
    wheel_offset_m: float = 0.2
    samples: list[TrajectorySample] = field(default_factory=list)
    valid_poses: int = 0
    poses: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    _t0_ns: int | None = None
    # The recent frames by stamp: what a later pose or wheel command derived from them is scored against.
    _recent_frames: dict[int, GroundTruth] = field(default_factory=dict)
    _latency_seen: set[int] = field(default_factory=set)
    estimate_errors: list[tuple[float, float]] = field(default_factory=list)  # (position [m], heading [rad])
    worst_estimates: list[dict[str, float]] = field(default_factory=list)  # the largest few, for diagnosis
    acted_errors: list[tuple[float, float]] = field(default_factory=list)  # (position [m], heading [rad])
    mode_log: list[tuple[float, str, str]] = field(default_factory=list)  # (t_s, mode, detail) at each change
    event_settle_s: float = 10.0
    worst_acted: list[dict[str, float]] = field(default_factory=list)
    acted_errors_near: list[tuple[float, float]] = field(default_factory=list)  # within near_goal_m of the goal
    near_goal_m: float = 0.5
    # The object standing: no move in the last still_after_s (a filter that follows a push lags it by design,
    # pose_filter.py: the acted-on pose of a moving bed is late, not wrong).
    acted_errors_still: list[tuple[float, float]] = field(default_factory=list)
    still_after_s: float = 1.0
    _object_moved_ns: int | None = None

    def add_truth(self, truth: GroundTruth) -> None:
        stamp = truth.header.stamp_ns
        if self._t0_ns is None:
            self._t0_ns = stamp
        self._recent_frames[stamp] = truth
        if len(self._recent_frames) > 4096:  # a pose or a command derives from a recent frame
            for old in sorted(self._recent_frames)[:1024]:
                del self._recent_frames[old]
        sample = TrajectorySample(
            t_s=(stamp - self._t0_ns) * 1e-9, x=truth.robot.x, y=truth.robot.y, yaw=truth.robot.yaw,
            object_x=truth.object.x, object_y=truth.object.y, object_yaw=truth.object.yaw,
            goal_x=truth.goal_camera.x, goal_y=truth.goal_camera.y, goal_yaw=truth.goal_camera.yaw,
            position_error_m=math.hypot(truth.t_x, truth.t_y),
            heading_error_deg=abs(math.degrees(truth.theta)), visible=truth.object_visible,
            camera_x=truth.camera.x, camera_y=truth.camera.y, camera_yaw=truth.camera.yaw,
            hidden=truth.object_hidden)
        if self.samples and _object_moved(self.samples[-1], sample):
            self._object_moved_ns = stamp
        self.samples.append(sample)

    def add_pose(self, pose: RelativePoseEstimate) -> None:
        self.poses += 1
        self.valid_poses += int(pose.valid)
        truth = self._recent_frames.get(pose.header.source_stamp_ns)
        if pose.valid and truth is not None:
            position, heading = (math.hypot(pose.t_x - truth.t_x, pose.t_y - truth.t_y),
                                 abs(math.remainder(pose.theta - truth.theta, math.tau)))
            self.estimate_errors.append((position, heading))
            self._note_if_worst(pose, position, heading, math.hypot(truth.t_x, truth.t_y))

    def add_acted_pose(self, pose: RelativePoseEstimate) -> None:
        truth = self._recent_frames.get(pose.header.source_stamp_ns)
        if truth is not None:
            position = math.hypot(pose.t_x - truth.t_x, pose.t_y - truth.t_y)
            heading = abs(math.remainder(pose.theta - truth.theta, math.tau))
            self.acted_errors.append((position, heading))
            if math.hypot(truth.t_x, truth.t_y) <= self.near_goal_m:
                self.acted_errors_near.append((position, heading))
            stamp = pose.header.source_stamp_ns
            if self._object_moved_ns is None or stamp - self._object_moved_ns > self.still_after_s * 1e9:
                self.acted_errors_still.append((position, heading))
            if len(self.worst_acted) < 5 or position > self.worst_acted[-1]["position_mm"] * 1e-3:
                t_s = 0.0 if self._t0_ns is None else (pose.header.source_stamp_ns - self._t0_ns) * 1e-9
                self.worst_acted.append({"t_s": round(t_s, 3), "position_mm": position * 1e3,
                                         "heading_deg": math.degrees(heading),
                                         "distance_to_goal_m": math.hypot(truth.t_x, truth.t_y)})
                self.worst_acted.sort(key=lambda worst: -worst["position_mm"])
                del self.worst_acted[5:]

    def add_controller_state(self, state: ControllerState) -> None:
        if not self.mode_log or self.mode_log[-1][1] != state.mode.value:
            self.mode_log.append((self.sim_time_s, state.mode.value, state.detail))

    def mode_changes(self) -> int:
        return max(0, len(self.mode_log) - 1)

    def searches(self) -> int:
        return sum(1 for (_, a, _), (_, b, _) in zip(self.mode_log, self.mode_log[1:])
                   if b == ControllerMode.SEARCHING.value and a != ControllerMode.SEARCHING.value)

    def event_windows(self) -> list[tuple[float, float]]:
        """Times when the object moved or was out of view, each extended by event_settle_s."""
        windows: list[tuple[float, float]] = []
        for previous, sample in zip(self.samples, self.samples[1:]):
            if _object_moved(previous, sample) or not sample.visible:
                end = sample.t_s + self.event_settle_s
                if windows and previous.t_s <= windows[-1][1]:
                    windows[-1] = (windows[-1][0], end)
                else:
                    windows.append((previous.t_s, end))
        return windows

    def mode_changes_outside_events(self) -> int:
        """Chatter: changes outside the object's events (event_windows) into a mode already visited since
        the last event.  An undisturbed approach visits each of acquiring, approaching, in_gamma,
        final_rotation, parked once, which counts 0; in_gamma → final_rotation → in_gamma counts 1."""
        windows = self.event_windows()
        visited: set[str] = set()
        count = 0
        for t_s, mode, _ in self.mode_log:
            if any(a <= t_s <= b for a, b in windows):
                visited = {mode}
                continue
            count += int(mode in visited)
            visited.add(mode)
        return count

    def object_in_view_fraction(self) -> float | None:
        return sum(s.visible for s in self.samples) / len(self.samples) if self.samples else None

    def out_of_view_episodes(self) -> list[dict[str, float | bool]]:
        """Every stretch of frames in which the object was not drawn (hidden by the scenario or out of the
        camera's view): its start and end [s], how long of it the object was out of view without being
        hidden (the law's doing, or a push's), and whether the controller searched during it."""
        episodes: list[dict[str, float | bool]] = []
        start: int | None = None
        for index, sample in enumerate([*self.samples, None]):
            if sample is not None and not sample.visible:
                if start is None:
                    start = index
                continue
            if start is None:
                continue
            stretch = self.samples[start:index]
            end_s = sample.t_s if sample is not None else stretch[-1].t_s
            times = [s.t_s for s in stretch] + [end_s]
            out_s = sum(b - a for a, b, s in zip(times, times[1:], stretch) if not s.hidden)
            episodes.append({"start_s": stretch[0].t_s, "end_s": end_s, "out_of_view_s": out_s,
                             "searched": self._searched_between(stretch[0].t_s, end_s)})
            start = None
        return episodes

    def _searched_between(self, start_s: float, end_s: float) -> bool:
        """Was the controller searching at any time in [start_s, end_s]?"""
        searching = ControllerMode.SEARCHING.value
        before = [mode for t_s, mode, _ in self.mode_log if t_s <= start_s]
        return (bool(before) and before[-1] == searching) or any(
            mode == searching and start_s <= t_s <= end_s for t_s, mode, _ in self.mode_log)

    def out_of_view_s(self, *, unsearched_only: bool = False) -> float:
        """Time the object was out of the camera's view without being hidden [s]; `unsearched_only`: in
        stretches in which the controller did not search (the object lost by the approach itself)."""
        return sum((float(e["out_of_view_s"]) for e in self.out_of_view_episodes()
                    if not (unsearched_only and e["searched"])), 0.0)

    def stop_after_failed_s(self) -> float | None:
        """From the controller's first FAILED to the first frame after which no wheel moves faster than
        stopped_speed (None: it never failed, or never stopped)."""
        failed_at = next((t for t, mode, _ in self.mode_log if mode == ControllerMode.FAILED.value), None)
        if failed_at is None:
            return None
        for a, b in zip(self.samples, self.samples[1:]):
            if a.t_s < failed_at:
                continue
            speed, turn = self._rates(a, b)
            if speed + turn * self.wheel_offset_m < self.stopped_speed_m_s:
                return max(0.0, a.t_s - failed_at)
        return None

    def failed_for_s(self) -> float:
        """How long the controller has been in FAILED (0 when it is not)."""
        if not self.mode_log or self.mode_log[-1][1] != ControllerMode.FAILED.value:
            return 0.0
        return self.sim_time_s - self.mode_log[-1][0]

    def at_rest_for_s(self, since_s: float = 0.0) -> float:
        """How long the robot has been at rest, up to now, counted from `since_s` at the earliest (0 when it
        moves now)."""
        rest_at = self.time_to_rest_s()
        return 0.0 if rest_at is None else max(0.0, self.sim_time_s - max(rest_at, since_s))

    def docked_for_s(self, since_s: float = 0.0) -> float:
        """How long the controller has said PARKED with the robot at rest throughout, up to now, counted from
        `since_s` at the earliest (0 when either is not so now): a law that stops short of the tolerance by
        design (Park–Kuipers, at 5 cm) is done then, though never parked within it."""
        if not self.mode_log or self.mode_log[-1][1] != ControllerMode.PARKED.value:
            return 0.0
        return self.at_rest_for_s(since_s=max(since_s, self.mode_log[-1][0]))

    def failure_reason(self) -> str | None:
        if self.time_to_park_s() is not None:
            return None
        if not self.mode_log:
            return "the controller published no state"
        _, mode, detail = self.mode_log[-1]
        failed = [(m, d) for _, m, d in self.mode_log if m == ControllerMode.FAILED.value]
        if failed and ControllerMode.PARKED.value not in [m for _, m, _ in self.mode_log[
                max(i for i, entry in enumerate(self.mode_log) if entry[1] == ControllerMode.FAILED.value):]]:
            mode, detail = failed[-1]  # what it ended on, even if the estimator went quiet afterwards
        last = self.samples[-1] if self.samples else None
        where = "" if last is None else (f"; {1e3 * last.position_error_m:.0f} mm / "
                                         f"{last.heading_error_deg:.2f}° from the goal")
        return f"controller {mode}" + (f": {detail}" if detail else "") + where

    @staticmethod
    def _error_summary(errors: list[tuple[float, float]]) -> dict[str, float | int | None]:
        if not errors:
            return {"samples": 0, "position_mm_p99": None, "position_mm_max": None,
                    "heading_deg_p99": None, "heading_deg_max": None}
        array = np.array(errors)
        position_mm, heading_deg = array[:, 0] * 1e3, np.degrees(array[:, 1])
        return {"samples": int(array.shape[0]),
                "position_mm_p50": float(np.percentile(position_mm, 50)),
                "position_mm_p99": float(np.percentile(position_mm, 99)),
                "position_mm_max": float(position_mm.max()),
                "heading_deg_p50": float(np.percentile(heading_deg, 50)),
                "heading_deg_p99": float(np.percentile(heading_deg, 99)),
                "heading_deg_max": float(heading_deg.max())}

    def _note_if_worst(self, pose: RelativePoseEstimate, position: float, heading: float, distance: float) -> None:
        if len(self.worst_estimates) >= 5 and position <= self.worst_estimates[-1]["position_mm"] * 1e-3:
            return
        t_s = 0.0 if self._t0_ns is None else (pose.header.source_stamp_ns - self._t0_ns) * 1e-9
        self.worst_estimates.append({"t_s": round(t_s, 3), "position_mm": position * 1e3,
                                     "heading_deg": math.degrees(heading), "distance_to_goal_m": distance,
                                     "inliers": pose.inliers, "matches": pose.matches,
                                     "rms_reprojection_px": pose.rms_reprojection_px,
                                     # the estimator's own 1σ: does its covariance know?
                                     "sigma_theta_deg": math.degrees(math.sqrt(max(pose.covariance[0], 0.0))),
                                     "sigma_xy_mm": 1e3 * math.sqrt(max(pose.covariance[4] + pose.covariance[8], 0.0))})
        self.worst_estimates.sort(key=lambda worst: -worst["position_mm"])
        del self.worst_estimates[5:]

    def estimate_error_summary(self) -> dict[str, float | int | None]:
        """p50 / p99 / max of the valid poses' errors against the truth of their frames [mm, °]."""
        if not self.estimate_errors:
            return {"samples": 0, "position_mm_p50": None, "position_mm_p99": None, "position_mm_max": None,
                    "heading_deg_p50": None, "heading_deg_p99": None, "heading_deg_max": None}
        errors = np.array(self.estimate_errors)
        position_mm, heading_deg = errors[:, 0] * 1e3, np.degrees(errors[:, 1])
        return {"samples": int(errors.shape[0]),
                "position_mm_p50": float(np.percentile(position_mm, 50)),
                "position_mm_p99": float(np.percentile(position_mm, 99)),
                "position_mm_max": float(position_mm.max()),
                "heading_deg_p50": float(np.percentile(heading_deg, 50)),
                "heading_deg_p99": float(np.percentile(heading_deg, 99)),
                "heading_deg_max": float(heading_deg.max()),
                "worst": self.worst_estimates}

    def add_wheel_command(self, command: WheelCommand) -> None:
        """The first CAN send derived from each camera frame gives that frame's latency."""
        source = command.header.source_stamp_ns
        if source == 0 or source in self._latency_seen:
            return
        frame = self._recent_frames.get(source)
        if frame is None or not frame.wall_stamp_ns:
            return
        self._latency_seen.add(source)
        self.latencies_ms.append((command.header.stamp_ns - frame.wall_stamp_ns) * 1e-6)

    @property
    def sim_time_s(self) -> float:
        return self.samples[-1].t_s if self.samples else 0.0

    def within_tolerance(self, sample: TrajectorySample) -> bool:
        return (sample.position_error_m <= self.tolerance.position_m
                and sample.heading_error_deg <= self.tolerance.heading_deg)

    def last_object_motion_s(self) -> float:
        """Simulation time when the object last moved (0 if it never did)."""
        last = 0.0
        for previous, sample in zip(self.samples, self.samples[1:]):
            if _object_moved(previous, sample):
                last = sample.t_s
        return last

    def time_to_park_s(self) -> float | None:
        """First time after which the error stays in tolerance to the end (after the object's last move)."""
        if not self.samples or not self.within_tolerance(self.samples[-1]):
            return None
        since = self.last_object_motion_s()
        parked_at = self.samples[-1].t_s
        for sample in reversed(self.samples):
            if sample.t_s < since or not self.within_tolerance(sample):
                break
            parked_at = sample.t_s
        return parked_at

    def reference_time_s(self) -> float | None:
        """The turn–drive–turn floor (interfaces/reference_time.py, the timed law's limits) from
        where the camera was when the object last moved (or at the start) to where the goal ended."""
        if not self.samples:
            return None
        return self._floor_from(self.last_object_motion_s())

    def _floor_from(self, since: float) -> float:
        """Turn–drive–turn from where the camera was at `since` to where the goal ended."""
        start = next(sample for sample in self.samples if sample.t_s >= since)
        goal = self.samples[-1]
        return turn_drive_turn(Pose2D(start.camera_x, start.camera_y, start.camera_yaw),
                               Pose2D(goal.goal_x, goal.goal_y, goal.goal_yaw), MotionLimits()).total_s

    def last_event_s(self) -> float:
        """The later of the object's last move and the end of its last hiding (0 if neither): from then on
        the robot could know where the goal is, as the turn–drive–turn floor assumes."""
        last = self.last_object_motion_s()
        for previous, sample in zip(self.samples, self.samples[1:]):
            if previous.hidden and not sample.hidden:
                last = max(last, sample.t_s)
        return last

    def park_time_ratio_after_event(self) -> float | None:
        """(time to park − last_event_s) / the floor from where the camera was then (None: not parked).  A
        robot that stayed parked through the object's last hiding is timed from the object's last move, as
        park_time_ratio (the hiding cost it nothing)."""
        parked = self.time_to_park_s()
        if parked is None or not self.samples:
            return None
        since = self.last_event_s()
        if parked < since:
            return self.park_time_ratio()
        floor = self._floor_from(since)
        if floor <= 0.0:
            return None
        return (parked - since) / floor

    def park_time_ratio(self) -> float | None:
        """(time to park − when the object last moved) / reference_time_s: 1 is the floor."""
        parked, reference = self.time_to_park_s(), self.reference_time_s()
        if parked is None or not reference:
            return None
        return (parked - self.last_object_motion_s()) / reference

    def parked_for_s(self) -> float:
        """How long the error has been within tolerance, up to now."""
        parked = self.time_to_park_s()
        return 0.0 if parked is None else self.sim_time_s - parked

    def path_length_m(self) -> float:
        if len(self.samples) < 2:
            return 0.0
        xy = np.array([(s.x, s.y) for s in self.samples])
        return float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))

    def _losses(self) -> list[int]:
        """Indices of the samples at which the object disappeared (visible before, hidden now)."""
        return [i for i in range(1, len(self.samples)) if self.samples[i - 1].visible and not self.samples[i].visible]

    @staticmethod
    def _rates(a: TrajectorySample, b: TrajectorySample) -> tuple[float, float]:
        """(speed [m/s], turn rate [rad/s]) between two samples (inf when no time passed)."""
        dt = b.t_s - a.t_s
        if dt <= 0:
            return math.inf, math.inf
        return math.hypot(b.x - a.x, b.y - a.y) / dt, abs(math.remainder(b.yaw - a.yaw, math.tau)) / dt

    def time_to_rest_s(self) -> float | None:
        """When the robot came to rest for good (no wheel faster than stopped_speed to the end), counted from
        the start and not before the object's last move; None if it still moves at the end.  For a law that
        stops short of the tolerance by design (Park–Kuipers, at 5 cm) this is its docking time."""
        if len(self.samples) < 2:
            return None
        since = self.last_object_motion_s()
        rest_at = None
        for a, b in zip(reversed(self.samples[:-1]), reversed(self.samples[1:])):
            speed, turn = self._rates(a, b)
            if speed + turn * self.wheel_offset_m >= self.stopped_speed_m_s:
                break
            rest_at = a.t_s
        return None if rest_at is None else max(rest_at, since)

    def speeds_at_loss_m_s(self) -> list[float]:
        """For each hidden window: the robot's speed as the object disappeared (what it had to brake from)."""
        return [self._rates(self.samples[i - 1], self.samples[i])[0] for i in self._losses()]

    def first_motion_s(self) -> float | None:
        """When a wheel first moved faster than stopped_speed (ground truth): how long the robot idled."""
        for a, b in zip(self.samples, self.samples[1:]):
            speed, turn = self._rates(a, b)
            if speed + turn * self.wheel_offset_m >= self.stopped_speed_m_s:
                return a.t_s
        return None

    def stop_delays_after_loss_s(self) -> list[float | None]:
        """For each hidden window: time from the loss until no wheel moves faster than stopped_speed."""
        delays: list[float | None] = []
        for lost in self._losses():
            delay: float | None = None
            j = lost
            while j + 1 < len(self.samples) and not self.samples[j].visible:
                a, b = self.samples[j], self.samples[j + 1]
                speed, turn = self._rates(a, b)
                if speed + turn * self.wheel_offset_m < self.stopped_speed_m_s:
                    delay = a.t_s - self.samples[lost].t_s
                    break
                j += 1
            delays.append(delay)
        return delays

    def summary(self, can_transport: str) -> dict[str, object]:
        last = self.samples[-1] if self.samples else None
        time_to_park = self.time_to_park_s()
        latencies = np.array(self.latencies_ms)
        return {
            "converged": time_to_park is not None,
            "final_position_error_m": None if last is None else last.position_error_m,
            "final_heading_error_deg": None if last is None else last.heading_error_deg,
            "time_to_park_s": time_to_park,
            "last_object_motion_s": self.last_object_motion_s(),
            "time_to_rest_s": self.time_to_rest_s(),
            "last_event_s": self.last_event_s(),
            "time_to_park_over_reference_after_event": self.park_time_ratio_after_event(),
            "reference_time_s": self.reference_time_s(),
            "time_to_park_over_reference": self.park_time_ratio(),
            "first_motion_s": self.first_motion_s(),
            "path_length_m": self.path_length_m(),
            "frames": len(self.samples),
            "frames_with_object_matched": self.valid_poses,
            "poses": self.poses,
            "latency_ms": {
                "p50": float(np.percentile(latencies, 50)) if latencies.size else None,
                "p99": float(np.percentile(latencies, 99)) if latencies.size else None,
                "samples": int(latencies.size),
                "over_100ms": int((latencies > 100.0).sum()),
            },
            "estimate_error": self.estimate_error_summary(),
            "acted_on_error": {**self._error_summary(self.acted_errors), "worst": self.worst_acted},
            "acted_on_error_near_goal": {**self._error_summary(self.acted_errors_near), "within_m": self.near_goal_m},
            "acted_on_error_object_still": {**self._error_summary(self.acted_errors_still),
                                            "still_after_s": self.still_after_s},
            "mode_changes": self.mode_changes(),
            "mode_changes_outside_events": self.mode_changes_outside_events(),
            "modes": [{"t_s": round(t, 3), "mode": mode, "detail": detail} for t, mode, detail in self.mode_log[-50:]],
            "searches": self.searches(),
            "object_in_view_fraction": self.object_in_view_fraction(),
            "object_out_of_view_s": self.out_of_view_s(),
            "object_out_of_view_unsearched_s": self.out_of_view_s(unsearched_only=True),
            "failure_reason": self.failure_reason(),
            "stop_after_failed_s": self.stop_after_failed_s(),
            "stop_after_loss_s": self.stop_delays_after_loss_s(),
            "speed_at_loss_m_s": self.speeds_at_loss_m_s(),
            "sim_time_s": self.sim_time_s,
            "tolerance": {"position_m": self.tolerance.position_m, "heading_deg": self.tolerance.heading_deg},
            "can_transport": can_transport,
        }
