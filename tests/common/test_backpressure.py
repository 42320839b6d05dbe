"""Backpressure: a queryable holds at most `queue_depth` queries and answers `busy` past it.

Real Zenoh on loopback; the slow handlers block on events (never on sleeps), so which queries get a
slot is decided by the bound alone: while the handler is held, the first `depth` queries that
arrive hold every slot, and each one after them is answered `busy`, before the handler returns.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest
import zenoh
from pydantic import Field

from colonypick.schemas.common import ErrorReply, Message
from colonypick.schemas.ik import FKReply, FKRequest
from colonypick.services.common import bus
from colonypick.services.common.bus import (
    CallError,
    RemoteError,
    ServiceError,
    call,
    call_blob,
    serve,
    serve_blob,
)
from colonypick.services.common.config import ConfigError, ServiceConfig, load_config
from colonypick.services.common.exitcodes import ExitCode
from colonypick.services.common.service import Service, run_service
from colonypick.services.ik.config import IKConfig
from colonypick.services.orchestrator.client import Endpoint, colony_failure
from tests.conftest import wait_for
from tests.orchestrator.test_client import Client


class Job(Message):
    n: int = Field(description="which query")


class Done(Message):
    n: int = Field(description="the query answered")


class Other(Message):
    x: str = Field(description="not the reply model")


class Held:
    """A handler that blocks until `release` is set; counts the queries it began."""

    def __init__(self, fail: Exception | None = None) -> None:
        self.release = threading.Event()
        self.began: list[int] = []
        self._lock = threading.Lock()
        self.fail = fail

    def __call__(self, req: Job, _data: bytes | None = None) -> Done:
        with self._lock:
            self.began.append(req.n)
        assert self.release.wait(30), "the test never released the handler"
        if self.fail is not None:
            raise self.fail
        return Done(n=req.n)


def _ready(session: zenoh.Session, key: str) -> None:
    """Wait until `session` reaches the queryable on `key` (a probe it refuses before a slot)."""

    def refused() -> bool:
        return any(r.err is not None for r in session.get(key, payload=b"\xff", timeout=0.5))

    assert wait_for(refused, timeout=5)


def _outcome(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except RemoteError as exc:
        return exc
    except CallError as exc:
        return exc


@pytest.fixture
def pool() -> Iterator[ThreadPoolExecutor]:
    ex = ThreadPoolExecutor(max_workers=80)
    yield ex
    ex.shutdown(wait=True)


def _flood(
    pool: ThreadPoolExecutor, session: zenoh.Session, key: str, n: int, blob: bytes | None = None
) -> list[Any]:
    if blob is None:
        return [pool.submit(_outcome, lambda i=i: call(session, key, Job(n=i), Done, timeout_s=30))
                for i in range(n)]  # fmt: skip
    return [pool.submit(_outcome, lambda i=i: call_blob(session, key, Job(n=i), Done,
                                                         timeout_s=30, blob=blob))
            for i in range(n)]  # fmt: skip


def _busy(futures: list[Any]) -> list[RemoteError]:
    done = [f.result() for f in futures if f.done()]
    return [r for r in done if isinstance(r, RemoteError) and r.code == "busy"]


@pytest.mark.parametrize(("depth", "extra"), [(1, 1), (3, 2), (8, 56)])
def test_past_the_bound_exactly_the_extra_queries_are_busy_before_the_handler_returns(
    session, pool, depth, extra
) -> None:
    held = Held()
    served = serve(session, "t/held", Job, held, queue_depth=depth)
    _ready(session, "t/held")
    try:
        futures = _flood(pool, session, "t/held", depth + extra)
        # every query past the bound is answered while the handler is still held
        assert wait_for(lambda: len(_busy(futures)) == extra, timeout=20)
        assert served.in_flight == depth and served.refused == extra
        assert len(held.began) == 1  # one worker: one running, depth - 1 queued
        for busy in _busy(futures):
            assert busy.error.details == {
                "key": "t/held", "queue_depth": depth, "in_flight": depth,
                "retry_after_s": busy.retry_after_s,
            }  # fmt: skip
            assert busy.retry_after_s is not None and 0.01 <= busy.retry_after_s <= 10
            assert f"bound {depth}" in busy.error.message
        assert not any(f.done() and isinstance(f.result(), Done) for f in futures)
        held.release.set()
        results = [f.result(timeout=30) for f in futures]
    finally:
        held.release.set()
        served.undeclare()
    ok = [r for r in results if isinstance(r, Done)]
    assert len(ok) == depth and len(_busy(futures)) == extra
    assert sorted(r.n for r in ok) == sorted(held.began)  # each admitted query ran once


def test_the_queue_frees_after_the_flood_and_counts_stay_exact(session, pool) -> None:
    held = Held()
    served = serve(session, "t/held", Job, held, workers=2, queue_depth=4)
    _ready(session, "t/held")
    try:
        futures = _flood(pool, session, "t/held", 20)
        assert wait_for(lambda: len(_busy(futures)) == 16, timeout=20)
        assert wait_for(lambda: len(held.began) == 2, timeout=5)  # two workers: two running
        held.release.set()
        assert sum(isinstance(f.result(timeout=30), Done) for f in futures) == 4
        assert wait_for(lambda: served.in_flight == 0, timeout=5)
        # free again: a new round of exactly `depth` concurrent queries is all answered
        again = _flood(pool, session, "t/held", 4)
        assert all(isinstance(f.result(timeout=30), Done) for f in again)
        assert served.refused == 16 and served.in_flight == 0
    finally:
        held.release.set()
        served.undeclare()


@pytest.mark.parametrize(
    "fail",
    [ServiceError("out_of_limits", "no"), RuntimeError("crash"), None],
    ids=["typed-error", "crash", "wrong-reply"],
)
def test_every_way_a_handler_ends_gives_its_slot_back(session, fail) -> None:
    def handler(req: Job) -> Done:
        if fail is not None:
            raise fail
        return Other(x="not a Done")  # type: ignore[return-value]  # a reply breaking its schema

    served = serve(session, "t/end", Job, handler, queue_depth=1)
    _ready(session, "t/end")
    try:
        for i in range(5):  # with a leaked slot, the second would be busy
            with pytest.raises((RemoteError, CallError)) as exc:
                call(session, "t/end", Job(n=i), Done, timeout_s=5)
            assert getattr(exc.value, "code", None) != "busy"
        # invalid requests are refused inside the slot, and give it back too
        for _ in range(3):
            replies = list(session.get("t/end", payload=b'{"n": "x"}', timeout=5))
            assert json.loads(bytes(replies[0].err.payload.to_bytes()))["code"] == (
                "invalid_request"
            )
        assert served.in_flight == 0 and served.refused == 0
    finally:
        served.undeclare()


def test_busy_is_answered_without_reading_the_payload(session, pool) -> None:
    held = Held()
    served = serve_blob(session, "t/blob", Job, held, queue_depth=1)
    try:
        # the first query holds the only slot (its header is good, its bytes are not read)
        first = pool.submit(_outcome, lambda: call_blob(session, "t/blob", Job(n=0), Done,
                                                         timeout_s=30, blob=b"x"))  # fmt: skip
        assert wait_for(lambda: len(held.began) == 1, timeout=10)
        # a header that is not JSON at all, bytes that are no image: busy, not invalid_request
        replies = list(session.get("t/blob", payload=b"\x00" * 100_000, attachment=b"\xff{",
                                   timeout=10))  # fmt: skip
        err = ErrorReply.model_validate_json(bytes(replies[0].err.payload.to_bytes()))
        assert err.code == "busy" and err.details and err.details["key"] == "t/blob"
        assert len(held.began) == 1 and not first.done()
        held.release.set()
        assert first.result(timeout=30) == (Done(n=0), None)
    finally:
        held.release.set()
        served.undeclare()


def test_undeclaring_with_queued_queries_gives_every_slot_back(session, pool) -> None:
    held = Held()
    served = serve(session, "t/held", Job, held, queue_depth=5)
    _ready(session, "t/held")
    futures = _flood(pool, session, "t/held", 5)
    assert wait_for(lambda: served.in_flight == 5 and len(held.began) == 1, timeout=20)
    closing = threading.Thread(target=served.undeclare)
    closing.start()
    # the pool cancels what waits under its shutdown lock, as it marks itself shut down
    pool_of = served._pool  # the only way to see that the cancelling is done
    assert wait_for(lambda: pool_of._shutdown, timeout=10)
    with pool_of._shutdown_lock:
        pass
    held.release.set()  # the running one finishes; the four queued were cancelled
    closing.join(timeout=30)
    assert not closing.is_alive()
    assert served.in_flight == 0 and len(held.began) == 1
    outcomes = [f.result(timeout=35) for f in futures]
    assert sum(isinstance(r, Done) for r in outcomes) == 1
    # the cancelled ones end as a failure of the call (no reply), never as a hang or a reply
    assert all(isinstance(r, CallError) for r in outcomes if not isinstance(r, Done))


def test_a_bound_below_one_is_refused() -> None:
    with pytest.raises(ValueError, match="queue_depth"):
        serve(None, "t/x", Job, lambda r: r, queue_depth=0)  # type: ignore[arg-type]


def test_the_bound_is_read_from_the_config_file_and_the_environment(tmp_path, monkeypatch) -> None:
    path = tmp_path / "station.yaml"
    path.write_text("ik:\n  queue_depth: 5\n  queue_depths: {fk: 3}\n")
    cfg = load_config(IKConfig, path, "ik")
    assert (cfg.depth_of("solve"), cfg.depth_of("fk"), cfg.depth_of("info")) == (5, 3, 5)
    monkeypatch.setenv("COLONYPICK_IK__QUEUE_DEPTH", "2")
    monkeypatch.setenv("COLONYPICK_IK__QUEUE_DEPTHS", '{"solve": 1}')
    cfg = load_config(IKConfig, None, "ik")
    assert (cfg.depth_of("solve"), cfg.depth_of("fk"), cfg.depth_of("info")) == (1, 2, 2)
    assert ServiceConfig().queue_depth == bus.DEFAULT_QUEUE_DEPTH
    for bad in ("0", "100000"):
        monkeypatch.setenv("COLONYPICK_IK__QUEUE_DEPTH", bad)
        with pytest.raises(ConfigError, match="queue_depth"):
            load_config(IKConfig, None, "ik")
    monkeypatch.setenv("COLONYPICK_IK__QUEUE_DEPTH", "2")
    monkeypatch.setenv("COLONYPICK_IK__QUEUE_DEPTHS", '{"solve": 0}')
    with pytest.raises(ConfigError, match="queue_depths"):
        load_config(IKConfig, None, "ik")


def test_a_service_serves_each_endpoint_with_its_configured_bound(router, session, monkeypatch,
                                                                  pool) -> None:  # fmt: skip
    monkeypatch.setenv("COLONYPICK_IK__QUEUE_DEPTH", "3")
    monkeypatch.setenv("COLONYPICK_IK__QUEUE_DEPTHS", '{"fk": 1}')
    cfg = load_config(IKConfig, None, "ik", {"bus": router.client_config().model_dump()})
    release = threading.Event()
    began = threading.Event()
    up: list[Service] = []

    def fk(_req: FKRequest) -> FKReply:
        began.set()
        assert release.wait(30)
        return FKReply(poses={})

    def setup(svc: Service, _cfg: IKConfig) -> None:
        svc.answer("fk", fk)
        svc.answer("solve", lambda req: None, queue_depth=7)  # the code's own bound

    thread = threading.Thread(
        target=run_service, args=("ik", cfg, setup), kwargs={"ready": lambda s, _h: up.append(s)}
    )
    thread.start()
    try:
        assert wait_for(lambda: bool(up), timeout=10)
        svc = up[0]
        depths = {s.key.rsplit("/", 1)[-1]: s.queue_depth for s in svc.served}
        assert depths == {"fk": 1, "solve": 7, "info": 3}
        key = svc.keys.ik_fk
        _ready(session, key)
        first = pool.submit(_outcome, lambda: call(session, key, FKRequest(joints={}, links=[]),
                                                    FKReply, timeout_s=30))  # fmt: skip
        assert began.wait(10)
        with pytest.raises(RemoteError) as exc:
            call(session, key, FKRequest(joints={}, links=[]), FKReply, timeout_s=10)
        assert exc.value.code == "busy" and exc.value.error.details["queue_depth"] == 1
        release.set()
        assert isinstance(first.result(timeout=30), FKReply)
    finally:
        release.set()
        if up:
            up[0].stop_event.set()
        thread.join(timeout=30)


def test_the_orchestrator_retries_busy_and_succeeds_when_the_worker_frees(
    router, tmp_path, pool
) -> None:
    c = Client(router, tmp_path, retry_wait_s=0.05)
    try:
        release = threading.Event()
        began: list[int] = []

        def fk(_req: FKRequest) -> FKReply:
            began.append(1)
            if len(began) == 1:  # another station's query holds the worker
                assert release.wait(30)
            return FKReply(poses={})

        served = serve(c.serving, c.client.keys.ik_fk, FKRequest, fk, queue_depth=1)
        c.served.append(served)
        _ready(c.session, c.client.keys.ik_fk)
        other = pool.submit(call, c.session, c.client.keys.ik_fk, FKRequest(joints={}, links=[]),
                            FKReply, 30)  # fmt: skip
        assert wait_for(lambda: len(began) == 1, timeout=10)
        ep = Endpoint.of(c.cfg.bus.station, "ik/fk", 30.0, colony_failure("ik/fk"))
        mine = pool.submit(c.client.request, ep, FKRequest(joints={}, links=[]))
        assert wait_for(lambda: served.refused >= 2, timeout=10)  # it was busy, and asked again
        assert not mine.done()
        release.set()
        assert isinstance(mine.result(timeout=30), FKReply)
        assert isinstance(other.result(timeout=30), FKReply)
        assert len(began) == 2  # busy replies never reached the handler
        assert c.events == [] and c.waits.pauses == []  # no failure, no pause: only a short wait
        assert c.waits.slept and max(c.waits.slept) <= c.cfg.retry_wait_s
    finally:
        release.set()
        c.close()


def test_a_queue_depth_for_an_endpoint_the_service_lacks_is_a_usage_error(
    router: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`queue_depths: {slove: 2}` (a typo) must not leave solve at the default bound unsaid."""
    monkeypatch.setenv("COLONYPICK_IK__QUEUE_DEPTHS", '{"slove": 2, "fk": 1}')
    cfg = load_config(IKConfig, None, "ik", {"bus": router.client_config().model_dump()})
    ran: list[Service] = []
    assert run_service("ik", cfg, lambda svc, _c: ran.append(svc)) == ExitCode.USAGE
    assert ran == []  # refused before a session or an endpoint
