"""The planner: only pickable colonies, short travel."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from colonypick.services.orchestrator.planner import (
    Candidate,
    order_targets,
    path_length,
    plan_picks,
)


def test_it_plans_only_pickable_colonies_with_a_target() -> None:
    cands = [
        Candidate(1, (0.20, 0.00, 0.01)),
        Candidate(2, (0.21, 0.00, 0.01), pickable=False, reason="isolation"),
        Candidate(3, None, reason="pixel outside the agar"),
        Candidate(4, (0.22, 0.01, 0.01)),
    ]
    plan = plan_picks(cands, start=(0.2, 0.0))
    assert sorted(plan.order) == [1, 4]
    assert plan.excluded == {2: "isolation", 3: "pixel outside the agar"}


def test_max_colonies_keeps_the_nearest() -> None:
    cands = [Candidate(i, (0.2 + 0.01 * i, 0.0, 0.0)) for i in range(5)]
    plan = plan_picks(cands, start=(0.2, 0.0), max_colonies=2)
    assert sorted(plan.order) == [0, 1]
    assert set(plan.excluded) == {2, 3, 4}


def test_order_without_slots_is_close_to_the_optimum() -> None:
    rng = np.random.default_rng(0)
    pts = [tuple(p) for p in rng.uniform(-0.04, 0.04, size=(7, 2))]
    start = (0.0, 0.1)
    order = order_targets(start, pts)
    assert sorted(order) == list(range(7))
    got = path_length(start, [pts[i] for i in order])
    best = min(path_length(start, [pts[i] for i in p]) for p in itertools.permutations(range(7)))
    assert got <= best * 1.10
    naive = path_length(start, pts)
    assert got < naive


def test_order_with_slots_is_the_optimum_of_the_round_trips() -> None:
    rng = np.random.default_rng(1)
    pts = [tuple(p) for p in rng.uniform(-0.04, 0.04, size=(6, 2))]
    slots = [(0.1, -0.05 + 0.01 * k) for k in range(6)]
    start = (0.0, 0.0)
    order = order_targets(start, pts, slots)
    got = path_length(start, [pts[i] for i in order], slots)
    best = min(
        path_length(start, [pts[i] for i in p], slots) for p in itertools.permutations(range(6))
    )
    assert got == pytest.approx(best)


def test_too_few_slots_leaves_colonies_out_as_destination_full() -> None:
    cands = [Candidate(i, (0.01 * i, 0.0, 0.0)) for i in range(4)]
    plan = plan_picks(cands, start=(0.0, 0.0), slots=[(0.1, 0.0), (0.1, 0.01)])
    assert len(plan.order) == 2
    assert set(plan.excluded.values()) == {"destination full"}
