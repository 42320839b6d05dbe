"""Configuration of the vision service (`vision:` section of the station YAML)."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field

from colonypick.schemas.common import MAX_IMAGE_SIDE_PX
from colonypick.services.common.config import ServiceConfig
from colonypick.services.common.images import DEFAULT_MAX_BYTES, DEFAULT_MAX_PIXELS
from colonypick.services.vision.defaults import INPUT_HEADROOM, Backend


class VisionConfig(ServiceConfig):
    """The vision service's settings."""

    path_fields: ClassVar[tuple[str, ...]] = ("weights",)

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
    max_side_px: int = Field(
        default=4096, ge=64, le=MAX_IMAGE_SIDE_PX, description="Largest accepted image side [px]."
    )
    max_pixels: int = Field(
        default=DEFAULT_MAX_PIXELS, ge=64 * 64, le=MAX_IMAGE_SIDE_PX**2,
        description="Most pixels (width x height) an image may have, read from its header before "
        "it is decoded; a larger one is `invalid_request` (reason bad_size) in milliseconds. "
        "The default, 4096 x 4096, holds the largest frame any supported camera gives.",
    )
    max_image_bytes: int = Field(
        default=DEFAULT_MAX_BYTES, ge=1024, le=1024**3,
        description="Most bytes of an encoded image payload [bytes].",
    )
