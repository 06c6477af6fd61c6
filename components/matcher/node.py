"""The matcher's process: camera/image (latest only) + camera/calibration → matcher/correspondences.

Each loop takes the newest image (a ring of one: frames that arrived while the
previous one was being matched are dropped and counted, never queued), matches
it against the reference model with the live calibration, and publishes the
FeatureCorrespondences with header.source_stamp_ns = the image's source stamp
(so latency is traceable to the camera frame) and `lost` set when too few
matches survived (the survivors are still listed; `lost` is authoritative).
Frames are skipped, counted, until a calibration of their size has arrived.
Once a frame is published, the tracker's checks it did not wait for run
(TrackingMatcher.between_frames), before the next frame is taken.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from components.matcher.config import MatcherConfig
from components.matcher.core import FeatureMatcher, MatchResult, correspondences_message
from components.matcher.tracking import TrackingMatcher
from interfaces.calibration_file import pinhole_camera
from interfaces.config import resolve
from interfaces.images import image_array
from interfaces.keys import CAMERA_CALIBRATION, CAMERA_IMAGE, MATCHER_CORRESPONDENCES
from interfaces.messages import CameraCalibration, ComponentHealth
from interfaces.node import Node
from interfaces.reference_model import ReferenceModel, load_model
from interfaces.session import ZenohSettings

COMPONENT = "matcher"
GIL_SWITCH_INTERVAL_S = 0.001


def warm_up(matcher: TrackingMatcher, model: ReferenceModel) -> MatchResult:
    """Match one textured test frame of the model's size: detector, matcher and tracker run once.

    OpenCV allocates its pyramids and the matcher its buffers on first use; doing it
    before the node declares itself ready keeps that out of the first camera frame.
    The tracker is reset after, so the first camera frame is matched in full.
    """
    calibration = model.calibration
    texture = np.random.default_rng(0).integers(0, 256, (calibration.height // 8 + 1, calibration.width // 8 + 1),
                                                dtype=np.uint8)
    frame = np.kron(texture, np.ones((8, 8), dtype=np.uint8))[:calibration.height, :calibration.width]
    return matcher.warm(np.ascontiguousarray(frame), pinhole_camera(calibration))


def run_matcher(config: MatcherConfig, base_dir: Path, settings: ZenohSettings | None = None,
                model_path: Path | None = None) -> int:
    model = load_model(model_path or resolve(base_dir, config.model))
    if config.opencv_threads:
        import cv2

        cv2.setNumThreads(config.opencv_threads)
    # The re-anchoring thread's Python steps hold the GIL; a frame arriving meanwhile waits for the
    # holder to let go, which CPython asks for after the switch interval (5 ms by default: a tracked
    # frame's whole budget). 1 ms bounds that wait at a cost of a few more switches.
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    matcher = TrackingMatcher(FeatureMatcher.for_model(model, config.matcher, config.alignment), config.tracking)
    try:
        return _serve(matcher, model, config, settings)
    finally:
        matcher.close()


def _serve(matcher: TrackingMatcher, model: ReferenceModel, config: MatcherConfig,
           settings: ZenohSettings | None) -> int:
    with Node(COMPONENT, config.robot_id, settings, status_period_s=config.status_period_s) as node:
        node.log.info("%s; %s; %s", model.summary(), config.matcher, config.tracking)
        latest_calibration: list[CameraCalibration] = []

        def on_calibration(message: CameraCalibration) -> None:
            if latest_calibration and latest_calibration[0] == message:
                return
            latest_calibration[:] = [message]

        node.subscribe(CAMERA_CALIBRATION, on_calibration)
        images = node.latest(CAMERA_IMAGE)
        publisher = node.publisher(MATCHER_CORRESPONDENCES)
        cameras: dict[tuple, object] = {}
        warm = warm_up(matcher, model)
        node.mark_ready(f"warm ({warm.keypoints_detected} keypoints on a test frame); "
                        "waiting for images and the calibration")
        while not node.stop_requested:
            image = images.take(config.frame_timeout_s)
            if image is None:
                if not node.stop_requested:
                    node.set_health(ComponentHealth.DEGRADED, f"no image for {config.frame_timeout_s} s")
                continue
            received = time.monotonic()
            # Where a frame's time in this process goes, summed [µs] (`objservo bench pipeline` divides by
            # the frames): from Zenoh's hand-over to this thread, decoding, matching, publishing.
            node.count("time_us:queued", (images.woke_ns - images.arrived_ns) // 1000)
            node.count("time_us:decode", (images.decoded_ns - images.woke_ns) // 1000)
            calibration = latest_calibration[0] if latest_calibration else None
            if calibration is None or (calibration.width, calibration.height) != (image.width, image.height):
                node.count("skipped:no_calibration" if calibration is None else "skipped:size_mismatch")
                node.set_health(ComponentHealth.STARTING if calibration is None else ComponentHealth.DEGRADED,
                                "no calibration yet" if calibration is None else
                                f"image {image.width}x{image.height}, calibration "
                                f"{calibration.width}x{calibration.height}")
                continue
            key = (calibration.fx, calibration.fy, calibration.cx, calibration.cy, tuple(calibration.distortion))
            camera = cameras.get(key)
            if camera is None:
                camera = cameras[key] = pinhole_camera(calibration)
            matching = time.monotonic_ns()
            try:
                result = matcher.match(image_array(image), camera,
                                       (image.header.source_stamp_ns or image.header.stamp_ns) * 1e-9)
            except Exception:  # noqa: BLE001 - one frame's failure must not end the matcher (it did: seed 9)
                node.count("errors")
                node.log.exception("matching failed on this frame; starting again from full matching")
                matcher.reset()
                continue
            matched = time.monotonic_ns()
            stamp = None
            if config.stamp_clock == "source":
                stamp = (image.header.source_stamp_ns or image.header.stamp_ns) + \
                    int((time.monotonic() - received) * 1e9)
            publisher.publish(correspondences_message(result, model, image, publisher.header, stamp))
            node.count("time_us:match", (matched - matching) // 1000)
            for step, seconds in result.timings_s.items():
                if step != "total":
                    node.count(f"time_us:match.{step}", int(seconds * 1e6))
            published = time.monotonic_ns()
            node.count("time_us:publish", (published - matched) // 1000)
            # The checks and merge the frame did not wait for, while no frame is waiting (tracking.py).
            for step, seconds in matcher.between_frames().items():
                node.count(f"time_us:between.{step}", int(seconds * 1e6))
            for step, seconds in matcher.background_seconds().items():
                node.count(f"time_us:background.{step}", int(seconds * 1e6))
            for event, count in matcher.events().items():
                node.count(f"tracking:{event}", count)
            node.count("frames")
            node.count(f"mode:{result.mode.value}")
            if result.reanchored:
                node.count("reanchored")
            node.count("matches", len(result))
            if result.lost:
                node.count("lost")
                node.set_health(ComponentHealth.DEGRADED,
                                f"object lost: {len(result)} matches < {config.matcher.min_matches}")
            else:
                node.set_health(ComponentHealth.OK)
    return 0
