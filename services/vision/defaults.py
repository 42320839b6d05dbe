"""The vision pipeline's defaults, each named once: sizes, backends and the headroom.

Plain values, importing no framework, so the command line can offer them and stay quick.
"""

from __future__ import annotations

from typing import Literal, get_args

#: The input size (w, h) of the shipped weights. Every checkpoint records the input size it was
#: trained at and inference follows it; this is the size a checkpoint that records none runs at.
DEFAULT_INPUT_SIZE: tuple[int, int] = (640, 480)

#: The frame size (w, h) of `vision synth` renders and of the int8 calibration renders: the
#: camera's default frame, which the shipped model takes at its own size.
RENDER_SIZE: tuple[int, int] = (640, 480)

#: Training recipe defaults of `vision train` (model input size, square crop side [px]): the
#: values stages 1-4 of the shipped weights were trained with (stages 5 and 6 passed
#: `--input-size 640x480`, and stage 6 `--crop 224`; see weights/MODEL_CARD.md). Inference never
#: uses them: it runs at the size the checkpoint records.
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
