"""Synthetic checkerboard views with known intrinsics and distortion: for tests and self-checks.

For every output pixel the distorted pixel is undistorted to its normalised
ray (cv2.undistortPoints, iterated to convergence), the ray is intersected with
the board plane (the inverse of the plane's homography [r₁ r₂ t]), and the
board texture is sampled there (cv2.remap).  So the image is exactly what a
camera with that K and distortion sees, and the true corner pixels are
cv2.projectPoints of the board corners with the same K and distortion.  Each
pixel averages 2×2 samples, as a sensor's pixel area does.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from components.calibrate.core import BoardSpec

FloatArray = npt.NDArray[np.float64]
UInt8Image = npt.NDArray[np.uint8]


def board_texture(board: BoardSpec, square_px: int = 40, margin_squares: int = 1) -> tuple[UInt8Image, int]:
    """The board drawn with (columns+1)×(rows+1) squares and a white margin; returns (texture, margin_px)."""
    squares = np.indices((board.rows + 1, board.columns + 1)).sum(axis=0) % 2
    tile = np.kron(squares, np.ones((square_px, square_px))).astype(np.uint8)
    pattern = np.where(tile == 0, 20, 235).astype(np.uint8)
    margin = margin_squares * square_px
    return np.pad(pattern, margin, constant_values=235), margin


def camera_rays(camera_matrix: FloatArray, distortion: FloatArray, size: tuple[int, int],
                supersample: int = 2) -> FloatArray:
    """Normalised rays (s², H·W, 2) of each pixel's s×s sub-pixel samples (distortion removed).

    They depend on the camera only, so every view of a set reuses them.
    """
    import cv2

    width, height = size
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    cols, rows = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    rays = []
    for dy in offsets:
        for dx in offsets:
            pixels = np.stack(((cols + dx).ravel(), (rows + dy).ravel()), axis=1).reshape(-1, 1, 2)
            rays.append(cv2.undistortPoints(pixels, camera_matrix, distortion, criteria=criteria).reshape(-1, 2))
    return np.stack(rays)


def render_board(board: BoardSpec, camera_matrix: FloatArray, distortion: FloatArray, rvec: FloatArray,
                 tvec: FloatArray, size: tuple[int, int], *, square_px: int = 40, noise_sigma: float = 1.0,
                 seed: int = 0, rays: FloatArray | None = None) -> tuple[UInt8Image, FloatArray]:
    """The grey image of the board at pose (rvec, tvec) (OpenCV camera axes) and its true corner pixels.

    Each pixel averages 2×2 sub-pixel samples (pass `rays` from camera_rays to
    reuse them across views): sampling once per pixel aliases the board's edges
    and biases the detected corners by ~0.1 px, enough to move fx by ~1 px.
    """
    import cv2

    width, height = size
    if rays is None:
        rays = camera_rays(camera_matrix, distortion, size)
    texture, margin = board_texture(board, square_px)
    rotation, _ = cv2.Rodrigues(np.asarray(rvec, dtype=float))
    # Board metres (X, Y) → ray (x, y, 1) up to scale; inverted to go from rays to the board.
    plane = np.column_stack((rotation[:, 0], rotation[:, 1], np.asarray(tvec, dtype=float).ravel()))
    to_board = np.linalg.inv(plane)
    scale = square_px / board.square_m
    accumulated = np.zeros((height, width), np.float64)
    for sample in rays:
        board_xy = np.column_stack((sample, np.ones(len(sample)))) @ to_board.T
        board_xy = board_xy[:, :2] / board_xy[:, 2:3]
        # Corner (i, j) at i·square metres sits at texture pixel margin + (i + 1)·square_px − 0.5.
        map_x = (board_xy[:, 0] * scale + margin + square_px - 0.5).reshape(height, width).astype(np.float32)
        map_y = (board_xy[:, 1] * scale + margin + square_px - 0.5).reshape(height, width).astype(np.float32)
        accumulated += cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=128)
    image = accumulated / len(rays)
    if noise_sigma > 0:
        image = image + np.random.default_rng(seed).normal(0.0, noise_sigma, image.shape)
    image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    corners, _ = cv2.projectPoints(board.object_points().astype(np.float64), np.asarray(rvec, float),
                                   np.asarray(tvec, float), camera_matrix, distortion)
    return image, corners.reshape(-1, 2)


def varied_poses(board: BoardSpec, count: int, seed: int = 0) -> list[tuple[FloatArray, FloatArray]]:
    """Board poses (rvec, tvec) tilted up to ±35°, 0.4–0.8 m away, their centres spread to the
    image's edges (the distortion is only determined where corners were seen)."""
    rng = np.random.default_rng(seed)
    centre = np.array([(board.columns - 1) * board.square_m / 2, (board.rows - 1) * board.square_m / 2, 0.0])
    poses = []
    for _ in range(count):
        import cv2

        angles = np.radians(rng.uniform(-35, 35, size=3) * np.array([1.0, 1.0, 0.4]))
        rvec = angles.copy()
        rotation, _ = cv2.Rodrigues(rvec)
        distance = rng.uniform(0.4, 0.8)
        offset = np.array([rng.uniform(-0.3, 0.3) * distance, rng.uniform(-0.22, 0.22) * distance, distance])
        tvec = offset - rotation @ centre  # the board's centre lands at `offset`
        poses.append((rvec, tvec))
    return poses
