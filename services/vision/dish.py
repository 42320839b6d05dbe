"""The Petri dish in a frame: the usable agar disc, found as a circle of rim edges.

Pixels of the original image (origin top-left, u right, v down). OpenCV only, no model.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class DishRegion:
    """The usable agar disc: centre (u, v) and radius, in pixels."""

    u: float
    v: float
    radius_px: float

    def mask(self, shape: tuple[int, int]) -> np.ndarray:
        """Binary mask (H, W) uint8 {0, 1} of the disc for an image of `shape` (H, W)."""
        out = np.zeros(shape, np.uint8)
        cv2.circle(out, (round(self.u), round(self.v)), max(1, round(self.radius_px)), 1, -1)
        return out


def find_dish(image_rgb: np.ndarray, prob: np.ndarray | None = None,
              min_radius_frac: float = 0.15, min_held: float = 0.5, near: float = 1.5,
              min_near_held: float = 0.9) -> DishRegion | None:
    """Find the Petri dish as a large circle of edges; None when there is none.

    image_rgb: (H, W, 3) uint8. prob: optional colony probability (H', W') of the same image
    (any size): among the circles with rim support, the one holding most of the colony blobs
    (counted, not weighed: one large false blob outside the dish, a glove or a label, must not
    outvote the colonies inside) wins, so an inner reflection or a wall ring does not cut
    colonies off; a circle holding less than `min_held` of the blobs is no dish (in a close-up
    the rim may be out of the frame, and the best circle left is some ring across the agar:
    better no dish than half the colonies). Nor is one holding less than `min_near_held` of the
    blobs within `near` radii of its centre: colonies just past a ring show that the agar goes
    on there, while clutter far out on the bench does not count against the rim (what that test
    gained: weights/MODEL_CARD.md).

    Candidates are Hough circles on a blurred copy scaled to 128 px on the long side (the blur
    removes colony edges, the rim stays). A candidate needs at least 40 % of its circumference
    inside the frame and edge support on at least 30 % of that, so a blank frame or a frame of
    clutter gives None. The returned radius is shrunk by 2 % to leave out the rim and the wall,
    where reflections look like colonies.
    """
    h, w = image_rgb.shape[:2]
    s = 128.0 / max(h, w)
    small = cv2.resize(image_rgb, (max(1, round(w * s)), max(1, round(h * s))),
                       interpolation=cv2.INTER_AREA)
    gray = cv2.GaussianBlur(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY), (0, 0), 2.0)
    sh, sw = gray.shape
    circles = cv2.HoughCircles(gray, cv2.HOUGH_GRADIENT, dp=1, minDist=2, param1=50, param2=18,
                               minRadius=max(4, int(min_radius_frac * min(sh, sw))),
                               maxRadius=int(0.75 * max(sh, sw)))
    if circles is None:
        return None
    edges = cv2.dilate(cv2.Canny(gray, 25, 50), np.ones((3, 3), np.uint8))
    blobs = None
    if prob is not None:
        # colony blobs, one vote each (a large false blob, a glove or a label, outside the dish
        # must not outvote the colonies inside it), as centres in the small image's pixels;
        # labelled in the bounding box of the mask, which is all the labelling needs
        m = (prob > 0.5).astype(np.uint8)
        bx, by, bw, bh = cv2.boundingRect(m)
        blobs = np.zeros((0, 2))
        if bw:
            _, _, stats, cents = cv2.connectedComponentsWithStats(m[by:by + bh, bx:bx + bw],
                                                                  connectivity=8)
            ps = np.array([sw / prob.shape[1], sh / prob.shape[0]])
            blobs = (cents[1:][stats[1:, cv2.CC_STAT_AREA] >= 4] + (bx, by) + 0.5) * ps - 0.5
    # all candidates at once: (K, 360) points of each circle
    cx, cy, r = (circles[0][:40, j][:, None] for j in range(3))
    theta = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    xs = cx + r * np.cos(theta)
    ys = cy + r * np.sin(theta)
    inside = (xs >= 0) & (xs < sw - 0.5) & (ys >= 0) & (ys < sh - 0.5)
    n_in = inside.sum(1)
    visible = n_in / inside.shape[1]
    on_edge = edges[np.where(inside, np.round(ys), 0).astype(int),
                    np.where(inside, np.round(xs), 0).astype(int)]
    support = np.where(inside, on_edge, 0).sum(1) / np.maximum(n_in, 1) / 255.0
    ok = (visible >= 0.4) & (support >= 0.3)
    key = support * visible**0.5
    if blobs is not None and len(blobs):
        d2 = (blobs[None, :, 0] - cx) ** 2 + (blobs[None, :, 1] - cy) ** 2
        within = d2 <= r * r
        held = within.mean(1)
        ok &= held >= min_held  # below: a ring inside the dish (a close-up, rim out of frame)
        ok &= within.sum(1) >= min_near_held * (d2 <= (near * r) ** 2).sum(1)
        key = key * held**2
    if not ok.any():
        return None
    k = int(np.argmax(np.where(ok, key, -np.inf)))
    return DishRegion(u=float(cx[k, 0]) / s, v=float(cy[k, 0]) / s,
                      radius_px=0.98 * float(r[k, 0]) / s)
