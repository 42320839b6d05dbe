"""Configuration of the vision service (`vision:` section of the station YAML)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from colonypick.services.common.config import ServiceConfig

#: A frame larger than the model's input size is shrunk only to fit this multiple of it, so
#: its smallest colonies keep their pixels: the network knows colonies larger than at its input
#: size (the training augmentation zooms by up to 3). With the stage-6 640x480 weights, on 40
#: renders of seed 2 drawn at 1280x960 (bench/vision.py, section 4), pixel IoU was 0.735 /
#: 0.778 / 0.810 with headroom 1 / 4/3 / 2 (the frame run at 640x480 / 853x640 / whole) at
#: 87 / 117 / 199 ms (1 thread); a 640x480 frame runs at its own size with any headroom.
#: Segmenting is a small part of a pick cycle (seconds of arm motion), so the default spends
#: the time on the colonies.
INPUT_HEADROOM = 2.0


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
