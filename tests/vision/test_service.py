"""vision/segment and vision/info over a real Zenoh router, served by `serve vision`'s main."""

from __future__ import annotations

import argparse
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh

from colonypick.schemas.common import Empty, ErrorReply, ServiceInfo
from colonypick.schemas.keys import Keys
from colonypick.schemas.vision import SegmentReply, SegmentRequest
from colonypick.services.common.bus import RemoteError, call, call_blob
from colonypick.services.vision import service as vision_service
from colonypick.services.vision.inference import DEFAULT_WEIGHTS
from tests.conftest import ROOT, Router, run_cli, wait_for, wait_serving
from tests.vision.drawn import draw_plate

KEYS = Keys("local")
# the shared data folder sits beside the checkout
PHOTO = ROOT.parent / "shared" / "data" / "colony_v1i_yolov8" / "Original_img" / "05.E.coli.jpg"
needs_photo = pytest.mark.skipif(not PHOTO.exists(), reason=f"the shared photo {PHOTO} is not here")


def _png(img_rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))[1].tobytes()


def _start(router: Router, session: zenoh.Session, monkeypatch: pytest.MonkeyPatch,
           weights: Path) -> Iterator[None]:
    monkeypatch.setenv("COLONYPICK_VISION__WEIGHTS", str(weights))
    monkeypatch.setenv("COLONYPICK_VISION__THREADS", "1")
    args = argparse.Namespace(config=None, connect=[router.endpoint], listen=None,
                              station="local", mode="client")
    import colonypick.services.common.service as svc_mod

    started: list[object] = []
    real = svc_mod.run_service

    def run(name: str, cfg: Any, setup: Any, ready: Any = None) -> int:
        return real(name, cfg, setup, ready=lambda s, _handlers: started.append(s))

    monkeypatch.setattr(vision_service, "run_service", run)
    rc: list[int] = []
    thread = threading.Thread(target=lambda: rc.append(vision_service.main(args)), daemon=True)
    thread.start()
    assert wait_for(lambda: bool(started) or bool(rc), timeout=60), "vision did not start"
    assert not rc, f"vision exited with {rc}"
    wait_serving(session, "local", "vision")
    try:
        yield
    finally:
        started[0].stop_event.set()  # type: ignore[attr-defined]
        thread.join(timeout=10)
    assert rc == [0]


@pytest.fixture
def tiny_vision(router: Router, session: zenoh.Session, monkeypatch: pytest.MonkeyPatch,
                tiny_ckpt: Path) -> Iterator[None]:
    """`serve vision` with the tiny checkpoint trained by the tests."""
    yield from _start(router, session, monkeypatch, tiny_ckpt)


@pytest.fixture
def default_vision(router: Router, session: zenoh.Session, monkeypatch: pytest.MonkeyPatch
                   ) -> Iterator[None]:
    """`serve vision` with the shipped default weights."""
    yield from _start(router, session, monkeypatch, DEFAULT_WEIGHTS)


def _segment(session: zenoh.Session, blob: bytes, **req: Any
             ) -> tuple[SegmentReply, bytes | None]:
    return call_blob(session, KEYS.vision_segment, SegmentRequest(**req), SegmentReply,
                     timeout_s=30, blob=blob)


def _error(session: zenoh.Session, blob: bytes, **req: Any) -> RemoteError:
    with pytest.raises(RemoteError) as ei:
        _segment(session, blob, **req)
    return ei.value


def test_bad_inputs_get_typed_errors_and_the_service_keeps_serving(
        tiny_vision: None, session: zenoh.Session) -> None:
    rng = np.random.default_rng(0)
    plate, _, _ = draw_plate(rng, (640, 480), n=6)
    gray = cv2.imencode(".png", np.full((120, 160), 100, np.uint8))[1].tobytes()
    cases = {
        "undecodable": (b"\x89PNG but not really", "bad_image"),
        "grey": (gray, "bad_image"),
        "tiny": (_png(np.zeros((16, 16, 3), np.uint8)), "bad_size"),
        "no dish": (_png(np.full((480, 640, 3), 128, np.uint8)), "no_dish"),
    }
    for name, (blob, reason) in cases.items():
        err = _error(session, blob)
        assert err.error.code == "invalid_request", name
        assert err.error.details is not None and err.error.details["reason"] == reason, name
    assert _error(session, b"").error.code == "invalid_request"  # no bytes at all
    # a bad header (unknown strategy) is a typed error too
    replies = list(session.get(KEYS.vision_segment, payload=_png(plate), timeout=10,
                               attachment=b'{"strategy": "nearest"}'))
    assert len(replies) == 1 and replies[0].err is not None
    err_reply = ErrorReply.model_validate_json(bytes(replies[0].err.payload.to_bytes()))
    assert err_reply.code == "invalid_request" and "strategy" in err_reply.message
    # still serving: a real frame with its dish gets a reply
    reply, out = _segment(session, _png(plate))
    assert out is None and reply.width == 640 and reply.height == 480
    assert reply.dish is not None
    assert reply.timing.total_ms >= reply.timing.model_ms > 0


def test_a_dish_without_colonies_is_an_empty_list(default_vision: None,
                                                  session: zenoh.Session) -> None:
    rng = np.random.default_rng(1)
    empty, _, _ = draw_plate(rng, (640, 480), n=0)
    reply, _ = _segment(session, _png(empty))
    assert reply.dish is not None
    assert reply.colonies == [] and reply.n_pickable == 0
    # no dish is fine when the request says so
    reply, _ = _segment(session, _png(np.full((480, 640, 3), 128, np.uint8)), dish_mode="auto")
    assert reply.dish is None and reply.colonies == []


def test_info_names_the_model(tiny_vision: None, session: zenoh.Session, tiny_ckpt: Path) -> None:
    info = call(session, KEYS.vision_info, Empty(), ServiceInfo, timeout_s=10)
    assert info.service == "vision"
    assert info.extra["weights"] == str(tiny_ckpt)
    assert info.extra["input_size"] == [160, 120]
    assert info.extra["headroom"] == 2.0  # 640x480 frames at 320x240
    assert info.extra["backend"] == "onnx"  # no int8 copy beside these weights: float32
    assert "val_iou" in info.extra["training_metrics"]


@needs_photo
def test_default_weights_find_colonies_on_a_real_photo_with_mask(
        default_vision: None, session: zenoh.Session) -> None:
    blob = PHOTO.read_bytes()
    reply, mask_png = _segment(session, blob, return_mask=True)
    assert reply.width == 500 and reply.height == 500 and reply.dish is not None
    assert len(reply.colonies) >= 20 and reply.n_pickable >= 10
    assert mask_png is not None and reply.mask_encoding == "image/png"
    labels = cv2.imdecode(np.frombuffer(mask_png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert labels is not None
    assert labels.dtype == np.uint16 and labels.shape == (500, 500)
    assert int(labels.max()) == len(reply.colonies)
    for c in reply.colonies:
        if c.pickable:
            # the pick point is inside its own colony and inside the dish
            assert labels[round(c.pick.v), round(c.pick.u)] == c.id
            d = np.hypot(c.pick.u - reply.dish.center.u, c.pick.v - reply.dish.center.v)
            assert d < reply.dish.radius_px
            assert c.nearest_neighbour_px is None or c.nearest_neighbour_px >= 6.0


@needs_photo
def test_colonypick_query_with_a_real_photo_returns_pick_points(
        default_vision: None, router: Router) -> None:
    r = run_cli("query", "vision/segment", '{"strategy": "inscribed"}', "--file", str(PHOTO),
                "--connect", router.endpoint, "--timeout", "30", timeout=90)
    assert r.returncode == 0, r.stderr
    reply = SegmentReply.model_validate_json(r.stdout)
    assert reply.n_pickable > 0
    assert all(c.pick.u >= 0 and c.pick.v >= 0 for c in reply.colonies)


def test_the_config_headroom_reaches_the_network(tiny_ckpt: Path) -> None:
    from pydantic import ValidationError

    from colonypick.services.vision.config import VisionConfig

    h = vision_service.VisionHandlers(VisionConfig(weights=str(tiny_ckpt), headroom=1.0))
    assert h.segmenter.headroom == 1.0 and h.info()["headroom"] == 1.0
    with pytest.raises(ValidationError, match="headroom"):
        VisionConfig(headroom=0.5)
