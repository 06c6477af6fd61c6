"""Tracking between frames (components/matcher/tracking.py) on synthetic views with a known projection.

The truth is independent of the code under test: every reference point's 3-D
position comes from the synthetic depth it was taught with, and its true pixel
in a view is the projection at the view's known pose (synthetic.project).
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import Future

import msgspec
import numpy as np
import pytest

from components.matcher import synthetic
from components.matcher.core import FeatureMatcher, MatchMode, MatchResult
from components.matcher.subpixel import AlignmentSettings
from components.matcher.teach.core import TeachSettings, teach_with_depth
from components.matcher.tracking import (
    FrameRate,
    TrackingMatcher,
    TrackingSettings,
    apply_gain_stretch,
    frames_at,
    spread_subset,
)
from interfaces.calibration_file import calibration_message, pinhole_camera
from interfaces.features import FeatureSettings, normalize_gain
from interfaces.frames import RelativePose
from interfaces.reference_model import DepthSource, ReferenceModel

INTRINSICS = synthetic.Intrinsics()
CALIBRATION = calibration_message(640, 480, INTRINSICS.fx, INTRINSICS.fy, INTRINSICS.cx, INTRINSICS.cy)
CAMERA = pinhole_camera(CALIBRATION)
SCENE = synthetic.bed_like_box(texture_px_per_m=1000) + [synthetic.background_wall()]
# An approach: from 0.9 m behind and to the side, turned, to near the goal.
START, END = np.array([0.15, 0.9, 0.25]), np.array([0.0, 0.05, 0.0])


def approach(frames: int, start: np.ndarray = START, end: np.ndarray = END) -> list[RelativePose]:
    return [RelativePose(*(start + (end - start) * k / (frames - 1))) for k in range(frames)]


def view(pose: RelativePose, seed: int) -> np.ndarray:
    return synthetic.render_view(SCENE, pose, INTRINSICS, noise_sigma=1.0, seed=seed).image


@pytest.fixture(scope="module")
def model() -> ReferenceModel:
    goal = synthetic.render_view(SCENE, intrinsics=INTRINSICS, noise_sigma=1.0, seed=1)
    return teach_with_depth(goal.image, goal.object_mask(), goal.depth_m, CALIBRATION,
                            TeachSettings(feature=FeatureSettings(max_features=2000)),
                            depth_source=DepthSource.SYNTHETIC)


@pytest.fixture(scope="module")
def trajectory() -> tuple[list[RelativePose], list[np.ndarray]]:
    poses = approach(40)
    return poses, [view(pose, 10 + k) for k, pose in enumerate(poses)]


def errors_px(model: ReferenceModel, result: MatchResult, pose: RelativePose) -> np.ndarray:
    truth = synthetic.project(model.points()[result.reference_indices], pose, INTRINSICS)
    return np.linalg.norm(truth - result.pixels, axis=1)


def run(tracker: TrackingMatcher, model: ReferenceModel, poses: list[RelativePose],
        images: list[np.ndarray]) -> tuple[list[MatchResult], list[np.ndarray]]:
    results = [tracker.match(image, CAMERA) for image in images]
    return results, [errors_px(model, r, p) for r, p in zip(results, poses)]


def test_tracked_frames_are_true_correspondences_as_good_as_full_matching(model, trajectory) -> None:  # noqa: ANN001
    poses, images = trajectory
    tracked, tracked_errors = run(TrackingMatcher(FeatureMatcher.for_model(model)), model, poses, images)
    full, full_errors = run(TrackingMatcher(FeatureMatcher.for_model(model), TrackingSettings(enabled=False)),
                            model, poses, images)
    assert tracked[0].mode is MatchMode.FULL and all(r.mode is MatchMode.FULL for r in full)
    modes = [r.mode for r in tracked]
    assert sum(m is not MatchMode.FULL for m in modes) >= 30, modes  # most frames are tracked
    assert all(not r.lost and len(r) >= 30 for r in tracked)
    for result in tracked:
        assert len(np.unique(result.reference_indices)) == len(result)  # one track per model point
        np.testing.assert_allclose(result.normalized, (result.pixels - [CALIBRATION.cx, CALIBRATION.cy]) /
                                   [CALIBRATION.fx, CALIBRATION.fy])
    ours, reference = np.concatenate(tracked_errors), np.concatenate(full_errors)
    print(f"pixel error vs truth, tracked p50 {np.median(ours):.2f} p95 {np.percentile(ours, 95):.2f}; "
          f"full p50 {np.median(reference):.2f} p95 {np.percentile(reference, 95):.2f}")
    assert np.mean(ours < 3.0) >= 0.95
    assert np.median(ours) <= np.median(reference) + 0.2
    assert np.percentile(ours, 95) <= np.percentile(reference, 95) + 0.5


def test_drift_does_not_accumulate_over_many_frames(model) -> None:  # noqa: ANN001
    """150 frames in small steps, never re-anchored: the last frames are as true as the first."""
    poses = approach(150)
    tracker = TrackingMatcher(FeatureMatcher.for_model(model), TrackingSettings(reanchor_frames=0))
    results, errors = run(tracker, model, poses, [view(p, 100 + k) for k, p in enumerate(poses)])
    assert sum(r.mode is MatchMode.FULL for r in results) <= 3  # it tracked all the way
    first, last = np.concatenate(errors[1:11]), np.concatenate(errors[-10:])
    print(f"first 10 tracked frames p50 {np.median(first):.2f} px p95 {np.percentile(first, 95):.2f}; "
          f"last 10 p50 {np.median(last):.2f} p95 {np.percentile(last, 95):.2f}")
    # Optical flow's steps add up to a few tenths of a pixel over 150 frames (5 s; re-anchoring, off
    # here, resets them every 15): the bound is what they may add, not zero. Detection itself got
    # 0.2 px truer when ORB's positions were corrected (interfaces/features.py), the tracks' end error
    # stayed at 0.96 px p50: the margin is measured from the better start.
    assert np.median(last) <= np.median(first) + 0.35
    assert np.percentile(last, 95) <= max(2.75, np.percentile(first, 95) + 0.5)
    # Tracks that started in the first frame and survived to the end: still on their points.
    survivors = np.intersect1d(results[1].reference_indices, results[-1].reference_indices)
    end_error = errors[-1][np.isin(results[-1].reference_indices, survivors)]
    assert len(survivors) >= 5 and np.median(end_error) < 1.5


@pytest.mark.parametrize("between", [True, False])
def test_a_track_pushed_off_its_point_is_dropped_not_followed(model, trajectory, between) -> None:  # noqa: ANN001
    """Optical flow follows whatever patch it is given; the check against the model point catches it
    (between frames, its verdict applied from the frame after; or in the frame itself)."""
    poses, images = trajectory
    tracker = TrackingMatcher(FeatureMatcher.for_model(model),
                              msgspec.structs.replace(TrackingSettings(), checks_between_frames=between))
    tracker.match(images[0], CAMERA)
    tracks = tracker._tracks  # noqa: SLF001 - the state to corrupt
    assert tracks is not None
    shifted = np.zeros(len(tracks), bool)
    shifted[::2] = True  # half of them 4 px off, as a drifting tracker would leave them
    tracker._tracks = tracks.moved_to(tracks.pixels + np.where(shifted[:, None], [4.0, 3.0], 0.0))  # noqa: SLF001
    # The descriptor check runs every describe_every-th tracked frame: by then (or the frame after, when
    # it runs between frames) they are gone.
    every = tracker.settings.describe_every + int(between)
    for k in range(1, every + 1):
        result = tracker.match(images[k], CAMERA)
        assert result.mode is not MatchMode.FULL
    moved_ids = tracks.reference_indices[shifted]
    kept_moved = np.isin(result.reference_indices, moved_ids)
    errors = errors_px(model, result, poses[every])
    print(f"{kept_moved.sum()} of {shifted.sum()} shifted tracks kept; their errors {errors[kept_moved]}")
    # None is followed off its point: the few kept were pulled back onto their corner by the flow.
    assert kept_moved.sum() <= 0.25 * shifted.sum() and np.all(errors[kept_moved] < 2.0)
    assert np.mean(errors < 3.0) >= 0.95


def test_checks_between_frames_drop_and_update_exactly_what_the_check_in_the_frame_would(
        model, trajectory) -> None:  # noqa: ANN001
    """Frame k goes out before its checks; between frames they leave exactly the tracks the same check of
    frame k's tracks in frame k's image leaves (align_every: the same ones aligned), and frame k+1 starts
    from those."""
    _, images = trajectory
    settings = TrackingSettings(align_every=2, describe_every=1, forward_backward_every=1000, reanchor_frames=0,
                                refine_every=0)  # the check alone
    tracker = TrackingMatcher(FeatureMatcher.for_model(model), settings)
    tracker.match(images[0], CAMERA)
    tracker.match(images[1], CAMERA)
    tracker.between_frames()
    tracks = tracker._tracks  # noqa: SLF001 - the state to corrupt
    assert tracks is not None and len(tracks) > 20
    shifted = (np.arange(len(tracks)) % 3 == 0)[:, None]  # a third 1.5 px off: inside the verification's 2 px
    tracker._tracks = tracks.moved_to(tracks.pixels + np.where(shifted, [1.2, 0.9], 0.0))  # noqa: SLF001
    published = tracker.match(images[2], CAMERA)
    out = tracker._tracks  # noqa: SLF001 - frame 2's tracks as published, unchecked
    assert out is not None and len(published) == len(out)
    # The same check, by hand, on a twin at the same turn.
    twin = TrackingMatcher(FeatureMatcher.for_model(model), settings)
    twin._checks = tracker._checks  # noqa: SLF001
    expected = twin._checked(out, twin._preprocess(images[2]))  # noqa: SLF001
    assert 0 < len(expected) < len(out)
    assert tracker.between_frames()["check"] >= 0.0
    assert tracker.between_frames() == {}  # once a frame
    kept = tracker._tracks  # noqa: SLF001
    assert kept is not None
    np.testing.assert_array_equal(kept.reference_indices, expected.reference_indices)
    np.testing.assert_array_equal(kept.distance, expected.distance)
    np.testing.assert_array_equal(kept.pixels, expected.pixels)  # aligned alike
    assert np.any(np.linalg.norm(kept.pixels - out.subset(np.isin(out.reference_indices,
                                                                  kept.reference_indices)).pixels, axis=1) > 0.01)
    # The next frame follows the checked tracks, not the published ones.
    following = tracker.match(images[3], CAMERA)
    assert set(following.reference_indices[:following.tracked].tolist()) <= set(kept.reference_indices.tolist())


def occluded(image: np.ndarray, box: tuple[int, int, int, int], seed: int) -> np.ndarray:
    """The image with a textured occluder (a nearer object: its own texture, its own motion) over box."""
    x0, y0, x1, y1 = box
    texture = np.random.default_rng(seed).integers(0, 256, ((y1 - y0) // 6 + 1, (x1 - x0) // 6 + 1), np.uint8)
    covered = image.copy()
    covered[y0:y1, x0:x1] = np.kron(texture, np.ones((6, 6), np.uint8))[:y1 - y0, :x1 - x0]
    return covered


def test_a_check_aligns_the_tracks_and_describes_only_those_that_will_not_align(model, trajectory) -> None:  # noqa: ANN001
    """A track that fits its taught patch is its point: put back on it and anchored there. One that will not
    align (an oblique view, a patch half off the object) is described at its pixel: kept there, with its
    anchor, if it still looks like its model point, not dropped as an unaligned detection is."""
    _, images = trajectory
    settings = TrackingSettings(align_every=1, describe_every=1, forward_backward_every=1000, reanchor_frames=0,
                                refine_every=0)
    tracker = TrackingMatcher(FeatureMatcher.for_model(model), settings)
    tracker.match(images[0], CAMERA)
    tracker.match(images[1], CAMERA)
    tracker.between_frames()
    aligner = tracker.matcher.aligner
    assert aligner is not None
    real_align = aligner.align
    outcome: dict[str, np.ndarray] = {}

    def align_but_refuse_a_third(gray, reference_indices, pixels, only=None):  # noqa: ANN001, ANN202
        alignment = real_align(gray, reference_indices, pixels, only=only)
        refuse = reference_indices % 3 == 0
        outcome["refused"] = np.asarray(reference_indices)[refuse]
        outcome["aligned"] = np.asarray(reference_indices)[alignment.aligned & ~refuse]
        outcome["aligned_pixels"] = alignment.pixels[alignment.aligned & ~refuse]
        pixels_out = np.where(refuse[:, None], pixels, alignment.pixels)
        return dataclasses.replace(alignment, pixels=pixels_out, aligned=alignment.aligned & ~refuse)

    aligner.align = align_but_refuse_a_third  # type: ignore[method-assign]
    tracker.match(images[2], CAMERA)
    before = tracker._tracks  # noqa: SLF001 - frame 2's tracks, before their check
    assert before is not None
    tracker.between_frames()
    after = tracker._tracks  # noqa: SLF001
    assert after is not None and len(outcome["refused"]) > 10 and len(outcome["aligned"]) > 10
    refused = before.subset(np.isin(before.reference_indices, outcome["refused"]))
    described = tracker._check_descriptors(refused, tracker._preprocess(images[2]))  # noqa: SLF001
    assert 0 < len(described)
    # The refused ones the descriptor check keeps stay where the flow put them, anchored where they were.
    rows = np.isin(after.reference_indices, outcome["refused"])
    np.testing.assert_array_equal(after.reference_indices[rows], described.reference_indices)
    np.testing.assert_array_equal(after.pixels[rows], described.pixels)
    np.testing.assert_array_equal(after.anchor[rows], described.anchor)
    # Every aligned one stays, at its aligned pixel, anchored in this frame: none of them was described.
    aligned_rows = np.isin(after.reference_indices, outcome["aligned"])
    assert aligned_rows.sum() == len(outcome["aligned"])
    np.testing.assert_array_equal(after.pixels[aligned_rows], outcome["aligned_pixels"])
    assert len(np.unique(after.anchor[aligned_rows])) == 1 and not np.isin(after.anchor[aligned_rows], before.anchor).any()
    # In the tracks' own order.
    order = {index: k for k, index in enumerate(before.reference_indices.tolist())}
    assert [order[i] for i in after.reference_indices.tolist()] == sorted(order[i] for i in after.reference_indices.tolist())


# On every frame, and on the checks' frames as by default.
@pytest.mark.parametrize("forward_backward_every", [1, TrackingSettings().forward_backward_every])
def test_tracks_an_occluder_slides_over_are_dropped_within_the_checks_period(
        model, trajectory, forward_backward_every: int) -> None:  # noqa: ANN001
    """A nearer object slides over part of the bed (parallax: 5 px a frame against the bed's 1-2 px).

    What the occluder covers cannot be seen: a correspondence inside it follows the occluder. The
    tracks there must be gone within the checks' period (the forward-backward pass and the check against
    the model point on every 4th frame, the verification on every frame), and what is reported stays true.
    """
    poses, images = trajectory
    # Re-anchoring (here only the top-up's) at once, not in a thread: the same steps on every run.
    settings = TrackingSettings(forward_backward_every=forward_backward_every, reanchor_frames=0,
                                reanchor_in_background=False)
    tracker = TrackingMatcher(FeatureMatcher.for_model(model), settings)
    first = tracker.match(images[0], CAMERA)
    low, high = first.pixels.min(axis=0), first.pixels.max(axis=0)
    width = int((high[0] - low[0]) / 3)
    period = settings.describe_every  # the checks' period
    wrong_inside, wrong_share = [], []
    for k in range(1, 25):
        left = int(high[0]) - 5 * k  # enters from the right of the bed, moving left
        box = (max(left, 0), int(low[1]) - 10, min(left + width, 639), int(high[1]) + 10)
        result = tracker.match(occluded(images[k], box, seed=k), CAMERA)
        assert not result.lost and result.mode is not MatchMode.FULL
        errors = errors_px(model, result, poses[k])
        u, v = result.pixels.T
        inside = (u >= box[0] - 2) & (u <= box[2] + 2) & (v >= box[1]) & (v <= box[3])
        if k > period:  # the first frames over the moving edge are the checks' to catch
            wrong_inside.append(int((inside & (errors > 3.0)).sum()))
            wrong_share.append(float(np.mean(errors > 3.0)))
    print(f"forward-backward every {forward_backward_every}: wrong tracks inside the occluder per frame "
          f"{wrong_inside}; share of wrong correspondences, worst frame {max(wrong_share):.3f}")
    assert max(wrong_inside) <= 2
    assert max(wrong_share) <= 0.03


def test_a_jump_falls_back_to_full_matching_and_a_blank_frame_is_lost(model, trajectory) -> None:  # noqa: ANN001
    poses, images = trajectory
    tracker = TrackingMatcher(FeatureMatcher.for_model(model))
    tracker.match(images[0], CAMERA)
    assert tracker.match(images[1], CAMERA).mode is not MatchMode.FULL
    far = RelativePose(-0.25, 1.2, -0.35)  # far from the last frame: optical flow cannot follow
    jumped = tracker.match(view(far, 3), CAMERA)
    assert jumped.mode is MatchMode.FULL and not jumped.lost
    assert np.mean(errors_px(model, jumped, far) < 3.0) >= 0.9
    blank = np.full((480, 640), 90, np.uint8)
    lost = tracker.match(blank, CAMERA)
    assert lost.lost and lost.mode is MatchMode.FULL and not tracker.tracking
    again = tracker.match(images[5], CAMERA)  # reacquired by full matching
    assert again.mode is MatchMode.FULL and not again.lost


def test_reanchoring_merges_full_matching_every_n_frames_without_a_full_frame(model, trajectory) -> None:  # noqa: ANN001
    _, images = trajectory
    tracker = TrackingMatcher(FeatureMatcher.for_model(model),
                              TrackingSettings(reanchor_frames=5, reanchor_in_background=False))
    results = [tracker.match(image, CAMERA) for image in images[:16]]
    assert [k for k, r in enumerate(results) if r.mode is MatchMode.FULL] == [0]
    assert [k for k, r in enumerate(results) if r.reanchored] == [5, 10, 15]


@pytest.mark.parametrize(("frame_rate_hz", "reanchored", "checked"), [
    (None, [5, 10, 15], [3, 6, 9, 12, 15]),  # no stamps: the counts as set
    (30.0, [5, 10, 15], [3, 6, 9, 12, 15]),  # the rate they are set at
    (60.0, [10], [6, 12]),  # twice the rate: twice the frames, as long in time
])
def test_frame_counts_are_camera_time_at_the_rate_the_stamps_say(model, trajectory, frame_rate_hz,  # noqa: ANN001
                                                                 reanchored, checked) -> None:
    _, images = trajectory
    tracker = TrackingMatcher(FeatureMatcher.for_model(model), TrackingSettings(
        reanchor_frames=5, reanchor_in_background=False, frame_counts_at_hz=30.0, describe_every=3))
    frames_checked: list[int] = []
    describe = tracker._check_descriptors  # noqa: SLF001 - which frames the descriptor check ran after

    def spy(tracks, gray):  # noqa: ANN001, ANN202
        frames_checked.append(frame)
        return describe(tracks, gray)

    tracker._check_descriptors = spy  # type: ignore[method-assign]  # noqa: SLF001
    results = []
    for frame, image in enumerate(images[:16]):
        stamp = None if frame_rate_hz is None else 100.0 + frame / frame_rate_hz
        results.append(tracker.match(image, CAMERA, stamp))
        tracker.between_frames()
    assert [k for k, r in enumerate(results) if r.mode is MatchMode.FULL] == [0]
    assert [k for k, r in enumerate(results) if r.reanchored] == reanchored
    assert frames_checked == checked


def test_frames_at_keeps_a_period_as_long_in_time() -> None:
    assert frames_at(3, 60.0, 30.0) == 6 and frames_at(90, 60.0, 30.0) == 180 and frames_at(30, 15.0, 30.0) == 15
    assert frames_at(3, 5.0, 30.0) == 1  # never below one frame
    assert frames_at(0, 60.0, 30.0) == 0  # off stays off
    assert frames_at(3, None, 30.0) == 3 and frames_at(3, 60.0, 0.0) == 3  # rate unknown, or scaling off


def test_frame_rate_is_the_median_interval_and_starts_again_when_stamps_go_back() -> None:
    rate = FrameRate()
    for k in range(3):
        rate.add(10.0 + k / 60)
    assert rate.hz is None  # two intervals are no estimate yet
    for k in (3, 4, 6, 7, 8, 10, 11):  # frames 5 and 9 dropped: twice the interval, twice
        rate.add(10.0 + k / 60)
    assert rate.hz == pytest.approx(60.0)
    rate.add(1.0)  # a replay started again
    assert rate.hz is None


def test_reanchoring_drops_drifted_tracks_and_puts_their_points_back_where_they_are(model, trajectory) -> None:  # noqa: ANN001
    """With the descriptor check off, only re-anchoring can undo drift: after it, every match is true."""
    poses, images = trajectory
    settings = TrackingSettings(reanchor_frames=2, reanchor_in_background=False, max_descriptor_distance=0.0)
    tracker = TrackingMatcher(FeatureMatcher.for_model(model), settings)
    tracker.match(images[0], CAMERA)
    tracks = tracker._tracks  # noqa: SLF001
    assert tracks is not None
    tracker._tracks = tracks.moved_to(tracks.pixels + [3.0, 3.0])  # noqa: SLF001 - every track drifted
    drifted = tracker.match(images[1], CAMERA)  # followed, off by 3 px: nothing in tracking itself sees it
    assert drifted.mode is MatchMode.TRACKED and np.median(errors_px(model, drifted, poses[1])) > 2.5
    results = [tracker.match(image, CAMERA) for image in images[2:6]]
    merged = next(k for k, r in enumerate(results) if r.reanchored)
    after = results[merged]
    errors = errors_px(model, after, poses[2 + merged])
    assert after.mode is not MatchMode.FULL and len(after) >= 30
    assert np.mean(errors < 3.0) >= 0.95 and np.median(errors) < 1.5, np.sort(errors)[-10:]


def test_background_reanchoring_is_merged_when_it_is_done(model, trajectory) -> None:  # noqa: ANN001
    poses, images = trajectory
    tracker = TrackingMatcher(FeatureMatcher.for_model(model), TrackingSettings(reanchor_frames=3))
    process_cpu = time.process_time()
    try:
        results = [tracker.match(image, CAMERA) for image in images[:6]]
        job = tracker._job  # noqa: SLF001 - wait for the one running, as a slower camera would
        if job is not None and isinstance(job.outcome, Future):
            job.outcome.result(timeout=60)
        results.append(tracker.match(images[6], CAMERA))
    finally:
        tracker.close()
    process_cpu = time.process_time() - process_cpu
    assert sum(r.reanchored for r in results) >= 1
    # The re-anchorings' CPU, on their thread's clock: some, and no more than the whole process spent.
    spent = tracker.background_seconds()
    assert 0.0 < spent["reanchor"] <= process_cpu
    assert tracker.background_seconds() == {}  # counted once
    assert all(r.mode is not MatchMode.FULL for r in results[1:])
    for result, pose in zip(results, poses):
        assert np.mean(errors_px(model, result, pose) < 3.0) >= 0.95


def test_top_up_in_the_frame_adds_true_model_points_where_the_tracks_do_not_cover(model, trajectory) -> None:  # noqa: ANN001
    poses, images = trajectory
    tracker = TrackingMatcher(FeatureMatcher.for_model(model), TrackingSettings(min_tracks=10,
                                                                                top_up_in_background=False))
    first = tracker.match(images[0], CAMERA)
    tracks = tracker._tracks  # noqa: SLF001
    assert tracks is not None
    left = tracks.pixels[:, 0] < np.median(tracks.pixels[:, 0])
    tracker._tracks = tracks.subset(left)  # noqa: SLF001 - lose the right half, as if it had been occluded
    result = tracker.match(images[1], CAMERA)
    assert result.mode is MatchMode.TOPPED_UP
    added = ~np.isin(result.reference_indices, tracks.reference_indices[left])
    errors = errors_px(model, result, poses[1])
    print(f"full {len(first)}, kept {left.sum()} tracks, topped up {added.sum()}")
    assert added.sum() >= 10 and result.tracked == len(result) - added.sum()
    assert np.mean(errors[added] < 3.0) >= 0.9
    right_of_tracks = result.pixels[added, 0] > np.max(tracks.pixels[left, 0])
    assert right_of_tracks.sum() >= 5  # the new points are where the tracks were lost


def test_top_up_by_reanchoring_brings_back_true_points_without_a_detection_in_the_frame(model, trajectory) -> None:  # noqa: ANN001
    """The default: too few tracks start a re-anchoring at once (here inline, merged at the next frame, as the
    thread's would be when done); the frame that finds too few is tracked as it is."""
    poses, images = trajectory
    tracker = TrackingMatcher(FeatureMatcher.for_model(model), TrackingSettings(min_tracks=10,
                                                                                reanchor_in_background=False))
    tracker.match(images[0], CAMERA)
    tracks = tracker._tracks  # noqa: SLF001
    assert tracks is not None
    left = tracks.pixels[:, 0] < np.median(tracks.pixels[:, 0])
    tracker._tracks = tracks.subset(left)  # noqa: SLF001 - lose the right half, as if it had been occluded
    short = tracker.match(images[1], CAMERA)
    assert short.mode is MatchMode.TRACKED and short.keypoints_detected == 0  # no detection in this frame
    assert len(short) <= left.sum()
    restored = tracker.match(images[2], CAMERA)
    assert restored.reanchored and restored.mode is MatchMode.TRACKED
    added = ~np.isin(restored.reference_indices, tracks.reference_indices[left])
    errors = errors_px(model, restored, poses[2])
    print(f"kept {left.sum()} tracks, {len(short)} in the short frame, {len(restored)} after the merge")
    assert added.sum() >= 10 and np.mean(errors[added] < 3.0) >= 0.9
    assert (restored.pixels[added, 0] > np.max(tracks.pixels[left, 0])).sum() >= 5  # where the tracks were lost
    # Nothing more is asked for until the tracks fall short again.
    assert tracker.match(images[3], CAMERA).mode is MatchMode.TRACKED and tracker._job is None  # noqa: SLF001


def test_a_new_calibration_or_frame_size_restarts_from_full_matching(model, trajectory) -> None:  # noqa: ANN001
    _, images = trajectory
    tracker = TrackingMatcher(FeatureMatcher.for_model(model))
    tracker.match(images[0], CAMERA)
    other = pinhole_camera(calibration_message(640, 480, INTRINSICS.fx * 1.01, INTRINSICS.fy * 1.01,
                                               INTRINSICS.cx, INTRINSICS.cy))
    assert tracker.match(images[1], other).mode is MatchMode.FULL


def test_the_tracker_stretch_is_the_shared_gain_normalisation() -> None:
    import cv2

    rng = np.random.default_rng(4)
    for scale in (0.3, 1.0):
        gray = np.clip(rng.normal(120, 40, (480, 640)) * scale, 0, 255).astype(np.uint8)
        histogram = cv2.calcHist([gray], [0], None, [256], [0, 256]).ravel().astype(np.int64).cumsum()
        np.testing.assert_array_equal(apply_gain_stretch(gray, histogram), normalize_gain(gray))


def test_spread_subset_takes_every_region_before_a_second_point_of_any() -> None:
    rng = np.random.default_rng(2)
    crowd = rng.uniform(0, 50, (200, 2))  # a dense corner ...
    lonely = np.array([[400.0, 20.0], [20.0, 400.0], [400.0, 400.0], [200.0, 200.0], [300.0, 100.0]])
    pixels = np.concatenate((crowd, lonely))
    quality = np.concatenate((np.zeros(200), np.full(5, 50.0)))  # ... of better points
    chosen = spread_subset(pixels, quality, 30)
    assert len(chosen) == 30 and len(np.unique(chosen)) == 30
    assert set(range(200, 205)) <= set(chosen.tolist())  # every isolated point, though worse
    assert np.array_equal(spread_subset(pixels, quality, 500), np.arange(205))
    assert len(spread_subset(pixels, quality, 0)) == 0


def test_capped_tracks_stay_within_the_cap_spread_over_the_object_and_true(model, trajectory) -> None:  # noqa: ANN001
    poses, images = trajectory
    cap = 40
    tracker = TrackingMatcher(FeatureMatcher.for_model(model), TrackingSettings(max_tracks=cap))
    full = TrackingMatcher(FeatureMatcher.for_model(model), TrackingSettings(enabled=False))
    for k, (image, pose) in enumerate(zip(images[:12], poses)):
        result = tracker.match(image, CAMERA)
        reference = full.match(image, CAMERA)
        if result.mode is MatchMode.FULL:
            continue
        assert len(result) <= cap and len(result) >= 30
        assert np.mean(errors_px(model, result, pose) < 3.0) >= 0.95
        # The subset covers the object as full matching's matches do, not one corner of it (one corner: ~0.3).
        # Measured on these frames: 0.80-1.04 of full matching's extent with alignment, 0.93-1.11 without
        # (the 40 are chosen from a re-anchoring's aligned matches, which lose a few points at the outline).
        def extent(pixels: np.ndarray) -> np.ndarray:
            return np.percentile(pixels, 90, axis=0) - np.percentile(pixels, 10, axis=0)

        assert np.all(extent(result.pixels) >= 0.75 * extent(reference.pixels)), \
            (k, extent(result.pixels), extent(reference.pixels))


def test_at_the_taught_view_reanchored_tracks_are_as_exact_as_detection(model) -> None:  # noqa: ANN001
    """Tracks followed all the way from afar carry their optical-flow steps' error; re-anchoring puts
    them where detection finds their points, which at the taught view is the taught pixel itself. The
    points detection missed stay as tracked (max_missed_reanchors), no worse than they were."""
    goal = synthetic.render_view(SCENE, intrinsics=INTRINSICS, noise_sigma=1.0, seed=1).image  # taught from it
    poses = approach(20, end=np.zeros(3))
    at_goal = RelativePose(0.0, 0.0, 0.0)
    medians = {}
    for alignment in (AlignmentSettings(enabled=False), AlignmentSettings()):
        # No top-up: every match at the goal is a track followed from afar, until re-anchoring.
        tracker = TrackingMatcher(FeatureMatcher.for_model(model, alignment=alignment),
                                  TrackingSettings(reanchor_frames=4, reanchor_in_background=False, top_up_below=0.0))
        for k, pose in enumerate(poses[:-1]):
            tracker.match(view(pose, 300 + k), CAMERA)
        results = [tracker.match(goal, CAMERA) for _ in range(8)]
        assert all(r.mode is not MatchMode.FULL for r in results)
        merged = [k for k, r in enumerate(results) if r.reanchored]
        assert merged
        after = results[merged[0]]
        # Independent truth: the projection of each model point at the goal pose.
        errors = errors_px(model, after, at_goal)
        detected = FeatureMatcher.for_model(model, alignment=alignment).match(goal, CAMERA)
        detected_errors = errors_px(model, detected, at_goal)
        before = errors_px(model, results[0], at_goal)
        print(f"alignment {alignment.enabled}: before re-anchoring p50 {np.median(before):.3f} px, after "
              f"{np.median(errors):.3f}, detection {np.median(detected_errors):.3f}")
        assert not results[0].reanchored
        found = np.isin(after.reference_indices, detected.reference_indices)
        assert found.mean() >= 0.8
        assert np.median(errors[found]) <= np.median(detected_errors) + 0.02
        assert np.percentile(errors[found], 90) <= np.percentile(detected_errors, 90) + 0.05
        # Each missed one as it was the frame before the merge (the goal again: nothing moved it since).
        missed = after.reference_indices[~found]
        was = dict(zip(results[0].reference_indices.tolist(), before.tolist()))
        growth = [error - was[index] for index, error in zip(missed.tolist(), errors[~found].tolist()) if index in was]
        assert len(growth) >= 0.8 * len(missed) and (not growth or np.percentile(growth, 90) <= 0.05)
        medians[alignment.enabled] = np.median(before)
    # Followed without alignment, the tracks carry the flow's steps; aligned on every check they do not.
    assert medians[False] > 0.3 and medians[True] < 0.5 * medians[False]


def test_a_reanchoring_whose_points_are_all_lost_on_the_way_leaves_the_tracks_as_they_are(model, trajectory) -> None:  # noqa: ANN001
    # Full matching of a frame the view has since moved away from: followed to the previous frame, none of
    # its points survive (here: its frame is blank). The tracks must stay, and the next frame be tracked
    # (replaced by nothing, the next frame crashed the matcher: suite seed 9).
    from components.matcher.tracking import _ReanchorJob

    poses, images = trajectory
    tracker = TrackingMatcher(FeatureMatcher.for_model(model), TrackingSettings(reanchor_frames=0))
    tracker.match(images[0], CAMERA)
    tracker.match(images[1], CAMERA)
    before = len(tracker._tracks)  # noqa: SLF001
    full = FeatureMatcher.for_model(model).match(images[1], CAMERA)
    blank = np.zeros(images[1].shape[:2], np.uint8)
    tracker._job = _ReanchorJob(blank, (full, 0.05), 2)  # noqa: SLF001 - a finished re-anchoring, as from the thread
    result = tracker.match(images[2], CAMERA)
    assert not result.reanchored and result.mode is not MatchMode.FULL and len(result) >= 0.8 * before
    assert np.mean(errors_px(model, result, poses[2]) < 3.0) >= 0.95


def _only(result: MatchResult, keep: np.ndarray) -> MatchResult:
    """A full matching's result with only the matches `keep` says: what a detection that missed the rest finds."""
    return dataclasses.replace(result, reference_indices=result.reference_indices[keep], pixels=result.pixels[keep],
                               normalized=result.normalized[keep], distances=result.distances[keep],
                               keypoint_size=result.keypoint_size[keep], keypoint_angle=result.keypoint_angle[keep],
                               keypoint_octave=result.keypoint_octave[keep])


@pytest.mark.parametrize("max_missed", [0, 2])
def test_points_a_reanchoring_misses_stay_tracked_for_max_missed_reanchors(model, trajectory, max_missed) -> None:  # noqa: ANN001
    """Detection finds another subset of the model every frame; the points it misses once are still true
    and still hold the pose: they stay beside the re-anchored ones, up to max_missed_reanchors times.
    (Each frame's detection misses the object's right half here.)"""
    from components.matcher.tracking import _ReanchorJob

    poses, images = trajectory
    tracker = TrackingMatcher(FeatureMatcher.for_model(model),
                              TrackingSettings(reanchor_frames=0, max_missed_reanchors=max_missed, top_up_below=0.0))
    tracker.match(images[0], CAMERA)
    point_of = tracker.matcher._point_of  # noqa: SLF001 - one id per physical point
    tracker.match(images[1], CAMERA)
    tracks = tracker._tracks  # noqa: SLF001
    right = tracks.pixels[:, 0] > np.median(tracks.pixels[:, 0])
    missed_points = set(point_of[tracks.reference_indices[right]].tolist())  # the points detection misses
    kept_counts = []
    for k in range(2, 6):
        full = FeatureMatcher.for_model(model).match(images[k - 1], CAMERA)
        found = ~np.isin(point_of[full.reference_indices], list(missed_points))
        # A re-anchoring of the previous frame, finished: merged into this frame's tracking.
        tracker._job = _ReanchorJob(tracker._previous, (_only(full, found), 0.05), k)  # noqa: SLF001 - as from the thread
        result = tracker.match(images[k], CAMERA)
        assert result.reanchored and result.mode is not MatchMode.FULL
        assert len(np.unique(point_of[result.reference_indices])) == len(result)  # one track per point
        kept_counts.append(len(missed_points & set(point_of[result.reference_indices].tolist())))
        # Against the independent truth: the kept tracks are where their points are.
        assert np.mean(errors_px(model, result, poses[k]) < 3.0) >= 0.95
    print(f"max_missed_reanchors {max_missed}: right-half points kept after each re-anchoring {kept_counts}")
    if max_missed == 0:
        assert kept_counts == [0, 0, 0, 0]  # re-anchoring replaces the tracks
    else:
        assert kept_counts[0] >= 0.8 * len(missed_points) and kept_counts[1] >= 0.8 * kept_counts[0]
        assert kept_counts[2] == kept_counts[3] == 0  # missed three times in a row: gone


def turning(step_rad: float, moving: int, standing: int) -> list[RelativePose]:
    """A turn on the spot at `step_rad` a frame (fx·step pixels of image motion), then standing still."""
    turn = [RelativePose(-0.2 + step_rad * k, 0.5, 0.05) for k in range(moving)]
    return turn + [turn[-1]] * standing


# 0.035 rad a frame: 21 px of image motion, four times what Lucas–Kanade follows at pyramid level 0 alone.
FAST_TURN_RAD = 0.035


def test_the_motion_prediction_follows_a_fast_turn_at_the_finest_level_through_a_dropped_frame(model) -> None:  # noqa: ANN001
    poses = turning(FAST_TURN_RAD, 12, 0)
    skipped = 6  # the camera's frame 6 never reaches the matcher: 42 px between frames 5 and 7
    frames = [(k, pose, view(pose, 40 + k)) for k, pose in enumerate(poses) if k != skipped]
    predicted = TrackingMatcher(FeatureMatcher.for_model(model), TrackingSettings(predicted_levels=0))
    whole = TrackingMatcher(FeatureMatcher.for_model(model), TrackingSettings(predict_motion=False))
    compared, refound = 0, False
    for k, pose, image in frames:
        with_prediction, without = predicted.match(image, CAMERA, k / 30), whole.match(image, CAMERA, k / 30)
        # The finest level alone followed 21 px a frame (42 over the dropped one): the prediction, scaled by
        # the stamps' interval, was within a few pixels every frame.
        assert predicted.events().get("prediction_dropped", 0) == 0, f"frame {k}"
        assert (with_prediction.mode is MatchMode.FULL) == (k == 0), f"frame {k}: {with_prediction.mode}"
        assert len(with_prediction) > 50 and np.percentile(errors_px(model, with_prediction, pose), 99) < 1.0
        # Over the dropped frame's 42 px the whole pyramid lost the tracks and matched in full.
        refound = refound or (k > 0 and without.mode is MatchMode.FULL)
        if k > 0 and not refound:
            # Until then it followed the same tracks from where they were: the same pixels, to its tolerance.
            assert np.array_equal(with_prediction.reference_indices, without.reference_indices)
            assert np.max(np.abs(with_prediction.pixels - without.pixels)) < 0.1
            compared += 1
    assert compared >= skipped - 1


def test_a_sudden_stop_drops_the_prediction_for_the_whole_pyramid_and_the_tracks_stay_true(model) -> None:  # noqa: ANN001
    poses = turning(FAST_TURN_RAD, 8, 4)
    tracker = TrackingMatcher(FeatureMatcher.for_model(model))
    dropped = []
    for k, pose in enumerate(poses):
        result = tracker.match(view(pose, 60 + k), CAMERA, k / 30)
        dropped.append(tracker.events().get("prediction_dropped", 0))
        assert (result.mode is MatchMode.FULL) == (k == 0), f"frame {k}: {result.mode}"
        assert np.percentile(errors_px(model, result, pose), 99) < 1.0
    # Continued, the turn put every track 21 px past where it stopped: the frame after the stop, and only it,
    # is followed without the prediction; from the next one the prediction is the standstill.
    assert dropped == [0] * 8 + [1, 0, 0, 0]


def test_the_image_motion_is_the_least_squares_affine_map_of_the_tracks() -> None:
    from components.matcher.tracking import _ImageMotion

    rng = np.random.default_rng(3)
    before = rng.uniform(0, 640, (200, 2))
    linear, offset = np.array([[1.02, 0.05], [-0.04, 0.98]]), np.array([12.0, -7.0])
    after = before @ linear.T + offset + rng.normal(0, 0.2, before.shape)
    motion = _ImageMotion.fit(before, after, 1 / 30)
    # The independent truth: numpy's least squares on the same design.
    solution = np.linalg.lstsq(np.column_stack((before, np.ones(len(before)))), after, rcond=None)[0]
    np.testing.assert_allclose(motion.linear, solution[:2].T, atol=1e-9)
    np.testing.assert_allclose(motion.offset, solution[2], atol=1e-7)
    # Continued over twice the interval (a frame dropped): twice the displacement.
    points = np.array([[100.0, 200.0], [500.0, 50.0]])
    step = points @ motion.linear.T + motion.offset - points
    np.testing.assert_allclose(motion.predict(points, 2 / 30), points + 2 * step)
    np.testing.assert_allclose(motion.predict(points, None), points + step)
    # Points on a line fix no affine map; too few fix nothing worth predicting from.
    line = np.column_stack((before[:, 0], 2 * before[:, 0] + 1))
    assert _ImageMotion.fit(line, line + 3, 1 / 30) is None
    assert _ImageMotion.fit(before[:5], after[:5], 1 / 30) is None


def test_default_toml_documents_every_tracking_setting_at_its_default() -> None:
    # `--tracking KEY=VALUE` (bench, sim) checks keys against this file: a setting missing from it cannot be
    # weighed from the command line.
    import tomllib
    from pathlib import Path

    documented = tomllib.loads((Path(__file__).parents[1] / "components/matcher/default.toml").read_text())["tracking"]
    defaults = msgspec.structs.asdict(TrackingSettings())
    assert set(documented) == set(defaults)
    assert documented == pytest.approx(defaults)


def test_the_last_interval_is_between_the_two_newest_stamps_and_none_after_a_restart() -> None:
    rate = FrameRate()
    assert rate.last_interval_s is None
    for stamp in (1.0, 1.04, 1.1):
        rate.add(stamp)
    assert rate.last_interval_s == pytest.approx(0.06)
    rate.add(0.5)  # a stamp that goes back: nothing to measure an interval against
    assert rate.last_interval_s is None
