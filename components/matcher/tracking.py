"""Tracking between frames: follow the matched model points instead of matching every frame.

Full matching (core.py: detect ~1000 keypoints, describe them, match them
against ~2000 model descriptors, verify) is the acquisition path and the
reference; it costs 20–50 ms a frame here.  Once the object is acquired, the
previous frame already says where every matched model point is, so a frame
costs a few milliseconds:

1. **Follow** each matched point with pyramidal Lucas–Kanade optical flow
   (OpenCV's calcOpticalFlowPyrLK) from the previous frame, and on every
   `forward_backward_every`-th tracked frame back again: a point whose backward
   track does not return within `forward_backward_px` of where it started is
   dropped (the forward–backward check of Kalal et al., 2010: an occluded or
   ambiguous patch does not track both ways).  The backward pass costs as much
   as the forward one and, on the shipped scenes, drops 2 tracks in 10 000: by
   default it runs with the descriptor check (step 2), between frames (below),
   and the verification (step 3) guards every frame.
   Each track starts where the last frame's image motion, continued, puts it
   (`predict_motion`): an affine map fitted to the last frame's followed tracks,
   scaled by the stamps' intervals (a dropped frame doubles it).  What is left
   is a pixel or two of acceleration, which `predicted_levels` pyramid levels
   (by default the finest alone) follow; each level costs Lucas–Kanade about
   as much as the finest, so one instead of four is most of the frame's
   largest step.  A track the shallow pyramid loses, or moves further than
   `prediction_max_px` from its prediction (near the edge of its reach), is
   followed again with the whole pyramid from where it was, and when more
   than half the tracks are (the motion changed: a stop, a turn) all of them are.
2. **Check each track against its model point**, not against the previous
   frame, on every `describe_every`-th tracked frame (between, the verification
   guards every frame): first it is aligned onto its taught patch
   (subpixel.py; every `align_every`-th model point's in turn, by default all):
   a track that fits its taught patch within `max_shift_px` is its point, is
   put back on it, and that frame becomes its anchor (step 7).  One that will
   not align is described again at its tracked position (no detection: the
   descriptor is computed at that pixel with the size, angle and pyramid level
   of the keypoint that matched it) and kept, at its pixel and anchor, only if
   that descriptor is within `max_descriptor_distance` of the model's.  A track
   that slides off its corner (drift) fits neither and is dropped, so drift
   cannot accumulate: every surviving track is tied to the model.
3. **Verify** the tracks geometrically exactly as full matching does
   (planar-motion RANSAC against the model's normalised points, geometry.py).
4. **Top up** when fewer than `top_up_below` × the tracks of the last full
   matching survive: by default (`top_up_in_background`) start a re-anchoring
   (step 6) at once, whose merge brings back what the tracks lost.  Off, in the
   frame: detect a small budget of keypoints only where the object's
   region has no track (cells of `top_up_cell_px`), match them against the whole
   model (ratio test against the best match at another point), keep those whose
   best is a point not tracked, and verify them together with the tracks.
5. **Fall back** to full matching, in the same frame, when fewer than
   `min_tracks` verified tracks survive or the verification rejects more than
   1 − `min_inlier_fraction` of them (the motion no longer agrees).
6. **Re-anchor** with full matching every `reanchor_frames` frames, off the
   frame's path: frame k is matched in full in a background thread (OpenCV
   releases the GIL, so it runs on another core) while frames k+1, k+2, ... are
   tracked; when it is done, its matches replace the tracks: each is followed
   from frame k to the latest frame (forward–backward and descriptor checked, the latter with that frame's output),
   and tracks it did not find are dropped.  Full matching stays the reference,
   no track lives longer than one re-anchoring period without a detection
   putting it on its point, and it takes the detection's position (at the
   taught view detection finds the taught pixels exactly; a track keeps that,
   not the sum of its optical-flow steps).  No frame waits for it.
7. **Follow again from the anchor** on every `refine_every`-th tracked frame:
   each track is followed straight from its anchor frame (where a detection or
   an alignment last put it on its point) to the frame, in one Lucas–Kanade
   step starting where the frame-to-frame steps took it.  Their sum is a
   random walk; one step from the anchor does not drift.

**Between frames.**  By default (`checks_between_frames`) the checks of steps 1
and 2, a finished re-anchoring's merge and step 7 run after a frame's result is out:
`between_frames()`, which the node calls once it has published the frame (the
next `match` calls it if nobody did).  Frame k is published without waiting for
them; their verdict applies from frame k+1, which is where a check in a thread
applied it before (that thread's Python steps then held the GIL while frame k
was encoded and published).  Off, they run in frame k before its verification.

At most `max_tracks` points are followed: when full matching, re-anchoring or
a top-up finds more, a subset spread over the object is kept (spread_subset:
the best of every cell of a grid, then the second best, ...).  A frame's cost
grows with its tracks, and so does the pose's accuracy: the default bounds a
richer scene's cost without thinning the shipped ones (which have up to ~330).

**Frame counts are camera time.**  The periods above (`forward_backward_every`,
`describe_every`, `refine_every`, `reanchor_frames`, `refine_max_age`) are set in
frames at `frame_counts_at_hz` (30, where they were measured); given the frames'
stamps the tracker measures the camera's rate and scales them to it, so at 60
frames/s a check comes every 6th frame: as often in time, over the same motion,
which is what decides what a check catches and how far a track can slide
between two.  Counted per frame instead, a 60 frames/s camera would pay twice
the checks' and re-anchorings' CPU a second for nothing.

`TrackingMatcher.match(image, camera, stamp_s)` returns the same `MatchResult` as full
matching, with `mode` saying which path made it and `tracked` how many of its
matches were followed.  It knows nothing of Zenoh: the node (node.py) calls it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import statistics
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Annotated, Any

import msgspec
import numpy as np
import numpy.typing as npt

from components.matcher.core import FeatureMatcher, MatchMode, MatchResult, Verification
from components.matcher.geometry import verify_planar_motion
from interfaces.features import (
    FeatureExtractor,
    FeatureType,
    Preprocessing,
    gain_stretch,
    keypoint_arrays,
    opencv_keypoint_pixels,
)
from interfaces.images import to_gray

FloatArray = npt.NDArray[np.float64]


class TrackingSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """How to follow matches between frames (the module doc says what each step does).

    enabled: False matches every frame in full (the reference path).
    window_px, pyramid_levels: Lucas–Kanade's window and pyramid depth (the largest
        motion followed is about window × 2^levels pixels between frames).
    predict_motion: each track starts where the last frame's image motion (an affine map of its followed
        tracks), continued over the stamps' interval, puts it; predicted_levels: then this many pyramid levels
        follow it (the motion left is the change of a frame's motion); prediction_max_px: a track they lose or
        move further than this from its prediction is followed again with pyramid_levels from where it was, and
        when more than half are, all are (the prediction is dropped for the frame).
    forward_backward_px: a track must come back this close to where it started.
    forward_backward_every: the backward pass runs on every this-many-th tracked frame (1: every
        frame); with describe_every equal, on the same frames as the descriptor check.
    checks_between_frames: the forward–backward and descriptor checks of frame k's tracks, and a finished
        re-anchoring's merge, run after frame k is out (between_frames) and apply from frame k+1;
        False: the checks in frame k, before its verification.
    max_descriptor_distance: a track's descriptor at its new position against its model
        point's (Hamming bits for ORB, L2 for SIFT); 0 turns the check off.
    descriptor_margin: ... and no more than this above the distance it had when it was
        matched (a track sliding 2 px off its corner adds ~15 bits of 256 on ORB), unless
        within descriptor_floor of it (a point matched at the goal view, 2 bits off, may change
        with the view as any other; drift that stays under the floor is re-anchoring's to catch).
    min_tracks: fewer verified tracks than this and the frame is matched in full.
    min_inlier_fraction: the verification keeps less than this share of the tracks → full.
    top_up_below: tracks below this fraction of the last full matching's → top up.
    top_up_in_background: the top-up is a re-anchoring started at once, in its thread (full matching finds
        the points the tracks lost, merged when done: no frame waits for a detection); False: the detection
        where the object has no track, in the frame.
    top_up_features: the top-up detection's keypoint budget.
    top_up_cell_px: the grid that says where the object has no track.
    reanchor_frames: full matching at least this often (0: only when tracking fails).
    reanchor_in_background: the re-anchoring full matching runs in a thread (False: at once,
        in the frame that starts it, its result merged at the next: the same steps, deterministic).
    max_tracks: at most this many points are followed (0: all), a well-spread subset (spread_subset).
    max_missed_reanchors: a track a re-anchoring did not find stays for this many re-anchorings in a row
        (0: re-anchoring replaces the tracks); missed_agreement_px: ... while the tracks it did find
        are this close to where it found them, at the median (TrackingMatcher._with_missed).
    describe_every: the check (step 2: alignment, and the descriptor for the tracks not aligned) runs on
        every this-many-th tracked frame (1: every frame); between, the verification guards each frame.
    align_every: each check aligns the tracks of every this-many-th model point onto their taught
        patches (subpixel.py), in turn by model index (1: all), and an aligned track is anchored in that frame:
        each track is put back on its point every align_every × describe_every tracked frames (4 by default) as
        well as at every re-anchoring (whose full matching aligns its matches); the others, and those that will
        not align, are described instead; 0: only re-anchoring aligns, every check describes.
    refine_every: on every this-many-th tracked frame, between frames, each track is followed again from its
        anchor frame (where a detection or an alignment put it on its point) straight to the frame, starting
        where the frame-to-frame steps took it: their sum drifts, one step from the anchor does not (0: off).
    refine_levels: that step's pyramid levels (0: none; it starts within a fraction of a pixel).
    refine_max_px: a track that step would move further keeps its pixel.
    refine_max_age: ... and a track anchored more than this many frames ago is not followed from there (the
        view has changed too much for one translation step to compare the two patches fairly).
    frame_counts_at_hz: the frame counts above (forward_backward_every, describe_every, refine_every,
        reanchor_frames, refine_max_age) are at this camera rate; at another (measured from the frames'
        stamps) they are scaled to it, as long in time (frames_at); 0: counted as given at any rate.
    `objservo bench matcher --scene sim --only-tracking` (120 frames of each shipped scenario): the tracks'
    pixel error p99 0.17–1.37 px without either and re-anchoring every 15 frames (912218d), 0.21–0.85 px
    with both, every track aligned at each check every 4th frame and re-anchoring every 90 (b43adbe; full
    matching 0.14–0.76 px; components/matcher/README.md).
    """

    enabled: bool = True
    window_px: Annotated[int, msgspec.Meta(ge=5, le=63)] = 11
    pyramid_levels: Annotated[int, msgspec.Meta(ge=0, le=6)] = 3
    predict_motion: bool = True
    # 0: the finest level alone, whose reach with an 11 px window is ~5 px; a track it moves more than
    # prediction_max_px, half that, goes to the whole pyramid (`objservo bench pipeline`: 0.01-0.02 tracks a
    # frame of ~310, no frame without the prediction; the track step 1.0 ms a frame against 1.1-1.4 at level 1).
    predicted_levels: Annotated[int, msgspec.Meta(ge=0, le=6)] = 0
    prediction_max_px: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 2.5
    forward_backward_px: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 1.0
    forward_backward_every: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 4
    max_descriptor_distance: Annotated[float, msgspec.Meta(ge=0.0)] = 64.0
    descriptor_margin: Annotated[float, msgspec.Meta(ge=0.0)] = 16.0
    descriptor_floor: Annotated[float, msgspec.Meta(ge=0.0)] = 32.0
    min_tracks: Annotated[int, msgspec.Meta(ge=1, le=10000)] = 30
    min_inlier_fraction: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.7
    top_up_below: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.8
    top_up_in_background: bool = True
    top_up_features: Annotated[int, msgspec.Meta(ge=10, le=20000)] = 500
    top_up_cell_px: Annotated[int, msgspec.Meta(ge=4, le=256)] = 32
    # 90 (3 s; 15 before the checks' alignment and the refinement from anchors kept each track on its point
    # between frames, and before a top-up became a re-anchoring): re-anchoring's full matching costs ≈ 50 ms of
    # CPU each time, a third of the matcher's at 15 (`objservo bench pipeline --tracking reanchor_frames=N`:
    # 31-32 % of a core at 15, 29-31 % at 20 then; with align_every 3, 29.6-29.9 % at 60 and 27.9-28.4 % at 90).
    reanchor_frames: Annotated[int, msgspec.Meta(ge=0, le=100000)] = 90
    reanchor_in_background: bool = True
    # RANSAC hypotheses on a tracked frame: tracks are mostly inliers, so 64 triples draw a
    # clean one with certainty (at 70 % inliers (1 − 0.7³)⁶⁴ < 1e-10); full matching keeps its own.
    ransac_iterations: Annotated[int, msgspec.Meta(ge=8, le=100000)] = 64
    # 400: above what full matching finds at the goal here (~330), so it bounds a richer scene's cost
    # without thinning this one's (a cap of 100-200 cost pose accuracy: 4.5 against 3.2 mm p50; at 300
    # the parked pose rested on fewer points than full matching's: bed_pushed heading p50 in the loop
    # 0.020 against 0.015 deg on the same frames, components/matcher/README.md).
    max_tracks: Annotated[int, msgspec.Meta(ge=0, le=100000)] = 400
    max_missed_reanchors: Annotated[int, msgspec.Meta(ge=0, le=100)] = 2
    missed_agreement_px: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 1.5
    # 4 (3 before): the replay of 3 x 5 recordings (objservo same-frames --replay --tracking describe_every=N
    # forward_backward_every=N refine_every=N) is the same against full matching at 3, 4 and 5 and worse at 6
    # (bed_pushed position p99 1.28 against 1.11 mm); a check of ~300 tracks costs 10-15 ms, so every 4th
    # frame is a quarter less of the matcher's CPU than every 3rd (bench pipeline: the check 2.5-2.6 against
    # 3.1-3.8 ms a frame).
    describe_every: Annotated[int, msgspec.Meta(ge=1, le=1000)] = 4
    checks_between_frames: bool = True
    align_every: Annotated[int, msgspec.Meta(ge=0, le=100)] = 1
    refine_every: Annotated[int, msgspec.Meta(ge=0, le=1000)] = 4
    refine_levels: Annotated[int, msgspec.Meta(ge=0, le=6)] = 0
    refine_max_px: Annotated[float, msgspec.Meta(gt=0.0, le=10.0)] = 1.0
    refine_max_age: Annotated[int, msgspec.Meta(ge=1, le=100000)] = 30
    frame_counts_at_hz: Annotated[float, msgspec.Meta(ge=0.0, le=10000.0)] = 30.0


def frames_at(frames: int, frame_rate_hz: float | None, counted_at_hz: float) -> int:
    """A period of `frames` frames at `counted_at_hz`, in frames at `frame_rate_hz`: as long in time, at least
    one frame; 0 (off) stays 0, and so does every count when either rate is unknown or 0."""
    if frames == 0 or not frame_rate_hz or not counted_at_hz:
        return frames
    return max(1, round(frames * frame_rate_hz / counted_at_hz))


class FrameRate:
    """The camera's frame rate from the stamps of the frames seen: the median interval of the last few
    (a dropped frame or a late one does not move it); a stamp that goes back (a replay, a restart) starts
    the estimate again."""

    def __init__(self, intervals: int = 15) -> None:
        self._stamps: deque[float] = deque(maxlen=intervals + 1)

    def add(self, stamp_s: float) -> None:
        if self._stamps and stamp_s <= self._stamps[-1]:
            self._stamps.clear()
        self._stamps.append(stamp_s)

    @property
    def hz(self) -> float | None:
        """None until three intervals were seen."""
        if len(self._stamps) < 4:
            return None
        # statistics.median of 15 Python floats: 1.4 us; numpy's median of the diff, 17 us, every frame.
        stamps = list(self._stamps)
        return 1.0 / statistics.median(b - a for a, b in zip(stamps, stamps[1:]))

    @property
    def last_interval_s(self) -> float | None:
        """The interval from the frame before the newest to the newest (None: fewer than two since a start)."""
        return self._stamps[-1] - self._stamps[-2] if len(self._stamps) >= 2 else None


@dataclass(frozen=True)
class _Periods:
    """The frame counts of TrackingSettings at the camera's measured rate (frames_at)."""

    forward_backward_every: int
    describe_every: int
    refine_every: int
    reanchor_frames: int
    refine_max_age: int

    @classmethod
    def of(cls, settings: TrackingSettings, frame_rate_hz: float | None) -> _Periods:
        return cls(**{name: frames_at(getattr(settings, name), frame_rate_hz, settings.frame_counts_at_hz)
                      for name in ("forward_backward_every", "describe_every", "refine_every", "reanchor_frames",
                                   "refine_max_age")})


@dataclass(frozen=True)
class Tracks:
    """The followed points: each one's model index, pixel, the keypoint shape that describes it,
    its descriptor distance to the model point when it was matched (its anchor) and when last checked."""

    reference_indices: npt.NDArray[np.int64]
    pixels: FloatArray
    size: npt.NDArray[np.float32]
    angle: npt.NDArray[np.float32]
    octave: npt.NDArray[np.int32]
    anchor_distance: FloatArray
    distance: FloatArray
    # Re-anchorings since a detection last put the track on its point (0: found by the last one).
    missed: npt.NDArray[np.int32]
    # The frame that last put the track on its point (a detection, aligned; TrackingMatcher's anchor images,
    # -1: none) and its pixel there: between frames it is followed from there, not by the sum of its steps.
    anchor: npt.NDArray[np.int64]
    anchor_pixels: FloatArray

    def __len__(self) -> int:
        return int(self.reference_indices.shape[0])

    def subset(self, keep: npt.NDArray[Any]) -> Tracks:
        return Tracks(self.reference_indices[keep], self.pixels[keep], self.size[keep], self.angle[keep],
                      self.octave[keep], self.anchor_distance[keep], self.distance[keep], self.missed[keep],
                      self.anchor[keep], self.anchor_pixels[keep])

    def moved_to(self, pixels: FloatArray) -> Tracks:
        return dataclasses.replace(self, pixels=pixels)

    def checked(self, distance: FloatArray) -> Tracks:
        return dataclasses.replace(self, distance=distance)

    def anchored(self, anchor: int, rows: npt.NDArray[Any] | None = None) -> Tracks:
        """The tracks (or those of `rows`) anchored where they are now, in frame `anchor`."""
        frames, pixels = self.anchor.copy(), self.anchor_pixels.copy()
        which = np.ones(len(self), bool) if rows is None else rows
        frames[which], pixels[which] = anchor, self.pixels[which]
        return dataclasses.replace(self, anchor=frames, anchor_pixels=pixels)

    @classmethod
    def found(cls, reference_indices: npt.NDArray[Any], pixels: FloatArray, size: npt.NDArray[Any],
              angle: npt.NDArray[Any], octave: npt.NDArray[Any], distances: npt.NDArray[Any],
              anchor: int = -1) -> Tracks:
        """Tracks just found at these pixels: checked at their match's distance, missed by no re-anchoring,
        anchored there in frame `anchor` (-1: no anchor image)."""
        distances = np.asarray(distances, np.float64)
        pixels = np.asarray(pixels, np.float64)
        n = len(distances)
        return cls(np.asarray(reference_indices, np.int64), pixels, np.asarray(size, np.float32),
                   np.asarray(angle, np.float32), np.asarray(octave, np.int32), distances, distances.copy(),
                   np.zeros(n, np.int32), np.full(n, anchor, np.int64), pixels.copy())

    @classmethod
    def of(cls, result: MatchResult, anchor: int = -1) -> Tracks:
        return cls.found(result.reference_indices, result.pixels, result.keypoint_size, result.keypoint_angle,
                         result.keypoint_octave, result.distances, anchor)

    @classmethod
    def concatenate(cls, first: Tracks, second: Tracks) -> Tracks:
        return cls(*(np.concatenate((getattr(first, name), getattr(second, name)))
                     for name in ("reference_indices", "pixels", "size", "angle", "octave", "anchor_distance",
                                  "distance", "missed", "anchor", "anchor_pixels")))


def spread_subset(pixels: FloatArray, quality: FloatArray, count: int) -> npt.NDArray[np.intp]:
    """Indices of at most `count` points spread over their region: the best (lowest `quality`) of every
    cell of a grid sized for `count` points, then the second best of every cell, and so on."""
    n = len(pixels)
    if n <= count:
        return np.arange(n)
    if count <= 0:
        return np.zeros(0, np.intp)
    low, high = pixels.min(axis=0), pixels.max(axis=0)
    side = max(float(np.sqrt(np.prod(np.maximum(high - low, 1.0)) / count)), 1.0)
    cells = ((pixels - low) // side).astype(np.int64)
    cell = cells[:, 0] * (int((high[1] - low[1]) // side) + 2) + cells[:, 1]
    order = np.lexsort((quality, cell))
    sorted_cells = cell[order]
    starts = np.flatnonzero(np.r_[True, sorted_cells[1:] != sorted_cells[:-1]])
    rank = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))
    chosen = order[np.lexsort((quality[order], rank))[:count]]
    return np.sort(chosen)


def descriptor_distances(a: npt.NDArray[Any], b: npt.NDArray[Any], binary: bool) -> FloatArray:
    """Row-wise distance of two (N, D) descriptor arrays: Hamming bits (binary) or L2."""
    if len(a) == 0:
        return np.zeros(0)
    if binary:
        return np.unpackbits(np.bitwise_xor(a, b), axis=1).sum(axis=1).astype(np.float64)
    return np.linalg.norm(a.astype(np.float64) - b.astype(np.float64), axis=1)


class TrackingMatcher:
    """Full matching to acquire, tracking while it holds; keep one per model and feed it every frame."""

    def __init__(self, matcher: FeatureMatcher, settings: TrackingSettings = TrackingSettings()) -> None:
        import cv2

        self.matcher = matcher
        self.settings = settings
        feature = matcher.reference.feature
        self._binary = feature.binary
        # Descriptors at given pixels need a descriptor that honours given keypoints: ORB and SIFT do.
        self._describer = matcher.extractor if feature.type in (FeatureType.ORB, FeatureType.SIFT) else None
        self._top_up = FeatureExtractor(feature.with_max_features(settings.top_up_features))
        self._knn = cv2.BFMatcher(cv2.NORM_HAMMING if self._binary else cv2.NORM_L2, crossCheck=False)
        self._criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
        self._previous: npt.NDArray[np.uint8] | None = None
        self._camera_key: tuple[Any, ...] | None = None
        self._tracks: Tracks | None = None
        self._since_full = 0
        self._tracked_frames = 0  # since the last full matching: the descriptor check's schedule
        self._full_count = 0
        self._acquired: Tracks | None = None  # the tracks as full matching found them: the object's extent
        # The last tracked frame's planar-motion model: the next frame's tracks fit it but for one frame's
        # motion, so it starts the verification when it still explains them (geometry.verify_planar_motion).
        self._motion_model: FloatArray | None = None
        # Re-anchoring: its own matcher (OpenCV objects are not shared across threads), one worker.
        self._reanchor_matcher = matcher.twin()
        self._executor: ThreadPoolExecutor | None = None
        self._job: _ReanchorJob | None = None
        # The last tracked frame's checks, due between frames (checks_between_frames); None: none due.
        self._pending: _PendingChecks | None = None
        self._between_done = True  # between_frames ran since the last frame
        self._merged = False  # a re-anchoring was merged between frames: the next result says so
        self._checks = 0  # the checks so far: whose turn it is to be aligned (align_every)
        # The frames tracks are anchored in (Tracks.anchor → preprocessed image, its frame number), while a
        # track refers to one.
        self._anchor_images: dict[int, tuple[npt.NDArray[np.uint8], int]] = {}
        self._anchors_made = 0
        self._frames = 0
        self._reanchor_due = False  # a top-up asked for a re-anchoring (top_up_in_background)
        self._background_s: dict[str, float] = {}  # CPU s of the re-anchorings finished since last asked
        self._frame_rate = FrameRate()
        self.periods = _Periods.of(settings, None)  # the frame counts at the camera's rate, this frame
        # The image motion from the frame before the previous one to the previous one (predict_motion), and
        # the stamps' interval from the previous frame to this one (None: unknown, taken as the motion's).
        self._motion: _ImageMotion | None = None
        self._interval_s: float | None = None
        self._events: dict[str, int] = {}  # counts since last asked (events())

    def reset(self) -> None:
        """Forget the tracks: the next frame is matched in full."""
        self._previous, self._tracks, self._acquired, self._since_full = None, None, None, 0
        self._motion_model = None
        self._motion = None
        self._job = None  # a re-anchoring still running finishes unread
        self._pending = None
        self._merged = False
        self._anchor_images = {}
        self._reanchor_due = False

    def warm(self, image: npt.NDArray[Any], camera: Any) -> MatchResult:
        """Run every path once (full matching, optical flow, descriptors at given pixels), then reset.

        A test frame rarely matches the model, so the tracking steps are run on a grid of
        its points: what OpenCV allocates on first use is then allocated before the first frame.
        """
        result = self.match(image, camera)
        gray = self._preprocess(image)
        height, width = gray.shape[:2]
        u, v = np.meshgrid(np.linspace(0.3, 0.7, 4) * width, np.linspace(0.3, 0.7, 4) * height)
        n = u.size
        pixels = np.column_stack((u.ravel(), v.ravel()))
        grid = Tracks.found(np.zeros(n), pixels, np.full(n, 31.0), np.zeros(n), np.zeros(n), np.zeros(n))
        followed, _ = self._follow(grid, gray, gray)
        self._checked(followed, gray)
        self.reset()
        return result

    @property
    def tracking(self) -> bool:
        return self._tracks is not None and len(self._tracks) > 0

    def match(self, image: npt.NDArray[Any], camera: Any, stamp_s: float | None = None) -> MatchResult:
        """The correspondences of one frame (see the module doc for which path makes them); `stamp_s`: its
        camera stamp, whose intervals give the rate the frame counts are scaled to (None: counted as set)."""
        start = time.perf_counter()
        gray = self._preprocess(image)
        preprocessed = time.perf_counter()
        key = (gray.shape, camera.fx, camera.fy, camera.cx, camera.cy, tuple(camera.dist))
        if key != self._camera_key:
            self.reset()
            self._camera_key = key
        settings = self.settings
        result: MatchResult | None = None
        # Nobody ran the last frame's checks and merge after it (a caller that does not publish): now, untimed
        # here, as between_frames would have been.
        self.between_frames()
        self._frames += 1
        self._between_done = False
        self._interval_s = None
        if stamp_s is not None:
            self._frame_rate.add(stamp_s)
            self.periods = _Periods.of(settings, self._frame_rate.hz)
            self._interval_s = self._frame_rate.last_interval_s
        merged, self._merged = self._merged, False
        if settings.enabled and self.tracking and self._previous is not None:
            result = self._track(gray, camera, time.perf_counter())
        if result is None:
            self._job = None
            result = self._full(image, camera, start, gray)
        else:
            due = self._reanchor_due or (self.periods.reanchor_frames > 0 and self._since_full >= self.periods.reanchor_frames)
            if due and self._job is None:
                self._start_reanchor(image, camera, gray)
            # A tracked frame's steps: the preprocessing came before `track`.
            timings = {**result.timings_s, "preprocess": preprocessed - start, "total": time.perf_counter() - start}
            result = _replace(result, timings_s=timings)
        self._previous = gray
        return _replace(result, reanchored=True) if merged else result

    def between_frames(self) -> dict[str, float]:
        """The work the last frame's result did not wait for: its tracks' forward–backward and descriptor
        checks (when due), a finished re-anchoring's merge, then (every refine_every-th tracked frame) each track
        followed again from its anchor. Call it once the result is out; the next
        `match` calls it if nobody did (a second call does nothing). Returns its steps' seconds."""
        if self._between_done:
            return {}
        self._between_done = True
        start = time.perf_counter()
        pending, self._pending = self._pending, None
        if pending is not None and pending.tracks is self._tracks:
            self._tracks = self._pending_checked(pending)
        checked = time.perf_counter()
        self._merged = self._merge_reanchor() or self._merged
        merged = time.perf_counter()
        every = self.periods.refine_every
        if every and self._tracks is not None and self._previous is not None and self._tracked_frames % every == 0:
            self._tracks = self._refined(self._tracks, self._previous)
        self._forget_anchors()
        return {"check": checked - start, "merge": merged - checked, "refine": time.perf_counter() - merged}

    def events(self) -> dict[str, int]:
        """What the tracker counts since the last call: "prediction_dropped" (frames whose motion prediction was
        dropped for the whole pyramid), "prediction_retracked" (tracks the shallow pyramid lost or moved beyond
        prediction_max_px, followed again with the whole pyramid)."""
        counted, self._events = self._events, {}
        return counted

    def _count(self, event: str, increment: int = 1) -> None:
        if increment:
            self._events[event] = self._events.get(event, 0) + increment

    def background_seconds(self) -> dict[str, float]:
        """CPU seconds spent off the frames' path since the last call: the re-anchorings' full matching
        ("reanchor", on its thread's own clock), counted when it is done."""
        spent, self._background_s = self._background_s, {}
        return spent

    def _anchor_in(self, gray: npt.NDArray[np.uint8], frame: int | None = None) -> int:
        """The anchor id of a frame's image (a new one unless it is already an anchor); `frame`: its number
        (default: this frame's)."""
        for anchor, (image, _) in self._anchor_images.items():
            if image is gray:
                return anchor
        self._anchors_made += 1
        self._anchor_images[self._anchors_made] = (gray, self._frames if frame is None else frame)
        return self._anchors_made

    def _forget_anchors(self) -> None:
        """Keep only the anchor images a track (or a re-anchoring under way) still refers to."""
        used = set() if self._tracks is None else set(np.unique(self._tracks.anchor).tolist())
        self._anchor_images = {anchor: entry for anchor, entry in self._anchor_images.items() if anchor in used}

    def _refined(self, tracks: Tracks, gray: npt.NDArray[np.uint8]) -> Tracks:
        """Each track followed again from its anchor (where a detection put it on its point) straight to this
        frame, starting where the frame-to-frame steps took it: their sum drifts, one step from the anchor does
        not. A track the step from its anchor would move more than refine_max_px keeps its pixel."""
        pixels = tracks.pixels.copy()
        for anchor in np.unique(tracks.anchor).tolist():
            image, frame = self._anchor_images.get(anchor, (None, 0))
            if image is None or image is gray or self._frames - frame > self.periods.refine_max_age:
                continue
            rows = np.flatnonzero(tracks.anchor == anchor)
            moved, ok = self._flow(tracks.anchor_pixels[rows], image, gray, initial=pixels[rows],
                                   levels=self.settings.refine_levels)
            ok &= np.linalg.norm(moved - pixels[rows], axis=1) <= self.settings.refine_max_px
            pixels[rows[ok]] = moved[ok]
        return tracks.moved_to(pixels)

    def _pending_checked(self, pending: _PendingChecks) -> Tracks:
        """A tracked frame's tracks after the checks it left for between frames."""
        tracks = pending.tracks
        if pending.round_trip and len(tracks):
            back, ok = self._flow(tracks.pixels, pending.gray, pending.previous)
            returned = np.linalg.norm(back - pending.started_at, axis=1)
            fresh = np.isnan(pending.started_at[:, 0])  # a top-up's: found in the frame, not followed into it
            tracks = tracks.subset(fresh | (ok & (returned <= self.settings.forward_backward_px)))
        if pending.describe:
            tracks = self._checked(tracks, pending.gray)
        return tracks

    def close(self) -> None:
        """Stop the re-anchoring thread (a running job is finished first)."""
        if self._executor is not None:
            self._executor.shutdown(wait=True)
        self._executor = None

    # --- the two paths -------------------------------------------------------------

    def _full(self, image: npt.NDArray[Any], camera: Any, start: float, gray: npt.NDArray[np.uint8]) -> MatchResult:
        result = self.matcher.match(image, camera)
        self._pending = None  # its tracks are gone
        self._since_full = 1
        self._tracked_frames = 0
        self._tracks = None if result.lost else self._capped(Tracks.of(result, self._anchor_in(gray)))
        self._acquired = self._tracks
        self._full_count = self._target_count(len(result))
        self._motion_model = None
        self._motion = None  # no frame-to-frame motion seen yet
        timings = dict(result.timings_s)
        timings["total"] = time.perf_counter() - start
        return _replace(result, timings_s=timings, mode=MatchMode.FULL, tracked=0)

    def _track(self, gray: npt.NDArray[np.uint8], camera: Any, start: float) -> MatchResult | None:
        from interfaces.camera_model import normalize_pixels

        assert self._tracks is not None and self._previous is not None
        settings = self.settings
        self._tracked_frames += 1
        round_trip = self._tracked_frames % self.periods.forward_backward_every == 0
        describe_now = self._tracked_frames % self.periods.describe_every == 0
        later = settings.checks_between_frames
        motion, self._motion = self._motion, None  # kept only if this frame's verification says what it is
        predicted = None if motion is None else motion.predict(self._tracks.pixels, self._interval_s)
        tracks, started_at = self._follow(self._tracks, self._previous, gray, round_trip=round_trip and not later,
                                          predicted=predicted)
        # Fitted only when it is to be used: predict_motion off, there is never a motion to predict from.
        motion = _ImageMotion.fit(started_at, tracks.pixels, self._interval_s) if settings.predict_motion else None
        followed = time.perf_counter()
        if describe_now and not later:
            tracks = self._checked(tracks, gray)
        described = time.perf_counter()
        if len(tracks) < settings.min_tracks:
            return None  # too few followed: full matching reacquires (a top-up only fills gaps)
        topped_up = False
        detected = 0
        followed_count = len(tracks)
        if len(tracks) < settings.top_up_below * self._full_count:
            if settings.top_up_in_background:
                self._reanchor_due = True  # full matching in its thread finds what the tracks lost; no frame waits
            else:
                extra, detected = self._detect_uncovered(tracks, gray)
                if len(extra):
                    tracks = self._with_aligned(tracks, self._capped(extra, self._room(len(tracks))), gray)
                    topped_up = True
        searched = time.perf_counter()
        if len(tracks) < settings.min_tracks:
            return None
        normalized = normalize_pixels(camera, tracks.pixels)
        keep, verified = self._verify(tracks, normalized, camera)
        inliers = int(keep.sum())
        if inliers < settings.min_tracks or inliers < settings.min_inlier_fraction * len(tracks):
            return None  # the tracks no longer agree on one motion: match in full
        done = time.perf_counter()
        kept = tracks.subset(keep)
        self._tracks = kept
        self._since_full += 1
        self._motion = motion
        if later and (round_trip or describe_now):
            # Where each kept track started, for the backward pass: a top-up's new tracks have no start
            # (they were found in this frame, not followed into it) and stay at their pixel.
            origin = np.full((len(tracks), 2), np.nan)
            origin[:followed_count] = started_at
            start_pixels = origin[keep]
            self._pending = _PendingChecks(kept, self._previous, gray, start_pixels, round_trip, describe_now)
        return MatchResult(
            reference_indices=kept.reference_indices, pixels=kept.pixels, normalized=normalized[keep],
            distances=kept.distance, keypoints_detected=detected, tentative=len(tracks), verified=verified,
            lost=inliers < self.matcher.settings.min_matches,
            timings_s={"track": followed - start, "describe": described - followed, "top_up": searched - described,
                       "verify": done - searched, "total": done - start},
            mode=MatchMode.TOPPED_UP if topped_up else MatchMode.TRACKED,
            keypoint_size=kept.size, keypoint_angle=kept.angle, keypoint_octave=kept.octave,
            tracked=int(np.count_nonzero(keep[:followed_count])))

    def _capped(self, tracks: Tracks, room: int | None = None) -> Tracks:
        """At most `room` (default max_tracks) of the tracks, spread over the object (all when no cap)."""
        limit = self.settings.max_tracks if room is None else room
        if not self.settings.max_tracks or len(tracks) <= limit:
            return tracks
        return tracks.subset(spread_subset(tracks.pixels, tracks.anchor_distance, max(limit, 0)))

    def _room(self, count: int) -> int:
        """How many more tracks the cap allows beside `count` (no cap: any)."""
        return max(self.settings.max_tracks - count, 0) if self.settings.max_tracks else 1 << 30

    def _target_count(self, matched: int) -> int:
        """The track count the top-up compares against: full matching's, or the cap below it."""
        return min(matched, self.settings.max_tracks) if self.settings.max_tracks else matched

    # --- re-anchoring ----------------------------------------------------------------

    def _start_reanchor(self, image: npt.NDArray[Any], camera: Any, gray: npt.NDArray[np.uint8]) -> None:
        """Full matching of this frame, off the frame's path; merged by a later frame (_merge_reanchor)."""
        assert self._tracks is not None
        self._reanchor_due = False
        frame = np.array(image, copy=True)  # the caller may reuse its buffer
        if self.settings.reanchor_in_background:
            if self._executor is None:
                self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="matcher-reanchor",
                                                    initializer=_yield_to_the_frames)
            outcome: Future[tuple[MatchResult, float]] | tuple[MatchResult, float] = self._executor.submit(
                _on_thread_clock, self._reanchor_matcher.match, frame, camera)
        else:
            outcome = _on_thread_clock(self._reanchor_matcher.match, frame, camera)
        self._job = _ReanchorJob(gray, outcome, self._frames)
        self._since_full = 0

    def _merge_reanchor(self) -> bool:
        """Merge a finished re-anchoring into the tracks (which are at the previous frame); True if merged."""
        job = self._job
        if job is None or self._previous is None or self._tracks is None:
            return False
        if isinstance(job.outcome, Future):
            if not job.outcome.done():
                return False
            try:
                full, cpu_s = job.outcome.result()
            except Exception:  # noqa: BLE001 - a failed re-anchoring leaves the tracks as they are
                self._job = None
                return False
        else:
            full, cpu_s = job.outcome
        self._job = None
        self._background_s["reanchor"] = self._background_s.get("reanchor", 0.0) + cpu_s
        if full.lost:
            return False
        # Every track is replaced by full matching's own matches in frame k, followed to the previous
        # frame: a track lives no longer than one re-anchoring period without a detection putting it
        # on its point, and takes the detection's position (near the taught view, where detection
        # finds the taught pixels to the hundredth of a pixel, tracking keeps that, not its own
        # accumulated steps). Tracks full matching did not find are dropped.
        anchored = self._capped(Tracks.of(full, self._anchor_in(job.gray, job.frame)))
        if job.gray is not self._previous:
            anchored, _ = self._follow(anchored, job.gray, self._previous)
            anchored = self._checked(anchored, self._previous)
        if len(anchored) < self.settings.min_tracks:
            # Followed from its frame to the previous one, too few of full matching's points survived (the
            # view moved on meanwhile): the tracks stay as they are, and the next re-anchoring tries again.
            # (Replaced by none, the next frame had nothing to follow: the matcher crashed, suite seed 9.)
            return False
        self._tracks = self._with_missed(anchored, self._tracks)
        self._reanchor_due = False  # a top-up asked for while it ran: this was it
        self._acquired = self._tracks
        self._full_count = self._target_count(len(full))
        return True

    def _with_missed(self, anchored: Tracks, tracks: Tracks) -> Tracks:
        """The re-anchoring's tracks, and beside them the tracks it did not find, while they may stay.

        Detection finds a different subset of the model's points in every frame, and which points a pose
        rests on decides how well it is determined: on start_right a re-anchoring on a frame that missed a
        few far points raised the estimator's σθ from 0.07° to 0.36° (the pose 0.5° off for the 27 frames
        to the next good re-anchoring), with every pixel within 2.3 px of its truth. So a tracked point detection missed stays,
        for up to `max_missed_reanchors` re-anchorings in a row. Only while the tracks detection did find
        agree with it (median distance within `missed_agreement_px`): tracks that drifted together (a
        motion the verification cannot see) go, all of them, as before.
        """
        settings = self.settings
        if settings.max_missed_reanchors == 0 or not len(tracks):
            return anchored
        point_of = self.matcher._point_of  # noqa: SLF001 - one id per physical model point
        found, old = point_of[anchored.reference_indices], point_of[tracks.reference_indices]
        order = np.argsort(found, kind="stable")
        slot = np.minimum(np.searchsorted(found[order], old), len(order) - 1)
        refound = found[order][slot] == old
        if np.count_nonzero(refound) < _MIN_AGREEING_TRACKS:
            return anchored
        disagreement = np.linalg.norm(tracks.pixels[refound] - anchored.pixels[order[slot[refound]]], axis=1)
        if np.median(disagreement) > settings.missed_agreement_px:
            return anchored
        missed = tracks.subset(~refound & (tracks.missed < settings.max_missed_reanchors))
        if not len(missed):
            return anchored
        missed = dataclasses.replace(missed, missed=missed.missed + 1)
        return Tracks.concatenate(anchored, self._capped(missed, self._room(len(anchored))))

    # --- the steps -----------------------------------------------------------------

    def _preprocess(self, image: npt.NDArray[Any]) -> npt.NDArray[np.uint8]:
        """The query preprocessing of full matching; the gain stretch with OpenCV's (faster) histogram."""
        import cv2

        if self.matcher.extractor.settings.preprocessing is not Preprocessing.NORMALIZE:
            return self.matcher.extractor.preprocess(image)
        gray = to_gray(image)
        histogram = cv2.calcHist([gray], [0], None, [256], [0, 256]).ravel().astype(np.int64).cumsum()
        return apply_gain_stretch(gray, histogram)

    def _verify(self, tracks: Tracks, normalized: FloatArray, camera: Any) -> tuple[npt.NDArray[np.bool_], bool]:
        settings = self.matcher.settings
        if settings.verification is not Verification.PLANAR:
            return self.matcher.verify(tracks.reference_indices, tracks.pixels, normalized, camera)
        result = verify_planar_motion(self.matcher.reference.normalized[tracks.reference_indices], normalized,
                                      camera.fx, camera.fy, threshold_px=settings.verification_threshold_px,
                                      iterations=self.settings.ransac_iterations, seed=settings.seed,
                                      prior=self._motion_model)
        self._motion_model = result.model if result.verified else None
        return result.inliers, result.verified

    def _follow(self, tracks: Tracks, previous: npt.NDArray[np.uint8], gray: npt.NDArray[np.uint8], *,
                round_trip: bool = True, predicted: FloatArray | None = None) -> tuple[Tracks, FloatArray]:
        """Lucas–Kanade, forward and (round_trip) back; tracks that fail either way, or leave the image, are
        dropped. `predicted`: where each is expected in `gray` (predict_motion; None: where it was, with the whole
        pyramid). Returns the survivors and where each started (its pixel in `previous`)."""
        if len(tracks) == 0:
            return tracks, tracks.pixels
        forward, keep = self._flow_predicted(tracks.pixels, previous, gray, predicted)
        if round_trip:
            backward, back_ok = self._flow(forward, gray, previous)
            keep &= back_ok & (np.linalg.norm(backward - tracks.pixels, axis=1) <= self.settings.forward_backward_px)
        return tracks.subset(keep).moved_to(forward[keep]), tracks.pixels[keep]

    def _flow_predicted(self, pixels: FloatArray, before: npt.NDArray[np.uint8], after: npt.NDArray[np.uint8],
                        predicted: FloatArray | None) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """_flow from the predicted pixels with predicted_levels. A track it loses, or corrects by more than
        prediction_max_px (near the edge of the shallow pyramid's reach, where a wrong minimum is as near as the
        right one), is followed again with the whole pyramid from where it was; all of them are when more than
        half the tracks are (the median correction says the prediction was wrong)."""
        if predicted is None:
            return self._flow(pixels, before, after)
        settings = self.settings
        moved, ok = self._flow(pixels, before, after, initial=predicted, levels=settings.predicted_levels)
        correction = moved - predicted
        again = ~ok | (np.einsum("ij,ij->i", correction, correction) > settings.prediction_max_px ** 2)
        count = int(np.count_nonzero(again))
        if 2 * count > len(again):
            self._count("prediction_dropped")
            return self._flow(pixels, before, after)
        if count:
            self._count("prediction_retracked", count)
            rows = np.flatnonzero(again)
            moved[rows], ok[rows] = self._flow(pixels[rows], before, after)
        return moved, ok

    def _flow(self, pixels: FloatArray, before: npt.NDArray[np.uint8], after: npt.NDArray[np.uint8], *,
              initial: FloatArray | None = None, levels: int | None = None
              ) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """Pyramidal Lucas–Kanade of `pixels` from `before` to `after` (starting at `initial`, default where
        they are; `levels` default pyramid_levels): where each went, and whether it was followed (converged,
        and inside the crop off its margin: one at the crop's edge ran out of it)."""
        import cv2

        settings = self.settings
        window = (settings.window_px, settings.window_px)
        levels = settings.pyramid_levels if levels is None else levels
        # Only the region around the points is needed: both pyramids of a crop cost a fraction of
        # the frame's. Its margin holds the window at the coarsest level and a fast motion; its
        # corner is on the coarsest level's grid, so the pyramids sample as the whole frame's do.
        reach = settings.window_px * 2 ** levels // 2 + _MOTION_MARGIN_PX
        span = pixels if initial is None else np.concatenate((pixels, initial))
        (x0, y0), (x1, y1) = _crop(span, reach, after.shape, 2 ** levels)
        origin = np.array([x0, y0], np.float32)
        start = (pixels.astype(np.float32) - origin).reshape(-1, 1, 2)
        guess = None if initial is None else (initial.astype(np.float32) - origin).reshape(-1, 1, 2)
        moved, status, _ = cv2.calcOpticalFlowPyrLK(before[y0:y1, x0:x1], after[y0:y1, x0:x1], start, guess,
                                                    winSize=window, maxLevel=levels, criteria=self._criteria,
                                                    flags=0 if guess is None else cv2.OPTFLOW_USE_INITIAL_FLOW)
        moved = moved.reshape(-1, 2).astype(np.float64) + origin
        ok = (status.ravel() == 1) & (moved[:, 0] >= x0 + 1) & (moved[:, 0] <= x1 - 2) & \
            (moved[:, 1] >= y0 + 1) & (moved[:, 1] <= y1 - 2)
        return moved, ok

    def _checked(self, tracks: Tracks, gray: npt.NDArray[np.uint8]) -> Tracks:
        """Each track against its model point: those whose turn it is (align_every) aligned onto their taught
        patches (subpixel.py), the others and those that will not align described at their pixel (the
        descriptor check). Lucas–Kanade follows a pixel, not the point, so a track would keep the offset it
        was found with and gather more; alignment puts it back on its point, and a track that fits its taught
        patch within max_shift_px is its point: describing it too would only cost the ORB pyramid."""
        self._checks += 1
        aligner = self.matcher.aligner
        if aligner is None or len(tracks) == 0 or self.settings.align_every == 0:
            return self._check_descriptors(tracks, gray)
        due = (tracks.reference_indices + self._checks) % self.settings.align_every == 0
        alignment = aligner.align(gray, tracks.reference_indices, tracks.pixels, only=due)
        # An aligned track is on its point: this frame is its anchor now. One that will not align keeps its
        # pixel and its anchor if the descriptor check keeps it, not dropped as an unaligned detection is:
        # alignment fails most at the most oblique views, on the far points that alone fix the heading there
        # (dropped, start_right's heading p99 in the loop was 0.160 deg against full matching's 0.128, kept
        # 0.116: objservo same-frames --replay, 3 x 5 recordings at add66dc).
        tracks = tracks.moved_to(alignment.pixels).anchored(self._anchor_in(gray), alignment.aligned)
        aligned, rest = np.flatnonzero(alignment.aligned), np.flatnonzero(~alignment.aligned)
        described = self._check_descriptors(tracks.subset(rest), gray)  # in rest's order
        kept_rest = rest[np.isin(tracks.reference_indices[rest], described.reference_indices)]
        # Back in the tracks' own order: a check drops tracks, it does not sort them.
        order = np.argsort(np.concatenate((aligned, kept_rest)), kind="stable")
        return Tracks.concatenate(tracks.subset(aligned), described).subset(order)

    def _with_aligned(self, tracks: Tracks, extra: Tracks, gray: npt.NDArray[np.uint8]) -> Tracks:
        """The tracks and beside them the new ones aligned onto their taught patches, those that would not align
        left out (a top-up's detection matches what covers the object too: such a match has no patch to fit)."""
        combined = Tracks.concatenate(tracks, extra)
        aligner = self.matcher.aligner
        if aligner is None or len(extra) == 0:
            return combined.anchored(self._anchor_in(gray), np.arange(len(combined)) >= len(tracks))
        new = np.arange(len(combined)) >= len(tracks)
        alignment = aligner.align(gray, combined.reference_indices, combined.pixels, only=new)
        kept = ~new | alignment.aligned
        return combined.moved_to(alignment.pixels).subset(kept).anchored(self._anchor_in(gray), new[kept])

    def _check_descriptors(self, tracks: Tracks, gray: npt.NDArray[np.uint8]) -> Tracks:
        """Describe each track at its new pixel (no detection); keep those that still look like their model point."""
        import cv2

        describer = self._describer
        limit = self.settings.max_descriptor_distance
        if describer is None or limit <= 0 or len(tracks) == 0:
            return tracks
        x0, y0 = 0, 0
        image = gray
        feature = self.matcher.reference.feature
        if feature.type is FeatureType.ORB:
            # ORB describes a keypoint of octave o from a patch within edge·scale^o of it: a crop with
            # that margin describes it as the whole frame does, at a fraction of the pyramid's cost.
            reach = int(np.ceil(feature.orb_edge_threshold * feature.orb_scale_factor ** int(tracks.octave.max()))) + 2
            (x0, y0), (x1, y1) = _crop(tracks.pixels, reach, gray.shape, 1)
            image = gray[y0:y1, x0:x1]
        at = opencv_keypoint_pixels(tracks.pixels - (x0, y0), tracks.octave, feature, image.shape)
        # From Python numbers in C (tolist, map): per-element numpy scalars cost 4× as much, ~0.5 ms for 300.
        n = len(tracks)
        keypoints = list(map(cv2.KeyPoint, at[:, 0].tolist(), at[:, 1].tolist(), tracks.size.tolist(),
                             tracks.angle.tolist(), [0.0] * n, tracks.octave.tolist(), range(n)))
        described, descriptors = describer._detector.compute(image, keypoints)  # noqa: SLF001
        if descriptors is None or len(described) == 0:
            return tracks.subset(np.zeros(len(tracks), bool))
        # compute() drops keypoints too near the border to describe: class_id says which remain.
        which = np.array([k.class_id for k in described], dtype=np.intp)
        model = self.matcher.reference.descriptors[tracks.reference_indices[which]]
        distances = descriptor_distances(np.asarray(descriptors), model, self._binary)
        allowed = np.maximum(tracks.anchor_distance[which] + self.settings.descriptor_margin,
                             self.settings.descriptor_floor)
        good = (distances <= limit) & (distances <= allowed)
        # In the tracks' own order (compute() returns them by octave): a check drops tracks, it does not sort them.
        order = np.argsort(which[good], kind="stable")
        return tracks.subset(which[good][order]).checked(distances[good][order])

    def _detect_uncovered(self, tracks: Tracks, gray: npt.NDArray[np.uint8]) -> tuple[Tracks, int]:
        """New model points from a small detection where the object's region has no track."""
        cell = self.settings.top_up_cell_px
        height, width = gray.shape[:2]
        if len(tracks) < 3:
            return _empty_tracks(), 0
        # The object's region: where full matching found it, moved as the tracks moved since, and
        # wherever the tracks are now; grown by a cell.
        low, high = tracks.pixels.min(axis=0), tracks.pixels.max(axis=0)
        acquired = self._acquired
        if acquired is not None and len(acquired):
            common, now, then = np.intersect1d(tracks.reference_indices, acquired.reference_indices,
                                               return_indices=True)
            if len(common):
                shift = np.median(tracks.pixels[now] - acquired.pixels[then], axis=0)
                low = np.minimum(low, acquired.pixels.min(axis=0) + shift)
                high = np.maximum(high, acquired.pixels.max(axis=0) + shift)
        x0, y0 = np.maximum(low - cell, 0).astype(int)
        x1, y1 = np.minimum(high + cell, [width - 1, height - 1]).astype(int)
        mask = np.zeros((height, width), np.uint8)
        mask[y0 : y1 + 1, x0 : x1 + 1] = 255
        covered = np.unique((tracks.pixels // cell).astype(int), axis=0)
        for cx, cy in covered:
            mask[cy * cell : (cy + 1) * cell, cx * cell : (cx + 1) * cell] = 0
        # On the whole frame (a crop would resample ORB's pyramid on another grid: other keypoints at
        # its coarser levels than full matching's), already preprocessed: not preprocessed twice.
        keypoints, descriptors = self._top_up._detector.detectAndCompute(gray, mask)  # noqa: SLF001
        if descriptors is None or len(keypoints) == 0:
            return _empty_tracks(), 0
        descriptors = np.ascontiguousarray(descriptors, dtype=self.matcher.reference.feature.descriptor_dtype)
        reference = self.matcher.reference
        point_of = self.matcher._point_of  # noqa: SLF001 - one id per physical model point
        tracked_points = set(point_of[tracks.reference_indices].tolist())
        if len(reference.descriptors) < 2:
            return _empty_tracks(), len(keypoints)
        # Against the whole model, as full matching does: a keypoint about as like a tracked point as
        # an untracked one is ambiguous (ratio test against the best at another point), and one
        # whose best is a tracked point adds nothing.
        pairs = self._knn.knnMatch(descriptors, reference.descriptors, k=min(3, len(reference.descriptors)))
        chosen: dict[int, tuple[float, int, int]] = {}  # model point → (distance, query, model index)
        limit = self.settings.max_descriptor_distance
        for query, pair in enumerate(pairs):
            if not pair:
                continue
            best = pair[0]
            best_point = int(point_of[best.trainIdx])
            if best_point in tracked_points:
                continue
            rival = next((m.distance for m in pair[1:] if point_of[m.trainIdx] != best_point), np.inf)
            if best.distance >= self.matcher.settings.ratio * rival:
                continue
            if limit and best.distance > limit:
                continue
            if best.distance < chosen.get(best_point, (np.inf, -1, -1))[0]:
                chosen[best_point] = (best.distance, query, best.trainIdx)
        if not chosen:
            return _empty_tracks(), len(keypoints)
        distances, queries, trains = (np.array(column) for column in zip(*chosen.values()))
        arrays = keypoint_arrays([keypoints[q] for q in queries], self._top_up.settings, gray.shape)
        extra = Tracks.found(trains, arrays["pixels"], arrays["size"], arrays["angle"], arrays["octave"], distances)
        return extra, len(keypoints)


# Fewer tracks found again than this and their agreement with detection says nothing: the missed ones go.
_MIN_AGREEING_TRACKS = 10
_MOTION_MARGIN_PX = 32  # the largest motion between two frames the crop for optical flow allows


def _on_thread_clock(function: Any, *arguments: Any) -> tuple[Any, float]:
    """The function's result and the CPU seconds its thread spent on it (its own clock: not another thread's,
    nor the time it waited for a core)."""
    start = time.thread_time()
    result = function(*arguments)
    return result, time.thread_time() - start


def _yield_to_the_frames() -> None:
    """Lower the re-anchoring thread's scheduling priority (Linux: a thread has its own nice value):
    its full matching is due within a re-anchoring period, a frame's tracking within the frame, and on
    a machine whose cores are shared with the simulator and the rest of the pipeline the scheduler
    should know which one waits."""
    import os
    import threading

    if hasattr(os, "setpriority"):
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), REANCHOR_NICENESS)


REANCHOR_NICENESS = 10


def _crop(pixels: FloatArray, margin: int, shape: tuple[int, ...], grid: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """The box around `pixels` grown by `margin`, inside the image, its corner on a `grid`-pixel grid."""
    height, width = shape[:2]
    # Four numbers: in Python floats (numpy's per-call cost was most of this function's).
    (low_x, low_y), (high_x, high_y) = pixels.min(axis=0).tolist(), pixels.max(axis=0).tolist()
    x0, y0 = max(math.floor(low_x) - margin, 0) // grid * grid, max(math.floor(low_y) - margin, 0) // grid * grid
    x1 = min(width, math.ceil(high_x) + margin + 1)
    y1 = min(height, math.ceil(high_y) + margin + 1)
    return (x0, y0), (x1, y1)


def apply_gain_stretch(gray: npt.NDArray[np.uint8], cumulative_histogram: npt.NDArray[np.int64],
                       low_percentile: float = 1.0, high_percentile: float = 99.0) -> npt.NDArray[np.uint8]:
    """interfaces.features.normalize_gain from a cumulative histogram already made (the same table)."""
    return gain_stretch(gray, cumulative_histogram, low_percentile, high_percentile)


@dataclass(frozen=True)
class _ImageMotion:
    """The image motion of one frame interval: x ↦ A·x + b fitted to the tracks followed through it (affine:
    the object's shift, turn and growth in the image, to the first order), and that interval [s] (None: unknown)."""

    linear: FloatArray  # A (2, 2)
    offset: FloatArray  # b (2,)
    interval_s: float | None

    # Fewer tracks than this say too little about an affine map (6 parameters) to predict from.
    MIN_TRACKS = 12

    @classmethod
    def fit(cls, before: FloatArray, after: FloatArray, interval_s: float | None) -> _ImageMotion | None:
        """Least squares over the tracks followed (the verification has not seen them yet: a few wrong ones bend
        the map by a fraction of their error over the count, which the next frame's Lucas–Kanade absorbs, and a
        prediction that is far off is dropped by its median correction); None when too few tracks or a
        degenerate spread."""
        if len(before) < cls.MIN_TRACKS:
            return None
        linear, offset = _affine_least_squares(before, after)
        return None if linear is None else cls(linear, offset, interval_s)

    def predict(self, pixels: FloatArray, interval_s: float | None) -> FloatArray:
        """Where `pixels` go over `interval_s` at this motion (its displacement scaled by the intervals' ratio;
        either unknown: one interval)."""
        displacement = pixels @ self.linear.T + self.offset - pixels
        if interval_s is not None and self.interval_s:
            displacement *= min(interval_s / self.interval_s, _MAX_PREDICTED_INTERVALS)
        return pixels + displacement


def _affine_least_squares(before: FloatArray, after: FloatArray) -> tuple[FloatArray | None, FloatArray]:
    """A, b minimising Σ|A·before + b − after|²: with the points centred the normal equations split into the
    2 × 2 system of A and b = mean(after) − A·mean(before) (numpy's lstsq, LAPACK's, costs as much as this whole
    fit in its call alone, on every tracked frame's path). A is None when the points are (nearly) on a line."""
    mean_before, mean_after = before.mean(axis=0), after.mean(axis=0)
    centred = before - mean_before
    scatter = centred.T @ centred
    determinant = scatter[0, 0] * scatter[1, 1] - scatter[0, 1] ** 2
    if not determinant > 1e-9 * max(float(np.trace(scatter)) ** 2, 1e-300):
        return None, mean_after
    inverse = np.array([[scatter[1, 1], -scatter[0, 1]], [-scatter[0, 1], scatter[0, 0]]]) / determinant
    linear = ((after - mean_after).T @ centred) @ inverse
    return linear, mean_after - linear @ mean_before


# A prediction over more of the fitted motion's intervals than this (frames dropped, a stall) would guess far
# off: beyond it the median correction drops it anyway, and the whole pyramid follows from where the tracks were.
_MAX_PREDICTED_INTERVALS = 4.0


@dataclass(frozen=True)
class _PendingChecks:
    """A tracked frame's checks left for between frames: its kept tracks, the frames they were followed
    between, where each started (NaN: a top-up's, found in the frame), and which checks are due."""

    tracks: Tracks
    previous: npt.NDArray[np.uint8]
    gray: npt.NDArray[np.uint8]
    started_at: FloatArray
    round_trip: bool
    describe: bool


@dataclass(frozen=True)
class _ReanchorJob:
    gray: npt.NDArray[np.uint8]  # frame k, preprocessed
    outcome: Future[tuple[MatchResult, float]] | tuple[MatchResult, float]  # full matching of frame k, its CPU s
    frame: int  # k


def _empty_tracks() -> Tracks:
    return Tracks.found(np.zeros(0), np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))


def _replace(result: MatchResult, **changes: Any) -> MatchResult:
    import dataclasses

    return dataclasses.replace(result, **changes)
