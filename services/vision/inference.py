"""The vision pipeline, end to end: a frame in, colonies with pick points out.

:class:`Segmenter` composes the stages, one module each: :mod:`.preprocess` (decode, scale and
pad the frame for the network), :mod:`.runtime` (the network on the torch, ONNX or int8
backend), :mod:`.dish` (the Petri dish), then :mod:`.postprocess` (threshold, and through
:mod:`.split`, :mod:`.measure` and :mod:`.picks`: touching colonies split, measured, pick points
chosen and vetted). The probability map is resized back to the original size, so every output
(mask, centroid, pick point, area) is in the original image's pixels.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from colonypick.services.vision.defaults import INPUT_HEADROOM
from colonypick.services.vision.dish import DishRegion, find_dish
from colonypick.services.vision.postprocess import PostConfig, PostResult, postprocess
from colonypick.services.vision.preprocess import (
    check_headroom,
    decode_image,
    read_rgb,
    to_model_input,
)
from colonypick.services.vision.runtime import DEFAULT_WEIGHTS, Runtime

# the pipeline's entry points, so a caller needs this module only
__all__ = ["DEFAULT_WEIGHTS", "NoDishError", "Segmentation", "Segmenter", "decode_image",
           "read_rgb"]

logger = logging.getLogger(__name__)


class NoDishError(ValueError):
    """The image shows no Petri dish (and the request needs one)."""


@dataclass
class Segmentation:
    """One image segmented: instances, the dish and where the time went [ms]."""

    result: PostResult
    dish: DishRegion | None
    prob: np.ndarray
    model_ms: float
    post_ms: float


class Segmenter:
    """A loaded model plus its pre/post-processing. Thread-unsafe: one call at a time."""

    def __init__(self, weights: Path | None = None, backend: str = "auto", threads: int = 2,
                 device: str = "cpu", headroom: float = INPUT_HEADROOM) -> None:
        """Load `weights` (default: the shipped ones) for `backend` "auto"|"int8"|"onnx"|"torch".

        headroom: how far a frame larger than the model's input size is spared shrinking (see
        :func:`~colonypick.services.vision.preprocess.fit_size`, :data:`INPUT_HEADROOM`); 1.0
        shrinks it to the input size. The backends, and which one "auto" takes, are those of
        :class:`~colonypick.services.vision.runtime.Runtime`.
        """
        headroom = check_headroom(headroom)  # a bad one fails at load, not at a frame
        self.runtime = Runtime(weights, backend, threads, device)
        self.headroom = headroom
        logger.info("vision model %s loaded from %s (backend %s, input %s)", self.name,
                    self.weights, self.backend, self.input_size)

    @property
    def weights(self) -> Path:
        """The checkpoint file served."""
        return self.runtime.weights

    @property
    def model(self) -> Any:
        """The network (a :class:`~colonypick.services.vision.model.UNet` in eval mode)."""
        return self.runtime.model

    @property
    def meta(self) -> dict[str, Any]:
        """The checkpoint's meta (recipe, data, metrics) plus the sidecar's evaluation."""
        return self.runtime.meta

    @property
    def input_size(self) -> tuple[int, int]:
        """The model input size (w, h) the checkpoint records."""
        return self.runtime.input_size

    @property
    def name(self) -> str:
        """The model's name (from the checkpoint, else the file's stem)."""
        return self.runtime.name

    @property
    def backend(self) -> str:
        """The backend in use: "int8", "onnx" or "torch" ("auto" resolved)."""
        return self.runtime.backend

    @property
    def device(self) -> str:
        """The torch device the model was loaded on."""
        return self.runtime.device

    @property
    def threads(self) -> int:
        """CPU threads of the network."""
        return self.runtime.threads

    def probability(self, image_rgb: np.ndarray) -> np.ndarray:
        """Colony probability (H, W) float32 in [0, 1] for an RGB uint8 image (H, W, 3)."""
        h, w = image_rgb.shape[:2]
        x, nw, nh = to_model_input(image_rgb, self.input_size, self.model.cfg.pad_multiple,
                                   self.headroom)
        logits = self.runtime.logits(x)
        logits = np.ascontiguousarray(logits[:nh, :nw], np.float32)
        # sigmoid at the model's resolution (fewer pixels when the image was shrunk), then
        # resize the probability
        prob: np.ndarray = np.clip(logits, -30, 30)
        np.negative(prob, out=prob)
        np.exp(prob, out=prob)
        prob += 1.0
        np.reciprocal(prob, out=prob)
        if (nw, nh) != (w, h):
            prob = cv2.resize(prob, (w, h), interpolation=cv2.INTER_LINEAR)
        return prob

    def segment(self, image_rgb: np.ndarray, cfg: PostConfig, dish_mode: str = "required"
                ) -> Segmentation:
        """Segment one RGB uint8 image (H, W, 3).

        dish_mode: "required" (raise :class:`NoDishError` when no dish is found), "auto" (use the
        dish when found, else the whole image) or "off" (whole image; for close-up tiles).
        """
        t0 = time.perf_counter()
        prob = self.probability(image_rgb)
        dish = None
        if dish_mode != "off":
            dish = find_dish(image_rgb, prob)
            if dish is None and dish_mode == "required":
                raise NoDishError("no Petri dish found in the image")
        t1 = time.perf_counter()
        result = postprocess(prob, image_rgb, cfg, dish)
        t2 = time.perf_counter()
        return Segmentation(result=result, dish=dish, prob=prob,
                            model_ms=1000 * (t1 - t0), post_ms=1000 * (t2 - t1))
