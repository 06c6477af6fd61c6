"""`objservo bench matcher`: per-frame time at 640×480 and matched counts, configurations side by side.

For each configuration (ORB with each preprocessing, ORB with a bigger budget,
SIFT, AKAZE when this OpenCV has it) a model is taught at the goal and query
frames from several approach poses are matched at 0, −1 and +1 EV.  Printed:
the per-frame time (median and p90 over --frames timed runs, split into
detect / match / verify), the verified matches per pose at 0 EV, their sum at
each exposure, and the fraction of matches within 3 px of the true projection.
Scenes: "synthetic" (components/matcher/synthetic.py: a textured box) or
"sim" (the simulator's renderer: its goal snapshot and the shipped starts).

With --scene sim, a replay compares tracking (tracking.py) with full matching on
the very same frames: for every shipped scenario, its model taught from its own
goal snapshot, a sequence of frames at the camera's rate, in real time, as the
robot drives at 0.2 m/s from the scenario's start toward the goal (straight in
x, y and yaw; toward where the object is at that moment) while the scenario's
object track plays, from a second before its first event (the push, the hidden
spell) so that the event falls inside the sequence.  Per scenario and path: each correspondence's pixel
error against the true projection of its model point (p50, p99), frames lost
while the object was visible, matches per frame, CPU time per frame and the
tracked / topped-up / full split.  `--paced` matches one frame per camera period with the process idle
between, as in the running system, instead of back to back: on this project's 2-core virtual machine a
tracked frame then costs about twice the CPU (a core that idled runs the next frame on cold caches).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from typing import Any

import msgspec
import numpy as np

from components.matcher.core import FeatureMatcher
from interfaces.features import FeatureSettings, FeatureType, Preprocessing, feature_available

EXPOSURES = (0.0, -1.0, 1.0)


@dataclass(frozen=True)
class Case:
    name: str
    feature: FeatureSettings
    query_features: int


CASES = (
    Case("orb normalize (default)", FeatureSettings(max_features=2000), 1000),
    Case("orb none", FeatureSettings(max_features=2000, preprocessing=Preprocessing.NONE), 1000),
    Case("orb clahe", FeatureSettings(max_features=2000, preprocessing=Preprocessing.CLAHE), 1000),
    Case("orb equalize", FeatureSettings(max_features=2000, preprocessing=Preprocessing.EQUALIZE), 1000),
    Case("orb 3000/1500", FeatureSettings(max_features=3000), 1500),
    Case("sift", FeatureSettings(type=FeatureType.SIFT, max_features=2000), 1000),
    Case("akaze", FeatureSettings(type=FeatureType.AKAZE, max_features=2000), 1000),
)


@dataclass
class Scene:
    """A goal view with depth and mask, and query renderers: exposure → (image, true pixel function)."""

    goal_image: np.ndarray
    goal_mask: np.ndarray
    goal_depth: np.ndarray
    calibration: Any
    queries: dict[str, Any]  # pose name → callable(ev) → (image, project(points_star) → pixels)


def _synthetic_scene() -> Scene:
    from components.matcher import synthetic
    from interfaces.calibration_file import calibration_message
    from interfaces.frames import RelativePose

    intrinsics = synthetic.Intrinsics()
    calibration = calibration_message(640, 480, intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
    scene = synthetic.bed_like_box(texture_px_per_m=1000) + [synthetic.background_wall()]
    goal = synthetic.render_view(scene, intrinsics=intrinsics, noise_sigma=1.0, seed=1)
    poses = {"far-left": RelativePose(0.1, 0.5, 0.2), "turned": RelativePose(-0.2, 1.0, -0.3),
             "near": RelativePose(0.15, -0.6, 0.1)}

    def query(pose: RelativePose):  # noqa: ANN202
        view = synthetic.render_view(scene, pose, intrinsics, noise_sigma=1.0, seed=7)
        return lambda ev: (synthetic.apply_exposure(view.image, ev, gamma=1.0),
                           lambda points: synthetic.project(points, pose, intrinsics))

    return Scene(goal.image, goal.object_mask(), goal.depth_m, calibration,
                 {name: query(pose) for name, pose in poses.items()})


def _sim_scene() -> Scene:
    from interfaces.calibration_file import pinhole_camera
    from interfaces.camera_model import project_points
    from interfaces.frames import rotation_about_camera_z
    from interfaces.messages import Header
    from sim.scenario import load_scenario
    from sim.simulation import Simulation, calibration_message

    teacher = Simulation(load_scenario("start_left"))
    goal = teacher.snapshot_goal()
    calibration = calibration_message(teacher.intrinsics, Header(stamp_ns=0, frame_id="camera"))
    camera = pinhole_camera(calibration)

    def query(name: str):  # noqa: ANN202
        simulation = Simulation(load_scenario(name))
        state = simulation.physics.frame_state()

        def at(ev: float):  # noqa: ANN202
            frame = simulation.render(state, exposure_ev=ev)
            relative = frame.truth.relative

            def truth(points: np.ndarray) -> np.ndarray:
                moved = points @ rotation_about_camera_z(relative.theta).T + [relative.t_x, relative.t_y, 0.0]
                return project_points(camera, moved)

            return frame.image, truth

        return at

    return Scene(goal.image, goal.object_mask, goal.depth_m.astype(np.float64), calibration,
                 {name: query(name) for name in ("start_left", "start_right", "start_far")})


def _run_case(case: Case, scene: Scene, frames: int) -> dict[str, Any]:
    from components.matcher.core import MatcherSettings
    from components.matcher.teach.core import TeachSettings, teach_with_depth
    from interfaces.calibration_file import pinhole_camera

    model = teach_with_depth(scene.goal_image, scene.goal_mask, scene.goal_depth, scene.calibration,
                             TeachSettings(feature=case.feature))
    matcher = FeatureMatcher.for_model(model, MatcherSettings(max_features=case.query_features))
    camera = pinhole_camera(scene.calibration)
    counts: dict[float, dict[str, int]] = {ev: {} for ev in EXPOSURES}
    good, total = 0, 0
    for pose_name, render in scene.queries.items():
        for ev in EXPOSURES:
            image, truth = render(ev)
            result = matcher.match(image, camera)
            counts[ev][pose_name] = len(result)
            if len(result):
                errors = np.linalg.norm(truth(model.points()[result.reference_indices]) - result.pixels, axis=1)
                good += int((errors < 3.0).sum())
                total += len(result)
    image, _ = next(iter(scene.queries.values()))(0.0)
    timings = []
    for _ in range(frames):
        start = time.perf_counter()
        result = matcher.match(image, camera)
        timings.append((time.perf_counter() - start, result.timings_s))
    totals = np.array([t for t, _ in timings]) * 1000.0
    stages = {stage: float(np.median([s[stage] for _, s in timings]) * 1000.0) for stage in ("detect", "match", "verify")}
    return {"case": case.name, "model_features": len(model), "query_features": case.query_features,
            "ms_p50": float(np.median(totals)), "ms_p90": float(np.percentile(totals, 90)), "stages_ms_p50": stages,
            "matched": {f"{ev:+.0f} EV": counts[ev] for ev in EXPOSURES},
            "matched_sum": {f"{ev:+.0f} EV": sum(counts[ev].values()) for ev in EXPOSURES},
            "within_3px": good / total if total else 0.0}


def _replay_scenario(name: str, frames: int, paced: bool = False) -> dict[str, Any]:
    """Tracking and full matching on the same rendered sequence of one scenario (module doc)."""
    import dataclasses

    from components.matcher.config import MatcherConfig
    from components.matcher.teach.core import TeachSettings, teach_with_depth
    from components.matcher.tracking import TrackingMatcher, TrackingSettings
    from interfaces.calibration_file import pinhole_camera
    from interfaces.camera_model import project_points
    from interfaces.frames import Pose2D, rotation_about_camera_z
    from interfaces.messages import Header
    from sim.scenario import load_scenario
    from sim.simulation import Simulation, calibration_message

    scenario = load_scenario(name)
    simulation = Simulation(scenario)
    goal = simulation.snapshot_goal()
    calibration = calibration_message(simulation.intrinsics, Header(stamp_ns=0, frame_id="camera"))
    camera = pinhole_camera(calibration)
    model = teach_with_depth(goal.image, goal.object_mask, goal.depth_m.astype(np.float64), calibration,
                             TeachSettings())
    points = model.points()
    physics = simulation.physics
    first = physics.frame_state()
    start = first.robot
    # Real time at the camera's rate, from a second before the scenario's first event (a push, a
    # hidden spell) or from its start; the robot drives at REPLAY_SPEED toward the goal where the
    # object is at that moment, and waits there.
    rate = scenario.camera.frame_rate_hz
    moves = [k.t_s for k in scenario.object.keyframes if k.t_s > 0] + [w.start_s for w in scenario.object.hidden]
    t0 = max(0.0, min(moves, default=1.0) - 1.0)
    distance = math.hypot(physics.goal_robot_pose(0.0).x - start.x, physics.goal_robot_pose(0.0).y - start.y)
    sequence = []
    for k in range(frames):
        t_s = t0 + k / rate
        goal = physics.goal_robot_pose(t_s)
        a = min(1.0, REPLAY_SPEED_M_S * t_s / max(distance, 1e-9))
        turn = float(np.angle(np.exp(1j * (goal.yaw - start.yaw))))
        robot = Pose2D(start.x + (goal.x - start.x) * a, start.y + (goal.y - start.y) * a, start.yaw + turn * a)
        state = dataclasses.replace(first, index=k, time_ns=int(t_s * 1e9), robot=robot,
                                    object_pose=physics.track.pose_at(t_s), object_hidden=physics.track.hidden_at(t_s))
        frame = simulation.render(state)
        relative = frame.truth.relative
        truth = project_points(camera, points @ rotation_about_camera_z(relative.theta).T
                               + [relative.t_x, relative.t_y, 0.0])
        sequence.append((frame.image, truth, frame.truth.object_visible))
    span_s = frames / rate
    rows: dict[str, Any] = {"scenario": name, "frames": frames, "from_s": t0, "span_s": span_s,
                            "model_features": len(model), "paced": paced}
    # Re-anchoring at once rather than in a thread: the same steps, the same result on every run.
    tracking = msgspec.structs.replace(MatcherConfig().tracking, reanchor_in_background=False)
    for path, settings in (("full", TrackingSettings(enabled=False)), ("tracking", tracking)):
        matcher = TrackingMatcher(FeatureMatcher.for_model(model), settings)
        errors, cpu, counts = [], [], []
        modes = {"tracked": 0, "topped_up": 0, "full": 0}
        lost_visible = 0
        slot = time.monotonic()
        for image, truth, visible in sequence:
            if paced:  # the next camera period, idle until then
                slot += 1.0 / rate
                time.sleep(max(0.0, slot - time.monotonic()))
            started = time.process_time()
            result = matcher.match(image, camera)
            cpu.append(time.process_time() - started)
            modes[result.mode.value] += 1
            counts.append(len(result))
            lost_visible += int(result.lost and visible)
            if not result.lost:
                errors.append(np.linalg.norm(truth[result.reference_indices] - result.pixels, axis=1))
        flat = np.concatenate(errors) if errors else np.zeros(0)
        rows[path] = {"error_px_p50": float(np.median(flat)) if len(flat) else None,
                      "error_px_p99": float(np.percentile(flat, 99)) if len(flat) else None,
                      "within_3px": float(np.mean(flat < 3.0)) if len(flat) else None,
                      "lost_while_visible": lost_visible, "matches_p50": float(np.median(counts)),
                      "cpu_ms_p50": float(np.median(cpu) * 1e3), "cpu_ms_p99": float(np.percentile(cpu, 99) * 1e3),
                      "cpu_ms_mean": float(np.mean(cpu) * 1e3),
                      "modes": modes}
    return rows


REPLAY_SPEED_M_S = 0.2  # about the practical controller's approach speed
SHIPPED_SCENARIOS = ("start_left", "start_right", "start_far", "bed_pushed", "object_hidden")


def _print_replay(replay: list[dict[str, Any]]) -> None:
    import cv2

    print("\ntracking vs full matching on the same frames (scene sim; pixel error against the true projection; "
          f"CPU ms a frame, process time, OpenCV on {cv2.getNumThreads()} thread(s); "
          + ("one frame per camera period)" if replay and replay[0].get("paced") else "frames back to back)"))
    print(f"{'scenario':14} {'path':9} {'err p50':>8} {'err p99':>8} {'≤3px':>6} {'lost':>5} {'matches':>8} "
          f"{'cpu p50':>8} {'mean':>6} {'p99':>6}  tracked/topped-up/full")
    for row in replay:
        for path in ("full", "tracking"):
            r = row[path]
            modes = r["modes"]
            print(f"{row['scenario']:14} {path:9} {r['error_px_p50']:>8.2f} {r['error_px_p99']:>8.2f} "
                  f"{r['within_3px']:>6.3f} {r['lost_while_visible']:>5} {r['matches_p50']:>8.0f} "
                  f"{r['cpu_ms_p50']:>8.1f} {r['cpu_ms_mean']:>6.1f} {r['cpu_ms_p99']:>6.1f}  "
                  f"{modes['tracked']}/{modes['topped_up']}/{modes['full']}")


def run_bench(args: argparse.Namespace) -> int:
    import cv2

    from components.matcher.config import MatcherConfig

    # OpenCV's threads as the matcher's process sets them, so that CPU per frame is what it spends.
    threads = MatcherConfig().opencv_threads
    if threads:
        cv2.setNumThreads(threads)
    sequence_frames = getattr(args, "sequence_frames", 0)
    only_tracking = getattr(args, "only_tracking", False)
    paced = getattr(args, "paced", False)
    replay = [_replay_scenario(name, sequence_frames, paced) for name in SHIPPED_SCENARIOS] \
        if args.scene == "sim" and sequence_frames > 0 else []
    if only_tracking:
        if args.json:
            print(json.dumps({"bench": "matcher", "scene": args.scene, "tracking_replay": replay}, indent=2))
        else:
            _print_replay(replay)
        return 0
    scene = _sim_scene() if args.scene == "sim" else _synthetic_scene()
    rows = []
    for case in CASES:

        if not feature_available(case.feature.type):
            rows.append({"case": case.name, "skipped": f"{case.feature.type.value} is not in OpenCV {cv2.__version__}"})
            continue
        rows.append(_run_case(case, scene, args.frames))
    document = {"bench": "matcher", "scene": args.scene, "image": "640x480", "frames": args.frames,
                "opencv": cv2.__version__, "threads": cv2.getNumThreads(), "results": rows,
                "tracking_replay": replay}
    if args.json:
        print(json.dumps(document, indent=2))
        return 0
    poses = list(scene.queries)
    print(f"matcher bench, scene {args.scene}, 640x480, OpenCV {cv2.__version__}, {args.frames} timed frames")
    print(f"{'configuration':26} {'model':>5} {'p50 ms':>7} {'p90 ms':>7} {'det/match/ver ms':>17}  "
          + "  ".join(f"{p[:11]:>11}" for p in poses) + "   sum 0/-1/+1 EV   ≤3px")
    for row in rows:
        if "skipped" in row:
            print(f"{row['case']:26} skipped: {row['skipped']}")
            continue
        stages = row["stages_ms_p50"]
        per_pose = "  ".join(f"{row['matched']['+0 EV'][p]:>11}" for p in poses)
        sums = row["matched_sum"]
        print(f"{row['case']:26} {row['model_features']:>5} {row['ms_p50']:>7.1f} {row['ms_p90']:>7.1f} "
              f"{stages['detect']:>6.1f}/{stages['match']:.1f}/{stages['verify']:.1f}  {per_pose}   "
              f"{sums['+0 EV']:>4}/{sums['-1 EV']}/{sums['+1 EV']}   {row['within_3px']:.3f}")
    if replay:
        _print_replay(replay)
    return 0
