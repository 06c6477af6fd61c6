"""Teaching, the pure core: reference image + object region + depth → ReferenceModel.

1. Candidates: keypoints detected in the object region's bounding box (grown by
   a margin, so the detector's budget is spent near the object and its border
   test does not cut the object's edge), described with the model's
   FeatureSettings; those outside the exact mask are dropped (`outside_mask`).
2. Depth for each candidate, from a depth image (depth.py) or from a second
   view (two_view.py).
3. Drops, each candidate with the first reason that applies, in this order:
   outside mask; no depth / depth discontinuity (depth image) or no match in
   the second view / inconsistent / too uncertain (two views); depth out of
   range; near the camera's height (|v* − c_y| below `min_abs_y_px`, where the
   paper's ratios y*/y blow up).
4. The kept features' pixels, normalised coordinates (paper eq. (xiyi2d),
   distortion removed), depths X*, their standard deviations and descriptors
   become the model; the dropped ones are recorded with their reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any

import msgspec
import numpy as np
import numpy.typing as npt

from components.matcher.teach.depth import DepthTolerance, depth_at_pixels
from components.matcher.teach.region import bounding_box
from components.matcher.teach.two_view import (
    BaselineError,
    TwoViewDepth,
    check_baseline,
    motion_from_epipolar_model,
    triangulate_planar,
)
from interfaces.features import FeatureExtractor, FeatureSettings, keypoint_arrays
from interfaces.frames import RelativePose
from interfaces.images import to_gray
from interfaces.messages import CameraCalibration
from interfaces.reference_model import (
    DepthSource,
    DropReason,
    ReferenceModel,
    SelectionRecord,
    default_model_id,
    stamp_free_calibration,
    utc_now,
)

FloatArray = npt.NDArray[np.float64]
UInt8Image = npt.NDArray[np.uint8]

# Two-view tracking (track_into_second_view).
_DEPTH_NEIGHBOURS = 5
_MAX_SLIP_PX = 4.0
_MAX_MATCH_DISAGREEMENT_PX = 3.0
_MAX_FORWARD_BACKWARD_PX = 0.5

# The reference is described once, off line: a bigger budget than a query's.
DEFAULT_REFERENCE_FEATURES = FeatureSettings(max_features=2000)


class TeachError(ValueError):
    """Teaching could not produce a usable model (no features kept, images of the wrong size...)."""


class TeachSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """What teaching keeps; see the module doc for the order of the checks.

    depth_noise_per_m2: a depth sensor's noise σ = k·X² (0 for the simulator's
        exact depth; about 0.0015 for a structured-light RGB-D camera).
    pixel_sigma: assumed position noise [px] of a tracked point (Lucas–Kanade after the plane
        warp: ≈ 0.1–0.2 px measured on synthetic views) for the two-view depth σ.
    max_relative_sigma: two views: drop a point whose σ_X*/X* exceeds it.
    max_residual_px: two views: drop a point whose reprojection error exceeds it.
    min_features: fewer kept features than this is an error, not a model.
    """

    feature: FeatureSettings = DEFAULT_REFERENCE_FEATURES
    region_margin_px: Annotated[int, msgspec.Meta(ge=0, le=1000)] = 16
    min_depth_m: Annotated[float, msgspec.Meta(gt=0.0)] = 0.1
    max_depth_m: Annotated[float, msgspec.Meta(gt=0.0)] = 30.0
    min_abs_y_px: Annotated[float, msgspec.Meta(ge=0.0)] = 2.0
    depth_window_radius: Annotated[int, msgspec.Meta(ge=0, le=10)] = 1
    depth_edge_abs_m: Annotated[float, msgspec.Meta(gt=0.0)] = 0.03
    depth_edge_relative: Annotated[float, msgspec.Meta(ge=0.0)] = 0.02
    depth_scale_m: Annotated[float, msgspec.Meta(gt=0.0)] = 0.001
    depth_noise_per_m2: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0
    pixel_sigma: Annotated[float, msgspec.Meta(gt=0.0)] = 0.3
    max_relative_sigma: Annotated[float, msgspec.Meta(gt=0.0)] = 0.05
    max_residual_px: Annotated[float, msgspec.Meta(gt=0.0)] = 2.0
    min_features: Annotated[int, msgspec.Meta(ge=1)] = 10


@dataclass(frozen=True)
class Candidates:
    """Keypoints of the reference image in and around the object region."""

    pixels: FloatArray
    normalized: FloatArray
    descriptors: npt.NDArray[Any]
    size: npt.NDArray[np.float32]
    angle: npt.NDArray[np.float32]
    response: npt.NDArray[np.float32]
    octave: npt.NDArray[np.int32]
    reasons: npt.NDArray[np.int16]  # 0 = still kept, else a DropReason code

    def __len__(self) -> int:
        return len(self.pixels)

    def drop(self, where: npt.NDArray[np.bool_], reason: DropReason) -> None:
        """Give `reason` to the candidates in `where` that have none yet."""
        self.reasons[where & (self.reasons == 0)] = int(reason)


def find_candidates(image: UInt8Image, mask: UInt8Image, calibration: CameraCalibration,
                    settings: TeachSettings) -> Candidates:
    """Detect and describe in the region's bounding box; mark those outside the mask."""
    from interfaces.calibration_file import pinhole_camera
    from interfaces.camera_model import normalize_pixels

    _check_image(image, calibration, "reference image")
    if mask.shape != image.shape[:2]:
        raise TeachError(f"mask is {mask.shape[1]}x{mask.shape[0]}, the image {image.shape[1]}x{image.shape[0]}")
    x, y, w, h = bounding_box(mask, settings.region_margin_px)
    box = np.zeros(mask.shape, dtype=np.uint8)
    box[y : y + h, x : x + w] = 255
    keypoints, descriptors = FeatureExtractor(settings.feature).detect_and_compute(image, box)
    fields = keypoint_arrays(keypoints, settings.feature, image.shape)
    pixels = fields["pixels"]
    normalized = normalize_pixels(pinhole_camera(calibration), pixels) if len(pixels) else np.zeros((0, 2))
    candidates = Candidates(pixels, normalized, descriptors, fields["size"], fields["angle"],
                            fields["response"], fields["octave"], np.zeros(len(pixels), dtype=np.int16))
    if len(pixels):
        cols = np.clip(np.rint(pixels[:, 0]).astype(int), 0, mask.shape[1] - 1)
        rows = np.clip(np.rint(pixels[:, 1]).astype(int), 0, mask.shape[0] - 1)
        candidates.drop(mask[rows, cols] == 0, DropReason.OUTSIDE_MASK)
    return candidates


def teach_with_depth(image: UInt8Image, mask: UInt8Image, depth_m: FloatArray,
                     calibration: CameraCalibration, settings: TeachSettings = TeachSettings(), *,
                     depth_source: DepthSource = DepthSource.RGBD_DEPTH, model_id: str | None = None,
                     name: str = "model", provenance: dict[str, Any] | None = None) -> ReferenceModel:
    """A model from a depth image registered to the reference image (metres, 0 = no value)."""
    if depth_m.shape != image.shape[:2]:
        raise TeachError(f"depth is {depth_m.shape[1]}x{depth_m.shape[0]}, the image "
                         f"{image.shape[1]}x{image.shape[0]}: they must be registered")
    candidates = find_candidates(image, mask, calibration, settings)
    tolerance = DepthTolerance(settings.depth_window_radius, settings.depth_edge_abs_m,
                               settings.depth_edge_relative)
    depths, reasons = depth_at_pixels(depth_m, candidates.pixels, tolerance)
    for reason in (DropReason.NO_DEPTH, DropReason.DEPTH_DISCONTINUITY):
        candidates.drop(reasons == reason, reason)
    # Quantisation of the depth unit (uniform: σ = unit/√12) and the sensor's own noise.
    sigma = np.sqrt(settings.depth_scale_m**2 / 12.0 + (settings.depth_noise_per_m2 * depths**2) ** 2)
    details = {"depth_scale_m": settings.depth_scale_m, "depth_noise_per_m2": settings.depth_noise_per_m2}
    return _finish(candidates, depths, sigma, calibration, settings, depth_source, model_id, name,
                   {**(provenance or {}), **details}, image, mask)


def teach_two_view(image_goal: UInt8Image, image_back: UInt8Image, mask: UInt8Image,
                   calibration: CameraCalibration, motion: RelativePose,
                   settings: TeachSettings = TeachSettings(), *, model_id: str | None = None,
                   name: str = "model", provenance: dict[str, Any] | None = None,
                   matcher_settings: Any = None, motion_from_images: bool = True) -> ReferenceModel:
    """A model whose depths are triangulated from a second view after the camera motion `motion`.

    motion: (θ, t_x, t_y) mapping goal-view points into the second view,
    P′ = R(θ)P* + T; straight back by d is two_view.straight_back(d). With motion_from_images
    the rotation and the direction of travel are read from the matches and only the length
    is `motion`'s (odometry misses the yaw that wheel slip puts in; False: `motion` as given).
    The second view is matched against the goal view's candidates with the
    matcher core (ratio, mutual and planar-motion checks).
    """
    from components.matcher.core import FeatureMatcher, MatcherSettings, ReferenceFeatures
    from interfaces.calibration_file import pinhole_camera
    from interfaces.camera_model import normalize_pixels

    check_baseline(motion)
    _check_image(image_back, calibration, "second image")
    candidates = find_candidates(image_goal, mask, calibration, settings)
    usable = np.flatnonzero(candidates.reasons == 0)
    if len(usable) < 2:
        raise TeachError(f"only {len(usable)} features in the object region of the goal image")
    # Every descriptor of a point is matched on its own here (same_point_radius_px = 0):
    # each candidate needs its own position in the second view.
    matcher_settings = matcher_settings or MatcherSettings(max_features=settings.feature.max_features,
                                                           min_matches=1, same_point_radius_px=0.0)
    reference = ReferenceFeatures(candidates.descriptors[usable], candidates.pixels[usable],
                                  candidates.normalized[usable], settings.feature)
    camera = pinhole_camera(calibration)
    matches = FeatureMatcher(reference, matcher_settings).match(image_back, camera)
    matched = usable[matches.reference_indices]
    odometry = motion
    # The rotation and the direction of travel from the images, the length from the odometry
    # (two_view.motion_from_epipolar_model): first from the descriptor matches, to track by...
    if motion_from_images:
        motion = _motion_seen(candidates.normalized[matched], matches.normalized, camera, odometry,
                              matcher_settings)
    tracked, back_pixels = track_into_second_view(image_goal, image_back, candidates, usable, matched,
                                                  matches.pixels, motion, calibration)
    candidates.drop(~tracked, DropReason.NOT_MATCHED_IN_SECOND_VIEW)
    has_match = tracked
    second_xy = np.zeros_like(candidates.normalized)
    if has_match.any():
        second_xy[has_match] = normalize_pixels(camera, back_pixels[has_match])
    if has_match.any() and motion_from_images:
        # ... then from the tracked points, to a fraction of a pixel, to triangulate with.
        motion = _motion_seen(candidates.normalized[has_match], second_xy[has_match], camera, odometry,
                              matcher_settings)

    depths = np.zeros(len(candidates))
    sigma = np.full(len(candidates), np.inf)
    if has_match.any():
        solved: TwoViewDepth = triangulate_planar(candidates.normalized[has_match], second_xy[has_match], motion,
                                                  calibration.fx, calibration.fy, settings.pixel_sigma)
        depths[has_match], sigma[has_match] = solved.depths, solved.sigma_m
        inconsistent = np.zeros(len(candidates), bool)
        inconsistent[has_match] = (solved.residual_px > settings.max_residual_px) | (solved.depths <= 0)
        candidates.drop(inconsistent, DropReason.TRIANGULATION_INCONSISTENT)
        uncertain = np.zeros(len(candidates), bool)
        with np.errstate(divide="ignore", invalid="ignore"):
            uncertain[has_match] = ~(solved.sigma_m <= settings.max_relative_sigma * np.abs(solved.depths))
        candidates.drop(uncertain, DropReason.TRIANGULATION_UNCERTAIN)
    details = {"motion": {"theta": motion.theta, "t_x": motion.t_x, "t_y": motion.t_y},
               "odometry_motion": {"theta": odometry.theta, "t_x": odometry.t_x, "t_y": odometry.t_y},
               "baseline_m": math.hypot(motion.t_x, motion.t_y), "pixel_sigma": settings.pixel_sigma,
               "second_view_keypoints": matches.keypoints_detected, "second_view_matches": len(matches)}
    return _finish(candidates, depths, sigma, calibration, settings, DepthSource.TWO_VIEW, model_id, name,
                   {**(provenance or {}), **details}, image_goal, mask)


def _motion_seen(reference_xy: FloatArray, second_xy: FloatArray, camera: Any, odometry: RelativePose,
                 settings: Any) -> RelativePose:
    """The motion between the views the matches' planar-motion model says, scaled to the odometry's baseline;
    the odometry's own when the matches cannot say (too few, or a motion no straight drive back makes)."""
    from components.matcher.geometry import verify_planar_motion

    if len(reference_xy) < _MIN_MATCHES_FOR_MOTION:
        return odometry
    fit = verify_planar_motion(reference_xy, second_xy, camera.fx, camera.fy,
                               threshold_px=settings.verification_threshold_px,
                               iterations=settings.ransac_iterations, seed=settings.seed)
    if not fit.verified or int(fit.inliers.sum()) < _MIN_MATCHES_FOR_MOTION:
        return odometry
    seen = motion_from_epipolar_model(fit.model, odometry)
    if seen is None:
        return odometry
    try:
        check_baseline(seen)
    except BaselineError:
        return odometry
    return seen


_MIN_MATCHES_FOR_MOTION = 20


def track_into_second_view(image_goal: UInt8Image, image_back: UInt8Image, candidates: Candidates,
                           usable: npt.NDArray[np.intp], matched: npt.NDArray[np.intp], matched_px: FloatArray,
                           motion: RelativePose, calibration: CameraCalibration
                           ) -> tuple[npt.NDArray[np.bool_], FloatArray]:
    """Where each usable candidate is in the second view, to a fraction of a pixel.

    Descriptor matches give a position only to within the keypoint detector's
    quantisation (a pixel or more at coarse pyramid levels), which at a short
    baseline is a large depth error.  So every usable candidate is tracked from
    the goal image into the second one with pyramidal Lucas–Kanade, started at
    its descriptor match when it has one and elsewhere where the depths of its
    nearest matched neighbours predict it, and kept only when tracking back lands
    within 0.5 px of where it started and it stayed within 3 px of its match (4 px
    of the prediction when it had none).
    """
    import cv2

    from interfaces.images import to_gray

    n = len(candidates)
    tracked = np.zeros(n, bool)
    back = np.zeros((n, 2))
    if len(matched) < 3 or len(usable) == 0:
        return tracked, back
    fx, fy = calibration.fx, calibration.fy
    preliminary = triangulate_planar(candidates.normalized[matched],
                                     _normalized_without_distortion(matched_px, calibration), motion, fx, fy)
    good = np.isfinite(preliminary.depths) & (preliminary.depths > 0) & \
        (preliminary.residual_px < 3.0)
    if good.sum() < 3:
        return tracked, back
    anchors, anchor_depths = matched[good], preliminary.depths[good]
    typical_depth = float(np.median(anchor_depths))
    # The second view is about the goal view seen through the homography of a
    # fronto-parallel plane at the typical depth: warping the goal image by it
    # removes most of the scale change, which Lucas–Kanade (translation only) cannot model.
    homography = _plane_homography_px(typical_depth, motion, calibration)
    goal_gray, back_gray = to_gray(image_goal), to_gray(image_back)
    warped_goal = cv2.warpPerspective(goal_gray, homography, (back_gray.shape[1], back_gray.shape[0]),
                                      flags=cv2.INTER_LINEAR)
    start = cv2.perspectiveTransform(candidates.pixels[usable].reshape(-1, 1, 2), homography).reshape(-1, 2)
    # Each point starts where the median depth of its nearest matched neighbours puts it,
    # and may move only a few pixels from there: Lucas–Kanade can otherwise slide along
    # a repetitive texture to a wrong place that tracks back consistently.
    gaps = np.linalg.norm(candidates.pixels[usable][:, None, :] - candidates.pixels[anchors][None, :, :], axis=2)
    nearest = np.argsort(gaps, axis=1)[:, : min(_DEPTH_NEIGHBOURS, len(anchors))]
    local_depth = np.median(anchor_depths[nearest], axis=1)
    guess = _project_at_depths(candidates.normalized[usable], local_depth, motion, calibration)
    allowed = np.full(len(usable), _MAX_SLIP_PX)
    position = {int(c): k for k, c in enumerate(usable)}
    for candidate, pixel in zip(matched, matched_px):
        guess[position[int(candidate)]] = pixel
        allowed[position[int(candidate)]] = _MAX_MATCH_DISAGREEMENT_PX
    window = dict(winSize=(15, 15), maxLevel=2,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 0.01))
    start32 = start.astype(np.float32).reshape(-1, 1, 2)
    forward, status, _ = cv2.calcOpticalFlowPyrLK(warped_goal, back_gray, start32,
                                                  guess.astype(np.float32).reshape(-1, 1, 2),
                                                  flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **window)
    returned, status_back, _ = cv2.calcOpticalFlowPyrLK(back_gray, warped_goal, forward, start32.copy(),
                                                        flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **window)
    forward, returned = forward.reshape(-1, 2).astype(np.float64), returned.reshape(-1, 2)
    ok = (status.ravel() == 1) & (status_back.ravel() == 1) & \
        (np.linalg.norm(returned - start, axis=1) < _MAX_FORWARD_BACKWARD_PX) & np.isfinite(forward).all(axis=1) & \
        (np.linalg.norm(forward - guess, axis=1) <= allowed)
    tracked[usable] = ok
    back[usable] = forward
    return tracked, back


def _normalized_without_distortion(pixels: FloatArray, calibration: CameraCalibration) -> FloatArray:
    from interfaces.calibration_file import pinhole_camera
    from interfaces.camera_model import normalize_pixels

    return normalize_pixels(pinhole_camera(calibration), pixels)


def _project_at_depths(reference_xy: FloatArray, depths: FloatArray, motion: RelativePose,
                       calibration: CameraCalibration) -> FloatArray:
    from interfaces.calibration_file import pinhole_camera
    from interfaces.camera_model import project_points
    from interfaces.frames import rotation_about_camera_z

    points = depths[:, None] * np.column_stack((np.ones(len(reference_xy)), reference_xy))
    moved = points @ rotation_about_camera_z(motion.theta).T + np.array([motion.t_x, motion.t_y, 0.0])
    moved[:, 0] = np.maximum(moved[:, 0], 1e-3)
    return project_points(pinhole_camera(calibration), moved)


def _plane_homography_px(depth: float, motion: RelativePose, calibration: CameraCalibration) -> FloatArray:
    """Pixel homography goal → second view of the plane X* = depth (distortion ignored).

    In bearings b = (1, x, y): P* = depth·b*, P = R P* + T = (depth·R + T e₁ᵀ) b*.
    """
    from interfaces.frames import rotation_about_camera_z

    bearing_from_pixel = np.array([[0.0, 0.0, 1.0],
                                   [1.0 / calibration.fx, 0.0, -calibration.cx / calibration.fx],
                                   [0.0, 1.0 / calibration.fy, -calibration.cy / calibration.fy]])
    in_bearings = depth * rotation_about_camera_z(motion.theta) + \
        np.outer([motion.t_x, motion.t_y, 0.0], [1.0, 0.0, 0.0])
    homography = np.linalg.inv(bearing_from_pixel) @ in_bearings @ bearing_from_pixel
    return homography / homography[2, 2]


def _finish(candidates: Candidates, depths: FloatArray, sigma: FloatArray, calibration: CameraCalibration,
            settings: TeachSettings, depth_source: DepthSource, model_id: str | None, name: str,
            provenance: dict[str, Any], image: UInt8Image, mask: UInt8Image) -> ReferenceModel:
    candidates.drop((depths < settings.min_depth_m) | (depths > settings.max_depth_m),
                    DropReason.DEPTH_OUT_OF_RANGE)
    candidates.drop(np.abs(candidates.pixels[:, 1] - calibration.cy) < settings.min_abs_y_px,
                    DropReason.NEAR_CAMERA_HEIGHT)
    kept = candidates.reasons == 0
    selection = SelectionRecord(candidates=len(candidates), kept=int(kept.sum()),
                                dropped_pixels=candidates.pixels[~kept].astype(np.float64),
                                dropped_reasons=candidates.reasons[~kept].astype(np.int16))
    if selection.kept < settings.min_features:
        raise TeachError(f"only {selection.kept} features kept (at least {settings.min_features} needed)\n"
                         + selection.report())
    descriptors = np.ascontiguousarray(candidates.descriptors[kept])
    kept_depths = depths[kept].astype(np.float64)
    return ReferenceModel(
        model_id=model_id or default_model_id(name, descriptors, kept_depths),
        feature=settings.feature, image_width=calibration.width, image_height=calibration.height,
        calibration=stamp_free_calibration(calibration), pixels=candidates.pixels[kept].astype(np.float64),
        normalized=candidates.normalized[kept].astype(np.float64), depths=kept_depths,
        depth_sigma=sigma[kept].astype(np.float64), descriptors=descriptors,
        keypoint_size=candidates.size[kept], keypoint_angle=candidates.angle[kept],
        keypoint_response=candidates.response[kept], keypoint_octave=candidates.octave[kept],
        selection=selection, depth_source=depth_source, provenance=provenance, created_utc=utc_now(),
        reference_image=to_gray(image), reference_mask=np.where(mask > 0, 255, 0).astype(np.uint8))


def _check_image(image: UInt8Image, calibration: CameraCalibration, what: str) -> None:
    height, width = image.shape[:2]
    if (width, height) != (calibration.width, calibration.height):
        raise TeachError(f"{what} is {width}x{height}, the calibration is for "
                         f"{calibration.width}x{calibration.height}")
