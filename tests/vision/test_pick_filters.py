"""Both sides of every pick filter of `reject_reason` (`services/vision/picks.py`), one by one.

tests/vision/test_rim_filter.py runs drawn plates through the whole post-processing for the dish
rim; here each threshold is met exactly (pickable) and missed (refused), the frame's four edges
are touched and cleared by one pixel, and a colony elongated along the rim is judged by its
pixels' extent, not by its area's equivalent disc. Mutation testing (`make mutants`) found these
bounds moved by one without a test failing.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import pytest

from colonypick.services.vision.colony import ColonyProps
from colonypick.services.vision.dish import DishRegion
from colonypick.services.vision.picks import reject_reason

H, W = 480, 640
LIMITS: dict[str, Any] = {"min_area_px": 50.0, "max_area_px": 1000.0, "min_circularity": 0.6,
                          "isolation_px": 10.0, "min_pick_score": 0.5, "edge_margin_px": 5.0}
BASE = ColonyProps(id=1, centroid=(100.0, 100.0), pick=(100.0, 100.0), area_px=300.0,
                   bbox=(90, 90, 20, 20), circularity=0.9, mean_rgb=(200.0, 200.0, 200.0),
                   score=0.9, inscribed_radius_px=9.0, nearest_neighbour_px=40.0)


def _reason(c: ColonyProps, dish: DishRegion | None = None) -> str | None:
    return reject_reason(c, (H, W), dish, **LIMITS)


@pytest.mark.parametrize(("field", "at", "past", "reason"), [
    ("area_px", 50.0, 49.9, "area_small"),
    ("area_px", 1000.0, 1000.1, "area_large"),
    ("circularity", 0.6, 0.599, "circularity"),
    ("nearest_neighbour_px", 10.0, 9.9, "isolation"),
    ("score", 0.5, 0.499, "low_score"),
])
def test_each_threshold_met_is_pickable_and_missed_is_refused(
    field: str, at: float, past: float, reason: str
) -> None:
    assert _reason(BASE) is None
    assert _reason(replace(BASE, **{field: at})) is None
    assert _reason(replace(BASE, **{field: past})) == reason


def test_no_neighbour_and_no_area_cap_are_no_reason() -> None:
    assert _reason(replace(BASE, nearest_neighbour_px=None)) is None
    big = replace(BASE, area_px=5000.0)
    assert reject_reason(big, (H, W), None, **{**LIMITS, "max_area_px": None}) is None


@pytest.mark.parametrize(("touching", "clear"), [
    ((0, 200, 20, 20), (1, 200, 20, 20)),  # left
    ((300, 0, 20, 20), (300, 1, 20, 20)),  # top
    ((W - 20, 200, 20, 20), (W - 21, 200, 20, 20)),  # right
    ((300, H - 20, 20, 20), (300, H - 21, 20, 20)),  # bottom
])
def test_a_colony_touching_a_frame_edge_is_refused_one_pixel_in_is_not(
    touching: tuple[int, int, int, int], clear: tuple[int, int, int, int]
) -> None:
    assert _reason(replace(BASE, bbox=touching)) == "edge"
    assert _reason(replace(BASE, bbox=clear)) is None


def test_a_colony_elongated_along_the_rim_is_judged_by_its_extent() -> None:
    dish = DishRegion(u=320.0, v=240.0, radius_px=200.0)
    # 6 px across (radially), 40 px along the rim, its outer edge 193 px from the centre: inside
    # the 195 px margin, though a disc of its area centred on it would reach 197.7 px
    area = math.pi * 20 * 3
    c = replace(BASE, centroid=(320.0 + 190, 240.0), area_px=area, bbox=(320 + 187, 220, 6, 40),
                circularity=0.7)
    assert math.hypot(193, 20) < 195 < 190 + math.sqrt(area / math.pi)
    assert _reason(c, dish) is None
    # the same 3 px further out: its corners cross the margin
    out = replace(c, centroid=(320.0 + 193, 240.0), bbox=(320 + 190, 220, 6, 40))
    assert _reason(out, dish) == "edge"
    # a round colony on the rim line is refused, one well inside is not
    assert _reason(replace(BASE, centroid=(320.0 + 190, 240.0), bbox=(500, 230, 20, 20)),
                   dish) == "edge"
    assert _reason(replace(BASE, centroid=(320.0, 240.0), bbox=(310, 230, 20, 20)), dish) is None
