"""Images are measured from their header before they are decoded (services/common/images.py).

A 20000 x 20000 PNG is 1.2 MB on the wire and 1.2 GB decoded: through the real vision service it
must be `invalid_request` in milliseconds without the big buffer ever being allocated, while a big
image within the limit still segments. The JPEG and BMP headers are read the same way, and a
format whose size cannot be read up front is refused even where OpenCV would decode it.
"""

from __future__ import annotations

import io
import resource
import struct
import time
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh
from PIL import Image

from bench.bad_inputs import bmp_with_size, jpeg_with_size, png_bomb
from colonypick.schemas.keys import Keys
from colonypick.schemas.vision import SegmentReply, SegmentRequest
from colonypick.services.common.bus import RemoteError, call_blob
from colonypick.services.common.config import load_config
from colonypick.services.common.images import (
    DEFAULT_MAX_PIXELS,
    ImageError,
    check_image,
    decode_checked,
)
from colonypick.services.vision.config import VisionConfig
from tests.vision.drawn import draw_plate
from tests.vision.test_service import default_vision  # noqa: F401 - the fixture

KEYS = Keys("local")

DECODE_WOULD_TAKE_MS = 2000
"""Far under what decoding the bomb takes (~8 s) and far over the header check (~5 ms): a refusal
faster than this was not decoded, on a loaded 2-core machine too."""


def _segment(session: zenoh.Session, blob: bytes, **req: Any) -> SegmentReply:
    reply, _ = call_blob(session, KEYS.vision_segment, SegmentRequest(**req), SegmentReply,
                         timeout_s=60, blob=blob)
    return reply


def _refusal(session: zenoh.Session, blob: bytes) -> tuple[RemoteError, float]:
    t0 = time.perf_counter()
    with pytest.raises(RemoteError) as ei:
        _segment(session, blob)
    return ei.value, (time.perf_counter() - t0) * 1e3


def _max_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


def test_the_bomb_builder_makes_a_real_png() -> None:
    small = png_bomb(1000, 777)
    img = cv2.imdecode(np.frombuffer(small, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape == (777, 1000, 3) and int(img.max()) == 0
    with Image.open(io.BytesIO(small)) as im:
        im.load()  # Pillow checks the CRCs and the zlib stream to its end
        assert im.size == (1000, 777)
    bomb = png_bomb(20000, 20000)
    assert len(bomb) < 2_000_000
    assert bomb[12:16] == b"IHDR" and struct.unpack(">II", bomb[16:24]) == (20000, 20000)
    # the same chunks, repeated: a smaller bomb of the same build decodes whole
    mid = png_bomb(3000, 2000)
    img = cv2.imdecode(np.frombuffer(mid, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.shape == (2000, 3000, 3)


def test_a_20000x20000_png_is_refused_in_milliseconds_and_never_decoded(
    default_vision: None, session: zenoh.Session  # noqa: F811
) -> None:
    bomb = png_bomb(20000, 20000)
    rss0 = _max_rss_mb()  # the service runs in this process: its peak is ours
    times = []
    for _ in range(3):
        err, ms = _refusal(session, bomb)
        times.append(ms)
        assert err.code == "invalid_request"
        assert err.error.details is not None
        assert err.error.details["reason"] == "bad_size"
        assert err.error.details["cause"] == "too_many_pixels"
    # not a speed target (bench/bad_inputs.py measures that): decoding it takes ~8 s
    assert max(times) < DECODE_WOULD_TAKE_MS, times
    assert _max_rss_mb() - rss0 < 300  # decoding it would take 1.2 GB
    # one just over the configured limit says its size and the limit
    err, ms = _refusal(session, png_bomb(4097, 4097))
    assert ms < DECODE_WOULD_TAKE_MS
    assert err.error.details is not None
    assert err.error.details["width"] == 4097 and err.error.details["max_pixels"] == (
        DEFAULT_MAX_PIXELS)
    # and the service goes on serving
    rng = np.random.default_rng(0)
    plate, _, _ = draw_plate(rng, (640, 480), n=4)
    png = cv2.imencode(".png", cv2.cvtColor(plate, cv2.COLOR_RGB2BGR))[1].tobytes()
    assert _segment(session, png).width == 640


def test_a_big_image_within_the_limit_still_segments_and_jpeg_headers_are_measured_too(
    default_vision: None, session: zenoh.Session  # noqa: F811
) -> None:
    rng = np.random.default_rng(2)
    plate, _, _ = draw_plate(rng, (640, 480), n=5)
    big = cv2.resize(plate, (2560, 1920), interpolation=cv2.INTER_LINEAR)  # 4.9 MP
    jpg = cv2.imencode(".jpg", cv2.cvtColor(big, cv2.COLOR_RGB2BGR))[1].tobytes()
    reply = _segment(session, jpg, dish_mode="auto")
    assert (reply.width, reply.height) == (2560, 1920)
    # a real 5000 x 4000 JPEG (20 MP, over the 16.8 MP default): refused from its header
    over = cv2.imencode(".jpg", np.zeros((4000, 5000, 3), np.uint8))[1].tobytes()
    err, ms = _refusal(session, over)
    assert ms < DECODE_WOULD_TAKE_MS and err.error.details is not None
    assert (err.error.details["width"], err.error.details["height"]) == (5000, 4000)
    # a JPEG whose frame header claims 60000 x 60000
    err, ms = _refusal(session, jpeg_with_size(60000, 60000))
    assert ms < DECODE_WOULD_TAKE_MS and err.error.details is not None
    assert err.error.details["cause"] == "too_many_pixels"


def test_every_supported_format_is_measured_from_its_header() -> None:
    img = np.zeros((48, 64, 3), np.uint8)
    for ext, fmt in [(".png", "PNG"), (".jpg", "JPEG"), (".bmp", "BMP"), (".tiff", "TIFF"),
                     (".webp", "WEBP"), (".ppm", "PPM")]:
        head = check_image(cv2.imencode(ext, img)[1].tobytes())
        assert (head.width, head.height, head.format) == (64, 48, fmt), ext
    with pytest.raises(ImageError) as ei:
        check_image(bmp_with_size(30000, 30000))
    assert ei.value.cause == "too_many_pixels"


def test_a_format_whose_size_is_not_read_up_front_is_refused_though_opencv_reads_it() -> None:
    hdr = cv2.imencode(".hdr", np.zeros((8, 8, 3), np.float32))[1].tobytes()
    assert cv2.imdecode(np.frombuffer(hdr, np.uint8), cv2.IMREAD_UNCHANGED) is not None
    with pytest.raises(ImageError) as ei:
        decode_checked(hdr)
    assert ei.value.cause == "bad_format" and ei.value.details["reason"] == "bad_image"


def test_the_limits_are_the_vision_config_and_bound_the_payload_bytes(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("COLONYPICK_VISION__MAX_PIXELS", str(640 * 480))
    monkeypatch.setenv("COLONYPICK_VISION__MAX_IMAGE_BYTES", "100000")
    cfg = load_config(VisionConfig, None, "vision", {})
    assert (cfg.max_pixels, cfg.max_image_bytes) == (640 * 480, 100_000)
    assert VisionConfig().max_pixels == DEFAULT_MAX_PIXELS >= 4096 * 3072
    png = cv2.imencode(".png", np.zeros((480, 641, 3), np.uint8))[1].tobytes()
    with pytest.raises(ImageError, match="at most 307200 pixels"):
        decode_checked(png, cfg.max_pixels, cfg.max_image_bytes)
    assert decode_checked(png, 641 * 480, cfg.max_image_bytes).shape == (480, 641, 3)
    with pytest.raises(ImageError) as ei:
        decode_checked(png + bytes(200_000), cfg.max_pixels, cfg.max_image_bytes)
    assert ei.value.cause == "too_large" and ei.value.details["max_bytes"] == 100_000
