"""Touching colonies split apart: instance labels from a thresholded mask.

Two cues cut a blob into colonies: a neck of the mask (cores of its distance transform joined
by a shallow ridge) and, where the union of two colonies is nearly round, the model's own sure
cores (separate patches of high probability). Pure numpy/OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Blobs:
    """The connected blobs of a mask and their split into colonies (see :func:`split_touching`)."""

    labels: np.ndarray  # (H, W) int32 colony labels, 0 background
    dist: np.ndarray  # (H, W) float32 distance transform of the mask
    comp: np.ndarray  # (H, W) int32 connected components of the mask (8-connectivity)
    split: list[tuple[int, tuple[int, int, int, int]]]  # (component, bbox) cut into colonies
    cut: np.ndarray  # (labels made + 1,) bool: the label is a piece of a blob cut in several


def split_touching(mask: np.ndarray, min_radius_px: float, min_area_px: float = 0.0,
                    ridge: float = 0.7, prob: np.ndarray | None = None, core_prob: float = 2.0,
                    core_min_area: float = 4.0) -> Blobs:
    """Instance labels (H, W) int32 from a binary mask (H, W) uint8 {0,1}, touching discs split.

    Markers are the local maxima of the distance transform (colony cores at least
    `min_radius_px` deep and at least 0.3 of the deepest point of their blob). Two markers are
    one colony when the straight line between them stays deep (>= `ridge` of the shallower core):
    that is a lobe, not a neck. Each pixel of a blob with several colonies goes to the core
    with the smallest distance / core depth, which for touching discs cuts through the point
    where they touch. Blobs smaller than `min_area_px` are dropped (specks). Labels are numbered
    in the order of the blobs' components, the colonies of one blob in the order of their cores
    (of their sure patches' first pixels in raster order, for a blob cut by those).

    With `prob` (H, W) float32, the colony probability the mask was thresholded from, the
    model's own cores count too: the 8-connected patches of `prob >= core_prob` of at least
    `core_min_area` pixels. A blob holding two or more of them, and no fewer than it has
    distance cores, is cut midway between them instead (see :func:`_seeded`): touching colonies
    whose union is nearly round have no neck in the mask, but the model is less sure along the
    seam between them, and a curved colony, one sure patch, is not cut into lobes.

    Only blobs with two or more separate marker candidates get the per-blob work: the candidates
    of the whole frame come from one pass (see :func:`_multi_core_candidates`), which leaves the
    lone colonies, nearly all blobs of a crowded plate, to one table look-up.
    """
    n, cc_mat, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    cc = np.asarray(cc_mat, np.int32)
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    if n <= 1:
        return Blobs(np.zeros(mask.shape, np.int32), dist, cc, [], np.zeros(1, bool))
    area = stats[:, cv2.CC_STAT_AREA]
    keep = area >= min_area_px
    keep[0] = False
    count = keep.astype(np.int64)  # labels each blob takes
    cut: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # blob -> (its pixels, owner index)
    dist_cand = _multi_core_candidates(dist, cc, area, min_radius_px)
    sure, sure_n = _sure_cores(prob, mask, cc, n, core_prob, core_min_area)
    for i in np.flatnonzero((dist_cand | (sure_n >= 2)) & keep):
        x, y, w, h = (int(v) for v in stats[i, :4])
        blob = cc[y:y + h, x:x + w] == i
        cores = _cores(dist[y:y + h, x:x + w] * blob, blob, int(area[i]), min_radius_px,
                       ridge) if dist_cand[i] else []
        if sure_n[i] >= 2 and sure_n[i] >= len(cores):
            assert sure is not None
            cut[int(i)] = (blob, _seeded(blob, sure[y:y + h, x:x + w]))
            count[i] = sure_n[i]
        elif len(cores) > 1:
            cut[int(i)] = (blob, _assign(blob, cores))
            count[i] = len(cores)
    start = np.ones(n, np.int64)
    start[1:] += np.cumsum(count)[:-1]
    lut = np.where(count == 1, start, 0).astype(np.int32)  # a blob cut in pieces: written below
    labels = np.take(lut, cc)
    split: list[tuple[int, tuple[int, int, int, int]]] = []
    for j, (blob, owner) in cut.items():
        x, y, w, h = (int(v) for v in stats[j, :4])
        sub = labels[y:y + h, x:x + w]
        sub[blob] = int(start[j]) + owner[blob]
        split.append((j, (x, y, w, h)))
    cut_label = np.zeros(int(start[-1] + count[-1]), bool)
    for j in cut:
        cut_label[start[j]:start[j] + count[j]] = True
    return Blobs(labels, dist, cc, split, cut_label)


def _sure_cores(prob: np.ndarray | None, mask: np.ndarray, cc: np.ndarray, n: int,
                core_prob: float, core_min_area: float) -> tuple[np.ndarray | None, np.ndarray]:
    """The model's sure cores: (H, W) int32 patch ids (0 none) and the count (n,) per blob.

    A patch is an 8-connected region of mask pixels with `prob >= core_prob` of at least
    `core_min_area` pixels; `cc` (H, W) numbers the mask's `n - 1` blobs, each patch lies in one.
    """
    per_blob = np.zeros(n, np.int64)
    if prob is None or core_prob > 1.0:
        return None, per_blob
    hi = ((prob >= core_prob) & (mask > 0)).astype(np.uint8)
    m, patches_mat, st, _ = cv2.connectedComponentsWithStats(hi, connectivity=8)
    big = st[:, cv2.CC_STAT_AREA] >= core_min_area
    big[0] = False
    if not big.any():
        return None, per_blob
    patches = np.asarray(patches_mat, np.int32)
    idx = np.flatnonzero(hi)
    blob_of = np.zeros(m, np.int64)
    blob_of[patches.ravel()[idx]] = cc.ravel()[idx]  # every pixel of a patch: the same blob
    per_blob += np.bincount(blob_of[big], minlength=n)
    if not big[1:].all():  # the small patches seed nothing
        patches = np.where(big[patches], patches, 0).astype(np.int32)
    return patches, per_blob


def _seeded(blob: np.ndarray, patches: np.ndarray) -> np.ndarray:
    """Owner index (H, W) int32 of each pixel of `blob`: the nearest of its sure patches.

    The patches of `blob` (ids in `patches`) are numbered by first appearance in raster order
    from 0; each pixel goes to the patch nearest to it (Euclidean, to the patch's edge), so the
    cut runs midway between the patches. Where the model's certainty falls off over the same
    width inside every colony's edge, that is where two colonies of any sizes touch; it does not
    wander with the noise of a flat or shallow seam, as a flood of the probability did.
    """
    src = blob & (patches > 0)
    ids = patches[src]  # raster order
    _, first = np.unique(ids, return_index=True)
    order = ids[np.sort(first)]
    seeds = np.zeros(int(patches.max()) + 1, np.int32)
    seeds[order] = np.arange(len(order), dtype=np.int32)
    _, near = cv2.distanceTransformWithLabels((~src).astype(np.uint8), cv2.DIST_L2, 5,
                                              labelType=cv2.DIST_LABEL_PIXEL)
    owner = seeds[ids][near - 1]  # DIST_LABEL_PIXEL numbers the source pixels in raster order
    return np.where(blob, owner, -1).astype(np.int32)


def _multi_core_candidates(dist: np.ndarray, cc: np.ndarray, area: np.ndarray,
                           min_radius_px: float) -> np.ndarray:
    """Which blobs (n,) bool may hold more than one core, by the test of :func:`_cores`.

    A blob qualifies when it is deep and large enough for :func:`_cores` and its marker
    candidates (pixels at least as deep as their 3x3 neighbours, at least `min_radius_px` and
    0.3 of the blob's depth) form two or more 8-connected groups. One 3x3 maximum filter over
    the whole frame finds them as :func:`_cores` does blob by blob: two blobs are never
    8-adjacent, so the filter at a blob pixel sees only that blob and background (depth 0).
    With a wider filter (min_radius_px >= 2) or a non-positive radius every blob large enough
    is a candidate.
    """
    n = len(area)
    big = area >= 4.8 * min_radius_px**2
    if min_radius_px <= 0 or max(3, 2 * int(min_radius_px) + 1) != 3:
        return big
    local = (dist >= cv2.dilate(dist, np.ones((3, 3), np.uint8))) & (dist >= min_radius_px)
    idx = np.flatnonzero(local)
    lab = cc.ravel()[idx]
    depth = dist.ravel()[idx]
    dmax = np.zeros(n, np.float64)
    np.maximum.at(dmax, lab, depth)
    # the threshold rounded to float32 before the comparison, as `d >= max(...)` in _cores does
    strong = depth >= np.maximum(min_radius_px, 0.3 * dmax[lab]).astype(np.float32)
    peaks = np.zeros(dist.shape, np.uint8)
    peaks.ravel()[idx[strong]] = 1
    m, groups = cv2.connectedComponents(peaks, connectivity=8)
    blob_of_group = np.zeros(m, np.int64)
    blob_of_group[groups.ravel()[idx[strong]]] = lab[strong]
    n_groups = np.bincount(blob_of_group[1:], minlength=n)
    return big & (dmax >= 2 * min_radius_px) & (n_groups >= 2)


def _assign(blob: np.ndarray, cores: list[tuple[float, float, float]]) -> np.ndarray:
    """Index (H, W) int32 of the core owning each pixel of `blob`: least distance / depth.

    Each core only competes within 4 depths of itself (a window, so a lawn of confluent growth
    with a thousand cores costs a thousand small windows, not a thousand whole-blob maps); the
    few pixels farther than that from every core go to the least distance / depth over all.
    """
    h, w = blob.shape
    best = np.full((h, w), np.inf)
    owner = np.full((h, w), -1, np.int32)
    for j, (cx, cy, depth) in enumerate(cores):
        r = int(4 * depth) + 2
        x0, x1 = max(0, int(cx) - r), min(w, int(cx) + r + 1)
        y0, y1 = max(0, int(cy) - r), min(h, int(cy) + r + 1)
        yy, xx = np.ogrid[y0:y1, x0:x1]
        sc = np.hypot(xx - cx, yy - cy) / depth
        win, own = best[y0:y1, x0:x1], owner[y0:y1, x0:x1]
        better = sc < win
        win[better] = sc[better]
        own[better] = j
    left_y, left_x = np.nonzero(blob & (owner < 0))
    if len(left_y):
        lbest = np.full(len(left_y), np.inf)
        for j, (cx, cy, depth) in enumerate(cores):
            sc = np.hypot(left_x - cx, left_y - cy) / depth
            better = sc < lbest
            lbest[better] = sc[better]
            owner[left_y[better], left_x[better]] = j
    return owner


def _cores(d: np.ndarray, blob: np.ndarray, area: int, min_radius_px: float, ridge: float = 0.7
           ) -> list[tuple[float, float, float]]:
    """Colony cores (x, y, depth) of one blob crop; d is its distance transform (H, W)."""
    dmax = float(d.max())
    if dmax < 2 * min_radius_px or area < 4.8 * min_radius_px**2:  # 30 px^2 at 2.5 px
        return []
    k = max(3, 2 * int(min_radius_px) + 1)
    peaks = (d >= cv2.dilate(d, np.ones((k, k), np.uint8))) & (d >= max(min_radius_px, 0.3 * dmax))
    nm, pl, _, cents = cv2.connectedComponentsWithStats(peaks.astype(np.uint8), connectivity=8)
    cores = [(float(cents[j][0]), float(cents[j][1]), float(d[pl == j].max()))
             for j in range(1, nm)]
    if len(cores) <= 1:
        return cores
    # union the cores joined by a deep ridge (lobes of one colony, not two colonies)
    parent = list(range(len(cores)))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    xyd = np.asarray(cores)
    apart = np.hypot(xyd[:, None, 0] - xyd[None, :, 0], xyd[:, None, 1] - xyd[None, :, 1])
    # only neighbours can be lobes of one colony: cores farther apart than 8 depths of the
    # deeper one are two colonies (and a lawn of a thousand cores needs no million line tests)
    near = apart <= 8 * np.maximum(xyd[:, None, 2], xyd[None, :, 2])
    pa, pb = np.nonzero(np.triu(near, 1))
    joined = _deep_lines(d, xyd, pa, pb, ridge)
    for a, b in zip(pa[joined].tolist(), pb[joined].tolist(), strict=True):
        parent[root(a)] = root(b)
    groups: dict[int, tuple[float, float, float]] = {}
    for a, c in enumerate(cores):
        r = root(a)
        if r not in groups or c[2] > groups[r][2]:
            groups[r] = c  # a merged group keeps its deepest core
    return list(groups.values())


def _deep_lines(d: np.ndarray, xyd: np.ndarray, pa: np.ndarray, pb: np.ndarray, ridge: float
                ) -> np.ndarray:
    """Whether the line from core pa[i] to core pb[i] stays >= `ridge` of the shallower's depth.

    d: depth map (H, W); xyd: cores (N, 3) as (x, y, depth). Each line is sampled at one point
    per pixel of its length (at least its two ends), rounded to the nearest pixel: the samples
    of ``np.linspace(0, 1, steps)`` along it, for all lines at once. Returns (P,) bool.
    """
    if len(pa) == 0:
        return np.zeros(0, bool)
    xa, ya, da = xyd[pa].T
    xb, yb, db = xyd[pb].T
    steps = np.maximum(2, np.hypot(xb - xa, yb - ya).astype(np.int64) + 1)
    first = np.cumsum(steps) - steps
    which = np.repeat(np.arange(len(pa)), steps)
    k = np.arange(int(steps.sum())) - first[which]
    t = k * (1.0 / (steps - 1))[which]
    t[first + steps - 1] = 1.0  # as linspace: the end exactly
    ry = np.round(ya[which] + t * (yb - ya)[which]).astype(int)
    rx = np.round(xa[which] + t * (xb - xa)[which]).astype(int)
    lowest = np.minimum.reduceat(d[ry, rx], first)
    return lowest >= ridge * np.minimum(da, db)
