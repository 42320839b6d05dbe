"""Encoded images from the bus, measured from their header before a single pixel is decoded.

An image's header states its size, and decoding allocates width x height x channels bytes: a
1 MB PNG of 20000 x 20000 pixels decodes to 1.2 GB. So every image that arrives in a request goes
through :func:`decode_checked`, which refuses, in this order and before anything is decoded:

- a payload that is empty or larger than `max_bytes`;
- a format whose size cannot be read up front, or that is not one of `FORMATS` (what both the
  header reader, Pillow, and the decoder, OpenCV, read: PNG, JPEG, BMP, TIFF, WebP, PPM/PGM);
- a header stating more than `max_pixels` pixels.

Only then OpenCV decodes it, and a result whose size differs from the header's is refused too.
Every refusal is an :class:`ImageError` (a `ValueError`) with a ``reason`` and ``details`` for the
typed error the service answers (`invalid_request`). Pillow's `Image.open` reads the header only;
pixels are read on `load()`, which is never called here. Pillow is imported with this module (so a
service pays for it at start, not on its first image); OpenCV when first used.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from PIL import Image

DEFAULT_MAX_PIXELS = 4096 * 4096
"""Default pixel limit: a 4096 x 4096 frame, the largest side the vision service accepts
(`max_side_px`) squared, beyond any camera the station supports (a 4K webcam is 3840 x 2160)."""
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
"""Default payload limit [bytes]: 64 MiB holds an uncompressed 4096 x 4096 RGB PNG (48 MiB)."""
FORMATS: tuple[str, ...] = ("PNG", "JPEG", "BMP", "TIFF", "WEBP", "PPM")
"""Pillow format names whose size is read from the header and that OpenCV decodes."""

Image.init()  # register every format reader now, not on the first image (tens of ms)


class ImageError(ValueError):
    """An image refused before (or at) decoding.

    Attributes:
        cause: `empty`, `too_large` (bytes), `bad_format`, `too_many_pixels`, `bad_image`,
            `bad_depth`, `bad_channels`.
        details: structured context for the typed error: ``reason`` as the vision service
            has always answered it (`bad_size` for an image over a size limit, `bad_image` for
            every other), ``cause`` and the sizes and limits.
    """

    def __init__(self, message: str, cause: str, details: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.cause = cause
        reason = "bad_size" if cause in ("too_large", "too_many_pixels") else "bad_image"
        self.details: dict[str, Any] = {"reason": reason, "cause": cause, **(details or {})}


@dataclass(frozen=True)
class ImageHeader:
    """What an encoded image says about itself before it is decoded."""

    width: int
    height: int
    format: str
    mode: str
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def pixels(self) -> int:
        """Width x height."""
        return self.width * self.height


def read_header(blob: bytes, max_bytes: int | None = DEFAULT_MAX_BYTES) -> ImageHeader:
    """The size, format and mode of encoded image bytes, from their header alone.

    Raises:
        ImageError: empty, over `max_bytes`, or a format outside `FORMATS` or without a
            readable header.
    """
    if not blob:
        raise ImageError("empty image payload", "empty")
    if max_bytes is not None and len(blob) > max_bytes:
        raise ImageError(
            f"image payload is {len(blob)} bytes; at most {max_bytes} are accepted",
            "too_large", {"bytes": len(blob), "max_bytes": max_bytes},
        )
    try:
        with Image.open(io.BytesIO(blob), formats=list(FORMATS)) as im:
            width, height = im.size
            fmt, mode = str(im.format), str(im.mode)
    except Image.DecompressionBombError as exc:  # Pillow's own limit, far above ours
        raise ImageError(
            f"image refused before decoding: {exc}", "too_many_pixels", {"bytes": len(blob)}
        ) from None
    except Exception:  # any reader failure is a header that cannot be read
        raise ImageError(
            "image payload could not be decoded: its size cannot be read from a "
            f"{', '.join(FORMATS)} header (expected PNG or JPEG bytes)",
            "bad_format", {"bytes": len(blob)},
        ) from None
    return ImageHeader(width=int(width), height=int(height), format=fmt, mode=mode)


def check_image(
    blob: bytes,
    max_pixels: int | None = DEFAULT_MAX_PIXELS,
    max_bytes: int | None = DEFAULT_MAX_BYTES,
) -> ImageHeader:
    """The header of `blob` once its bytes and pixel count are within the limits.

    Raises:
        ImageError: see :func:`read_header`, and `too_many_pixels` past `max_pixels`.
    """
    head = read_header(blob, max_bytes)
    if head.width <= 0 or head.height <= 0:
        raise ImageError(f"image header states {head.width}x{head.height} px", "bad_image",
                         {"width": head.width, "height": head.height})
    if max_pixels is not None and head.pixels > max_pixels:
        raise ImageError(
            f"image is {head.width}x{head.height} px ({head.pixels} pixels); at most "
            f"{max_pixels} pixels are accepted",
            "too_many_pixels",
            {"width": head.width, "height": head.height, "max_pixels": max_pixels},
        )
    return head


def decode_checked(
    blob: bytes,
    max_pixels: int | None = DEFAULT_MAX_PIXELS,
    max_bytes: int | None = DEFAULT_MAX_BYTES,
    flags: int | None = None,
) -> np.ndarray:
    """Decode image bytes with OpenCV once :func:`check_image` has let them through.

    Args:
        blob: the encoded image.
        max_pixels: most pixels (width x height) the header may state; None = no limit.
        max_bytes: most bytes of `blob`; None = no limit.
        flags: OpenCV `imread` flags (default `IMREAD_UNCHANGED`: BGR(A), any depth).

    Returns:
        The decoded array as OpenCV gives it (H, W[, C]).

    Raises:
        ImageError: refused before decoding, not decodable, or decoded to another size than its
            header states.
    """
    import cv2

    head = check_image(blob, max_pixels, max_bytes)
    img = cv2.imdecode(
        np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED if flags is None else flags
    )
    if img is None or img.size == 0:
        raise ImageError(
            f"image payload could not be decoded ({head.format} header, {head.width}x"
            f"{head.height} px; expected PNG or JPEG bytes)", "bad_image",
            {"format": head.format},
        )
    if img.shape[:2] not in ((head.height, head.width), (head.width, head.height)):  # EXIF turn
        raise ImageError(
            f"image decodes to {img.shape[1]}x{img.shape[0]} px, its header says "
            f"{head.width}x{head.height}", "bad_image",
            {"width": head.width, "height": head.height},
        )
    return img
