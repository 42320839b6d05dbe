"""Configuration of the vision service (`vision:` section of the station YAML)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from services.common.config import ServiceConfig

#: A frame larger than the model's input size is shrunk only to fit this multiple of it: the
#: training augmentation scales crops by up to 1.33, so the network knows colonies this much
#: larger than at its input size, and a 640x480 frame keeps its smallest colonies' pixels
#: (on the seed-13 renders, with the stage-4 weights trained at 480x360: colony F1 0.843 ->
#: 0.868, IoU 0.708 -> 0.718, at ~1.8x the network's time; the shipped weights were then
#: fine-tuned at 640x480, so a 640x480 frame runs at its own size through them with any headroom)
INPUT_HEADROOM = 4 / 3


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
    headroom: float = Field(
        default=INPUT_HEADROOM, ge=1.0, le=8.0,
        description="A frame larger than the model's input size is shrunk only to fit this "
        "multiple of it, never enlarged (4/3, the largest zoom of the training augmentation: "
        "a 1280x960 frame runs at 853x640 through the shipped 640x480 model); 1.0 shrinks it "
        "to the input size, faster but missing more of the smallest colonies.",
    )
    serve_all_stations: bool = Field(
        default=False,
        description="Serve colonypick/*/vision/segment (one worker for every station).",
    )
    min_side_px: int = Field(default=32, ge=8, description="Smallest accepted image side [px].")
    max_side_px: int = Field(default=4096, ge=64, description="Largest accepted image side [px].")
