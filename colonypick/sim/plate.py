"""Procedural Petri-dish renderer with exact colony masks and instance labels.

Three stages, so the same code serves the synthetic dataset and the simulated camera:

1. A `PlateSpec` (dish, agar, colonies, marker writing, condensation; lengths in metres in the
   plate's own frame: origin at the dish centre, x and y in the agar plane) is drawn by
   `render_texture` into a top-down `PlateTexture`: premultiplied RGB, coverage alpha and a uint16
   instance label image (colony i of `spec.colonies` has label i + 1), sampled at `px_per_m`.
2. `render_view` looks at that textured plane through a `PinholeCamera`: each pixel's ray, lens
   distortion removed (solved on a grid every 8 px and interpolated, < 0.05 px), meets the plane,
   and the texture is sampled there; the result is composited over a background: float RGB in
   [0, 1] plus the instance label each pixel sees.
3. `photometric` adds what a phone or USB camera adds: uneven light, glare, colour cast, blur,
   sensor noise and JPEG artefacts.

Colours are RGB floats in [0, 1]. The only colonypick import is the framework's geometry
(`colonypick.services.common.geometry`, the camera model); no service is imported.
"""

# Matrix and image-size names (R, T, K, H, W) follow the maths and OpenCV.
# ruff: noqa: N803, N806

from __future__ import annotations

import logging
import math
import random
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from colonypick.services.common.geometry import PinholeCamera

logger = logging.getLogger(__name__)

RGB = tuple[float, float, float]
F32 = NDArray[np.float32]
AgarKind = Literal["lab", "homemade"]
ShapeKind = Literal["round", "irregular", "lobed"]


XGAL_BLUE: RGB = (0.30, 0.45, 0.72)
"""Body colour of a blue colony on an X-gal plate (lacZ intact: X-gal cleaved to indigo)."""
XGAL_BLUE_CENTRE: RGB = (0.18, 0.30, 0.58)
"""Its darker centre, where the colony is oldest and thickest."""
XGAL_WHITE: RGB = (0.95, 0.93, 0.86)
"""Body colour of a white colony on an X-gal plate (the insert broke lacZ: the ones to pick)."""


# --------------------------------------------------------------------------------------------
# description
# --------------------------------------------------------------------------------------------
@dataclass
class ColonySpec:
    """One colony on the agar, in the plate frame.

    Attributes:
        x_m, y_m: centre [m] relative to the dish centre.
        radius_m: mean radius [m] (a 0.3 to 8 mm diameter colony has 0.15e-3 to 4e-3).
        shape: `round` (nearly circular), `irregular` (wavy edge) or `lobed` (non-convex lobes).
        irregularity: relative amplitude of the outline's harmonics (0 = circle).
        shape_seed: seed of the harmonics' phases and mix.
        color: RGB in [0, 1] of the colony body.
        opacity: 0 (invisible) to 1 (fully opaque); translucent colonies let the agar through.
        edge_color: RGB of the margin (None = a shade of `color`).
        center_color: RGB of a central spot (umbo, "fried egg"), None = none.
        center_size: radius of that spot as a fraction of the colony radius.
        dome: 0 (flat) to 1 (high dome): how much shading and highlight it shows.
        gloss: strength of the specular highlight, 0 to 1.
        halo: width of a diffuse zone around the colony as a fraction of its radius (0 = none).
        halo_color: RGB of that zone (None = a lighter agar).
    """

    x_m: float
    y_m: float
    radius_m: float
    shape: ShapeKind = "round"
    irregularity: float = 0.0
    shape_seed: int = 0
    color: RGB = (0.92, 0.9, 0.82)
    opacity: float = 0.95
    edge_color: RGB | None = None
    center_color: RGB | None = None
    center_size: float = 0.35
    dome: float = 0.6
    gloss: float = 0.3
    halo: float = 0.0
    halo_color: RGB | None = None
    _harm: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None = field(
        default=None, init=False, repr=False, compare=False
    )
    _harm_key: tuple[str, float, int] | None = field(
        default=None, init=False, repr=False, compare=False
    )

    def harmonics(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Outline harmonics (orders k, amplitudes a, phases phi).

        The outline is r(t) = R (1 + sum_k a_k cos(k t + phi_k)). Computed once per colony.
        """
        key = (self.shape, self.irregularity, self.shape_seed)
        if self._harm is None or self._harm_key != key:
            self._harm_key = key
            self._harm = self._compute_harmonics()
        return self._harm

    def _compute_harmonics(
        self,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        # random.Random is much cheaper to seed than a numpy Generator (one per colony)
        r = random.Random(self.shape_seed)
        ks = np.arange(2, 26, dtype=np.float64)
        n = len(ks)
        phases = np.array([r.uniform(0.0, 2 * math.pi) for _ in range(n)])
        u = np.array([r.random() for _ in range(n)])
        if self.shape == "round" or self.irregularity <= 0:
            amps = np.where(ks < 10, 0.015 / ks * u, 0.0)
        elif self.shape == "irregular":
            # an undulate, wavy margin: 1/k spectrum with random weights (no dominant polygon)
            amps = self.irregularity * 1.6 * u**2 / ks
        else:  # lobed: one or two dominant low orders give non-convex lobes and notches
            amps = self.irregularity * 0.8 * u**2 / ks
            amps[r.randrange(2)] += self.irregularity
            if r.random() < 0.5:
                amps[r.randrange(1, 4)] += 0.4 * self.irregularity
        # drop orders too weak to see (a few micrometres), so drawing and geometry agree exactly
        amps = np.where(np.abs(amps) < 0.004, 0.0, amps)
        # keep the radius positive everywhere
        total = float(np.sum(np.abs(amps)))
        if total > 0.8:
            amps *= 0.8 / total
        return ks, amps, phases

    def radius_at(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        """Outline radius [m] at polar angles `theta` (any shape) [rad] around the centre."""
        ks, amps, phases = self.harmonics()
        t = np.asarray(theta, dtype=np.float64)[..., None]
        return self.radius_m * (1.0 + np.sum(amps * np.cos(ks * t + phases), axis=-1))

    def max_radius_m(self) -> float:
        """Upper bound of the outline radius [m]."""
        _, amps, _ = self.harmonics()
        return self.radius_m * (1.0 + float(np.sum(np.abs(amps))))

    def outline(self, n: int = 128) -> NDArray[np.float64]:
        """Closed outline polygon (n, 2) in the plate frame [m], counter-clockwise."""
        t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
        r = self.radius_at(t)
        return np.stack([self.x_m + r * np.cos(t), self.y_m + r * np.sin(t)], axis=1)

    def contains(self, xy: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Whether plate-frame points (N, 2) [m] lie inside the outline."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        dx, dy = p[:, 0] - self.x_m, p[:, 1] - self.y_m
        return np.hypot(dx, dy) <= self.radius_at(np.arctan2(dy, dx))

    def distance(self, xy: NDArray[np.float64], n: int = 720) -> NDArray[np.float64]:
        """Distance [m] from plate-frame points (N, 2) to the colony: 0 inside, else to the edge."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        poly = self.outline(n)
        a = poly
        b = np.roll(poly, -1, axis=0)
        ab = b - a
        ap = p[:, None, :] - a[None, :, :]
        t = np.clip(np.sum(ap * ab, axis=-1) / np.sum(ab * ab, axis=-1), 0.0, 1.0)
        proj = a[None] + t[..., None] * ab[None]
        d = np.min(np.linalg.norm(p[:, None, :] - proj, axis=-1), axis=1)
        return np.where(self.contains(p), 0.0, d)


@dataclass
class AgarSpec:
    """The medium and how it looks.

    Attributes:
        kind: `lab` (poured commercial agar, opaque, even) or `homemade` (bouillon/gelatin: clearer,
            with an evaporated, even clearer rim).
        color: RGB of the agar seen over a white surface.
        opacity: 1 = opaque; lower values let the background through (clear media).
        mottle: amplitude of low-frequency unevenness of the pour, 0 to ~0.1.
        grain: amplitude of fine texture, 0 to ~0.05.
        rim_width_m: width of the evaporated rim [m] (homemade) or the meniscus (lab).
        rim_clearing: how much clearer the rim is, 0 to 1.
    """

    kind: AgarKind = "lab"
    color: RGB = (0.82, 0.76, 0.55)
    opacity: float = 0.97
    mottle: float = 0.03
    grain: float = 0.01
    rim_width_m: float = 1.5e-3
    rim_clearing: float = 0.2


@dataclass
class PlateSpec:
    """A whole Petri dish, in its own frame (origin at the dish centre) [m].

    Attributes:
        dish_radius_m: inner radius of the dish = radius of the agar [m] (90 mm dish: 0.0435).
        wall_m: thickness of the dish wall [m].
        lid_offset_m: where the lid's centre sits relative to the dish's [m].
        lid_gap_m: radial gap between the dish wall and the lid's wall [m].
        agar: the medium.
        colonies: the colonies, drawn in order (later ones on top where they overlap).
        marker: number of handwritten marks on the lid.
        condensation: droplet density on the lid, 0 (none) to 1 (fogged).
        bubbles: air bubbles and dust specks in or on the agar (not colonies: no label).
        light_dir_rad: azimuth the light comes from in the plate frame [rad].
        wall_alpha: how much the plastic walls hide what is behind them, 0 to 1.
        seed: seed of every random texture, so a spec renders identically every time.
    """

    dish_radius_m: float = 0.0435
    wall_m: float = 2.0e-3
    lid_offset_m: tuple[float, float] = (0.0, 0.0)
    lid_gap_m: float = 1.5e-3
    agar: AgarSpec = field(default_factory=AgarSpec)
    colonies: list[ColonySpec] = field(default_factory=list)
    marker: int = 0
    condensation: float = 0.0
    bubbles: int = 0
    light_dir_rad: float = 0.8
    wall_alpha: float = 0.35
    seed: int = 0

    @property
    def outer_radius_m(self) -> float:
        """Radius that contains the dish, its lid and their shadow [m]."""
        off = math.hypot(*self.lid_offset_m)
        return self.dish_radius_m + self.wall_m * 2 + self.lid_gap_m + off + 2.0e-3


@dataclass
class PlateTexture:
    """A top-down rendering of a plate.

    Attributes:
        rgb: (H, W, 3) float32 premultiplied colour (colour times alpha).
        alpha: (H, W) float32 coverage in [0, 1] (0 = the background shows through).
        labels: (H, W) uint16 instance labels (colony i has i + 1; 0 = none).
        px_per_m: texture resolution [px/m].
        origin_m: plate-frame coordinates (x, y) of the centre of pixel (row 0, col 0) [m].
    """

    rgb: F32
    alpha: F32
    labels: NDArray[np.uint16]
    px_per_m: float
    origin_m: tuple[float, float]

    def to_pixels(self, x_m: F32, y_m: F32) -> tuple[F32, F32]:
        """Plate-frame coordinates [m] -> texture (col, row) pixel coordinates."""
        return (
            ((x_m - self.origin_m[0]) * self.px_per_m).astype(np.float32),
            ((y_m - self.origin_m[1]) * self.px_per_m).astype(np.float32),
        )


# --------------------------------------------------------------------------------------------
# noise helpers
# --------------------------------------------------------------------------------------------
def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> F32:
    """Low-frequency noise (H, W) float32 with zero mean and unit-ish amplitude.

    Args:
        rng: random generator.
        shape: output (H, W).
        cells: number of random control values along the longer side.
    """
    import cv2

    h, w = shape
    cells = max(2, cells)
    ch = max(2, round(cells * h / max(h, w)))
    cw = max(2, round(cells * w / max(h, w)))
    small = rng.standard_normal((ch, cw)).astype(np.float32)
    return np.asarray(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC), dtype=np.float32)


def plate_noise(
    seed: int,
    cells: int,
    extent_m: float,
    origin_m: tuple[float, float],
    shape: tuple[int, int],
    px_per_m: float,
) -> F32:
    """Smooth noise defined in plate coordinates, sampled on a texture grid.

    The same `seed` gives the same pattern on the plate whatever part of it, and at whatever
    resolution, a texture covers (so a crop renders like the full plate).

    Args:
        seed: noise seed.
        cells: control values across the square [-extent_m, extent_m].
        extent_m: half size of the square the noise is defined on [m].
        origin_m: plate coordinates of texture pixel (0, 0) [m].
        shape: (H, W) of the texture.
        px_per_m: texture resolution [px/m].

    Returns:
        (H, W) float32 noise, roughly unit amplitude.
    """
    import cv2

    g = np.random.default_rng(seed).standard_normal((cells, cells)).astype(np.float32)
    s = (cells - 1) / (2 * extent_m)
    M = np.array(
        [
            [s / px_per_m, 0.0, (origin_m[0] + extent_m) * s],
            [0.0, s / px_per_m, (origin_m[1] + extent_m) * s],
        ],
        dtype=np.float64,
    )
    out = cv2.warpAffine(
        g,
        M,
        (shape[1], shape[0]),
        # few control values: cubic, or the creases of linear interpolation show
        flags=(cv2.INTER_CUBIC if cells < 32 else cv2.INTER_LINEAR) | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REFLECT,
    )
    return np.asarray(out, dtype=np.float32)


class _Band:
    """Flat view of the texels whose radius lies in [r0, r1]: gather, edit, scatter back."""

    def __init__(self, rho: F32, xs: F32, ys: F32, r0: float, r1: float) -> None:
        flat = rho.ravel()
        self.idx = np.flatnonzero((flat >= r0) & (flat <= r1))
        self.rho = flat[self.idx]
        self.x = xs[self.idx % len(xs)]
        self.y = ys[self.idx // len(xs)]
        self.theta = np.arctan2(self.y, self.x)


# --------------------------------------------------------------------------------------------
# stage 1: texture
# --------------------------------------------------------------------------------------------
def render_texture(
    spec: PlateSpec,
    px_per_m: float = 8000.0,
    bounds_m: tuple[float, float, float, float] | None = None,
) -> PlateTexture:
    """Draw the plate top-down.

    Args:
        spec: what to draw.
        px_per_m: resolution [px/m] (8000 = 8 px/mm). Choose ~1.5x the sampling of the final
            view for clean edges.
        bounds_m: (x_min, x_max, y_min, y_max) part of the plate to draw [m], clipped to the
            dish's extent; None = the whole dish. A crop renders exactly like the same part of
            the full texture.

    Returns:
        The texture.
    """
    R = spec.dish_radius_m
    ext = spec.outer_radius_m
    xa, xb, ya, yb = -ext, ext, -ext, ext
    if bounds_m is not None:
        xa, xb = max(xa, bounds_m[0]), min(xb, bounds_m[1])
        ya, yb = max(ya, bounds_m[2]), min(yb, bounds_m[3])
        if xb <= xa or yb <= ya:
            xa, xb, ya, yb = -ext, -ext + 2 / px_per_m, -ext, -ext + 2 / px_per_m
    # texel centres on a lattice anchored at the dish centre, so crops line up with the full plate
    i0 = math.floor(xa * px_per_m)
    i1 = math.ceil(xb * px_per_m)
    j0 = math.floor(ya * px_per_m)
    j1 = math.ceil(yb * px_per_m)
    nw, nh = i1 - i0 + 1, j1 - j0 + 1
    origin = (i0 / px_per_m, j0 / px_per_m)
    xs = (np.arange(nw, dtype=np.float32) + np.float32(i0)) / np.float32(px_per_m)
    ys = (np.arange(nh, dtype=np.float32) + np.float32(j0)) / np.float32(px_per_m)
    rho = np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2)
    px_m = 1.0 / px_per_m
    rng = np.random.default_rng(spec.seed)
    seeds = rng.integers(0, 2**31 - 1, 8)

    agar = spec.agar
    base = np.asarray(agar.color, dtype=np.float32)
    shade = 1.0 + agar.mottle * plate_noise(int(seeds[0]), 7, ext, origin, (nh, nw), px_per_m)
    if agar.grain > 0:
        cells = int(2 * ext / 0.6e-3)
        shade += agar.grain * plate_noise(int(seeds[1]), cells, ext, origin, (nh, nw), px_per_m)
    inside = rho <= R
    alpha = np.where(inside, np.float32(agar.opacity), np.float32(0.0)).astype(np.float32)
    col = (base * (shade * alpha)[..., None]).astype(np.float32)  # premultiplied from here on

    # rim of the agar: the meniscus of a lab pour, the evaporated clear rim of a homemade one
    wob_g = np.random.default_rng(int(seeds[2])).standard_normal(12)
    wob = 1.0 + 0.25 * np.interp(np.linspace(0, 12, 64), np.arange(13), np.r_[wob_g, wob_g[0]])
    band = _Band(rho, xs, ys, R - agar.rim_width_m * 1.6, R)
    if band.idx.size:
        ti = ((band.theta + math.pi) / (2 * math.pi) * 63.999).astype(np.int32)
        rim_w = agar.rim_width_m * wob[ti]
        t = np.clip((band.rho - (R - rim_w)) / np.maximum(rim_w, px_m), 0.0, 1.0)
        cflat = col.reshape(-1, 3)
        aflat = alpha.reshape(-1)
        cb = cflat[band.idx]
        ab = aflat[band.idx]
        if agar.kind == "homemade":
            k = 1.0 - agar.rim_clearing * t
            edge = np.exp(-(((band.rho - (R - rim_w)) / 0.25e-3) ** 2))
            cb = np.asarray(
                cb * (k * (1.0 - 0.12 * edge))[:, None]
                + (0.06 * agar.rim_clearing * t * ab)[:, None],
                dtype=np.float32,
            )
            ab = np.asarray(ab * k, dtype=np.float32)
        else:
            f = (1.0 + 0.12 * t**2 * np.cos(band.theta - spec.light_dir_rad)) * (1.0 - 0.08 * t**3)
            cb = np.asarray(cb * f[:, None], dtype=np.float32)
        cflat[band.idx] = cb
        aflat[band.idx] = ab

    labels = np.zeros((nh, nw), dtype=np.uint16)
    tex = PlateTexture(col, alpha, labels, float(px_per_m), origin)
    _draw_halos(spec, tex)
    _draw_colonies(spec, tex)
    _draw_dish(spec, tex, rho, xs, ys)
    if spec.bubbles > 0:
        _draw_bubbles(spec, tex, int(seeds[5]))
    if spec.condensation > 0:
        _draw_condensation(spec, tex, int(seeds[3]))
    if spec.marker > 0:
        _draw_marker(spec, tex, int(seeds[4]))
    np.clip(col, 0.0, 1.0, out=col)
    np.clip(alpha, 0.0, 1.0, out=alpha)
    return tex


def _roi(cx: float, cy: float, r: float, w: int, h: int) -> tuple[int, int, int, int] | None:
    x0 = max(0, math.floor(cx - r))
    x1 = min(w, math.ceil(cx + r) + 1)
    y0 = max(0, math.floor(cy - r))
    y1 = min(h, math.ceil(cy + r) + 1)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, x1, y0, y1


def _px(tex: PlateTexture, x_m: float, y_m: float) -> tuple[float, float]:
    return (x_m - tex.origin_m[0]) * tex.px_per_m, (y_m - tex.origin_m[1]) * tex.px_per_m


def _draw_halos(spec: PlateSpec, tex: PlateTexture) -> None:
    col, alpha, ppm = tex.rgb, tex.alpha, tex.px_per_m
    h, w = alpha.shape
    for c in spec.colonies:
        if c.halo <= 0:
            continue
        rh = c.max_radius_m() * (1.0 + c.halo) * ppm
        cx, cy = _px(tex, c.x_m, c.y_m)
        box = _roi(cx, cy, rh + 2, w, h)
        if box is None:
            continue
        x0, x1, y0, y1 = box
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        d = np.hypot(xx - cx, yy - cy) / max(rh, 1e-6)
        wgt = np.clip(1.0 - d, 0.0, 1.0) ** 0.7 * 0.6
        hc = (
            np.asarray(c.halo_color, dtype=np.float32)
            if c.halo_color is not None
            else np.asarray(spec.agar.color, dtype=np.float32) * 0.6 + 0.4
        )
        a = alpha[y0:y1, x0:x1]
        col[y0:y1, x0:x1] = col[y0:y1, x0:x1] * (1 - wgt[..., None]) + hc * (a * wgt)[..., None]


def _clip01(x: F32) -> F32:
    return np.minimum(np.maximum(x, np.float32(0.0)), np.float32(1.0))


def _draw_colonies(spec: PlateSpec, tex: PlateTexture) -> None:
    col, alpha, labels, ppm = tex.rgb, tex.alpha, tex.labels, tex.px_per_m
    h, w = alpha.shape
    lx, ly = math.cos(spec.light_dir_rad), math.sin(spec.light_dir_rad)
    one = np.float32(1.0)
    for idx, c in enumerate(spec.colonies):
        R_px = c.radius_m * ppm
        cx, cy = _px(tex, c.x_m, c.y_m)
        ks, amps, phases = c.harmonics()
        rmax = R_px * (1.0 + float(np.sum(np.abs(amps))))
        box = _roi(cx, cy, rmax + 1.5, w, h)
        if box is None:
            continue
        x0, x1, y0, y1 = box
        dx = np.arange(x0, x1, dtype=np.float32)[None, :] - np.float32(cx)
        dy = np.arange(y0, y1, dtype=np.float32)[:, None] - np.float32(cy)
        rho = np.sqrt(dx * dx + dy * dy)
        if R_px < 3.0 or (c.shape == "round" and R_px < 12.0):
            # the outline's wobble is below a texel: a disc
            r_th: F32 | np.float32 = np.float32(R_px)
        else:
            th = np.arctan2(dy, dx)
            keep = amps != 0
            acc = np.ones_like(th)
            for k, a, ph in zip(ks[keep], amps[keep], phases[keep], strict=True):
                acc += np.float32(a) * np.cos(np.float32(k) * th + np.float32(ph))
            r_th = np.float32(R_px) * acc
        d = r_th - rho
        cov = _clip01(d + np.float32(0.5))
        inside = d > 0
        if not inside.any():
            # a colony smaller than a texel still marks the texel under its centre
            iy, ix = round(cy), round(cx)
            if not (y0 <= iy < y1 and x0 <= ix < x1):
                continue
            inside = np.zeros(d.shape, dtype=bool)
            inside[iy - y0, ix - x0] = True
            cov = np.maximum(cov, inside * np.float32(0.6))
        sub_c = col[y0:y1, x0:x1]
        sub_a = alpha[y0:y1, x0:x1]
        if R_px < 2.0:
            # a few texels: flat colour, no shading to resolve
            a = cov * np.float32(c.opacity)
            sub_c *= (one - a)[..., None]
            sub_c += np.asarray(c.color, dtype=np.float32) * a[..., None]
            sub_a += (one - sub_a) * a
            labels[y0:y1, x0:x1][inside] = idx + 1
            continue
        inv_r = one / np.maximum(r_th, np.float32(1e-3))
        u = np.minimum(rho * inv_r, one)
        u2 = u * u
        body = np.asarray(c.color, dtype=np.float32)
        edge = (
            np.asarray(c.edge_color, dtype=np.float32) if c.edge_color is not None else body * 0.85
        )
        ew = (u2 * u2)[..., None]
        colour = body + (edge - body) * ew
        if c.center_color is not None:
            cw = np.exp(u2 * np.float32(-1.0 / max(c.center_size, 0.05) ** 2))[..., None]
            colour = colour + (np.asarray(c.center_color, dtype=np.float32) - colour) * cw
        if R_px >= 2.0:
            # shading of the dome by the light, and a specular highlight towards it
            low = one - np.sqrt(np.maximum(one - u2, np.float32(0.0)))
            nxy = (dx * np.float32(lx) + dy * np.float32(ly)) * inv_r
            lam = one + np.float32(c.dome) * low * (np.float32(0.18) * nxy - np.float32(0.1))
            colour = colour * lam[..., None]
            if c.gloss > 0:
                hx, hy = lx * 0.35 * R_px, ly * 0.35 * R_px
                k2 = np.float32(-1.0 / (2 * (0.22 * R_px + 0.5) ** 2))
                ex = (dx - np.float32(hx)) ** 2
                ey = (dy - np.float32(hy)) ** 2
                sp = np.float32(c.gloss * c.dome) * np.exp((ex + ey) * k2)
                colour = colour + (one - colour) * sp[..., None]
            if R_px > 8:
                grain = np.random.default_rng(c.shape_seed).standard_normal(
                    colour.shape[:2], dtype=np.float32
                )
                colour = colour * (one + np.float32(0.04) * grain)[..., None]
        op = np.float32(c.opacity) * (one - np.float32(0.35 * (1.0 - c.opacity)) * u2)
        a = cov * op
        sub_c *= (one - a)[..., None]
        sub_c += colour * a[..., None]
        sub_a += (one - sub_a) * a
        labels[y0:y1, x0:x1][inside] = idx + 1


def _draw_dish(spec: PlateSpec, tex: PlateTexture, rho: F32, xs: F32, ys: F32) -> None:
    """The dish wall, the lid's wall, the sheen of the lid and the shadow on the bench."""
    R = spec.dish_radius_m
    w = spec.wall_m
    L = spec.light_dir_rad
    px = 1.0 / tex.px_per_m
    cflat = tex.rgb.reshape(-1, 3)
    aflat = tex.alpha.reshape(-1)
    ox, oy = spec.lid_offset_m
    lid_r = R + w + spec.lid_gap_m
    band = _Band(rho, xs, ys, R - px, spec.outer_radius_m + px)
    if band.idx.size == 0:
        return
    cb = cflat[band.idx]
    ab = aflat[band.idx]
    r = band.rho
    glint = (0.5 + 0.5 * np.cos(band.theta - L)) ** 6

    def ring(rr: F32, r0: float, width: float) -> F32:
        t = 1.0 - np.abs(rr - r0 - width / 2) / (width / 2 + px)
        return np.asarray(np.clip(t, 0.0, 1.0), dtype=np.float32)

    def over(c_rgb: NDArray[np.float32] | float, a: NDArray[np.floating[Any]]) -> None:
        nonlocal cb, ab
        cb = cb * (1.0 - a[:, None]) + np.asarray(c_rgb, dtype=np.float32) * a[:, None]
        ab = ab + (1.0 - ab) * a

    # shadow of the dish on the bench, offset away from the light
    sx, sy = -math.cos(L) * 1.2e-3, -math.sin(L) * 1.2e-3
    rs = np.hypot(band.x - sx, band.y - sy)
    outer = lid_r + w
    over(0.0, np.clip((outer + 1.5e-3 - rs) / 1.5e-3, 0.0, 1.0) * (r > R) * 0.35)
    # dish wall: clear plastic seen through its height: a pale band with a bright line at each
    # edge and a glint where it faces the light
    wall = ring(r, R, w)
    over(np.array([0.88, 0.89, 0.9], np.float32), wall * np.float32(spec.wall_alpha))
    over(1.0, ring(r, R, 0.2 * w) * (0.45 + 0.5 * glint))
    over(1.0, ring(r, R + 0.78 * w, 0.22 * w) * (0.4 + 0.5 * glint))
    over(0.25, ring(r, R + 0.45 * w, 0.1 * w) * np.float32(0.2))
    # lid wall, a little larger and usually off-centre
    rl = np.hypot(band.x - ox, band.y - oy)
    over(
        np.array([0.9, 0.91, 0.92], np.float32),
        ring(rl, lid_r, w) * np.float32(spec.wall_alpha * 0.8),
    )
    glint2 = (0.5 + 0.5 * np.cos(band.theta - L - 0.3)) ** 4
    over(1.0, ring(rl, lid_r + 0.7 * w, 0.2 * w) * (0.25 + 0.7 * glint2))
    over(1.0, ring(rl, lid_r, 0.15 * w) * (0.2 + 0.4 * glint2))
    # between the walls the plastic shows faintly
    over(np.array([0.8, 0.82, 0.85], np.float32), ((r > R + w) & (rl < lid_r)) * np.float32(0.12))
    # the lid's flat top: a faint sheen over the plastic (over the agar it is negligible)
    over(1.0, (r > R) * (rl < lid_r + w) * np.float32(0.03))
    cflat[band.idx] = cb
    aflat[band.idx] = ab


def _draw_bubbles(spec: PlateSpec, tex: PlateTexture, seed: int) -> None:
    """Air bubbles (a dark ring with a bright glint) and dust specks: look-alikes, not colonies."""
    import cv2

    rng = np.random.default_rng(seed)
    R = spec.dish_radius_m
    ppm = tex.px_per_m
    h, w = tex.alpha.shape
    # drawn on a padded canvas: OpenCV clips anti-aliased shapes at the border slightly
    # differently, and a crop must match the full texture
    pad = 32
    dark = np.zeros((h + 2 * pad, w + 2 * pad), np.float32)
    bright = np.zeros_like(dark)
    for _ in range(spec.bubbles):
        # every random number is drawn before deciding what is visible, so a crop stays in step
        t, u_r, kind, size_u, fibre, ang, length_u = rng.random(7)
        rr = R * math.sqrt(0.97 * u_r)
        cx, cy = _px(tex, rr * math.cos(2 * math.pi * t), rr * math.sin(2 * math.pi * t))
        cx, cy = cx + pad, cy + pad
        if not (0 < cx < w + 2 * pad and 0 < cy < h + 2 * pad):
            continue
        p = (round(cx), round(cy))
        if kind < 0.6:  # bubble
            s = max(1, round((0.15e-3 + 0.65e-3 * size_u) * ppm))
            cv2.circle(dark, p, s, 0.5, max(1, s // 4), cv2.LINE_AA)
            g = (p[0] - s // 3, p[1] - s // 3)
            cv2.circle(bright, g, max(1, s // 4), 0.8, -1, cv2.LINE_AA)
        elif fibre < 0.5:  # dust: a fibre
            L = (0.5e-3 + 2.5e-3 * length_u) * ppm
            a = math.pi * ang
            q = (round(cx + L * math.cos(a)), round(cy + L * math.sin(a)))
            cv2.line(dark, p, q, 0.6, 1, cv2.LINE_AA)
        else:  # dust: a speck
            s = max(1, round((0.05e-3 + 0.2e-3 * size_u) * ppm))
            cv2.circle(dark, p, s, 0.7, -1, cv2.LINE_AA)
    dark = dark[pad:-pad, pad:-pad]
    bright = bright[pad:-pad, pad:-pad]
    tex.rgb *= (1.0 - dark)[..., None]
    tex.rgb += (bright * tex.alpha)[..., None] * (1.0 - tex.rgb)


def _draw_condensation(spec: PlateSpec, tex: PlateTexture, seed: int) -> None:
    """Droplets on the lid: faint lenses with a darker rim and a dim glint (not colonies)."""
    import cv2

    rng = np.random.default_rng(seed)
    R = spec.dish_radius_m
    ppm = tex.px_per_m
    count = int(spec.condensation * 1200)
    # droplets gather towards the rim of the lid
    rr = R * np.sqrt(rng.uniform(0.15, 1.0, count)) ** 0.5
    tt = rng.uniform(0, 2 * math.pi, count)
    rad = rng.lognormal(math.log(0.5e-3), 0.45, count) * ppm
    h, w = tex.alpha.shape
    pad = 32  # a padded canvas, so a crop renders like the full texture
    rim = np.zeros((h + 2 * pad, w + 2 * pad), dtype=np.float32)
    body = np.zeros_like(rim)
    hl = np.zeros_like(rim)
    for r_, t_, s_ in zip(rr, tt, rad, strict=True):
        cx, cy = _px(tex, r_ * math.cos(t_), r_ * math.sin(t_))
        cx, cy = cx + pad, cy + pad
        if not (0 < cx < w + 2 * pad and 0 < cy < h + 2 * pad):
            continue
        s = max(1, round(s_))
        p = (round(cx), round(cy))
        cv2.circle(body, p, s, 1.0, -1, lineType=cv2.LINE_AA)
        cv2.circle(rim, p, s, 1.0, max(1, s // 4), lineType=cv2.LINE_AA)
        if s >= 3:
            cv2.circle(hl, (p[0] - s // 3, p[1] - s // 3), max(1, s // 4), 1.0, -1, cv2.LINE_AA)
    rim, body, hl = (x[pad:-pad, pad:-pad] for x in (rim, body, hl))
    a = body * 0.06 + rim * 0.12
    tex.rgb[:] = tex.rgb * (1 - a[..., None]) + np.float32(0.2) * a[..., None]
    a2 = hl * 0.12
    tex.rgb[:] = tex.rgb * (1 - a2[..., None]) + a2[..., None]
    tex.alpha[:] = tex.alpha + (1 - tex.alpha) * np.maximum(a, a2)


def _draw_marker(spec: PlateSpec, tex: PlateTexture, seed: int) -> None:
    """Handwriting on the lid: script words along the rim (and sometimes across the plate)."""
    import cv2

    rng = np.random.default_rng(seed)
    R = spec.dish_radius_m
    ppm = tex.px_per_m
    ink = [
        np.array([0.08, 0.08, 0.1], np.float32),
        np.array([0.1, 0.15, 0.45], np.float32),
        np.array([0.5, 0.08, 0.1], np.float32),
        np.array([0.1, 0.3, 0.15], np.float32),
    ][int(rng.integers(0, 4))]
    h, w = tex.alpha.shape
    layer = np.zeros((h, w), dtype=np.float32)
    letters = "abcdefghijklmnopqrstuvwxyzABCDEFGHKLMNPRSTE0123456789-/."
    fonts = [
        cv2.FONT_HERSHEY_SCRIPT_SIMPLEX,
        cv2.FONT_HERSHEY_SCRIPT_COMPLEX,
        cv2.FONT_HERSHEY_PLAIN,
    ]
    for _ in range(spec.marker):
        word = "".join(
            letters[int(i)] for i in rng.integers(0, len(letters), int(rng.integers(3, 9)))
        )
        font = fonts[int(rng.integers(0, len(fonts)))]
        height_m = rng.uniform(2.5e-3, 6e-3)
        scale = height_m * ppm / 22.0
        thick = max(1, round(rng.uniform(0.25e-3, 0.6e-3) * ppm))
        (tw, th), base = cv2.getTextSize(word, font, scale, thick)
        if tw < 2 or th < 2 or tw > 4 * w + 400:
            continue
        patch8 = np.zeros((th + base + 2 * thick + 2, tw + 2 * thick + 2), np.uint8)
        cv2.putText(patch8, word, (thick, th + thick), font, scale, 255, thick, cv2.LINE_AA)
        # seen from above the plate frame is mirrored in y: flip so the writing reads right
        patch = np.ascontiguousarray(patch8[::-1], dtype=np.float32) / np.float32(255.0)
        t0 = rng.uniform(0, 2 * math.pi)
        r0 = R * (rng.uniform(0.75, 0.93) if rng.random() < 0.8 else rng.uniform(0.0, 0.5))
        cx, cy = _px(tex, r0 * math.cos(t0), r0 * math.sin(t0))
        ang = math.degrees(t0) + 90.0 + rng.normal(0, 8)
        M = cv2.getRotationMatrix2D((patch.shape[1] / 2, patch.shape[0] / 2), -ang, 1.0)
        M[0, 2] += cx - patch.shape[1] / 2
        M[1, 2] += cy - patch.shape[0] / 2
        warped = cv2.warpAffine(patch, M, (w, h), flags=cv2.INTER_LINEAR)
        np.maximum(layer, warped, out=layer)
    a = layer * np.float32(rng.uniform(0.6, 0.9))
    tex.rgb[:] = tex.rgb * (1 - a[..., None]) + ink * a[..., None]
    tex.alpha[:] = tex.alpha + (1 - tex.alpha) * a


# --------------------------------------------------------------------------------------------
# stage 2: view through a camera
# --------------------------------------------------------------------------------------------
# --------------------------------------------------------------------------------------------
# touch marks: what a needle leaves where it went down
# --------------------------------------------------------------------------------------------
NEEDLE_DIAMETER_M = 0.5e-3
"""Outer diameter of the sampling needle [m] (a 25 G needle: 0.51 mm)."""
SCAR_DIAMETER_M = 1.4e-3
"""Diameter of the patch of colony a sampling touch disturbs and partly takes away [m]."""

TouchKind = Literal["colony", "agar"]


@dataclass(frozen=True)
class TouchMark:
    """One needle touch to draw on a plate texture.

    Attributes:
        x_m, y_m: where the tip went down, in the plate frame [m].
        kind: `colony` (a dent: a dark, dull pit the size of the needle, the colony's material
            partly taken away around it, the agar showing through) or `agar` (a faint dimple).
        label: the texture label of the touched colony (the scar stays on it); 0 = any.
    """

    x_m: float
    y_m: float
    kind: TouchKind
    label: int = 0


def with_touches(tex: PlateTexture, spec: PlateSpec, marks: list[TouchMark]) -> PlateTexture:
    """A copy of `tex` with the marks `marks` drawn (`tex` itself is left as it is).

    Deterministic: the same marks on the same texture give the same pixels. The labels are shared
    with `tex` (a touched colony is still there). Marks outside the texture are skipped.
    """
    if not marks:
        return tex
    out = PlateTexture(tex.rgb.copy(), tex.alpha.copy(), tex.labels, tex.px_per_m, tex.origin_m)
    agar = np.asarray(spec.agar.color, dtype=np.float32) * np.float32(spec.agar.opacity)
    lx, ly = math.cos(spec.light_dir_rad), math.sin(spec.light_dir_rad)
    for m in marks:
        _draw_touch(out, m, agar, (lx, ly))
    np.clip(out.rgb, 0.0, 1.0, out=out.rgb)
    return out


def _draw_touch(
    tex: PlateTexture, m: TouchMark, agar: NDArray[np.float32], light: tuple[float, float]
) -> None:
    ppm = tex.px_per_m
    h, w = tex.alpha.shape
    cx, cy = _px(tex, m.x_m, m.y_m)
    r_pit = NEEDLE_DIAMETER_M / 2 * ppm
    r_scar = SCAR_DIAMETER_M / 2 * ppm if m.kind == "colony" else r_pit * 1.4
    box = _roi(cx, cy, r_scar + 2, w, h)
    if box is None:
        return
    x0, x1, y0, y1 = box
    dx = np.arange(x0, x1, dtype=np.float32)[None, :] - np.float32(cx)
    dy = np.arange(y0, y1, dtype=np.float32)[:, None] - np.float32(cy)
    rho = np.sqrt(dx * dx + dy * dy)
    col = tex.rgb[y0:y1, x0:x1]
    alpha = tex.alpha[y0:y1, x0:x1]
    # the side of the hollow facing the light is in shade, the far side lit
    side = -(dx * np.float32(light[0]) + dy * np.float32(light[1])) / np.float32(max(r_scar, 1e-3))
    if m.kind == "colony":
        # material taken away: the colony thins towards the agar across the scar, fully at the pit
        # (most of it within 0.6 of the scar's radius, none past it; only on the touched colony)
        r_core = 0.6 * r_scar
        t = _clip01((np.float32(r_scar) - rho) / np.float32(max(r_scar - r_core, 1e-3)))
        scar = np.float32(0.85) * t * t * (np.float32(3.0) - np.float32(2.0) * t)
        if m.label > 0:
            scar = scar * (tex.labels[y0:y1, x0:x1] == m.label)
        scar = scar[..., None]
        col[...] = col * (np.float32(1.0) - scar) + agar * (alpha[..., None] * scar)
        # the pit itself: dark and dull where the needle went in, its walls shaded by the light
        pit = _clip01(np.float32(r_pit) + np.float32(0.5) - rho)[..., None]
        grey = col.mean(axis=-1, keepdims=True)
        dull = col * np.float32(0.4) + grey * np.float32(0.6)
        shade = np.float32(0.3) + np.float32(0.1) * np.clip(side, -1.0, 1.0)[..., None]
        col[...] = col * (np.float32(1.0) - pit) + dull * shade * pit
    else:
        # a faint dimple in the agar: a shallow hollow, shaded on its side towards the light
        g = np.exp(-((rho / np.float32(max(r_pit * 1.2, 0.5))) ** 2))[..., None]
        f = np.float32(1.0) - np.float32(0.05) * g + np.float32(0.03) * g * side[..., None]
        col[...] = col * f


def render_view(
    texture: PlateTexture,
    camera: PinholeCamera,
    base_T_camera: NDArray[np.float64],
    base_T_plate: NDArray[np.float64],
    background: F32 | None = None,
    coords: tuple[F32, F32, NDArray[np.bool_]] | None = None,
) -> tuple[F32, NDArray[np.uint16]]:
    """The textured plate as `camera` sees it.

    Args:
        texture: from `render_texture`.
        camera: intrinsics and distortion of the image to produce.
        base_T_camera: (4, 4) pose of the camera's optical frame in base.
        base_T_plate: (4, 4) pose of the plate frame (origin at the dish centre on the agar
            surface, z up out of the agar) in base.
        background: (H, W, 3) float32 image of what lies around the dish, None = mid grey.
        coords: `camera.plane_coordinates(base_T_camera, base_T_plate)` if already computed.

    Returns:
        image: (H, W, 3) float32 RGB in [0, 1]; labels: (H, W) uint16 instance labels.
    """
    import cv2

    H, W = camera.height, camera.width
    x, y, valid = coords or camera.plane_coordinates(base_T_camera, base_T_plate)
    mu, mv = texture.to_pixels(x, y)
    mu[~valid] = -10.0
    mv[~valid] = -10.0
    rgba = np.concatenate([texture.rgb, texture.alpha[..., None]], axis=-1)
    out = cv2.remap(rgba, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    labels = cv2.remap(
        texture.labels, mu, mv, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    if background is None:
        background = np.full((H, W, 3), 0.45, dtype=np.float32)
    a = out[..., 3:4]
    img = out[..., :3] + (1.0 - a) * background
    return np.clip(img, 0.0, 1.0).astype(np.float32), np.asarray(labels, dtype=np.uint16)


def visible_bounds(
    camera: PinholeCamera,
    base_T_camera: NDArray[np.float64],
    base_T_plate: NDArray[np.float64],
    margin_m: float = 1e-3,
    coords: tuple[F32, F32, NDArray[np.bool_]] | None = None,
) -> tuple[float, float, float, float] | None:
    """Plate-frame box (x_min, x_max, y_min, y_max) [m] the camera sees, None if it sees none.

    `coords` may pass `camera.plane_coordinates(base_T_camera, base_T_plate)` if already computed.
    """
    x, y, valid = coords or camera.plane_coordinates(base_T_camera, base_T_plate)
    if not valid.any():
        return None
    xv, yv = x[valid], y[valid]
    return (
        float(xv.min()) - margin_m,
        float(xv.max()) + margin_m,
        float(yv.min()) - margin_m,
        float(yv.max()) + margin_m,
    )


def texture_resolution(
    camera: PinholeCamera,
    base_T_camera: NDArray[np.float64],
    base_T_plate: NDArray[np.float64],
    oversample: float = 1.0,
    lo: float = 2000.0,
    hi: float = 32000.0,
) -> float:
    """A texture resolution [px/m]: `oversample` x the finest image sampling of the plate centre."""
    cam_T_plate = np.linalg.inv(base_T_camera) @ base_T_plate
    depth = float(abs(cam_T_plate[2, 3])) or 1e-3
    return float(np.clip(oversample * max(camera.fx, camera.fy) / depth, lo, hi))


# --------------------------------------------------------------------------------------------
# stage 3: photometric effects
# --------------------------------------------------------------------------------------------
@dataclass
class Photometric:
    """Camera and lighting effects applied to a rendered view (all optional, 0 = off).

    Attributes:
        light_gradient: amplitude of a smooth gain field (uneven light), ~0 to 0.4.
        vignette: darkening towards the corners, 0 to ~0.5.
        glare: number of soft specular glare spots.
        glare_strength: peak brightness added by a glare spot, 0 to 1.
        color_gain: per-channel multiplier (white balance), RGB.
        gamma: tone curve exponent applied at the end (1 = none).
        blur_sigma_px: Gaussian blur [px].
        noise_sigma: additive sensor noise standard deviation (in [0, 1] units).
        jpeg_quality: JPEG quality of a compress/decompress round trip (None = none).
        downscale: render the effects at this fraction of the size and scale back (soft, low-res
            cameras), 1 = off.
        saturation: colour saturation factor (phones boost it), 1 = unchanged.
        sharpen: unsharp-mask strength (phone processing halos), 0 = off.
        grayscale: a black-and-white photo (old prints, monochrome cameras).
    """

    light_gradient: float = 0.1
    vignette: float = 0.15
    glare: int = 0
    glare_strength: float = 0.5
    color_gain: RGB = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    blur_sigma_px: float = 0.6
    noise_sigma: float = 0.01
    jpeg_quality: int | None = None
    downscale: float = 1.0
    saturation: float = 1.0
    sharpen: float = 0.0
    grayscale: bool = False


_NOISE_BANK: list[F32] = []
_BANK_SIZE = 1 << 22  # 16 MB of float32, enough for frames up to ~1400 x 1000 x 3


def _noise_like(shape: tuple[int, ...], rng: np.random.Generator) -> F32:
    """Unit Gaussian noise of `shape`, cut at a random offset from a fixed bank (fast, seeded)."""
    n = int(np.prod(shape))
    if n > _BANK_SIZE // 2:
        return rng.standard_normal(shape, dtype=np.float32)
    if not _NOISE_BANK:
        _NOISE_BANK.append(np.random.default_rng(12345).standard_normal(_BANK_SIZE, np.float32))
    bank = _NOISE_BANK[0]
    off = int(rng.integers(0, bank.size - n))
    return bank[off : off + n].reshape(shape)  # a read-only use: no copy


def photometric(
    img: F32,
    params: Photometric,
    rng: np.random.Generator,
    region: tuple[float, float, float] | None = None,
) -> NDArray[np.uint8]:
    """Apply lighting and camera effects.

    Args:
        img: (H, W, 3) float32 RGB in [0, 1].
        params: which effects and how strong.
        rng: random generator (noise, glare positions).
        region: (u, v, radius) [px] where glare spots may fall (the dish), None = anywhere.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    import cv2

    H, W = img.shape[:2]
    out = img.astype(np.float32, copy=True)
    # one gain field for uneven light and vignetting, applied in a single pass
    gain: F32 | None = None
    if params.light_gradient > 0:
        gx = np.linspace(-1, 1, W, dtype=np.float32)[None, :] * np.float32(rng.uniform(-1, 1))
        gy = np.linspace(-1, 1, H, dtype=np.float32)[:, None] * np.float32(rng.uniform(-1, 1))
        gain = 1.0 + np.float32(params.light_gradient) * (smooth_noise(rng, (H, W), 3) + gx + gy)
    if params.vignette > 0:
        gx2 = ((np.arange(W, dtype=np.float32) - W / 2) / (W / 2)) ** 2
        gy2 = ((np.arange(H, dtype=np.float32) - H / 2) / (H / 2)) ** 2
        vig = 1.0 - np.float32(params.vignette) * np.minimum((gy2[:, None] + gx2[None, :]) * 0.5, 1)
        gain = vig if gain is None else gain * vig
    if gain is not None:
        out *= gain[..., None]
    if params.glare > 0:
        # drawn and blurred at a quarter of the size: a reflection is smooth and out of focus
        q = 4
        layer = np.zeros((max(1, H // q), max(1, W // q)), dtype=np.float32)
        for _ in range(params.glare):
            if region is not None:
                u0, v0, r0 = region
                t = rng.uniform(0, 2 * math.pi)
                rr = r0 * math.sqrt(rng.uniform(0.0, 1.0))
                u, v = u0 + rr * math.cos(t), v0 + rr * math.sin(t)
                scale = r0
            else:
                u, v, scale = rng.uniform(0, W), rng.uniform(0, H), min(H, W) / 2
            ax = rng.uniform(0.03, 0.3) * scale
            ay = ax * rng.uniform(0.1, 0.8)
            ang = rng.uniform(0, 180)
            cv2.ellipse(
                layer,
                (int(u / q), int(v / q)),
                (max(1, int(ax / q)), max(1, int(ay / q))),
                ang,
                0,
                360,
                float(rng.uniform(0.4, 1.0)),
                -1,
                cv2.LINE_AA,
            )
        sigma = max(0.5, min(H, W) * float(rng.uniform(0.01, 0.04)) / q)
        layer = np.asarray(cv2.GaussianBlur(layer, (0, 0), sigma), dtype=np.float32)
        layer = np.asarray(cv2.resize(layer, (W, H), interpolation=cv2.INTER_LINEAR), np.float32)
        a = np.minimum(layer * np.float32(params.glare_strength), np.float32(1.0))[..., None]
        out += (1.0 - out) * a
    out *= np.asarray(params.color_gain, dtype=np.float32)
    if params.grayscale:
        out = np.repeat(out @ np.array([0.299, 0.587, 0.114], np.float32)[:, None], 3, axis=2)
    elif params.saturation != 1.0:
        grey = np.asarray(cv2.cvtColor(out, cv2.COLOR_RGB2GRAY), np.float32)[..., None]
        out = grey + (out - grey) * np.float32(params.saturation)
    np.clip(out, 0.0, 1.0, out=out)
    if params.downscale < 1.0:
        sw, sh = max(8, int(W * params.downscale)), max(8, int(H * params.downscale))
        small = cv2.resize(out, (sw, sh), interpolation=cv2.INTER_AREA)
        out = np.asarray(cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR), np.float32)
    if params.blur_sigma_px > 0.05:
        out = np.asarray(cv2.GaussianBlur(out, (0, 0), params.blur_sigma_px), np.float32)
    if params.sharpen > 0:
        soft = np.asarray(cv2.GaussianBlur(out, (0, 0), 1.5), np.float32)
        out += np.float32(params.sharpen) * (out - soft)
    if params.noise_sigma > 0:
        # read noise plus a shot-noise-like part growing with the signal
        amp = out * np.float32(0.6 * params.noise_sigma)
        amp += np.float32(0.4 * params.noise_sigma)
        amp *= _noise_like(out.shape, rng)
        out += amp
    out *= np.float32(255.0)
    out += np.float32(0.5)
    np.clip(out, 0.0, 255.0, out=out)
    u8 = out.astype(np.uint8)
    if params.gamma != 1.0:
        lut = np.clip(((np.arange(256) / 255.0) ** params.gamma) * 255.0 + 0.5, 0, 255)
        u8 = np.asarray(cv2.LUT(u8, lut.astype(np.uint8)), dtype=np.uint8)
    if params.jpeg_quality is not None:
        ok, buf = cv2.imencode(
            ".jpg", u8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, params.jpeg_quality]
        )
        dec = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
        if dec is not None:
            u8 = np.ascontiguousarray(dec[..., ::-1], dtype=np.uint8)
    return u8
