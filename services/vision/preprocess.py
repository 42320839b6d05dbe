"""Frames in, network input out: decoding, checks, scaling and padding.

How images are scaled: an image smaller than the model's input size (the `input_size` its
checkpoint records; 640x480 for the shipped weights) is enlarged to fit inside it, aspect ratio
kept (a 100x100 tile becomes 480x480, the scale the real tiles were trained at); a larger one
is shrunk only as far as it must to fit inside `headroom` times that size (see
:data:`~colonypick.services.vision.defaults.INPUT_HEADROOM`), and never enlarged by it, so the
smallest colonies keep their pixels: through the shipped weights a 1280x960 frame runs whole, a
1920x1080 one at 1280x720. Area interpolation down, bilinear up; padded by edge
replication to a multiple of the model's `pad_multiple`.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from colonypick.services.common.images import (
    DEFAULT_MAX_BYTES,
    DEFAULT_MAX_PIXELS,
    ImageError,
    decode_checked,
)
from colonypick.services.vision.model import PAD_MULTIPLE


def decode_image(
    blob: bytes,
    max_pixels: int | None = DEFAULT_MAX_PIXELS,
    max_bytes: int | None = DEFAULT_MAX_BYTES,
) -> np.ndarray:
    """Decode encoded image bytes (PNG, JPEG, ...) to RGB uint8 (H, W, 3).

    The bytes are measured from their header first (`services/common/images.py`): a payload over
    `max_bytes`, a format whose size cannot be read up front, or a header stating more than
    `max_pixels` pixels is refused before anything is decoded (None: no limit).

    Raises ValueError (an `ImageError`, with a ``reason`` and ``details``) with a reason a person
    can act on: empty, too large, undecodable, not 8-bit, not colour (1 or 2 channels). A
    4-channel image loses its alpha.
    """
    img = decode_checked(blob, max_pixels, max_bytes)
    if img.dtype != np.uint8:
        raise ImageError(f"expected an 8-bit image, got {img.dtype}", "bad_depth",
                         {"dtype": str(img.dtype)})
    if img.ndim == 2 or img.shape[2] not in (3, 4):
        ch = 1 if img.ndim == 2 else img.shape[2]
        raise ImageError(f"expected a colour image with 3 channels, got {ch}", "bad_channels",
                         {"channels": ch})
    code = cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return np.ascontiguousarray(cv2.cvtColor(img, code))


def read_rgb(path: Path) -> np.ndarray:
    """Read a local image file to RGB uint8 (H, W, 3) via :func:`decode_image`, any size."""
    return decode_image(Path(path).read_bytes(), max_pixels=None, max_bytes=None)


def check_headroom(headroom: float) -> float:
    """`headroom` as a float when it is >= 1 (NaN is not); ValueError otherwise."""
    if not headroom >= 1.0:  # nan too
        raise ValueError(f"headroom must be >= 1, got {headroom}")
    return float(headroom)


def fit_size(w: int, h: int, max_wh: tuple[int, int], headroom: float = 1.0
             ) -> tuple[int, int, float]:
    """Size (w', h') of an image (w, h) for a model of input size `max_wh`, and the scale.

    An image that fits inside `max_wh` is enlarged to fit it; a larger one is shrunk to fit
    inside `headroom` x `max_wh`, but never enlarged by the headroom (scale at most 1).
    """
    s = min(max_wh[0] / w, max_wh[1] / h)
    if s < 1.0:
        s = min(1.0, s * check_headroom(headroom))
    return max(1, round(w * s)), max(1, round(h * s)), s


def to_model_input(image_rgb: np.ndarray, max_wh: tuple[int, int], multiple: int = PAD_MULTIPLE,
                   headroom: float = 1.0) -> tuple[np.ndarray, int, int]:
    """(H, W, 3) uint8 RGB -> (1, 3, H', W') float32 in [0, 1], plus the unpadded (w', h').

    The image is scaled by :func:`fit_size` (`max_wh`, `headroom`); H' and W' are padded up to
    multiples of `multiple` (the model's ``cfg.pad_multiple``).
    """
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"need an RGB image (H, W, 3), got shape {image_rgb.shape}")
    h, w = image_rgb.shape[:2]
    nw, nh, s = fit_size(w, h, max_wh, headroom)
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    small = cv2.resize(image_rgb, (nw, nh), interpolation=interp)
    ph = (-nh) % multiple
    pw = (-nw) % multiple
    if ph or pw:
        small = cv2.copyMakeBorder(small, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
    # HWC uint8 -> NCHW float32 / 255, a channel at a time into one array (4x faster than
    # astype + transpose + divide, bit for bit the same values)
    x = np.empty((1, 3, *small.shape[:2]), np.float32)
    for c, plane in enumerate(cv2.split(small)):
        np.divide(plane, np.float32(255.0), out=x[0, c], dtype=np.float32)
    return x, nw, nh
