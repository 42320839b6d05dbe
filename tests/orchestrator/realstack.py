"""One real station in simulation shared by a test module, and an orchestrator in the test process.

`RealStack` runs the router and the real camera (`--sim`: the rendered scene, the one stand-in, for
the USB camera that cannot exist here), vision (the shipped U-Net), ik (the shipped model and the
checked refinement) and arm (`--sim`: the real firmware in simavr behind the real arm service) under
a `Supervisor`, and records every `arm/state` the firmware's status produced. The orchestrator is
not one of its children: `Orch` serves the real orchestrator on a session of the test process
(as `colonypick serve orchestrator` would), so a test can choose its config and journal, close it
mid-run and start it again.

The scene (`real_scene`) is the demo scene cut to a few isolated colonies and moved out along
base x, so that one of them lies past the arm's reach at the agar while the rest, the hover pose
and the destination stay within it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from colonypick.schemas.arm import ArmState
from colonypick.schemas.common import Empty
from colonypick.schemas.keys import Keys
from colonypick.schemas.orchestrator import ControlRequest, Event, RunReply, RunRequest, StatusReply
from colonypick.services.common.bus import BusConfig, call, decode_sample, open_session
from colonypick.services.common.service import Service
from colonypick.services.orchestrator.config import OrchestratorConfig
from colonypick.services.orchestrator.journal import Journal
from colonypick.services.orchestrator.service import setup
from colonypick.stack.demo import station_config, wait_alive
from colonypick.stack.supervisor import Supervisor, free_port, stack_specs
from tests.conftest import wait_serving
from tests.orchestrator.test_exactly_once import Log

SERVICES = ("camera", "vision", "ik", "arm")
# Demo-scene colonies, isolated (4 mm to the next), by their offset from the dish centre: three
# on its near side and one on its far side, 4.6 cm further out along base x than the nearest.
REACHABLE_IDS = (15, 10, 14)
FAR_ID = 13
SHIFT_X_M = 0.045
"""How far the plate is moved out: the far colony's centre lands at x = 0.250 m, 8-10 mm past
the arm's reach with the needle pointing down at the agar and above it (0.240-0.2425 m on the x
axis), the others at 0.2045-0.2146 m."""
HOVER_HEIGHT_M = 0.09
"""The camera's height over the agar while hovering: the default 0.16 m is out of reach above the
moved plate's centre with the tool pointing down."""


def real_scene(tmp: Path) -> Path:
    """The scene of this module's stack (see the module docstring), written to `tmp`."""
    from colonypick.sim.scene import load_scene, save_scene

    scene = load_scene()
    keep = {*REACHABLE_IDS, FAR_ID}
    assert keep <= set(scene.isolated(4e-3)), "the demo scene changed: pick other colonies"
    cx, cy = scene.plate.center_m
    # no marker ink on the lid: every detection should be a colony (as tests/orchestrator's
    # small_scene), so a miss means the chain is wrong
    plate = scene.plate.model_copy(update={"marker": 0, "center_m": (cx + SHIFT_X_M, cy)})
    colonies = [c.model_copy(update={"x_m": c.x_m + SHIFT_X_M})
                for c in scene.colonies if c.id in keep]  # fmt: skip
    moved = scene.model_copy(update={"plate": plate, "colonies": colonies})
    path = tmp / "scene.yaml"
    save_scene(moved, path)
    return path


class RealStack:
    """The real services of one station (all but the orchestrator), started and ready."""

    def __init__(self, tmp: Path) -> None:
        from colonypick.sim.scene import load_scene

        self.tmp = tmp
        self.scene_path = real_scene(tmp)
        self.scene = load_scene(self.scene_path)
        self.station_cfg = station_config(self.scene, str(self.scene_path), tmp, str(tmp / "runs"))
        self.station_cfg["orchestrator"]["hover_height_m"] = HOVER_HEIGHT_M
        cfg_path = tmp / "station.yaml"
        cfg_path.write_text(yaml.safe_dump(self.station_cfg))
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.keys = Keys("local")
        self.log = Log()
        self.sup = Supervisor(
            stack_specs(self.port, config=str(cfg_path), sim=True, services=SERVICES),
            out=self.log, backoff_initial_s=0.1, backoff_max_s=0.2, stop_grace_s=1,
        )  # fmt: skip
        self.trace: list[ArmState] = []
        self._trace_lock = threading.Lock()
        self.session: zenoh.Session | None = None
        self.sup.start()
        try:
            self.session = open_session(BusConfig(connect=[self.endpoint]))
            self._sub = self.session.declare_subscriber(self.keys.arm_state, self._on_state)
            wait_alive(self.session, "local", SERVICES, 240)
            for name in SERVICES:
                wait_serving(self.session, "local", name, timeout=60)
        except BaseException:
            self.close()
            raise

    def _on_state(self, sample: zenoh.Sample) -> None:
        st = decode_sample(sample, ArmState)[0]
        with self._trace_lock:
            self.trace.append(st)

    def states(self) -> list[ArmState]:
        """Every arm/state received so far, oldest first."""
        with self._trace_lock:
            return list(self.trace)

    def orchestrator_config(self, journal: Path, **extra: Any) -> OrchestratorConfig:
        """The station's orchestrator section (as `colonypick up` gives it) with `extra`."""
        section = {
            **self.station_cfg["orchestrator"],
            "journal_path": str(journal),
            "retry_wait_s": 0.2,
            "bus": {"mode": "client", "connect": [self.endpoint]},
            **extra,
        }
        return OrchestratorConfig.model_validate(section)

    def close(self) -> None:
        """Stop every child; the session last."""
        try:
            self.sup.stop()
        finally:
            if self.session is not None:
                self.session.close()
                self.session = None


class Orch:
    """The real orchestrator served in the test process, with the events it published."""

    def __init__(self, stack: RealStack, cfg: OrchestratorConfig) -> None:
        assert stack.session is not None
        self.stack, self.cfg, self.keys = stack, cfg, stack.keys
        self.session = stack.session
        self.events: list[Event] = []
        self._events_sub = self.session.declare_subscriber(
            self.keys.orchestrator_events,
            lambda s: self.events.append(decode_sample(s, Event)[0]),
        )
        self.svc: Service | None = None
        self.start()

    def start(self) -> None:
        """Serve an orchestrator (which resumes the journal's unfinished run at start-up)."""
        self._orch_session = open_session(self.cfg.bus)
        self.svc = Service("orchestrator", self._orch_session, "local")
        self.orchestrator = setup(self.svc, self.cfg).orchestrator
        self.svc.start()
        wait_serving(self.session, "local", "orchestrator", timeout=30)

    def stop(self) -> None:
        """Close the orchestrator and its session, as at a shutdown mid-run."""
        assert self.svc is not None
        self.svc.close()
        self._orch_session.close()
        self.svc = None

    def run(self, **req: Any) -> RunReply:
        """orchestrator/run."""
        return call(self.session, self.keys.orchestrator_run, RunRequest(**req), RunReply, 10)

    def status(self) -> StatusReply:
        """orchestrator/status."""
        return call(self.session, self.keys.orchestrator_status, Empty(), StatusReply, 10)

    def control(self, action: str) -> StatusReply:
        """orchestrator/control."""
        return call(
            self.session, self.keys.orchestrator_control,
            ControlRequest(action=action), StatusReply, 10,  # type: ignore[arg-type]
        )  # fmt: skip

    def wait_state(self, *states: str, timeout_s: float = 120.0) -> StatusReply:
        """The first status in one of `states`; fails after the (generous) deadline."""
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.status()
            if st.state in states:
                return st
            assert st.state != "FAULT", f"FAULT waiting for {states}: {st.reason}"
            assert time.monotonic() < deadline, f"never reached {states}; last {st}"
            time.sleep(0.05)

    def wait_event(self, name: str, after: int = 0, timeout_s: float = 120.0) -> int:
        """Index of the first event `name` at or after index `after`."""
        deadline = time.monotonic() + timeout_s
        while True:
            for i, e in enumerate(list(self.events)[after:], after):
                if e.event == name:
                    return i
            assert time.monotonic() < deadline, (name, [e.event for e in self.events][-20:])
            time.sleep(0.02)

    def journal(self) -> Journal:
        """The run journal (a fresh handle)."""
        return Journal(self.cfg.journal_file())

    def close(self) -> None:
        """Stop the orchestrator if it runs (aborting its run first), and the event listener."""
        if self.svc is not None:
            st = self.status()
            if st.state not in ("IDLE", "DONE"):
                self.control("abort")
                # an abort from FAULT passes through FAULT on its way to IDLE
                deadline = time.monotonic() + 60
                while self.status().state not in ("IDLE", "DONE"):
                    assert time.monotonic() < deadline, f"the abort never ended: {self.status()}"
                    time.sleep(0.05)
            self.stop()
        self._events_sub.undeclare()


@pytest.fixture(scope="module")
def real_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RealStack]:
    """The module's real station (camera, vision, ik, arm under a supervisor), stopped after."""
    from tests.orchestrator.test_stack import IK_MODEL, VISION_WEIGHTS

    if not (IK_MODEL.exists() and VISION_WEIGHTS.exists()):
        pytest.skip("the shipped IK model and U-Net weights are not in this checkout")
    stack = RealStack(tmp_path_factory.mktemp("realstack"))
    try:
        yield stack
    finally:
        stack.close()
