"""The matcher core on synthetic views with known correspondence: inliers, pixel error, exposure, lost."""

from __future__ import annotations

import numpy as np
import pytest

from components.matcher import synthetic
from components.matcher.core import FeatureMatcher, MatcherSettings, Verification, group_same_points
from components.matcher.geometry import sampson_distance_px, verify_planar_motion
from components.matcher.subpixel import AlignmentSettings
from components.matcher.teach.core import TeachSettings, teach_with_depth
from interfaces.calibration_file import calibration_message, pinhole_camera
from interfaces.features import (
    FeatureError,
    FeatureSettings,
    FeatureType,
    FeatureUnavailableError,
    Preprocessing,
    feature_available,
)
from interfaces.frames import RelativePose, rotation_about_camera_z
from interfaces.reference_model import DepthSource, ReferenceModel

INTRINSICS = synthetic.Intrinsics()
CALIBRATION = calibration_message(640, 480, INTRINSICS.fx, INTRINSICS.fy, INTRINSICS.cx, INTRINSICS.cy)
CAMERA = pinhole_camera(CALIBRATION)
SCENE = synthetic.bed_like_box(texture_px_per_m=1000) + [synthetic.background_wall()]
# Approach poses of a parking run: farther and to the side, turned, and closer than the goal.
POSES = [RelativePose(0.1, 0.5, 0.2), RelativePose(-0.2, 1.0, -0.3), RelativePose(0.15, -0.6, 0.1)]


def _model(feature: FeatureSettings = FeatureSettings(max_features=2000)) -> ReferenceModel:
    goal = synthetic.render_view(SCENE, intrinsics=INTRINSICS, noise_sigma=1.0, seed=1)
    return teach_with_depth(goal.image, goal.object_mask(), goal.depth_m, CALIBRATION, TeachSettings(feature=feature),
                            depth_source=DepthSource.SYNTHETIC)


@pytest.fixture(scope="module")
def model() -> ReferenceModel:
    return _model()


def _errors(model: ReferenceModel, result, pose: RelativePose) -> np.ndarray:  # noqa: ANN001
    truth = synthetic.project(model.points()[result.reference_indices], pose, INTRINSICS)
    return np.linalg.norm(truth - result.pixels, axis=1)


@pytest.mark.parametrize("pose", POSES)
def test_matches_are_true_correspondences(model: ReferenceModel, pose: RelativePose) -> None:
    view = synthetic.render_view(SCENE, pose, INTRINSICS, noise_sigma=1.0, seed=7)
    result = FeatureMatcher.for_model(model).match(view.image, CAMERA)
    errors = _errors(model, result, pose)
    # Keypoint positions are as good as the pyramid level they came from, and a closer
    # view magnifies the reference's: the allowance grows with the magnification.
    points = model.points() @ rotation_about_camera_z(pose.theta).T + [pose.t_x, pose.t_y, 0.0]
    magnification = max(1.0, float(np.median(model.depths / points[:, 0])))
    assert not result.lost and len(result) >= 40
    assert np.mean(errors < 3.0 * magnification) >= 0.95  # inlier fraction against the true projection
    assert np.median(errors) < 1.5 * magnification
    assert len(np.unique(result.reference_indices)) == len(result)
    np.testing.assert_allclose(result.normalized, (result.pixels - [CALIBRATION.cx, CALIBRATION.cy]) /
                               [CALIBRATION.fx, CALIBRATION.fy])
    assert result.keypoints_detected > 500 and result.tentative >= len(result)


def test_verification_removes_wrong_matches(model: ReferenceModel) -> None:
    pose = POSES[1]
    view = synthetic.render_view(SCENE, pose, INTRINSICS, noise_sigma=1.0, seed=7)
    # Alignment off: it rejects wrong matches too (they have no patch to fit), and this is the verification's test.
    off = AlignmentSettings(enabled=False)
    unverified = FeatureMatcher.for_model(model, MatcherSettings(verification=Verification.NONE), off).match(
        view.image, CAMERA)
    verified = FeatureMatcher.for_model(model, alignment=off).match(view.image, CAMERA)
    assert (_errors(model, verified, pose) > 5).sum() < (_errors(model, unverified, pose) > 5).sum()
    assert (_errors(model, verified, pose) > 5).sum() <= 3


def test_exposure_one_stop_either_way_still_matches(model: ReferenceModel) -> None:
    view = synthetic.render_view(SCENE, POSES[0], INTRINSICS, noise_sigma=1.0, seed=7)
    matcher = FeatureMatcher.for_model(model)
    counts = {ev: len(matcher.match(synthetic.apply_exposure(view.image, ev), CAMERA)) for ev in (-1.0, 0.0, 1.0)}
    print("matched at -1/0/+1 EV:", counts)
    assert counts[0.0] >= 40
    assert counts[-1.0] >= 0.6 * counts[0.0] and counts[1.0] >= 0.5 * counts[0.0]


def test_lost_when_the_object_is_not_in_view(model: ReferenceModel) -> None:
    wall_only = synthetic.render_view([synthetic.background_wall()], intrinsics=INTRINSICS, noise_sigma=1.0)
    result = FeatureMatcher.for_model(model).match(wall_only.image, CAMERA)
    assert result.lost and len(result) < MatcherSettings().min_matches
    blank = np.full((480, 640), 90, np.uint8)
    empty = FeatureMatcher.for_model(model).match(blank, CAMERA)
    assert empty.lost and len(empty) == 0 and empty.keypoints_detected == 0


def test_planar_verification_on_exact_geometry() -> None:
    rng = np.random.default_rng(0)
    points = np.column_stack((rng.uniform(1.5, 4.0, 200), rng.uniform(-1, 1, 200), rng.uniform(-0.5, 0.5, 200)))
    motion = RelativePose(0.2, 0.6, -0.3)
    moved = points @ rotation_about_camera_z(motion.theta).T + [motion.t_x, motion.t_y, 0.0]
    reference, query = points[:, 1:] / points[:, :1], moved[:, 1:] / moved[:, :1]
    # The constraint vector of the true motion: e = (t_y, −t_x, −t_y cosθ + t_x sinθ, t_y sinθ + t_x cosθ).
    c, s = np.cos(motion.theta), np.sin(motion.theta)
    e = np.array([motion.t_y, -motion.t_x, -motion.t_y * c + motion.t_x * s, motion.t_y * s + motion.t_x * c])
    assert sampson_distance_px(e, reference, query, 600.0, 600.0).max() < 1e-9
    corrupted = query.copy()
    corrupted[:40] += rng.uniform(0.02, 0.1, (40, 2)) * rng.choice([-1, 1], (40, 2))  # 12–60 px off
    result = verify_planar_motion(reference, corrupted, 600.0, 600.0)
    assert result.verified and result.inliers[40:].all()
    assert result.inliers[:40].sum() <= 2


def test_a_prior_motion_starts_the_verification_only_when_it_explains_the_matches() -> None:
    """The previous frame's model (tracking) replaces RANSAC's hypotheses when it explains most matches,
    with the same verdict; a prior of another motion is ignored and RANSAC finds the true one."""
    rng = np.random.default_rng(1)
    points = np.column_stack((rng.uniform(1.5, 4.0, 200), rng.uniform(-1, 1, 200), rng.uniform(-0.5, 0.5, 200)))

    def constraint(motion: RelativePose) -> np.ndarray:
        c, s = np.cos(motion.theta), np.sin(motion.theta)
        return np.array([motion.t_y, -motion.t_x, -motion.t_y * c + motion.t_x * s, motion.t_y * s + motion.t_x * c])

    motion = RelativePose(0.2, 0.6, -0.3)
    moved = points @ rotation_about_camera_z(motion.theta).T + [motion.t_x, motion.t_y, 0.0]
    reference, query = points[:, 1:] / points[:, :1], moved[:, 1:] / moved[:, :1]
    query = query + rng.normal(0, 0.3 / 600, query.shape)  # 0.3 px of noise
    query[:15] += rng.uniform(0.02, 0.1, (15, 2)) * rng.choice([-1, 1], (15, 2))  # 12–60 px off
    plain = verify_planar_motion(reference, query, 600.0, 600.0)
    # One frame earlier: a few millimetres and a tenth of a degree away.
    previous = constraint(RelativePose(0.205, 0.598, -0.3 + np.radians(0.1)))
    guided = verify_planar_motion(reference, query, 600.0, 600.0, prior=previous)
    assert guided.verified and (guided.inliers == plain.inliers).all()
    assert guided.inliers[:15].sum() <= 2 and guided.inliers[15:].mean() > 0.97  # an offset along its line passes
    wrong = constraint(RelativePose(-0.4, 0.1, 0.5))
    for prior in (wrong, np.full(4, np.nan), np.zeros(4)):
        result = verify_planar_motion(reference, query, 600.0, 600.0, prior=prior)
        assert (result.inliers == plain.inliers).all()
    assert abs(abs(guided.model @ constraint(motion) / np.linalg.norm(constraint(motion))) - 1.0) < 1e-3


def test_same_point_grouping() -> None:
    pixels = np.array([[10.0, 10.0], [11.0, 10.5], [30.0, 30.0], [10.0, 13.0], [31.5, 30.0]])
    ids = group_same_points(pixels, 2.5)
    assert ids[0] == ids[1] and ids[2] == ids[4] and ids[3] != ids[0] and ids[0] != ids[2]
    assert (group_same_points(pixels, 0.0) == np.arange(5)).all()


def test_sift_matches_too() -> None:
    sift_model = _model(FeatureSettings(type=FeatureType.SIFT, max_features=1500))
    assert sift_model.descriptors.dtype == np.float32
    pose = POSES[0]
    view = synthetic.render_view(SCENE, pose, INTRINSICS, noise_sigma=1.0, seed=7)
    result = FeatureMatcher.for_model(sift_model).match(view.image, CAMERA)
    assert len(result) >= 40 and np.mean(_errors(sift_model, result, pose) < 3.0) >= 0.95


def test_akaze_works_or_says_how_to_get_it() -> None:
    settings = FeatureSettings(type=FeatureType.AKAZE)
    if feature_available(FeatureType.AKAZE):
        akaze_model = _model(settings)
        view = synthetic.render_view(SCENE, POSES[0], INTRINSICS, noise_sigma=1.0, seed=7)
        assert len(FeatureMatcher.for_model(akaze_model).match(view.image, CAMERA)) >= 20
    else:
        with pytest.raises(FeatureUnavailableError, match="opencv-contrib-python-headless"):
            _model(settings)


def test_preprocessing_choices_and_bad_settings(model: ReferenceModel) -> None:
    view = synthetic.render_view(SCENE, POSES[0], INTRINSICS, noise_sigma=1.0, seed=7)
    for preprocessing in Preprocessing:
        other = _model(FeatureSettings(max_features=1000, preprocessing=preprocessing))
        assert len(FeatureMatcher.for_model(other).match(view.image, CAMERA)) >= 20, preprocessing
    with pytest.raises(FeatureError, match="bad feature settings"):
        FeatureSettings.from_dict({"type": "surf"})
    with pytest.raises(FeatureError, match="uint8"):
        FeatureMatcher.for_model(model).match(view.image.astype(np.float32), CAMERA)
