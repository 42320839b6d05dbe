"""From a colony probability map to colony instances, pick points and pickability.

Everything here works in the pixels of the original image (the `image` frame: origin top-left,
u right, v down). Pure numpy/OpenCV functions, no model.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DishRegion:
    """The usable agar disc: centre (u, v) and radius, in pixels."""

    u: float
    v: float
    radius_px: float

    def mask(self, shape: tuple[int, int]) -> np.ndarray:
        """Binary mask (H, W) uint8 {0, 1} of the disc for an image of `shape` (H, W)."""
        out = np.zeros(shape, np.uint8)
        cv2.circle(out, (round(self.u), round(self.v)), max(1, round(self.radius_px)), 1, -1)
        return out


@dataclass
class ColonyProps:
    """Measurements of one colony instance (pixels of the original image)."""

    id: int
    centroid: tuple[float, float]
    pick: tuple[float, float]
    area_px: float
    bbox: tuple[int, int, int, int]
    circularity: float
    mean_rgb: tuple[float, float, float]
    score: float
    inscribed_radius_px: float
    nearest_neighbour_px: float | None = None
    pickable: bool = True
    reject_reason: str | None = None


@dataclass(frozen=True)
class PostConfig:
    """Parameters of :func:`postprocess` (pixel units refer to the original image)."""

    threshold: float = 0.5
    strategy: str = "inscribed"
    min_detect_area_px: float = 4.0  # below this a blob is noise, not a colony
    min_score: float = 0.0  # mean probability a blob needs to be a colony at all
    min_area_px: float = 12.0
    max_area_px: float | None = None
    min_circularity: float = 0.55
    isolation_px: float = 6.0
    # a colony the model is unsure of (mean probability) is reported but not picked: on held-out
    # renders (seed 13) 0.8 kept 85 % of the correct pickable detections and 38 % of the wrong
    # ones with the weights then shipped (pick precision 0.971 -> 0.987)
    min_pick_score: float = 0.8
    split_min_radius_px: float = 1.0  # touching colonies are split only above this size
    # two cores are one colony when the mask between them stays this deep (of the shallower)
    split_ridge: float = 0.85
    # the model's own cores: a blob holding two or more separate patches this sure (of at least
    # split_core_min_area_px each) is cut midway between them (each pixel to its nearest); above 1:
    # off. On the selection sets (the 28 real tiles of the training split's validation part, 60
    # renders of seed 13) with the stage-4 weights, 0.97 split most of the real clusters the
    # mask's shape leaves whole: tiles R 0.815 -> 0.898, P 0.911 -> 0.903; renders F1 0.825 ->
    # 0.843, IoU unchanged (0.98: tiles R 0.895, P 0.897). The best level follows the model's
    # calibration: with the weights before these, 0.98 was best
    split_core_prob: float = 0.97
    split_core_min_area_px: float = 4.0
    edge_margin_px: float = 2.0


@dataclass
class PostResult:
    """Output of :func:`postprocess`: instance labels (H, W) int32 and per-colony properties."""

    labels: np.ndarray
    colonies: list[ColonyProps] = field(default_factory=list)


def find_dish(image_rgb: np.ndarray, prob: np.ndarray | None = None,
              min_radius_frac: float = 0.15, min_held: float = 0.5, near: float = 1.5,
              min_near_held: float = 0.9) -> DishRegion | None:
    """Find the Petri dish as a large circle of edges; None when there is none.

    image_rgb: (H, W, 3) uint8. prob: optional colony probability (H', W') of the same image
    (any size): among the circles with rim support, the one holding most of the colony blobs
    (counted, not weighed: one large false blob outside the dish, a glove or a label, must not
    outvote the colonies inside) wins, so an inner reflection or a wall ring does not cut
    colonies off; a circle holding less than `min_held` of the blobs is no dish (in a close-up
    the rim may be out of the frame, and the best circle left is some ring across the agar:
    better no dish than half the colonies). Nor is one holding less than `min_near_held` of the
    blobs within `near` radii of its centre: colonies just past a ring show that the agar goes
    on there, while clutter far out on the bench does not count against the rim. On the held-out
    renders (seed 2) the second test lifted IoU 0.7205 -> 0.7271 (seed 13: 0.7290 -> 0.7315),
    and of the 34 real `Original_img` plates it changed one, a close-up (24.Rhodobacter) whose
    inner ring had cut off 52 of its 218 colonies.

    Candidates are Hough circles on a blurred copy scaled to 128 px on the long side (the blur
    removes colony edges, the rim stays). A candidate needs at least 40 % of its circumference
    inside the frame and edge support on at least 30 % of that, so a blank frame or a frame of
    clutter gives None. The returned radius is shrunk by 2 % to leave out the rim and the wall,
    where reflections look like colonies.
    """
    h, w = image_rgb.shape[:2]
    s = 128.0 / max(h, w)
    small = cv2.resize(image_rgb, (max(1, round(w * s)), max(1, round(h * s))),
                       interpolation=cv2.INTER_AREA)
    gray = cv2.GaussianBlur(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY), (0, 0), 2.0)
    sh, sw = gray.shape
    circles = cv2.HoughCircles(gray, cv2.HOUGH_GRADIENT, dp=1, minDist=2, param1=50, param2=18,
                               minRadius=max(4, int(min_radius_frac * min(sh, sw))),
                               maxRadius=int(0.75 * max(sh, sw)))
    if circles is None:
        return None
    edges = cv2.dilate(cv2.Canny(gray, 25, 50), np.ones((3, 3), np.uint8))
    blobs = None
    if prob is not None:
        # colony blobs, one vote each (a large false blob, a glove or a label, outside the dish
        # must not outvote the colonies inside it), as centres in the small image's pixels;
        # labelled in the bounding box of the mask, which is all the labelling needs
        m = (prob > 0.5).astype(np.uint8)
        bx, by, bw, bh = cv2.boundingRect(m)
        blobs = np.zeros((0, 2))
        if bw:
            _, _, stats, cents = cv2.connectedComponentsWithStats(m[by:by + bh, bx:bx + bw],
                                                                  connectivity=8)
            ps = np.array([sw / prob.shape[1], sh / prob.shape[0]])
            blobs = (cents[1:][stats[1:, cv2.CC_STAT_AREA] >= 4] + (bx, by) + 0.5) * ps - 0.5
    # all candidates at once: (K, 360) points of each circle
    cx, cy, r = (circles[0][:40, j][:, None] for j in range(3))
    theta = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    xs = cx + r * np.cos(theta)
    ys = cy + r * np.sin(theta)
    inside = (xs >= 0) & (xs < sw - 0.5) & (ys >= 0) & (ys < sh - 0.5)
    n_in = inside.sum(1)
    visible = n_in / inside.shape[1]
    on_edge = edges[np.where(inside, np.round(ys), 0).astype(int),
                    np.where(inside, np.round(xs), 0).astype(int)]
    support = np.where(inside, on_edge, 0).sum(1) / np.maximum(n_in, 1) / 255.0
    ok = (visible >= 0.4) & (support >= 0.3)
    key = support * visible**0.5
    if blobs is not None and len(blobs):
        d2 = (blobs[None, :, 0] - cx) ** 2 + (blobs[None, :, 1] - cy) ** 2
        within = d2 <= r * r
        held = within.mean(1)
        ok &= held >= min_held  # below: a ring inside the dish (a close-up, rim out of frame)
        ok &= within.sum(1) >= min_near_held * (d2 <= (near * r) ** 2).sum(1)
        key = key * held**2
    if not ok.any():
        return None
    k = int(np.argmax(np.where(ok, key, -np.inf)))
    return DishRegion(u=float(cx[k, 0]) / s, v=float(cy[k, 0]) / s,
                      radius_px=0.98 * float(r[k, 0]) / s)


@dataclass
class _Blobs:
    """The connected blobs of a mask and their split into colonies (see :func:`_split_touching`)."""

    labels: np.ndarray  # (H, W) int32 colony labels, 0 background
    dist: np.ndarray  # (H, W) float32 distance transform of the mask
    comp: np.ndarray  # (H, W) int32 connected components of the mask (8-connectivity)
    split: list[tuple[int, tuple[int, int, int, int]]]  # (component, bbox) cut into colonies
    cut: np.ndarray  # (labels made + 1,) bool: the label is a piece of a blob cut in several


def _split_touching(mask: np.ndarray, min_radius_px: float, min_area_px: float = 0.0,
                    ridge: float = 0.7, prob: np.ndarray | None = None, core_prob: float = 2.0,
                    core_min_area: float = 4.0) -> _Blobs:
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
        return _Blobs(np.zeros(mask.shape, np.int32), dist, cc, [], np.zeros(1, bool))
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
    return _Blobs(labels, dist, cc, split, cut_label)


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


def _contact_free_depth(labels: np.ndarray, blobs: _Blobs) -> np.ndarray:
    """Distance [px] (H, W) float32 from each colony pixel to the edge of its own colony, + 1.

    Pixels where a colony touches another colony count as edge, as the background does.
    `blobs` is the split that made `labels` (pieces dropped since are allowed): only the blobs cut
    into several colonies are measured here, elsewhere a colony's nearest edge pixel is
    background, whose distance the mask's distance transform already holds.
    """
    depth = np.where(labels > 0, blobs.dist + np.float32(1), np.float32(0)).astype(np.float32)
    h, w = labels.shape
    for i, (x, y, bw, bh) in blobs.split:
        x0, y0, x1, y1 = max(0, x - 1), max(0, y - 1), min(w, x + bw + 1), min(h, y + bh + 1)
        own = blobs.comp[y0:y1, x0:x1] == i
        sub = _contact_depth_full(np.where(own, labels[y0:y1, x0:x1], 0))
        win = depth[y0:y1, x0:x1]
        win[own] = sub[own]
    return depth


def _contact_depth_full(labels: np.ndarray) -> np.ndarray:
    """:func:`_contact_free_depth` measured on every pixel of `labels` (H, W) int32."""
    lf = labels.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    big = np.float32(labels.max() + 1)
    lmax = cv2.dilate(lf, k)
    lmin = cv2.erode(np.where(labels > 0, lf, big), k)
    inner = (labels > 0) & (lmax <= lf) & (lmin >= lf)
    return cv2.distanceTransform(inner.astype(np.uint8), cv2.DIST_L2, 5) + inner


def postprocess(prob: np.ndarray, image_rgb: np.ndarray, cfg: PostConfig,
                dish: DishRegion | None = None) -> PostResult:
    """Colony instances and their properties from a probability map.

    prob: (H, W) float32 in [0, 1], the same size as `image_rgb` (H, W, 3) uint8.
    dish: when given, mask pixels outside it are ignored, and colonies within
    `edge_margin_px` of its edge are flagged unpickable ("edge").
    Returns labels (H, W) int32 (0 background, 1..N colonies, numbered as in `colonies`).
    """
    if cfg.strategy not in ("inscribed", "centroid"):
        raise ValueError(f"unknown pick strategy {cfg.strategy!r}")
    if image_rgb.shape != (*prob.shape[:2], 3) or prob.ndim != 2:
        raise ValueError(f"need an (H, W, 3) image for an (H, W) probability map, got "
                         f"{image_rgb.shape} and {prob.shape}")
    mask = (prob >= cfg.threshold).astype(np.uint8)
    if dish is not None:
        mask &= dish.mask(mask.shape)
    h, w = mask.shape
    full = np.zeros((h, w), np.int32)
    x, y, bw, bh = cv2.boundingRect(mask)
    if bw == 0:
        return PostResult(labels=full, colonies=[])
    # the work is done in the mask's bounding box, grown by a margin of background so that
    # distances to the edge come out as in the whole frame, its corner on even coordinates so
    # that OpenCV's 2x2-block labelling numbers the blobs as in the whole frame
    x0, y0 = max(0, x - 2) & ~1, max(0, y - 2) & ~1
    win = (slice(y0, min(h, y + bh + 2)), slice(x0, min(w, x + bw + 2)))
    labels, colonies = _colonies(np.ascontiguousarray(prob[win]),
                                 np.ascontiguousarray(image_rgb[win]), mask[win].copy(), cfg,
                                 (x0, y0))
    full[win] = labels
    _neighbours(full, colonies, cfg.isolation_px)
    for c in colonies:
        c.reject_reason = _reject_reason(c, cfg, dish, (h, w))
        c.pickable = c.reject_reason is None
    return PostResult(labels=full, colonies=colonies)


def _colonies(prob: np.ndarray, image_rgb: np.ndarray, mask: np.ndarray, cfg: PostConfig,
              origin: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, list[ColonyProps]]:
    """Labels (H, W) int32 and the measured colonies of a thresholded `mask` (H, W) uint8.

    The arrays are a window of the frame whose corner is `origin` (u, v): the colonies'
    positions (centroid, pick, bbox) are given in the frame's pixels, the labels in the window.
    """
    blobs = _split_touching(mask, cfg.split_min_radius_px, cfg.min_detect_area_px,
                            cfg.split_ridge, prob, cfg.split_core_prob,
                            cfg.split_core_min_area_px)
    labels = blobs.labels
    n = int(labels.max())
    if n == 0:
        return labels, []
    blobs.cut = blobs.cut[:n + 1]  # a last core that won no pixel left no label
    h, w = labels.shape
    ou, ov = origin
    # statistics over the foreground pixels only (a few % of the frame)
    fg = np.flatnonzero(labels.ravel())
    lab = labels.ravel()[fg]
    area = np.bincount(lab, minlength=n + 1).astype(np.float64)
    keep = area >= cfg.min_detect_area_px
    if cfg.min_score > 0:  # blobs the model is unsure of as a whole are not colonies
        mean_p = np.bincount(lab, weights=prob.ravel()[fg], minlength=n + 1) / np.maximum(
            area, 1.0)
        keep &= mean_p >= cfg.min_score
    keep[0] = False
    if not keep[1:].all():  # split pieces under the floors: drop, renumber
        remap = np.zeros(n + 1, np.int32)
        remap[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
        labels = remap[labels]
        n = int(keep.sum())
        if n == 0:
            return labels, []
        lab = remap[lab]
        fg, lab = fg[lab > 0], lab[lab > 0]
        blobs.cut = np.r_[False, blobs.cut[keep]]
        area = np.bincount(lab, minlength=n + 1).astype(np.float64)
    ys, xs = np.divmod(fg, w)
    us, vs = xs + ou, ys + ov  # in the frame
    safe = np.maximum(area, 1.0)
    cx = np.bincount(lab, weights=us, minlength=n + 1) / safe
    cy = np.bincount(lab, weights=vs, minlength=n + 1) / safe
    px_rgb = image_rgb.reshape(-1, 3)[fg].astype(np.float64)
    rgb = [np.bincount(lab, weights=px_rgb[:, j], minlength=n + 1) / safe for j in range(3)]
    score = np.bincount(lab, weights=prob.ravel()[fg], minlength=n + 1) / safe
    depth_map = _contact_free_depth(labels, blobs)
    # foreground pixels grouped by label; for "inscribed", deepest first (ties: raster order)
    order = (np.lexsort((-depth_map.ravel()[fg], lab)) if cfg.strategy == "inscribed"
             else np.argsort(lab, kind="stable"))
    starts = np.r_[0, np.flatnonzero(np.diff(lab[order])) + 1]
    present = lab[order[starts]]  # labels with pixels, ascending
    x0 = np.minimum.reduceat(xs[order], starts)
    x1 = np.maximum.reduceat(xs[order], starts) + 1
    y0 = np.minimum.reduceat(ys[order], starts)
    y1 = np.maximum.reduceat(ys[order], starts) + 1
    if cfg.strategy == "inscribed":
        deepest = order[starts]
        picks = np.stack([us[deepest], vs[deepest]], 1).astype(np.float64)
    else:
        picks = np.stack([cx[present], cy[present]], 1)
    perim = _label_perimeters(labels, blobs, present, x0, y0, x1, y1)
    colonies: list[ColonyProps] = []
    for k, i in enumerate(present.tolist()):
        px, py = float(picks[k, 0]), float(picks[k, 1])
        iy = min(max(round(py) - ov, 0), h - 1)
        ix = min(max(round(px) - ou, 0), w - 1)
        depth = float(depth_map[iy, ix]) if labels[iy, ix] == i else 0.0
        colonies.append(ColonyProps(
            id=int(i),
            centroid=(float(cx[i]), float(cy[i])),
            pick=(px, py),
            area_px=float(area[i]),
            bbox=(int(x0[k]) + ou, int(y0[k]) + ov, int(x1[k] - x0[k]), int(y1[k] - y0[k])),
            circularity=_circularity(float(area[i]), float(perim[k])),
            mean_rgb=(float(rgb[0][i]), float(rgb[1][i]), float(rgb[2][i])),
            score=float(score[i]),
            inscribed_radius_px=depth,
        ))
    return labels, colonies


def circularity(blob: np.ndarray) -> float:
    """4*pi*area/perimeter^2 of a binary blob (H, W) uint8, 1 for a disc, clipped to [0, 1].

    The perimeter is that of the outer contour smoothed by a 5-point moving average (a raw pixel
    staircase overestimates it by ~10 %), plus pi for the half pixel all round.
    """
    cnts, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return _circularity(float(blob.sum()), float(_perimeters([c[:, 0, :] for c in cnts]).sum()))


def _circularity(area: float, perimeter: float) -> float:
    return float(min(1.0, 4 * math.pi * area / max(perimeter + math.pi, 1e-6) ** 2))


def _perimeters(contours: list[np.ndarray], origins: np.ndarray | None = None) -> np.ndarray:
    """Lengths (K,) of closed contours, each (L, 2) points, smoothed as :func:`circularity` says.

    A contour of 5 points or more is smoothed by a cyclic 5-point moving average; all K in one
    vectorised pass, in float32 steps summed in float64 from the closing step on, as
    ``cv2.arcLength`` measures. `origins` (K, 2): each contour's points are taken relative to
    its origin first (float32 steps depend on where the points lie).
    """
    if not contours:
        return np.zeros(0)
    lengths = np.array([len(c) for c in contours])
    pts = np.concatenate(contours).astype(np.float64)
    which = np.repeat(np.arange(len(contours)), lengths)
    if origins is not None:
        pts -= origins[which]
    base = np.repeat(np.cumsum(lengths) - lengths, lengths)
    size = lengths[which]
    j = np.arange(len(pts)) - base
    smooth = pts.copy()
    long = size >= 5
    if long.any():
        acc = np.zeros_like(pts)
        for t in (-2, -1, 0, 1, 2):
            acc += pts[base + (j + t) % size]
        smooth[long] = acc[long] / 5
    p32 = smooth.astype(np.float32)
    step = p32 - p32[base + (j - 1) % size]  # from the previous point, the last one for the first
    seg = np.sqrt(step[:, 0] * step[:, 0] + step[:, 1] * step[:, 1])
    return np.bincount(which, weights=seg, minlength=len(contours))


def _label_perimeters(labels: np.ndarray, blobs: _Blobs, present: np.ndarray, x0: np.ndarray,
                      y0: np.ndarray, x1: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """Smoothed outer perimeter (K,) of each label in `present` (bboxes x0:x1, y0:y1).

    A colony that is a blob of its own has one outer contour in the whole frame's mask (the
    frame's top-level contours, as blobs are never 8-adjacent); the colonies cut from one blob
    are traced one by one in their boxes. Each contour is taken relative to its colony's box, as
    :func:`circularity` of the box would.
    """
    pos = np.full(len(blobs.cut), -1, np.int64)
    pos[present] = np.arange(len(present))
    contours: list[np.ndarray] = []
    owner: list[int] = []
    cnts, hier = cv2.findContours((labels > 0).astype(np.uint8), cv2.RETR_CCOMP,
                                  cv2.CHAIN_APPROX_NONE)
    if cnts:
        firsts = np.array([c[0, 0] for c in cnts])
        of = labels[firsts[:, 1], firsts[:, 0]]
        take = (hier[0][:, 3] == -1) & ~blobs.cut[of]  # not a hole's edge, not a cut piece
        for j in np.flatnonzero(take).tolist():
            contours.append(cnts[j][:, 0, :])
            owner.append(int(pos[of[j]]))
    for i in np.flatnonzero(blobs.cut[present]):
        k = int(i)
        blob = (labels[y0[k]:y1[k], x0[k]:x1[k]] == present[k]).astype(np.uint8)
        cs, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE,
                                 offset=(int(x0[k]), int(y0[k])))
        contours += [c[:, 0, :] for c in cs]
        owner += [k] * len(cs)
    own = np.array(owner, np.int64)
    origin = np.stack([x0, y0], 1)[own] if len(own) else np.zeros((0, 2))
    per = _perimeters(contours, origin)
    return np.bincount(own, weights=per, minlength=len(present))


def _neighbours(labels: np.ndarray, colonies: list[ColonyProps], radius_px: float) -> None:
    """Set each colony's edge-to-edge distance to the nearest other colony within reach.

    Only neighbours within max(radius_px, 1) * 2 px are looked for; farther ones leave None.
    """
    reach = math.ceil(max(radius_px, 1.0) * 2) + 1
    h, w = labels.shape
    if len(colonies) < 2:
        return
    bb = np.array([c.bbox for c in colonies], np.int64)
    x0s, y0s = bb[:, 0] - reach, bb[:, 1] - reach
    x1s, y1s = bb[:, 0] + bb[:, 2] + reach, bb[:, 1] + bb[:, 3] + reach
    # a neighbour is only possible where the grown boxes overlap another box
    near = ((x0s[:, None] < bb[None, :, 0] + bb[None, :, 2]) & (bb[None, :, 0] < x1s[:, None])
            & (y0s[:, None] < bb[None, :, 1] + bb[None, :, 3]) & (bb[None, :, 1] < y1s[:, None]))
    np.fill_diagonal(near, False)
    for j in np.nonzero(near.any(axis=1))[0]:
        c = colonies[int(j)]
        x, y, bw, bh = c.bbox
        x0, y0 = max(0, x - reach), max(0, y - reach)
        x1, y1 = min(w, x + bw + reach), min(h, y + bh + reach)
        win = labels[y0:y1, x0:x1]
        others = (win > 0) & (win != c.id)
        if not others.any():
            continue
        d = cv2.distanceTransform((~others).astype(np.uint8), cv2.DIST_L2, 5)
        own = win == c.id
        gap = float(d[own].min()) - 1.0  # pixel centres one apart touch: gap 0
        if gap <= reach:
            c.nearest_neighbour_px = max(0.0, gap)


def _reject_reason(c: ColonyProps, cfg: PostConfig, dish: DishRegion | None,
                   shape: tuple[int, int]) -> str | None:
    """The first filter a colony fails, or None when it is pickable."""
    if c.area_px < cfg.min_area_px:
        return "area_small"
    if cfg.max_area_px is not None and c.area_px > cfg.max_area_px:
        return "area_large"
    if c.circularity < cfg.min_circularity:
        return "circularity"
    if c.nearest_neighbour_px is not None and c.nearest_neighbour_px < cfg.isolation_px:
        return "isolation"
    if c.score < cfg.min_pick_score:
        return "low_score"
    x, y, bw, bh = c.bbox
    h, w = shape
    if x <= 0 or y <= 0 or x + bw >= w or y + bh >= h:
        return "edge"
    if dish is not None:
        far = max(math.hypot(px - dish.u, py - dish.v)
                  for px, py in ((x, y), (x + bw, y), (x, y + bh), (x + bw, y + bh)))
        r_out = math.hypot(c.centroid[0] - dish.u, c.centroid[1] - dish.v) + math.sqrt(
            c.area_px / math.pi)
        if min(far, r_out) > dish.radius_px - cfg.edge_margin_px:
            return "edge"
    return None


def overlay(image_rgb: np.ndarray, result: PostResult, dish: DishRegion | None = None
            ) -> np.ndarray:
    """The paper's figure: mask tinted over the image, green circles at pickable pick points.

    Unpickable colonies get a small red cross at their pick point; the dish edge is drawn in
    blue. Returns an RGB uint8 image (H, W, 3).
    """
    out = image_rgb.copy()
    m = result.labels > 0
    tint = np.array([255, 0, 255], np.float32)
    out[m] = (0.55 * out[m] + 0.45 * tint).astype(np.uint8)
    scale = max(1, round(max(out.shape[:2]) / 640))
    if dish is not None:
        cv2.circle(out, (round(dish.u), round(dish.v)), round(dish.radius_px), (0, 128, 255),
                   scale)
    for c in result.colonies:
        p = (round(c.pick[0]), round(c.pick[1]))
        if c.pickable:
            r = max(3, round(c.inscribed_radius_px))
            cv2.circle(out, p, r, (0, 255, 0), scale)
        else:
            cv2.drawMarker(out, p, (255, 0, 0), cv2.MARKER_CROSS, 4 + 2 * scale, 1)
    return out
