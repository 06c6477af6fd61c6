"""Aligning matches to their taught patches (components/matcher/subpixel.py), against known warps."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from components.matcher import synthetic
from components.matcher.core import FeatureMatcher
from components.matcher.subpixel import AlignmentSettings, PatchAligner, local_affine_maps
from components.matcher.teach.core import TeachSettings, teach_with_depth
from interfaces.calibration_file import calibration_message, pinhole_camera
from interfaces.frames import RelativePose
from interfaces.reference_model import DepthSource

MAPS = dict(neighbours=10, depth_tolerance=0.05, ridge_px2=100.0)


def _texture(seed: int, shape: tuple[int, int] = (480, 640)) -> np.ndarray:
    """Blobs at several scales: corners everywhere, as on a printed or woven surface."""
    rng = np.random.default_rng(seed)
    image = np.zeros(shape, np.float32)
    for sigma in (1.5, 3.0, 6.0):
        image += cv2.GaussianBlur(rng.normal(0.0, 1.0, shape).astype(np.float32), (0, 0), sigma) * sigma
    image = (image - image.mean()) / image.std() * 45.0 + 128.0
    return np.clip(image, 0, 255).astype(np.uint8)


def test_local_maps_recover_a_known_view_change_exactly() -> None:
    rng = np.random.default_rng(3)
    reference = rng.uniform(50, 600, (80, 2))
    linear = np.array([[0.52, 0.04], [-0.03, 0.47]])
    query = reference @ linear.T + [40.0, 25.0]
    maps = local_affine_maps(reference, query, np.full(80, 2.0), **MAPS)
    assert maps is not None
    np.testing.assert_allclose(maps, np.broadcast_to(linear, maps.shape), atol=1e-9)


def test_local_maps_follow_each_surface_by_its_depth() -> None:
    # Two surfaces side by side in the image, seen at different scales (one nearer than the other):
    # each point's map is its own surface's, not a blend, because neighbours are weighted by depth.
    rng = np.random.default_rng(4)
    reference = rng.uniform(100, 500, (120, 2))
    near = np.arange(120) % 2 == 0
    depths = np.where(near, 1.5, 3.0)
    linear_near, linear_far = np.diag([0.40, 0.40]), np.diag([0.60, 0.62])
    query = np.where(near[:, None], reference @ linear_near.T, reference @ linear_far.T + [30.0, 10.0])
    maps = local_affine_maps(reference, query, depths, **MAPS)
    assert maps is not None
    np.testing.assert_allclose(maps[near], np.broadcast_to(linear_near, maps[near].shape), atol=0.02)
    np.testing.assert_allclose(maps[~near], np.broadcast_to(linear_far, maps[~near].shape), atol=0.02)


def test_local_maps_need_three_points_off_a_line() -> None:
    line = np.column_stack((np.linspace(0, 100, 10), np.zeros(10)))
    assert local_affine_maps(line, line * 0.5, np.ones(10), **MAPS) is None
    assert local_affine_maps(line[:2], line[:2], np.ones(2), **MAPS) is None


@pytest.fixture(scope="module")
def warped() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A reference image, the query it becomes under a known affine view change (half size, a little
    rotated and sheared, moved), and reference points with their true query pixels."""
    reference = _texture(11)
    linear = np.array([[0.55, 0.06], [-0.05, 0.50]])
    offset = np.array([150.0, 110.0])
    # The query as a camera would take it: the reference low-passed for the smaller scale, then sampled.
    blurred = cv2.GaussianBlur(reference, (0, 0), 0.9)
    query = cv2.warpAffine(blurred, np.hstack((linear, offset[:, None])), (640, 480), flags=cv2.INTER_LINEAR)
    rng = np.random.default_rng(5)
    points = rng.uniform([80, 80], [560, 400], (150, 2))
    truth = points @ linear.T + offset
    return reference, query, points, truth


def test_aligned_matches_land_on_their_true_pixels(warped) -> None:  # noqa: ANN001
    reference, query, points, truth = warped
    aligner = PatchAligner(reference, points, np.full(len(points), 2.0))
    rng = np.random.default_rng(6)
    # A detector's error: up to a pixel and a bit in each direction.
    found = truth + rng.uniform(-1.2, 1.2, truth.shape)
    result = aligner.align(query, np.arange(len(points)), found)
    before = np.linalg.norm(found - truth, axis=1)
    after = np.linalg.norm(result.pixels - truth, axis=1)
    assert result.aligned.mean() > 0.95
    assert np.median(after[result.aligned]) < 0.05 and np.percentile(after[result.aligned], 95) < 0.15
    assert np.median(before) > 0.7


def test_alignment_holds_through_a_change_of_exposure(warped) -> None:  # noqa: ANN001
    reference, query, points, truth = warped
    darker = np.clip(query.astype(np.float32) * 0.55 + 20.0, 0, 255).astype(np.uint8)
    aligner = PatchAligner(reference, points, np.full(len(points), 2.0))
    found = truth + np.random.default_rng(7).uniform(-1.0, 1.0, truth.shape)
    result = aligner.align(darker, np.arange(len(points)), found)
    after = np.linalg.norm(result.pixels - truth, axis=1)
    assert result.aligned.mean() > 0.95 and np.median(after[result.aligned]) < 0.08


def test_a_match_to_something_else_keeps_its_pixel(warped) -> None:  # noqa: ANN001
    reference, query, points, truth = warped
    query = query.copy()
    # Another texture pasted over the true spot of point 0: its patch no longer fits there.
    x, y = np.round(truth[0]).astype(int)
    query[y - 20:y + 21, x - 20:x + 21] = _texture(99)[:41, :41]
    aligner = PatchAligner(reference, points, np.full(len(points), 2.0))
    found = truth + 0.8
    result = aligner.align(query, np.arange(len(points)), found)
    assert not result.aligned[0]
    np.testing.assert_array_equal(result.pixels[0], found[0])
    clear = np.abs(truth - truth[0]).max(axis=1) > 20 + 10 + 4  # windows off the pasted square
    assert result.aligned[clear].mean() > 0.95


def test_a_match_at_the_edge_of_the_query_keeps_its_pixel(warped) -> None:  # noqa: ANN001
    reference, query, points, truth = warped
    aligner = PatchAligner(reference, points, np.full(len(points), 2.0))
    found = truth.copy()
    found[0] = [3.0, 240.0]  # the patch would reach past the image's left edge
    result = aligner.align(query, np.arange(len(points)), found)
    assert not result.aligned[0] and np.array_equal(result.pixels[0], found[0])


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="8-bit grey"):
        PatchAligner(np.zeros((10, 10), np.float32), np.zeros((1, 2)), np.ones(1))
    with pytest.raises(ValueError, match="disagree"):
        PatchAligner(np.zeros((10, 10), np.uint8), np.zeros((2, 2)), np.ones(1))
    with pytest.raises(ValueError, match="odd"):
        PatchAligner(np.zeros((10, 10), np.uint8), np.zeros((1, 2)), np.ones(1), AlignmentSettings(window_px=20))


def test_the_matcher_aligns_its_matches_on_a_rendered_view() -> None:
    """Full matching of a rendered box against its true projection, aligned and not."""
    intrinsics = synthetic.Intrinsics()
    calibration = calibration_message(640, 480, intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
    camera = pinhole_camera(calibration)
    scene = synthetic.bed_like_box(texture_px_per_m=1000) + [synthetic.background_wall()]
    goal = synthetic.render_view(scene, intrinsics=intrinsics, noise_sigma=1.0, seed=1)
    model = teach_with_depth(goal.image, goal.object_mask(), goal.depth_m, calibration, TeachSettings(),
                             depth_source=DepthSource.SYNTHETIC)
    pose = RelativePose(0.1, 0.8, 0.1)  # farther back, to the side and turned: the object smaller
    view = synthetic.render_view(scene, pose, intrinsics, noise_sigma=1.0, seed=7)
    errors = {}
    for name, settings in (("aligned", AlignmentSettings()), ("detector", AlignmentSettings(enabled=False))):
        matcher = FeatureMatcher.for_model(model, alignment=settings)
        assert (matcher.aligner is None) == (name == "detector")
        result = matcher.match(view.image, camera)
        truth = synthetic.project(model.points()[result.reference_indices], pose, intrinsics)
        errors[name] = np.linalg.norm(truth - result.pixels, axis=1)
        assert not result.lost and len(result) >= 40
        np.testing.assert_allclose(result.normalized, (result.pixels - [calibration.cx, calibration.cy]) /
                                   [calibration.fx, calibration.fy])
    assert np.median(errors["aligned"]) < 0.5 * np.median(errors["detector"])
    assert np.median(errors["aligned"]) < 0.3


def test_the_documented_defaults_are_the_defaults() -> None:
    # A run writes only robot_id, model and stamp_clock (closed_loop/run.py): every other key is the
    # Structs' own default, so default.toml, which documents them, must say the same.
    from pathlib import Path

    from components.matcher.config import MatcherConfig, load_matcher_config

    documented, _ = load_matcher_config(Path(__file__).parents[1] / "components/matcher/default.toml")
    defaults = MatcherConfig()
    assert documented.matcher == defaults.matcher
    assert documented.tracking == defaults.tracking
    assert documented.alignment == defaults.alignment


def test_on_the_outline_only_the_object_is_fitted(warped) -> None:  # noqa: ANN001
    # The object is the reference's left part; in the query, what lies behind its right edge is
    # another texture (the background moved). A patch straddling the edge fits on the object's pixels
    # alone with the taught mask; without it, the background pulls it or fails it.
    reference, query, points, truth = warped
    linear = np.array([[0.55, 0.06], [-0.05, 0.50]])
    offset = np.array([150.0, 110.0])
    mask = np.zeros_like(reference)
    mask[:, :330] = 255
    # Where the query sees reference x ≥ 330: replaced by another texture.
    grid_y, grid_x = np.mgrid[0:480, 0:640].astype(np.float64)
    source = np.linalg.solve(linear, np.stack((grid_x - offset[0], grid_y - offset[1])).reshape(2, -1))
    behind = (source[0] >= 330).reshape(480, 640)
    query = np.where(behind, _texture(77), query)
    rng = np.random.default_rng(8)
    edge = np.column_stack((rng.uniform(318, 327, 60), rng.uniform(100, 380, 60)))
    inner = rng.uniform([100, 100], [280, 380], (60, 2))
    taught = np.concatenate((edge, inner))
    true = taught @ linear.T + offset
    found = true + rng.uniform(-0.8, 0.8, true.shape)
    errors = {}
    for name, given in (("mask", mask), ("none", None)):
        aligner = PatchAligner(reference, taught, np.full(len(taught), 2.0), reference_mask=given)
        result = aligner.align(query, np.arange(len(taught)), found)
        error = np.linalg.norm(result.pixels - true, axis=1)
        errors[name] = np.where(result.aligned, error, np.inf)[:60]  # the edge points; unaligned: inf
    good = {name: int((e < 0.15).sum()) for name, e in errors.items()}
    assert good["mask"] >= 45, good  # of 60 straddling the edge (56 with the mask, 25 without, here)
    assert good["mask"] >= good["none"] + 15, good


def test_what_is_kept_when_some_would_not_align() -> None:
    from components.matcher.subpixel import Alignment

    def alignment(aligned: list[bool], attempted: list[bool]) -> Alignment:
        n = len(aligned)
        return Alignment(np.zeros((n, 2)), np.array(aligned), np.zeros(n), np.array(attempted))

    # Those it tried and could not align go, while enough remain...
    kept = alignment([True] * 6 + [False] * 2, [True] * 8).kept(min_count=5, min_fraction=0.5)
    assert kept.tolist() == [True] * 6 + [False] * 2
    # ... those it did not try stay ...
    kept = alignment([True, False, False, False], [True, True, False, False]).kept(min_count=3, min_fraction=0.5)
    assert kept.tolist() == [True, False, True, True]
    # ... and when too few of those tried aligned, or too few would remain, all are kept.
    assert alignment([True, False, False, False], [True] * 4).kept(1, 0.5).all()
    assert alignment([True] * 3 + [False], [True] * 4).kept(4, 0.5).all()
