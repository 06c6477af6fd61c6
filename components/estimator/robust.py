"""RANSAC over the paper's closed form: which matches agree with one pose.

Each hypothesis is the closed form (closed_form.py) on a random sample of
`SAMPLE_SIZE` points; it is scored on all points by the squared reprojection
error in pixels, truncated at the threshold (MSAC: Σ min(eᵀWe, τ²), lower is
better, which ranks hypotheses with equal inlier counts by how well they fit).
Hypotheses are drawn in batches and solved together (the closed form
broadcasts over samples).  The number of hypotheses adapts to the best inlier
ratio w so far: k = log(1 − confidence) / log(1 − w^SAMPLE_SIZE), capped.
Sampling uses a numpy Generator, so a seed makes the result reproducible;
the random numbers are drawn up front (`draw_uniforms`, one row per
hypothesis) and mapped to samples of the usable points, so the numba kernel
(accelerated.py) takes exactly the same samples in the same order.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from components.estimator import closed_form
from components.estimator.errors import EstimationError, Reason
from components.estimator.refine import ReprojectionModel, squared_errors_px_batch

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

SAMPLE_SIZE = 3  # the closed form's minimum (closed_form.MIN_POINTS)
BATCH = 32


@dataclass(frozen=True)
class Consensus:
    theta: float
    t_x: float
    t_y: float
    inliers: BoolArray
    hypotheses: int  # closed-form solves tried
    reached_confidence: bool


def required_hypotheses(inlier_ratio: float, confidence: float, sample_size: int = SAMPLE_SIZE) -> float:
    """How many samples give one all-inlier sample with probability `confidence`."""
    good = inlier_ratio**sample_size
    if good >= 1.0:
        return 1.0
    if good <= 0.0:
        return math.inf
    return math.log(1.0 - confidence) / math.log(1.0 - good)


def draw_uniforms(rng: np.random.Generator, count: int, sample_size: int = SAMPLE_SIZE) -> FloatArray:
    """The random numbers behind `count` samples, (count, sample_size) in [0, 1).

    Drawn before the pool of usable points is known, so that the numba kernel
    can be handed them and map them itself (`samples_from_uniforms`).
    """
    return rng.random((count, sample_size))


@functools.lru_cache(maxsize=8)
def _seeded_uniforms(seed: int, count: int) -> FloatArray:
    uniforms = draw_uniforms(np.random.default_rng(seed), count)
    uniforms.flags.writeable = False
    return uniforms


def uniforms_for(rng: np.random.Generator | int | None, count: int) -> FloatArray:
    """RANSAC's random numbers: from a Generator, or from a seed (computed once per seed and count:
    seeding a Generator costs more than a whole estimate)."""
    if isinstance(rng, np.random.Generator):
        return draw_uniforms(rng, count)
    if rng is None:
        return draw_uniforms(np.random.default_rng(), count)
    return _seeded_uniforms(int(rng), int(count))


def samples_from_uniforms(uniforms: FloatArray, pool: IntArray) -> IntArray:
    """Samples of distinct entries of `pool`, one per row of `uniforms`, (count, sample_size).

    The k-th pick takes one of the pool_size − k values not picked yet:
    floor(u·(pool_size − k)), then moved past each earlier pick in increasing
    order of those picks.
    """
    size = len(pool)
    count, sample_size = uniforms.shape
    picks = np.empty((count, sample_size), dtype=np.int64)
    for k in range(sample_size):
        draw = np.minimum((uniforms[:, k] * (size - k)).astype(np.int64), size - k - 1)
        earlier = np.sort(picks[:, :k], axis=1)
        for j in range(k):
            draw += draw >= earlier[:, j]
        picks[:, k] = draw
    return pool[picks]


def find_consensus(
    model: ReprojectionModel,
    x_ref: FloatArray,
    y_ref: FloatArray,
    depth_ref: FloatArray,
    x_cur: FloatArray,
    y_cur: FloatArray,
    sample_pool: IntArray,
    *,
    threshold_px: float,
    confidence: float,
    uniforms: FloatArray,
) -> Consensus:
    """The best closed-form hypothesis from samples of `sample_pool`, and its inliers (eᵀWe < τ²)."""
    if len(sample_pool) < SAMPLE_SIZE:
        raise EstimationError(
            Reason.TOO_FEW_POINTS, f"{len(sample_pool)} points usable by the closed form; RANSAC samples {SAMPLE_SIZE}"
        )
    tau2 = threshold_px * threshold_px
    # All samples are drawn up front so that the numba kernel (accelerated.py),
    # given the same Generator, sees the same ones; they are then taken in order
    # and the loop stops as soon as `needed` hypotheses have been tried.
    samples = samples_from_uniforms(uniforms, sample_pool)
    best_score = math.inf
    best: tuple[float, float, float] | None = None
    best_inliers = np.zeros(model.n, dtype=bool)
    max_hypotheses = len(samples)
    needed = float(max_hypotheses)
    tried = 0
    while tried < min(needed, max_hypotheses):
        batch = samples[tried : tried + BATCH]
        sums = closed_form.pair_sums(x_ref[batch], y_ref[batch], x_cur[batch], y_cur[batch])
        rotation = closed_form.rotation_from_sums(sums)
        t_x, t_y = closed_form.translation_least_squares(
            x_ref[batch], y_ref[batch], depth_ref[batch], x_cur[batch], y_cur[batch],
            rotation.sin_theta, rotation.cos_theta,
        )
        theta = np.arctan2(rotation.sin_theta, rotation.cos_theta)
        usable = rotation.well_posed & np.isfinite(theta) & np.isfinite(t_x) & np.isfinite(t_y)
        safe = np.where(usable, 1.0, 0.0)
        errors = squared_errors_px_batch(model, theta * safe, t_x * safe, t_y * safe)
        scores = np.where(usable, np.minimum(errors, tau2).sum(axis=1), math.inf)
        for k in range(len(batch)):
            if tried >= needed:
                break
            tried += 1
            if scores[k] < best_score:
                best_score = float(scores[k])
                best = (float(theta[k]), float(t_x[k]), float(t_y[k]))
                best_inliers = errors[k] < tau2
                needed = required_hypotheses(np.count_nonzero(best_inliers) / model.n, confidence)
    if best is None or np.count_nonzero(best_inliers) < SAMPLE_SIZE:
        raise EstimationError(Reason.NO_CONSENSUS, f"no pose fits {SAMPLE_SIZE} or more points within {threshold_px} px")
    return Consensus(*best, inliers=best_inliers, hypotheses=tried, reached_confidence=tried >= needed)
