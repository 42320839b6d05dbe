"""Every service has one shape, and `run_service` runs that shape."""

from __future__ import annotations

import importlib
import inspect
import threading

import pytest

from colonypick.schemas.endpoints import SERVICES
from colonypick.services.common.config import ServiceConfig
from colonypick.services.common.service import Service, run_service


@pytest.mark.parametrize("name", SERVICES)
def test_each_service_is_config_handlers_setup_and_main(name):
    mod = importlib.import_module(f"colonypick.services.{name}.service")
    classes = [
        c for n, c in vars(mod).items()
        if inspect.isclass(c) and c.__module__ == mod.__name__ and n.endswith("Handlers")
    ]
    assert [c.__name__.lower() for c in classes] == [f"{name}handlers"]  # IKHandlers for ik
    handlers = classes[0]
    setup = inspect.signature(mod.setup)
    assert list(setup.parameters)[:2] == ["svc", "cfg"]
    assert setup.return_annotation in (handlers.__name__, handlers)
    assert list(inspect.signature(mod.main).parameters) == ["args"]
    cfg_type = inspect.signature(mod.load).return_annotation
    config_mod = importlib.import_module(f"colonypick.services.{name}.config")
    assert issubclass(getattr(config_mod, cfg_type), ServiceConfig)
    # main is the one call through the skeleton
    assert f'run_service("{name}", load(args), setup)' in inspect.getsource(mod.main)


class _Handlers:
    def __init__(self) -> None:
        self.closed = False


def _run(cfg, setup) -> tuple[threading.Thread, list[int]]:
    rc: list[int] = []
    t = threading.Thread(target=lambda: rc.append(run_service("ik", cfg, setup)), daemon=True)
    t.start()
    return t, rc


def test_run_service_passes_the_handlers_of_setup_to_ready(bus_config):
    cfg = ServiceConfig(bus=bus_config)
    got: dict[str, object] = {}
    ready = threading.Event()

    def setup(svc: Service, c: ServiceConfig) -> _Handlers:
        assert c is cfg
        h = _Handlers()
        svc.on_close(lambda: setattr(h, "closed", True))
        return h

    def on_ready(svc: Service, h: _Handlers) -> None:
        got["svc"], got["h"] = svc, h
        ready.set()

    rc: list[int] = []
    t = threading.Thread(
        target=lambda: rc.append(run_service("ik", cfg, setup, ready=on_ready)), daemon=True
    )
    t.start()
    assert ready.wait(10)
    h = got["h"]
    assert isinstance(h, _Handlers) and not h.closed
    svc = got["svc"]
    assert isinstance(svc, Service)
    svc.stop_event.set()
    t.join(10)
    assert rc == [0] and h.closed


def test_a_setup_that_fails_exits_1_and_still_closes_what_it_opened(bus_config):
    closed = threading.Event()

    def setup(svc: Service, _c: ServiceConfig) -> None:
        svc.on_close(closed.set)
        raise RuntimeError("no device")

    t, rc = _run(ServiceConfig(bus=bus_config), setup)
    t.join(20)
    assert rc == [1] and closed.is_set()
