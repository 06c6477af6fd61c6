"""Geometric verification of tentative matches: the epipolar geometry of planar motion.

Between the goal camera F* and the current camera F the object moves rigidly as
P = R(θ)P* + T with R a rotation about the camera z axis and T = (t_x, t_y, 0)
(paper eq. (eqeq1)).  The essential matrix E = [T]×R then has only four
non-zero entries, and the epipolar constraint pᵀ E p* = 0 for the bearings
p = (1, x, y), p* = (1, x*, y*) (paper eqs. (feature1), (xiyi2d)) reads

    e₁·y* + e₂·x·y* + e₃·y + e₄·y·x* = 0,
    e = (t_y, −t_x, −t_y cosθ + t_x sinθ, t_y sinθ + t_x cosθ),

linear in e (up to scale).  Three correspondences fix e, so RANSAC draws
triples (all hypotheses at once, vectorised), scores every match by its
Sampson distance in pixels, and refits e on the inliers.  This is the true
geometry of the problem, holds for planar objects (where a general fundamental
matrix is degenerate) and costs well under a millisecond.

Known blind spots (inherent to the geometry, not to the method):
- a point at the camera's height (y = y* = 0) satisfies the constraint for any
  motion, so a wrong match along the horizon line is not caught;
- at T = 0 (at the goal) every E of the correct θ fits: the check still rejects
  matches inconsistent with a rotation about the vertical axis, but weakly.
The estimator's own robust loop sees what slips through.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

MINIMAL_SAMPLE = 3


@dataclass(frozen=True)
class VerificationResult:
    inliers: BoolArray  # (N,) which matches agree with the fitted geometry
    residuals_px: FloatArray  # (N,) Sampson distance [px] under the final model
    model: FloatArray  # the fitted e (4,), unit norm; zeros when nothing could be fitted
    verified: bool  # False when there were too few matches to verify (then all are kept)


def _design_rows(reference_xy: FloatArray, query_xy: FloatArray) -> FloatArray:
    xs, ys = reference_xy[:, 0], reference_xy[:, 1]
    x, y = query_xy[:, 0], query_xy[:, 1]
    return np.column_stack((ys, x * ys, y, y * xs))


def sampson_distance_px(e: FloatArray, reference_xy: FloatArray, query_xy: FloatArray,
                        fx: float, fy: float) -> FloatArray:
    """Sampson distance [px] of each correspondence to e; e may be (4,) or (K, 4) → (N,) or (K, N)."""
    xs, ys = reference_xy[:, 0], reference_xy[:, 1]
    x, y = query_xy[:, 0], query_xy[:, 1]
    e = np.atleast_2d(e)
    e1, e2, e3, e4 = (e[:, i : i + 1] for i in range(4))
    residual = e1 * ys + e2 * x * ys + e3 * y + e4 * y * xs
    # First-order change of the residual per pixel of each of the four image coordinates.
    gradient_sq = ((e2 * ys) / fx) ** 2 + ((e3 + e4 * xs) / fy) ** 2 + \
        ((e4 * y) / fx) ** 2 + ((e1 + e2 * x) / fy) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        distance = np.abs(residual) / np.sqrt(gradient_sq)
    distance = np.where(gradient_sq > 0, distance, np.where(np.abs(residual) > 0, np.inf, 0.0))
    return distance[0] if distance.shape[0] == 1 else distance


def _null_vectors(rows: FloatArray) -> FloatArray:
    """The null vector of each (3, 4) matrix of a (K, 3, 4) stack, by cofactors; (K, 4)."""
    columns = [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]
    minors = np.stack([np.linalg.det(rows[:, :, c]) for c in columns], axis=1)
    return minors * np.array([1.0, -1.0, 1.0, -1.0])


def _refit(rows: FloatArray, weights: FloatArray) -> FloatArray:
    _, _, vt = np.linalg.svd(rows * weights[:, None], full_matrices=False)
    return vt[-1]


def verify_planar_motion(reference_xy: FloatArray, query_xy: FloatArray, fx: float, fy: float, *,
                         threshold_px: float = 2.0, iterations: int = 256,
                         min_matches: int = 5, seed: int = 0) -> VerificationResult:
    """RANSAC on the planar-motion epipolar constraint; see the module doc.

    reference_xy, query_xy: (N, 2) normalised coordinates of tentative matches.
    fx, fy: the query camera's focal lengths, to express distances in pixels.
    """
    n = len(reference_xy)
    if n < max(min_matches, MINIMAL_SAMPLE + 1):
        return VerificationResult(np.ones(n, bool), np.zeros(n), np.zeros(4), verified=False)
    rows = _design_rows(reference_xy, query_xy)
    rng = np.random.default_rng(seed)
    # Three distinct indices per hypothesis: the argsort of random keys is a cheap way.
    samples = np.argsort(rng.random((iterations, n)), axis=1)[:, :MINIMAL_SAMPLE] if n <= 64 else \
        _distinct_triples(rng, n, iterations)
    hypotheses = _null_vectors(rows[samples])
    norms = np.linalg.norm(hypotheses, axis=1)
    hypotheses = hypotheses[norms > 1e-12] / norms[norms > 1e-12, None]
    if len(hypotheses) == 0:
        return VerificationResult(np.ones(n, bool), np.zeros(n), np.zeros(4), verified=False)
    distances = sampson_distance_px(hypotheses, reference_xy, query_xy, fx, fy)
    # MSAC score: truncated squared distance, so a tighter fit wins among equal counts.
    cost = np.minimum(distances, threshold_px) ** 2
    best = hypotheses[int(np.argmin(cost.sum(axis=1)))]
    inliers = sampson_distance_px(best, reference_xy, query_xy, fx, fy) <= threshold_px
    model = best
    for _ in range(3):  # local optimisation: Sampson-weighted least squares on the inliers
        if inliers.sum() < MINIMAL_SAMPLE + 1:
            break
        weights = 1.0 / np.maximum(_gradient_norm(model, reference_xy[inliers], query_xy[inliers], fx, fy), 1e-12)
        refit = _refit(rows[inliers], weights)
        refit_distance = sampson_distance_px(refit, reference_xy, query_xy, fx, fy)
        refit_inliers = refit_distance <= threshold_px
        if refit_inliers.sum() < inliers.sum():
            break
        model, inliers = refit, refit_inliers
    residuals = sampson_distance_px(model, reference_xy, query_xy, fx, fy)
    return VerificationResult(inliers, residuals, model, verified=True)


def verify_fundamental(reference_px: FloatArray, query_px: FloatArray, *, threshold_px: float = 2.0,
                       min_matches: int = 8) -> VerificationResult:
    """The general alternative: OpenCV's fundamental-matrix RANSAC on pixels (degenerate for planes)."""
    import cv2

    n = len(reference_px)
    if n < max(min_matches, 8):
        return VerificationResult(np.ones(n, bool), np.zeros(n), np.zeros(4), verified=False)
    fundamental, mask = cv2.findFundamentalMat(reference_px.astype(np.float64), query_px.astype(np.float64),
                                               cv2.FM_RANSAC, threshold_px, 0.999)
    if fundamental is None or mask is None:
        return VerificationResult(np.zeros(n, bool), np.full(n, np.inf), np.zeros(4), verified=True)
    return VerificationResult(mask.ravel().astype(bool), np.zeros(n), np.zeros(4), verified=True)


def _gradient_norm(e: FloatArray, reference_xy: FloatArray, query_xy: FloatArray,
                   fx: float, fy: float) -> FloatArray:
    xs, ys = reference_xy[:, 0], reference_xy[:, 1]
    x, y = query_xy[:, 0], query_xy[:, 1]
    e1, e2, e3, e4 = e
    return np.sqrt(((e2 * ys) / fx) ** 2 + ((e3 + e4 * xs) / fy) ** 2 + ((e4 * y) / fx) ** 2 +
                   ((e1 + e2 * x) / fy) ** 2)


def _distinct_triples(rng: np.random.Generator, n: int, count: int) -> npt.NDArray[np.intp]:
    """(count, 3) index triples without repeats within a triple (rejection of the rare repeats)."""
    triples = rng.integers(0, n, size=(count * 2, MINIMAL_SAMPLE))
    distinct = (triples[:, 0] != triples[:, 1]) & (triples[:, 0] != triples[:, 2]) & \
        (triples[:, 1] != triples[:, 2])
    triples = triples[distinct]
    while len(triples) < count:  # practically never: n > 64 makes repeats rare
        extra = rng.integers(0, n, size=(count, MINIMAL_SAMPLE))
        keep = (extra[:, 0] != extra[:, 1]) & (extra[:, 0] != extra[:, 2]) & (extra[:, 1] != extra[:, 2])
        triples = np.concatenate((triples, extra[keep]))
    return triples[:count]
