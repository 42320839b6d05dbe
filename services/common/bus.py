"""The Zenoh bus: sessions from config, typed request/reply, image payloads.

Every queryable of colonypick is declared with `serve` (JSON request -> JSON reply) or `serve_blob`
(raw image bytes in the payload, the JSON header in the attachment). Both validate the request
against its pydantic model, run the handler on a worker thread (never on Zenoh's callback thread)
and always answer: a `ServiceError` becomes that typed error reply, a validation failure
`invalid_request`, any other exception `internal`.

Each queryable holds at most `queue_depth` queries at a time, the running ones included (default
`DEFAULT_QUEUE_DEPTH`). A query past that bound is answered `busy` at once, on Zenoh's callback
thread and before its payload is read (so a flood costs neither memory nor decoding), with
details `key`, `queue_depth`, `in_flight` and `retry_after_s` (a hint: the mean handler time times
the queries ahead, per worker). A query whose caller has already timed out still holds its slot
until its handler returns: Zenoh does not tell a queryable that the caller gave up.

Callers use `call` / `call_blob`, which return the reply model or raise exactly one of
`RemoteError` (the service answered a typed error), `NoReply` (nobody serves the key),
`CallTimeout` (a server matched but did not answer in time). `call_endpoint` names the endpoint
by its row in the endpoint table (`colonypick.schemas.endpoints`), which gives the key, checks the
request's model and parses the reply's.

Example::

    with open_session(BusConfig(connect=["tcp/127.0.0.1:7447"])) as session:
        reply = call(session, Keys().ik_info, Empty(), ServiceInfo, timeout_s=2.0)
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Literal, TypeVar

import zenoh
from pydantic import BaseModel, Field, ValidationError, field_validator

from colonypick.schemas.common import ErrorCode, ErrorReply
from colonypick.schemas.endpoints import lookup
from colonypick.schemas.keys import check_station, key

log = logging.getLogger(__name__)

JSON = "application/json"

Req = TypeVar("Req", bound=BaseModel)
Rep = TypeVar("Rep", bound=BaseModel)


class BusConfig(BaseModel):
    """How a process joins the Zenoh network."""

    mode: Literal["peer", "client", "router"] = Field(
        default="client",
        description="Zenoh mode. Services are clients of a router by default (multicast is off, "
        "so peers would not find each other without explicit endpoints).",
    )
    connect: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="Endpoints to connect to, e.g. tcp/192.168.1.10:7447.",
    )
    listen: list[str] = Field(default_factory=list, description="Endpoints to listen on.")
    station: str = Field(default="local", description="Station name in every key.")
    multicast_scouting: bool = Field(
        default=False, description="Zenoh multicast scouting (off: lab networks and CI)."
    )
    shared_memory: bool = Field(
        default=False, description="Zenoh shared-memory transport (off between containers)."
    )
    zenoh_config: str | None = Field(
        default=None, description="Optional Zenoh JSON5 config file applied before these fields."
    )

    @field_validator("station")
    @classmethod
    def _station(cls, v: str) -> str:
        return check_station(v)


def _file_connects(cfg: BusConfig, conf: zenoh.Config) -> bool:
    """True when `cfg`'s Zenoh file names connect endpoints and `connect` was not set explicitly.

    A client file of `colonypick secure init` carries its router's `tls/` endpoint: the default
    `connect` (tcp/127.0.0.1:7447) must not replace it, only a `connect` the user gave.
    """
    if not cfg.zenoh_config or "connect" in cfg.model_fields_set:
        return False
    try:
        return bool(json.loads(conf.get_json("connect/endpoints")))
    except Exception:  # no such key in the file
        return False


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """Build the `zenoh.Config` for `cfg`."""
    conf = zenoh.Config.from_file(cfg.zenoh_config) if cfg.zenoh_config else zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    if cfg.connect and not _file_connects(cfg, conf):
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    if cfg.mode == "client":
        # A client with an unreachable router must fail fast instead of retrying forever.
        conf.insert_json5("connect/timeout_ms", "3000")
        conf.insert_json5("connect/exit_on_failure", "true")
    return conf


class BusError(Exception):
    """The Zenoh session could not be opened (router unreachable, bad endpoint)."""


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a Zenoh session; use it as a context manager so it is always closed.

    Raises:
        BusError: when Zenoh refuses the config or cannot reach the configured router.
    """
    try:
        return zenoh.open(zenoh_config(cfg))
    except Exception as exc:  # zenoh raises a plain ZError
        raise BusError(
            f"cannot open a Zenoh session ({cfg.mode}, connect={cfg.connect}): {exc}"
        ) from exc


class ServiceError(Exception):
    """Raise in a handler to answer a typed error reply."""

    def __init__(self, code: ErrorCode, message: str, details: dict[str, Any] | None = None):
        super().__init__(f"{code}: {message}")
        self.code: ErrorCode = code
        self.message = message
        self.details = details

    def reply(self) -> ErrorReply:
        """The error as a wire message."""
        return ErrorReply(code=self.code, message=self.message, details=self.details)


class CallError(Exception):
    """Base of every failure of `call`."""


class RemoteError(CallError):
    """The service answered with a typed error."""

    def __init__(self, key: str, error: ErrorReply):
        super().__init__(f"{key}: {error.code}: {error.message}")
        self.key = key
        self.error = error

    @property
    def code(self) -> str:
        """The error code of the reply."""
        return self.error.code

    @property
    def retry_after_s(self) -> float | None:
        """The wait a `busy` reply suggests before trying again [s]; None without a hint."""
        hint = (self.error.details or {}).get("retry_after_s")
        if isinstance(hint, int | float) and not isinstance(hint, bool) and hint >= 0:
            return float(hint)
        return None


class NoReply(CallError):
    """Nobody answered: no service serves the key (it is down or not started)."""


class CallTimeout(CallError):
    """A service matched the key but did not answer within the timeout."""


def _to_bytes(z: zenoh.ZBytes | None) -> bytes | None:
    return None if z is None else bytes(z.to_bytes())


MAX_LOC_LEN = 200
"""Most characters of a field path echoed in an `invalid_request` (a key can be 1 MB long)."""
MAX_ERRORS = 20
"""Most validation errors listed in an `invalid_request`'s details."""


def _cut(text: str, n: int = MAX_LOC_LEN) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def _format_validation(exc: ValidationError) -> tuple[str, dict[str, Any]]:
    all_errors = exc.errors(include_url=False, include_context=False, include_input=False)
    errors = [
        {"loc": _cut(".".join(str(p) for p in e["loc"])), "msg": _cut(e["msg"]),
         "type": e["type"]}
        for e in all_errors[:MAX_ERRORS]
    ]  # fmt: skip
    first = errors[0] if errors else {"loc": "", "msg": str(exc)}
    loc = f"{first['loc']}: " if first["loc"] else ""
    return f"invalid request: {loc}{first['msg']}", {"errors": errors}


DEFAULT_QUEUE_DEPTH = 8
"""Queries one queryable holds at most, running ones included, before it answers `busy`.

The orchestrator of a station sends one query at a time per endpoint; a few more come from
`colonypick status`, the view and a timed-out call still running: 8 never refuses that traffic,
and a flood costs at most 8 queries' payloads per endpoint.
"""


MAX_REQUEST_BYTES = 1024 * 1024
"""Most bytes of a request's JSON (the payload, or a blob request's header). The largest legal
request, an ik/solve of `MAX_POINTS` targets, is about 0.4 MB; a bigger one is refused before it
takes a queue slot or is parsed (parsing 30 MB of JSON took over a second)."""
MAX_BLOB_BYTES = 64 * 1024 * 1024
"""Most bytes of a blob request's payload (an image): `vision.max_image_bytes`' default."""


def _too_big(query: zenoh.Query, blob: bool) -> ErrorReply | None:
    """The refusal of a request too large to be worth a queue slot, or None."""
    payload = query.payload
    attachment = query.attachment
    head = len(attachment) if blob and attachment is not None else 0
    body = len(payload) if payload is not None else 0
    json_n, blob_n = (head, body) if blob else (body, 0)
    if json_n > MAX_REQUEST_BYTES:
        what, n, limit = "request JSON", json_n, MAX_REQUEST_BYTES
    elif blob_n > MAX_BLOB_BYTES:
        what, n, limit = "payload", blob_n, MAX_BLOB_BYTES
    else:
        return None
    return ErrorReply(
        code="invalid_request",
        message=f"{what} of {n} bytes is over the bus's limit of {limit}",
        details={"reason": "bad_size", "bytes": n, "limit": limit},
    )


class _Gate:
    """Counts the queries of one queryable that are queued or running; refuses past `depth`.

    `enter` and `leave` pair exactly: `enter` under the lock, `leave` in a `finally` of the work
    (or when the work is never run: a pool shut down, a cancelled future).
    """

    def __init__(self, depth: int, workers: int):
        self.depth = depth
        self.workers = workers
        self._lock = threading.Lock()
        self._n = 0
        self._refused = 0
        self._mean_s = 0.05  # moving mean of the handler time, for the retry hint

    def enter(self) -> bool:
        """Take a slot; False (and one more refusal counted) when all `depth` are taken."""
        with self._lock:
            if self._n >= self.depth:
                self._refused += 1
                return False
            self._n += 1
            return True

    def leave(self, took_s: float | None = None) -> None:
        """Give a slot back; `took_s`: how long its handler ran (feeds the retry hint)."""
        with self._lock:
            if self._n <= 0:  # a bug: never let the count drift below zero
                log.error("queue gate released more often than taken")
                return
            self._n -= 1
            if took_s is not None:
                self._mean_s = 0.8 * self._mean_s + 0.2 * took_s

    @property
    def in_flight(self) -> int:
        """Queries queued or running now."""
        with self._lock:
            return self._n

    @property
    def refused(self) -> int:
        """Queries answered `busy` so far."""
        with self._lock:
            return self._refused

    def busy(self, key: str) -> ErrorReply:
        """The `busy` reply for a query on `key` that found every slot taken."""
        with self._lock:
            n, mean = self._n, self._mean_s
        hint = round(min(max(mean * n / self.workers, 0.01), 10.0), 3)
        return ErrorReply(
            code="busy",
            message=f"{n} queries queued or running (bound {self.depth}): retry in {hint} s",
            details={"key": key, "queue_depth": self.depth, "in_flight": n, "retry_after_s": hint},
        )


class Served:
    """A declared queryable with its worker pool; `undeclare()` frees both.

    `in_flight` (queries queued or running), `refused` (answered `busy`) and `queue_depth` show
    its queue.
    """

    def __init__(self, queryable: Any, pool: ThreadPoolExecutor, key: str, gate: _Gate):
        self._queryable = queryable
        self._pool = pool
        self._gate = gate
        self.key = key

    @property
    def queue_depth(self) -> int:
        """The bound: queries queued or running at most before `busy`."""
        return self._gate.depth

    @property
    def in_flight(self) -> int:
        """Queries queued or running now."""
        return self._gate.in_flight

    @property
    def refused(self) -> int:
        """Queries answered `busy` so far."""
        return self._gate.refused

    def undeclare(self) -> None:
        """Stop serving and wait for running handlers."""
        try:
            self._queryable.undeclare()
        except Exception:  # already undeclared with its session
            log.debug("queryable %s already undeclared", self.key)
        self._pool.shutdown(wait=True, cancel_futures=True)


def _serve(
    session: zenoh.Session,
    key: str,
    request_type: type[Req],
    run: Callable[[Req, bytes | None], BaseModel | tuple[BaseModel, bytes]],
    *,
    blob: bool,
    workers: int,
    queue_depth: int,
) -> Served:
    if workers < 1:
        raise ValueError(f"workers must be >= 1, not {workers}")
    if queue_depth < 1:
        raise ValueError(f"queue_depth must be >= 1, not {queue_depth}")
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"serve:{key}")
    gate = _Gate(queue_depth, workers)

    def answer_error(query: zenoh.Query, err: ErrorReply) -> None:
        query.reply_err(err.model_dump_json(), encoding=zenoh.Encoding.APPLICATION_JSON)

    def respond(query: zenoh.Query) -> Callable[[], None]:
        """Validate and run the handler; returns what sends its answer (not sent yet)."""

        def error(err: ErrorReply) -> Callable[[], None]:
            return lambda: answer_error(query, err)

        payload = _to_bytes(query.payload)
        attachment = _to_bytes(query.attachment)
        header = attachment if blob else payload
        data: bytes | None = payload if blob else None
        try:
            text = (header or b"{}").decode("utf-8")
            req = request_type.model_validate_json(text)
        except UnicodeDecodeError:
            return error(
                ErrorReply(code="invalid_request", message="request header is not UTF-8 JSON")
            )
        except ValidationError as exc:
            message, details = _format_validation(exc)
            return error(ErrorReply(code="invalid_request", message=message, details=details))
        if blob and not data:
            return error(
                ErrorReply(code="invalid_request", message="no image bytes in the payload")
            )
        try:
            out = run(req, data)
        except ServiceError as exc:
            return error(exc.reply())
        except Exception as exc:
            log.exception("handler of %s failed", key)
            return error(
                ErrorReply(
                    code="internal", message=f"{type(exc).__name__}: {exc}", details={"key": key}
                )
            )
        if isinstance(out, tuple):
            reply_model, reply_blob = out
            att = reply_model.model_dump_json().encode()
            return lambda: query.reply(query.key_expr, reply_blob, attachment=att)
        body = out.model_dump_json()
        return lambda: query.reply(
            query.key_expr, body, encoding=zenoh.Encoding.APPLICATION_JSON
        )

    def work(query: zenoh.Query) -> None:
        started = time.monotonic()
        send: Callable[[], None] | None = None
        try:
            send = respond(query)
        except Exception:
            log.exception("could not answer on %s", key)
        finally:
            # The slot is given back before the answer goes out, so a caller that sends its
            # next query on receiving this answer always finds it free.
            gate.leave(time.monotonic() - started)
        try:
            if send is not None:
                send()
        except Exception:
            log.exception("could not reply on %s", key)
        finally:
            query.drop()

    def never_ran(future: Future[None], query: zenoh.Query) -> None:
        if future.cancelled():  # undeclared before its turn: the slot and the query go
            try:
                query.drop()
            finally:
                gate.leave()

    def on_query(query: zenoh.Query) -> None:
        # Too large to be honest: refused here, before it holds a slot another caller (arm/stop)
        # needs, and before a byte of it is copied or parsed.
        oversized = _too_big(query, blob)
        if oversized is not None:
            try:
                answer_error(query, oversized)
            except Exception:
                log.debug("could not refuse an oversized query on %s", key, exc_info=True)
            finally:
                query.drop()
            return
        if not gate.enter():
            # Past the bound: answer here, without reading the payload or queueing anything.
            try:
                answer_error(query, gate.busy(str(query.key_expr)))
            except Exception:
                log.debug("could not answer busy on %s", key, exc_info=True)
            finally:
                query.drop()
            refused = gate.refused
            if refused == 1 or refused % 1000 == 0:
                log.warning("%s: %d queries answered busy (bound %d)", key, refused, queue_depth)
            return
        try:
            future = pool.submit(work, query)
        except RuntimeError:  # pool shut down while the session closes
            try:
                query.drop()
            finally:
                gate.leave()
            return
        future.add_done_callback(lambda f: never_ran(f, query))

    queryable = session.declare_queryable(key, on_query)
    log.debug("serving %s (queue depth %d, %d workers)", key, queue_depth, workers)
    return Served(queryable, pool, key, gate)


def serve(
    session: zenoh.Session,
    key: str,
    request_type: type[Req],
    handler: Callable[[Req], BaseModel],
    *,
    workers: int = 1,
    queue_depth: int = DEFAULT_QUEUE_DEPTH,
) -> Served:
    """Declare a queryable that validates JSON requests and always replies.

    Args:
        session: open Zenoh session.
        key: key expression to serve (may contain wildcards, e.g. `colonypick/*/vision/segment`).
        request_type: the pydantic model of the request.
        handler: request -> reply model; raise `ServiceError` for a typed error.
        workers: handler threads; 1 serialises the requests of this key.
        queue_depth: queries queued or running at most (>= 1); past it the answer is `busy`.

    Raises:
        ValueError: `workers` or `queue_depth` is below 1.
    """
    return _serve(
        session, key, request_type, lambda req, _b: handler(req), blob=False, workers=workers,
        queue_depth=queue_depth,
    )


def serve_blob(
    session: zenoh.Session,
    key: str,
    request_type: type[Req],
    handler: Callable[[Req, bytes], BaseModel | tuple[BaseModel, bytes]],
    *,
    workers: int = 1,
    queue_depth: int = DEFAULT_QUEUE_DEPTH,
) -> Served:
    """Declare a queryable whose requests carry raw bytes (an image) with a JSON header.

    The request header is the query's attachment, the bytes its payload. The handler returns a reply
    model (sent as JSON) or `(reply, bytes)` (bytes in the payload, the reply JSON in the
    attachment). `workers` and `queue_depth` as for `serve`.
    """

    def run(req: Req, data: bytes | None) -> BaseModel | tuple[BaseModel, bytes]:
        assert data is not None
        return handler(req, data)

    return _serve(
        session, key, request_type, run, blob=True, workers=workers, queue_depth=queue_depth
    )


def _get(
    session: zenoh.Session,
    key: str,
    payload: bytes | None,
    attachment: bytes | None,
    timeout_s: float,
) -> tuple[zenoh.Sample, None] | tuple[None, bytes | None]:
    if not timeout_s > 0:
        raise ValueError("timeout_s must be > 0")
    kwargs: dict[str, Any] = {"timeout": timeout_s}
    if payload is not None:
        kwargs["payload"] = payload
    if attachment is not None:
        kwargs["attachment"] = attachment
    start = time.monotonic()
    for reply in session.get(key, **kwargs):
        if reply.ok is not None:
            return reply.ok, None
        return None, _to_bytes(reply.err.payload) if reply.err is not None else b""
    elapsed = time.monotonic() - start
    if elapsed >= timeout_s * 0.95:
        raise CallTimeout(f"{key}: no reply within {timeout_s:.3g} s")
    raise NoReply(f"{key}: no service answers this key")


def _raise_err(key: str, err: bytes | None) -> None:
    try:
        error = ErrorReply.model_validate_json(err or b"")
    except ValidationError:
        text = (err or b"").decode("utf-8", "replace")
        if text.strip().lower() == "timeout":
            raise CallTimeout(f"{key}: no reply in time") from None
        error = ErrorReply(code="internal", message=f"untyped error reply: {text}")
    raise RemoteError(key, error)


def _parse(key: str, reply_type: type[Rep], data: bytes | None) -> Rep:
    try:
        return reply_type.model_validate_json(data or b"")
    except ValidationError as exc:
        raise CallError(f"{key}: reply does not match {reply_type.__name__}: {exc}") from exc


def call(
    session: zenoh.Session,
    key: str,
    request: BaseModel,
    reply_type: type[Rep],
    timeout_s: float = 5.0,
) -> Rep:
    """Send `request` as JSON to `key` and return the validated reply.

    Raises:
        RemoteError: the service answered a typed error (see `.error.code`).
        NoReply: no service serves `key`.
        CallTimeout: a service matched but did not reply within `timeout_s`.
        CallError: the reply did not match `reply_type`.
    """
    sample, err = _get(session, key, request.model_dump_json().encode(), None, timeout_s)
    if sample is None:
        _raise_err(key, err)
    assert sample is not None
    return _parse(key, reply_type, _to_bytes(sample.payload))


def call_endpoint(
    session: zenoh.Session,
    station: str,
    path: str,
    request: BaseModel,
    timeout_s: float = 5.0,
) -> BaseModel:
    """Call the JSON endpoint `path` (`<service>/<endpoint>`) of `station`, typed by the table.

    Raises:
        KeyError: `path` is not in the endpoint table.
        TypeError: `request` is not the endpoint's request model (nothing is sent).
        ValueError: the endpoint is a publisher or carries bytes (use `call_blob`).
        RemoteError, NoReply, CallTimeout, CallError: as `call`.
    """
    service, _, name = path.partition("/")
    row = lookup(service, name)
    if row.kind != "queryable" or row.request is None:
        raise ValueError(f"{path} is a publisher: subscribe to it")
    if row.request_bytes or row.reply_bytes:
        raise ValueError(f"{path} carries bytes: use call_blob")
    if not isinstance(request, row.request):
        raise TypeError(f"{path} takes {row.request.__name__}, not {type(request).__name__}")
    return call(session, key(station, service, name), request, row.reply, timeout_s)


def call_blob(
    session: zenoh.Session,
    key: str,
    request: BaseModel,
    reply_type: type[Rep],
    timeout_s: float = 5.0,
    blob: bytes | None = None,
) -> tuple[Rep, bytes | None]:
    """Like `call`, for endpoints that carry raw bytes in either direction.

    With `blob`, the request header travels in the attachment and `blob` in the payload. The reply
    is `(model, bytes)` when the service sent bytes (header in the attachment), else
    `(model, None)`.
    """
    header = request.model_dump_json().encode()
    if blob is None:
        sample, err = _get(session, key, header, None, timeout_s)
    else:
        sample, err = _get(session, key, blob, header, timeout_s)
    if sample is None:
        _raise_err(key, err)
    assert sample is not None
    att = _to_bytes(sample.attachment)
    payload = _to_bytes(sample.payload)
    if att is not None:
        return _parse(key, reply_type, att), payload
    return _parse(key, reply_type, payload), None


def publish(publisher: Any, message: BaseModel, blob: bytes | None = None) -> None:
    """Publish a model as JSON, or `blob` with the model as the attachment."""
    if blob is None:
        publisher.put(message.model_dump_json(), encoding=zenoh.Encoding.APPLICATION_JSON)
    else:
        publisher.put(blob, attachment=message.model_dump_json().encode())


def decode_sample(sample: zenoh.Sample, model: type[Rep]) -> tuple[Rep, bytes | None]:
    """Decode a published sample: `(model, None)` for JSON, `(model, bytes)` for a blob."""
    att = _to_bytes(sample.attachment)
    payload = _to_bytes(sample.payload)
    if att is not None:
        return model.model_validate_json(att), payload
    return model.model_validate_json(payload or b""), None


class Latest:
    """Keeps the newest sample of a subscription (a ring channel of one, decoded on read)."""

    def __init__(self, session: zenoh.Session, key: str, model: type[Rep]):
        self._model = model
        self._lock = threading.Lock()
        self._value: Any = None
        self._stamp = 0.0
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            value = decode_sample(sample, self._model)
        except (ValidationError, ValueError):
            log.warning("dropped a malformed sample on %s", sample.key_expr)
            return
        with self._lock:
            self._value = value
            self._stamp = time.monotonic()

    def get(self, max_age_s: float | None = None) -> Any:
        """The newest `(model, bytes | None)` or None if none, or older than `max_age_s`."""
        with self._lock:
            if self._value is None:
                return None
            if max_age_s is not None and time.monotonic() - self._stamp > max_age_s:
                return None
            return self._value

    def received_at(self) -> float | None:
        """`time.monotonic()` when the newest sample arrived; None before the first."""
        with self._lock:
            return None if self._value is None else self._stamp

    def close(self) -> None:
        """Undeclare the subscriber."""
        try:
            self._sub.undeclare()
        except Exception:
            log.debug("subscriber already undeclared")
