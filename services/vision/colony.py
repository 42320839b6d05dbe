"""One colony as the pipeline reports it: its measurements, pick point and verdict."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ColonyProps:
    """One colony instance: measurements, pick point and pickability (original image pixels)."""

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
