"""The reference model file: round trip, and a clear error for every way a file can be bad."""

from __future__ import annotations

import json
import struct
import zipfile
from pathlib import Path

import msgspec
import numpy as np
import pytest

from components.matcher import synthetic
from components.matcher.teach.core import teach_with_depth
from interfaces.calibration_file import calibration_message
from interfaces.reference_model import (
    MODEL_VERSION,
    DepthSource,
    DropReason,
    ModelFormatError,
    ReferenceModel,
    load_model,
    save_model,
)

INTRINSICS = synthetic.Intrinsics()
CALIBRATION = calibration_message(640, 480, INTRINSICS.fx, INTRINSICS.fy, INTRINSICS.cx, INTRINSICS.cy)


@pytest.fixture(scope="module")
def model() -> ReferenceModel:
    scene = synthetic.bed_like_box(texture_px_per_m=1000) + [synthetic.background_wall()]
    view = synthetic.render_view(scene, intrinsics=INTRINSICS, noise_sigma=1.0, seed=1)
    return teach_with_depth(view.image, view.object_mask(), view.depth_m, CALIBRATION,
                            depth_source=DepthSource.SYNTHETIC, name="bed")


def test_round_trip_keeps_every_member(model: ReferenceModel, tmp_path: Path) -> None:
    path = save_model(model, tmp_path / "bed.npz")
    loaded = load_model(path)
    for name in ("pixels", "normalized", "depths", "depth_sigma", "descriptors", "keypoint_size",
                 "keypoint_angle", "keypoint_response", "keypoint_octave"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name), err_msg=name)
        assert getattr(loaded, name).dtype == getattr(model, name).dtype, name
    assert loaded.model_id == model.model_id and loaded.model_id.startswith("bed-")
    assert loaded.feature == model.feature
    assert loaded.calibration == model.calibration
    assert loaded.depth_source is DepthSource.SYNTHETIC
    assert loaded.selection.counts() == model.selection.counts()
    np.testing.assert_array_equal(loaded.selection.dropped_pixels, model.selection.dropped_pixels)
    np.testing.assert_allclose(loaded.points(), model.points())
    assert loaded.reference_image is not None and loaded.reference_image.dtype == np.uint8
    np.testing.assert_array_equal(loaded.reference_image, model.reference_image)
    assert loaded.reference_mask is not None and set(np.unique(loaded.reference_mask)) <= {0, 255}
    np.testing.assert_array_equal(loaded.reference_mask, model.reference_mask)


def test_a_model_without_its_reference_image_still_loads(model: ReferenceModel, tmp_path: Path) -> None:
    path = save_model(model, tmp_path / "bed.npz")
    without = _rewrite(path, tmp_path / "no_mask.npz", drop="reference_mask")
    assert load_model(without).reference_mask is None and load_model(without).reference_image is not None
    loaded = load_model(_rewrite(without, tmp_path / "no_image.npz", drop="reference_image"))
    assert loaded.reference_image is None
    np.testing.assert_array_equal(loaded.pixels, model.pixels)


def test_points_are_depth_times_bearing(model: ReferenceModel) -> None:
    points = model.points()
    np.testing.assert_allclose(points[:, 0], model.depths)
    np.testing.assert_allclose(points[:, 1:] / points[:, :1], model.normalized)


def _rewrite(source: Path, target: Path, *, metadata: dict | None = None,
             arrays: dict[str, np.ndarray] | None = None, drop: str | None = None) -> Path:
    with np.load(source, allow_pickle=False) as archive:
        members = {name: archive[name] for name in archive.files}
    if metadata is not None:
        members["metadata"] = np.frombuffer(json.dumps(metadata).encode(), dtype=np.uint8)
    members.update(arrays or {})
    if drop:
        del members[drop]
    np.savez(target, **members)
    return target


def _metadata(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as archive:
        return json.loads(archive["metadata"].tobytes())


def test_missing_file_and_non_model_files(tmp_path: Path) -> None:
    with pytest.raises(ModelFormatError, match="no such model file"):
        load_model(tmp_path / "absent.npz")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip archive at all")
    with pytest.raises(ModelFormatError, match="unreadable or corrupt"):
        load_model(garbage)
    other = tmp_path / "other.npz"
    np.savez(other, something=np.zeros(3))
    with pytest.raises(ModelFormatError, match="not a reference model"):
        load_model(other)


def test_truncated_and_bit_flipped_files_are_refused(model: ReferenceModel, tmp_path: Path) -> None:
    path = save_model(model, tmp_path / "bed.npz")
    data = path.read_bytes()
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFormatError, match="corrupt"):
        load_model(truncated)
    # Flip one byte inside the first member's compressed data: its CRC no longer matches.
    with zipfile.ZipFile(path) as archive:
        info = archive.infolist()[0]
    offset = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra) + info.compress_size // 2
    flipped = bytearray(data)
    flipped[offset] ^= 0xFF
    bad = tmp_path / "flipped.npz"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(ModelFormatError):
        load_model(bad)
    # Anywhere in the compressed data: a bad CRC, or a deflate stream zlib itself rejects.
    name_length, extra_length = struct.unpack_from("<HH", data, info.header_offset + 26)  # the local header's own
    start = info.header_offset + 30 + name_length + extra_length
    for position in range(start, start + info.compress_size, max(1, info.compress_size // 64)):
        flipped = bytearray(data)
        flipped[position] ^= 0xFF
        bad.write_bytes(bytes(flipped))
        with pytest.raises(ModelFormatError):
            load_model(bad)


def test_version_and_format_are_checked(model: ReferenceModel, tmp_path: Path) -> None:
    path = save_model(model, tmp_path / "bed.npz")
    metadata = _metadata(path)
    newer = _rewrite(path, tmp_path / "newer.npz", metadata={**metadata, "version": MODEL_VERSION + 1})
    with pytest.raises(ModelFormatError, match="newer than this software reads"):
        load_model(newer)
    foreign = _rewrite(path, tmp_path / "foreign.npz", metadata={**metadata, "format": "something-else"})
    with pytest.raises(ModelFormatError, match="format is 'something-else'"):
        load_model(foreign)
    no_json = tmp_path / "nojson.npz"
    _rewrite(path, no_json, arrays={"metadata": np.frombuffer(b"{not json", dtype=np.uint8)})
    with pytest.raises(ModelFormatError, match="metadata is not JSON"):
        load_model(no_json)


def test_a_version_1_model_is_read_with_its_orb_pixels_where_the_keypoints_are(model: ReferenceModel,
                                                                               tmp_path: Path) -> None:
    """Version 1 stored ORB's KeyPoint.pt; reading it moves those pixels as teaching now does and
    makes the normalised coordinates anew from them (interfaces/features.py, level_zero_pixels)."""
    from interfaces.calibration_file import pinhole_camera
    from interfaces.camera_model import normalize_pixels
    from interfaces.features import opencv_keypoint_pixels

    assert MODEL_VERSION == 2 and int(model.keypoint_octave.max()) >= 3
    shape = (model.image_height, model.image_width)
    as_opencv = opencv_keypoint_pixels(model.pixels, model.keypoint_octave, model.feature, shape)
    path = save_model(model, tmp_path / "bed.npz")
    old = _rewrite(path, tmp_path / "v1.npz", metadata={**_metadata(path), "version": 1},
                   arrays={"pixels": as_opencv,
                           "normalized": normalize_pixels(pinhole_camera(model.calibration), as_opencv)})
    loaded = load_model(old)
    np.testing.assert_allclose(loaded.pixels, model.pixels, atol=1e-9)
    np.testing.assert_allclose(loaded.normalized, model.normalized, atol=1e-12)
    np.testing.assert_array_equal(loaded.depths, model.depths)
    coarse = model.keypoint_octave >= 4
    assert np.abs(as_opencv[coarse] - model.pixels[coarse]).max() > 0.3  # there was something to move


def test_inconsistent_members_are_refused(model: ReferenceModel, tmp_path: Path) -> None:
    path = save_model(model, tmp_path / "bed.npz")
    n = len(model)
    cases = {
        "depths": ({"depths": np.full(n, -1.0)}, "X\\* ≤ 0"),
        "nan": ({"normalized": np.full((n, 2), np.nan)}, "non-finite"),
        "shape": ({"pixels": model.pixels[:-1]}, "pixels must have shape"),
        "dtype": ({"descriptors": model.descriptors.astype(np.float32)}, "descriptors must be uint8"),
        "image": ({"reference_image": model.reference_image[:-1]}, "reference_image must be uint8 of shape"),
        "image_dtype": ({"reference_image": model.reference_image.astype(np.float32)},
                        "reference_image must be uint8"),
    }
    for name, (arrays, message) in cases.items():
        with pytest.raises(ModelFormatError, match=message):
            load_model(_rewrite(path, tmp_path / f"{name}.npz", arrays=arrays))
    with pytest.raises(ModelFormatError, match="missing depth_sigma"):
        load_model(_rewrite(path, tmp_path / "missing.npz", drop="depth_sigma"))
    # A calibration edited after teaching no longer agrees with the stored normalised coordinates.
    metadata = _metadata(path)
    metadata["calibration"]["fx"] = metadata["calibration"]["fx"] * 1.01
    with pytest.raises(ModelFormatError, match="normalized coordinates disagree"):
        load_model(_rewrite(path, tmp_path / "calib.npz", metadata=metadata))


def test_drop_reasons_are_stored_as_known_codes(model: ReferenceModel) -> None:
    counts = model.selection.counts()
    assert set(counts) == {reason.label for reason in DropReason}
    assert sum(counts.values()) == model.selection.candidates - model.selection.kept
    assert counts["outside_mask"] > 0  # detection runs in the grown bounding box
    assert "kept" in model.selection.report()


def test_calibration_struct_is_plain_json_in_the_file(model: ReferenceModel, tmp_path: Path) -> None:
    metadata = _metadata(save_model(model, tmp_path / "bed.npz"))
    assert metadata["calibration"] == msgspec.to_builtins(model.calibration)
    assert metadata["feature"]["type"] == "orb"
    assert metadata["image_size"] == [640, 480]
