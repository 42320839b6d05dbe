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
    features: PixelFeatures | None = None


@dataclass
class PixelFeatures:
    """What the lab selects colonies by, in pixels and colour (`features.measure_features`).

    Millimetres come later, from the camera model (the orchestrator) or a known scale (the
    `vision segment --select` command): docs/architecture.md, Selection.
    """

    diameter_px: float
    gap_px: float | None
    rim_px: float | None
    hue_deg: float
    lightness: float
    a_star: float
    b_star: float
    chroma: float
    colour: str
