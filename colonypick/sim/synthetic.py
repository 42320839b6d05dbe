"""Random plates, random views and random camera effects for the synthetic dataset.

`random_plate` draws a realistic `PlateSpec` (agar, one to three colony morphotypes, a layout such
as scattered, clustered, streaked or crowded), `random_view` a near top-down camera looking at it,
`random_background` what lies around the dish, and `render_sample` puts it all together into one
photo with its instance labels. Everything is deterministic for a seed.
"""

# Matrix and image-size names (R, T, K, H, W) follow the maths and OpenCV.
# ruff: noqa: N806, N815

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from colonypick.services.common.geometry import PinholeCamera, look_at
from colonypick.sim.plate import (
    RGB,
    AgarSpec,
    ColonySpec,
    Photometric,
    PlateSpec,
    photometric,
    render_texture,
    render_view,
    smooth_noise,
    texture_resolution,
    visible_bounds,
)

F32 = NDArray[np.float32]

# Agar colours seen over white (RGB 0-1), with names for the manifest. Weights favour the common
# beige/yellow nutrient media, as in the real photos.
AGARS: list[tuple[str, RGB, float]] = [
    ("nutrient", (0.80, 0.74, 0.52), 3.0),
    ("lb", (0.84, 0.78, 0.58), 2.0),
    ("pale", (0.86, 0.85, 0.76), 2.0),
    ("tsa_clear", (0.78, 0.76, 0.62), 1.5),
    ("yellow", (0.88, 0.80, 0.45), 1.0),
    ("amber", (0.80, 0.50, 0.16), 0.7),
    ("blood", (0.62, 0.08, 0.10), 1.0),
    ("chocolate", (0.45, 0.27, 0.15), 0.4),
    ("macconkey", (0.80, 0.42, 0.50), 0.6),
    ("chromogenic_white", (0.93, 0.92, 0.88), 0.8),
    ("blue", (0.20, 0.55, 0.80), 0.5),
    ("green", (0.55, 0.60, 0.38), 0.5),
    ("grey", (0.62, 0.63, 0.62), 0.6),
    ("purple", (0.38, 0.18, 0.35), 0.3),
]

# Colony colours (RGB 0-1) with weights.
COLONIES: list[tuple[str, RGB, float]] = [
    ("white", (0.95, 0.94, 0.90), 4.0),
    ("cream", (0.93, 0.88, 0.70), 3.0),
    ("grey", (0.78, 0.78, 0.74), 1.5),
    ("yellow", (0.93, 0.82, 0.35), 1.2),
    ("orange", (0.95, 0.55, 0.18), 1.0),
    ("red", (0.72, 0.12, 0.10), 0.8),
    ("pink", (0.93, 0.55, 0.58), 0.8),
    ("brown", (0.42, 0.26, 0.14), 0.8),
    ("black", (0.10, 0.08, 0.08), 1.0),
    ("dark_blue", (0.10, 0.16, 0.45), 0.7),
    ("blue_green", (0.10, 0.45, 0.45), 1.0),
    ("metallic_green", (0.18, 0.30, 0.15), 0.4),
    ("purple", (0.45, 0.20, 0.45), 0.3),
]


def _pick(rng: np.random.Generator, table: list[tuple[str, RGB, float]]) -> tuple[str, RGB]:
    w = np.array([t[2] for t in table], dtype=np.float64)
    i = int(rng.choice(len(table), p=w / w.sum()))
    return table[i][0], table[i][1]


def _jitter(rng: np.random.Generator, c: RGB, amount: float) -> RGB:
    g = rng.normal(0, amount, 3)
    o = rng.normal(0, amount / 2)
    return (
        min(1.0, max(0.0, c[0] * (1 + g[0]) + o)),
        min(1.0, max(0.0, c[1] * (1 + g[1]) + o)),
        min(1.0, max(0.0, c[2] * (1 + g[2]) + o)),
    )


def _contrast(a: RGB, b: RGB) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)))


@dataclass
class Morphotype:
    """How the colonies of one species look on this plate."""

    name: str
    color: RGB
    radius_m: float
    spread: float
    shape: str
    irregularity: float
    opacity: float
    dome: float
    gloss: float
    halo: float
    edge_factor: float
    center_factor: float | None
    center_size: float


def _random_morphotype(rng: np.random.Generator, agar: RGB, big: bool) -> Morphotype:
    for _ in range(20):
        name, color = _pick(rng, COLONIES)
        color = _jitter(rng, color, 0.05)
        if _contrast(color, agar) > 0.22 or rng.random() < 0.05:
            break
    # median diameter: 1.5 to 5.5 mm on plates of big colonies, 0.6 to 2 mm otherwise
    lo, hi = (1.5e-3, 5.5e-3) if big else (0.6e-3, 2.0e-3)
    med_d = math.exp(rng.uniform(math.log(lo), math.log(hi)))
    u = rng.random()
    shape = "round" if u < 0.65 else ("irregular" if u < 0.88 else "lobed")
    irr = (
        0.0
        if shape == "round"
        else float(rng.uniform(0.04, 0.12 if shape == "irregular" else 0.22))
    )
    return Morphotype(
        name=name,
        color=color,
        radius_m=med_d / 2,
        spread=float(rng.uniform(0.15, 0.45)),
        shape=shape,
        irregularity=irr,
        opacity=float(rng.uniform(0.55, 1.0) if rng.random() < 0.35 else rng.uniform(0.88, 1.0)),
        dome=float(rng.uniform(0.2, 1.0)),
        gloss=float(rng.uniform(0.0, 0.8)),
        halo=float(rng.uniform(0.2, 1.0)) if rng.random() < 0.12 else 0.0,
        edge_factor=float(rng.uniform(-0.3, 0.15)),
        center_factor=float(rng.choice([-0.35, -0.2, 0.15])) if rng.random() < 0.25 else None,
        center_size=float(rng.uniform(0.2, 0.5)),
    )


def _colony(rng: np.random.Generator, m: Morphotype, x: float, y: float, r: float) -> ColonySpec:
    col = _jitter(rng, m.color, 0.03)
    f = 1 + m.edge_factor
    e = (min(1.0, col[0] * f), min(1.0, col[1] * f), min(1.0, col[2] * f))
    centre = None
    if m.center_factor is not None:
        g = 1 + m.center_factor
        centre = (min(1.0, col[0] * g), min(1.0, col[1] * g), min(1.0, col[2] * g))
    return ColonySpec(
        x_m=float(x),
        y_m=float(y),
        radius_m=float(r),
        shape=m.shape,  # type: ignore[arg-type]
        irregularity=float(m.irregularity * rng.uniform(0.5, 1.5)),
        shape_seed=int(rng.integers(0, 2**31 - 1)),
        color=col,
        opacity=min(1.0, max(0.3, m.opacity + float(rng.normal(0, 0.03)))),
        edge_color=(float(e[0]), float(e[1]), float(e[2])),
        center_color=centre,
        center_size=m.center_size,
        dome=m.dome,
        gloss=m.gloss,
        halo=m.halo,
    )


def _sample_radius(rng: np.random.Generator, m: Morphotype) -> float:
    r = m.radius_m * math.exp(rng.normal(0, m.spread))
    return min(4.0e-3, max(0.15e-3, r))


def random_colonies(
    rng: np.random.Generator, dish_radius_m: float, agar: RGB, n_max: int = 400
) -> tuple[list[ColonySpec], str]:
    """Colonies for one plate: 1 to 3 morphotypes in one of several layouts.

    Returns:
        (colonies, layout name). Colonies may touch and overlap (merged), as on real plates.
    """
    layout = str(
        rng.choice(
            ["scatter", "sparse", "clusters", "streak", "crowded", "empty"],
            p=[0.36, 0.16, 0.14, 0.14, 0.16, 0.04],
        )
    )
    if layout == "empty":
        return [], layout
    big = layout in ("sparse",) or rng.random() < 0.6
    types = [_random_morphotype(rng, agar, big)]
    while len(types) < 3 and rng.random() < 0.3:
        types.append(_random_morphotype(rng, agar, big=rng.random() < 0.5))
    Rm = dish_radius_m * 0.96
    mean_area = float(np.mean([math.pi * t.radius_m**2 for t in types]))
    dish_area = math.pi * Rm**2
    # coverage fraction of the agar
    cover = {
        "scatter": rng.uniform(0.03, 0.15),
        "sparse": rng.uniform(0.005, 0.03),
        "clusters": rng.uniform(0.03, 0.12),
        "streak": rng.uniform(0.08, 0.2),
        "crowded": rng.uniform(0.12, 0.3),
    }[layout]
    n = int(np.clip(cover * dish_area / mean_area, 1, n_max))
    if layout == "crowded":
        n = int(np.clip(n, 80, n_max))
    out: list[ColonySpec] = []
    placed: list[tuple[float, float, float]] = []
    avoid = rng.random() < 0.6  # most plates: colonies mostly apart; some touch anyway

    px_ = np.zeros(n + 1)
    py_ = np.zeros(n + 1)
    pr_ = np.zeros(n + 1)

    def ok(x: float, y: float, r: float) -> bool:
        if math.hypot(x, y) + r > Rm:
            return False
        if not avoid or layout in ("streak", "crowded") or rng.random() < 0.12:
            return True
        k = len(placed)
        d = np.hypot(px_[:k] - x, py_[:k] - y)
        return bool(np.all(d > (pr_[:k] + r) * 1.05))

    def centres() -> NDArray[np.float64]:
        if layout == "clusters":
            return cluster_c[int(rng.integers(0, len(cluster_c)))] + rng.normal(0, Rm * 0.12, 2)
        if layout == "streak":
            seg = streaks[int(rng.integers(0, len(streaks)))]
            t = rng.random()
            p = seg[0] * (1 - t) + seg[1] * t
            return p + rng.normal(0, Rm * 0.025, 2)
        t = rng.uniform(0, 2 * math.pi)
        r = Rm * math.sqrt(rng.random())
        return np.array([r * math.cos(t), r * math.sin(t)])

    cluster_c = [
        np.array([math.cos(a), math.sin(a)]) * Rm * rng.uniform(0.0, 0.7)
        for a in rng.uniform(0, 2 * math.pi, int(rng.integers(2, 6)))
    ]
    # zig-zag streaks as a loop streaks quadrants of the plate
    streaks = []
    y0 = -Rm * 0.8
    x_left, x_right = -Rm * 0.7, Rm * 0.7
    for i in range(int(rng.integers(3, 7))):
        y1 = y0 + Rm * rng.uniform(0.15, 0.35)
        a = np.array([x_left if i % 2 == 0 else x_right, y0])
        b = np.array([x_right if i % 2 == 0 else x_left, y1])
        streaks.append((a, b))
        y0 = y1
    rot = rng.uniform(0, 2 * math.pi)
    Rot = np.array([[math.cos(rot), -math.sin(rot)], [math.sin(rot), math.cos(rot)]])
    streaks = [(Rot @ a, Rot @ b) for a, b in streaks]

    tries = 0
    while len(out) < n and tries < n * 6:
        tries += 1
        m = (
            types[0]
            if len(types) == 1 or rng.random() < 0.6
            else types[int(rng.integers(0, len(types)))]
        )
        r = _sample_radius(rng, m)
        if layout == "crowded":
            r = min(r, 1.2e-3)
        x, y = centres()
        if not ok(float(x), float(y), r):
            continue
        k = len(placed)
        px_[k], py_[k], pr_[k] = x, y, r
        placed.append((float(x), float(y), r))
        out.append(_colony(rng, m, x, y, r))
    # a few very small satellite colonies on most plates
    if rng.random() < 0.5:
        for _ in range(int(rng.integers(1, 25))):
            t = rng.uniform(0, 2 * math.pi)
            rr = Rm * 0.95 * math.sqrt(rng.random())
            m = types[int(rng.integers(0, len(types)))]
            out.append(
                _colony(rng, m, rr * math.cos(t), rr * math.sin(t), rng.uniform(0.15e-3, 0.4e-3))
            )
    # smaller colonies drawn first, bigger ones on top, as they grow over their neighbours
    out.sort(key=lambda c: c.radius_m)
    return out, layout


def random_plate(rng: np.random.Generator) -> tuple[PlateSpec, dict[str, Any]]:
    """A random but realistic plate.

    Returns:
        (spec, meta) where meta names the agar, the layout and the morphotypes.
    """
    agar_name, agar_rgb = _pick(rng, AGARS)
    agar_rgb = _jitter(rng, agar_rgb, 0.06)
    homemade = rng.random() < 0.25
    if homemade:
        agar = AgarSpec(
            kind="homemade",
            color=agar_rgb,
            opacity=float(rng.uniform(0.45, 0.85)),
            mottle=float(rng.uniform(0.02, 0.08)),
            grain=float(rng.uniform(0.005, 0.03)),
            rim_width_m=float(rng.uniform(2e-3, 7e-3)),
            rim_clearing=float(rng.uniform(0.3, 0.8)),
        )
    else:
        agar = AgarSpec(
            kind="lab",
            color=agar_rgb,
            opacity=float(rng.uniform(0.55, 0.95)) if rng.random() < 0.6 else 1.0,
            mottle=float(rng.uniform(0.005, 0.04)),
            grain=float(rng.uniform(0.0, 0.015)),
            rim_width_m=float(rng.uniform(0.8e-3, 3e-3)),
            rim_clearing=0.0,
        )
    R = float(rng.choice([0.0435, 0.0435, 0.0435, 0.044, 0.03, 0.0675]))
    colonies, layout = random_colonies(rng, R, agar_rgb)
    spec = PlateSpec(
        dish_radius_m=R,
        wall_m=float(rng.uniform(1.2e-3, 4.5e-3)),
        wall_alpha=float(rng.uniform(0.3, 0.7)),
        lid_offset_m=(float(rng.normal(0, 0.8e-3)), float(rng.normal(0, 0.8e-3))),
        lid_gap_m=float(rng.uniform(0.3e-3, 2.0e-3)),
        agar=agar,
        colonies=colonies,
        marker=int(rng.integers(1, 4)) if rng.random() < 0.25 else 0,
        condensation=float(rng.uniform(0.1, 0.8)) if rng.random() < 0.12 else 0.0,
        bubbles=int(rng.integers(1, 40)) if rng.random() < 0.35 else 0,
        light_dir_rad=float(rng.uniform(0, 2 * math.pi)),
        seed=int(rng.integers(0, 2**31 - 1)),
    )
    meta = {"agar": agar_name, "agar_kind": agar.kind, "layout": layout}
    return spec, meta


@dataclass
class View:
    """A camera looking at the plate (plate frame = base frame here)."""

    camera: PinholeCamera
    base_T_camera: NDArray[np.float64]
    base_T_plate: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))


CLOSEUP_FRACTION = 0.3
"""Share of views that show only part of the dish."""
CLOSEUP_MAX_FILL = 5.0
"""Largest close-up: the dish's diameter over the frame height."""

_K1S = (-0.18, -0.12, -0.07, -0.03, 0.03, 0.06)
_LENSES: dict[tuple[int, int, int, float], PinholeCamera] = {}


def _lens(width: int, height: int, hfov_deg: int, k1: float) -> PinholeCamera:
    key = (width, height, hfov_deg, k1)
    cam = _LENSES.get(key)
    if cam is None:
        cam = PinholeCamera.from_fov(
            width, height, math.radians(hfov_deg), dist=(k1, k1 * k1 * 0.3, 0.0, 0.0, 0.0)
        )
        _LENSES[key] = cam
    return cam


def random_view(
    rng: np.random.Generator, spec: PlateSpec, size: tuple[int, int] = (640, 480)
) -> View:
    """A near top-down view of the plate.

    Most views show the whole dish filling 45-108 % of the frame height, slightly off-centre;
    30 % are close-ups of part of it (the dish 1.3-5x the frame height, as in cropped photos).
    Tilted up to ~35 degrees, at any roll, through a mildly distorted lens.
    """
    W, H = size
    # a few lenses, each reused (its undistortion map is computed once per process)
    hfov_deg = 45 + 5 * int(rng.integers(0, 6))
    k1 = float(rng.choice(_K1S)) if rng.random() < 0.6 else 0.0
    cam = _lens(W, H, hfov_deg, k1)
    f = cam.fx
    outer = spec.dish_radius_m + spec.wall_m * 2 + spec.lid_gap_m
    u = rng.random()
    if u < CLOSEUP_FRACTION:
        # close-up of part of the dish, as in cropped photos and zoomed phone shots
        fill = math.exp(rng.uniform(math.log(1.3), math.log(CLOSEUP_MAX_FILL)))
    elif u < CLOSEUP_FRACTION + 0.08:
        fill = rng.uniform(0.45, 0.72)
    else:
        fill = rng.uniform(0.75, 1.08)  # most photos: the dish fills the frame
    dist = f * 2 * outer / (fill * H)
    tilt = min(abs(rng.normal(0, math.radians(10))), math.radians(35))
    az = rng.uniform(0, 2 * math.pi)
    off_r = outer * (rng.uniform(0, 0.25) if fill < 1.1 else rng.uniform(0, 0.95))
    off_t = rng.uniform(0, 2 * math.pi)
    target = np.array([off_r * math.cos(off_t), off_r * math.sin(off_t), 0.0])
    eye = target + dist * np.array(
        [math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)]
    )
    up = np.array([math.cos(az + 1.0), math.sin(az + 1.0), 0.0])
    T = look_at(eye, target, up=up, roll_rad=float(rng.uniform(0, 2 * math.pi)))
    return View(cam, T)


def random_background(rng: np.random.Generator, size: tuple[int, int]) -> F32:
    """What lies around the dish: a dark bench, white paper, coloured cloth, a grid mat, a glove.

    Returns:
        (H, W, 3) float32 RGB in [0, 1].
    """
    import cv2

    W, H = size
    kind = str(
        rng.choice(
            ["dark", "white", "grey", "colour", "grid", "wood", "fabric"],
            p=[0.28, 0.18, 0.13, 0.12, 0.11, 0.08, 0.1],
        )
    )
    base = {
        "dark": np.full(3, rng.uniform(0.02, 0.15)),
        "white": np.full(3, rng.uniform(0.75, 0.97)),
        "grey": np.full(3, rng.uniform(0.3, 0.65)),
        "colour": rng.uniform(0.1, 0.8, 3),
        "grid": np.full(3, rng.uniform(0.6, 0.9)),
        "wood": np.array([0.55, 0.38, 0.22]) * rng.uniform(0.6, 1.2),
        "fabric": rng.uniform(0.5, 0.95, 3),
    }[kind]
    base = np.clip(
        np.asarray(base, dtype=np.float32) + rng.normal(0, 0.03, 3).astype(np.float32), 0, 1
    )
    img = np.empty((H, W, 3), dtype=np.float32)
    img[:] = base
    img *= (1.0 + 0.15 * smooth_noise(rng, (H, W), 3))[..., None]
    if kind == "grid":
        step = int(rng.integers(6, 20))
        ink = np.float32(rng.uniform(0.1, 0.5))
        lay = np.zeros((H, W), np.float32)
        lay[::step, :] = 1
        lay[:, ::step] = 1
        ang = rng.uniform(-20, 20)
        M = cv2.getRotationMatrix2D((W / 2, H / 2), ang, 1.0)
        lay = np.asarray(cv2.warpAffine(lay, M, (W, H)), dtype=np.float32)
        img = np.asarray(img * (1 - lay[..., None] * 0.6) + lay[..., None] * ink * 0.6, np.float32)
    elif kind == "wood":
        streak = smooth_noise(rng, (H, 8), 40)
        img *= (1 + 0.15 * cv2.resize(streak, (W, H)))[..., None]
    elif kind == "fabric":
        # a lab coat, glove or towel: a fine blotchy weave that must not look like colonies
        weave = smooth_noise(rng, (H, W), int(rng.integers(30, 90)))
        img *= (1 + float(rng.uniform(0.08, 0.2)) * weave)[..., None]
    if rng.random() < 0.12:
        # other dishes, lids or bottles on the bench, mostly out of frame (no colonies)
        for _ in range(int(rng.integers(1, 3))):
            lay = np.zeros((H, W), np.float32)
            side = int(rng.integers(0, 4))
            cx = [0, W, int(rng.uniform(0, W)), int(rng.uniform(0, W))][side]
            cy = [int(rng.uniform(0, H)), int(rng.uniform(0, H)), 0, H][side]
            ax = int(W * rng.uniform(0.15, 0.35))
            ay = int(ax * rng.uniform(0.6, 1.0))
            ang = float(rng.uniform(0, 180))
            cv2.ellipse(lay, (cx, cy), (ax, ay), ang, 0, 360, 1.0, -1, cv2.LINE_AA)
            fill = np.asarray(_pick(rng, AGARS)[1], np.float32) * np.float32(rng.uniform(0.5, 1))
            a = lay[..., None] * np.float32(rng.uniform(0.3, 0.8))
            img = np.asarray(img * (1 - a) + fill * a, np.float32)
            ring = np.zeros((H, W), np.float32)
            cv2.ellipse(ring, (cx, cy), (ax, ay), ang, 0, 360, 1.0, max(2, ax // 25), cv2.LINE_AA)
            img = np.asarray(img + (1 - img) * ring[..., None] * np.float32(0.5), np.float32)
    if rng.random() < 0.12:
        # a gloved or bare hand holding the plate, entering from one edge
        hand = np.array(
            [[0.25, 0.3, 0.8], [0.55, 0.35, 0.75], [0.85, 0.65, 0.55], [0.9, 0.9, 0.92]][
                int(rng.integers(0, 4))
            ],
            np.float32,
        )
        lay = np.zeros((H, W), np.float32)
        cx = int(rng.choice([0, W])) if rng.random() < 0.5 else int(rng.uniform(0, W))
        cy = int(rng.uniform(0, H)) if cx in (0, W) else int(rng.choice([0, H]))
        cv2.ellipse(
            lay, (cx, cy), (int(W * 0.25), int(H * 0.15)), rng.uniform(0, 180), 0, 360, 1.0, -1
        )
        lay = np.asarray(cv2.GaussianBlur(lay, (0, 0), 6), dtype=np.float32)
        shade = hand * (0.8 + 0.2 * smooth_noise(rng, (H, W), 4))[..., None]
        img = np.asarray(img * (1 - lay[..., None]) + shade * lay[..., None], np.float32)
    return np.clip(img, 0, 1).astype(np.float32)


def random_photometric(rng: np.random.Generator) -> Photometric:
    """Random camera and lighting effects, mostly mild, sometimes strong."""
    return Photometric(
        light_gradient=float(rng.uniform(0.0, 0.25)),
        vignette=float(rng.uniform(0.0, 0.35)),
        glare=int(rng.integers(1, 4)) if rng.random() < 0.45 else 0,
        glare_strength=float(rng.uniform(0.15, 0.7)),
        color_gain=tuple(float(v) for v in rng.uniform(0.92, 1.08, 3)),  # type: ignore[arg-type]
        gamma=float(rng.uniform(0.8, 1.25)),
        blur_sigma_px=float(
            rng.choice([rng.uniform(0.0, 0.8), rng.uniform(0.8, 2.0)], p=[0.7, 0.3])
        ),
        noise_sigma=float(rng.uniform(0.0, 0.04)),
        jpeg_quality=int(rng.integers(35, 96)) if rng.random() < 0.7 else None,
        downscale=float(rng.uniform(0.35, 0.8)) if rng.random() < 0.25 else 1.0,
        saturation=float(rng.uniform(0.75, 1.35)) if rng.random() < 0.5 else 1.0,
        sharpen=float(rng.uniform(0.3, 1.2)) if rng.random() < 0.3 else 0.0,
        grayscale=bool(rng.random() < 0.04),
    )


def _overlay_text(rng: np.random.Generator, img: NDArray[np.uint8]) -> None:
    """Figure-panel letters, scale bars and watermarks as real published photos carry."""
    import cv2

    H, W = img.shape[:2]
    colour = (255, 255, 255) if rng.random() < 0.5 else (0, 0, 0)
    u = rng.random()
    if u < 0.5:
        letter = "ABCD"[int(rng.integers(0, 4))]
        scale = rng.uniform(0.8, 1.6)
        cv2.putText(img, letter, (8, int(30 * scale)), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 2)
    elif u < 0.8:
        x0, y0 = int(W * rng.uniform(0.6, 0.75)), int(H * rng.uniform(0.88, 0.95))
        cv2.line(img, (x0, y0), (x0 + int(W * 0.15), y0), colour, 3)
        cv2.putText(img, "2 cm", (x0 + 10, y0 - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 1)
    else:
        cv2.putText(
            img,
            "Lab photo",
            (int(W * 0.05), int(H * 0.95)),
            cv2.FONT_HERSHEY_DUPLEX,
            0.8,
            colour,
            2,
        )


def render_sample(
    seed: int, size: tuple[int, int] = (640, 480)
) -> tuple[NDArray[np.uint8], NDArray[np.uint16], dict[str, Any]]:
    """One synthetic photo with its instance labels.

    Args:
        seed: everything follows from it.
        size: (width, height) [px].

    Returns:
        rgb: (H, W, 3) uint8; instances: (H, W) uint16 with labels 1..N renumbered in order of first
        appearance (0 = background); meta: agar, layout, colony count and the seed.
    """
    rng = np.random.default_rng(seed)
    spec, meta = random_plate(rng)
    view = random_view(rng, spec, size)
    ppm = texture_resolution(view.camera, view.base_T_camera, view.base_T_plate)
    coords = view.camera.plane_coordinates(view.base_T_camera, view.base_T_plate)
    bounds = visible_bounds(view.camera, view.base_T_camera, view.base_T_plate, coords=coords)
    tex = render_texture(spec, ppm, bounds)
    dist = float(np.linalg.norm(view.base_T_camera[:3, 3]))
    bg = random_background(rng, size)
    img, labels = render_view(
        tex, view.camera, view.base_T_camera, view.base_T_plate, bg, coords=coords
    )
    centre = view.camera.project(np.zeros((1, 3)), view.base_T_camera)[0]
    r_px = view.camera.fx * spec.dish_radius_m / dist
    region = (
        (float(centre[0]), float(centre[1]), float(r_px)) if np.all(np.isfinite(centre)) else None
    )
    rgb = photometric(img, random_photometric(rng), rng, region)
    if rng.random() < 0.12:
        _overlay_text(rng, rgb)
    inst, n = relabel(labels)
    meta.update({"seed": int(seed), "colonies": n, "colonies_in_spec": len(spec.colonies)})
    return rgb, inst, meta


def relabel(labels: NDArray[np.uint16]) -> tuple[NDArray[np.uint16], int]:
    """Renumber instance labels to 1..N (order of the original ids); returns (labels, N)."""
    ids = np.unique(labels)
    ids = ids[ids > 0]
    lut = np.zeros(int(labels.max()) + 1 if labels.size else 1, dtype=np.uint16)
    lut[ids] = np.arange(1, len(ids) + 1, dtype=np.uint16)
    return lut[labels], len(ids)
