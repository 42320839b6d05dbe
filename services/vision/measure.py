"""Measurements of colony instances: area, centroid, box, colour, score, depth, circularity.

Pixels of the original image. Pure numpy/OpenCV.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from colonypick.services.vision.colony import ColonyProps
from colonypick.services.vision.picks import pick_points, pixel_order
from colonypick.services.vision.split import Blobs


def contact_free_depth(labels: np.ndarray, blobs: Blobs) -> np.ndarray:
    """Distance [px] (H, W) float32 from each colony pixel to the edge of its own colony, + 1.

    Pixels where a colony touches another colony count as edge, as the background does.
    `blobs` is the split that made `labels` (pieces dropped since are allowed): only the blobs cut
    into several colonies are measured here, elsewhere a colony's nearest edge pixel is
    background, whose distance the mask's distance transform already holds.
    """
    depth = np.where(labels > 0, blobs.dist + np.float32(1), np.float32(0)).astype(np.float32)
    h, w = labels.shape
    for i, (x, y, bw, bh) in blobs.split:
        x0, y0, x1, y1 = max(0, x - 1), max(0, y - 1), min(w, x + bw + 1), min(h, y + bh + 1)
        own = blobs.comp[y0:y1, x0:x1] == i
        sub = _contact_depth_full(np.where(own, labels[y0:y1, x0:x1], 0))
        win = depth[y0:y1, x0:x1]
        win[own] = sub[own]
    return depth


def _contact_depth_full(labels: np.ndarray) -> np.ndarray:
    """:func:`contact_free_depth` measured on every pixel of `labels` (H, W) int32."""
    lf = labels.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    big = np.float32(labels.max() + 1)
    lmax = cv2.dilate(lf, k)
    lmin = cv2.erode(np.where(labels > 0, lf, big), k)
    inner = (labels > 0) & (lmax <= lf) & (lmin >= lf)
    return cv2.distanceTransform(inner.astype(np.uint8), cv2.DIST_L2, 5) + inner


def circularity(blob: np.ndarray) -> float:
    """4*pi*area/perimeter^2 of a binary blob (H, W) uint8, 1 for a disc, clipped to [0, 1].

    The perimeter is that of the outer contour smoothed by a 5-point moving average (a raw pixel
    staircase overestimates it by ~10 %), plus pi for the half pixel all round.
    """
    cnts, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return circularity_of(float(blob.sum()), float(perimeters([c[:, 0, :] for c in cnts]).sum()))


def circularity_of(area: float, perimeter: float) -> float:
    """4*pi*area/perimeter^2 clipped to [0, 1], perimeter + pi (as :func:`circularity` says)."""
    return float(min(1.0, 4 * math.pi * area / max(perimeter + math.pi, 1e-6) ** 2))


def perimeters(contours: list[np.ndarray], origins: np.ndarray | None = None) -> np.ndarray:
    """Lengths (K,) of closed contours, each (L, 2) points, smoothed as :func:`circularity` says.

    A contour of 5 points or more is smoothed by a cyclic 5-point moving average; all K in one
    vectorised pass, in float32 steps summed in float64 from the closing step on, as
    ``cv2.arcLength`` measures. `origins` (K, 2): each contour's points are taken relative to
    its origin first (float32 steps depend on where the points lie).
    """
    if not contours:
        return np.zeros(0)
    lengths = np.array([len(c) for c in contours])
    pts = np.concatenate(contours).astype(np.float64)
    which = np.repeat(np.arange(len(contours)), lengths)
    if origins is not None:
        pts -= origins[which]
    base = np.repeat(np.cumsum(lengths) - lengths, lengths)
    size = lengths[which]
    j = np.arange(len(pts)) - base
    smooth = pts.copy()
    long = size >= 5
    if long.any():
        acc = np.zeros_like(pts)
        for t in (-2, -1, 0, 1, 2):
            acc += pts[base + (j + t) % size]
        smooth[long] = acc[long] / 5
    p32 = smooth.astype(np.float32)
    step = p32 - p32[base + (j - 1) % size]  # from the previous point, the last one for the first
    seg = np.sqrt(step[:, 0] * step[:, 0] + step[:, 1] * step[:, 1])
    return np.bincount(which, weights=seg, minlength=len(contours))


def label_perimeters(labels: np.ndarray, blobs: Blobs, present: np.ndarray, x0: np.ndarray,
                      y0: np.ndarray, x1: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """Smoothed outer perimeter (K,) of each label in `present` (bboxes x0:x1, y0:y1).

    A colony that is a blob of its own has one outer contour in the whole frame's mask (the
    frame's top-level contours, as blobs are never 8-adjacent); the colonies cut from one blob
    are traced one by one in their boxes. Each contour is taken relative to its colony's box, as
    :func:`circularity` of the box would.
    """
    pos = np.full(len(blobs.cut), -1, np.int64)
    pos[present] = np.arange(len(present))
    contours: list[np.ndarray] = []
    owner: list[int] = []
    cnts, hier = cv2.findContours((labels > 0).astype(np.uint8), cv2.RETR_CCOMP,
                                  cv2.CHAIN_APPROX_NONE)
    if cnts:
        firsts = np.array([c[0, 0] for c in cnts])
        of = labels[firsts[:, 1], firsts[:, 0]]
        take = (hier[0][:, 3] == -1) & ~blobs.cut[of]  # not a hole's edge, not a cut piece
        for j in np.flatnonzero(take).tolist():
            contours.append(cnts[j][:, 0, :])
            owner.append(int(pos[of[j]]))
    for i in np.flatnonzero(blobs.cut[present]):
        k = int(i)
        blob = (labels[y0[k]:y1[k], x0[k]:x1[k]] == present[k]).astype(np.uint8)
        cs, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE,
                                 offset=(int(x0[k]), int(y0[k])))
        contours += [c[:, 0, :] for c in cs]
        owner += [k] * len(cs)
    own = np.array(owner, np.int64)
    origin = np.stack([x0, y0], 1)[own] if len(own) else np.zeros((0, 2))
    per = perimeters(contours, origin)
    return np.bincount(own, weights=per, minlength=len(present))


def measure_colonies(blobs: Blobs, prob: np.ndarray, image_rgb: np.ndarray,
                     origin: tuple[int, int], min_detect_area_px: float, min_score: float,
                     strategy: str) -> tuple[np.ndarray, list[ColonyProps]]:
    """Labels (H, W) int32 and the measured colonies of the split `blobs` of a window.

    Pieces smaller than `min_detect_area_px`, or whose mean probability in `prob` is under
    `min_score`, are dropped and the rest renumbered. Each colony gets its area, centroid, box,
    circularity, mean colour, score and its pick point by `strategy` (see
    :func:`~colonypick.services.vision.picks.pixel_order`). The arrays are a window of the
    frame whose corner is `origin` (u, v): positions are in the frame's pixels, the labels in
    the window.
    """
    labels = blobs.labels
    n = int(labels.max())
    if n == 0:
        return labels, []
    blobs.cut = blobs.cut[:n + 1]  # a last core that won no pixel left no label
    h, w = labels.shape
    ou, ov = origin
    # statistics over the foreground pixels only (a few % of the frame)
    fg = np.flatnonzero(labels.ravel())
    lab = labels.ravel()[fg]
    area = np.bincount(lab, minlength=n + 1).astype(np.float64)
    keep = area >= min_detect_area_px
    if min_score > 0:  # blobs the model is unsure of as a whole are not colonies
        mean_p = np.bincount(lab, weights=prob.ravel()[fg], minlength=n + 1) / np.maximum(
            area, 1.0)
        keep &= mean_p >= min_score
    keep[0] = False
    if not keep[1:].all():  # split pieces under the floors: drop, renumber
        remap = np.zeros(n + 1, np.int32)
        remap[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
        labels = remap[labels]
        n = int(keep.sum())
        if n == 0:
            return labels, []
        lab = remap[lab]
        fg, lab = fg[lab > 0], lab[lab > 0]
        blobs.cut = np.r_[False, blobs.cut[keep]]
        area = np.bincount(lab, minlength=n + 1).astype(np.float64)
    ys, xs = np.divmod(fg, w)
    us, vs = xs + ou, ys + ov  # in the frame
    safe = np.maximum(area, 1.0)
    cx = np.bincount(lab, weights=us, minlength=n + 1) / safe
    cy = np.bincount(lab, weights=vs, minlength=n + 1) / safe
    px_rgb = image_rgb.reshape(-1, 3)[fg].astype(np.float64)
    rgb = [np.bincount(lab, weights=px_rgb[:, j], minlength=n + 1) / safe for j in range(3)]
    score = np.bincount(lab, weights=prob.ravel()[fg], minlength=n + 1) / safe
    depth_map = contact_free_depth(labels, blobs)
    order = pixel_order(strategy, lab, depth_map.ravel()[fg])
    starts = np.r_[0, np.flatnonzero(np.diff(lab[order])) + 1]
    present = lab[order[starts]]  # labels with pixels, ascending
    x0 = np.minimum.reduceat(xs[order], starts)
    x1 = np.maximum.reduceat(xs[order], starts) + 1
    y0 = np.minimum.reduceat(ys[order], starts)
    y1 = np.maximum.reduceat(ys[order], starts) + 1
    picks = pick_points(strategy, order, starts, us, vs, cx[present], cy[present])
    perim = label_perimeters(labels, blobs, present, x0, y0, x1, y1)
    colonies: list[ColonyProps] = []
    for k, i in enumerate(present.tolist()):
        px, py = float(picks[k, 0]), float(picks[k, 1])
        iy = min(max(round(py) - ov, 0), h - 1)
        ix = min(max(round(px) - ou, 0), w - 1)
        depth = float(depth_map[iy, ix]) if labels[iy, ix] == i else 0.0
        colonies.append(ColonyProps(
            id=int(i),
            centroid=(float(cx[i]), float(cy[i])),
            pick=(px, py),
            area_px=float(area[i]),
            bbox=(int(x0[k]) + ou, int(y0[k]) + ov, int(x1[k] - x0[k]), int(y1[k] - y0[k])),
            circularity=circularity_of(float(area[i]), float(perim[k])),
            mean_rgb=(float(rgb[0][i]), float(rgb[1][i]), float(rgb[2][i])),
            score=float(score[i]),
            inscribed_radius_px=depth,
        ))
    return labels, colonies
