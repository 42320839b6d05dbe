"""Pick scoring in the simulated world (the paper's Experiment 3, measured automatically).

A pick is scored by the distance from the syringe tip, placed by FK of the joints the firmware
actually reached, to the nearest point of the target colony's footprint on the agar: 0 when the tip
lands inside the colony, the planar distance to its outline otherwise. Distances are in metres in
the `base` frame; the footprint lies in the plate plane, so the distance is measured in (x, y) and
the height error is reported beside it.

This module imports no service: the caller gives it the tip point (from `ik/fk`) and the colony
footprints (from the scene).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Footprint:
    """The footprint of one colony on the agar in the `base` frame.

    Attributes:
        colony_id: the scene's id of the colony.
        center: (x, y) of its centre [m].
        z: height of the agar surface under it [m].
        radius_m: radius [m], used when `outline` is None (a disc).
        outline: optional closed polygon (N, 2) of (x, y) [m] for irregular colonies.
    """

    colony_id: int
    center: tuple[float, float]
    z: float
    radius_m: float
    outline: np.ndarray | None = None


@dataclass(frozen=True)
class PickScore:
    """The score of one pick.

    Attributes:
        colony_id: the colony scored against.
        error_m: planar distance from the tip to the colony footprint, 0 inside [m].
        inside: the tip landed inside the footprint.
        center_distance_m: planar distance from the tip to the colony centre [m].
        dz_m: tip height minus agar height [m] (negative: below the surface).
    """

    colony_id: int
    error_m: float
    inside: bool
    center_distance_m: float
    dz_m: float


def _point_in_polygon(p: np.ndarray, poly: np.ndarray) -> bool:
    """Even-odd rule; `poly` is (N, 2), not repeating its first vertex."""
    x, y = float(p[0]), float(p[1])
    inside = False
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if (y1 > y) != (y2 > y):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if x < xc:
                inside = not inside
    return inside


def _distance_to_polygon(p: np.ndarray, poly: np.ndarray) -> float:
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(
        np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30), 0, 1
    )
    closest = a + t[:, None] * ab
    return float(np.min(np.linalg.norm(closest - p, axis=1)))


def distance_to_footprint(tip_xy: Sequence[float], fp: Footprint) -> float:
    """Planar distance [m] from `tip_xy` (x, y) to the footprint `fp`; 0 inside it."""
    p = np.asarray(tip_xy[:2], dtype=float)
    if fp.outline is not None and len(fp.outline) >= 3:
        poly = np.asarray(fp.outline, dtype=float)
        if _point_in_polygon(p, poly):
            return 0.0
        return _distance_to_polygon(p, poly)
    d = float(np.linalg.norm(p - np.asarray(fp.center, dtype=float)))
    return max(0.0, d - fp.radius_m)


def score_pick(tip: Sequence[float], target: Footprint) -> PickScore:
    """Score a tip point (x, y, z) [m, base] against its target colony."""
    err = distance_to_footprint(tip, target)
    cd = math.hypot(tip[0] - target.center[0], tip[1] - target.center[1])
    return PickScore(
        colony_id=target.colony_id,
        error_m=err,
        inside=err == 0.0,
        center_distance_m=cd,
        dz_m=float(tip[2]) - target.z,
    )


def match_colony(point: Sequence[float], footprints: Iterable[Footprint]) -> Footprint | None:
    """The colony a planned target point (x, y[, z]) [m] aims at: the one nearest to it."""
    best: Footprint | None = None
    best_d = math.inf
    for fp in footprints:
        d = distance_to_footprint(point, fp)
        # Between colonies that both contain the point, prefer the one whose centre is closer.
        key = d - 1e-9 / (1.0 + math.hypot(point[0] - fp.center[0], point[1] - fp.center[1]))
        if key < best_d:
            best, best_d = fp, key
    return best


def summarize(scores: Sequence[PickScore]) -> dict[str, Any]:
    """inside_rate, mean and max error [mm] of a list of scores (None figures when empty)."""
    if not scores:
        return {"n": 0, "inside_rate": None, "pick_error_mm_mean": None, "pick_error_mm_max": None}
    errs = np.asarray([s.error_m for s in scores]) * 1000.0
    return {
        "n": len(scores),
        "inside_rate": float(np.mean([s.inside for s in scores])),
        "pick_error_mm_mean": float(errs.mean()),
        "pick_error_mm_max": float(errs.max()),
    }
