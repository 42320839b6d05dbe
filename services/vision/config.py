"""Configuration of the vision service (`vision:` section of the station YAML)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from services.common.config import ServiceConfig


class VisionConfig(ServiceConfig):
    """The vision service's settings."""

    weights: str | None = Field(
        default=None, description="Checkpoint (.pt) to serve; None = the shipped default weights."
    )
    backend: Literal["auto", "int8", "onnx", "torch"] = Field(
        default="auto",
        description="Inference engine: int8 (ONNX Runtime on the int8 copy of the weights, "
        "fastest on CPU), onnx (float32), torch; auto picks the first available.",
    )
    device: str = Field(default="cpu", description="torch device (cpu or cuda).")
    threads: int = Field(default=2, ge=1, description="CPU threads for the network.")
    serve_all_stations: bool = Field(
        default=False,
        description="Serve colonypick/*/vision/segment (one worker for every station).",
    )
    min_side_px: int = Field(default=32, ge=8, description="Smallest accepted image side [px].")
    max_side_px: int = Field(default=4096, ge=64, description="Largest accepted image side [px].")
