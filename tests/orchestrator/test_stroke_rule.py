"""The 90 % / 10 % rule that judges a syringe stroke whose reply was lost, on both sides of each.

`stroke_done` reads the idle arm's volume on arm/state (real Zenoh): moved the right way by at
least 90 % of the stroke, it happened; by at most 10 %, it did not (and is sent again); in
between (a stroke stopped part-way) it cannot be told. A draw judged done too early keeps a short
sample; one judged not done too late draws the colony twice.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest

from colonypick.schemas.arm import ArmState
from colonypick.services.common.bus import open_session, publish
from colonypick.services.orchestrator.config import OrchestratorConfig
from colonypick.services.orchestrator.machine import RunClient
from tests.conftest import wait_for
from tests.orchestrator.doubles import orchestrator_yaml


class _Waits:
    def need(self, services: Any) -> None:
        raise AssertionError(f"the arm is up: nothing to wait for ({services})")

    def paused(self, reason: str, until: Any) -> None:
        raise AssertionError(reason)

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)


@pytest.fixture
def judge(router: Any, tmp_path: Any) -> Any:
    cfg = OrchestratorConfig.model_validate(orchestrator_yaml(tmp_path, router.endpoint))
    arm = open_session(router.client_config())
    orch = open_session(cfg.bus)
    client = RunClient(orch, cfg, _Waits(), lambda *_a, **_k: None)  # type: ignore[arg-type]
    token = arm.liveliness().declare_token(client.keys.alive("arm"))
    pub = arm.declare_publisher(client.keys.arm_state)
    held = [0.0]
    stop = threading.Event()

    def states() -> None:
        while not stop.is_set():
            publish(pub, ArmState(stamp=time.time(), connected=True, joints={}, targets={},
                                  moving=False, held_ul=held[0]))  # fmt: skip
            stop.wait(0.05)

    threading.Thread(target=states, daemon=True).start()

    def at(volume: float) -> RunClient:
        held[0] = volume
        assert wait_for(lambda: client.fresh_held_ul(time.monotonic()) == volume, timeout=10)
        return client

    try:
        assert wait_for(lambda: not client.missing(["arm"]), timeout=10)
        yield at
    finally:
        stop.set()
        client.close()
        token.undeclare()
        orch.close()
        arm.close()


@pytest.mark.parametrize(("now", "done"), [
    (12.0, True), (11.8, True),  # all of it; 90 %
    (11.6, None), (10.4, None),  # 80 %, 20 %: stopped part-way
    (10.2, False), (10.0, False),  # 10 %; nothing
])
def test_an_aspirate_of_2_ul_from_10_ul(judge: Any, now: float, done: bool | None) -> None:
    assert judge(now).stroke_done("aspirate", 10.0, 2.0) is done


@pytest.mark.parametrize(("now", "done"), [
    (8.0, True), (8.2, True), (8.4, None), (9.6, None), (9.8, False), (10.0, False),
])
def test_a_dispense_of_2_ul_from_10_ul(judge: Any, now: float, done: bool | None) -> None:
    assert judge(now).stroke_done("dispense", 10.0, 2.0) is done
