"""`Service.answer` holds a handler to the reply model of its row in the endpoint table."""

from __future__ import annotations

import logging
from collections.abc import Iterator

import pytest

from colonypick.schemas.arm import HomeRequest, JointsReply, MoveReply, MoveRequest
from colonypick.schemas.camera import CaptureRequest, FrameHeader
from colonypick.services.common import bus
from colonypick.services.common.bus import RemoteError
from colonypick.services.common.service import Service


def _service(name: str, bus_config: bus.BusConfig) -> Iterator[Service]:
    sess = bus.open_session(bus_config)
    s = Service(name, sess, bus_config.station)
    try:
        yield s
    finally:
        s.close()
        sess.close()


@pytest.fixture
def arm(bus_config) -> Iterator[Service]:
    yield from _service("arm", bus_config)


@pytest.fixture
def camera(bus_config) -> Iterator[Service]:
    yield from _service("camera", bus_config)


def _header() -> FrameHeader:
    return FrameHeader(seq=1, stamp=0.0, width=2, height=1, encoding="image/png", source="sim")


def test_a_reply_of_another_model_is_an_internal_error_and_logged(arm, session, caplog) -> None:
    calls: list[HomeRequest] = []

    def home(req: HomeRequest) -> JointsReply:
        calls.append(req)
        if req.wait:
            return JointsReply(joints={"base_yaw": 0.0})
        wrong = MoveReply(accepted=True, commanded={}, servo_deg={}, elapsed_s=0.0)
        return wrong  # type: ignore[return-value]

    arm.answer("home", home)
    arm.start()
    k = arm.keys
    assert bus.call(session, k.arm_home, HomeRequest(wait=True), JointsReply, 5).joints == {
        "base_yaw": 0.0
    }
    log = "colonypick.services.common.service"
    with caplog.at_level(logging.ERROR, logger=log), pytest.raises(RemoteError) as err:
        bus.call(session, k.arm_home, HomeRequest(wait=False), JointsReply, 5)
    assert err.value.code == "internal"
    assert err.value.error.message == (
        "arm/home answered MoveReply, not its reply model JointsReply"
    )
    assert "the handler of arm/home answered MoveReply" in caplog.text
    assert len(calls) == 2
    # the endpoint keeps serving after the bad reply
    assert bus.call(session, k.arm_home, HomeRequest(wait=True), JointsReply, 5).joints == {
        "base_yaw": 0.0
    }


def test_bytes_only_where_the_row_carries_them(arm, camera, session) -> None:
    arm.answer("move", lambda req: (MoveReply(accepted=True, commanded=req.joints, servo_deg={},
                                              elapsed_s=0.0), b"\x00"))  # fmt: skip
    camera.answer("capture", lambda _req: (_header(), b"png"))
    arm.start()
    camera.start()
    with pytest.raises(RemoteError) as err:
        bus.call(session, arm.keys.arm_move, MoveRequest(joints={"base_yaw": 0.1}), MoveReply, 5)
    assert err.value.code == "internal"
    assert err.value.error.message == "arm/move answered bytes, which its reply does not carry"
    header, data = bus.call_blob(
        session, camera.keys.camera_capture, CaptureRequest(), FrameHeader, 5
    )
    assert header.width == 2 and data == b"png"


def test_a_tuple_of_the_wrong_model_is_refused_too(camera, session) -> None:
    camera.answer("capture", lambda _req: (JointsReply(joints={}), b"png"))
    camera.start()
    with pytest.raises(RemoteError) as err:
        bus.call_blob(session, camera.keys.camera_capture, CaptureRequest(), FrameHeader, 5)
    assert err.value.code == "internal"
    assert "answered JointsReply, not its reply model FrameHeader" in err.value.error.message
