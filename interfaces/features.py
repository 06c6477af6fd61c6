"""Which local features, with which parameters, and the image preprocessing before them.

Teaching and matching must describe the reference and the query the same way, so
one `FeatureSettings` is stored in the reference model (interfaces/reference_model.py)
and the matcher rebuilds its detector from it.

Preprocessing is part of the description: the reference's descriptors were
computed on the preprocessed reference image, so the query gets the same
preprocessing.  A global gain normalisation (percentile stretch) is the
default: ORB's tests compare intensities, so a global gain change (exposure)
barely moves its descriptors, and the stretch keeps FAST's absolute threshold
meaningful in a dark frame.  CLAHE (contrast-limited adaptive histogram
equalisation) and global equalisation are selectable; measured on synthetic
views (`objservo bench matcher` prints the counts side by side), CLAHE loses
matches when the object's share of each tile changes with the viewpoint, and no
preprocessing can bring back what +1 EV clipped to white.

Feature availability: ORB and SIFT are in OpenCV's main module.  OpenCV 5 moved
AKAZE to opencv_contrib (cv2.xfeatures2d); it is looked up in both places and a
clear `FeatureUnavailableError` says how to get it when neither has it.
"""

from __future__ import annotations

import builtins
import enum
from typing import Annotated, Any

import msgspec
import numpy as np
import numpy.typing as npt

from interfaces.images import ImageFormatError, UInt8Image, to_gray


class FeatureType(enum.StrEnum):
    ORB = "orb"
    SIFT = "sift"
    AKAZE = "akaze"


class Preprocessing(enum.StrEnum):
    NONE = "none"  # grey image as it is
    NORMALIZE = "normalize"  # global linear stretch of the 1st–99th percentiles to 0–255
    EQUALIZE = "equalize"  # global histogram equalisation
    CLAHE = "clahe"  # contrast-limited adaptive histogram equalisation (default)


# Binary descriptors (ORB, AKAZE's MLDB) are uint8 and matched with the Hamming
# norm; SIFT's are float32 and matched with L2.
BINARY_FEATURES = frozenset({FeatureType.ORB, FeatureType.AKAZE})


class FeatureError(ValueError):
    """Bad feature settings or an image the detector cannot take."""


class FeatureUnavailableError(FeatureError):
    """The selected feature type is not in this OpenCV build."""


class FeatureSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Detector, descriptor and preprocessing: stored in the model, reused for the query.

    max_features: ORB's nfeatures / SIFT's nfeatures; AKAZE has no such knob, so its
        keypoints are cut to the strongest max_features.
    orb_*: ORB's scale pyramid and FAST threshold (a low threshold keeps corners in
        dark, under-exposed frames).
    akaze_threshold: AKAZE's detector response threshold.
    sift_contrast_threshold: SIFT's contrast threshold.
    clahe_clip_limit, clahe_tile: CLAHE's contrast limit and tile grid (tiles per side).
    """

    type: FeatureType = FeatureType.ORB
    max_features: Annotated[int, msgspec.Meta(ge=10, le=20000)] = 1000
    preprocessing: Preprocessing = Preprocessing.NORMALIZE
    orb_scale_factor: Annotated[float, msgspec.Meta(gt=1.0, le=2.0)] = 1.2
    orb_levels: Annotated[int, msgspec.Meta(ge=1, le=16)] = 8
    orb_fast_threshold: Annotated[int, msgspec.Meta(ge=1, le=100)] = 12
    orb_edge_threshold: Annotated[int, msgspec.Meta(ge=3, le=100)] = 31
    orb_patch_size: Annotated[int, msgspec.Meta(ge=3, le=100)] = 31
    akaze_threshold: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.0008
    sift_contrast_threshold: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.03
    clahe_clip_limit: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 2.0
    clahe_tile: Annotated[int, msgspec.Meta(ge=1, le=64)] = 8

    @property
    def binary(self) -> bool:
        return self.type in BINARY_FEATURES

    @property
    def descriptor_dtype(self) -> builtins.type[np.generic]:
        return np.uint8 if self.binary else np.float32

    def with_max_features(self, max_features: int) -> FeatureSettings:
        return msgspec.structs.replace(self, max_features=max_features)

    def to_dict(self) -> dict[str, Any]:
        return msgspec.to_builtins(self)  # type: ignore[no-any-return]

    @classmethod
    def from_dict(cls, data: object) -> FeatureSettings:
        try:
            return msgspec.convert(data, cls)
        except msgspec.ValidationError as error:
            raise FeatureError(f"bad feature settings: {error}") from None


class FeatureExtractor:
    """Preprocess, detect and describe: one object per settings, reused frame after frame."""

    def __init__(self, settings: FeatureSettings) -> None:
        import cv2

        self.settings = settings
        self._detector = _create_detector(settings)
        self._clahe = (cv2.createCLAHE(clipLimit=settings.clahe_clip_limit,
                                       tileGridSize=(settings.clahe_tile, settings.clahe_tile))
                       if settings.preprocessing is Preprocessing.CLAHE else None)

    def preprocess(self, image: npt.NDArray[Any]) -> UInt8Image:
        import cv2

        try:
            gray = to_gray(image)
        except ImageFormatError as error:
            raise FeatureError(str(error)) from None
        if self.settings.preprocessing is Preprocessing.CLAHE:
            assert self._clahe is not None
            return self._clahe.apply(gray)
        if self.settings.preprocessing is Preprocessing.EQUALIZE:
            return cv2.equalizeHist(gray)
        if self.settings.preprocessing is Preprocessing.NORMALIZE:
            return normalize_gain(gray)
        return gray

    def detect_and_compute(self, image: npt.NDArray[Any],
                           mask: npt.NDArray[np.uint8] | None = None
                           ) -> tuple[list[Any], npt.NDArray[Any]]:
        """Keypoints (cv2.KeyPoint list) and descriptors (N, D) of one image.

        mask: uint8, non-zero where keypoints may be detected (the object region).
        Descriptors are uint8 for binary features, float32 for SIFT; an image
        without keypoints gives an empty (0, D) array.
        """
        return self.detect_and_compute_preprocessed(self.preprocess(image), mask)

    def detect_and_compute_preprocessed(self, gray: UInt8Image, mask: npt.NDArray[np.uint8] | None = None
                                        ) -> tuple[list[Any], npt.NDArray[Any]]:
        """`detect_and_compute` of an image `preprocess` already made (a caller that needs it too)."""
        if mask is not None and mask.shape != gray.shape:
            raise FeatureError(f"mask shape {mask.shape} differs from image shape {gray.shape}")
        keypoints, descriptors = self._detector.detectAndCompute(gray, mask)
        keypoints = list(keypoints)
        if self.settings.type is FeatureType.AKAZE and len(keypoints) > self.settings.max_features:
            order = np.argsort([-k.response for k in keypoints])[: self.settings.max_features]
            keypoints = [keypoints[i] for i in order]
            descriptors = descriptors[order]
        if descriptors is None or len(keypoints) == 0:
            width = self.descriptor_width
            return [], np.zeros((0, width), dtype=self.settings.descriptor_dtype)
        return keypoints, np.ascontiguousarray(descriptors, dtype=self.settings.descriptor_dtype)

    @property
    def descriptor_width(self) -> int:
        return int(self._detector.descriptorSize()) if self.settings.type is not FeatureType.SIFT else 128


def normalize_gain(gray: UInt8Image, low_percentile: float = 1.0, high_percentile: float = 99.0) -> UInt8Image:
    """Undo a global gain/offset change: map the given percentiles to 0 and 255 (a lookup table)."""
    return gain_stretch(gray, np.bincount(gray.ravel(), minlength=256).cumsum(), low_percentile, high_percentile)


def gain_stretch(gray: UInt8Image, cumulative_histogram: npt.NDArray[np.int64], low_percentile: float = 1.0,
                 high_percentile: float = 99.0) -> UInt8Image:
    """`normalize_gain` from a cumulative histogram already made (the tracker makes it on a crop)."""
    import cv2

    total = cumulative_histogram[-1]
    low = int(np.searchsorted(cumulative_histogram, total * low_percentile / 100.0))
    high = int(np.searchsorted(cumulative_histogram, total * high_percentile / 100.0))
    if high <= low:
        return gray
    table = np.clip((np.arange(256) - low) * (255.0 / (high - low)), 0, 255).astype(np.uint8)
    return cv2.LUT(gray, table)


def keypoint_arrays(keypoints: list[Any], settings: FeatureSettings,
                    image_shape: tuple[int, ...]) -> dict[str, npt.NDArray[Any]]:
    """cv2.KeyPoint fields as arrays: pixels (N, 2) where the keypoints really are in the image they
    were detected in (`level_zero_pixels`), size, angle, response, octave."""
    n = len(keypoints)
    octave = np.array([k.octave for k in keypoints], dtype=np.int32)
    return {
        "pixels": level_zero_pixels(np.array([k.pt for k in keypoints], dtype=np.float64).reshape(n, 2),
                                    octave, settings, image_shape),
        "size": np.array([k.size for k in keypoints], dtype=np.float32),
        "angle": np.array([k.angle for k in keypoints], dtype=np.float32),
        "response": np.array([k.response for k in keypoints], dtype=np.float32),
        "octave": octave,
    }


def _orb_level_scales(octave: npt.NDArray[Any], settings: FeatureSettings,
                      image_shape: tuple[int, ...]) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """(nominal scale s^o per keypoint, (N, 2) true scale of its level along x and y)."""
    height, width = image_shape[:2]
    nominal = settings.orb_scale_factor ** np.clip(octave, 0, None).astype(np.float64)
    # ORB's level o is the image resized to cvRound(W / s^o) x cvRound(H / s^o) (half away from zero).
    level_size = np.floor(np.column_stack((width / nominal, height / nominal)) + 0.5)
    return nominal, np.array([width, height], dtype=np.float64) / np.maximum(level_size, 1.0)


def level_zero_pixels(pixels: npt.NDArray[np.float64], octave: npt.NDArray[Any], settings: FeatureSettings,
                      image_shape: tuple[int, ...]) -> npt.NDArray[np.float64]:
    """Where keypoints are in the full-resolution image (OpenCV's convention: integer = pixel centre).

    ORB finds a keypoint of octave o at a pixel x_o of pyramid level o — the image resized to
    round(W / s^o) x round(H / s^o) — and reports x_o · s^o.  The level's true scale is W / round(W / s^o),
    not s^o, and a resize maps pixel centres, so the keypoint is at (x_o + ½) · W / round(W / s^o) − ½:
    the reported pixel is off by up to a pixel at the coarse levels, by an amount that changes with the
    level and grows across the image.  A corner seen at different levels in the taught view and the
    live one then looks moved by that much, and the pose estimated from many of them is biased (by
    0.3–1 % of the distance, measured before this correction: tests/test_features.py holds it to the
    truth of a resized image).  Other detectors' keypoints are returned as they are.
    """
    if settings.type is not FeatureType.ORB or len(pixels) == 0:
        return np.asarray(pixels, dtype=np.float64)
    nominal, true_scale = _orb_level_scales(octave, settings, image_shape)
    return (pixels / nominal[:, None] + 0.5) * true_scale - 0.5


def opencv_keypoint_pixels(pixels: npt.NDArray[np.float64], octave: npt.NDArray[Any], settings: FeatureSettings,
                           image_shape: tuple[int, ...]) -> npt.NDArray[np.float64]:
    """The inverse of `level_zero_pixels`: the `KeyPoint.pt` under which OpenCV describes a keypoint of
    that octave at those pixels of an image of that shape (descriptors at given keypoints)."""
    if settings.type is not FeatureType.ORB or len(pixels) == 0:
        return np.asarray(pixels, dtype=np.float64)
    nominal, true_scale = _orb_level_scales(octave, settings, image_shape)
    return ((pixels + 0.5) / true_scale - 0.5) * nominal[:, None]


def feature_available(feature: FeatureType) -> bool:
    try:
        _factory(feature)
    except FeatureUnavailableError:
        return False
    return True


def _factory(feature: FeatureType) -> Any:
    import cv2

    name = {FeatureType.ORB: "ORB_create", FeatureType.SIFT: "SIFT_create",
            FeatureType.AKAZE: "AKAZE_create"}[feature]
    for module in (cv2, getattr(cv2, "xfeatures2d", None)):
        if module is not None and hasattr(module, name):
            return getattr(module, name)
    raise FeatureUnavailableError(
        f"{feature.value.upper()} is not in this OpenCV build ({cv2.__version__}): OpenCV 5 moved "
        "AKAZE to opencv_contrib; install opencv-contrib-python-headless instead of "
        "opencv-python-headless, or use opencv-python-headless<5, or choose orb or sift")


def _create_detector(settings: FeatureSettings) -> Any:
    factory = _factory(settings.type)
    if settings.type is FeatureType.ORB:
        return factory(nfeatures=settings.max_features, scaleFactor=settings.orb_scale_factor,
                       nlevels=settings.orb_levels, edgeThreshold=settings.orb_edge_threshold,
                       fastThreshold=settings.orb_fast_threshold, patchSize=settings.orb_patch_size)
    if settings.type is FeatureType.SIFT:
        return factory(nfeatures=settings.max_features,
                       contrastThreshold=settings.sift_contrast_threshold)
    return factory(threshold=settings.akaze_threshold)
