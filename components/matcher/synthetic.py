"""Synthetic views of textured planar objects, with exact depth: for tests and benchmarks.

A scene is a few textured rectangles (`TexturedPlane`) given in the goal camera
frame F* (the paper's axes: x forward, y right, z down; interfaces/frames.py).
A view is rendered from the camera whose relative pose to the goal is
(θ, t_x, t_y), i.e. every point maps as P = R(θ)P* + T (paper eq. (eqeq1)), so
a test knows the true pose and the true pixel of every reference point.  Each
plane is drawn by cv2.warpPerspective of its texture (a plane's image is a
homography of it), with a per-pixel depth buffer so nearer faces hide farther
ones, and the depth X along the optical axis of every pixel is returned (0
where nothing was drawn, as a depth camera reports "no value").

Exposure is applied in linear light: encoded values are linearised with the
display gamma, multiplied by 2^EV, clipped, and re-encoded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from interfaces.frames import RelativePose, rotation_about_camera_z

FloatArray = npt.NDArray[np.float64]
UInt8Image = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class Intrinsics:
    """Distortion-free pinhole: u = fx·Y/X + cx, v = fy·Z/X + cy."""

    fx: float = 600.0
    fy: float = 600.0
    cx: float = 319.5
    cy: float = 239.5
    width: int = 640
    height: int = 480


@dataclass(frozen=True)
class TexturedPlane:
    """A rectangle origin + s·edge_u + t·edge_v (s, t ∈ [0, 1]) in F*, painted with `texture`.

    texture[row, col] sits at s = col / width, t = row / height.
    object_id: what the label image says for its pixels (0 is "nothing").
    """

    origin: tuple[float, float, float]
    edge_u: tuple[float, float, float]
    edge_v: tuple[float, float, float]
    texture: UInt8Image
    object_id: int = 1


@dataclass(frozen=True)
class RenderedView:
    image: UInt8Image  # (H, W) grey, uint8
    depth_m: FloatArray  # (H, W) X along the optical axis [m]; 0 where nothing was drawn
    labels: npt.NDArray[np.int32]  # (H, W) object_id of the nearest plane, 0 where none

    def object_mask(self, object_id: int = 1) -> UInt8Image:
        return np.where(self.labels == object_id, 255, 0).astype(np.uint8)

    def depth_png_mm(self) -> npt.NDArray[np.uint16]:
        """The depth as a depth camera's 16-bit PNG would hold it: millimetres, 0 = invalid."""
        return np.clip(np.rint(self.depth_m * 1000.0), 0, 65535).astype(np.uint16)


def procedural_texture(width: int, height: int, seed: int = 0) -> UInt8Image:
    """A grey texture rich in corners at several scales (rectangles, discs, lines, fine noise).

    Grey levels span 20–220, as a scene exposed for its mid-tones does, so that
    +1 EV clips some of it (as a real camera would) but not most of it.
    """
    import cv2

    rng = np.random.default_rng(seed)
    canvas = np.full((height, width), 128, dtype=np.uint8)
    area = width * height
    for scale, count in ((0.25, 12), (0.08, 120), (0.03, 500)):
        size = max(2, int(scale * min(width, height)))
        for _ in range(max(1, int(count * area / 640 / 480))):
            x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
            grey = int(rng.integers(20, 221))
            shape = rng.integers(0, 3)
            if shape == 0:
                w, h = (int(v) for v in rng.integers(size // 2 + 1, size + 2, size=2))
                cv2.rectangle(canvas, (x, y), (x + w, y + h), grey, -1)
            elif shape == 1:
                cv2.circle(canvas, (x, y), int(rng.integers(1, size // 2 + 2)), grey, -1)
            else:
                dx, dy = (int(v) for v in rng.integers(-size, size + 1, size=2))
                cv2.line(canvas, (x, y), (x + dx, y + dy), grey, int(rng.integers(1, 4)))
    noise = rng.normal(0.0, 6.0, size=canvas.shape)
    return np.clip(canvas + noise, 0, 255).astype(np.uint8)


def bed_like_box(seed: int = 0, distance: float = 2.0, texture_px_per_m: float = 400.0,
                 length: float = 2.0, depth: float = 0.9, height: float = 0.6,
                 camera_height: float = 0.45, lateral: float = -0.2) -> list[TexturedPlane]:
    """A bed-sized box seen from the goal pose: its long front face `distance` ahead, a side face, a top.

    The camera is `camera_height` above the floor (z down, so the floor is at
    Z = +camera_height); the box spans floor to `height`, so part of its face is
    at the camera's height (y* ≈ 0), as with a real bed.
    """
    top = camera_height - height

    def tex(w_m: float, h_m: float, s: int) -> UInt8Image:
        return procedural_texture(max(8, int(w_m * texture_px_per_m)), max(8, int(h_m * texture_px_per_m)), s)

    left = lateral - length / 2.0
    front = TexturedPlane((distance, left, top), (0.0, length, 0.0), (0.0, 0.0, height),
                          tex(length, height, seed))
    side = TexturedPlane((distance, left + length, top), (depth, 0.0, 0.0), (0.0, 0.0, height),
                         tex(depth, height, seed + 1))
    lid = TexturedPlane((distance + depth, left, top), (0.0, length, 0.0), (-depth, 0.0, 0.0),
                        tex(length, depth, seed + 2))
    return [front, side, lid]


def background_wall(seed: int = 100, distance: float = 6.0, half_width: float = 8.0,
                    half_height: float = 4.0) -> TexturedPlane:
    """Clutter far behind the object (object_id 0 would hide it from labels, so it is 2)."""
    return TexturedPlane((distance, -half_width, -half_height), (0.0, 2 * half_width, 0.0),
                         (0.0, 0.0, 2 * half_height), procedural_texture(1600, 800, seed), object_id=2)


def render_view(scene: list[TexturedPlane], pose: RelativePose = RelativePose(0.0, 0.0, 0.0),
                intrinsics: Intrinsics = Intrinsics(), *, background: int = 90,
                noise_sigma: float = 0.0, seed: int = 0) -> RenderedView:
    """Render the scene from the camera at relative pose `pose` (P = R(θ)P* + T)."""
    import cv2

    size = (intrinsics.width, intrinsics.height)
    image = np.full((intrinsics.height, intrinsics.width), background, dtype=np.float64)
    depth = np.zeros((intrinsics.height, intrinsics.width), dtype=np.float64)
    labels = np.zeros((intrinsics.height, intrinsics.width), dtype=np.int32)
    rotation = rotation_about_camera_z(pose.theta)
    translation = np.array([pose.t_x, pose.t_y, 0.0])
    cols, rows = np.meshgrid(np.arange(intrinsics.width, dtype=np.float64),
                             np.arange(intrinsics.height, dtype=np.float64))
    ray_y = (cols - intrinsics.cx) / intrinsics.fx
    ray_z = (rows - intrinsics.cy) / intrinsics.fy
    for plane in scene:
        corners_star = np.array([plane.origin, np.add(plane.origin, plane.edge_u),
                                 np.add(np.add(plane.origin, plane.edge_u), plane.edge_v),
                                 np.add(plane.origin, plane.edge_v)], dtype=np.float64)
        corners = corners_star @ rotation.T + translation
        if (corners[:, 0] <= 0.05).any():
            continue  # (partly) behind the camera: not needed by any scene here
        pixels = np.column_stack((intrinsics.fx * corners[:, 1] / corners[:, 0] + intrinsics.cx,
                                  intrinsics.fy * corners[:, 2] / corners[:, 0] + intrinsics.cy))
        th, tw = plane.texture.shape[:2]
        source = np.array([[0, 0], [tw, 0], [tw, th], [0, th]], dtype=np.float32) - 0.5
        homography = cv2.getPerspectiveTransform(source, pixels.astype(np.float32))
        warped = cv2.warpPerspective(plane.texture.astype(np.float32), homography, size,
                                     flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
        coverage = cv2.warpPerspective(np.ones((th, tw), np.float32), homography, size,
                                       flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        # Plane n·P = c in the current frame; along the ray (1, y, z): X = c / (n·(1, y, z)).
        normal = np.cross(corners[1] - corners[0], corners[3] - corners[0])
        offset = float(normal @ corners[0])
        denominator = normal[0] + normal[1] * ray_y + normal[2] * ray_z
        with np.errstate(divide="ignore", invalid="ignore"):
            plane_depth = offset / denominator
        drawn = (coverage > 0.5) & (warped >= 0.0) & (plane_depth > 0) & ((depth == 0) | (plane_depth < depth))
        image[drawn] = warped[drawn]
        depth[drawn] = plane_depth[drawn]
        labels[drawn] = plane.object_id
    if noise_sigma > 0:
        image = image + np.random.default_rng(seed).normal(0.0, noise_sigma, size=image.shape)
    return RenderedView(np.clip(np.rint(image), 0, 255).astype(np.uint8), depth, labels)


def apply_exposure(image: UInt8Image, ev: float, gamma: float = 2.2) -> UInt8Image:
    """The image a camera would give with `ev` stops more exposure (linear light ×2^ev, clipped)."""
    linear = (image.astype(np.float64) / 255.0) ** gamma
    exposed = np.clip(linear * 2.0 ** ev, 0.0, 1.0) ** (1.0 / gamma)
    return np.rint(exposed * 255.0).astype(np.uint8)


def project(points_star: FloatArray, pose: RelativePose, intrinsics: Intrinsics = Intrinsics()) -> FloatArray:
    """Pixels (N, 2) in the view at `pose` of points (N, 3) given in F*."""
    points = np.asarray(points_star, dtype=float) @ rotation_about_camera_z(pose.theta).T + \
        np.array([pose.t_x, pose.t_y, 0.0])
    return np.column_stack((intrinsics.fx * points[:, 1] / points[:, 0] + intrinsics.cx,
                            intrinsics.fy * points[:, 2] / points[:, 0] + intrinsics.cy))
