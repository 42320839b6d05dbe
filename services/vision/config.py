"""Configuration of the vision service (`vision:` section of the station YAML).

Also the sizes and names the vision pipeline defaults to, each named once here.
"""

from __future__ import annotations

from typing import Literal, get_args

from pydantic import Field

from colonypick.services.common.config import ServiceConfig

#: The input size (w, h) of the shipped weights. Every checkpoint records the input size it was
#: trained at and inference follows it; this is the size a checkpoint that records none runs at.
DEFAULT_INPUT_SIZE: tuple[int, int] = (640, 480)

#: The frame size (w, h) of `vision synth` renders and of the int8 calibration renders: the
#: camera's default frame, which the shipped model takes at its own size.
RENDER_SIZE: tuple[int, int] = (640, 480)

#: Training recipe defaults of `vision train` (model input size, square crop side [px]): the
#: values stages 1-4 of the shipped weights were trained with (stages 5 and 6 passed
#: `--input-size 640x480`, and stage 6 `--crop 224`; see weights/MODEL_CARD.md).
RECIPE_INPUT_SIZE: tuple[int, int] = (480, 360)
RECIPE_CROP_PX = 160

#: The network's backends by name (see runtime.Runtime); "auto" takes the fastest available.
Backend = Literal["auto", "int8", "onnx", "torch"]
BACKENDS: tuple[str, ...] = get_args(Backend)

#: A frame larger than the model's input size is shrunk only to fit this multiple of it, so its
#: smallest colonies keep their pixels (the training augmentation zooms by up to 3, so the
#: network knows colonies larger than at its input size). Segmenting is a small part of a pick
#: cycle (seconds of arm motion), so the default spends the time on the colonies; the
#: accuracy and latency at 1, 4/3 and 2 are in weights/MODEL_CARD.md.
INPUT_HEADROOM = 2.0


class VisionConfig(ServiceConfig):
    """The vision service's settings."""

    weights: str | None = Field(
        default=None, description="Checkpoint (.pt) to serve; None = the shipped default weights."
    )
    backend: Backend = Field(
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
