"""The bus contract: typed request/reply, every failure a typed outcome, the service survives."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
from pydantic import Field

from colonypick.schemas.common import Empty, Message, ServiceInfo
from colonypick.services.common import bus
from colonypick.services.common.bus import (
    BusConfig,
    CallTimeout,
    NoReply,
    RemoteError,
    ServiceError,
    call,
    call_blob,
    serve,
    serve_blob,
    zenoh_config,
)


class Add(Message):
    a: float = Field(description="first")
    b: float = Field(description="second")


class Sum(Message):
    total: float = Field(description="a + b")


def add(req: Add) -> Sum:
    if req.a < 0:
        raise ServiceError("out_of_limits", "a must be >= 0", {"a": req.a})
    if req.a == 13:
        raise RuntimeError("unlucky")
    return Sum(total=req.a + req.b)


def test_it_should_round_trip_a_typed_request(session):
    served = serve(session, "t/add", Add, add)
    try:
        assert call(session, "t/add", Add(a=1, b=2.5), Sum, timeout_s=2).total == 3.5
    finally:
        served.undeclare()


def test_it_should_answer_invalid_json_with_invalid_request_and_keep_serving(session):
    served = serve(session, "t/add", Add, add)
    try:
        replies = list(session.get("t/add", payload=b"{not json", timeout=2))
        assert len(replies) == 1 and replies[0].err is not None
        err = bus.ErrorReply.model_validate_json(bytes(replies[0].err.payload.to_bytes()))
        assert err.code == "invalid_request"
        assert call(session, "t/add", Add(a=2, b=2), Sum, timeout_s=2).total == 4
    finally:
        served.undeclare()


def test_it_should_refuse_a_wrong_schema_naming_the_field(session):
    served = serve(session, "t/add", Add, add)
    try:
        with pytest.raises(RemoteError) as exc:
            call(session, "t/add", Sum(total=1), Sum, timeout_s=2)
        assert exc.value.code == "invalid_request"
        assert "a" in {e["loc"] for e in exc.value.error.details["errors"]}
        replies = list(session.get("t/add", payload=b'{"a": 1, "b": 2, "c": 3}', timeout=2))
        assert replies[0].err is not None  # extra fields are refused, not ignored
    finally:
        served.undeclare()


class Named(Message):
    values: dict[str, float] = Field(description="by name")


def test_a_refusal_does_not_echo_a_huge_field_name_back(session):
    """A 1 MB key, or thousands of bad fields, give a short invalid_request, not a 1 MB one."""
    served = serve(session, "t/named", Named, lambda req: Sum(total=0))
    try:
        many = ",".join(f'"k{i}": "x"' for i in range(5000))
        for body in ('{"values": {"' + "k" * 1_000_000 + '": "x"}}', '{"values": {' + many + "}}"):
            replies = list(session.get("t/named", payload=body.encode(), timeout=5))
            assert len(replies) == 1 and replies[0].err is not None
            raw = bytes(replies[0].err.payload.to_bytes())
            err = bus.ErrorReply.model_validate_json(raw)
            assert err.code == "invalid_request" and len(raw) < 8000
            assert 1 <= len(err.details["errors"]) <= bus.MAX_ERRORS
    finally:
        served.undeclare()


def test_an_oversized_request_is_refused_before_it_takes_a_slot(session):
    """A 2 MiB JSON body never reaches the handler nor the queue: with the one slot held by a
    running query it is still refused as invalid_request (bad_size), not busy."""
    release, entered, calls = threading.Event(), threading.Event(), []

    def held(req: Named) -> Sum:
        calls.append(req)
        entered.set()
        release.wait(10)
        return Sum(total=0)

    served = serve(session, "t/held", Named, held, queue_depth=1)
    try:
        first = threading.Thread(target=lambda: call(session, "t/held", Named(values={}), Sum,
                                                     timeout_s=10))
        first.start()
        assert entered.wait(5)
        big = b'{"values": {"k": "' + b"x" * (bus.MAX_REQUEST_BYTES + 1) + b'"}}'
        replies = list(session.get("t/held", payload=big, timeout=5))
        err = bus.ErrorReply.model_validate_json(bytes(replies[0].err.payload.to_bytes()))
        assert err.code == "invalid_request" and err.details["reason"] == "bad_size"
        with pytest.raises(RemoteError) as exc:  # a normal query finds the slot taken
            call(session, "t/held", Named(values={}), Sum, timeout_s=5)
        assert exc.value.code == "busy"
        release.set()
        first.join(10)
        assert len(calls) == 1 and served.in_flight == 0
    finally:
        release.set()
        served.undeclare()


def test_a_typed_service_error_and_a_crash_are_distinct_outcomes(session):
    served = serve(session, "t/add", Add, add)
    try:
        with pytest.raises(RemoteError) as typed:
            call(session, "t/add", Add(a=-1, b=0), Sum, timeout_s=2)
        assert typed.value.code == "out_of_limits"
        assert typed.value.error.details == {"a": -1}
        with pytest.raises(RemoteError) as crash:
            call(session, "t/add", Add(a=13, b=0), Sum, timeout_s=2)
        assert crash.value.code == "internal"
        assert "unlucky" in crash.value.error.message
        assert call(session, "t/add", Add(a=1, b=1), Sum, timeout_s=2).total == 2
    finally:
        served.undeclare()


def test_no_service_is_no_reply_and_fast(session):
    t0 = time.monotonic()
    with pytest.raises(NoReply):
        call(session, "t/nobody", Empty(), Sum, timeout_s=60)
    # fast: told there is nobody, not left waiting for the timeout (a generous half of it)
    assert time.monotonic() - t0 < 30


def test_a_slow_handler_is_a_timeout_and_the_service_keeps_serving(session):
    release = threading.Event()

    def slow(req: Add) -> Sum:
        if req.a == 99:
            release.wait(3)
        return Sum(total=req.a)

    served = serve(session, "t/slow", Add, slow, workers=2)
    try:
        with pytest.raises(CallTimeout):
            call(session, "t/slow", Add(a=99, b=0), Sum, timeout_s=0.3)
        release.set()
        assert call(session, "t/slow", Add(a=5, b=0), Sum, timeout_s=2).total == 5
    finally:
        served.undeclare()


def test_handlers_run_off_the_zenoh_callback_thread(session):
    names: list[str] = []

    def who(_req: Empty) -> Sum:
        names.append(threading.current_thread().name)
        return Sum(total=0)

    served = serve(session, "t/who", Empty, who)
    try:
        call(session, "t/who", Empty(), Sum, timeout_s=2)
        assert names and names[0].startswith("serve:t/who")
    finally:
        served.undeclare()


def test_image_bytes_travel_raw_with_the_header_in_the_attachment(session):
    blob = bytes(range(256)) * 300

    def echo(req: Add, data: bytes) -> tuple[Sum, bytes]:
        return Sum(total=req.a + len(data)), data[::-1]

    served = serve_blob(session, "t/blob", Add, echo)
    try:
        reply, data = call_blob(session, "t/blob", Add(a=1, b=0), Sum, timeout_s=2, blob=blob)
        assert reply.total == 1 + len(blob)
        assert data == blob[::-1]
        with pytest.raises(RemoteError) as exc:  # header without the image
            call(session, "t/blob", Add(a=1, b=0), Sum, timeout_s=2)
        assert exc.value.code == "invalid_request"
    finally:
        served.undeclare()


def test_clients_of_one_router_reach_each_other(router):
    server_cfg = router.client_config()
    with bus.open_session(server_cfg) as server, bus.open_session(server_cfg) as client:
        served = serve(server, "t/add", Add, add)
        try:
            # The router learns of the queryable asynchronously: poll until it routes.
            def routed() -> bool:
                try:
                    return call(client, "t/add", Add(a=40, b=2), Sum, timeout_s=2).total == 42
                except NoReply:
                    return False

            from tests.conftest import wait_for

            assert wait_for(routed, timeout=3)
        finally:
            served.undeclare()


def test_open_session_fails_clearly_without_a_router():
    from tests.conftest import free_port

    cfg = bus.BusConfig(connect=[f"tcp/127.0.0.1:{free_port()}"])
    with pytest.raises(bus.BusError, match="cannot open"):
        bus.open_session(cfg)


def test_service_info_model_round_trips():
    info = ServiceInfo(
        service="ik", station="local", host="h", pid=1, version="dev", started_at=0, uptime_s=1
    )
    assert ServiceInfo.model_validate_json(info.model_dump_json()) == info


def test_a_zenoh_files_endpoints_win_over_the_default_connect(tmp_path: Path) -> None:
    """A client file of `secure init` names its router's tls/ endpoint: the default connect must
    not replace it; a connect given explicitly does; a file with none gets the default."""
    f = tmp_path / "client.json5"
    f.write_text('{ connect: { endpoints: ["tls/localhost:7999"] } }')
    assert json.loads(zenoh_config(BusConfig(zenoh_config=str(f))).get_json(
        "connect/endpoints")) == ["tls/localhost:7999"]
    given = BusConfig(zenoh_config=str(f), connect=["tcp/127.0.0.1:7001"])
    assert json.loads(zenoh_config(given).get_json("connect/endpoints")) == ["tcp/127.0.0.1:7001"]
    bare = tmp_path / "bare.json5"
    bare.write_text("{}")
    assert json.loads(zenoh_config(BusConfig(zenoh_config=str(bare))).get_json(
        "connect/endpoints")) == ["tcp/127.0.0.1:7447"]
