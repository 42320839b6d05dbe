"""From a colony probability map to colonies with pick points: the post-processing stage.

:func:`postprocess` thresholds the map, splits touching colonies (:mod:`.split`), measures them
(:mod:`.measure`) and chooses and vets their pick points (:mod:`.picks`). Everything is in the
pixels of the original image (the `image` frame: origin top-left, u right, v down); pure
numpy/OpenCV, no model.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from colonypick.services.vision.colony import ColonyProps
from colonypick.services.vision.dish import DishRegion
from colonypick.services.vision.features import measure_features
from colonypick.services.vision.measure import measure_colonies
from colonypick.services.vision.picks import STRATEGIES, nearest_neighbours, reject_reason
from colonypick.services.vision.split import split_touching

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PostConfig:
    """Parameters of :func:`postprocess` (pixel units refer to the original image)."""

    threshold: float = 0.5
    strategy: str = "inscribed"  # see picks.STRATEGIES
    min_detect_area_px: float = 4.0  # below this a blob is noise, not a colony
    min_score: float = 0.0  # mean probability a blob needs to be a colony at all
    min_area_px: float = 12.0
    max_area_px: float | None = None
    min_circularity: float = 0.55
    isolation_px: float = 6.0
    # a colony the model is unsure of (its mean probability) is reported but not picked, so
    # marker writing and glare are found without being sampled (figures: MODEL_CARD.md)
    min_pick_score: float = 0.8
    split_min_radius_px: float = 1.0  # touching colonies are split only above this size
    # two cores are one colony when the mask between them stays this deep (of the shallower)
    split_ridge: float = 0.85
    # the model's own cores: a blob holding two or more separate patches this sure (of at least
    # split_core_min_area_px each) is cut midway between them; above 1: off. The best level
    # follows the model's calibration, so it is chosen with the weights (MODEL_CARD.md)
    split_core_prob: float = 0.97
    split_core_min_area_px: float = 4.0
    edge_margin_px: float = 2.0


@dataclass
class PostResult:
    """Output of :func:`postprocess`: instance labels (H, W) int32 and per-colony properties."""

    labels: np.ndarray
    colonies: list[ColonyProps] = field(default_factory=list)


def postprocess(prob: np.ndarray, image_rgb: np.ndarray, cfg: PostConfig,
                dish: DishRegion | None = None) -> PostResult:
    """Colony instances and their properties from a probability map.

    prob: (H, W) float32 in [0, 1], the same size as `image_rgb` (H, W, 3) uint8.
    dish: when given, mask pixels outside it are ignored, and colonies within
    `edge_margin_px` of its edge are flagged unpickable ("edge").
    Returns labels (H, W) int32 (0 background, 1..N colonies, numbered as in `colonies`).
    """
    if cfg.strategy not in STRATEGIES:
        raise ValueError(f"unknown pick strategy {cfg.strategy!r}")
    if image_rgb.shape != (*prob.shape[:2], 3) or prob.ndim != 2:
        raise ValueError(f"need an (H, W, 3) image for an (H, W) probability map, got "
                         f"{image_rgb.shape} and {prob.shape}")
    mask = (prob >= cfg.threshold).astype(np.uint8)
    if dish is not None:
        mask &= dish.mask(mask.shape)
    h, w = mask.shape
    full = np.zeros((h, w), np.int32)
    x, y, bw, bh = cv2.boundingRect(mask)
    if bw == 0:
        return PostResult(labels=full, colonies=[])
    # the work is done in the mask's bounding box, grown by a margin of background so that
    # distances to the edge come out as in the whole frame, its corner on even coordinates so
    # that OpenCV's 2x2-block labelling numbers the blobs as in the whole frame
    x0, y0 = max(0, x - 2) & ~1, max(0, y - 2) & ~1
    win = (slice(y0, min(h, y + bh + 2)), slice(x0, min(w, x + bw + 2)))
    labels, colonies = _colonies(np.ascontiguousarray(prob[win]),
                                 np.ascontiguousarray(image_rgb[win]), mask[win].copy(), cfg,
                                 (x0, y0))
    full[win] = labels
    nearest_neighbours(full, colonies, cfg.isolation_px)
    measure_features(colonies, dish, math.ceil(max(cfg.isolation_px, 1.0) * 2) + 1)
    for c in colonies:
        c.reject_reason = reject_reason(
            c, (h, w), dish, min_area_px=cfg.min_area_px, max_area_px=cfg.max_area_px,
            min_circularity=cfg.min_circularity, isolation_px=cfg.isolation_px,
            min_pick_score=cfg.min_pick_score, edge_margin_px=cfg.edge_margin_px)
        c.pickable = c.reject_reason is None
    return PostResult(labels=full, colonies=colonies)


def _colonies(prob: np.ndarray, image_rgb: np.ndarray, mask: np.ndarray, cfg: PostConfig,
              origin: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, list[ColonyProps]]:
    """Labels (H, W) int32 and the measured colonies of a thresholded `mask` (H, W) uint8.

    The arrays are a window of the frame whose corner is `origin` (u, v): the colonies'
    positions (centroid, pick, bbox) are given in the frame's pixels, the labels in the window.
    """
    blobs = split_touching(mask, cfg.split_min_radius_px, cfg.min_detect_area_px,
                            cfg.split_ridge, prob, cfg.split_core_prob,
                            cfg.split_core_min_area_px)
    return measure_colonies(blobs, prob, image_rgb, origin, cfg.min_detect_area_px,
                            cfg.min_score, cfg.strategy)


def overlay(image_rgb: np.ndarray, result: PostResult, dish: DishRegion | None = None
            ) -> np.ndarray:
    """The paper's figure: mask tinted over the image, green circles at pickable pick points.

    Unpickable colonies get a small red cross at their pick point; the dish edge is drawn in
    blue. Returns an RGB uint8 image (H, W, 3).
    """
    out = image_rgb.copy()
    m = result.labels > 0
    tint = np.array([255, 0, 255], np.float32)
    out[m] = (0.55 * out[m] + 0.45 * tint).astype(np.uint8)
    scale = max(1, round(max(out.shape[:2]) / 640))
    if dish is not None:
        cv2.circle(out, (round(dish.u), round(dish.v)), round(dish.radius_px), (0, 128, 255),
                   scale)
    for c in result.colonies:
        p = (round(c.pick[0]), round(c.pick[1]))
        if c.pickable:
            r = max(3, round(c.inscribed_radius_px))
            cv2.circle(out, p, r, (0, 255, 0), scale)
        else:
            cv2.drawMarker(out, p, (255, 0, 0), cv2.MARKER_CROSS, 4 + 2 * scale, 1)
    return out
