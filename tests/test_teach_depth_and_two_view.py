"""Teaching from a depth image and from two views, against synthetic truth; the `objservo teach` command."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from components.matcher import synthetic
from components.matcher.geometry import verify_planar_motion
from components.matcher.teach.core import TeachError, TeachSettings, teach_two_view, teach_with_depth
from components.matcher.teach.depth import DepthImageError, load_depth_png
from components.matcher.teach.region import RegionError, mask_from_box, parse_box
from components.matcher.teach.two_view import (
    BaselineError,
    camera_motion_from_odometry,
    check_baseline,
    depth_straight_back_y,
    motion_from_epipolar_model,
    odometry_pose_at,
    straight_back,
    triangulate_planar,
)
from interfaces.calibration_file import calibration_message, write_calibration_yaml
from interfaces.frames import Pose2D, RelativePose, rotation_about_camera_z
from interfaces.reference_model import DepthSource, load_model

INTRINSICS = synthetic.Intrinsics()
CALIBRATION = calibration_message(640, 480, INTRINSICS.fx, INTRINSICS.fy, INTRINSICS.cx, INTRINSICS.cy)
SCENE = synthetic.bed_like_box(texture_px_per_m=1000) + [synthetic.background_wall()]
OBJSERVO = str(Path(sys.executable).with_name("objservo"))


@pytest.fixture(scope="module")
def goal() -> synthetic.RenderedView:
    return synthetic.render_view(SCENE, intrinsics=INTRINSICS, noise_sigma=1.0, seed=1)


def _true_depth(view: synthetic.RenderedView, pixels: np.ndarray) -> np.ndarray:
    cols = np.clip(np.rint(pixels[:, 0]).astype(int), 0, 639)
    rows = np.clip(np.rint(pixels[:, 1]).astype(int), 0, 479)
    return view.depth_m[rows, cols]


# --- depth image ----------------------------------------------------------------------


def test_depth_teaching_keeps_object_features_with_their_true_depth(goal: synthetic.RenderedView) -> None:
    depth = synthetic.RenderedView(goal.image, goal.depth_png_mm() / 1000.0, goal.labels).depth_m
    model = teach_with_depth(goal.image, goal.object_mask(), depth, CALIBRATION, depth_source=DepthSource.SIM_DEPTH)
    assert len(model) > 500
    # Every kept feature is on the object and its depth is the rendered one (to the 1 mm unit).
    assert (goal.labels[np.rint(model.pixels[:, 1]).astype(int), np.rint(model.pixels[:, 0]).astype(int)] == 1).all()
    np.testing.assert_allclose(model.depths, _true_depth(goal, model.pixels), atol=2e-3)
    assert (np.abs(model.pixels[:, 1] - CALIBRATION.cy) >= 2.0).all()  # none at the camera's height
    counts = model.selection.counts()
    assert counts["outside_mask"] > 0 and counts["near_camera_height"] > 0
    np.testing.assert_allclose(model.depth_sigma, 0.001 / math.sqrt(12.0))


def test_invalid_depth_and_depth_edges_are_dropped(goal: synthetic.RenderedView) -> None:
    depth = goal.depth_m.copy()
    depth[:, 300:340] = 0.0  # an RGB-D camera's hole
    mask = np.full(goal.image.shape, 255, np.uint8)  # the whole image: the object's silhouette is a depth edge
    model = teach_with_depth(goal.image, mask, depth, CALIBRATION)
    counts = model.selection.counts()
    assert counts["no_depth"] > 0 and counts["depth_discontinuity"] > 0
    holes = (model.pixels[:, 0] > 299) & (model.pixels[:, 0] < 340)
    assert not holes.any()
    # What survives on the wall has the wall's depth, on the object the object's.
    np.testing.assert_allclose(model.depths, _true_depth(goal, model.pixels), rtol=2e-3)


def test_depth_range_and_too_few_features(goal: synthetic.RenderedView) -> None:
    with pytest.raises(TeachError, match="features kept"):
        teach_with_depth(goal.image, goal.object_mask(), goal.depth_m, CALIBRATION,
                         TeachSettings(max_depth_m=1.5))  # the object is 2 m away: all out of range


def test_depth_png_loader(tmp_path: Path, goal: synthetic.RenderedView) -> None:
    path = tmp_path / "depth.png"
    cv2.imwrite(str(path), goal.depth_png_mm())
    depth = load_depth_png(path, expected_shape=(480, 640))
    assert depth.dtype == np.float64 and (depth[goal.depth_m == 0] == 0).all()
    np.testing.assert_allclose(depth[goal.depth_m > 0], goal.depth_m[goal.depth_m > 0], atol=5e-4)
    eight_bit = tmp_path / "eight.png"
    cv2.imwrite(str(eight_bit), goal.image)
    with pytest.raises(DepthImageError, match="16-bit single-channel"):
        load_depth_png(eight_bit)
    with pytest.raises(DepthImageError, match="registered"):
        load_depth_png(path, expected_shape=(240, 320))
    with pytest.raises(DepthImageError, match="no such"):
        load_depth_png(tmp_path / "none.png")


def test_region_helpers() -> None:
    assert parse_box("10, 20,30,40") == (10, 20, 30, 40)
    with pytest.raises(RegionError):
        parse_box("10,20,30")
    mask = mask_from_box((600, 400, 100, 100), (480, 640))
    assert mask[479, 639] == 255 and mask[399, 599] == 0
    with pytest.raises(RegionError, match="outside"):
        mask_from_box((700, 10, 5, 5), (480, 640))


# --- two views -------------------------------------------------------------------------


def _points(n: int = 60, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack((rng.uniform(1.5, 4.0, n), rng.uniform(-1.2, 1.2, n), rng.uniform(-0.4, 0.4, n)))


def _normalized(points: np.ndarray) -> np.ndarray:
    return points[:, 1:] / points[:, :1]


def test_straight_back_formula_against_synthetic_truth() -> None:
    """X* = d·y′/(y* − y′): with the camera moved back by d, X′ = X* + d and y′ = Z/X′."""
    points = _points()
    d = 0.4
    back = points + [d, 0.0, 0.0]
    y_star, y_back = points[:, 2] / points[:, 0], back[:, 2] / back[:, 0]
    np.testing.assert_allclose(depth_straight_back_y(y_star, y_back, d), points[:, 0], rtol=1e-12)
    solved = triangulate_planar(_normalized(points), _normalized(back), straight_back(d), 600.0, 600.0)
    np.testing.assert_allclose(solved.depths, points[:, 0], rtol=1e-12)
    assert solved.residual_px.max() < 1e-9


def test_both_axes_give_depth_where_y_star_is_zero() -> None:
    """At the camera's height (y* = 0) the y formula is 0/0; the horizontal parallax still gives X*."""
    points = np.array([[2.0, 0.8, 0.0], [3.0, -0.5, 0.0], [2.5, 0.3, 1e-9]])
    back = points + [0.5, 0.0, 0.0]
    with np.errstate(invalid="ignore", divide="ignore"):
        y_only = depth_straight_back_y(points[:, 2] / points[:, 0], back[:, 2] / back[:, 0], 0.5)
    assert not np.isfinite(y_only[:2]).any()
    solved = triangulate_planar(_normalized(points), _normalized(back), straight_back(0.5), 600.0, 600.0)
    np.testing.assert_allclose(solved.depths, points[:, 0], rtol=1e-9)


@pytest.mark.parametrize("motion", [RelativePose(0.05, 0.5, 0.03), RelativePose(-0.1, 0.3, -0.08)])
def test_general_planar_motion_and_noise(motion: RelativePose) -> None:
    points = _points(400, seed=2)
    moved = points @ rotation_about_camera_z(motion.theta).T + [motion.t_x, motion.t_y, 0.0]
    exact = triangulate_planar(_normalized(points), _normalized(moved), motion, 600.0, 600.0)
    np.testing.assert_allclose(exact.depths, points[:, 0], rtol=1e-10)
    # With 0.3 px noise the predicted σ matches the actual scatter (within 25 %).
    rng = np.random.default_rng(3)
    noisy_ref = _normalized(points) + rng.normal(0, 0.3 / 600.0, (len(points), 2))
    noisy_back = _normalized(moved) + rng.normal(0, 0.3 / 600.0, (len(points), 2))
    noisy = triangulate_planar(noisy_ref, noisy_back, motion, 600.0, 600.0, pixel_sigma=0.3)
    well = noisy.sigma_m < 0.1 * points[:, 0]
    z = (noisy.depths[well] - points[well, 0]) / noisy.sigma_m[well]
    assert well.sum() > 100 and 0.75 < float(np.std(z)) < 1.25


def test_two_view_teaching_recovers_depth_without_a_depth_sensor(goal: synthetic.RenderedView) -> None:
    back = synthetic.render_view(SCENE, straight_back(0.5), INTRINSICS, noise_sigma=1.0, seed=2)
    model = teach_two_view(goal.image, back.image, goal.object_mask(), CALIBRATION, straight_back(0.5))
    assert model.depth_source is DepthSource.TWO_VIEW
    assert len(model) > 400
    error = model.depths - _true_depth(goal, model.pixels)
    assert abs(float(error.mean())) < 0.005 and float(np.sqrt(np.mean(error**2))) < 0.03
    assert float(np.abs(error).max()) < 0.25
    assert model.provenance["baseline_m"] == pytest.approx(0.5)


@pytest.mark.parametrize("motion", [RelativePose(0.0, 0.6, 0.0), RelativePose(math.radians(-0.45), 0.6, 0.002),
                                    RelativePose(math.radians(2.0), 0.4, -0.03)])
def test_the_motion_between_the_views_is_read_from_the_matches_and_scaled_by_the_odometry(
        motion: RelativePose) -> None:
    """Rotation and direction of travel from the planar-motion model of noisy matches (0.3 px); only the
    baseline's length from the odometry, which here says straight back by the true length."""
    points = _points(400, seed=4)
    moved = points @ rotation_about_camera_z(motion.theta).T + [motion.t_x, motion.t_y, 0.0]
    rng = np.random.default_rng(5)
    reference = _normalized(points) + rng.normal(0, 0.3 / 600.0, (len(points), 2))
    second = _normalized(moved) + rng.normal(0, 0.3 / 600.0, (len(points), 2))
    fit = verify_planar_motion(reference, second, 600.0, 600.0)
    odometry = straight_back(math.hypot(motion.t_x, motion.t_y))
    seen = motion_from_epipolar_model(fit.model, odometry)
    assert seen is not None
    assert abs(math.degrees(seen.theta - motion.theta)) < 0.05  # 0.45° unseen broke teaching
    assert math.hypot(seen.t_x, seen.t_y) == pytest.approx(math.hypot(motion.t_x, motion.t_y))
    assert math.degrees(abs(math.atan2(seen.t_y, seen.t_x) - math.atan2(motion.t_y, motion.t_x))) < 0.5
    assert motion_from_epipolar_model([0.0, 0.0, 0.3, 0.2], odometry) is None  # no translation to read


def test_two_view_teaching_takes_the_yaw_the_odometry_missed_from_the_images(goal: synthetic.RenderedView) -> None:
    """The drive back turned the camera 0.45° (wheel slip) while the odometry says straight back: the
    simulator's e2e run once taught depths 0.2 m off at p50 from that. The images say the turn."""
    turned = RelativePose(math.radians(-0.45), 0.5, 0.0)
    back = synthetic.render_view(SCENE, turned, INTRINSICS, noise_sigma=1.0, seed=2)
    models = {from_images: teach_two_view(goal.image, back.image, goal.object_mask(), CALIBRATION,
                                          straight_back(0.5), motion_from_images=from_images)
              for from_images in (True, False)}
    rms = {}
    for from_images, model in models.items():
        error = model.depths - _true_depth(goal, model.pixels)
        rms[from_images] = float(np.sqrt(np.mean(error**2)))
        print(f"motion from the images {from_images}: {len(model)} points, depth error mean "
              f"{float(error.mean()):+.4f} m, rms {rms[from_images]:.4f} m")
    model = models[True]
    assert len(model) > 400 and rms[True] < 0.03
    assert rms[False] > 2.0 * rms[True]  # with the odometry's motion alone the depths are off
    assert model.provenance["odometry_motion"]["theta"] == 0.0 and model.provenance["motion"]["theta"] < 0.0


def test_baseline_checks_and_odometry_helpers() -> None:
    with pytest.raises(BaselineError, match="shorter"):
        check_baseline(straight_back(0.01))
    with pytest.raises(BaselineError, match="turned"):
        check_baseline(RelativePose(0.5, 0.4, 0.0))
    goal_pose = Pose2D(1.0, 2.0, 0.7)
    backed = goal_pose.compose(Pose2D(-0.35, 0.0, 0.0))
    motion = camera_motion_from_odometry(goal_pose, backed)
    assert motion.t_x == pytest.approx(0.35) and motion.t_y == pytest.approx(0.0, abs=1e-12)
    assert motion.theta == pytest.approx(0.0, abs=1e-12)
    stamps = [0, 100, 200]
    poses = [Pose2D(0.0, 0.0, 0.0), Pose2D(-0.1, 0.0, 0.02), Pose2D(-0.2, 0.0, 0.0)]
    assert odometry_pose_at(stamps, poses, 150) == pytest.approx(Pose2D(-0.15, 0.0, 0.01))
    with pytest.raises(BaselineError, match="outside"):
        odometry_pose_at(stamps, poses, 250)


# --- the command -----------------------------------------------------------------------


def test_teach_command_with_depth_and_with_two_views(tmp_path: Path, goal: synthetic.RenderedView) -> None:
    back = synthetic.render_view(SCENE, straight_back(0.5), INTRINSICS, noise_sigma=1.0, seed=2)
    cv2.imwrite(str(tmp_path / "goal.png"), goal.image)
    cv2.imwrite(str(tmp_path / "back.png"), back.image)
    cv2.imwrite(str(tmp_path / "depth.png"), goal.depth_png_mm())
    cv2.imwrite(str(tmp_path / "mask.png"), goal.object_mask())
    write_calibration_yaml(CALIBRATION, tmp_path / "calib.yaml")
    common = ["--calibration", str(tmp_path / "calib.yaml"), "--mask", str(tmp_path / "mask.png")]
    depth_run = subprocess.run([OBJSERVO, "teach", str(tmp_path / "goal.png"), *common, "--depth",
                                str(tmp_path / "depth.png"), "--depth-kind", "sim", "--out",
                                str(tmp_path / "depth_model.npz")], capture_output=True, text=True, timeout=120)
    assert depth_run.returncode == 0, depth_run.stderr
    assert "kept" in depth_run.stdout and "outside mask" in depth_run.stdout
    assert load_model(tmp_path / "depth_model.npz").depth_source is DepthSource.SIM_DEPTH
    two_view = subprocess.run([OBJSERVO, "teach", "--two-view", str(tmp_path / "goal.png"), str(tmp_path / "back.png"),
                               "--baseline", "0.5", *common, "--out", str(tmp_path / "tv.npz")],
                              capture_output=True, text=True, timeout=120)
    assert two_view.returncode == 0, two_view.stderr
    assert load_model(tmp_path / "tv.npz").depth_source is DepthSource.TWO_VIEW
    no_baseline = subprocess.run([OBJSERVO, "teach", "--two-view", str(tmp_path / "goal.png"),
                                  str(tmp_path / "back.png"), *common, "--out", str(tmp_path / "x.npz")],
                                 capture_output=True, text=True, timeout=120)
    assert no_baseline.returncode == 2 and "--baseline" in no_baseline.stderr
    bad_mask = subprocess.run([OBJSERVO, "teach", str(tmp_path / "goal.png"), "--calibration",
                               str(tmp_path / "calib.yaml"), "--mask", str(tmp_path / "missing.png"), "--depth",
                               str(tmp_path / "depth.png"), "--out", str(tmp_path / "y.npz")],
                              capture_output=True, text=True, timeout=120)
    assert bad_mask.returncode == 2 and "no such mask file" in bad_mask.stderr
