"""The reference model file: the one definition, used by teaching, the matcher and the estimator.

A reference model is what teaching learns at the goal pose (paper §2, "the 3D
coordinates of the feature points in the reference image are stored"): for
each kept feature i of the object,

    pixels[i]       = (u*_i, v*_i)   where it was seen in the reference image [px]
    normalized[i]   = (x*_i, y*_i) = (Y*/X*, Z*/X*)   paper eq. (xiyi2d), distortion removed
    depths[i]       = X*_i           along the optical axis [m] (paper frame, interfaces/frames.py)
    depth_sigma[i]  = its standard deviation [m] (sensor quantisation/noise, or triangulation)
    descriptors[i]  = uint8 row (ORB, AKAZE) or float32 row (SIFT)

so P*_i = X*_i · (1, x*_i, y*_i).  Optionally the reference image itself, 8-bit grey as
taught (`reference_image`, image_height × image_width), and the object's region in it
(`reference_mask`, uint8, non-zero on the object): the matcher aligns each match to its taught
patch with them (components/matcher/subpixel.py); a model without the image matches to the
detector's pixel.
With it: the calibration of the reference
image, the feature settings (type, parameters, preprocessing: the matcher
describes the query the same way), the image size, a model id (carried by every
FeatureCorrespondences message), where the depth came from, and the record of
the selection: how many candidate keypoints were found and, for each one
dropped, where it was and why (`DropReason`).

File format (version 2): one NumPy .npz archive (zip; each member has a CRC, so
a flipped byte is detected) holding the arrays above under their names, plus
`metadata`, a uint8 array of UTF-8 JSON with `format`, `version`, `model_id`,
`feature`, `image_size`, `calibration`, `depth_source`, `provenance`,
`selection` and `created_utc`.  It is loaded with allow_pickle=False and
validated member by member; any problem raises `ModelFormatError` naming the
file and the problem.  `reference_image` and `reference_mask`, when the model has them, are two more
members (optional: a reader of version 2 without them ignores them).  Version 1 stored ORB's `KeyPoint.pt` as the pixels, up to a
pixel off at ORB's coarse levels (`interfaces.features.level_zero_pixels`); such a
model is read with its ORB pixels moved to where the keypoints are and its
normalised coordinates made anew from them (its depths and descriptors are kept).

Example:
    >>> model = load_model("bed.npz")            # doctest: +SKIP
    >>> model.points().shape                      # doctest: +SKIP
    (412, 3)
"""

from __future__ import annotations

import datetime as _dt
import enum
import hashlib
import json
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import numpy.typing as npt

from interfaces.features import FeatureError, FeatureSettings, FeatureType
from interfaces.messages import CameraCalibration, Header

FloatArray = npt.NDArray[np.float64]

MODEL_FORMAT = "objservo-reference-model"
MODEL_VERSION = 2
_MODEL_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")
# Normalised coordinates must agree with the pixels and the calibration; 1e-6 is
# 0.0006 px at f = 600 px, far above float64 round-off and far below any real error.
_NORMALIZED_TOLERANCE = 1e-6


class ModelFormatError(ValueError):
    """A model file that is missing, not a model, corrupt, of another version, or inconsistent."""


class DepthSource(enum.StrEnum):
    SIM_DEPTH = "sim_depth"  # the simulator's depth image
    RGBD_DEPTH = "rgbd_depth"  # a depth camera's image, registered to the colour image
    TWO_VIEW = "two_view"  # triangulated from a second view a known baseline behind
    SYNTHETIC = "synthetic"  # given directly (tests, benchmarks)


class DropReason(enum.IntEnum):
    """Why a candidate keypoint of the reference image was not kept (stored as its code)."""

    OUTSIDE_MASK = 1  # detected in the region's bounding box but outside the object mask
    NO_DEPTH = 2  # the depth image has no valid value (0) at or around the keypoint
    DEPTH_DISCONTINUITY = 3  # the keypoint sits on a depth edge: its depth is ambiguous
    DEPTH_OUT_OF_RANGE = 4  # depth below the minimum or beyond the maximum configured
    NEAR_CAMERA_HEIGHT = 5  # |y*| ≈ 0: the point is at the camera's height, y*/y blows up
    NOT_MATCHED_IN_SECOND_VIEW = 6  # two-view teaching: no verified match in the second view
    TRIANGULATION_INCONSISTENT = 7  # two-view: its motion in the image disagrees with the baseline
    TRIANGULATION_UNCERTAIN = 8  # two-view: too little parallax, the depth is too uncertain

    @property
    def label(self) -> str:
        return self.name.lower()


@dataclass(frozen=True)
class SelectionRecord:
    """Which candidate keypoints were kept and why the others were not."""

    candidates: int
    kept: int
    dropped_pixels: FloatArray  # (M, 2) u, v of each dropped candidate
    dropped_reasons: npt.NDArray[np.int16]  # (M,) DropReason codes

    def counts(self) -> dict[str, int]:
        """{reason label: count} over every reason (zeros included), in code order."""
        return {reason.label: int(np.count_nonzero(self.dropped_reasons == reason))
                for reason in DropReason}

    def report(self) -> str:
        lines = [f"candidates {self.candidates}, kept {self.kept}, dropped {self.candidates - self.kept}"]
        lines += [f"  dropped, {label.replace('_', ' ')}: {count}"
                  for label, count in self.counts().items() if count]
        return "\n".join(lines)


@dataclass(frozen=True)
class ReferenceModel:
    """The taught reference: object features with depth, at the goal pose. See the module doc."""

    model_id: str
    feature: FeatureSettings
    image_width: int
    image_height: int
    calibration: CameraCalibration
    pixels: FloatArray
    normalized: FloatArray
    depths: FloatArray
    depth_sigma: FloatArray
    descriptors: npt.NDArray[Any]
    keypoint_size: npt.NDArray[np.float32]
    keypoint_angle: npt.NDArray[np.float32]
    keypoint_response: npt.NDArray[np.float32]
    keypoint_octave: npt.NDArray[np.int32]
    selection: SelectionRecord
    depth_source: DepthSource
    provenance: dict[str, Any] = field(default_factory=dict)
    created_utc: str = ""
    reference_image: npt.NDArray[np.uint8] | None = None  # grey, as taught (module doc)
    reference_mask: npt.NDArray[np.uint8] | None = None  # non-zero on the object

    def __post_init__(self) -> None:
        problem = _consistency_problem(self)
        if problem:
            raise ModelFormatError(f"inconsistent reference model: {problem}")

    def __len__(self) -> int:
        return int(self.depths.shape[0])

    def points(self) -> FloatArray:
        """P*_i = X*_i (1, x*_i, y*_i), (N, 3), in the goal camera frame (paper frame)."""
        return self.depths[:, None] * np.column_stack((np.ones(len(self)), self.normalized))

    def summary(self) -> str:
        depth = f"{self.depths.min():.2f}–{self.depths.max():.2f} m" if len(self) else "none"
        return (f"model {self.model_id}: {len(self)} {self.feature.type.value} features, "
                f"{self.image_width}x{self.image_height}, depth {depth} ({self.depth_source.value})")


def default_model_id(stem: str, descriptors: npt.NDArray[Any], depths: FloatArray) -> str:
    """`<stem>-<8 hex digits of the content hash>`, so two different models never share an id."""
    digest = hashlib.sha256(np.ascontiguousarray(descriptors).tobytes()
                            + np.ascontiguousarray(depths, dtype=np.float64).tobytes()).hexdigest()[:8]
    clean = re.sub(r"[^A-Za-z0-9_.\-]", "_", stem)[:100] or "model"
    return f"{clean}-{digest}"


def utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


# --- save / load ---------------------------------------------------------------------

_ARRAYS = ("pixels", "normalized", "depths", "depth_sigma", "descriptors", "keypoint_size",
           "keypoint_angle", "keypoint_response", "keypoint_octave", "dropped_pixels",
           "dropped_reasons")
_REFERENCE_IMAGES = ("reference_image", "reference_mask")


def save_model(model: ReferenceModel, path: str | os.PathLike[str]) -> Path:
    """Write the model as one .npz (atomically: a reader never sees half a file)."""
    path = Path(path)
    metadata = {
        "format": MODEL_FORMAT,
        "version": MODEL_VERSION,
        "model_id": model.model_id,
        "feature": model.feature.to_dict(),
        "image_size": [model.image_width, model.image_height],
        "calibration": msgspec.to_builtins(model.calibration),
        "depth_source": model.depth_source.value,
        "provenance": model.provenance,
        "selection": {"candidates": model.selection.candidates, "kept": model.selection.kept,
                      "counts": model.selection.counts(),
                      "reason_codes": {r.label: int(r) for r in DropReason}},
        "created_utc": model.created_utc,
    }
    arrays = {
        "pixels": model.pixels, "normalized": model.normalized, "depths": model.depths,
        "depth_sigma": model.depth_sigma, "descriptors": model.descriptors,
        "keypoint_size": model.keypoint_size, "keypoint_angle": model.keypoint_angle,
        "keypoint_response": model.keypoint_response, "keypoint_octave": model.keypoint_octave,
        "dropped_pixels": model.selection.dropped_pixels,
        "dropped_reasons": model.selection.dropped_reasons,
    }
    for name in _REFERENCE_IMAGES:
        if getattr(model, name) is not None:
            arrays[name] = getattr(model, name)
    encoded = json.dumps(metadata, sort_keys=True, allow_nan=False).encode("utf-8")
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp",
                                     delete=False) as handle:
        temporary = Path(handle.name)
        try:
            np.savez_compressed(handle, metadata=np.frombuffer(encoded, dtype=np.uint8), **arrays)  # type: ignore[arg-type]  # numpy stubs mistype **kwds
        except BaseException:
            temporary.unlink(missing_ok=True)
            raise
    os.replace(temporary, path)
    return path


def load_model(path: str | os.PathLike[str]) -> ReferenceModel:
    """Read and validate a model file; ModelFormatError says what is wrong with it."""
    path = Path(path)
    if not path.is_file():
        raise ModelFormatError(f"{path}: no such model file")
    try:
        with np.load(path, allow_pickle=False) as archive:
            members = set(archive.files)
            missing = [name for name in ("metadata", *_ARRAYS) if name not in members]
            if missing:
                raise ModelFormatError(f"{path}: not a reference model (missing {', '.join(missing)})")
            raw = archive["metadata"]
            arrays = {name: archive[name] for name in _ARRAYS}
            images = {name: archive[name] for name in _REFERENCE_IMAGES if name in members}
    except ModelFormatError:
        raise
    except Exception as error:  # noqa: BLE001 - numpy's readers raise anything on a corrupt archive
        # (BadZipFile, zlib.error, EOFError, ValueError, and SyntaxError or TokenError from a
        # damaged array header: tests/test_fuzz_inputs.py found the last two).
        raise ModelFormatError(f"{path}: unreadable or corrupt model file ({type(error).__name__}: "
                               f"{error})") from None
    try:
        metadata = json.loads(np.asarray(raw, dtype=np.uint8).tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, TypeError, ValueError) as error:
        raise ModelFormatError(f"{path}: metadata is not JSON ({error})") from None
    try:
        return _from_parts(metadata, arrays, images)
    except ModelFormatError as error:
        raise ModelFormatError(f"{path}: {error}") from None


def _from_parts(metadata: Any, arrays: dict[str, np.ndarray], images: dict[str, np.ndarray] | None = None
                ) -> ReferenceModel:
    if not isinstance(metadata, dict):
        raise ModelFormatError("metadata is not a JSON object")
    if metadata.get("format") != MODEL_FORMAT:
        raise ModelFormatError(f"format is {metadata.get('format')!r}, not {MODEL_FORMAT!r}")
    version = metadata.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ModelFormatError(f"version {version!r} is not an integer")
    if version > MODEL_VERSION:
        raise ModelFormatError(f"model version {version} is newer than this software reads "
                               f"({MODEL_VERSION}): update objservo")
    if version < 1:
        raise ModelFormatError(f"model version {version} is not valid")
    try:
        feature = FeatureSettings.from_dict(metadata.get("feature"))
        calibration = msgspec.convert(metadata.get("calibration"), CameraCalibration)
        width, height = (int(v) for v in metadata["image_size"])
        depth_source = DepthSource(metadata["depth_source"])
        selection_meta = metadata["selection"]
        candidates, kept = int(selection_meta["candidates"]), int(selection_meta["kept"])
        model_id = metadata["model_id"]
    except (FeatureError, msgspec.ValidationError, KeyError, TypeError, ValueError) as error:
        raise ModelFormatError(f"bad metadata: {error}") from None
    provenance = metadata.get("provenance", {})
    if not isinstance(provenance, dict):
        raise ModelFormatError("provenance is not a JSON object")
    selection = SelectionRecord(candidates=candidates, kept=kept,
                                dropped_pixels=np.asarray(arrays["dropped_pixels"], dtype=np.float64),
                                dropped_reasons=arrays["dropped_reasons"])
    pixels, normalized = arrays["pixels"], arrays["normalized"]
    if version == 1:
        pixels, normalized = _version_1_positions(pixels, normalized, arrays["keypoint_octave"], feature,
                                                  calibration, (height, width))
    return ReferenceModel(
        model_id=model_id, feature=feature, image_width=width, image_height=height,
        calibration=calibration, pixels=pixels, normalized=normalized,
        depths=arrays["depths"], depth_sigma=arrays["depth_sigma"], descriptors=arrays["descriptors"],
        keypoint_size=arrays["keypoint_size"], keypoint_angle=arrays["keypoint_angle"],
        keypoint_response=arrays["keypoint_response"], keypoint_octave=arrays["keypoint_octave"],
        selection=selection, depth_source=depth_source, provenance=provenance,
        created_utc=str(metadata.get("created_utc", "")), **(images or {}))


def _version_1_positions(pixels: np.ndarray, normalized: np.ndarray, octave: np.ndarray, feature: FeatureSettings,
                         calibration: CameraCalibration, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A version-1 model's pixels and normalised coordinates as version 2 has them (module doc)."""
    from interfaces.calibration_file import pinhole_camera
    from interfaces.camera_model import CameraModelError, normalize_pixels
    from interfaces.features import level_zero_pixels

    if feature.type is not FeatureType.ORB or not isinstance(pixels, np.ndarray) or pixels.ndim != 2 or \
            not isinstance(octave, np.ndarray) or octave.shape != (pixels.shape[0],) or pixels.dtype != np.float64:
        return pixels, normalized  # nothing to move, or malformed: the consistency check says what
    moved = level_zero_pixels(pixels, octave, feature, shape)
    try:
        return moved, normalize_pixels(pinhole_camera(calibration), moved)
    except CameraModelError:
        return pixels, normalized  # the consistency check reports the calibration


def _consistency_problem(model: ReferenceModel) -> str:
    """'' when every member agrees with every other; else what does not."""
    if not isinstance(model.model_id, str) or not _MODEL_ID.match(model.model_id):
        return f"model id {model.model_id!r} must be 1-128 letters, digits, '_', '.' or '-'"
    if model.image_width < 1 or model.image_height < 1:
        return f"image size {model.image_width}x{model.image_height}"
    if (model.calibration.width, model.calibration.height) != (model.image_width, model.image_height):
        return (f"calibration is for {model.calibration.width}x{model.calibration.height}, "
                f"the image is {model.image_width}x{model.image_height}")
    n = model.depths.shape[0] if model.depths.ndim == 1 else -1
    if n < 1:
        return f"depths must be a non-empty (N,) array, got shape {model.depths.shape}"
    expected = {"pixels": (n, 2), "normalized": (n, 2), "depth_sigma": (n,), "keypoint_size": (n,),
                "keypoint_angle": (n,), "keypoint_response": (n,), "keypoint_octave": (n,)}
    for name, shape in expected.items():
        value = getattr(model, name)
        if not isinstance(value, np.ndarray) or value.shape != shape:
            return f"{name} must have shape {shape}, got {getattr(value, 'shape', type(value))}"
    for name in ("pixels", "normalized", "depths", "depth_sigma"):
        value = getattr(model, name)
        if value.dtype != np.float64:
            return f"{name} must be float64, got {value.dtype}"
        if not np.isfinite(value).all():
            return f"{name} has non-finite values"
    if (model.depths <= 0).any():
        return f"{int((model.depths <= 0).sum())} depth(s) X* ≤ 0"
    if (model.depth_sigma < 0).any():
        return "negative depth_sigma"
    descriptors = model.descriptors
    if descriptors.ndim != 2 or descriptors.shape[0] != n or descriptors.shape[1] < 1:
        return f"descriptors must have shape ({n}, D), got {descriptors.shape}"
    if descriptors.dtype != model.feature.descriptor_dtype:
        return (f"{model.feature.type.value} descriptors must be "
                f"{np.dtype(model.feature.descriptor_dtype).name}, got {descriptors.dtype}")
    if model.feature.descriptor_dtype == np.float32 and not np.isfinite(descriptors).all():
        return "descriptors have non-finite values"
    for name in _REFERENCE_IMAGES:
        image = getattr(model, name)
        if image is not None and (not isinstance(image, np.ndarray) or image.dtype != np.uint8
                                  or image.shape != (model.image_height, model.image_width)):
            return (f"{name} must be uint8 of shape ({model.image_height}, {model.image_width}), got "
                    f"{getattr(image, 'dtype', type(image))} {getattr(image, 'shape', '')}")
    if model.reference_mask is not None and model.reference_image is None:
        return "reference_mask without reference_image"
    selection = model.selection
    if selection.dropped_pixels.shape != (selection.dropped_reasons.shape[0], 2) or \
            selection.dropped_reasons.ndim != 1:
        return "dropped_pixels and dropped_reasons disagree in shape"
    if selection.dropped_reasons.size and not np.isin(selection.dropped_reasons,
                                                      [int(r) for r in DropReason]).all():
        return "dropped_reasons has unknown codes"
    if selection.kept != n or selection.candidates != n + selection.dropped_reasons.shape[0]:
        return (f"selection says {selection.candidates} candidates, {selection.kept} kept, but the "
                f"model has {n} features and {selection.dropped_reasons.shape[0]} dropped")
    return _normalization_problem(model)


def _normalization_problem(model: ReferenceModel) -> str:
    from interfaces.calibration_file import pinhole_camera
    from interfaces.camera_model import CameraModelError, normalize_pixels

    try:
        expected = normalize_pixels(pinhole_camera(model.calibration), model.pixels)
    except CameraModelError as error:
        return f"calibration unusable: {error}"
    worst = float(np.abs(expected - model.normalized).max())
    if worst > _NORMALIZED_TOLERANCE:
        return (f"normalized coordinates disagree with pixels and calibration by up to {worst:.3g} "
                "(the calibration or the arrays were changed)")
    return ""


def stamp_free_calibration(calibration: CameraCalibration) -> CameraCalibration:
    """The calibration as stored in a model: the header carries no stamp or sequence."""
    return msgspec.structs.replace(calibration, header=Header(stamp_ns=0, frame_id="camera"))
