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
    # ones with the shipped weights (pick precision 0.971 -> 0.987)
    min_pick_score: float = 0.8
    split_min_radius_px: float = 1.0  # touching colonies are split only above this size
    # two cores are one colony when the mask between them stays this deep (of the shallower)
    split_ridge: float = 0.85
    edge_margin_px: float = 2.0


@dataclass
class PostResult:
    """Output of :func:`postprocess`: instance labels (H, W) int32 and per-colony properties."""

    labels: np.ndarray
    colonies: list[ColonyProps] = field(default_factory=list)


def find_dish(image_rgb: np.ndarray, prob: np.ndarray | None = None,
              min_radius_frac: float = 0.15, min_held: float = 0.5) -> DishRegion | None:
    """Find the Petri dish as a large circle of edges; None when there is none.

    image_rgb: (H, W, 3) uint8. prob: optional colony probability (H', W') of the same image
    (any size): among the circles with rim support, the one holding most of the colony blobs
    (counted, not weighed: one large false blob outside the dish, a glove or a label, must not
    outvote the colonies inside) wins, so an inner reflection or a wall ring does not cut
    colonies off; a circle holding less than `min_held` of the blobs is no dish (in a close-up
    the rim may be out of the frame, and the best circle left is some ring across the agar:
    better no dish than half the colonies).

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
    theta = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    blobs = None
    if prob is not None:
        # colony blobs, one vote each (a large false blob, a glove or a label, outside the dish
        # must not outvote the colonies inside it), as centres in the small image's pixels
        _, _, stats, cents = cv2.connectedComponentsWithStats(
            (prob > 0.5).astype(np.uint8), connectivity=8)
        ps = np.array([sw / prob.shape[1], sh / prob.shape[0]])
        blobs = (cents[1:][stats[1:, cv2.CC_STAT_AREA] >= 4] + 0.5) * ps - 0.5
    best: tuple[float, float, float, float] | None = None
    for cx, cy, r in circles[0][:40]:
        xs = cx + r * np.cos(theta)
        ys = cy + r * np.sin(theta)
        inside = (xs >= 0) & (xs < sw - 0.5) & (ys >= 0) & (ys < sh - 0.5)
        visible = float(inside.mean())
        if visible < 0.4:
            continue
        support = float(edges[np.round(ys[inside]).astype(int),
                              np.round(xs[inside]).astype(int)].mean() / 255.0)
        if support < 0.3:
            continue
        key = support * visible**0.5
        if blobs is not None and len(blobs):
            held = float(np.mean((blobs[:, 0] - cx) ** 2 + (blobs[:, 1] - cy) ** 2 <= r * r))
            if held < min_held:
                continue  # a ring inside the dish (a close-up whose rim leaves the frame)
            key *= held**2
        if best is None or key > best[3]:
            best = (float(cx), float(cy), float(r), key)
    if best is None:
        return None
    cx, cy, r, _ = best
    return DishRegion(u=cx / s, v=cy / s, radius_px=0.98 * r / s)


def _split_touching(mask: np.ndarray, min_radius_px: float, min_area_px: float = 0.0,
                    ridge: float = 0.7) -> np.ndarray:
    """Instance labels (H, W) int32 from a binary mask (H, W) uint8 {0,1}, touching discs split.

    Markers are the local maxima of the distance transform (colony cores at least
    `min_radius_px` deep and at least 0.3 of the deepest point of their blob). Two markers are
    one colony when the straight line between them stays deep (>= `ridge` of the shallower core):
    that is a lobe, not a neck. Each pixel of a blob with several colonies goes to the core
    with the smallest distance / core depth, which for touching discs cuts through the point
    where they touch. Blobs smaller than `min_area_px` are dropped (specks).
    """
    n, cc, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    labels = np.zeros(mask.shape, np.int32)
    if n <= 1:
        return labels
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    next_label = 1
    for i in range(1, n):
        x, y, w, h, area = (int(v) for v in stats[i])
        if area < min_area_px:
            continue
        blob = cc[y:y + h, x:x + w] == i
        sub = labels[y:y + h, x:x + w]
        cores = _cores(dist[y:y + h, x:x + w] * blob, blob, int(area), min_radius_px, ridge)
        if len(cores) <= 1:
            sub[blob] = next_label
            next_label += 1
            continue
        owner = _assign(blob, cores)
        sub[blob] = next_label + owner[blob]
        next_label += len(cores)
    return labels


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
    for a, b in zip(*np.nonzero(np.triu(near, 1)), strict=True):
        (xa, ya, da), (xb, yb, db) = cores[int(a)], cores[int(b)]
        steps = max(2, int(math.hypot(xb - xa, yb - ya)) + 1)
        t = np.linspace(0, 1, steps)
        ry = np.round(ya + t * (yb - ya)).astype(int)
        rx = np.round(xa + t * (xb - xa)).astype(int)
        if float(d[ry, rx].min()) >= ridge * min(da, db):
            parent[root(int(a))] = root(int(b))
    groups: dict[int, tuple[float, float, float]] = {}
    for a, c in enumerate(cores):
        r = root(a)
        if r not in groups or c[2] > groups[r][2]:
            groups[r] = c  # a merged group keeps its deepest core
    return list(groups.values())


def _contact_free_depth(labels: np.ndarray) -> np.ndarray:
    """Distance [px] (H, W) float32 from each colony pixel to the edge of its own colony.

    Pixels where a colony touches another colony count as edge, as the background does.
    """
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
    from scipy import ndimage

    if cfg.strategy not in ("inscribed", "centroid"):
        raise ValueError(f"unknown pick strategy {cfg.strategy!r}")
    mask = (prob >= cfg.threshold).astype(np.uint8)
    if dish is not None:
        mask &= dish.mask(mask.shape)
    labels = _split_touching(mask, cfg.split_min_radius_px, cfg.min_detect_area_px,
                             cfg.split_ridge)
    n = int(labels.max())
    if n == 0:
        return PostResult(labels=labels, colonies=[])
    area = np.bincount(labels.ravel(), minlength=n + 1).astype(np.float64)
    keep = area >= cfg.min_detect_area_px
    if cfg.min_score > 0:  # blobs the model is unsure of as a whole are not colonies
        mean_p = np.bincount(labels.ravel(), weights=prob.ravel(), minlength=n + 1) / np.maximum(
            area, 1.0)
        keep &= mean_p >= cfg.min_score
    keep[0] = False
    if not keep[1:].all():  # split pieces under the floors: drop, renumber
        remap = np.zeros(n + 1, np.int32)
        remap[keep] = np.arange(1, int(keep.sum()) + 1, dtype=np.int32)
        labels = remap[labels]
        n = int(labels.max())
        if n == 0:
            return PostResult(labels=labels, colonies=[])
        area = np.bincount(labels.ravel(), minlength=n + 1).astype(np.float64)
    h, w = labels.shape
    # statistics over the foreground pixels only (a few % of the frame)
    fg = np.flatnonzero(labels.ravel())
    lab = labels.ravel()[fg]
    ys, xs = np.divmod(fg, w)
    safe = np.maximum(area, 1.0)
    cx = np.bincount(lab, weights=xs, minlength=n + 1) / safe
    cy = np.bincount(lab, weights=ys, minlength=n + 1) / safe
    px_rgb = image_rgb.reshape(-1, 3)[fg].astype(np.float64)
    rgb = [np.bincount(lab, weights=px_rgb[:, j], minlength=n + 1) / safe for j in range(3)]
    score = np.bincount(lab, weights=prob.ravel()[fg], minlength=n + 1) / safe
    depth_map = _contact_free_depth(labels)
    index = np.arange(1, n + 1)
    if cfg.strategy == "inscribed":
        # per label, the deepest pixel (ties: the first in raster order)
        order = np.lexsort((-depth_map.ravel()[fg], lab))
        first = order[np.r_[0, np.flatnonzero(np.diff(lab[order])) + 1]]
        px_of = np.zeros(n + 1, np.int64)
        px_of[lab[first]] = fg[first]
        picks = [(float(px_of[i] % w), float(px_of[i] // w)) for i in index]
    else:
        picks = [(float(cx[i]), float(cy[i])) for i in index]
    objs = ndimage.find_objects(labels, max_label=n)
    colonies: list[ColonyProps] = []
    for i in index:
        sl = objs[i - 1]
        if sl is None:
            continue
        px, py = picks[i - 1]
        iy, ix = min(max(round(py), 0), h - 1), min(max(round(px), 0), w - 1)
        depth = float(depth_map[iy, ix]) if labels[iy, ix] == i else 0.0
        y0, y1, x0, x1 = sl[0].start, sl[0].stop, sl[1].start, sl[1].stop
        blob = (labels[y0:y1, x0:x1] == i).astype(np.uint8)
        colonies.append(ColonyProps(
            id=int(i),
            centroid=(float(cx[i]), float(cy[i])),
            pick=(px, py),
            area_px=float(area[i]),
            bbox=(int(x0), int(y0), int(x1 - x0), int(y1 - y0)),
            circularity=circularity(blob),
            mean_rgb=(float(rgb[0][i]), float(rgb[1][i]), float(rgb[2][i])),
            score=float(score[i]),
            inscribed_radius_px=depth,
        ))
    _neighbours(labels, colonies, cfg.isolation_px)
    for c in colonies:
        c.reject_reason = _reject_reason(c, cfg, dish, (h, w))
        c.pickable = c.reject_reason is None
    return PostResult(labels=labels, colonies=colonies)


def circularity(blob: np.ndarray) -> float:
    """4*pi*area/perimeter^2 of a binary blob (H, W) uint8, 1 for a disc, clipped to [0, 1].

    The perimeter is that of the outer contour smoothed by a 5-point moving average (a raw pixel
    staircase overestimates it by ~10 %), plus pi for the half pixel all round.
    """
    cnts, _ = cv2.findContours(blob, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    perim = 0.0
    for c in cnts:
        pts = c[:, 0, :].astype(np.float32)
        if len(pts) >= 5:
            ext = np.concatenate([pts[-2:], pts, pts[:2]])
            pts = np.stack([np.convolve(ext[:, j], np.ones(5) / 5, "valid") for j in (0, 1)], 1)
        perim += cv2.arcLength(pts.reshape(-1, 1, 2).astype(np.float32), True)
    area = float(blob.sum())
    return float(min(1.0, 4 * math.pi * area / max(perim + math.pi, 1e-6) ** 2))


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
