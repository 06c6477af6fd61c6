"""The feature matcher's pure core: a query image against the reference model → correspondences.

Per frame:
1. preprocess and describe the query exactly as the reference was described
   (the model's FeatureSettings; only the query's feature budget may differ);
2. tentative matches: query → model 2-nearest neighbours with Lowe's ratio test,
   then a mutual (cross) check: the model feature's own nearest query feature
   must be the same one, which also makes the matches one-to-one;
3. geometric verification: RANSAC on the planar-motion epipolar constraint
   (geometry.py; the true geometry of the problem), or a fundamental matrix,
   or none;
4. when the model holds its reference image, each survivor moved onto its taught patch
   (subpixel.py: a detector's pixel is 0.6-0.8 px off, an aligned one 0.05-0.1 px); those that
   cannot be aligned are left out, unless too few would remain;
5. the survivors' reference indices, query pixels and normalised coordinates
   (x, y) = (Y/X, Z/X) (paper eq. (feature1), distortion removed with the live
   calibration), and `lost` when fewer than `min_matches` survive.

Only object features are matched: the model holds nothing else (teaching kept
the features inside the object region).
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from typing import Annotated, Any

import msgspec
import numpy as np
import numpy.typing as npt

from components.matcher.geometry import verify_fundamental, verify_planar_motion
from components.matcher.subpixel import AlignmentSettings, PatchAligner
from interfaces.features import FeatureExtractor, FeatureSettings, keypoint_arrays
from interfaces.messages import FeatureCorrespondences, Image
from interfaces.reference_model import ReferenceModel

FloatArray = npt.NDArray[np.float64]

# Neighbours fetched per query descriptor: the best, and enough others to find the
# best at another point when the same corner was described at two or three levels.
_NEIGHBOURS = 3


class Verification(enum.StrEnum):
    PLANAR = "planar"  # planar-motion epipolar RANSAC (default)
    FUNDAMENTAL = "fundamental"  # OpenCV fundamental-matrix RANSAC
    NONE = "none"


class MatcherSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """How to match a query against the model.

    max_features: the query's feature budget (0: the model's own).
    ratio: Lowe's ratio test, best/second-best descriptor distance below it.
    mutual: keep a match only if it is also the model feature's best query match.
    max_distance: absolute descriptor distance cap (0: none); Hamming bits for
        binary descriptors, L2 for SIFT.
    verification_threshold_px: Sampson (or epipolar) distance for an inlier.
    min_matches: fewer verified matches than this and the frame is "lost".
    """

    max_features: Annotated[int, msgspec.Meta(ge=0, le=20000)] = 1000
    ratio: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.8
    mutual: bool = True
    max_distance: Annotated[float, msgspec.Meta(ge=0.0)] = 0.0
    verification: Verification = Verification.PLANAR
    verification_threshold_px: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 2.0
    ransac_iterations: Annotated[int, msgspec.Meta(ge=8, le=100000)] = 256
    min_matches: Annotated[int, msgspec.Meta(ge=1, le=10000)] = 12
    same_point_radius_px: Annotated[float, msgspec.Meta(ge=0.0, le=20.0)] = 2.5
    seed: int = 0


@dataclass(frozen=True)
class ReferenceFeatures:
    """What the matcher needs of a reference: descriptors, where they were (px and normalised), how described."""

    descriptors: npt.NDArray[Any]
    pixels: FloatArray
    normalized: FloatArray
    feature: FeatureSettings
    # The reference image (grey, as taught) and each feature's depth: what aligning needs (subpixel.py).
    image: npt.NDArray[np.uint8] | None = None
    depths: FloatArray | None = None
    mask: npt.NDArray[np.uint8] | None = None  # the object's region in the image (non-zero)

    def __post_init__(self) -> None:
        n = len(self.descriptors)
        if self.pixels.shape != (n, 2) or self.normalized.shape != (n, 2):
            raise ValueError(f"reference arrays disagree: {n} descriptors, pixels {self.pixels.shape}, "
                             f"normalized {self.normalized.shape}")
        if (self.image is None) != (self.depths is None) or (self.depths is not None and self.depths.shape != (n,)):
            raise ValueError("a reference image needs a depth per feature, and the reverse")
        if self.descriptors.dtype != self.feature.descriptor_dtype:
            raise ValueError(f"{self.feature.type.value} descriptors must be "
                             f"{np.dtype(self.feature.descriptor_dtype).name}, got {self.descriptors.dtype}")


class MatchMode(enum.StrEnum):
    """How a frame's correspondences were found (components/matcher/tracking.py)."""

    FULL = "full"  # detect, describe and match against the whole model
    TRACKED = "tracked"  # the previous frame's matches followed by optical flow, each checked against its model point
    TOPPED_UP = "topped_up"  # tracked, plus new model points from a detection where the tracks do not cover


@dataclass(frozen=True)
class MatchResult:
    reference_indices: npt.NDArray[np.int64]  # (M,) indices into the model
    pixels: FloatArray  # (M, 2) u, v in the query image
    normalized: FloatArray  # (M, 2) x, y (distortion removed)
    distances: FloatArray  # (M,) descriptor distances
    keypoints_detected: int
    tentative: int  # after ratio and mutual checks, before verification
    verified: bool  # False when too few tentative matches to verify
    lost: bool
    timings_s: dict[str, float] = field(default_factory=dict)  # detect, match, verify
    mode: MatchMode = MatchMode.FULL
    # The query keypoints' size, angle and octave (ORB/SIFT conventions), per match: a tracker
    # describes the point again at its tracked position with them, without detecting.
    keypoint_size: npt.NDArray[np.float32] = field(default_factory=lambda: np.zeros(0, np.float32))
    keypoint_angle: npt.NDArray[np.float32] = field(default_factory=lambda: np.zeros(0, np.float32))
    keypoint_octave: npt.NDArray[np.int32] = field(default_factory=lambda: np.zeros(0, np.int32))
    tracked: int = 0  # how many of the matches were followed from the previous frame
    reanchored: bool = False  # a background full matching was merged into the tracks before this frame

    def __len__(self) -> int:
        return int(self.reference_indices.shape[0])


def correspondences_message(result: MatchResult, model: ReferenceModel, image: Image, header_factory,  # noqa: ANN001
                            stamp_ns: int | None) -> FeatureCorrespondences:
    """The message of one frame's matches: stamped with the image's source stamp (latency traces to the
    camera frame); `header_factory(source_stamp_ns=, frame_id=, stamp_ns=)` makes the header (a
    publisher's, with its sequence number)."""
    source = image.header.source_stamp_ns or image.header.stamp_ns
    return FeatureCorrespondences(
        header=header_factory(source_stamp_ns=source, frame_id="camera", stamp_ns=stamp_ns),
        model_id=model.model_id,
        # tolist() converts in C: a Python loop over 300 points cost ~0.5 ms a frame.
        reference_indices=result.reference_indices.tolist(),
        pixels=list(map(tuple, result.pixels.tolist())),
        normalized=list(map(tuple, result.normalized.tolist())),
        keypoints_detected=result.keypoints_detected, lost=result.lost)


class FeatureMatcher:
    """Matches query images against one reference; keep one per model and reuse it."""

    def __init__(self, reference: ReferenceFeatures, settings: MatcherSettings = MatcherSettings(),
                 alignment: AlignmentSettings = AlignmentSettings()) -> None:
        import cv2

        self.reference = reference
        self.settings = settings
        self.alignment = alignment
        query_features = reference.feature
        if settings.max_features:
            query_features = query_features.with_max_features(settings.max_features)
        self.extractor = FeatureExtractor(query_features)
        norm = cv2.NORM_HAMMING if reference.feature.binary else cv2.NORM_L2
        self._matcher = cv2.BFMatcher(norm, crossCheck=False)
        self._point_of = group_same_points(reference.pixels, settings.same_point_radius_px)
        self.aligner = None
        if alignment.enabled and reference.image is not None and reference.depths is not None:
            self.aligner = PatchAligner(self.extractor.preprocess(reference.image), reference.pixels,
                                        reference.depths, alignment, reference.mask)

    @classmethod
    def for_model(cls, model: Any, settings: MatcherSettings = MatcherSettings(),
                  alignment: AlignmentSettings = AlignmentSettings()) -> FeatureMatcher:
        """A matcher for a ReferenceModel (interfaces/reference_model.py)."""
        image = model.reference_image
        return cls(ReferenceFeatures(model.descriptors, model.pixels, model.normalized, model.feature, image,
                                     model.depths if image is not None else None, model.reference_mask),
                   settings, alignment)

    def twin(self) -> FeatureMatcher:
        """Another matcher of the same reference and settings (for another thread: OpenCV's objects are not shared)."""
        return FeatureMatcher(self.reference, self.settings, self.alignment)

    def match(self, image: npt.NDArray[Any], camera: Any) -> MatchResult:
        """Match one query image; `camera` is its PinholeCamera (interfaces/camera_model.py)."""
        from interfaces.camera_model import normalize_pixels

        start = time.perf_counter()
        gray = self.extractor.preprocess(image)
        keypoints, descriptors = self.extractor.detect_and_compute_preprocessed(gray)
        detected = time.perf_counter()
        arrays = keypoint_arrays(keypoints, self.extractor.settings, image.shape)
        query_px = arrays["pixels"]
        query_idx, reference_idx, distances = self._tentative(descriptors)
        matched = time.perf_counter()
        pixels = query_px[query_idx]
        normalized = normalize_pixels(camera, pixels) if len(pixels) else np.zeros((0, 2))
        keep, verified = self.verify(reference_idx, pixels, normalized, camera)
        done = time.perf_counter()
        chosen = np.flatnonzero(keep)
        pixels, normalized = pixels[chosen], normalized[chosen]
        if self.aligner is not None and len(chosen):
            alignment = self.aligner.align(gray, reference_idx[chosen], pixels)
            kept = alignment.kept(self.settings.min_matches, self.alignment.min_aligned_fraction)
            chosen, pixels = chosen[kept], alignment.pixels[kept]
            normalized = normalize_pixels(camera, pixels)
        aligned_at = time.perf_counter()
        count = len(chosen)
        query = query_idx[chosen]
        return MatchResult(
            reference_indices=reference_idx[chosen].astype(np.int64), pixels=pixels,
            normalized=normalized, distances=distances[chosen], keypoints_detected=len(keypoints),
            tentative=len(query_idx), verified=verified, lost=count < self.settings.min_matches,
            timings_s={"detect": detected - start, "match": matched - detected, "verify": done - matched,
                       "align": aligned_at - done},
            keypoint_size=arrays["size"][query], keypoint_angle=arrays["angle"][query],
            keypoint_octave=arrays["octave"][query])

    def _tentative(self, descriptors: npt.NDArray[Any]
                   ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], FloatArray]:
        """Ratio test against the best match at another point, mutual check, one match per point."""
        empty = (np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0))
        reference = self.reference.descriptors
        if len(descriptors) < 2 or len(reference) < 2:
            return empty
        k = min(_NEIGHBOURS, len(reference))
        pairs = self._matcher.knnMatch(descriptors, reference, k=k)
        # (Nq, k) arrays of neighbour indices and distances; rows with fewer than k are padded.
        # (One flat comprehension, not an element-wise loop: ~3000 DMatch objects a frame.)
        if all(len(pair) == k for pair in pairs):
            flat = np.array([(m.trainIdx, m.distance) for pair in pairs for m in pair], dtype=np.float64)
            index = flat[:, 0].astype(np.intp).reshape(len(pairs), k)
            distance = flat[:, 1].reshape(len(pairs), k)
        else:
            index = np.full((len(pairs), k), -1, dtype=np.intp)
            distance = np.full((len(pairs), k), np.inf)
            for row, pair in enumerate(pairs):
                for col, m in enumerate(pair):
                    index[row, col] = m.trainIdx
                    distance[row, col] = m.distance
        valid = index[:, 0] >= 0
        point = np.where(index >= 0, self._point_of[np.maximum(index, 0)], -1)
        # The competitor is the nearest neighbour at another physical point: the same
        # corner described at two pyramid levels is not an ambiguity.
        other = (point != point[:, :1]) & (index >= 0)
        other[:, 0] = False
        has_other = other.any(axis=1)
        competitor = np.where(has_other, distance[np.arange(len(index)), np.argmax(other, axis=1)], np.inf)
        keep = valid & (distance[:, 0] < self.settings.ratio * competitor)
        if self.settings.max_distance:
            keep &= distance[:, 0] <= self.settings.max_distance
        q = np.flatnonzero(keep)
        r, d = index[keep, 0], distance[keep, 0]
        if len(q) == 0:
            return empty
        if self.settings.mutual:
            # The best query feature of each candidate point (over all its descriptors) must be q.
            points = np.unique(self._point_of[r])
            members = np.flatnonzero(np.isin(self._point_of, points))
            backward = self._matcher.match(reference[members], descriptors)
            mutual = np.zeros(len(q), bool)
            if backward:
                rows = np.array([(m.queryIdx, m.trainIdx, m.distance) for m in backward], dtype=np.float64)
                member_point = self._point_of[members[rows[:, 0].astype(np.intp)]]
                # Per point, the query feature its closest descriptor chose (the first on a tie).
                order = np.lexsort((np.arange(len(rows)), rows[:, 2], member_point))
                first = np.ones(len(order), bool)
                first[1:] = member_point[order][1:] != member_point[order][:-1]
                best_points = member_point[order][first]
                best_queries = rows[order][first, 1].astype(np.intp)
                slot = np.searchsorted(best_points, self._point_of[r])
                slot = np.minimum(slot, len(best_points) - 1)
                mutual = (best_points[slot] == self._point_of[r]) & (best_queries[slot] == q)
            q, r, d = q[mutual], r[mutual], d[mutual]
        # One match per physical point: the closest descriptor.
        p = self._point_of[r]
        order = np.lexsort((d, p))
        first = np.ones(len(order), bool)
        first[1:] = p[order][1:] != p[order][:-1]
        chosen = np.sort(order[first])
        return q[chosen], r[chosen], d[chosen]

    def verify(self, reference_idx: npt.NDArray[np.intp], pixels: FloatArray, normalized: FloatArray,
                camera: Any) -> tuple[npt.NDArray[np.bool_], bool]:
        n = len(reference_idx)
        method = self.settings.verification
        if method is Verification.NONE or n == 0:
            return np.ones(n, bool), False
        if method is Verification.PLANAR:
            result = verify_planar_motion(self.reference.normalized[reference_idx], normalized,
                                          camera.fx, camera.fy,
                                          threshold_px=self.settings.verification_threshold_px,
                                          iterations=self.settings.ransac_iterations,
                                          seed=self.settings.seed)
        else:
            result = verify_fundamental(self.reference.pixels[reference_idx], pixels,
                                        threshold_px=self.settings.verification_threshold_px)
        return result.inliers, result.verified


def group_same_points(pixels: FloatArray, radius_px: float) -> npt.NDArray[np.intp]:
    """A point id per reference feature: features within `radius_px` of a leader share its id.

    ORB and SIFT describe one corner at several pyramid levels; those are one
    physical point (one depth), not rivals in the ratio test and not independent
    measurements for the estimator.  Greedy leader clustering in the given
    order (no chaining along an edge); radius 0 makes every feature its own point.
    """
    n = len(pixels)
    ids = np.arange(n, dtype=np.intp)
    if radius_px <= 0 or n == 0:
        return ids
    cell = np.floor(np.asarray(pixels) / radius_px).astype(np.int64)
    leaders: dict[tuple[int, int], list[int]] = {}
    for i in range(n):
        cx, cy = int(cell[i, 0]), int(cell[i, 1])
        found = -1
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for leader in leaders.get((cx + dx, cy + dy), ()):
                    if np.hypot(*(pixels[i] - pixels[leader])) <= radius_px:
                        found = leader
                        break
                if found >= 0:
                    break
            if found >= 0:
                break
        if found >= 0:
            ids[i] = ids[found]
        else:
            leaders.setdefault((cx, cy), []).append(i)
    return ids
