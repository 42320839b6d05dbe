"""Which colonies to pick and in which order.

Only pickable colonies with a target on the agar are planned. The order keeps the tip's travel
short. Each pick is a round trip colony -> destination slot, and slots are filled in a fixed
order, so with known slot positions the k-th pick's cost is the hop from slot k-1 (or the start)
to the colony plus the hop from the colony to slot k: an assignment problem solved exactly with
`scipy.optimize.linear_sum_assignment`. Without slot positions, nearest neighbour from the start
then 2-opt improvement of the open path. Distances are in the plate plane (x, y) [m].
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Candidate:
    """A colony the planner may pick: its id, its target (x, y, z) in base [m], pickable flag."""

    colony_id: int
    target: tuple[float, float, float] | None
    pickable: bool = True
    reason: str | None = None


@dataclass(frozen=True)
class Plan:
    """The travel order (colony ids) and the colonies left out with their reasons."""

    order: list[int]
    excluded: dict[int, str]
    travel_m: float


def _xy(points: Sequence[Sequence[float]]) -> np.ndarray:
    return np.asarray([[p[0], p[1]] for p in points], dtype=float).reshape(-1, 2)


def path_length(
    start: Sequence[float],
    targets: Sequence[Sequence[float]],
    slots: Sequence[Sequence[float]] | None = None,
) -> float:
    """Planar travel [m] from `start` through `targets` in order, via `slots[k]` after target k."""
    pos = np.asarray(start[:2], dtype=float)
    total = 0.0
    for k, t in enumerate(_xy(targets)):
        total += float(np.linalg.norm(t - pos))
        pos = t
        if slots is not None:
            s = np.asarray(slots[k][:2], dtype=float)
            total += float(np.linalg.norm(s - pos))
            pos = s
    return total


def _nearest_neighbour(start: np.ndarray, pts: np.ndarray) -> list[int]:
    left = list(range(len(pts)))
    order: list[int] = []
    pos = start
    while left:
        d = np.linalg.norm(pts[left] - pos, axis=1)
        i = left.pop(int(np.argmin(d)))
        order.append(i)
        pos = pts[i]
    return order


def _two_opt(start: np.ndarray, pts: np.ndarray, order: list[int]) -> list[int]:
    """Improve an open path that begins at `start` by reversing segments while it gets shorter."""
    path = [start, *[pts[i] for i in order]]
    idx = [-1, *order]
    n = len(path)
    improved = True
    while improved:
        improved = False
        for i in range(1, n - 1):
            for j in range(i + 1, n):
                a, b = path[i - 1], path[i]
                c = path[j]
                d = path[j + 1] if j + 1 < n else None
                old = np.linalg.norm(a - b) + (np.linalg.norm(c - d) if d is not None else 0.0)
                new = np.linalg.norm(a - c) + (np.linalg.norm(b - d) if d is not None else 0.0)
                if new < old - 1e-12:
                    path[i : j + 1] = path[i : j + 1][::-1]
                    idx[i : j + 1] = idx[i : j + 1][::-1]
                    improved = True
    return idx[1:]


def order_targets(
    start: Sequence[float],
    targets: Sequence[Sequence[float]],
    slots: Sequence[Sequence[float]] | None = None,
) -> list[int]:
    """Indices of `targets` in a short travel order from `start`.

    Args:
        start: where the tip starts, (x, y[, z]) [m].
        targets: N target points (x, y[, z]) [m].
        slots: optional destination slot positions in fill order (at least N); the tip visits
            slot k right after the k-th target.

    Returns:
        A permutation of range(N).
    """
    n = len(targets)
    if n == 0:
        return []
    pts = _xy(targets)
    s0 = np.asarray(start[:2], dtype=float)
    if slots is not None:
        if len(slots) < n:
            raise ValueError(f"{n} targets but only {len(slots)} slots")
        from scipy.optimize import linear_sum_assignment

        sl = _xy(slots[:n])
        prev = np.vstack([s0[None, :], sl[:-1]])  # where the tip comes from before pick k
        # cost[i, k]: colony i picked k-th
        cost = np.linalg.norm(pts[:, None, :] - prev[None, :, :], axis=2) + np.linalg.norm(
            pts[:, None, :] - sl[None, :, :], axis=2
        )
        rows, cols = linear_sum_assignment(cost)
        order = [0] * n
        for i, k in zip(rows, cols, strict=True):
            order[int(k)] = int(i)
        return order
    return _two_opt(s0, pts, _nearest_neighbour(s0, pts))


def plan_picks(
    candidates: Sequence[Candidate],
    start: Sequence[float],
    slots: Sequence[Sequence[float]] | None = None,
    max_colonies: int | None = None,
) -> Plan:
    """Choose the pickable candidates and order them for short travel.

    Colonies that are not pickable, have no target, or exceed `max_colonies` / the number of
    `slots` are left out with a reason (kept in `Plan.excluded`).
    """
    excluded: dict[int, str] = {}
    chosen: list[Candidate] = []
    for c in candidates:
        if not c.pickable:
            excluded[c.colony_id] = c.reason or "not pickable"
        elif c.target is None:
            excluded[c.colony_id] = c.reason or "no target on the agar"
        else:
            chosen.append(c)
    limit = len(chosen)
    if max_colonies is not None:
        limit = min(limit, max_colonies)
    if slots is not None:
        limit = min(limit, len(slots))
    if limit < len(chosen):
        # Keep the ones nearest the start when we cannot take all of them.
        s0 = np.asarray(start[:2], dtype=float)
        dist = [float(np.linalg.norm(np.asarray(c.target[:2]) - s0)) for c in chosen]  # type: ignore[index]
        keep = sorted(range(len(chosen)), key=lambda i: dist[i])[:limit]
        for i in sorted(set(range(len(chosen))) - set(keep)):
            excluded[chosen[i].colony_id] = (
                "destination full" if slots is not None and limit == len(slots) else "over max"
            )
        chosen = [chosen[i] for i in sorted(keep)]
    targets = [c.target for c in chosen]
    idx = order_targets(start, targets, slots)  # type: ignore[arg-type]
    order = [chosen[i].colony_id for i in idx]
    travel = path_length(start, [targets[i] for i in idx], slots)  # type: ignore[misc]
    logger.debug("planned %d picks, %d excluded, travel %.3f m", len(order), len(excluded), travel)
    return Plan(order=order, excluded=excluded, travel_m=travel)
