"""The dish-rim pick filter: a colony straddling the rim is never pickable, one inside is.

A drawn plate (dish wall, agar, colonies) goes through the real dish finder and the real
post-processing; the probability map is the drawn colony mask, as a perfect model would give.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from colonypick.services.vision.colony import ColonyProps
from colonypick.services.vision.dish import DishRegion, find_dish
from colonypick.services.vision.postprocess import PostConfig, postprocess

W, H = 640, 480
CX, CY, R = W // 2, H // 2, int(0.45 * H)  # the agar disc as tests/vision/drawn.py draws it
ANGLES = [i * 2 * math.pi / 10 for i in range(10)]


def _plate(colonies: list[tuple[float, float, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Image (H, W, 3) and colony mask (H, W) float32 of a dish with ``(x, y, r)`` colonies."""
    img = np.full((H, W, 3), (40, 40, 45), np.uint8)
    cv2.circle(img, (CX, CY), R + 6, (200, 200, 205), 3)
    cv2.circle(img, (CX, CY), R, (170, 150, 90), -1)
    mask = np.zeros((H, W), np.uint8)
    for x, y, r in colonies:
        c = (round(x), round(y))
        cv2.circle(img, c, r, (235, 225, 200), -1)
        cv2.circle(mask, c, r, 1, -1)
    return img, mask.astype(np.float32)


def _dish() -> DishRegion:
    """The dish as the finder sees the empty plate: the edge the filter measures from."""
    img, _ = _plate([])
    dish = find_dish(img)
    assert dish is not None
    assert math.hypot(dish.u - CX, dish.v - CY) < 6 and dish.radius_px == pytest.approx(R, rel=0.05)
    return dish


DISH = _dish()


def _on_circle(radius: float, r: int) -> list[tuple[float, float, int]]:
    """Ten colonies of radius ``r`` with their centres ``radius`` from the found dish's centre."""
    return [(DISH.u + radius * math.cos(a), DISH.v + radius * math.sin(a), r) for a in ANGLES]


def _nearest(cols: list[ColonyProps], x: float, y: float) -> ColonyProps | None:
    near = [c for c in cols if math.hypot(c.centroid[0] - x, c.centroid[1] - y) < 15]
    return min(near, key=lambda c: math.hypot(c.centroid[0] - x, c.centroid[1] - y), default=None)


def _run(colonies: list[tuple[float, float, int]]) -> list[ColonyProps]:
    """What post-processing finds on a plate of ``colonies``, with the empty plate's dish."""
    img, prob = _plate(colonies)
    return postprocess(prob, img, PostConfig(), DISH).colonies


# where the colony's centre sits relative to the usable disc's edge, in colony radii: -0.7 mostly
# inside (its outer 30 % across the edge), 0 half across, +0.6 mostly outside
@pytest.mark.parametrize("r", [6, 10, 14])
@pytest.mark.parametrize("across", [-0.7, -0.3, 0.0, 0.6])
def test_a_colony_straddling_the_rim_is_never_pickable(r, across):
    edge = DISH.radius_px
    colonies = _on_circle(edge + across * r, r)
    cols = _run(colonies)
    assert not any(c.pickable for c in cols)
    for x, y, _r in colonies:
        c = _nearest(cols, x, y)
        if across < 0:  # most of it is inside, big and round: found, and refused for the rim
            assert c is not None and c.reject_reason == "edge", (x, y, c and c.reject_reason)
        elif c is not None:  # the sliver inside the disc may fail an earlier filter first
            assert c.reject_reason is not None


@pytest.mark.parametrize("r", [6, 10, 14])
def test_a_colony_just_inside_the_rim_is_pickable(r):
    edge = DISH.radius_px
    margin = PostConfig().edge_margin_px
    colonies = _on_circle(edge - margin - r - 3, r)  # its outer edge 3 px inside the margin
    colonies.append((DISH.u, DISH.v, r))  # and one in the middle
    cols = _run(colonies)
    for x, y, _r in colonies:
        c = _nearest(cols, x, y)
        assert c is not None and c.pickable, (x, y, c and c.reject_reason)
    assert len(cols) == len(colonies)


def test_the_same_colonies_moved_onto_the_rim_become_unpickable_one_by_one():
    edge = DISH.radius_px
    r = 10
    inside = _on_circle(edge - r - 8, r)
    moved = [(DISH.u + (edge - 0.5 * r) * math.cos(a), DISH.v + (edge - 0.5 * r) * math.sin(a), r)
             if i % 2 else inside[i] for i, a in enumerate(ANGLES)]
    cols = _run(moved)
    for i, (x, y, _r) in enumerate(moved):
        c = _nearest(cols, x, y)
        assert c is not None
        assert c.pickable == (i % 2 == 0), (i, c.reject_reason)
        if i % 2:
            assert c.reject_reason == "edge"


def test_with_the_dish_found_on_the_plate_itself_straddlers_are_refused_and_inner_ones_kept():
    # colonies drawn over the rim move the circle the finder fits by a few pixels: judge every
    # colony against the dish found on this very image
    rng = np.random.default_rng(2)
    colonies = []
    for a in np.linspace(0, 2 * np.pi, 14, endpoint=False):
        r = int(rng.integers(6, 13))
        d = DISH.radius_px + rng.uniform(-0.8, 0.4) * r if len(colonies) % 2 else R - r - 12
        colonies.append((CX + d * math.cos(a), CY + d * math.sin(a), r))
    img, prob = _plate(colonies)
    dish = find_dish(img, prob)
    assert dish is not None and math.hypot(dish.u - CX, dish.v - CY) < 12
    cols = postprocess(prob, img, PostConfig(), dish).colonies
    margin = PostConfig().edge_margin_px
    straddling = inside = 0
    for x, y, r in colonies:
        d = math.hypot(x - dish.u, y - dish.v)
        c = _nearest(cols, x, y)
        if d - r < dish.radius_px < d + r:
            straddling += 1
            assert c is None or (not c.pickable and c.reject_reason == "edge"), (x, y, r)
        elif d + r < dish.radius_px - margin - 2:
            inside += 1
            assert c is not None and c.pickable, (x, y, r, c and c.reject_reason)
    assert straddling >= 5 and inside >= 5
