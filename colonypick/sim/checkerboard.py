"""Checkerboard photos rendered through the pinhole model, to test camera calibration.

The board is drawn as a texture on its z = 0 plane and viewed with the same ray-plane remap the
plate renderer uses, so a calibration that recovers the intrinsics from these images recovers
the model the simulator draws with.
"""

# Matrix and image-size names (R, T, K, H, W) follow the maths and OpenCV.
# ruff: noqa: N803

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from colonypick.services.common.geometry import PinholeCamera
from colonypick.sim.plate import PlateTexture, render_view


def board_texture(
    pattern: tuple[int, int] = (9, 6), square_m: float = 0.025, px_per_square: int = 40
) -> PlateTexture:
    """A checkerboard with `pattern` = (columns, rows) inner corners and a one-square white margin.

    The board frame has its origin at the first inner corner, x along the columns and y along the
    rows, so inner corner (i, j) is at (i * square_m, j * square_m, 0).
    """
    cols, rows = pattern
    nx, ny = cols + 1, rows + 1
    margin = 1
    w = (nx + 2 * margin) * px_per_square
    h = (ny + 2 * margin) * px_per_square
    img = np.ones((h, w, 3), np.float32)
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2 == 0:
                y0 = (j + margin) * px_per_square
                x0 = (i + margin) * px_per_square
                img[y0 : y0 + px_per_square, x0 : x0 + px_per_square] = 0.05
    ppm = px_per_square / square_m
    # texel (0, 0) centre; the first inner corner is (margin + 1) squares in
    o = -(margin + 1) * square_m + 0.5 / ppm
    return PlateTexture(
        rgb=img,
        alpha=np.ones((h, w), np.float32),
        labels=np.zeros((h, w), np.uint16),
        px_per_m=float(ppm),
        origin_m=(o, o),
    )


def corners(pattern: tuple[int, int] = (9, 6), square_m: float = 0.025) -> NDArray[np.float64]:
    """Inner corners (cols * rows, 3) in the board frame [m], row by row."""
    cols, rows = pattern
    g = np.array([(i * square_m, j * square_m, 0.0) for j in range(rows) for i in range(cols)])
    return g


def render_checkerboard(
    camera: PinholeCamera,
    camera_T_board: NDArray[np.float64],
    pattern: tuple[int, int] = (9, 6),
    square_m: float = 0.025,
    noise_sigma: float = 0.0,
    seed: int = 0,
) -> NDArray[np.uint8]:
    """A grey (H, W) uint8 photo of the board at pose `camera_T_board` (4, 4) [m]."""
    import cv2

    tex = board_texture(pattern, square_m, px_per_square=max(20, int(camera.fx * square_m)))
    bg = np.full((camera.height, camera.width, 3), 0.5, np.float32)
    img, _ = render_view(tex, camera, np.eye(4), np.asarray(camera_T_board, np.float64), bg)
    g = img[..., 0]
    if noise_sigma > 0:
        g = g + np.random.default_rng(seed).normal(0, noise_sigma, g.shape).astype(np.float32)
    g = np.asarray(cv2.GaussianBlur(g, (0, 0), 0.7), dtype=np.float32)
    return np.clip(g * 255 + 0.5, 0, 255).astype(np.uint8)
