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


# truth: the tip the world really reached (docs/architecture.md, The imperfect rig) --------------
@dataclass(frozen=True)
class TruthTip:
    """Where one pick's needle really went, from the truth rows (or the fallback belief).

    Attributes:
        tip: the tip at the pick's last aspirate (x, y, z) [m, base].
        aspirates: aspirate strokes seen in the pick's time window (more than 1: retries).
        from_truth: True from a truth row through the true URDF, False from the journal's FK of
            the reached joints (no truth file: the ideal rig, or an older run).
    """

    tip: tuple[float, float, float]
    aspirates: int
    from_truth: bool


def truth_tips(
    picks: Sequence[Any], rows: Sequence[Any], tip_of: Any | None
) -> dict[int, TruthTip]:
    """The true tip of every pick (colony id -> `TruthTip`).

    `picks` are the journal's `PickRecord`s of one run, `rows` the run's `TruthRow`s (may be
    empty), `tip_of` turns a row's true joints into the true tip (x, y, z) [m], e.g.
    `rig.Kinematics(rig.true_urdf(urdf, rig)).point`. A row belongs to a pick when its wall time
    lies in the pick's `started_s .. finished_s` (an unfinished pick: until the next pick starts);
    several aspirates in one pick are retries, the last one is where the sample came from. A pick
    with no aspirate row falls back to its `reached_point` (FK of the reached joints), and a pick
    with neither is left out.
    """
    asp = sorted((r for r in rows if r.event == "aspirate"), key=lambda r: r.wall)
    starts = sorted(p.started_s for p in picks if p.started_s is not None)
    out: dict[int, TruthTip] = {}
    for p in picks:
        mine = []
        if p.started_s is not None and tip_of is not None:
            end = p.finished_s
            if end is None:
                later = [s for s in starts if s > p.started_s]
                end = later[0] if later else math.inf
            mine = [r for r in asp if p.started_s <= r.wall <= end]
        if mine and tip_of is not None:
            t = tip_of(mine[-1].true)
            out[p.colony_id] = TruthTip((float(t[0]), float(t[1]), float(t[2])), len(mine), True)
        elif p.reached_point is not None:
            rp = p.reached_point
            out[p.colony_id] = TruthTip((float(rp[0]), float(rp[1]), float(rp[2])), 0, False)
    return out


@dataclass(frozen=True)
class TruthScore:
    """One pick judged against the true scene.

    Attributes:
        colony_id: the run's colony id (the journal's).
        aimed: the true-scene colony the planned target is nearest to (None: no colony).
        landed: the true-scene colony whose outline holds the tip (None: on bare agar).
        outcome: `inside` (in the aimed colony, which is isolated), `mixed` (in a colony that
            touches or merges with another: a mixed sample, never `inside`), `wrong` (inside
            another isolated colony), `outside` (on bare agar).
        error_m: planar distance from the tip to the aimed colony, 0 inside [m].
        target_error_m: planar distance from the tip to the planned pick point [m].
        from_truth: the tip came from a truth row (see `TruthTip`).
        tip: the tip (x, y, z) [m, base].
    """

    colony_id: int
    aimed: int | None
    landed: int | None
    outcome: str
    error_m: float
    target_error_m: float | None
    from_truth: bool
    tip: tuple[float, float, float] = (math.nan, math.nan, math.nan)


def score_truth(
    picks: Sequence[Any], tips: dict[int, TruthTip], footprints: Sequence[Footprint],
    gaps_m: dict[int, float],
) -> list[TruthScore]:
    """Judge every pick that has a tip against the TRUE scene's footprints and gaps."""
    fps = list(footprints)
    touching = {i for i, g in gaps_m.items() if g <= 0}
    out: list[TruthScore] = []
    for p in picks:
        t = tips.get(p.colony_id)
        if t is None:
            continue
        ref = p.target if p.target is not None else t.tip
        aim = match_colony(ref, fps)
        land = next((f for f in fps if distance_to_footprint(t.tip, f) == 0.0), None)
        # Of two outlines that both hold the tip, the aimed one names where it landed.
        if aim is not None and distance_to_footprint(t.tip, aim) == 0.0:
            land = aim
        if land is None:
            outcome = "outside"
        elif land.colony_id in touching:
            outcome = "mixed"
        elif aim is not None and land.colony_id == aim.colony_id:
            outcome = "inside"
        else:
            outcome = "wrong"
        err = distance_to_footprint(t.tip, aim) if aim is not None else math.inf
        terr = (
            None if p.target is None
            else math.hypot(t.tip[0] - p.target[0], t.tip[1] - p.target[1])
        )  # fmt: skip
        out.append(TruthScore(
            p.colony_id, None if aim is None else aim.colony_id,
            None if land is None else land.colony_id, outcome, err, terr, t.from_truth, t.tip,
        ))  # fmt: skip
    return out


def isolated_missed(scores: Sequence[TruthScore], isolated: Iterable[int]) -> list[int]:
    """Ids of the true scene's isolated colonies that no pick landed in (sorted)."""
    hit = {s.landed for s in scores if s.landed is not None}
    return sorted(i for i in isolated if i not in hit)
