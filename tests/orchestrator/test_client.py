"""The station client's one call path against real Zenoh queryables: what it sends again, what
each typed error becomes, and how a missing service shows to the operator."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from pydantic import BaseModel

from colonypick.schemas.arm import (
    HomeRequest,
    MoveReply,
    MoveRequest,
    SyringeReply,
    SyringeRequest,
)
from colonypick.schemas.camera import CaptureRequest, FrameHeader
from colonypick.schemas.common import Empty, ErrorReply, Point3, Pose
from colonypick.schemas.endpoints import lookup
from colonypick.schemas.ik import (
    FKReply,
    FKRequest,
    IKResult,
    IKSolution,
    SolveReply,
    SolveRequest,
)
from colonypick.schemas.orchestrator import ControlRequest, RunRequest
from colonypick.schemas.vision import SegmentRequest
from colonypick.services.common.bus import ServiceError, open_session, serve, serve_blob
from colonypick.services.orchestrator.client import (
    BUSY_BACKOFF_S,
    ColonyFailed,
    DeviceFault,
    Endpoint,
    Retake,
    RunFault,
    StationClient,
    arm_failure,
    colony_failure,
)
from colonypick.services.orchestrator.config import OrchestratorConfig
from colonypick.services.orchestrator.journal import Journal
from colonypick.services.orchestrator.runner import Orchestrator
from tests.conftest import wait_for
from tests.orchestrator.doubles import orchestrator_yaml


class Waits:
    """Records how the client waited; pauses end when their condition holds."""

    def __init__(self) -> None:
        self.needed: list[tuple[str, ...]] = []
        self.slept: list[float] = []
        self.pauses: list[str] = []

    def need(self, services: Sequence[str]) -> None:
        self.needed.append(tuple(services))

    def paused(self, reason: str, until: Callable[[], bool]) -> None:
        self.pauses.append(reason)
        assert wait_for(until, timeout=5)

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        time.sleep(seconds)


class Script:
    """A handler that answers from a list: a `ServiceError` is raised, anything else returned."""

    def __init__(self, *answers: Any) -> None:
        self.answers = list(answers)
        self.calls = 0
        self.requests: list[Any] = []

    def __call__(self, _req: Any, _data: bytes | None = None) -> Any:
        self.calls += 1
        self.requests.append(_req)
        if self.calls > 10:  # a client that retries what it must not: `internal` ends its loop
            raise RuntimeError("sent again and again")
        answer = self.answers[min(self.calls, len(self.answers)) - 1]
        if isinstance(answer, ServiceError):
            raise answer
        return answer


class Client:
    """A `StationClient` on its own session and the session its test serves on."""

    def __init__(self, router: Any, tmp: Path, **cfg: Any) -> None:
        self.cfg = OrchestratorConfig.model_validate(
            orchestrator_yaml(tmp, router.endpoint, **{"retry_wait_s": 0.01, **cfg})
        )
        self.serving = open_session(router.client_config())
        self.session = open_session(self.cfg.bus)
        self.waits = Waits()
        self.events: list[tuple[str, dict[str, Any]]] = []
        self.client = StationClient(
            self.session, self.cfg, self.waits, lambda e, **d: self.events.append((e, d))
        )
        self.served: list[Any] = []

    def serve(
        self, key: str, request: type[BaseModel], script: Callable[..., Any], blob: bool = False
    ) -> None:
        fn = serve_blob if blob else serve
        self.served.append(fn(self.serving, key, request, script))  # type: ignore[operator]
        # a probe the queryable refuses before its handler (not UTF-8 / no image bytes), so
        # the test's first call cannot race the declaration
        probe = None if blob else b"\xff"
        assert wait_for(lambda: any(r.err is not None for r in self.session.get(
            key, payload=probe, timeout=0.5)), timeout=5)  # fmt: skip

    def names(self) -> list[str]:
        return [e for e, _d in self.events]

    def close(self) -> None:
        for s in self.served:
            s.undeclare()
        self.client.close()
        self.session.close()
        self.serving.close()


@pytest.fixture
def client(router, tmp_path) -> Iterator[Callable[..., Client]]:
    made: list[Client] = []

    def make(**cfg: Any) -> Client:
        c = Client(router, tmp_path, **cfg)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


QUEUE_FULL = {"key": "k", "queue_depth": 8, "in_flight": 8}
"""The details of the bus's busy: a full queue."""


def _png(width: int = 8, height: int = 6) -> bytes:
    ok, buf = cv2.imencode(".png", np.zeros((height, width, 3), np.uint8))
    assert ok
    return buf.tobytes()


def _header(width: int = 8, height: int = 6) -> FrameHeader:
    return FrameHeader(seq=1, stamp=0.0, width=width, height=height, encoding="image/png",
                       source="sim")  # fmt: skip


def _move(c: Client) -> Any:
    return c.client.move({"base_yaw": 0.1, "syringe_plunger": 0.0})


def _aspirate(c: Client) -> Any:
    return c.client.syringe("aspirate", 2.0)


def _solve(c: Client) -> Any:
    return c.client.solve([(0.1, 0.0, 0.01)])


def _fk(c: Client) -> Any:
    return c.client.fk({"base_yaw": 0.0}, "syringe_tip")


def _capture(c: Client) -> Any:
    return c.client.capture()


def _segment(c: Client) -> Any:
    return c.client.segment(_png(), "inscribed")


# (method, key name, request model, blob, error code, failure it must become, its text)
CASES = [
    (_move, "arm_move", MoveRequest, False, "device_fault", DeviceFault, "arm/move: no"),
    (_move, "arm_move", MoveRequest, False, "out_of_limits", ColonyFailed,
     "out_of_limits: arm/move: no"),
    (_aspirate, "arm_syringe", SyringeRequest, False, "device_fault", DeviceFault,
     "arm/syringe: no"),
    (_aspirate, "arm_syringe", SyringeRequest, False, "invalid_request", ColonyFailed,
     "invalid_request: arm/syringe: no"),
    (_solve, "ik_solve", SolveRequest, False, "unreachable", ColonyFailed,
     "unreachable: ik/solve: no"),
    (_solve, "ik_solve", SolveRequest, False, "device_fault", ColonyFailed,
     "device_fault: ik/solve: no"),
    (_fk, "ik_fk", FKRequest, False, "internal", ColonyFailed, "internal: ik/fk: no"),
    (_capture, "camera_capture", CaptureRequest, False, "device_fault", RunFault, "camera: no"),
    (_capture, "camera_capture", CaptureRequest, False, "internal", Retake,
     "camera frames do not decode"),
    (_segment, "vision_segment", SegmentRequest, True, "invalid_request", Retake,
     "vision cannot read the camera frames"),
    (_segment, "vision_segment", SegmentRequest, True, "internal", RunFault,
     "vision/segment: internal: no"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("method", "key", "request_type", "blob", "code", "failure", "text"),
    CASES,
    ids=[f"{c[1]}-{c[4]}" for c in CASES],
)
def test_every_endpoint_sends_busy_again_and_turns_a_typed_error_into_its_failure(
    client, method, key, request_type, blob, code, failure, text
) -> None:
    c = client()
    script = Script(ServiceError("busy", "later", QUEUE_FULL), ServiceError(code, "no"))
    c.serve(getattr(c.client.keys, key), request_type, script, blob=blob)
    with pytest.raises(failure) as exc:
        method(c)
    assert str(exc.value) == text
    assert script.calls == 2  # busy was sent again, the typed error never is
    # busy: a short backoff (capped at retry_wait_s), quietly: no event, no pause
    assert c.waits.slept == [min(BUSY_BACKOFF_S, c.cfg.retry_wait_s)]
    assert c.waits.pauses == []
    service = key.split("_")[0]
    assert c.waits.needed == [(service,), (service,)]  # each send waited for the service's token
    assert [d for e, d in c.events if e == f"{service}.call.failed"] == []
    failed = [d for e, d in c.events if e.endswith(".failed") and ".call." not in e]
    if service == "ik":  # ik calls have no lifecycle events of their own
        assert failed == []
    else:
        assert failed == [{"code": code, "error": "no"}]


def test_a_services_own_busy_is_a_failure_the_operator_sees(client) -> None:
    """busy without the bus's queue details (the arm: another motion in progress) is not waited
    out quietly: an event per try, retry_wait_s between tries, as any transient failure."""
    c = client()
    reply = MoveReply(accepted=True, commanded={"base_yaw": 0.1}, servo_deg={"base_yaw": 90.0},
                      reached={"base_yaw": 0.1}, elapsed_s=0.1)  # fmt: skip
    script = Script(ServiceError("busy", "another motion is in progress"), reply)
    c.serve(c.client.keys.arm_move, MoveRequest, script)
    assert _move(c) == {"base_yaw": 0.1}
    assert c.waits.slept == [c.cfg.retry_wait_s]
    fails = [d for e, d in c.events if e == "arm.call.failed"]
    assert [f["error"] for f in fails] == ["arm answered busy: another motion is in progress"]


def test_unreachable_is_never_sent_again(client) -> None:
    c = client()
    script = Script(ServiceError("unreachable", "too far"))
    c.serve(c.client.keys.arm_move, MoveRequest, script)
    with pytest.raises(ColonyFailed) as exc:
        _move(c)
    assert exc.value.code == "unreachable" and exc.value.message == "arm/move: too far"
    assert script.calls == 1 and c.waits.slept == [] and c.waits.pauses == []
    assert c.names() == ["arm.move.started", "arm.move.failed"]


def test_transient_failures_pause_the_run_after_three_in_a_row(client) -> None:
    c = client()
    reply = MoveReply(accepted=True, commanded={"base_yaw": 0.1}, servo_deg={"base_yaw": 90.0},
                      reached={"base_yaw": 0.0995}, elapsed_s=0.1)  # fmt: skip
    busy = ServiceError("not_ready", "homing")
    script = Script(busy, busy, busy, busy, reply)
    c.serve(c.client.keys.arm_move, MoveRequest, script)
    assert _move(c) == {"base_yaw": 0.0995}
    assert script.calls == 5
    assert all(r.joints == {"base_yaw": 0.1} for r in script.requests)  # never the plunger
    assert c.waits.slept == [c.cfg.retry_wait_s] * 2  # the first two wait quietly
    assert c.waits.pauses == ["arm answered not_ready: homing"] * 2  # then the run shows why
    assert c.client.current_joints() == {"base_yaw": 0.0995}  # no arm/state: the last move's
    assert c.names()[-1] == "arm.move.completed"


def test_busy_backs_off_doubling_from_the_hint_up_to_retry_wait(client) -> None:
    c = client(retry_wait_s=0.2)
    reply = FKReply(poses={})
    hinted = ServiceError("busy", "full", {**QUEUE_FULL, "retry_after_s": 0.5})
    full = ServiceError("busy", "full", QUEUE_FULL)
    script = Script(full, full, hinted, full, reply)
    c.serve(c.client.keys.ik_fk, FKRequest, script)
    ep = Endpoint.of(c.cfg.bus.station, "ik/fk", 5.0, colony_failure("ik/fk"))
    assert c.client.request(ep, FKRequest(joints={}, links=[])) == reply
    # 0.02, 0.04, then the larger of the backoff and the hint (0.5) capped at retry_wait_s, then
    # the backoff again (0.16)
    assert c.waits.slept == pytest.approx([0.02, 0.04, 0.2, 0.16])
    assert c.events == [] and c.waits.pauses == []


def test_busy_for_a_whole_timeout_is_a_transient_failure(client) -> None:
    c = client()
    reply = FKReply(poses={})
    free_at = time.monotonic() + 0.6
    calls = []

    def busy_then_free(_req: FKRequest) -> FKReply:
        calls.append(1)
        if time.monotonic() < free_at:
            raise ServiceError("busy", "full", {**QUEUE_FULL, "retry_after_s": 0.05})
        return reply

    c.serve(c.client.keys.ik_fk, FKRequest, busy_then_free)
    ep = Endpoint.of(c.cfg.bus.station, "ik/fk", 0.2, colony_failure("ik/fk"))
    assert c.client.request(ep, FKRequest(joints={}, links=[])) == reply
    # past the call's 0.2 s of busy replies it counts as a failure the operator sees
    fails = [d for e, d in c.events if e == "ik.call.failed"]
    assert fails and fails[0] == {"key": ep.key, "error": "ik answered busy: full", "attempt": 1}
    # within the window, it waited the hint (capped at retry_wait_s = 0.01 here)
    assert set(c.waits.slept) == {0.01}


def test_a_reply_that_breaks_its_schema_is_internal_and_not_sent_again(client) -> None:
    c = client()
    script = Script(Empty())  # not a FKReply
    c.serve(c.client.keys.ik_fk, FKRequest, script)
    with pytest.raises(ColonyFailed) as exc:
        _fk(c)
    assert exc.value.code == "internal"
    assert exc.value.message.startswith("ik/fk: bad reply from ik:")
    assert script.calls == 1


def test_a_failed_home_is_an_event_not_a_failure(client) -> None:
    c = client()
    script = Script(ServiceError("device_fault", "servo 2 stalled"))
    c.serve(c.client.keys.arm_home, HomeRequest, script)
    c.client.home()
    assert script.calls == 1
    assert c.events == [("arm.home.failed", {"code": "device_fault", "error": "servo 2 stalled"})]


def test_an_unanswered_command_that_took_effect_is_not_sent_again(client) -> None:
    c = client()
    release = threading.Event()
    calls = []

    def slow(_req: SyringeRequest) -> SyringeReply:
        calls.append(1)
        release.wait(5)
        return SyringeReply(plunger_m=0.0, held_ul=2.0, elapsed_s=0.0)

    c.serve(c.client.keys.arm_syringe, SyringeRequest, slow)
    ep = Endpoint.of(c.cfg.bus.station, "arm/syringe", 0.3, arm_failure("arm/syringe"))
    took = SyringeReply(plunger_m=float("nan"), held_ul=2.0, elapsed_s=0.0)
    req = SyringeRequest(action="aspirate", volume_ul=2.0, timeout_s=1.0)
    try:
        rep = c.client.request(ep, req, done=lambda: took)
    finally:
        release.set()
    assert rep is took and len(calls) == 1
    assert c.names() == []  # the answer came from `done`: nothing failed


def test_an_unanswered_call_is_sent_again_when_nothing_says_it_took_effect(client) -> None:
    c = client()
    # no queryable on ik/fk at first: the call gets no reply and is sent again
    ep = Endpoint.of(c.cfg.bus.station, "ik/fk", 0.3, colony_failure("ik/fk"))
    fk_key = c.client.keys.ik_fk
    pose = Pose(position=(0.0, 0.0, 0.0), quaternion_xyzw=(0.0, 0.0, 0.0, 1.0),
                matrix=np.eye(4).tolist())  # fmt: skip
    reply = FKReply(poses={"t": pose})
    later = threading.Timer(
        0.3, lambda: c.served.append(serve(c.serving, fk_key, FKRequest, Script(reply)))
    )
    later.start()
    try:
        rep = c.client.request(ep, FKRequest(joints={}, links=["t"]), done=lambda: None)
    finally:
        later.cancel()
    assert np.allclose(rep.poses["t"].matrix, np.eye(4))
    fails = [d for e, d in c.events if e == "ik.call.failed"]
    assert fails and all(d["error"].startswith("ik did not answer") for d in fails)


def test_a_solve_reply_without_a_solution_fails_the_colony_with_its_code(client) -> None:
    c = client()
    near, far = Point3(x=0.1, y=0.0, z=0.0), Point3(x=0.5, y=0.0, z=0.0)
    sol = IKSolution(joints={"base_yaw": 0.1}, reached=near, error_m=0.0, raw_error_m=0.0,
                     mode=0, mode_weight=1.0)  # fmt: skip
    err = ErrorReply(code="unreachable", message="outside the workspace")
    rep = SolveReply(results=[IKResult(target=near, solution=sol), IKResult(target=far, error=err)],
                     latency_ms=0.1)  # fmt: skip
    c.serve(c.client.keys.ik_solve, SolveRequest, Script(rep))
    with pytest.raises(ColonyFailed) as exc:
        c.client.solve([(0.1, 0.0, 0.0), (0.5, 0.0, 0.0)])
    assert exc.value.code == "unreachable"
    assert exc.value.message == "(0.5000, 0.0000, 0.0000) m: outside the workspace"


def test_a_frame_is_checked_against_its_header(client) -> None:
    c = client()
    script = Script((_header(8, 6), _png(8, 6)), (_header(8, 6), _png(4, 4)), (_header(), b"x"))
    c.serve(c.client.keys.camera_capture, CaptureRequest, script)
    frame = c.client.capture()
    assert frame.image.shape == (6, 8, 3) and frame.data == _png(8, 6)
    for error in ("frame size differs", "could not be decoded"):
        c.events.clear()
        with pytest.raises(Retake):
            c.client.capture()
        assert c.events[-1][0] == "camera.capture.failed"
        assert error in c.events[-1][1]["error"]


def test_a_frame_over_max_frame_pixels_is_refused_from_its_header(client) -> None:
    c = client(max_frame_pixels=47)
    script = Script((_header(8, 6), _png(8, 6)), (_header(6, 6), _png(6, 6)))
    c.serve(c.client.keys.camera_capture, CaptureRequest, script)
    with pytest.raises(Retake):
        c.client.capture()  # 48 pixels
    assert "47" in c.events[-1][1]["error"]
    assert c.client.capture().image.shape == (6, 6, 3)  # 36


def test_a_missing_service_pauses_the_run_with_its_name(router, tmp_path) -> None:
    cfg = OrchestratorConfig.model_validate(orchestrator_yaml(tmp_path, router.endpoint))
    session = open_session(cfg.bus)
    journal = Journal(cfg.journal_file())
    orch = Orchestrator(session, cfg, journal)
    token = None
    try:
        rep = orch.start_run(RunRequest())
        assert wait_for(lambda: orch.status().state == "PAUSED", timeout=10)
        st = orch.status()
        assert st.reason == "waiting for arm (no liveliness token)"  # the hover needs the arm
        assert st.missing_services == ["camera", "vision", "ik", "arm"]
        assert journal.run(rep.run_id).state == "paused"
        token = session.liveliness().declare_token(orch.keys.alive("ik"))
        assert wait_for(lambda: orch.missing() == ["camera", "vision", "arm"], timeout=5)
        assert orch.status().state == "PAUSED"
        orch.control(ControlRequest(action="abort"))
        assert orch.wait(timeout_s=5)
        assert orch.status().state == "IDLE"
        assert journal.run(rep.run_id).state == "aborted"
    finally:
        if token is not None:
            token.undeclare()
        orch.close()
        journal.close()
        session.close()


def test_the_client_calls_each_endpoint_as_its_row_of_the_table_says(client) -> None:
    c = client()
    k = c.client
    eps = {"arm/move": k.ep_move, "arm/syringe": k.ep_syringe["aspirate"], "arm/home": k.ep_home,
           "ik/solve": k.ep_solve, "ik/fk": k.ep_fk, "camera/capture": k.ep_capture,
           "vision/segment": k.ep_segment}  # fmt: skip
    for path, ep in eps.items():
        row = lookup(*path.split("/"))
        assert ep.row is row and ep.reply is row.reply and ep.service == row.service
        assert ep.key == getattr(k.keys, row.attr)
    assert [p for p, ep in eps.items() if ep.blob] == ["camera/capture", "vision/segment"]
    with pytest.raises(ValueError, match="publisher"):
        Endpoint.of("local", "arm/state", 1.0, colony_failure("arm/state"))
    with pytest.raises(KeyError, match="teleport"):
        Endpoint.of("local", "arm/teleport", 1.0, colony_failure("arm/teleport"))


def test_a_request_of_another_model_is_never_sent(client) -> None:
    c = client()
    script = Script(MoveReply(accepted=True, commanded={}, servo_deg={}, elapsed_s=0.0))
    c.serve(c.client.keys.arm_move, MoveRequest, script)
    with pytest.raises(TypeError, match="takes MoveRequest, not HomeRequest"):
        c.client.request(c.client.ep_move, HomeRequest())
    with pytest.raises(TypeError, match="takes SegmentRequest, not HomeRequest"):
        c.client.request(c.client.ep_segment, HomeRequest(), blob=_png())
    assert script.calls == 0
