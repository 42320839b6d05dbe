"""The features a lab selects colonies by, measured in pixels: size, gaps, rim, colour.

`measure_features` gives each colony its equivalent diameter, the gap from its edge to the
nearest other colony's edge, the gap from its edge to the dish's edge and its mean colour in CIE
L*a*b* with a named class (`select.colour_class`). Pixels become millimetres elsewhere: the
orchestrator with the camera model at the capture pose, `vision segment --select` with the dish's
known diameter or `--mm-per-px` (docs/architecture.md, Selection). Pure numpy/OpenCV.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from colonypick.services.common.select import colour_class
from colonypick.services.vision.colony import ColonyProps, PixelFeatures
from colonypick.services.vision.dish import DishRegion


def mean_colours(mean_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """L*a*b* (N, 3) and HSV hue [deg] (N,) of mean RGB colours (N, 3) in 0-255."""
    rgb = np.clip(np.asarray(mean_rgb, np.float32).reshape(1, -1, 3) / 255.0, 0, 1)
    lab = cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab).reshape(-1, 3)
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).reshape(-1, 3)
    return lab.astype(np.float64), hsv[:, 0].astype(np.float64) % 360.0


def neighbour_gaps(colonies: list[ColonyProps], reach_px: float) -> list[float | None]:
    """Edge-to-edge gap [px] from each colony to its nearest other colony; None when alone.

    The exact gap of the mask (`nearest_neighbour_px`) where vision measured one (within
    `reach_px`); farther, the gap between equivalent discs (centre distance less both radii),
    never under `reach_px` as the mask found nobody closer.
    """
    n = len(colonies)
    if n < 2:
        return [None] * n
    from scipy.spatial import cKDTree

    xy = np.array([c.centroid for c in colonies], np.float64)
    r = np.sqrt(np.array([c.area_px for c in colonies], np.float64) / math.pi)
    k = min(n, 9)
    dist, idx = cKDTree(xy).query(xy, k=k)
    approx = (dist[:, 1:] - r[:, None] - r[idx[:, 1:]]).min(axis=1)
    out: list[float | None] = []
    for c, g in zip(colonies, approx.tolist(), strict=True):
        if c.nearest_neighbour_px is not None:
            out.append(float(c.nearest_neighbour_px))
        else:
            out.append(float(max(g, reach_px)))
    return out


def measure_features(colonies: list[ColonyProps], dish: DishRegion | None, reach_px: float
                     ) -> None:
    """Set `features` of every colony (see the module docstring).

    `reach_px`: as in :func:`neighbour_gaps` (the reach of `picks.nearest_neighbours`).
    """
    if not colonies:
        return
    lab, hue = mean_colours(np.array([c.mean_rgb for c in colonies]))
    gaps = neighbour_gaps(colonies, reach_px)
    for k, c in enumerate(colonies):
        d = 2.0 * math.sqrt(c.area_px / math.pi)
        rim: float | None = None
        if dish is not None:
            centre = math.hypot(c.centroid[0] - dish.u, c.centroid[1] - dish.v)
            rim = max(0.0, dish.radius_px - centre - d / 2)
        L, a, b = (float(v) for v in lab[k])  # noqa: N806
        c.features = PixelFeatures(
            diameter_px=d, gap_px=gaps[k], rim_px=rim, hue_deg=float(hue[k]), lightness=L,
            a_star=a, b_star=b, chroma=math.hypot(a, b), colour=colour_class(L, a, b),
        )  # fmt: skip
