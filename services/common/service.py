"""The life of a service process: session, liveliness token, info endpoint, signals, shutdown.

Every service has one shape, in its `services/<name>/service.py`: a config model, a handlers class
`<Name>Handlers` whose methods take and return the schema models, `setup(svc, cfg) -> handlers`
that declares the endpoints (`svc.answer(...)`) and periodic publishers (`svc.publish_every(...)`),
and `main(args)`, which is `run_service("<name>", load(args), setup)`. `run_service` blocks until
SIGINT or SIGTERM, then stops the publishers, undeclares everything and closes the session (an open
Zenoh session hangs the interpreter at exit).
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from types import FrameType
from typing import Any, TypeVar

import zenoh
from pydantic import BaseModel

from colonypick.schemas.common import Empty, ServiceInfo
from colonypick.schemas.endpoints import TABLE, lookup
from colonypick.schemas.keys import Keys
from colonypick.services.common import bus
from colonypick.services.common.config import ServiceConfig
from colonypick.services.common.exitcodes import ExitCode

log = logging.getLogger(__name__)

Req = TypeVar("Req", bound=BaseModel)
Cfg = TypeVar("Cfg", bound=ServiceConfig)
H = TypeVar("H")

Produced = BaseModel | tuple[BaseModel, bytes] | None
"""What a periodic producer returns: a sample, a sample with bytes, or None (nothing this time)."""


def package_version() -> str:
    """The installed colonypick version (or `dev` from a bare checkout)."""
    try:
        return version("colonypick")
    except PackageNotFoundError:
        return "dev"


class Service:
    """A running service: its session, keys and endpoints."""

    def __init__(
        self,
        name: str,
        session: zenoh.Session,
        station: str,
        *,
        queue_depth: int = bus.DEFAULT_QUEUE_DEPTH,
        queue_depths: dict[str, int] | None = None,
    ):
        """A service on `session` for `station`.

        Args:
            name: the service (`camera`, `vision`, `ik`, `arm`, `orchestrator`).
            session: its open Zenoh session.
            station: the station in its keys.
            queue_depth: the queue bound of each endpoint (its config's `queue_depth`).
            queue_depths: per-endpoint bounds that win over everything else (its config's
                `queue_depths`; `info` names the info endpoint).
        """
        if queue_depth < 1:
            raise ValueError(f"queue_depth must be >= 1, not {queue_depth}")
        self.name = name
        self.queue_depth = queue_depth
        self.queue_depths = dict(queue_depths or {})
        self.session = session
        self.station = station
        self.keys = Keys(station)
        self.started_at = time.time()
        self.info_extra: Callable[[], dict[str, Any]] = dict
        self.stop_event = threading.Event()
        self._served: list[bus.Served] = []
        self._closers: list[Callable[[], None]] = []
        self._token: Any = None

    def serve(
        self,
        key: str,
        request_type: type[Req],
        handler: Callable[[Req], BaseModel],
        *,
        workers: int = 1,
        queue_depth: int | None = None,
        endpoint: str | None = None,
    ) -> None:
        """Serve a JSON endpoint (see `colonypick.services.common.bus.serve`).

        The queue bound is `queue_depths[endpoint]` if configured, else `queue_depth`, else the
        service's `queue_depth`.
        """
        depth = self.depth_of(endpoint, queue_depth)
        self._served.append(
            bus.serve(self.session, key, request_type, handler, workers=workers, queue_depth=depth)
        )

    def depth_of(self, endpoint: str | None, default: int | None = None) -> int:
        """The queue bound of `endpoint`: configured per endpoint, else `default`, else ours."""
        if endpoint is not None and endpoint in self.queue_depths:
            return self.queue_depths[endpoint]
        return default if default is not None else self.queue_depth

    @property
    def served(self) -> list[bus.Served]:
        """The queryables declared so far (their keys and queues)."""
        return list(self._served)

    def answer(
        self,
        endpoint: str,
        handler: Callable[[Any], BaseModel | tuple[BaseModel, bytes]] | Callable[
            [Any, bytes], BaseModel | tuple[BaseModel, bytes]
        ],
        *,
        workers: int = 1,
        key: str | None = None,
        queue_depth: int | None = None,
    ) -> None:
        """Serve this service's `endpoint` of the contract with `handler`.

        The endpoint table gives the request model and whether the request carries bytes (then
        `handler(request, bytes)`, else `handler(request)`); a `(reply, bytes)` result is sent as
        a blob reply. A result that is not the table's reply model (or bytes on an endpoint whose
        reply carries none) is logged and answered as an `internal` error, so a caller never gets
        a reply that breaks the contract.

        Args:
            endpoint: the endpoint's name within this service (`move`, `segment`, ...).
            handler: request (and bytes) -> reply; raise `ServiceError` for a typed error.
            workers: handler threads; 1 serialises the requests of this endpoint.
            key: serve this key expression instead of the station's (e.g. a wildcard station).
            queue_depth: the queue bound of this endpoint, running handlers included, past which
                a query is answered `busy`; a configured `queue_depths[endpoint]` wins over it,
                and without either it is the service's `queue_depth`.

        Raises:
            KeyError: the endpoint is not in the table.
            ValueError: it is a publisher, not a queryable (or a bound below 1).
        """
        row = lookup(self.name, endpoint)
        if row.kind != "queryable" or row.request is None:
            raise ValueError(f"{row.path} is a publisher: use publish_every")
        k = key or self.keys.endpoint(self.name, endpoint)
        reply_type = row.reply

        def checked(*args: Any) -> BaseModel | tuple[BaseModel, bytes]:
            out = handler(*args)
            model = out[0] if isinstance(out, tuple) else out
            wrong = None
            if not isinstance(model, reply_type):
                wrong = f"{type(model).__name__}, not its reply model {reply_type.__name__}"
            elif isinstance(out, tuple) and not row.reply_bytes:
                wrong = "bytes, which its reply does not carry"
            if wrong is not None:
                log.error("%s: the handler of %s answered %s", self.name, row.path, wrong)
                raise bus.ServiceError("internal", f"{row.path} answered {wrong}")
            return out

        depth = self.depth_of(endpoint, queue_depth)
        if row.request_bytes:
            served = bus.serve_blob(
                self.session, k, row.request, checked, workers=workers, queue_depth=depth
            )
        else:
            served = bus.serve(
                self.session, k, row.request, checked, workers=workers,  # type: ignore[arg-type]
                queue_depth=depth,
            )
        self._served.append(served)

    def every(
        self, period_s: float, fn: Callable[[], None], *, name: str, first_now: bool = True
    ) -> threading.Thread:
        """Call `fn` every `period_s` seconds in a thread that stops when the service closes.

        The rate is fixed while `fn` keeps up; after a call that overran its period the next one
        waits a whole period, so a slow job (a preview frame) never runs back to back and starves
        the service's queries. An exception from `fn` is logged (the traceback once, then one line
        each hundredth time) and the schedule goes on: a periodic job must not die on one bad tick.

        Args:
            period_s: seconds between calls (> 0).
            fn: the job.
            name: the thread's name (shows in logs and stack dumps).
            first_now: call `fn` at once; otherwise the first call is one period after start.
        """
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, not {period_s}")
        stop = threading.Event()

        def loop() -> None:
            nxt = time.monotonic() + (0.0 if first_now else period_s)
            failures = 0
            while not stop.wait(max(0.0, nxt - time.monotonic())):
                try:
                    fn()
                    failures = 0
                except Exception as exc:
                    if failures == 0:
                        log.exception("%s: periodic job %s failed", self.name, name)
                    elif failures % 100 == 0:
                        log.error("%s: periodic job %s failed %d times in a row: %s",
                                  self.name, name, failures + 1, exc)
                    failures += 1
                now = time.monotonic()
                nxt = nxt + period_s if nxt + period_s > now else now + period_s

        thread = threading.Thread(target=loop, name=name, daemon=True)

        def halt() -> None:
            stop.set()
            thread.join(timeout=5)

        self._closers.append(halt)
        thread.start()
        return thread

    def publish_every(
        self,
        endpoint: str,
        period_s: float,
        produce: Callable[[], Produced],
        *,
        first_now: bool = True,
    ) -> threading.Thread:
        """Publish what `produce()` returns on this service's `endpoint` every `period_s` seconds.

        The publisher is declared here and undeclared at shutdown, after its thread stopped. A
        `ServiceError` from `produce` (no frame, no link) skips that tick quietly.

        Raises:
            KeyError: the endpoint is not in the table.
            ValueError: it is a queryable, not a publisher.
        """
        row = lookup(self.name, endpoint)
        if row.kind != "publisher":
            raise ValueError(f"{row.path} is a queryable: use answer")
        pub = self.publisher(self.keys.endpoint(self.name, endpoint))

        def tick() -> None:
            try:
                out = produce()
            except bus.ServiceError as exc:
                log.debug("%s: nothing to publish: %s", row.path, exc)
                return
            if out is None:
                return
            model, blob = out if isinstance(out, tuple) else (out, None)
            if not isinstance(model, row.reply):
                raise TypeError(
                    f"{row.path} publishes {row.reply.__name__}, not {type(model).__name__}"
                )
            bus.publish(pub, model, blob)

        return self.every(period_s, tick, name=f"{self.name}-{endpoint}", first_now=first_now)

    def publisher(self, key: str) -> Any:
        """Declare a publisher that is undeclared on shutdown."""
        pub = self.session.declare_publisher(key)
        self._closers.append(pub.undeclare)
        return pub

    def on_close(self, fn: Callable[[], None]) -> None:
        """Run `fn` at shutdown, before the session closes (in reverse order of registration)."""
        self._closers.append(fn)

    def info(self) -> ServiceInfo:
        """The `ServiceInfo` of this service."""
        return ServiceInfo(
            service=self.name,
            station=self.station,
            host=socket.gethostname(),
            pid=os.getpid(),
            version=package_version(),
            started_at=self.started_at,
            uptime_s=time.time() - self.started_at,
            extra=self.info_extra(),
        )

    def start(self) -> None:
        """Answer `<name>/info` and declare the liveliness token (after the endpoints exist)."""
        self.serve(self.keys.info(self.name), Empty, lambda _req: self.info(), endpoint="info")
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.name))
        log.info("%s serving on station %s", self.name, self.station)

    def close(self) -> None:
        """Withdraw the token, undeclare endpoints and publishers, run closers."""
        self.stop_event.set()
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                log.debug("token already undeclared")
            self._token = None
        for served in self._served:
            served.undeclare()
        self._served.clear()
        for fn in reversed(self._closers):
            try:
                fn()
            except Exception:
                log.exception("error while shutting down %s", self.name)
        self._closers.clear()


def configure_logging(level: str = "INFO", name: str | None = None) -> None:
    """Log to stderr with the service name in each line."""
    tag = f"[{name}] " if name else ""
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s {tag}%(levelname)s %(name)s: %(message)s",
    )


class StartRefused(RuntimeError):
    """`setup` declines to start, for a reason its one log line says in full (no traceback).

    Another process holds what this one needs (the orchestrator's journal). Exit code 1.
    """


def run_service(
    name: str,
    config: Cfg,
    setup: Callable[[Service, Cfg], H],
    *,
    ready: Callable[[Service, H], None] | None = None,
) -> int:
    """Run a service until SIGINT/SIGTERM (or `svc.stop_event`); returns the process exit code.

    Args:
        name: service name (`camera`, `vision`, `ik`, `arm`, `orchestrator`).
        config: the service's config (its `bus` section says how to connect).
        setup: `setup(svc, config) -> handlers` declares the endpoints; may raise to abort
            start-up (exit code 1).
        ready: optional `ready(svc, handlers)` once serving (tests use it).
    """
    configure_logging(config.log_level, name)
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("%s: signal %d, shutting down", name, signum)
        stop.set()

    previous = (
        {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        if threading.current_thread() is threading.main_thread()
        else {}
    )
    try:
        served = {e.name for e in TABLE if e.service == name and e.kind == "queryable"} | {"info"}
        unknown = sorted(set(config.queue_depths) - served)
        if unknown:  # a typo would leave the endpoint at the default bound without a word
            log.error("%s: queue_depths names %s, not endpoints of %s (%s)", name, unknown, name,
                      ", ".join(sorted(served)))
            return ExitCode.USAGE
        try:
            session = bus.open_session(config.bus)
        except bus.BusError as exc:
            log.error("%s", exc)
            return ExitCode.NO_CONNECT
        with session:
            svc = Service(
                name,
                session,
                config.bus.station,
                queue_depth=config.queue_depth,
                queue_depths=config.queue_depths,
            )
            try:
                handlers = setup(svc, config)
                svc.start()
                if ready is not None:
                    ready(svc, handlers)
                while not stop.is_set() and not svc.stop_event.is_set():
                    stop.wait(0.2)
            except StartRefused as exc:
                log.error("%s refused to start: %s", name, exc)
                return ExitCode.ERROR
            except Exception:
                log.exception("%s failed", name)
                return ExitCode.ERROR
            finally:
                svc.close()
        return ExitCode.OK
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
