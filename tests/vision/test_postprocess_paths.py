"""The frame-wide shortcuts of post-processing agree with its blob-by-blob definitions.

Post-processing labels a frame in one pass where it can (marker candidates, depths, contours,
the mask's bounding box) and blob by blob only where colonies touch; these tests hold the fast
paths to the plain definitions on crowded random masks: lone discs, touching groups, lobed
blobs, rings around a colony, specks and blobs cut by the frame's edge.
"""

from __future__ import annotations

from dataclasses import asdict

import cv2
import numpy as np
import pytest

from colonypick.services.vision.dish import find_dish
from colonypick.services.vision.measure import (
    _contact_depth_full,
    circularity,
    contact_free_depth,
    label_perimeters,
)
from colonypick.services.vision.postprocess import PostConfig, _colonies, postprocess
from colonypick.services.vision.split import _assign, _cores, _deep_lines, split_touching
from tests.vision.drawn import draw_plate


def _clutter(seed: int, shape: tuple[int, int] = (240, 320)) -> np.ndarray:
    """A binary mask (H, W) uint8 of everything post-processing meets on a plate."""
    rng = np.random.default_rng(seed)
    h, w = shape
    m = np.zeros(shape, np.uint8)
    for _ in range(60):  # discs, many overlapping: lone colonies and touching groups
        c = (int(rng.integers(-5, w + 5)), int(rng.integers(-5, h + 5)))
        cv2.circle(m, c, int(rng.integers(1, 12)), 1, -1)
    for _ in range(8):  # lobed and elongated blobs
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.integers(3, 20)), int(rng.integers(1, 6)))
        cv2.ellipse(m, c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    for _ in range(3):  # a ring with a colony in its hole
        c = (int(rng.integers(20, w - 20)), int(rng.integers(20, h - 20)))
        cv2.circle(m, c, 14, 1, 2)
        cv2.circle(m, c, 4, 1, -1)
    ys, xs = rng.integers(0, h, 30), rng.integers(0, w, 30)
    m[ys, xs] = 1  # specks
    return m


def _split_blob_by_blob(mask: np.ndarray, r: float, min_area: float, ridge: float) -> np.ndarray:
    """The definition of :func:`split_touching`: every blob through `_cores` and `_assign`."""
    n, cc, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    labels = np.zeros(mask.shape, np.int32)
    nxt = 1
    for i in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[i])
        if area < min_area:
            continue
        blob = cc[y:y + h, x:x + w] == i
        sub = labels[y:y + h, x:x + w]
        cores = _cores(dist[y:y + h, x:x + w] * blob, blob, area, r, ridge)
        if len(cores) <= 1:
            sub[blob] = nxt
            nxt += 1
        else:
            sub[blob] = nxt + _assign(blob, cores)[blob]
            nxt += len(cores)
    return labels


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("radius", [1.0, 1.5, 2.0])
def test_split_should_label_as_the_blob_by_blob_definition(seed: int, radius: float) -> None:
    mask = _clutter(seed)
    blobs = split_touching(mask, radius, 4.0, 0.85)
    want = _split_blob_by_blob(mask, radius, 4.0, 0.85)
    assert want.max() > 40 and len(blobs.split) >= 3  # the mask holds groups to split
    np.testing.assert_array_equal(blobs.labels, want)


def test_a_core_just_over_the_floor_should_still_split_its_blob() -> None:
    # a square of depth 14 and a diamond of depth 4.2 (float32 4.1999998) joined by a neck: the
    # diamond's core is a core because 0.3 x 14 rounds to that same float32 (a review caught a
    # float64 comparison that left this blob whole)
    m = np.zeros((40, 60), np.uint8)
    m[5:32, 5:32] = 1
    yy, xx = np.mgrid[:40, :60]
    m[abs(yy - 18) + abs(xx - 45) <= 5] = 1
    m[18, 32:40] = 1
    blobs = split_touching(m, 1.0, 4.0, 0.85)
    np.testing.assert_array_equal(blobs.labels, _split_blob_by_blob(m, 1.0, 4.0, 0.85))
    cols = postprocess(m.astype(np.float32), np.full((40, 60, 3), 128, np.uint8), PostConfig())
    assert sorted(c.area_px for c in cols.colonies) == [62.0, 736.0]


def test_ridge_lines_should_sample_as_linspace_does_pair_by_pair() -> None:
    rng = np.random.default_rng(2)
    d = cv2.distanceTransform(_clutter(2), cv2.DIST_L2, 5)
    ys, xs = np.nonzero(d >= 1.5)
    pick = rng.choice(len(xs), 400, replace=False)
    xyd = np.stack([xs[pick] + rng.uniform(-0.5, 0.5, 400),
                    ys[pick] + rng.uniform(-0.5, 0.5, 400), d[ys[pick], xs[pick]]], 1)
    xyd[:, :2] = np.clip(xyd[:, :2], 0, [d.shape[1] - 1, d.shape[0] - 1])
    xyd[5, :2] = xyd[4, :2]  # a pair at one point: two samples, both ends
    pa, pb = np.triu_indices(400, 1)
    near = np.hypot(*(xyd[pa, :2] - xyd[pb, :2]).T) < 25  # pairs across necks and gaps
    pa, pb = pa[near], pb[near]
    got = _deep_lines(d, xyd, pa, pb, 0.6)
    want = []
    for a, b in zip(pa, pb, strict=True):
        (xa, ya, da), (xb, yb, db) = xyd[a], xyd[b]
        t = np.linspace(0, 1, max(2, int(np.hypot(xb - xa, yb - ya)) + 1))
        ry = np.round(ya + t * (yb - ya)).astype(int)
        rx = np.round(xa + t * (xb - xa)).astype(int)
        want.append(float(d[ry, rx].min()) >= 0.6 * min(da, db))
    assert 20 <= sum(want) < len(want)  # both outcomes occur
    np.testing.assert_array_equal(got, want)
    assert _deep_lines(d, xyd, pa[:0], pb[:0], 0.6).shape == (0,)


@pytest.mark.parametrize("seed", range(6))
def test_depth_should_match_the_whole_frame_measure(seed: int) -> None:
    mask = _clutter(seed)
    blobs = split_touching(mask, 1.0, 4.0, 0.85)
    labels = blobs.labels.copy()
    labels[labels % 7 == 3] = 0  # pieces dropped after the split (under a floor)
    np.testing.assert_array_equal(contact_free_depth(labels, blobs), _contact_depth_full(labels))


def _circularity_by_arclength(blob: np.ndarray) -> float:
    """The definition of :func:`circularity`: OpenCV's arcLength of the smoothed contour."""
    cnts, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    perim = 0.0
    for c in cnts:
        pts = c[:, 0, :].astype(np.float32)
        if len(pts) >= 5:
            ext = np.concatenate([pts[-2:], pts, pts[:2]])
            pts = np.stack([np.convolve(ext[:, j], np.ones(5) / 5, "valid") for j in (0, 1)], 1)
        perim += cv2.arcLength(pts.reshape(-1, 1, 2).astype(np.float32), True)
    return float(min(1.0, 4 * np.pi * float(blob.sum()) / max(perim + np.pi, 1e-6) ** 2))


@pytest.mark.parametrize("seed", range(6))
def test_perimeters_should_match_the_circularity_of_each_blob(seed: int) -> None:
    mask = _clutter(seed)
    blobs = split_touching(mask, 1.0, 4.0, 0.85)
    labels = blobs.labels
    present = np.unique(labels[labels > 0])
    boxes = [cv2.boundingRect((labels == i).astype(np.uint8)) for i in present]
    x0, y0, bw, bh = (np.array(v) for v in zip(*boxes, strict=True))
    perim = label_perimeters(labels, blobs, present, x0, y0, x0 + bw, y0 + bh)
    for k, i in enumerate(present):
        blob = (labels[y0[k]:y0[k] + bh[k], x0[k]:x0[k] + bw[k]] == i).astype(np.uint8)
        area = float(blob.sum())
        got = float(min(1.0, 4 * np.pi * area / max(perim[k] + np.pi, 1e-6) ** 2))
        assert got == _circularity_by_arclength(blob) == circularity(blob), i


@pytest.mark.parametrize("offset", [(0, 0), (3, 5), (1, 0), (0, 7)])
def test_colonies_should_not_depend_on_where_the_plate_sits_in_the_frame(
        offset: tuple[int, int]) -> None:
    rng = np.random.default_rng(4)
    img, _, _ = draw_plate(rng, (200, 160), n=30, r_range=(2, 12))
    mask = _clutter(4, (160, 200))
    mask[:3], mask[-3:], mask[:, :3], mask[:, -3:] = 0, 0, 0, 0  # the frame's edge stays clear
    cv2.rectangle(mask, (4, 3), (40, 14), 1, -1)  # a straight edge on the mask's bounding box
    prob = np.clip(0.25 + 0.7 * mask + rng.uniform(-0.2, 0.2, mask.shape), 0, 1)
    prob = prob.astype(np.float32)
    cfg = PostConfig(min_score=0.3)
    ref = postprocess(prob, img, cfg)
    dx, dy = offset
    big_p = np.zeros((300, 320), np.float32)
    big_p[dy:dy + 160, dx:dx + 200] = prob
    big_i = np.full((300, 320, 3), 90, np.uint8)
    big_i[dy:dy + 160, dx:dx + 200] = img
    got = postprocess(big_p, big_i, cfg)
    inner = got.labels[dy:dy + 160, dx:dx + 200]
    assert not (got.labels > 0).sum() - (inner > 0).sum()  # nothing outside the plate
    # the same colonies (OpenCV may number blobs in another order when the grid parity moves)
    pairs = np.unique(np.stack([ref.labels.ravel(), inner.ravel()]), axis=1)
    assert len(np.unique(pairs[0])) == len(np.unique(pairs[1])) == pairs.shape[1]
    to_got = dict(zip(pairs[0].tolist(), pairs[1].tolist(), strict=True))
    by_id = {c.id: c for c in got.colonies}
    assert len(got.colonies) == len(ref.colonies) > 20
    for a in ref.colonies:
        b = by_id[to_got[a.id]]
        da, db = asdict(a), asdict(b)
        assert db.pop("centroid") == pytest.approx((a.centroid[0] + dx, a.centroid[1] + dy))
        assert db.pop("pick") == pytest.approx((a.pick[0] + dx, a.pick[1] + dy))
        bx, by, bw, bh = db.pop("bbox")
        assert (bx - dx, by - dy, bw, bh) == a.bbox
        assert db.pop("mean_rgb") == pytest.approx(a.mean_rgb)
        fa, fb = da.pop("features"), db.pop("features")  # size, gaps, colour: as unmoved
        assert fb.pop("colour") == fa.pop("colour") and fb == pytest.approx(fa)
        for k in ("id", "centroid", "pick", "bbox", "mean_rgb", "reject_reason", "pickable"):
            da.pop(k)
            db.pop(k, None)
        assert db == pytest.approx(da)  # area, circularity, score, depth, neighbour


def test_the_dish_should_be_found_the_same_on_a_plate_photo_with_or_without_votes() -> None:
    rng = np.random.default_rng(1)
    img, lab, _ = draw_plate(rng, (640, 480), n=25, r_range=(3, 10))
    with_votes = find_dish(img, (lab > 0).astype(np.float32))
    alone = find_dish(img)
    assert with_votes is not None and alone is not None
    assert (with_votes.u, with_votes.v) == pytest.approx((alone.u, alone.v), abs=3)
    # an empty probability map (no colony blob) is no vote at all
    empty = find_dish(img, np.zeros(lab.shape, np.float32))
    assert empty == alone


def test_the_mask_window_should_measure_as_the_whole_frame() -> None:
    rng = np.random.default_rng(5)
    mask = _clutter(5, (200, 260))
    mask[:5], mask[-4:], mask[:, :5], mask[:, -4:] = 0, 0, 0, 0  # odd corner: grid parity
    cv2.rectangle(mask, (10, 5), (60, 16), 1, -1)  # straight edges on the window's sides
    cv2.rectangle(mask, (5, 60), (14, 120), 1, -1)
    prob = np.clip(0.25 + 0.7 * mask + rng.uniform(-0.2, 0.2, mask.shape), 0, 1)
    prob = prob.astype(np.float32)
    img = rng.integers(0, 255, (*mask.shape, 3), dtype=np.uint8)
    cfg = PostConfig()
    got = postprocess(prob, img, cfg)
    labels, want = _colonies(prob, img, mask.copy(), cfg)
    np.testing.assert_array_equal(got.labels, labels)
    assert len(got.colonies) == len(want) > 40
    for a, b in zip(want, got.colonies, strict=True):
        assert (a.id, a.bbox, a.area_px) == (b.id, b.bbox, b.area_px)
        assert b.pick == a.pick and b.inscribed_radius_px == a.inscribed_radius_px
        assert b.circularity == pytest.approx(a.circularity, abs=1e-9)
        assert b.centroid == pytest.approx(a.centroid)


def test_images_without_three_channels_should_be_refused() -> None:
    from colonypick.services.vision.preprocess import to_model_input

    for bad in (np.zeros((50, 60), np.uint8), np.zeros((50, 60, 1), np.uint8),
                np.zeros((50, 60, 4), np.uint8)):
        with pytest.raises(ValueError, match="RGB image"):
            to_model_input(bad, (32, 24))
    prob = np.zeros((50, 60), np.float32)
    with pytest.raises(ValueError, match="image"):
        postprocess(prob, np.zeros((50, 60, 4), np.uint8), PostConfig())
    with pytest.raises(ValueError, match="image"):
        postprocess(prob, np.zeros((60, 50, 3), np.uint8), PostConfig())
