"""One endpoint table: Keys, the registry, the service list and `Service.answer` agree with it."""

from __future__ import annotations

import threading
import time
from typing import get_args

import pytest
import zenoh
from pydantic import BaseModel

from colonypick.schemas import keys as keys_module
from colonypick.schemas.arm import (
    ArmState,
    HomeRequest,
    JointsReply,
    MoveReply,
    MoveRequest,
    StopRequest,
)
from colonypick.schemas.common import ERROR_CODES, ErrorCode
from colonypick.schemas.endpoints import SERVICES, TABLE, Endpoint, lookup, of_service
from colonypick.schemas.keys import Keys, key
from colonypick.schemas.registry import ENDPOINTS
from colonypick.services.common import bus
from colonypick.services.common.bus import RemoteError, ServiceError
from colonypick.services.common.service import Service
from tests.conftest import wait_for

KEYS_METHODS = {"alive", "info", "endpoint", "station", "alive_all"}


def test_every_row_is_a_keys_attribute_with_its_key_and_nothing_else_is():
    k = Keys("bench2")
    for e in TABLE:
        assert getattr(k, e.attr) == key("bench2", e.service, e.name) == (
            f"colonypick/bench2/{e.service}/{e.name}"
        )
    endpoint_attrs = {a for a in vars(k) if a not in KEYS_METHODS}
    assert endpoint_attrs == {e.attr for e in TABLE}


def test_the_declared_keys_attributes_are_the_rows_of_the_table():
    """The annotations a type checker reads name exactly the table's rows, in its order."""
    declared = [a for a in Keys.__annotations__ if a not in KEYS_METHODS]
    assert declared == [e.attr for e in TABLE]
    assert set(Keys.__annotations__.values()) == {"str"}


def test_the_keys_of_the_contract_stay_what_they_were():
    k = Keys("local")
    assert k.arm_move == "colonypick/local/arm/move"
    assert k.camera_preview == "colonypick/local/camera/preview"
    assert k.orchestrator_events == "colonypick/local/orchestrator/events"
    assert k.alive_all == "colonypick/local/alive/*"
    assert Keys("*").vision_segment == "colonypick/*/vision/segment"


def test_a_misspelt_key_names_the_real_ones():
    with pytest.raises(AttributeError, match="arm_move"):
        _ = Keys("local").arm_mvoe  # type: ignore[attr-defined]


def _names(models: tuple[type[BaseModel] | None, type[BaseModel] | None]) -> tuple[str | None, ...]:
    return tuple(None if m is None else m.__name__ for m in models)


# The contract's endpoints with their (request, reply) models; a change here is a wire change.
CONTRACT = {
    "camera/capture": ("CaptureRequest", "FrameHeader"),
    "camera/preview": (None, "FrameHeader"),
    "camera/info": ("Empty", "ServiceInfo"),
    "vision/segment": ("SegmentRequest", "SegmentReply"),
    "vision/info": ("Empty", "ServiceInfo"),
    "ik/solve": ("SolveRequest", "SolveReply"),
    "ik/fk": ("FKRequest", "FKReply"),
    "ik/info": ("Empty", "ServiceInfo"),
    "arm/move": ("MoveRequest", "MoveReply"),
    "arm/syringe": ("SyringeRequest", "SyringeReply"),
    "arm/home": ("HomeRequest", "JointsReply"),
    "arm/stop": ("StopRequest", "JointsReply"),
    "arm/state": (None, "ArmState"),
    "arm/info": ("Empty", "ServiceInfo"),
    "orchestrator/run": ("RunRequest", "RunReply"),
    "orchestrator/control": ("ControlRequest", "StatusReply"),
    "orchestrator/status": ("Empty", "StatusReply"),
    "orchestrator/destinations": ("DestinationsRequest", "DestinationsReply"),
    "orchestrator/events": (None, "Event"),
    "orchestrator/info": ("Empty", "ServiceInfo"),
}


def test_the_table_and_the_registry_are_the_contract():
    assert len(CONTRACT) == 20
    assert [(e.path, _names((e.request, e.reply))) for e in TABLE] == list(CONTRACT.items())
    assert list(ENDPOINTS) == list(CONTRACT)
    assert {path: _names(models) for path, models in ENDPOINTS.items()} == CONTRACT
    assert ENDPOINTS["arm/home"] == (HomeRequest, JointsReply)


def test_one_list_of_services_and_every_service_has_info():
    assert keys_module.SERVICES == ("camera", "vision", "ik", "arm", "orchestrator")
    assert SERVICES == ("camera", "vision", "ik", "arm", "orchestrator")
    for name in SERVICES:
        assert lookup(name, "info").kind == "queryable"
        assert of_service(name)[0].service == name
    assert [e.path for e in of_service("ik")] == ["ik/solve", "ik/fk", "ik/info"]


def test_paths_are_unique_and_publishers_have_no_request():
    assert len({e.path for e in TABLE}) == len(TABLE)
    assert {e.path for e in TABLE if e.kind == "publisher"} == {
        "camera/preview", "arm/state", "orchestrator/events"
    }
    with pytest.raises(ValueError, match="publisher"):
        Endpoint("arm", "state", "publisher", MoveRequest, ArmState)
    with pytest.raises(KeyError, match="arm has"):
        lookup("arm", "teleport")


def test_the_error_codes_stay_what_they_were():
    expected = (
        "invalid_request", "unreachable", "out_of_limits", "busy", "not_ready", "device_fault",
        "internal",
    )
    assert expected == ERROR_CODES
    assert get_args(ErrorCode) == expected


# ------------------------------------------------------------------------------------------
# the skeleton: endpoints and periodic publishers through the table
# ------------------------------------------------------------------------------------------
@pytest.fixture
def svc(bus_config):
    sess = bus.open_session(bus_config)
    s = Service("arm", sess, bus_config.station)
    try:
        yield s
    finally:
        s.close()
        sess.close()


def test_answer_validates_with_the_request_model_of_the_table(svc, session):
    seen: list[MoveRequest] = []

    def move(req: MoveRequest) -> MoveReply:
        seen.append(req)
        if "base_yaw" not in req.joints:
            raise ServiceError("out_of_limits", "only base_yaw here")
        return MoveReply(accepted=True, commanded=req.joints, servo_deg={}, elapsed_s=0.0)

    svc.answer("move", move)
    svc.start()
    k = svc.keys
    rep = bus.call(session, k.arm_move, MoveRequest(joints={"base_yaw": 0.1}), MoveReply, 5)
    assert rep.accepted and rep.commanded == {"base_yaw": 0.1}
    # a request of another endpoint's model is refused by the table's MoveRequest
    with pytest.raises(RemoteError) as err:
        bus.call(session, k.arm_move, HomeRequest(), MoveReply, 5)
    assert err.value.code == "invalid_request"
    with pytest.raises(RemoteError) as err:
        bus.call(session, k.arm_move, MoveRequest(joints={"elbow_pitch": 0.1}), MoveReply, 5)
    assert err.value.code == "out_of_limits"
    assert len(seen) == 2


def test_answer_refuses_publishers_and_unknown_endpoints(svc):
    with pytest.raises(ValueError, match="publisher"):
        svc.answer("state", lambda _r: JointsReply(joints={}))
    with pytest.raises(KeyError, match="teleport"):
        svc.answer("teleport", lambda _r: JointsReply(joints={}))
    with pytest.raises(ValueError, match="queryable"):
        svc.publish_every("move", 0.1, lambda: None)


def _state(n: int) -> ArmState:
    return ArmState(stamp=float(n), connected=True, joints={}, targets={}, moving=False)


def test_a_periodic_publisher_publishes_and_stops_on_close(bus_config, session):
    got: list[ArmState] = []
    sub = session.declare_subscriber(
        Keys(bus_config.station).arm_state,
        lambda s: got.append(bus.decode_sample(s, ArmState)[0]),
    )
    calls = {"n": 0}

    def produce() -> ArmState | None:
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("one bad tick")  # logged, the schedule goes on
        if calls["n"] == 3:
            raise ServiceError("device_fault", "no link")  # skipped quietly
        if calls["n"] == 4:
            return None  # nothing this time
        return _state(calls["n"])

    sess = bus.open_session(bus_config)
    s = Service("arm", sess, bus_config.station)
    try:
        thread = s.publish_every("state", 0.02, produce)
        assert thread.name == "arm-state" and thread.is_alive()
        assert wait_for(lambda: len(got) >= 3, timeout=10)
        assert [st.stamp for st in got[:2]] == [1.0, 5.0]
        s.close()
        assert not thread.is_alive()
        n_calls, n_got = calls["n"], len(got)
        time.sleep(0.2)
        assert calls["n"] == n_calls and len(got) == n_got  # nothing after close
    finally:
        s.close()
        sess.close()
        sub.undeclare()


def test_every_waits_one_period_first_when_asked(bus_config):
    sess = bus.open_session(bus_config)
    s = Service("camera", sess, bus_config.station)
    called = threading.Event()
    t0 = time.monotonic()
    first: list[float] = []

    def fn() -> None:
        if not first:
            first.append(time.monotonic() - t0)
        called.set()

    try:
        with pytest.raises(ValueError, match="period_s"):
            s.every(0.0, fn, name="never")
        s.every(0.3, fn, name="late", first_now=False)
        assert called.wait(5)
        assert first[0] >= 0.25
    finally:
        s.close()
        sess.close()


def test_a_sample_of_the_wrong_model_is_not_published(bus_config, session, caplog):
    got: list[zenoh.Sample] = []
    sub = session.declare_subscriber(Keys(bus_config.station).arm_state, got.append)
    sess = bus.open_session(bus_config)
    s = Service("arm", sess, bus_config.station)
    try:
        s.publish_every("state", 0.02, lambda: JointsReply(joints={}))
        assert wait_for(lambda: "publishes ArmState" in caplog.text, timeout=5)
        assert got == []
    finally:
        s.close()
        sess.close()
        sub.undeclare()


def test_call_endpoint_takes_key_and_models_from_the_table(svc, session, bus_config):
    def home(req: HomeRequest) -> JointsReply:
        return JointsReply(joints={"base_yaw": 0.0 if req.wait else 1.0})

    svc.answer("home", home)
    svc.start()
    st = bus_config.station
    rep = bus.call_endpoint(session, st, "arm/home", HomeRequest(wait=False), timeout_s=5)
    assert isinstance(rep, JointsReply) and rep.joints == {"base_yaw": 1.0}
    with pytest.raises(TypeError, match="takes HomeRequest"):
        bus.call_endpoint(session, st, "arm/home", MoveRequest(joints={"base_yaw": 0.1}))
    with pytest.raises(ValueError, match="publisher"):
        bus.call_endpoint(session, st, "arm/state", HomeRequest())
    with pytest.raises(ValueError, match="call_blob"):
        bus.call_endpoint(session, st, "vision/segment", HomeRequest())
    with pytest.raises(bus.NoReply):
        bus.call_endpoint(session, st, "arm/stop", StopRequest(), timeout_s=1)
