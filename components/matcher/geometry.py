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


def _linear_terms(reference_xy: FloatArray, query_xy: FloatArray, fx: float, fy: float) -> FloatArray:
    """(5, N, 4): the epipolar residual of each match and its derivative per pixel of each of its four
    image coordinates (x, y, x*, y*), all linear in e; times e they give what Sampson's distance needs."""
    xs, ys = reference_xy[:, 0], reference_xy[:, 1]
    x, y = query_xy[:, 0], query_xy[:, 1]
    terms = np.zeros((5, len(x), 4))
    terms[0] = np.column_stack((ys, x * ys, y, y * xs))  # residual e₁y* + e₂xy* + e₃y + e₄yx*
    terms[1, :, 1] = ys / fx  # ∂/∂x
    terms[2, :, 2], terms[2, :, 3] = 1.0 / fy, xs / fy  # ∂/∂y
    terms[3, :, 3] = y / fx  # ∂/∂x*
    terms[4, :, 0], terms[4, :, 1] = 1.0 / fy, x / fy  # ∂/∂y*
    return terms


def _sampson(terms: FloatArray, e: FloatArray) -> tuple[FloatArray, FloatArray]:
    """|residual| and the gradient's norm [per px] of each match under e (4,) → (N,), or (K, 4) → (N, K)."""
    values = terms @ e.T
    return np.abs(values[0]), np.sqrt(np.einsum("j...,j...->...", values[1:], values[1:]))


def _distance_px(residual: FloatArray, gradient: FloatArray) -> FloatArray:
    with np.errstate(divide="ignore", invalid="ignore"):
        distance = residual / gradient
    return np.where(gradient > 0, distance, np.where(residual > 0, np.inf, 0.0))


def sampson_distance_px(e: FloatArray, reference_xy: FloatArray, query_xy: FloatArray,
                        fx: float, fy: float) -> FloatArray:
    """Sampson distance [px] of each correspondence to e; e may be (4,) or (K, 4) → (N,) or (K, N)."""
    residual, gradient = _sampson(_linear_terms(reference_xy, query_xy, fx, fy), np.asarray(e, dtype=float))
    return _distance_px(residual, gradient).T


def _null_vectors(rows: FloatArray) -> FloatArray:
    """The null vector of each (3, 4) matrix of a (K, 3, 4) stack, by cofactors; (K, 4)."""
    columns = [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]
    minors = np.stack([np.linalg.det(rows[:, :, c]) for c in columns], axis=1)
    return minors * np.array([1.0, -1.0, 1.0, -1.0])


def _refit(rows: FloatArray, weights: FloatArray) -> FloatArray:
    """The e (unit, sign free) minimising the weighted residuals: the weighted rows' least singular vector, as
    the least eigenvector of their 4 × 4 scatter (half the cost of the SVD of the (N, 4) rows, on every tracked
    frame; squaring the condition is harmless at float64 for rows of normalised coordinates)."""
    weighted = rows * weights[:, None]
    _, vectors = np.linalg.eigh(weighted.T @ weighted)
    return vectors[:, 0]


def verify_planar_motion(reference_xy: FloatArray, query_xy: FloatArray, fx: float, fy: float, *,
                         threshold_px: float = 2.0, iterations: int = 256,
                         min_matches: int = 5, seed: int = 0, prior: FloatArray | None = None,
                         prior_support: float = 0.9) -> VerificationResult:
    """RANSAC on the planar-motion epipolar constraint; see the module doc.

    reference_xy, query_xy: (N, 2) normalised coordinates of tentative matches.
    fx, fy: the query camera's focal lengths, to express distances in pixels.
    prior: a model e (4,) the matches are expected to fit (the previous frame's, when tracking):
    when at least `prior_support` of them are its inliers, it replaces the random hypotheses as the
    start of the local optimisation (a frame's motion barely moves e; the refit follows it). Below
    that support the prior is ignored and RANSAC runs as without it, so a wrong prior costs time only.
    """
    n = len(reference_xy)
    if n < max(min_matches, MINIMAL_SAMPLE + 1):
        return VerificationResult(np.ones(n, bool), np.zeros(n), np.zeros(4), verified=False)
    terms = _linear_terms(reference_xy, query_xy, fx, fy)
    rows = terms[0]
    model = None
    if prior is not None and np.all(np.isfinite(prior)) and np.linalg.norm(prior) > 1e-12:
        candidate = np.asarray(prior, dtype=float) / np.linalg.norm(prior)
        residual, gradient = _sampson(terms, candidate)
        inliers = _distance_px(residual, gradient) <= threshold_px
        if inliers.sum() >= prior_support * n:
            model = candidate
    if model is None:
        rng = np.random.default_rng(seed)
        # Three distinct indices per hypothesis: the argsort of random keys is a cheap way.
        samples = np.argsort(rng.random((iterations, n)), axis=1)[:, :MINIMAL_SAMPLE] if n <= 64 else \
            _distinct_triples(rng, n, iterations)
        hypotheses = _null_vectors(rows[samples])
        norms = np.linalg.norm(hypotheses, axis=1)
        hypotheses = hypotheses[norms > 1e-12] / norms[norms > 1e-12, None]
        if len(hypotheses) == 0:
            return VerificationResult(np.ones(n, bool), np.zeros(n), np.zeros(4), verified=False)
        distances = _distance_px(*_sampson(terms, hypotheses))
        # MSAC score: truncated squared distance, so a tighter fit wins among equal counts.
        cost = np.minimum(distances, threshold_px) ** 2
        model = hypotheses[int(np.argmin(cost.sum(axis=0)))]
        residual, gradient = _sampson(terms, model)
        inliers = _distance_px(residual, gradient) <= threshold_px
    for _ in range(3):  # local optimisation: Sampson-weighted least squares on the inliers
        if inliers.sum() < MINIMAL_SAMPLE + 1:
            break
        refit = _refit(rows[inliers], 1.0 / np.maximum(gradient[inliers], 1e-12))
        refit_residual, refit_gradient = _sampson(terms, refit)
        refit_inliers = _distance_px(refit_residual, refit_gradient) <= threshold_px
        if refit_inliers.sum() < inliers.sum():
            break
        converged = np.array_equal(refit_inliers, inliers)
        model, inliers, residual, gradient = refit, refit_inliers, refit_residual, refit_gradient
        if converged:  # the same inliers again: they are the verdict; more reweighting would only polish e
            break
    residuals = _distance_px(residual, gradient)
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
