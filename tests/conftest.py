"""Shared fixtures: a real Zenoh router on a random loopback port and clients of it."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from colonypick.schemas.common import Empty, ServiceInfo
from colonypick.schemas.keys import Keys
from colonypick.services.common.bus import BusConfig, CallTimeout, NoReply, call, zenoh_config

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Router:
    """An in-process Zenoh router (mode router, multicast off) listening on loopback."""

    def __init__(self) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        cfg = BusConfig(mode="router", listen=[self.endpoint], connect=[])
        self.session = zenoh.open(zenoh_config(cfg))

    def client_config(self, station: str = "local") -> BusConfig:
        """A client `BusConfig` connected to this router."""
        return BusConfig(mode="client", connect=[self.endpoint], station=station)

    def close(self) -> None:
        self.session.close()


@pytest.fixture
def router() -> Iterator[Router]:
    """A fresh router per test."""
    r = Router()
    try:
        yield r
    finally:
        r.close()


@pytest.fixture
def bus_config(router: Router) -> BusConfig:
    """Client config connected to the test's router."""
    return router.client_config()


@pytest.fixture
def session(bus_config: BusConfig) -> Iterator[zenoh.Session]:
    """A client session on the test's router."""
    s = zenoh.open(zenoh_config(bus_config))
    try:
        yield s
    finally:
        s.close()


def colonypick_cmd(*args: str) -> list[str]:
    """argv running the colonypick CLI of this checkout with the test interpreter."""
    return [sys.executable, "-m", "colonypick.cli", *args]


def run_cli(*args: str, timeout: float = 60, **kw: Any) -> subprocess.CompletedProcess[str]:
    """Run `colonypick ARGS` to completion and capture its output."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        colonypick_cmd(*args),
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        **kw,
    )


def wait_for(predicate: Callable[[], Any], timeout: float = 10.0, interval: float = 0.05) -> bool:
    """Poll `predicate` until it is true or `timeout` seconds pass."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


def wait_serving(session: zenoh.Session, station: str, name: str, timeout: float = 10.0) -> None:
    """Block until `session` itself gets an answer from service `name`'s `<name>/info`.

    The router learns of a service's queryables asynchronously, and a client session may
    answer a query with no replies when it knows of no matching queryable yet (zenoh#2767),
    so calling a service started a moment ago is a race. A service declares its endpoints
    before `<name>/info` on one session, so once the calling session reaches `info` it
    reaches the endpoints too.
    """
    key = Keys(station).info(name)

    def answered() -> bool:
        try:
            call(session, key, Empty(), ServiceInfo, timeout_s=1.0)
        except (NoReply, CallTimeout):
            return False
        return True

    assert wait_for(answered, timeout=timeout), f"{key}: no answer within {timeout} s"
