"""Sub-pixel correspondences: each match moved to where its taught patch, seen as the query sees it, fits.

Why: a detector puts a keypoint on its pyramid level's pixel grid (ORB has no sub-pixel step), so a
match is off the pixel its model point was taught at by 0.6–0.8 px (median, the simulator's frames
against their true projections), and a tracked match keeps that offset frame after frame. Far from
the goal the object is 60–100 points on a small patch of the image, and those fixed offsets, not
noise a filter could average, are the estimate's error: 5–40 mm at 3.5–4 m (σ 11–22 mm).
Aligning each taught patch to the query takes them to 0.05–0.1 px.

Per match i, taught at pixel u_i of the reference image and found at q_i in the query:

1. The local affine map A_i of the view change (reference pixels → query pixels) from the other
   matches around it: a least-squares fit of their offsets from i, over its `neighbours` nearest in
   the reference image, weighted by how close their taught depth is to i's (points of the same
   surface move alike; a point behind an edge does not), ridge-regularised toward the affine map of
   all the matches (so a lone point, or a row of collinear ones, gets the global map). No pose is
   needed, so this works in the matcher, before the estimator.
2. The reference patch around u_i resampled through A_i onto the query's pixel grid around q_i, from
   the reference image blurred for the scale (the query sees the object smaller: without the blur
   the resampled patch would alias).
3. Both patches brought to the same mean and contrast: exposure and gain differ between teaching
   and now.
4. Lucas–Kanade without a pyramid (the error is a pixel or two), inverse-compositional, for the shift
   of the taught patch that fits the query best, all matches at once in numpy. Each pixel of the patch
   is weighted by whether it is the object (the taught mask, and inside the reference image): a
   corner on the object's outline would otherwise be pulled by whatever is behind it now. OpenCV's
   calcOpticalFlowPyrLK has no per-pixel weight, hence our own ~40 lines.
   A match whose patch cannot be aligned (off either image, too little of it on the object, too
   little texture to fix a shift both ways, a fit still far from the query, or a move of more than
   `max_shift_px`: another corner) keeps its pixel and is marked not aligned.

The two images' pixels are the raw pixels (distortion in): the affine map is local, so a distorted
lens is one more smooth warp it absorbs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import msgspec
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
UInt8Image = npt.NDArray[np.uint8]

# Scales (query px per reference px) the reference image is kept blurred for, each for the band
# around it; the blur makes a reference pixel as wide as a query pixel at that scale (a Gaussian of
# σ 0.5 px for the camera's own, grown to 0.5 / scale).
_BLUR_SCALES = (1.0, 0.7, 0.5, 0.35, 0.25, 0.18)
_DEPTH_AS_PX = 50.0
_ROBUST_ITERATIONS = 3
_ROBUST_SCALE_PX = 1.5
_MIN_OBJECT_SHARE = 0.3  # of the window on the object (the mask), else not aligned
_MIN_EIGENVALUE = 4.0  # grey levels² per px² per pixel at contrast 40: texture to fix a shift both ways
_CONVERGED_PX = 0.005
_CONTRAST = 40.0  # the normalised patches' standard deviation (grey levels around 128)


class AlignmentSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """How the matches are aligned to their taught patches (module doc)."""

    enabled: bool = True
    window_px: Annotated[int, msgspec.Meta(ge=5, le=51)] = 11  # the compared patch (odd)
    max_shift_px: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 3.0
    neighbours: Annotated[int, msgspec.Meta(ge=3, le=64)] = 10
    # Neighbours count fully within this fraction of the point's depth (a Gaussian weight).
    depth_tolerance: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.05
    # The pull toward the global affine map, in neighbours at 10 px (a sum of weighted squared offsets).
    ridge_px2: Annotated[float, msgspec.Meta(ge=0.0)] = 100.0
    passes: Annotated[int, msgspec.Meta(ge=1, le=5)] = 1
    # An aligned patch still this different from the query's (mean absolute difference, grey levels
    # with both at contrast 40) was fitted to something else: the match keeps its pixel.
    max_residual: Annotated[float, msgspec.Meta(gt=0.0, le=255.0)] = 15.0
    # A frame's matches that could not be aligned are left out while at least this share of them
    # (and the matcher's min_matches) were aligned; below it all are kept, the others at their pixels.
    min_aligned_fraction: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.5
    lk_iterations: Annotated[int, msgspec.Meta(ge=1, le=100)] = 20


@dataclass(frozen=True)
class Alignment:
    pixels: FloatArray  # (N, 2) the aligned pixels (the given ones where not aligned)
    aligned: npt.NDArray[np.bool_]  # (N,)
    residual: FloatArray  # (N,) the aligned patches' mean absolute difference (grey levels at contrast 40)
    attempted: npt.NDArray[np.bool_]  # (N,) those it tried to align (`only`)

    def kept(self, min_count: int, min_fraction: float) -> npt.NDArray[np.bool_]:
        """Which matches to keep: all but those it tried and could not align, while at least `min_count`
        remain and `min_fraction` of those tried were aligned; else every one (the unaligned at their own
        pixels). Those that would not align are mostly on the object's outline, where a detector's corner
        is no point of the object."""
        keep = ~self.attempted | self.aligned
        if int(keep.sum()) >= min_count and int(self.aligned.sum()) >= min_fraction * int(self.attempted.sum()):
            return keep
        return np.ones(len(self.aligned), bool)


class PatchAligner:
    """Aligns matches of one reference image (module doc). Keep one per model and reuse it."""

    def __init__(self, reference_gray: UInt8Image, reference_pixels: FloatArray, reference_depths: FloatArray,
                 settings: AlignmentSettings = AlignmentSettings(), reference_mask: UInt8Image | None = None) -> None:
        import cv2

        if reference_gray.ndim != 2 or reference_gray.dtype != np.uint8:
            raise ValueError(f"the reference image must be 8-bit grey, got {reference_gray.dtype} "
                             f"{reference_gray.shape}")
        if reference_pixels.shape != (len(reference_depths), 2):
            raise ValueError(f"reference pixels {reference_pixels.shape} and depths {reference_depths.shape} disagree")
        if reference_mask is not None and reference_mask.shape != reference_gray.shape:
            raise ValueError(f"the reference mask {reference_mask.shape} is not the image's {reference_gray.shape}")
        if settings.window_px % 2 == 0:
            raise ValueError(f"window_px must be odd, got {settings.window_px}")
        self.settings = settings
        self._pixels = np.asarray(reference_pixels, np.float64)
        self._depths = np.asarray(reference_depths, np.float64)
        image = reference_gray.astype(np.float32)
        self._blurred = [image if scale >= 1.0 else
                         cv2.GaussianBlur(image, (0, 0), 0.5 * math.sqrt(1.0 / scale**2 - 1.0))
                         for scale in _BLUR_SCALES]
        self._shape = reference_gray.shape
        self._mask = None if reference_mask is None else (reference_mask > 0).astype(np.float32)
        self._half = settings.window_px // 2
        # The template's grid, centred on the match: the window and a pixel around it (for its gradient).
        offsets = np.arange(-(self._half + 1), self._half + 2, dtype=np.float32)
        self._grid = np.stack(np.meshgrid(offsets, offsets))

    def align(self, query_gray: UInt8Image, reference_indices: npt.NDArray[np.integer],
              pixels: FloatArray, only: npt.NDArray[np.bool_] | None = None) -> Alignment:
        """The matches (model indices, query pixels) moved onto their taught patches; `only`: align just
        these (the others, unchanged and not aligned, still shape the view change around them)."""
        n = len(reference_indices)
        pixels = np.asarray(pixels, np.float64).reshape(n, 2)
        aligned = np.zeros(n, bool)
        residual = np.full(n, np.inf)
        chosen = np.ones(n, bool) if only is None else np.asarray(only, bool)
        if n < 3 or not self.settings.enabled or not chosen.any():
            return Alignment(pixels.copy(), aligned, residual, np.zeros(n, bool))
        reference = self._pixels[reference_indices]
        current = pixels.copy()
        rows = np.flatnonzero(chosen)
        for _ in range(self.settings.passes):
            maps = local_affine_maps(reference, current, self._depths[reference_indices],
                                     neighbours=self.settings.neighbours,
                                     depth_tolerance=self.settings.depth_tolerance,
                                     ridge_px2=self.settings.ridge_px2, rows=rows)
            if maps is None:
                break
            current[rows], aligned[rows], residual[rows] = self._step(
                query_gray, reference[rows], pixels[rows], current[rows], maps)
        return Alignment(current, aligned, residual, chosen)

    def _step(self, query_gray: UInt8Image, reference: FloatArray, original: FloatArray, current: FloatArray,
              maps: FloatArray) -> tuple[FloatArray, npt.NDArray[np.bool_], FloatArray]:
        """One alignment of every match: weighted inverse-compositional Lucas–Kanade for a shift."""
        n, w, half = len(reference), self.settings.window_px, self._half
        # The template on a grid one pixel wider than the window (for its gradient), centred on q_i:
        # grid pixel (x, y) is query pixel q_i + (x, y) − (half + 1), reference pixel u_i + A_i⁻¹ of that.
        inverse = np.linalg.inv(maps).astype(np.float32)
        grid_x, grid_y = self._grid
        origin = reference.astype(np.float32)
        source_x = origin[:, 0, None, None] + inverse[:, 0, 0, None, None] * grid_x + inverse[:, 0, 1, None, None] * grid_y
        source_y = origin[:, 1, None, None] + inverse[:, 1, 0, None, None] * grid_x + inverse[:, 1, 1, None, None] * grid_y
        scale = np.sqrt(np.abs(np.linalg.det(maps)))
        band = np.abs(np.log(np.maximum(scale, 1e-6))[:, None] - np.log(_BLUR_SCALES)[None]).argmin(axis=1)
        template = np.empty(source_x.shape, np.float32)
        for level in np.unique(band):
            template[band == level] = _sample(self._blurred[level], source_x[band == level], source_y[band == level])
        # Where the template is the object: the taught mask, and inside the reference image.
        height, width = self._shape
        inside = (source_x >= 0) & (source_x <= width - 1) & (source_y >= 0) & (source_y <= height - 1)
        weight = inside.astype(np.float32)
        if self._mask is not None:
            weight *= _sample(self._mask, source_x, source_y)
        gradient_x = 0.5 * (template[:, 1:-1, 2:] - template[:, 1:-1, :-2])
        gradient_y = 0.5 * (template[:, 2:, 1:-1] - template[:, :-2, 1:-1])
        template, weight = template[:, 1:-1, 1:-1], weight[:, 1:-1, 1:-1]
        total = weight.sum(axis=(1, 2))
        share = weight / np.maximum(total, 1e-6)[:, None, None]
        template, gain = _normalised(template, share)
        # The weighted gradients at the normalised contrast, flat: each iteration's step is two dot products.
        weighted_x = (weight * gradient_x * gain).reshape(n, -1)
        weighted_y = (weight * gradient_y * gain).reshape(n, -1)
        gradient_x, gradient_y = (gradient_x * gain).reshape(n, -1), (gradient_y * gain).reshape(n, -1)
        hessian = np.stack((np.stack((np.einsum("ni,ni->n", weighted_x, gradient_x),
                                      np.einsum("ni,ni->n", weighted_x, gradient_y)), axis=-1),
                            np.stack((np.einsum("ni,ni->n", weighted_x, gradient_y),
                                      np.einsum("ni,ni->n", weighted_y, gradient_y)), axis=-1)), axis=1)
        # Texture enough to fix a shift both ways: the smaller eigenvalue, per unit of weight.
        trace, determinant = hessian[:, 0, 0] + hessian[:, 1, 1], np.linalg.det(hessian)
        smaller = 0.5 * trace - np.sqrt(np.maximum(0.25 * trace**2 - determinant, 0.0))
        usable = (total >= _MIN_OBJECT_SHARE * w * w) & (smaller >= _MIN_EIGENVALUE * np.maximum(total, 1.0))
        inverse_hessian = np.linalg.inv(np.where(usable[:, None, None], hessian, np.eye(2, dtype=np.float32)))
        qh, qw = query_gray.shape[:2]
        reach = half + self.settings.max_shift_px + 1
        usable &= (current[:, 0] >= reach) & (current[:, 0] <= qw - 1 - reach) & \
            (current[:, 1] >= reach) & (current[:, 1] <= qh - 1 - reach)
        query: npt.NDArray[np.float32] = np.asarray(query_gray, np.float32)
        window_x, window_y = grid_x[1:-1, 1:-1], grid_y[1:-1, 1:-1]
        shift = np.zeros((n, 2), np.float32)
        position = current.astype(np.float32)
        residual = np.full(n, np.inf, np.float32)
        # Only the matches still moving are iterated: most settle in a few steps, a few need many.
        active = np.flatnonzero(usable)
        for _ in range(self.settings.lk_iterations):
            if len(active) == 0:
                break
            at_x = (position[active, 0] + shift[active, 0])[:, None, None] + window_x
            at_y = (position[active, 1] + shift[active, 1])[:, None, None] + window_y
            sampled, _ = _normalised(_sample(query, at_x, at_y), share[active])
            difference = (sampled - template[active]).reshape(len(active), -1)
            residual[active] = np.einsum("ni,ni->n", np.abs(difference), share[active].reshape(len(active), -1))
            step = np.einsum("nij,nj->ni", inverse_hessian[active],
                             np.stack((np.einsum("ni,ni->n", difference, weighted_x[active]),
                                       np.einsum("ni,ni->n", difference, weighted_y[active])), axis=-1))
            # Inverse compositional: the template moved by the step is the query at the shift minus it.
            shift[active] -= step
            active = active[np.abs(step).max(axis=1) >= _CONVERGED_PX]
        moved = current + shift.astype(np.float64)
        ok = usable & np.isfinite(moved).all(axis=1) & (residual <= self.settings.max_residual)
        ok &= np.linalg.norm(moved - original, axis=1) <= self.settings.max_shift_px
        return np.where(ok[:, None], moved, original), ok, np.where(ok, residual.astype(np.float64), np.inf)


def _sample(image: npt.NDArray[np.float32], x: npt.NDArray[np.float32], y: npt.NDArray[np.float32]
            ) -> npt.NDArray[np.float32]:
    """Bilinear samples of `image` at (x, y), any shape (remap's maps stay below 32767 rows)."""
    import cv2

    shape = x.shape
    columns = shape[-1]
    flat_x, flat_y = x.reshape(-1, columns), y.reshape(-1, columns)
    rows = flat_x.shape[0]
    out = np.empty((rows, columns), np.float32)
    for begin in range(0, rows, 30000):
        end = min(rows, begin + 30000)
        out[begin:end] = cv2.remap(image, flat_x[begin:end], flat_y[begin:end], cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(shape)


def local_affine_maps(reference: FloatArray, query: FloatArray, depths: FloatArray, *, neighbours: int,
                      depth_tolerance: float, ridge_px2: float,
                      rows: npt.NDArray[np.intp] | None = None) -> FloatArray | None:
    """(len(rows), 2, 2): for each match of `rows` (default: all), the linear part of the view change
    around it (module doc, step 1), its neighbours from all the matches; None when the matches do not
    fix even one global affine map (fewer than 3, or all on a line).

    Robust: a wrong match among the neighbours (verification lets a few through), or the match itself
    a pixel off, must not bend the map, so each fit is an affine map with its own offset over the match
    and its neighbours, reweighted (Cauchy, 1.5 px) by how far each one lies off it."""
    n = len(reference)
    if n < 3:
        return None
    global_map = _robust_global_map(reference, query)
    if global_map is None:
        return None
    rows = np.arange(n) if rows is None else np.asarray(rows, np.intp)
    k = min(neighbours, n - 1)
    # Nearest on the same surface: depth is a third coordinate, log-scaled so that a relative depth
    # difference of one tolerance counts as _DEPTH_AS_PX pixels.
    x, y = reference[:, 0].astype(np.float32), reference[:, 1].astype(np.float32)
    z = (np.log(depths) * (_DEPTH_AS_PX / depth_tolerance)).astype(np.float32)
    squared = (x[rows, None] - x) ** 2 + (y[rows, None] - y) ** 2 + (z[rows, None] - z) ** 2
    squared[np.arange(len(rows)), rows] = np.inf
    nearest = np.argpartition(squared, k - 1, axis=1)[:, :k]
    members = np.concatenate((rows[:, None], nearest), axis=1)
    prior = np.exp(-((np.log(depths[members]) - np.log(depths[rows])[:, None]) / depth_tolerance) ** 2)
    u, q = reference[members], query[members]  # (n, k + 1, 2)
    ridge = ridge_px2 * np.eye(2)
    robust = np.ones_like(prior)
    maps = np.broadcast_to(global_map, (len(rows), 2, 2)).copy()
    for _ in range(_ROBUST_ITERATIONS):
        weight = prior * robust
        share = (weight / weight.sum(axis=1, keepdims=True))[:, None, :]
        du = u - share @ u
        dq = q - share @ q
        # Weighted least squares of dq = A du, pulled toward the global map:
        # (Σ w du duᵀ + λ I) Aᵀ = Σ w du dqᵀ + λ global_mapᵀ.  (Batched matmuls: einsum's are 3x slower.)
        weighted = np.transpose(du * weight[:, :, None], (0, 2, 1))
        normal = weighted @ du + ridge
        right = weighted @ dq + ridge @ global_map.T
        maps = np.transpose(np.linalg.solve(normal, right), (0, 2, 1))
        off = np.linalg.norm(dq - du @ np.transpose(maps, (0, 2, 1)), axis=-1)
        robust = 1.0 / (1.0 + (off / _ROBUST_SCALE_PX) ** 2)
    # A map that folds or collapses the patch is no view of it: the global map instead.
    determinant = np.linalg.det(maps)
    bad = ~np.isfinite(determinant) | (determinant <= 1e-3)
    maps[bad] = global_map
    return maps


def _robust_global_map(reference: FloatArray, query: FloatArray) -> FloatArray | None:
    """The linear part of one affine map of all the matches, reweighted as the local ones (a wrong match
    does not tilt it); None when the matches are on a line or it folds the image."""
    design = np.column_stack((reference, np.ones(len(reference))))
    weight = np.ones(len(reference))
    solution = None
    for _ in range(_ROBUST_ITERATIONS + 1):
        root = np.sqrt(weight)[:, None]
        solution, _, rank, _ = np.linalg.lstsq(design * root, query * root, rcond=None)
        if rank < 3:
            return None
        off = np.linalg.norm(design @ solution - query, axis=1)
        weight = 1.0 / (1.0 + (off / (2.0 * _ROBUST_SCALE_PX)) ** 2)
    assert solution is not None
    linear: FloatArray = np.asarray(solution[:2].T, np.float64)
    return linear if np.linalg.det(linear) > 1e-3 else None


def _normalised(patches: npt.NDArray[np.float32], share: npt.NDArray[np.float32]
                ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """The patches at mean 128 and contrast _CONTRAST over their pixels weighted by `share` (summing to 1 per
    patch), and the gain that took them there."""
    mean = np.einsum("nij,nij->n", share, patches)[:, None, None]
    centred = patches - mean
    spread = np.sqrt(np.einsum("nij,nij->n", share, centred * centred))[:, None, None]
    gain = _CONTRAST / np.maximum(spread, 1.0)
    return centred * gain + 128.0, gain
