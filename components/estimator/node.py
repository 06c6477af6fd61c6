"""The pose estimator's process: correspondences in, relative pose and chained state out.

A thin shell around `estimate_pose`: it takes the newest FeatureCorrespondences
(latest-only: a pose from an old frame is worth nothing), looks the matched
reference points up in the taught model, estimates (θ, t_x, t_y) with its
covariance, and publishes RelativePoseEstimate and ChainedState stamped with the
camera frame they derive from. Too few inliers, a poor fit, a lost object or an
estimation error publish valid = False (the controller stops), never a NaN.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from components.estimator.api import PoseEstimate, ReferencePoints, estimate_pose
from components.estimator.config import EstimatorConfig
from components.estimator.errors import EstimationError
from interfaces.calibration_file import pinhole_camera
from interfaces.camera_model import PinholeCamera
from interfaces.chained import chained_state_from_pose
from interfaces.config import ConfigError, load_toml_config, resolve
from interfaces.frames import RelativePose
from interfaces.keys import CAMERA_CALIBRATION, ESTIMATOR_CHAINED, ESTIMATOR_POSE, MATCHER_CORRESPONDENCES
from interfaces.messages import (
    CameraCalibration,
    ChainedState,
    FeatureCorrespondences,
    Header,
    RelativePoseEstimate,
)
from interfaces.node import Node
from interfaces.reference_model import ReferenceModel, load_model
from interfaces.session import ZenohSettings


class PoseEstimator:
    """Correspondences → RelativePoseEstimate fields, with the model and camera held."""

    def __init__(self, model: ReferenceModel, config: EstimatorConfig) -> None:
        self.model = model
        self.config = config
        self.reference = ReferencePoints(model.normalized[:, 0], model.normalized[:, 1], model.depths)
        self.camera: PinholeCamera = pinhole_camera(model.calibration)
        self.last_pose = RelativePose(0.0, 0.0, 0.0)

    def _estimate_pose(self, reference: ReferencePoints, pixels: np.ndarray) -> PoseEstimate:
        return estimate_pose(reference, pixels, self.camera, units="px", method=self.config.method,
                             sigma_px=self.config.sigma_px or None,
                             inlier_threshold_px=self.config.inlier_threshold_px)

    def warm_up(self) -> PoseEstimate:
        """One estimate of the taught view itself (the goal pose), through the very call a frame makes.

        The first call compiles the estimator's kernels (seconds with an empty numba
        cache); doing it here, before the node declares itself ready, keeps that
        cost out of the first frame.
        """
        return self._estimate_pose(self.reference, np.asarray(self.model.pixels, dtype=float))

    def set_calibration(self, calibration: CameraCalibration) -> None:
        self.camera = pinhole_camera(calibration)

    def estimate(self, matches: FeatureCorrespondences) -> tuple[PoseEstimate | None, str]:
        """The estimate, or None with the reason it is not usable."""
        if matches.model_id != self.model.model_id:
            return None, f"correspondences are for model {matches.model_id!r}, not {self.model.model_id!r}"
        if matches.lost:
            return None, "matcher lost the object"
        indices = np.asarray(matches.reference_indices, dtype=np.int64)
        if len(indices) < self.config.min_inliers:
            return None, f"{len(indices)} matches < {self.config.min_inliers}"
        if indices.max(initial=0) >= len(self.reference):
            return None, f"reference index {int(indices.max())} beyond the model's {len(self.reference)} points"
        reference = ReferencePoints(self.reference.x[indices], self.reference.y[indices],
                                    self.reference.depth[indices])
        try:
            estimate = self._estimate_pose(reference, np.asarray(matches.pixels, dtype=float))
        except EstimationError as error:
            return None, f"estimation failed: {error}"
        if estimate.n_inliers < self.config.min_inliers:
            return None, f"{estimate.n_inliers} inliers < {self.config.min_inliers}"
        if not estimate.rms_reprojection_px <= self.config.max_rms_px:
            return None, f"reprojection rms {estimate.rms_reprojection_px:.2f} px > {self.config.max_rms_px}"
        values = (estimate.theta, estimate.t_x, estimate.t_y)
        if not np.all(np.isfinite(values)) or (estimate.covariance is not None
                                               and not np.all(np.isfinite(estimate.covariance))):
            return None, "estimate not finite"
        self.last_pose = estimate.pose
        return estimate, ""

    def pose_message(self, header: Header, matches: FeatureCorrespondences, estimate: PoseEstimate | None,
                     problem: str) -> RelativePoseEstimate:
        """What `estimate` answered, as published: valid = False (the last pose's numbers) with the reason."""
        pose = self.last_pose if estimate is None else estimate.pose
        covariance = (tuple(np.asarray(estimate.covariance, dtype=float).ravel())
                      if estimate is not None and estimate.covariance is not None else (0.0,) * 9)
        return RelativePoseEstimate(
            header=header, theta=pose.theta, t_x=pose.t_x, t_y=pose.t_y, covariance=covariance,  # type: ignore[arg-type]
            inliers=0 if estimate is None else estimate.n_inliers, matches=len(matches.reference_indices),
            rms_reprojection_px=0.0 if estimate is None else float(estimate.rms_reprojection_px),
            method=self.config.method, valid=estimate is not None, status=problem)


def run_estimator(config_path: Path, settings: ZenohSettings) -> int:
    config = load_toml_config(config_path, EstimatorConfig)
    model_path = resolve(config_path.parent, config.model)
    try:
        model = load_model(model_path)
    except (OSError, ValueError) as error:
        raise ConfigError(f"{config_path}: model {model_path}: {error}") from None
    estimator = PoseEstimator(model, config)
    warm = estimator.warm_up()

    with Node("estimator", config.robot_id, settings, status_period_s=config.status_period_s) as node:
        poses = node.publisher(ESTIMATOR_POSE)
        chained = node.publisher(ESTIMATOR_CHAINED)
        node.subscribe(CAMERA_CALIBRATION, estimator.set_calibration)
        correspondences = node.latest(MATCHER_CORRESPONDENCES)
        node.mark_ready(f"{model.summary()}; warm (goal view: {warm.n_inliers} inliers, "
                        f"|t| {np.hypot(warm.t_x, warm.t_y) * 1000:.2f} mm)")
        while not node.stop_requested:
            matches = correspondences.take(timeout_s=0.5)
            if matches is None:
                continue
            estimate, problem = estimator.estimate(matches)
            source = matches.header.source_stamp_ns
            poses.publish(estimator.pose_message(poses.header(source_stamp_ns=source, frame_id="camera"), matches,
                                                 estimate, problem))
            if estimate is None:
                node.count("invalid_poses")
                continue
            z = chained_state_from_pose(estimate.pose)
            chained.publish(ChainedState(header=chained.header(source_stamp_ns=source), z0=z.z0, z1=z.z1, z2=z.z2))
    return 0
