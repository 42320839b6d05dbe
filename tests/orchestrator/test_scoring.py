"""Pick scoring: distance from the tip to the nearest point of the colony, 0 inside."""

from __future__ import annotations

import numpy as np
import pytest

from colonypick.sim.scoring import Footprint, match_colony, score_pick, summarize


def test_a_tip_inside_a_disc_scores_zero_and_outside_its_gap() -> None:
    fp = Footprint(colony_id=1, center=(0.2, 0.0), z=0.01, radius_m=0.001)
    inside = score_pick((0.2005, 0.0, 0.0095), fp)
    assert inside.inside and inside.error_m == 0.0
    assert inside.center_distance_m == pytest.approx(0.0005)
    assert inside.dz_m == pytest.approx(-0.0005)
    outside = score_pick((0.2, 0.003, 0.01), fp)
    assert not outside.inside
    assert outside.error_m == pytest.approx(0.002)


def test_an_irregular_outline_is_scored_by_its_polygon() -> None:
    # An L-shaped colony: the centre of its bounding box is outside it.
    poly = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], dtype=float) * 1e-3
    fp = Footprint(colony_id=7, center=(1e-3, 1e-3), z=0.0, radius_m=1e-3, outline=poly)
    assert score_pick((0.5e-3, 1.5e-3, 0.0), fp).inside
    notch = score_pick((1.5e-3, 1.5e-3, 0.0), fp)
    assert not notch.inside and notch.error_m == pytest.approx(0.5e-3)


def test_match_colony_picks_the_nearest_footprint() -> None:
    a = Footprint(1, (0.0, 0.0), 0.0, 0.001)
    b = Footprint(2, (0.01, 0.0), 0.0, 0.002)
    assert match_colony((0.0085, 0.0), [a, b]) is b
    assert match_colony((0.0015, 0.0), [a, b]) is a


def test_summary_figures_in_mm() -> None:
    fp = Footprint(1, (0.0, 0.0), 0.0, 0.001)
    s = summarize([score_pick((0.0, 0.0, 0.0), fp), score_pick((0.003, 0.0, 0.0), fp)])
    assert s["inside_rate"] == 0.5
    assert s["pick_error_mm_mean"] == pytest.approx(1.0)
    assert s["pick_error_mm_max"] == pytest.approx(2.0)
    assert summarize([])["inside_rate"] is None
