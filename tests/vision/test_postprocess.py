"""Instances, pick points, filters and the dish, on hand-drawn masks and plates."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import pytest

from colonypick.services.vision.colony import ColonyProps
from colonypick.services.vision.dish import DishRegion, find_dish
from colonypick.services.vision.measure import circularity
from colonypick.services.vision.postprocess import PostConfig, overlay, postprocess
from tests.vision.drawn import draw_plate


def _run(mask: np.ndarray, **kw: Any) -> list[ColonyProps]:
    img = np.full((*mask.shape, 3), 120, np.uint8)
    return postprocess(mask.astype(np.float32), img, PostConfig(**kw)).colonies


def test_it_should_find_one_instance_per_separate_disc() -> None:
    rng = np.random.default_rng(0)
    img, lab, discs = draw_plate(rng, (640, 480), n=25, r_range=(3, 15))
    res = postprocess((lab > 0).astype(np.float32), img, PostConfig())
    assert len(res.colonies) == len(discs)
    for x, y, r in discs:
        near = min(res.colonies, key=lambda c: math.hypot(c.centroid[0] - x, c.centroid[1] - y))
        assert math.hypot(near.centroid[0] - x, near.centroid[1] - y) < 1.0
        assert near.area_px == pytest.approx(math.pi * r * r, rel=0.25)
        assert near.circularity > 0.85
    # the label image numbers colonies as the list does
    assert res.labels.max() == len(res.colonies)
    assert (res.labels > 0).sum() == (lab > 0).sum()


def test_it_should_split_touching_colonies_through_their_contact() -> None:
    m = np.zeros((60, 80), np.uint8)
    cv2.circle(m, (25, 30), 9, 1, -1)
    cv2.circle(m, (42, 30), 9, 1, -1)  # overlaps by one pixel: one blob
    assert cv2.connectedComponents(m)[0] == 2
    cols = _run(m)
    assert len(cols) == 2
    xs = sorted(c.centroid[0] for c in cols)
    assert xs[0] == pytest.approx(25, abs=1.0) and xs[1] == pytest.approx(42, abs=1.0)
    # touching: too close to pick either without the syringe touching the other
    assert all(c.nearest_neighbour_px == 0 and c.reject_reason == "isolation" for c in cols)


def test_it_should_split_unequal_touching_colonies() -> None:
    m = np.zeros((80, 100), np.uint8)
    cv2.circle(m, (30, 40), 15, 1, -1)
    cv2.circle(m, (51, 40), 7, 1, -1)
    cols = sorted(_run(m), key=lambda c: c.area_px)
    assert len(cols) == 2
    assert cols[0].area_px == pytest.approx(math.pi * 7**2, rel=0.35)
    assert cols[1].area_px == pytest.approx(math.pi * 15**2, rel=0.15)


def test_it_should_not_split_an_elongated_single_colony() -> None:
    m = np.zeros((60, 100), np.uint8)
    cv2.ellipse(m, (50, 30), (25, 12), 10, 0, 360, 1, -1)
    assert len(_run(m)) == 1


def test_unsure_blobs_should_be_dropped_below_min_score() -> None:
    prob = np.zeros((60, 120), np.float32)
    cv2.circle(prob, (30, 30), 8, 0.95, -1)  # sure
    cv2.circle(prob, (80, 30), 8, 0.6, -1)  # above the mask threshold, but unsure
    img = np.full((60, 120, 3), 120, np.uint8)
    assert len(postprocess(prob, img, PostConfig()).colonies) == 2
    res = postprocess(prob, img, PostConfig(min_score=0.8))
    assert len(res.colonies) == 1 and res.colonies[0].centroid[0] == pytest.approx(30, abs=1)
    assert res.labels.max() == 1 and (res.labels[:, 60:] == 0).all()


def test_a_higher_split_ridge_should_split_overlapping_discs() -> None:
    m = np.zeros((60, 80), np.uint8)
    cv2.circle(m, (30, 30), 10, 1, -1)
    cv2.circle(m, (43, 30), 10, 1, -1)  # centres 1.3 radii apart: a deep neck
    assert len(_run(m, split_min_radius_px=2.5, split_ridge=0.7)) == 1
    cols = _run(m, split_min_radius_px=2.5, split_ridge=0.95)
    assert len(cols) == 2
    assert sorted(round(c.centroid[0]) for c in cols) == pytest.approx([28, 45], abs=2)


def _touching_pair(seam: float) -> tuple[np.ndarray, np.ndarray]:
    """Two discs of radius 10 whose union is nearly round (no neck for the mask's shape to
    show), the probability `seam` on the line where they meet and 0.99 inside each."""
    m = np.zeros((60, 80), np.uint8)
    cv2.circle(m, (33, 30), 10, 1, -1)
    cv2.circle(m, (43, 30), 10, 1, -1)
    prob = np.where(m > 0, np.float32(0.99), np.float32(0.0)).astype(np.float32)
    yy, xx = np.mgrid[:60, :80]
    prob[(m > 0) & (np.abs(xx - 38 - 0.3 * (yy - 30)) < 1.5)] = seam  # a slanted seam
    return m, prob


def test_the_models_sure_cores_should_split_colonies_the_mask_shape_joins() -> None:
    m, prob = _touching_pair(seam=0.7)
    img = np.full((60, 80, 3), 120, np.uint8)
    assert len(postprocess(prob, img, PostConfig(split_core_prob=2.0)).colonies) == 1
    res = postprocess(prob, img, PostConfig())
    assert len(res.colonies) == 2
    # every mask pixel kept (the seam line goes to a piece), each piece one connected region
    np.testing.assert_array_equal(res.labels > 0, m > 0)
    for c in res.colonies:
        piece = (res.labels == c.id).astype(np.uint8)
        assert cv2.connectedComponents(piece, connectivity=8)[0] == 2
        assert res.labels[round(c.pick[1]), round(c.pick[0])] == c.id
    assert sorted(round(c.centroid[0]) for c in res.colonies) == pytest.approx([31, 45], abs=2)
    assert abs(res.colonies[0].area_px - res.colonies[1].area_px) < 60


def test_sure_cores_should_not_split_what_the_model_is_sure_of_throughout() -> None:
    m, prob = _touching_pair(seam=0.99)  # no seam: one colony as far as the model knows
    img = np.full((60, 80, 3), 120, np.uint8)
    assert len(postprocess(prob, img, PostConfig()).colonies) == 1
    m, prob = _touching_pair(seam=0.7)
    # one of the two sure patches below the size floor: it seeds nothing
    yy, xx = np.mgrid[:60, :80]
    prob[(m > 0) & (xx - 38 - 0.3 * (yy - 30) >= 1.5)] = 0.9  # right of the seam
    prob[29:31, 46] = 0.99
    assert len(postprocess(prob, img, PostConfig(split_core_min_area_px=4)).colonies) == 1
    assert len(postprocess(prob, img, PostConfig(split_core_min_area_px=2)).colonies) == 2


@pytest.mark.parametrize("seam_px", [3, 7, 11])
def test_a_sure_core_cut_should_halve_two_equal_colonies_whatever_the_seam(seam_px: int) -> None:
    # a flat seam of any width, or a shallow valley under noise, must not move the cut: a review
    # found a watershed of the probability giving one piece the whole seam (359 / 148 px)
    m = np.zeros((60, 80), np.uint8)
    cv2.circle(m, (33, 30), 10, 1, -1)
    cv2.circle(m, (43, 30), 10, 1, -1)
    xx = np.mgrid[:60, :80][1]
    img = np.full((60, 80, 3), 120, np.uint8)
    flat = np.where(m > 0, np.float32(0.99), np.float32(0.0)).astype(np.float32)
    flat[(m > 0) & (np.abs(xx - 38) <= seam_px // 2)] = 0.7
    rng = np.random.default_rng(seam_px)
    valley = np.clip(0.75 + 0.024 * np.abs(xx - 38) + rng.normal(0, 0.01, m.shape), 0.5, 0.99)
    valley = np.where(m > 0, valley, 0).astype(np.float32)
    for prob in (flat, valley):
        cols = postprocess(prob, img, PostConfig()).colonies
        assert len(cols) == 2
        a, b = sorted(c.area_px for c in cols)
        assert b - a <= 25 and a + b == m.sum()


@pytest.mark.parametrize("seed", range(4))
def test_sure_core_splits_of_random_probability_fields_lose_and_leak_no_pixel(seed: int) -> None:
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.random((150, 200)).astype(np.float32), (0, 0), 4)
    prob = np.clip((noise - noise.mean()) * 12 + 0.5, 0, 1).astype(np.float32)
    img = np.full((150, 200, 3), 120, np.uint8)
    res = postprocess(prob, img, PostConfig(min_detect_area_px=0, split_core_min_area_px=2))
    mask = (prob >= 0.5).astype(np.uint8)
    np.testing.assert_array_equal(res.labels > 0, mask > 0)
    _, blob = cv2.connectedComponents(mask, connectivity=8)
    pairs = np.unique(np.stack([res.labels[mask > 0], blob[mask > 0]], 1), axis=0)
    assert len(np.unique(pairs[:, 0])) == len(pairs)  # each colony inside one blob
    assert len(pairs) > len(np.unique(pairs[:, 1]))  # and some blobs were split


def test_inscribed_pick_should_stay_inside_a_non_convex_colony() -> None:
    m = np.zeros((80, 80), np.uint8)
    cv2.circle(m, (40, 40), 25, 1, -1)
    cv2.circle(m, (48, 40), 22, 0, -1)  # a crescent: the centroid falls in the bite
    cen = _run(m, strategy="centroid", min_circularity=0)[0]
    ins = _run(m, strategy="inscribed", min_circularity=0)[0]
    assert m[round(cen.pick[1]), round(cen.pick[0])] == 0  # the paper's point misses
    assert m[round(ins.pick[1]), round(ins.pick[0])] == 1
    assert ins.inscribed_radius_px > 2.5
    assert cen.inscribed_radius_px == 0


def test_filters_should_name_the_reason() -> None:
    m = np.zeros((120, 200), np.uint8)
    cv2.circle(m, (30, 30), 1, 1, -1)  # small (5 px)
    cv2.ellipse(m, (100, 30), (30, 3), 0, 0, 360, 1, -1)  # thin streak
    cv2.circle(m, (60, 90), 10, 1, -1)  # fine
    cv2.circle(m, (150, 90), 10, 1, -1)
    cv2.circle(m, (174, 90), 10, 1, -1)  # 3 px gap to the previous one
    cv2.circle(m, (5, 110), 8, 1, -1)  # cut by the image border
    cols = _run(m, isolation_px=6.0)
    by_x = {round(c.centroid[0] / 10): c for c in cols}
    assert by_x[3].reject_reason == "area_small"
    assert by_x[10].reject_reason == "circularity"
    assert by_x[6].pickable and by_x[6].reject_reason is None
    assert by_x[15].reject_reason == "isolation" and by_x[17].reject_reason == "isolation"
    assert by_x[15].nearest_neighbour_px == pytest.approx(3, abs=1.5)
    edge = min(cols, key=lambda c: c.centroid[0])
    assert edge.reject_reason == "edge"
    # with a small isolation distance the pair becomes pickable
    cols2 = _run(m, isolation_px=1.0)
    assert sum(c.pickable for c in cols2) == 3
    # max area
    assert all(c.reject_reason != "area_large" for c in cols)
    cols3 = _run(m, max_area_px=200.0)
    assert any(c.reject_reason == "area_large" for c in cols3)


def test_circularity_should_rank_disc_ellipse_and_streak() -> None:
    def blob(draw: Callable[[np.ndarray], object]) -> float:
        b = np.zeros((100, 100), np.uint8)
        draw(b)
        return circularity(b)

    disc = blob(lambda b: cv2.circle(b, (50, 50), 20, 1, -1))
    ell = blob(lambda b: cv2.ellipse(b, (50, 50), (30, 15), 0, 0, 360, 1, -1))
    streak = blob(lambda b: cv2.ellipse(b, (50, 50), (40, 4), 0, 0, 360, 1, -1))
    assert disc > 0.95 and 0.75 < ell < 0.92 and streak < 0.55


def test_it_should_find_the_drawn_dish_and_ignore_what_is_outside() -> None:
    rng = np.random.default_rng(5)
    img, lab, _ = draw_plate(rng, (640, 480), n=10)
    dish = find_dish(img)
    assert dish is not None
    assert dish.u == pytest.approx(320, abs=6) and dish.v == pytest.approx(240, abs=6)
    assert dish.radius_px == pytest.approx(0.45 * 480, rel=0.08)
    # a blob outside the dish is not a colony
    prob = (lab > 0).astype(np.float32)
    cv2.circle(prob, (20, 20), 8, 1.0, -1)
    with_dish = postprocess(prob, img, PostConfig(), dish)
    without = postprocess(prob, img, PostConfig(), None)
    assert len(without.colonies) == len(with_dish.colonies) + 1


@pytest.mark.parametrize("kind", ["uniform", "noise", "stripes"])
def test_a_frame_without_a_dish_should_have_no_dish(kind: str) -> None:
    rng = np.random.default_rng(1)
    if kind == "uniform":
        img = np.full((480, 640, 3), 128, np.uint8)
    elif kind == "noise":
        img = rng.integers(0, 255, (480, 640, 3)).astype(np.uint8)
    else:
        img = np.zeros((480, 640, 3), np.uint8)
        img[:, ::40] = 255
    assert find_dish(img) is None


def test_dish_mask_and_overlay_shapes() -> None:
    d = DishRegion(50, 40, 30)
    m = d.mask((80, 100))
    assert m.shape == (80, 100) and m[40, 50] == 1 and m[0, 0] == 0
    rng = np.random.default_rng(2)
    img, lab, _ = draw_plate(rng, (320, 240), n=6)
    res = postprocess((lab > 0).astype(np.float32), img, PostConfig(), None)
    ov = overlay(img, res, d)
    assert ov.shape == img.shape and ov.dtype == np.uint8
    # green circles drawn at pickable pick points
    green = (ov[..., 1] == 255) & (ov[..., 0] == 0) & (ov[..., 2] == 0)
    assert green.sum() > 0


def test_a_lawn_of_touching_colonies_should_split_into_each_colony() -> None:
    # confluent growth: 40 x 30 touching discs in one blob (1200 cores): every one found, and
    # cores far apart are never merged as one colony's lobes
    r, mask = 5, np.zeros((320, 420), np.uint8)
    centres = [(10 + 2 * r * i, 10 + 2 * r * j) for i in range(40) for j in range(30)]
    for x, y in centres:
        cv2.circle(mask, (x, y), r, 1, -1)
    assert cv2.connectedComponents(mask)[0] == 2  # one blob
    cols = _run(mask, split_min_radius_px=2.0)
    assert abs(len(cols) - len(centres)) <= len(centres) // 50
    inner = [c for c in cols if 20 < c.pick[0] < 400 and 20 < c.pick[1] < 300]
    near = [min(math.hypot(c.pick[0] - x, c.pick[1] - y) for x, y in centres) for c in inner]
    assert max(near) <= 2.5


def test_a_ring_across_a_close_up_should_not_be_taken_for_the_dish() -> None:
    # a close-up: agar fills the frame, the rim is outside it, and a faint ring (a reflection
    # of the lid) crosses the agar with colonies on both sides of it
    img = np.full((480, 640, 3), (150, 130, 75), np.uint8)
    cv2.circle(img, (330, 230), 150, (200, 180, 120), -1)
    cv2.circle(img, (330, 230), 150, (225, 225, 230), 4)
    prob = np.zeros((480, 640), np.float32)
    inside, outside = [(300, 200), (360, 260)], [(60, 60), (580, 80), (80, 420), (560, 420)]
    for x, y in inside + outside:
        cv2.circle(img, (x, y), 12, (250, 250, 245), -1)
        cv2.circle(prob, (x, y), 12, 1.0, -1)
    assert find_dish(img) is not None  # the ring alone looks like a dish
    assert find_dish(img, prob) is None  # but it holds a third of the colonies: no dish
    only_inside = np.zeros_like(prob)
    for x, y in inside:
        cv2.circle(only_inside, (x, y), 12, 1.0, -1)
    ring = find_dish(img, only_inside)
    assert ring is not None and ring.radius_px == pytest.approx(150, rel=0.1)


def test_colonies_just_outside_a_ring_should_show_it_is_not_the_dish() -> None:
    # the same close-up, but the ring holds most colonies (20 of 28): the 8 just outside it
    # (within 1.5 radii) show that the agar goes on past it, so it is not the dish's rim
    img = np.full((480, 640, 3), (150, 130, 75), np.uint8)
    cv2.circle(img, (330, 230), 150, (200, 180, 120), -1)
    cv2.circle(img, (330, 230), 150, (225, 225, 230), 4)
    angles = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    inside = [(330 + rad * math.cos(a + k), 230 + rad * math.sin(a + k))
              for k, rad in ((0.0, 50), (0.4, 100), (0.2, 125)) for a in angles][:20]
    just_out = [(330 + 175 * math.cos(a), 230 + 175 * math.sin(a)) for a in angles]
    prob = np.zeros((480, 640), np.float32)
    for x, y in inside + just_out:
        cv2.circle(img, (round(x), round(y)), 5, (250, 250, 245), -1)
        cv2.circle(prob, (round(x), round(y)), 5, 1.0, -1)
    assert find_dish(img, prob, min_near_held=0.0) is not None  # most colonies are inside
    assert find_dish(img, prob) is None
    res = postprocess(prob, img, PostConfig(), find_dish(img, prob))
    assert len(res.colonies) == 28


def test_a_large_false_blob_outside_should_not_outvote_the_colonies_in_the_dish() -> None:
    # a glove or a label beside the dish, taken for colony by the model, with more pixels
    # than the five colonies inside: the dish still holds most colonies and must be found
    img = np.full((480, 640, 3), (90, 90, 95), np.uint8)
    cv2.circle(img, (300, 240), 170, (200, 170, 120), -1)
    cv2.circle(img, (300, 240), 170, (235, 235, 240), 5)
    prob = np.zeros((480, 640), np.float32)
    for x, y in [(250, 200), (340, 210), (300, 290), (230, 280), (360, 300)]:
        cv2.circle(img, (x, y), 8, (250, 250, 245), -1)
        cv2.circle(prob, (x, y), 8, 1.0, -1)
    cv2.rectangle(img, (520, 300), (630, 470), (40, 40, 200), -1)
    cv2.rectangle(prob, (520, 300), (630, 470), 1.0, -1)
    dish = find_dish(img, prob)
    assert dish is not None and dish.radius_px == pytest.approx(170, rel=0.1)
    r = postprocess(prob, img, PostConfig(), dish)
    assert len(r.colonies) == 5 and not r.labels[300:470, 520:630].any()


def test_an_unsure_colony_should_be_found_but_not_picked() -> None:
    prob = np.zeros((120, 200), np.float32)
    cv2.circle(prob, (50, 60), 10, 0.95, -1)  # sure
    cv2.circle(prob, (140, 60), 10, 0.65, -1)  # above the mask threshold, but unsure
    img = np.full((120, 200, 3), 120, np.uint8)
    cols = sorted(postprocess(prob, img, PostConfig()).colonies, key=lambda c: c.centroid[0])
    assert len(cols) == 2
    assert cols[0].pickable and cols[1].reject_reason == "low_score"
    assert cols[1].score == pytest.approx(0.65, abs=0.01)
    relaxed = postprocess(prob, img, PostConfig(min_pick_score=0.6)).colonies
    assert all(c.pickable for c in relaxed)


def test_filter_defaults_agree_in_the_request_the_cli_and_post_config() -> None:
    # the defaults are written three times (wire contract, library, shell); they must not drift
    import argparse

    from colonypick.schemas.vision import SegmentRequest
    from colonypick.services.vision.cli import _post_config, register

    ap = argparse.ArgumentParser()
    register(ap.add_subparsers())
    from_cli = _post_config(ap.parse_args(["vision", "segment", "x.png"]))
    req = SegmentRequest()
    lib = PostConfig()
    assert from_cli == lib
    for field in ("threshold", "strategy", "min_area_px", "max_area_px", "min_circularity",
                  "isolation_px", "min_pick_score"):
        assert getattr(req, field) == getattr(lib, field), field
