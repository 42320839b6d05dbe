"""Colony counting: the colonies a segmentation found, with unsplit clusters counted by area.

The splitter (:mod:`.split`) separates most touching colonies; a clump it cannot cut stays one
instance. A counter that counted instances would undercount crowded plates, so an instance that
is not round (circularity below `min_circularity`) and larger than `cluster_factor` times the
median area of the plate's single colonies counts as area / median rounded half up, at least 1.
The single colonies are the round instances when there are at least `MIN_REFERENCE` of them and
they are at least `MIN_REFERENCE_SHARE` of the instances; else all instances (one or two round
specks, or one round colony among many clumps, are no reference): a plate of clumps only
therefore counts each clump from the median clump, the best there is without a reference.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from colonypick.services.vision.colony import ColonyProps


def read_plate(path: Path) -> np.ndarray:
    """A local plate photo as RGB uint8 (H, W, 3); a grayscale photo is repeated to 3 channels.

    The bus refuses grayscale frames (a camera sends colour); photos a lab counts or labels may
    be grayscale (the AutoCellSeg benchmark is), and the model reads them as gray RGB.

    Raises:
        ValueError: the file cannot be decoded (an `ImageError` saying why), or is not 8-bit.
    """
    from colonypick.services.common.images import decode_checked
    from colonypick.services.vision.preprocess import decode_image

    blob = Path(path).read_bytes()
    try:
        return decode_image(blob, max_pixels=None, max_bytes=None)
    except ValueError as exc:
        if getattr(exc, "cause", None) != "bad_channels":
            raise
        img = decode_checked(blob, None, None)
        if img.dtype != np.uint8 or (img.ndim == 3 and img.shape[2] != 2):
            raise
        gray = img if img.ndim == 2 else img[..., 0]
        return np.ascontiguousarray(np.repeat(gray[..., None], 3, axis=2))


MIN_REFERENCE = 3
"""Round colonies needed before their median area is the single-colony reference."""

MIN_REFERENCE_SHARE = 0.2
"""... and the share of the plate's instances they must be at least (one round colony in 20
clumps is no reference); with fewer, the median of all instances is."""


@dataclass
class PlateCount:
    """The count of one plate: total, how many instances, clusters and what they counted as."""

    total: int
    n_found: int
    n_clusters: int
    median_area_px: float | None
    per_colony: list[int] = field(default_factory=list)  # the count of each instance, in order

    def as_dict(self) -> dict[str, Any]:
        """The count as plain JSON types (without the per-instance list)."""
        return {"count": self.total, "found": self.n_found, "clusters": self.n_clusters,
                "cluster_colonies": sum(n for n in self.per_colony if n > 1) if
                self.n_clusters else 0,
                "median_area_px": self.median_area_px}


def count_colonies(colonies: Sequence[ColonyProps], min_circularity: float = 0.55,
                   cluster_factor: float = 1.5) -> PlateCount:
    """Count the colonies of one plate (see the module docstring for the cluster rule).

    colonies: the instances of a segmentation (`PostResult.colonies`). An instance counts as a
    cluster when its circularity is below `min_circularity` and its area is over `cluster_factor`
    times the median single-colony area; it then counts max(1, floor(area / median + 0.5)).

    Raises:
        ValueError: `cluster_factor` below 1 or `min_circularity` outside [0, 1].
    """
    if cluster_factor < 1:
        raise ValueError(f"cluster_factor must be >= 1, got {cluster_factor}")
    if not 0 <= min_circularity <= 1:
        raise ValueError(f"min_circularity must be in [0, 1], got {min_circularity}")
    if not colonies:
        return PlateCount(total=0, n_found=0, n_clusters=0, median_area_px=None)
    areas = np.array([c.area_px for c in colonies], np.float64)
    round_ = np.array([c.circularity >= min_circularity for c in colonies])
    enough = round_.sum() >= max(MIN_REFERENCE, math.ceil(MIN_REFERENCE_SHARE * len(colonies)))
    median = float(np.median(areas[round_] if enough else areas))
    per: list[int] = []
    n_clusters = 0
    for c in colonies:
        n = 1
        if c.circularity < min_circularity and median > 0 and c.area_px > cluster_factor * median:
            n = max(1, math.floor(c.area_px / median + 0.5))  # halves up, not to even
            n_clusters += n > 1
        per.append(n)
    return PlateCount(total=sum(per), n_found=len(colonies), n_clusters=n_clusters,
                      median_area_px=median, per_colony=per)


def count_overlay(overlay_rgb: np.ndarray, colonies: Sequence[ColonyProps], count: PlateCount
                  ) -> np.ndarray:
    """The segmentation overlay with each cluster's count written at it and the total top-left.

    overlay_rgb: (H, W, 3) uint8 (from :func:`.postprocess.overlay`); drawn on a copy.
    """
    out = overlay_rgb.copy()
    scale = max(1, round(max(out.shape[:2]) / 640))
    for c, n in zip(colonies, count.per_colony, strict=True):
        if n > 1:
            x, y, w, h = c.bbox
            cv2.rectangle(out, (x, y), (x + w, y + h), (255, 200, 0), scale)
            cv2.putText(out, str(n), (x, max(10 * scale, y - 2)), cv2.FONT_HERSHEY_SIMPLEX,
                        0.4 * scale, (255, 200, 0), scale, cv2.LINE_AA)
    text = f"{count.total} colonies"
    cv2.putText(out, text, (8 * scale, 22 * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.7 * scale,
                (0, 0, 0), 3 * scale, cv2.LINE_AA)
    cv2.putText(out, text, (8 * scale, 22 * scale), cv2.FONT_HERSHEY_SIMPLEX, 0.7 * scale,
                (255, 255, 255), scale, cv2.LINE_AA)
    return out
