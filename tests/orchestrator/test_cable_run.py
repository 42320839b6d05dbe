"""A run through a pulled cable and a SIGKILLed arm service, with the real firmware in simavr.

The router, the arm service (`colonypick serve arm`, on a simavr pty) and the orchestrator are
real processes under the supervisor; camera, vision and ik are the doubles of doubles.py, on
the test's session (the camera renders from the joints the real arm reports; the doubles'
world has Cartesian joints, small angles the reference arm takes). The sim resets the firmware
whenever a host opens its port, as an Uno does (DTR).

1. The cable is pulled while the arm moves: the move answers device_fault, the run goes to FAULT
   with the reason; the cable goes back, the arm service reconnects (to a rebooted firmware) and
   the run resumes on the operator's command.
2. The arm service is SIGKILLed while the arm moves with a sample in the syringe; the supervisor
   restarts it, its connection reboots the firmware (the plunger home: the sample is gone), and
   the run does not take the rebooted firmware's 0 uL as anything: FAULT asks the person, the
   colony is failed and keeps its well, and the run resumes on command.

Then, from the journal and the firmware's arm/state: no colony drawn twice, nothing dispensed
twice, no well given twice, the run done.
"""

from __future__ import annotations

import io
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from colonypick.schemas.arm import ArmState
from colonypick.schemas.common import Empty
from colonypick.schemas.keys import Keys
from colonypick.schemas.orchestrator import (
    ControlRequest,
    Event,
    RunReply,
    RunRequest,
    StatusReply,
)
from colonypick.services.arm.simavr import SimArm
from colonypick.services.common.bus import (
    BusConfig,
    CallError,
    call,
    decode_sample,
    open_session,
    publish,
)
from colonypick.services.orchestrator.client import RunFault
from colonypick.services.orchestrator.config import OrchestratorConfig
from colonypick.services.orchestrator.journal import WELL_HELD_PHASES, Journal, PickRecord
from colonypick.services.orchestrator.machine import PickMachine
from colonypick.stack.supervisor import ChildSpec, Supervisor, colonypick_argv, free_port
from tests.arm.conftest import needs_toolchain
from tests.conftest import wait_for
from tests.orchestrator.doubles import Station, World, orchestrator_yaml

COLONIES = [(0.010, 0.012, 0.0012), (-0.015, 0.004, 0.0010), (0.004, -0.018, 0.0015),
            (-0.008, -0.010, 0.0011)]  # fmt: skip
STROKE_UL = 20.0


class Log(io.StringIO):
    """The supervisor's output, written from its threads."""

    def __init__(self) -> None:
        super().__init__()
        self.lock = threading.Lock()

    def write(self, s: str) -> int:
        with self.lock:
            return super().write(s)


@needs_toolchain
def test_a_run_goes_through_a_pulled_cable_and_a_killed_arm_service(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    link = tmp_path / "arm-port"
    orch = orchestrator_yaml(
        tmp_path, endpoint, retry_wait_s=0.2, call_timeout_s=2.0, move_timeout_s=10.0,
        aspirate_ul=STROKE_UL, dispense_ul=STROKE_UL,
    )  # fmt: skip
    arm = {
        "backend": "serial", "port": str(link), "speed_scale": 0.3, "reconnect_interval_s": 0.2,
        "bus": {"mode": "client", "connect": [endpoint]},
    }  # fmt: skip
    cfg = tmp_path / "station.yaml"
    cfg.write_text(yaml.safe_dump({"orchestrator": orch, "arm": arm}))
    specs = [
        ChildSpec("router", colonypick_argv("router", "--listen", endpoint),
                  ready_tcp=("127.0.0.1", port)),
        ChildSpec("arm", colonypick_argv("serve", "arm", "--config", str(cfg))),
        ChildSpec("orchestrator", colonypick_argv("serve", "orchestrator", "--config", str(cfg))),
    ]  # fmt: skip
    log = Log()
    keys = Keys("local")
    trace: list[ArmState] = []
    events: list[Event] = []

    def wait(pred: Any, timeout_s: float, what: str) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            v = pred()
            if v:
                return v
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what}:\n{log.getvalue()[-4000:]}")

    with SimArm(link=link, auto_reset=True) as sim:
        sup = Supervisor(specs, out=log, backoff_initial_s=0.1, backoff_max_s=0.2, stop_grace_s=5)
        try:
            sup.start()
            with open_session(BusConfig(connect=[endpoint])) as session:

                def status() -> StatusReply | None:
                    try:
                        return call(session, keys.orchestrator_status, Empty(), StatusReply,
                                    timeout_s=1.0)  # fmt: skip
                    except CallError:
                        return None

                def control(action: str) -> None:
                    call(session, keys.orchestrator_control, ControlRequest(action=action),
                         StatusReply, timeout_s=5.0)  # fmt: skip

                def arm_moving() -> bool:
                    return bool(trace) and trace[-1].connected and trace[-1].moving

                subs = [
                    session.declare_subscriber(
                        keys.arm_state, lambda s: trace.append(decode_sample(s, ArmState)[0])
                    ),
                    session.declare_subscriber(
                        keys.orchestrator_events,
                        lambda s: events.append(decode_sample(s, Event)[0]),
                    ),
                ]
                world = World(colonies=list(COLONIES))
                doubles = Station(session, world, services=("camera", "vision", "ik"))
                try:
                    wait(lambda: (s := status()) and not s.missing_services, 60, "the stack")
                    wait(lambda: trace and trace[-1].connected, 30, "the arm connected")
                    boot0 = trace[-1].booted_s
                    run = call(session, keys.orchestrator_run, RunRequest(), RunReply,
                               timeout_s=10)  # fmt: skip

                    # 1. the cable pulled while the arm moves down into the first colony
                    wait(lambda: (s := status()) and s.state == "APPROACH" and arm_moving(),
                         60, "the first approach under way")  # fmt: skip
                    sim.unplug()
                    st = wait(lambda: (s := status()) and s.state == "FAULT" and s, 30,
                              "FAULT after the cable was pulled")  # fmt: skip
                    assert st.reason and "device_fault" in st.reason and "port lost" in st.reason
                    sim.plug()
                    wait(lambda: trace[-1].connected and trace[-1].booted_s != boot0, 30,
                         "the arm reconnected to a rebooted firmware")  # fmt: skip
                    boot1 = trace[-1].booted_s
                    control("resume")

                    # 2. the arm service killed with a sample in the syringe, the arm moving
                    wait(lambda: (s := status()) and s.state in ("RETRACT", "DISPENSE")
                         and arm_moving() and trace[-1].held_ul > STROKE_UL / 2,
                         60, "a sample on its way to its well")  # fmt: skip
                    old = sup.kill("arm")
                    sup.wait_running("arm", timeout_s=30, other_than=old)
                    st = wait(lambda: (s := status()) and s.state == "FAULT" and s, 60,
                              "FAULT after the arm's firmware rebooted")  # fmt: skip
                    assert st.reason and "rebooted" in st.reason, st.reason
                    assert trace[-1].booted_s not in (boot0, boot1)
                    control("resume")
                    done = wait(lambda: (s := status()) and s.state in ("DONE", "FAULT") and s,
                                90, "the end of the run")  # fmt: skip
                    assert done.state == "DONE", (done.reason, log.getvalue()[-4000:])
                    time.sleep(0.3)  # the last arm/state reports
                finally:
                    for sub in subs:
                        sub.undeclare()
                    doubles.close()
        finally:
            sup.stop()
    text = log.getvalue()
    assert "arm exited with -9" in text and sup.restarts("arm") == 1
    assert sup.restarts("orchestrator") == 0

    j = Journal(Path(orch["runs_dir"]) / "journal-local.sqlite")
    picks = j.picks(run.run_id)
    assert j.run(run.run_id).state == "done"
    outcomes = [(p.colony_id, p.outcome, p.phase, p.reason) for p in picks]
    assert len(picks) == len(COLONIES) and all(p.outcome is not None for p in picks), outcomes
    failed = [p for p in picks if p.outcome == "failed"]
    # the colony under the cable (its approach) and the one whose sample the reboot pushed out
    assert len(failed) == 2, outcomes
    assert any("port lost" in (p.reason or "") for p in failed), outcomes
    held = [p for p in failed if p.phase in WELL_HELD_PHASES]
    assert len(held) == 1 and "homing" in (held[0].reason or ""), outcomes
    picked = [p for p in picks if p.outcome == "picked"]
    assert len(picked) == 2 and all(p.phase == "done" for p in picked), outcomes
    # no well given twice: every well that may hold a sample is its colony's alone
    wells = [p.well for p in picks if p.phase in WELL_HELD_PHASES]
    assert len(wells) == len(set(wells)) == 3
    dest = orch.get("default_destination") or "default"
    used = sorted(w.well for w in j.used_wells(dest))
    assert used == sorted(wells), (used, wells)
    # strokes as the orchestrator sent them: one draw per colony that reached its sample, one
    # dispense per sample that reached its well; never a second one for the same colony (the
    # cable may land just after the approach, in the aspirate; the kill in the dispense)
    names = [e.event for e in events]
    cabled = next(p for p in failed if "port lost" in (p.reason or ""))
    drawn = len(picked) + 1 + (cabled.phase == "aspirating")
    assert names.count("arm.aspirate.started") == drawn, (names, outcomes)
    pushed = len(picked) + (held[0].phase == "dispensing")
    assert names.count("arm.dispense.started") == pushed, (names, outcomes)
    # the firmware's syringe: never two samples at once
    assert max(s.held_ul for s in trace) <= STROKE_UL + 0.5
    assert trace[-1].held_ul == pytest.approx(0.0, abs=0.5)


def test_no_stroke_is_judged_across_a_firmware_reboot(router: Any, tmp_path: Path) -> None:
    """The verdicts the run above does not reach: a lost stroke reply, an intent after a crash.

    arm/state is published here (an idle, connected arm); the run's client and its journal
    judgement are the orchestrator's own, on a real Zenoh session.
    """
    cfg = OrchestratorConfig.model_validate(orchestrator_yaml(tmp_path, router.endpoint))
    arm = open_session(router.client_config())
    pub = arm.declare_publisher(Keys("local").arm_state)
    token = arm.liveliness().declare_token(Keys("local").alive("arm"))
    state = {"held_ul": 0.0, "booted_s": 1000.0}
    stop = threading.Event()

    def states() -> None:
        while not stop.is_set():
            publish(pub, ArmState(stamp=time.time(), connected=True, joints={}, targets={},
                                  moving=False, **state))  # fmt: skip
            stop.wait(0.05)

    threading.Thread(target=states, daemon=True).start()
    orch = open_session(cfg.bus)
    machine = PickMachine(orch, cfg, Journal(tmp_path / "journal.sqlite"))
    client = machine.station
    try:
        assert wait_for(lambda: client.arm_boot() == (1000.0, 0.0), timeout=10)
        client.forget_boot()
        client.check_boot(1, "aspirate")  # the run's first look: this firmware run is known
        state["held_ul"] = 2.0
        assert wait_for(lambda: client.arm_boot() == (1000.0, 2.0), timeout=5)
        assert client.stroke_done("aspirate", 0.0, 2.0) is True  # the same firmware run
        # the firmware rebooted: its 0 uL would read as "not drawn" (drawn again) or "dispensed"
        state.update(held_ul=0.0, booted_s=2000.0)
        assert wait_for(lambda: client.arm_boot() == (2000.0, 0.0), timeout=5)
        for action, before in (("aspirate", 0.0), ("dispense", 2.0)):
            with pytest.raises(RunFault, match="rebooted"):
                client.stroke_done(action, before, 2.0)
        with pytest.raises(RunFault, match="rebooted"):
            machine._check_syringe_empty(3)  # 0 uL after a reboot is not "empty"
        client.forget_boot()  # a fault's resume: the person has looked
        machine._check_syringe_empty(3)
        assert client.stroke_done("dispense", 2.0, 2.0) is True

        # an intent a crashed orchestrator left: judged by its volume only when the firmware
        # has not rebooted since the pick began
        rec = PickRecord(run_id="r", colony_id=4, order_idx=0, phase="dispensing",
                         started_s=1500.0, dispense_before_ul=2.0)  # fmt: skip
        with pytest.raises(RunFault, match="rebooted"):
            machine._stroke_happened(rec, "dispense")
        rec.started_s = 2500.0
        assert machine._stroke_happened(rec, "dispense") is True
    finally:
        stop.set()
        client.close()
        token.undeclare()
        orch.close()
        arm.close()
