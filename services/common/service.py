"""The life of a service process: session, liveliness token, info endpoint, signals, shutdown.

A service's `main` builds its config and calls `run_service(name, config, setup)`; `setup(svc)`
declares the endpoints with `svc.serve(...)`. `run_service` blocks until SIGINT or SIGTERM, then
undeclares everything and closes the session (an open Zenoh session hangs the interpreter at exit).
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
from colonypick.schemas.keys import Keys
from colonypick.services.common import bus
from colonypick.services.common.config import ServiceConfig

log = logging.getLogger(__name__)

Req = TypeVar("Req", bound=BaseModel)


def package_version() -> str:
    """The installed colonypick version (or `dev` from a bare checkout)."""
    try:
        return version("colonypick")
    except PackageNotFoundError:
        return "dev"


class Service:
    """A running service: its session, keys and endpoints."""

    def __init__(self, name: str, session: zenoh.Session, station: str):
        self.name = name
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
    ) -> None:
        """Serve a JSON endpoint (see `colonypick.services.common.bus.serve`)."""
        self._served.append(bus.serve(self.session, key, request_type, handler, workers=workers))

    def serve_blob(
        self,
        key: str,
        request_type: type[Req],
        handler: Callable[[Req, bytes], BaseModel | tuple[BaseModel, bytes]],
        *,
        workers: int = 1,
    ) -> None:
        """Serve an endpoint with raw bytes (see `colonypick.services.common.bus.serve_blob`)."""
        self._served.append(
            bus.serve_blob(self.session, key, request_type, handler, workers=workers)
        )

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
        self.serve(self.keys.info(self.name), Empty, lambda _req: self.info())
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


def run_service(
    name: str,
    config: ServiceConfig,
    setup: Callable[[Service], None],
    *,
    ready: Callable[[Service], None] | None = None,
) -> int:
    """Run a service until SIGINT/SIGTERM; returns the process exit code.

    Args:
        name: service name (`camera`, `vision`, `ik`, `arm`, `orchestrator`).
        config: the service's config (its `bus` section says how to connect).
        setup: declares the endpoints; may raise to abort start-up (exit code 1).
        ready: optional callback once serving (tests use it).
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
        try:
            session = bus.open_session(config.bus)
        except bus.BusError as exc:
            log.error("%s", exc)
            return 3
        with session:
            svc = Service(name, session, config.bus.station)
            try:
                setup(svc)
                svc.start()
                if ready is not None:
                    ready(svc)
                while not stop.is_set() and not svc.stop_event.is_set():
                    stop.wait(0.2)
            except Exception:
                log.exception("%s failed", name)
                return 1
            finally:
                svc.close()
        return 0
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
