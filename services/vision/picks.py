"""Pick points and pickability: where the pipette goes into a colony, and whether it may.

Pixels of the original image. Pure numpy/OpenCV.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from colonypick.services.vision.colony import ColonyProps
from colonypick.services.vision.dish import DishRegion

#: How a colony's pick point is chosen: "inscribed", the pixel deepest inside the colony
#: (farthest from its edge and from any colony it touches), so the tip lands in the colony even
#: when it is not convex; "centroid", its centre of mass.
STRATEGIES = ("inscribed", "centroid")


def pixel_order(strategy: str, lab: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Order of foreground pixels grouping them by label, the pick pixel first in each group.

    lab: (P,) label of each foreground pixel, in raster order; depth: (P,) its distance to its
    colony's edge. For "inscribed" each label's pixels come deepest first (ties: raster order),
    for "centroid" in raster order.
    """
    if strategy == "inscribed":
        return np.lexsort((-depth, lab))
    return np.argsort(lab, kind="stable")


def pick_points(strategy: str, order: np.ndarray, starts: np.ndarray, us: np.ndarray,
                vs: np.ndarray, cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    """Pick points (K, 2) float64 (u, v) of the K labels present, in ascending label order.

    order, starts: :func:`pixel_order` and where each label's group begins in it; us, vs: (P,)
    frame coordinates of the foreground pixels; cx, cy: (K,) centroids of the labels.
    """
    if strategy == "inscribed":
        deepest = order[starts]
        return np.stack([us[deepest], vs[deepest]], 1).astype(np.float64)
    return np.stack([cx, cy], 1)


def nearest_neighbours(labels: np.ndarray, colonies: list[ColonyProps], radius_px: float) -> None:
    """Set each colony's edge-to-edge distance to the nearest other colony within reach.

    Only neighbours within max(radius_px, 1) * 2 px are looked for; farther ones leave None.
    """
    reach = math.ceil(max(radius_px, 1.0) * 2) + 1
    h, w = labels.shape
    if len(colonies) < 2:
        return
    bb = np.array([c.bbox for c in colonies], np.int64)
    x0s, y0s = bb[:, 0] - reach, bb[:, 1] - reach
    x1s, y1s = bb[:, 0] + bb[:, 2] + reach, bb[:, 1] + bb[:, 3] + reach
    # a neighbour is only possible where the grown boxes overlap another box
    near = ((x0s[:, None] < bb[None, :, 0] + bb[None, :, 2]) & (bb[None, :, 0] < x1s[:, None])
            & (y0s[:, None] < bb[None, :, 1] + bb[None, :, 3]) & (bb[None, :, 1] < y1s[:, None]))
    np.fill_diagonal(near, False)
    for j in np.nonzero(near.any(axis=1))[0]:
        c = colonies[int(j)]
        x, y, bw, bh = c.bbox
        x0, y0 = max(0, x - reach), max(0, y - reach)
        x1, y1 = min(w, x + bw + reach), min(h, y + bh + reach)
        win = labels[y0:y1, x0:x1]
        others = (win > 0) & (win != c.id)
        if not others.any():
            continue
        d = cv2.distanceTransform((~others).astype(np.uint8), cv2.DIST_L2, 5)
        own = win == c.id
        gap = float(d[own].min()) - 1.0  # pixel centres one apart touch: gap 0
        if gap <= reach:
            c.nearest_neighbour_px = max(0.0, gap)


def reject_reason(c: ColonyProps, shape: tuple[int, int], dish: DishRegion | None, *,
                  min_area_px: float, max_area_px: float | None, min_circularity: float,
                  isolation_px: float, min_pick_score: float, edge_margin_px: float
                  ) -> str | None:
    """The first filter colony `c` of a frame of `shape` (H, W) fails, or None when pickable.

    A pick needs a colony large and round enough to hold the tip, clear of its neighbours (a
    mixed sample otherwise), one the model is sure of, and clear of the frame's and the dish's
    edge (the wall and its reflections).
    """
    if c.area_px < min_area_px:
        return "area_small"
    if max_area_px is not None and c.area_px > max_area_px:
        return "area_large"
    if c.circularity < min_circularity:
        return "circularity"
    if c.nearest_neighbour_px is not None and c.nearest_neighbour_px < isolation_px:
        return "isolation"
    if c.score < min_pick_score:
        return "low_score"
    x, y, bw, bh = c.bbox
    h, w = shape
    if x <= 0 or y <= 0 or x + bw >= w or y + bh >= h:
        return "edge"
    if dish is not None:
        far = max(math.hypot(px - dish.u, py - dish.v)
                  for px, py in ((x, y), (x + bw, y), (x, y + bh), (x + bw, y + bh)))
        r_out = math.hypot(c.centroid[0] - dish.u, c.centroid[1] - dish.v) + math.sqrt(
            c.area_px / math.pi)
        if min(far, r_out) > dish.radius_px - edge_margin_px:
            return "edge"
    return None
