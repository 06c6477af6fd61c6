"""What the estimator says when it cannot give a pose, and the flags it puts on a pose it gives."""

from __future__ import annotations

import enum


class Reason(str, enum.Enum):
    """Why no pose could be estimated."""

    SHAPE_MISMATCH = "shape_mismatch"  # arrays of different lengths or wrong widths
    NON_FINITE = "non_finite"  # NaN or ±inf in the input
    BAD_DEPTH = "bad_depth"  # a reference depth X* ≤ 0
    TOO_FEW_POINTS = "too_few_points"  # fewer usable points than the method needs
    NEAR_CAMERA_HEIGHT = "near_camera_height"  # too many points with y ≈ 0, where y*/y blows up
    DEGENERATE_GEOMETRY = "degenerate_geometry"  # the points do not determine (θ, t_x, t_y)
    NO_CONSENSUS = "no_consensus"  # the robust loop found no pose that enough points agree with
    NUMERICAL_FAILURE = "numerical_failure"  # a non-finite intermediate result (should not happen)


class EstimationError(ValueError):
    """No pose could be estimated from this input; `reason` says why."""

    def __init__(self, reason: Reason, message: str) -> None:
        super().__init__(f"{reason.value}: {message}")
        self.reason = reason


class Status(enum.IntFlag):
    """Flags on a pose that was estimated; OK (0) means nothing to report."""

    OK = 0
    # (The values are fixed: accelerated.py's kernel returns these bits.)
    # Some points had y or y* ≈ 0 (at the camera's height) or y, y* of opposite
    # signs, and were left out of the closed form (they still count in the refinement).
    POINTS_EXCLUDED_FROM_CLOSED_FORM = 1
    # The refinement stopped at its iteration limit before its convergence test passed.
    NOT_CONVERGED = 2
    # The robust loop stopped at its iteration limit before reaching the requested confidence.
    RANSAC_ITERATION_LIMIT = 4
    # The covariance is large or ill-conditioned (Fisher information near singular).
    WEAKLY_DETERMINED = 8
    # The closed form found two equally good θ (see closed_form.AMBIGUITY_*); the refinement
    # started from the one of least cost Φ (which need not be the one of least reprojection error).
    CLOSED_FORM_AMBIGUOUS = 16
