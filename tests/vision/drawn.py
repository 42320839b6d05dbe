"""Hand-made test plates: cv2-drawn discs on a drawn dish, with exact masks and instances."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def draw_plate(rng: np.random.Generator, size: tuple[int, int] = (320, 240), n: int = 8,
               r_range: tuple[int, int] = (4, 10), touching: int = 0, dish: bool = True
               ) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, int]]]:
    """A plate (RGB (H, W, 3) uint8), its instance labels (H, W) uint16, and discs (x, y, r).

    Discs do not overlap unless `touching` pairs are added (each pair shares an edge point).
    """
    w, h = size
    img = np.full((h, w, 3), (40, 40, 45), np.uint8)
    cx, cy, R = w // 2, h // 2, int(0.45 * min(w, h))
    if dish:
        cv2.circle(img, (cx, cy), R + 6, (200, 200, 205), 3)
        cv2.circle(img, (cx, cy), R, (170, 150, 90), -1)
    else:
        img[:] = (170, 150, 90)
    labels = np.zeros((h, w), np.uint16)
    discs: list[tuple[int, int, int]] = []
    tries = 0
    while len(discs) < n and tries < 2000:
        tries += 1
        r = int(rng.integers(r_range[0], r_range[1] + 1))
        a = rng.uniform(0, 2 * np.pi)
        d = rng.uniform(0, R - r - 8)
        x, y = int(cx + d * np.cos(a)), int(cy + d * np.sin(a))
        if all((x - u) ** 2 + (y - v) ** 2 > (r + q + 6) ** 2 for u, v, q in discs):
            discs.append((x, y, r))
    for _ in range(touching):
        for _t in range(500):
            r = int(rng.integers(max(5, r_range[0]), r_range[1] + 1))
            a = rng.uniform(0, 2 * np.pi)
            d = rng.uniform(0, R - 3 * r - 8)
            x, y = int(cx + d * np.cos(a)), int(cy + d * np.sin(a))
            x2, y2 = x + 2 * r - 1, y
            if all((x - u) ** 2 + (y - v) ** 2 > (3 * r + q + 6) ** 2 for u, v, q in discs):
                discs.extend([(x, y, r), (x2, y2, r)])
                break
    for i, (x, y, r) in enumerate(discs, start=1):
        colour = (235, 225, 200) if i % 2 else (60, 40, 30)
        cv2.circle(img, (x, y), r, colour, -1)
        cv2.circle(labels, (x, y), r, i, -1)
    return img, labels, discs


def write_set(out: Path, n: int, seed: int = 0, size: tuple[int, int] = (320, 240),
              n_colonies: int = 8, **kw: object) -> Path:
    """Write `n` drawn plates as `out/images`, `out/masks` (255), `out/instances`; returns out."""
    rng = np.random.default_rng(seed)
    for d in ("images", "masks", "instances"):
        (out / d).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        img, lab, _ = draw_plate(rng, size, n=n_colonies, **kw)  # type: ignore[arg-type]
        cv2.imwrite(str(out / "images" / f"p{i:03d}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / "masks" / f"p{i:03d}.png"), ((lab > 0) * 255).astype(np.uint8))
        cv2.imwrite(str(out / "instances" / f"p{i:03d}.png"), lab)
    return out
