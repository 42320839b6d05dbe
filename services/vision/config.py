"""Configuration of the vision service (`vision:` section of the station YAML)."""

from __future__ import annotations

from pydantic import Field

from colonypick.services.common.config import ServiceConfig
from colonypick.services.vision.defaults import INPUT_HEADROOM, Backend


class VisionConfig(ServiceConfig):
    """The vision service's settings."""

    weights: str | None = Field(
        default=None, description="Checkpoint (.pt) to serve; None = the shipped default weights."
    )
    backend: Backend = Field(
        default="auto",
        description="Inference engine: int8 (ONNX Runtime on the int8 copy of the weights, "
        "fastest on CPU), onnx (float32), torch. auto on the CPU: int8 when a copy made from "
        "these weights exists and ONNX Runtime is installed, else onnx, else torch; on CUDA, "
        "torch.",
    )
    device: str = Field(default="cpu", description="torch device (cpu or cuda).")
    threads: int = Field(default=2, ge=1, description="CPU threads for the network.")
    headroom: float = Field(
        default=INPUT_HEADROOM, ge=1.0, le=8.0,
        description="A frame larger than the model's input size is shrunk only to fit this "
        "multiple of it, never enlarged (2: a 1280x960 frame runs whole through the shipped "
        "640x480 model); 1.0 shrinks it to the input size, faster but missing more of the "
        "smallest colonies.",
    )
    serve_all_stations: bool = Field(
        default=False,
        description="Serve colonypick/*/vision/segment (one worker for every station).",
    )
    min_side_px: int = Field(default=32, ge=8, description="Smallest accepted image side [px].")
    max_side_px: int = Field(default=4096, ge=64, description="Largest accepted image side [px].")
