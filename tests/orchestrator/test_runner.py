"""The state machine against real Zenoh queryables (test doubles speaking the real schemas)."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from colonypick.schemas.common import Empty
from colonypick.schemas.orchestrator import ControlRequest, Event, RunReply, RunRequest, StatusReply
from colonypick.services.common.bus import (
    RemoteError,
    ServiceError,
    call,
    decode_sample,
    open_session,
)
from colonypick.services.common.service import Service
from colonypick.services.orchestrator.config import OrchestratorConfig
from colonypick.services.orchestrator.journal import Journal
from colonypick.services.orchestrator.runner import Orchestrator
from colonypick.services.orchestrator.service import setup
from tests.conftest import wait_for, wait_serving
from tests.orchestrator.doubles import Station, World, orchestrator_yaml

COLONIES = [(0.010, 0.012, 0.0012), (-0.015, 0.004, 0.0010), (0.004, -0.018, 0.0015),
            (-0.008, -0.010, 0.0011), (0.020, -0.002, 0.0013)]  # fmt: skip


class Harness:
    def __init__(self, router: Any, tmp: Path, world: World, **cfg: Any) -> None:
        self.world = world
        bus_cfg = router.client_config()
        self.doubles_session = open_session(bus_cfg)
        self.station = Station(self.doubles_session, world)
        self.session = open_session(bus_cfg)
        self.cfg = OrchestratorConfig.model_validate(orchestrator_yaml(tmp, router.endpoint, **cfg))
        self.events: list[Event] = []
        self._sub = self.session.declare_subscriber(
            self.station.keys.orchestrator_events, self._on_event
        )
        self.svc: Service | None = None
        self.start_orchestrator()

    def _on_event(self, sample: zenoh.Sample) -> None:
        self.events.append(decode_sample(sample, Event)[0])

    def start_orchestrator(self) -> None:
        self.orch_session = open_session(self.cfg.bus)
        self.svc = Service("orchestrator", self.orch_session, "local")
        self.orch = setup(self.svc, self.cfg).orchestrator
        self.svc.start()
        wait_serving(self.session, "local", "orchestrator")

    def stop_orchestrator(self) -> None:
        assert self.svc is not None
        self.svc.close()
        self.orch_session.close()
        self.svc = None

    def run(self, **req: Any) -> RunReply:
        return call(
            self.session, self.station.keys.orchestrator_run, RunRequest(**req), RunReply, 5
        )

    def status(self) -> StatusReply:
        return call(self.session, self.station.keys.orchestrator_status, Empty(), StatusReply, 5)

    def control(self, action: str) -> StatusReply:
        return call(
            self.session, self.station.keys.orchestrator_control,
            ControlRequest(action=action), StatusReply, 5,  # type: ignore[arg-type]
        )  # fmt: skip

    def wait_state(self, *states: str, timeout_s: float = 30.0) -> StatusReply:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.status()
            if st.state in states:
                return st
            time.sleep(0.05)
        raise AssertionError(f"never reached {states}; last {st}")

    def journal(self) -> Journal:
        return Journal(self.cfg.journal_file())

    def close(self) -> None:
        if self.svc is not None:
            self.stop_orchestrator()
        self._sub.undeclare()
        self.station.close()
        self.session.close()
        self.doubles_session.close()


@pytest.fixture
def harness(router, tmp_path):
    made: list[Harness] = []

    def make(world: World | None = None, **cfg: Any) -> Harness:
        h = Harness(router, tmp_path, world or World(colonies=list(COLONIES)), **cfg)
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


def _publish_states(pub: Any, stop: threading.Event, held_ul: float, after_s: float = 0.0) -> None:
    """Publish an idle arm's arm/state holding `held_ul` every 50 ms (after `after_s`) until
    `stop`, from a daemon thread."""

    from colonypick.schemas.arm import ArmState
    from colonypick.services.common.bus import publish

    def states() -> None:
        stop.wait(after_s)
        while not stop.is_set():
            publish(pub, ArmState(stamp=time.time(), connected=True, joints={}, targets={},
                                  moving=False, held_ul=held_ul))  # fmt: skip
            stop.wait(0.05)

    threading.Thread(target=states, daemon=True).start()


def _nearest(p, colonies):
    d = [np.hypot(p[0] - x, p[1] - y) for x, y, _r in colonies]
    return int(np.argmin(d)), float(min(d))


def test_a_full_run_picks_every_colony_once_inside_it(harness) -> None:
    h = harness()
    rep = h.run(plate="p1")
    assert not rep.resumed
    st = h.wait_state("DONE")
    assert st.reason == "nothing found: all samples collected"
    assert st.counts.found == 5 and st.counts.picked == 5 and st.counts.remaining == 0
    j = h.journal()
    picks = j.picks(rep.run_id)
    hit = [_nearest(p.reached_point, COLONIES) for p in picks]
    assert sorted(i for i, _d in hit) == list(range(5))  # each colony exactly once
    for (i, d), p in zip(hit, picks, strict=True):
        assert d < COLONIES[i][2] / 2, (p.colony_id, d)  # well inside the colony
        assert p.reached_point[2] == pytest.approx(-0.0005)  # sampled just under the surface
        assert p.joints_sent is not None and "syringe_plunger" not in p.joints_sent
    # the arm aspirated once per colony, at the colony, and dispensed into slots 0..4 in order
    assert len(h.world.samples) == 5
    assert [round(d[1], 3) for d in h.world.dispenses] == [-0.05, -0.04, -0.03, -0.02, -0.01]
    assert sorted(p.slot for p in picks) == [0, 1, 2, 3, 4]
    run = j.run(rep.run_id)
    assert run.state == "done" and Path(run.image_path).exists()
    assert set(run.phase_times) >= {"hover", "capture", "segment", "plan"}
    names = {e.event for e in h.events}
    assert {"camera.capture.completed", "vision.segment.completed", "arm.move.started",
            "pick.colony.completed", "run.start.completed"} <= names  # fmt: skip


def test_without_hover_joints_it_finds_the_hover_pose_by_ik(harness) -> None:
    h = harness(hover_joints=None, hover_height_m=0.12)
    h.run()
    st = h.wait_state("DONE")
    assert st.counts.picked == 5
    hover = h.journal().run(st.run_id).hover_joints
    assert hover["elbow_pitch"] == pytest.approx(0.12)  # the toy camera sits at the joint point


def test_an_unreachable_colony_is_marked_and_the_run_goes_on(harness) -> None:
    h = harness(World(colonies=list(COLONIES), unreachable_near=(0.020, -0.002)))
    rep = h.run()
    st = h.wait_state("DONE")
    assert st.counts.picked == 4 and st.counts.failed == 1
    failed = [p for p in h.journal().picks(rep.run_id) if p.outcome == "failed"]
    assert failed[0].reason.startswith("unreachable")
    assert failed[0].slot is None  # its slot went to the next colony
    assert any(e.event == "pick.colony.failed" for e in h.events)


def test_undecodable_frames_are_captured_again(harness) -> None:
    h = harness(World(colonies=list(COLONIES), corrupt_frames=2))
    h.run()
    st = h.wait_state("DONE")
    assert st.counts.picked == 5
    fails = [e for e in h.events if e.event == "camera.capture.failed"]
    assert len(fails) == 2  # refused from its header, before decoding, saying why
    assert "image payload could not be decoded" in fails[0].details["error"]


def test_a_device_fault_marks_the_colony_and_waits_for_resume(harness) -> None:
    # moves: 1 hover, then 6 per colony; the 4th move is the first colony's descent... the 9th is
    # the second colony's approach.
    h = harness(World(colonies=list(COLONIES), fault_on_move=9))
    rep = h.run()
    st = h.wait_state("FAULT")
    assert st.reason == "device_fault: arm/move: servo 2 stalled"
    assert h.journal().run(rep.run_id).state == "fault"
    time.sleep(0.3)
    assert h.status().state == "FAULT"  # it waits for the operator
    h.control("resume")
    st = h.wait_state("DONE")
    assert st.counts.picked == 4 and st.counts.failed == 1
    failed = [p for p in h.journal().picks(rep.run_id) if p.outcome == "failed"]
    assert failed[0].reason.startswith("device_fault")


def test_a_sample_left_in_the_syringe_by_a_failed_pick_is_never_drawn_over(harness) -> None:
    """A fault after the first colony's aspirate (its retract, move 4) fails that pick with its
    sample still in the syringe: the next colony is not drawn on top of it; the run waits in FAULT
    until the operator has emptied the syringe, then picks the rest."""
    world = World(colonies=list(COLONIES), fault_on_move=4)
    h = harness(world)
    rep = h.run()

    def faults() -> list[str]:
        return [e.details["reason"] for e in list(h.events) if e.event == "run.fault.started"]

    assert wait_for(lambda: len(faults()) == 1, timeout=30)
    assert faults()[0].startswith("device_fault")
    assert world.held_ul > 0  # the failed pick's sample
    for n in (2, 3):  # resumed, and resumed again before the syringe was emptied
        h.control("resume")
        assert wait_for(lambda n=n: len(faults()) == n, timeout=30)
        assert "the syringe holds" in faults()[-1] and "empty it" in faults()[-1]
        assert world.syringe_calls == 1  # nothing drawn on top of the sample
    with world.lock:
        world.held_ul = 0.0  # the operator empties it
    h.control("resume")
    st = h.wait_state("DONE")
    assert st.counts.picked == 4 and st.counts.failed == 1
    assert world.syringe_calls == 5
    failed = [p for p in h.journal().picks(rep.run_id) if p.outcome == "failed"]
    assert failed[0].reason.startswith("device_fault")


def test_it_pauses_while_a_service_is_gone_and_resumes_when_it_is_back(harness) -> None:
    h = harness(World(colonies=list(COLONIES), move_s=0.1))
    h.run()
    deadline = time.monotonic() + 20
    while h.status().counts.picked < 1:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    h.station.stop("ik")
    # The queryable goes before the token's loss reaches us: a call may first get no reply.
    deadline = time.monotonic() + 10
    want = "waiting for ik (no liveliness token)"
    while not ((st := h.status()).state == "PAUSED" and st.reason == want):
        assert time.monotonic() < deadline, st
        time.sleep(0.05)
    assert st.missing_services == ["ik"]
    picked = st.counts.picked
    time.sleep(0.5)
    assert h.status().state == "PAUSED" and h.status().counts.picked <= picked + 1
    h.station.start("ik")
    st = h.wait_state("DONE")
    assert st.counts.picked == 5 and st.counts.failed == 0


def test_operator_pause_resume_and_abort(harness) -> None:
    h = harness(World(colonies=list(COLONIES), move_s=0.15))
    rep = h.run()
    h.wait_state("APPROACH", "SAMPLE", "RETRACT", "DISPENSE")
    h.control("pause")
    st = h.wait_state("PAUSED")
    assert st.reason == "paused by the operator"
    with pytest.raises(RemoteError) as exc:
        h.run()
    assert exc.value.code == "busy"
    h.control("resume")
    h.wait_state("APPROACH", "SAMPLE", "RETRACT", "DISPENSE")
    h.control("abort")
    h.wait_state("IDLE")
    j = h.journal()
    assert j.run(rep.run_id).state == "aborted"
    outcomes = [p.outcome for p in j.picks(rep.run_id)]
    assert "skipped" in outcomes and None not in outcomes


def test_an_operator_pause_mid_pick_waits_for_the_needle_to_come_up(harness) -> None:
    h = harness(World(colonies=list(COLONIES), move_s=0.15))
    rep = h.run()
    h.wait_state("APPROACH", "SAMPLE", "RETRACT", "DISPENSE")  # the needle going down or down
    h.control("pause")
    st = h.wait_state("PAUSED")
    assert st.reason == "paused by the operator"
    # the colony being sampled was finished (dispensed, needle up over its well) before pausing
    picks = h.journal().picks(rep.run_id)
    assert any(p.outcome == "picked" for p in picks)
    midway = [p for p in picks if p.outcome is None and p.phase != "pending"]
    assert midway == [], midway
    h.control("abort")
    h.wait_state("IDLE")


def test_a_restarted_orchestrator_resumes_without_picking_twice(harness) -> None:
    h = harness(World(colonies=list(COLONIES), move_s=0.05))
    rep = h.run()
    deadline = time.monotonic() + 20
    while h.status().counts.picked < 2:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    h.stop_orchestrator()  # mid-run: the run stays unfinished in the journal
    j = h.journal()
    assert j.unfinished_run("local").run_id == rep.run_id
    h.start_orchestrator()  # resumes at start-up
    st = h.wait_state("DONE")
    assert st.run_id == rep.run_id and st.counts.picked == 5
    hit = sorted(_nearest(s, COLONIES)[0] for s in h.world.samples)
    assert len(set(hit)) == 5  # every colony sampled...
    assert len(hit) <= 6  # ...and at most the interrupted one sampled again before its phase saved
    assert sorted(p.slot for p in h.journal().picks(rep.run_id)) == [0, 1, 2, 3, 4]


def test_a_crash_between_aspirate_and_its_journal_entry_does_not_sample_twice(harness) -> None:
    # the syringe has drawn colony 2 but the orchestrator dies before it hears so: the restarted
    # one must see in the syringe's volume that the sample was taken, not aspirate again
    world = World(colonies=list(COLONIES), move_s=0.02, hold_aspirate=2)
    h = harness(world)
    rep = h.run()
    assert world.held_reply.wait(timeout=20)
    h.stop_orchestrator()
    world.release.set()  # the old reply goes nowhere
    assert [p.phase for p in h.journal().picks(rep.run_id)].count("aspirating") == 1
    h.start_orchestrator()
    st = h.wait_state("DONE")
    assert st.run_id == rep.run_id and st.counts.picked == 5
    hit = [_nearest(s, COLONIES)[0] for s in world.samples]
    assert sorted(hit) == [0, 1, 2, 3, 4]  # every colony sampled exactly once
    assert len(world.dispenses) == 5
    assert sorted(p.slot for p in h.journal().picks(rep.run_id)) == [0, 1, 2, 3, 4]


def test_a_lost_aspirate_reply_is_not_answered_by_aspirating_again(harness) -> None:
    # the arm aspirates but its reply never comes: the call times out, and the syringe's volume
    # (not a retry of the command) says the sample was taken
    world = World(colonies=list(COLONIES), move_s=0.02, hold_aspirate=2)
    h = harness(world, move_timeout_s=1.0)
    rep = h.run()
    deadline = time.monotonic() + 30
    while not any(e.event == "arm.aspirate.recovered" for e in h.events):
        assert time.monotonic() < deadline, [e.event for e in h.events]
        time.sleep(0.05)
    world.release.set()  # the late reply meets a call that gave up on it
    st = h.wait_state("DONE")
    assert st.run_id == rep.run_id and st.counts.picked == 5
    assert world.syringe_calls == 5
    assert sorted(_nearest(s, COLONIES)[0] for s in world.samples) == [0, 1, 2, 3, 4]
    assert any(e.event == "arm.aspirate.recovered" for e in h.events)


def test_a_stroke_whose_reply_is_lost_with_the_arm_out_of_reach_is_judged_when_it_is_back(
    harness,
) -> None:
    # the arm aspirates, then drops out of reach (its token and arm/state gone, as when the
    # orchestrator's link is down) before the reply comes: whether the stroke happened cannot
    # be told until the arm is back, and then the syringe's volume says it did; sent again, the
    # colony would be drawn twice (tests/net: the orchestrator's link cut in its aspirate)
    world = World(colonies=list(COLONIES), move_s=0.02, hold_aspirate=2)
    h = harness(world, move_timeout_s=0.5)
    rep = h.run()
    assert world.held_reply.wait(timeout=20)
    h.station.stop("arm")
    want = "waiting for arm (no liveliness token)"
    deadline = time.monotonic() + 30
    while not ((st := h.status()).state == "PAUSED" and st.reason == want):
        assert time.monotonic() < deadline, st
        time.sleep(0.05)
    time.sleep(1.0)  # longer than the 0.5 s the plain check waits for a fresh arm/state
    assert world.syringe_calls == 2
    world.release.set()  # the reply goes nowhere
    h.station.start("arm")
    st = h.wait_state("DONE")
    assert st.run_id == rep.run_id and st.counts.picked == 5 and st.counts.failed == 0
    assert world.syringe_calls == 5  # no aspirate was sent twice
    assert sorted(_nearest(s, COLONIES)[0] for s in world.samples) == [0, 1, 2, 3, 4]
    assert any(e.event == "arm.aspirate.recovered" for e in h.events)


class _Waits:
    """The run's waits for `RunClient` alone: `need` records and runs `on_need` once."""

    def __init__(self, on_need: Any = None) -> None:
        self.needed: list[list[str]] = []
        self.on_need = on_need

    def need(self, services: Any) -> None:
        self.needed.append(list(services))
        if self.on_need is not None:
            self.on_need()
            self.on_need = None

    def paused(self, reason: str, until: Any) -> None:
        assert wait_for(until, timeout=5)

    def sleep(self, seconds: float) -> None:
        time.sleep(seconds)


def test_run_client_judges_a_stroke_once_the_arm_is_back_and_not_before(router, tmp_path) -> None:
    from colonypick.services.orchestrator.machine import RunClient

    cfg = OrchestratorConfig.model_validate(
        orchestrator_yaml(tmp_path, router.endpoint, move_timeout_s=0.3)
    )
    arm = open_session(router.client_config())
    orch = open_session(cfg.bus)
    tokens: list[Any] = []
    stop = threading.Event()

    def back() -> None:  # the arm comes back: its token, then arm/state saying 2 uL more
        pub = arm.declare_publisher(client.keys.arm_state)
        tokens.append(arm.liveliness().declare_token(client.keys.alive("arm")))

        _publish_states(pub, stop, held_ul=2.0)
        assert wait_for(lambda: not client.missing(["arm"]), timeout=5)

    waits = _Waits(on_need=back)
    client = RunClient(orch, cfg, waits, lambda *_a, **_k: None)  # type: ignore[arg-type]
    try:
        # out of reach: the plain check cannot tell; the run waits for the arm, then asks again
        assert client.stroke_done("aspirate", 0.0, 2.0) is True
        assert waits.needed == [["arm"]]
        # reachable but telling nothing (no fresh arm/state): it stays untold, with no wait
        stop.set()
        time.sleep(2.5)  # past arm/state's 2 s freshness
        assert client.stroke_done("aspirate", 0.0, 2.0) is None
        assert waits.needed == [["arm"]]
        # no volume stored before the stroke: nothing to judge by
        assert client.stroke_done("aspirate", None, 2.0) is None
    finally:
        stop.set()
        client.close()
        for t in tokens:
            t.undeclare()
        orch.close()
        arm.close()


def test_run_client_waits_for_the_volume_before_a_stroke_when_the_arm_is_back(
    router, tmp_path
) -> None:
    # right after the arm (or the link) came back its volume is not known until the next
    # arm/state: a stroke sent with no volume before it could not be judged if its reply were lost
    from colonypick.services.orchestrator.machine import RunClient

    cfg = OrchestratorConfig.model_validate(orchestrator_yaml(tmp_path, router.endpoint))
    arm = open_session(router.client_config())
    orch = open_session(cfg.bus)
    stop = threading.Event()
    tokens: list[Any] = []

    def back() -> None:  # the token first; arm/state only a moment later
        tokens.append(arm.liveliness().declare_token(client.keys.alive("arm")))
        pub = arm.declare_publisher(client.keys.arm_state)

        _publish_states(pub, stop, held_ul=1.5, after_s=0.5)
        assert wait_for(lambda: not client.missing(["arm"]), timeout=5)

    waits = _Waits(on_need=back)
    client = RunClient(orch, cfg, waits, lambda *_a, **_k: None)  # type: ignore[arg-type]
    try:
        assert client.held_ul() == pytest.approx(1.5)
        assert waits.needed == [["arm"]]
    finally:
        stop.set()
        client.close()
        for t in tokens:
            t.undeclare()
        orch.close()
        arm.close()


def test_the_syringe_volume_follows_the_newest_of_reply_and_arm_state(harness) -> None:
    # the volume before a stroke decides whether a lost stroke happened: after a run it is the
    # last reply's, and once some other client moves the syringe, arm/state's newer report
    world = World(colonies=list(COLONIES), move_s=0.02)
    h = harness(world)
    h.run(max_colonies=2)
    h.wait_state("DONE")
    with world.lock:
        after_run = world.held_ul
    assert h.orch.station.held_ul() == pytest.approx(after_run)
    with world.lock:
        world.held_ul = after_run + 123.0  # e.g. `colonypick query arm/syringe` by hand
    # the next arm/state reports carry it
    assert wait_for(lambda: h.orch.station.held_ul() == pytest.approx(after_run + 123.0), timeout=5)


def test_an_aspirate_that_never_reached_the_syringe_is_redone_after_a_crash(harness) -> None:
    # the journal says `aspirate` but the syringe holds what it held before: sample again
    world = World(colonies=list(COLONIES), move_s=0.02, hold_aspirate=2, lose_held_aspirate=True)
    h = harness(world)
    rep = h.run()
    assert world.held_reply.wait(timeout=20)
    h.stop_orchestrator()
    world.release.set()
    h.start_orchestrator()
    st = h.wait_state("DONE")
    assert st.run_id == rep.run_id and st.counts.picked == 5
    assert sorted(_nearest(s, COLONIES)[0] for s in world.samples) == [0, 1, 2, 3, 4]
    assert world.syringe_calls == 6  # the lost one, then its redo


def test_an_aspirate_that_cannot_be_judged_after_a_crash_faults_instead_of_guessing(
    harness,
) -> None:
    # the journal says `aspirating`, the arm is up but publishes no arm/state: taking it as done
    # could journal a colony sampled with no sample, redoing it could draw it twice; so FAULT,
    # and judge again once the operator resumes (the volume is known again by then)
    world = World(colonies=list(COLONIES), move_s=0.02, hold_aspirate=2)
    h = harness(world)
    rep = h.run()
    assert world.held_reply.wait(timeout=20)
    h.stop_orchestrator()
    world.state_muted = True
    world.release.set()
    h.start_orchestrator()
    st = h.wait_state("FAULT", timeout_s=40)
    assert "cannot tell whether its aspirate happened" in (st.reason or ""), st
    picks = {p.colony_id: p for p in h.journal().picks(rep.run_id)}
    assert [p.phase for p in picks.values()].count("aspirating") == 1
    assert world.syringe_calls == 2  # not sent again
    world.state_muted = False
    h.control("resume")
    # the resume's homing brings the real arm's plunger home: the open intent can no longer be
    # judged, so that colony is failed and never drawn again; here (the double's home leaves the
    # plunger) its sample is still in the syringe, and no colony is drawn on top of it
    assert wait_for(lambda: any("the syringe holds" in (e.details.get("reason") or "")
                                for e in list(h.events) if e.event == "run.fault.started"),
                    timeout=40)  # fmt: skip
    failed = [p for p in h.journal().picks(rep.run_id) if p.outcome == "failed"]
    assert len(failed) == 1 and "not sent again" in (failed[0].reason or "")
    with world.lock:
        world.held_ul = 0.0  # the operator empties it
    h.control("resume")
    st = h.wait_state("DONE", timeout_s=60)
    assert st.run_id == rep.run_id and st.counts.picked == 4 and st.counts.failed == 1
    assert world.syringe_calls == 5  # the unjudged one was not sent again
    assert sorted(_nearest(s, COLONIES)[0] for s in world.samples) == [0, 1, 2, 3, 4]


def test_bad_requests_get_typed_errors_and_the_service_keeps_serving(harness) -> None:
    h = harness()
    replies = list(h.session.get(h.station.keys.orchestrator_run, payload=b'{"max_colonies": 0}',
                                 timeout=5))  # fmt: skip
    assert replies[0].err is not None
    with pytest.raises(RemoteError) as exc:
        h.control("pause")
    assert exc.value.code == "not_ready"
    assert h.status().state == "IDLE"
    h.run(max_colonies=2)
    st = h.wait_state("DONE")
    assert st.counts.picked == 2


def test_the_report_shows_every_pick_with_its_error(harness) -> None:
    from colonypick.services.orchestrator.report import Outline, ScoredPick, write_report
    from colonypick.sim.scoring import Footprint, match_colony, score_pick

    h = harness()
    rep = h.run()
    h.wait_state("DONE")
    j = h.journal()
    fps = [Footprint(i, (x, y), 0.0, r) for i, (x, y, r) in enumerate(COLONIES)]
    scores = []
    for p in j.picks(rep.run_id):
        fp = match_colony(p.target, fps)
        s = score_pick(p.reached_point, fp)
        scores.append(ScoredPick(p.colony_id, fp.colony_id, s.error_m, s.inside))
    outlines = [
        Outline(
            i, np.array([[x + r * np.cos(t), y + r * np.sin(t)] for t in np.linspace(0, 6.2, 32)])
        )
        for i, (x, y, r) in enumerate(COLONIES)
    ]
    path = write_report(j, rep.run_id, h.cfg.runs_dir, scores, outlines, {"inside_rate": 1.0})
    text = path.read_text()
    folder = path.parent
    for name in ("overlay.png", "points.png", "run.json", "picks.csv", "capture.png"):
        assert (folder / name).stat().st_size > 0, name
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and "| picked |" in ln]
    assert len(rows) == 5
    assert all("| yes |" in r for r in rows)
    assert "| approach |" in text and "| capture |" in text


def test_colonypick_run_waits_with_a_progress_bar_and_prints_the_status(harness, router) -> None:
    import json
    import subprocess

    from colonypick.stack.supervisor import colonypick_argv

    h = harness()
    proc = subprocess.run(
        colonypick_argv("run", "--json", "--connect", router.endpoint, "--timeout", "60"),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    final = json.loads(proc.stdout.strip().splitlines()[-1])
    assert final["state"] == "DONE" and final["counts"]["picked"] == 5
    assert "picking" in proc.stderr  # the tqdm bar
    assert h.journal().counts(final["run_id"])["picked"] == 5
    # a second run on the same stack starts a fresh run (the first one is finished)
    proc2 = subprocess.run(
        colonypick_argv("run", "--no-wait", "--json", "--connect", router.endpoint),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc2.returncode == 0, proc2.stderr
    second = json.loads(proc2.stdout.strip().splitlines()[-1])
    assert second["run_id"] != final["run_id"] and not second["resumed"]


def test_an_empty_plate_ends_with_nothing_found(harness) -> None:
    h = harness(World(colonies=[]))
    rep = h.run()
    st = h.wait_state("DONE")
    assert st.reason == "nothing found: all samples collected"
    assert st.counts.found == 0 and st.counts.picked == 0
    assert h.journal().run(rep.run_id).state == "done"
    assert h.world.samples == []


def test_unpickable_colonies_are_recorded_with_their_reason_and_never_visited(harness) -> None:
    tiny = (0.0, 0.025, 0.0001)  # ~1 px across: vision says "area"
    h = harness(World(colonies=[*COLONIES[:3], tiny]))
    rep = h.run()
    st = h.wait_state("DONE")
    assert st.counts.found == 4 and st.counts.pickable == 3 and st.counts.picked == 3
    j = h.journal()
    dets = j.detections(rep.run_id)
    refused = [d for d in dets if not d.pickable]
    assert len(refused) == 1 and refused[0].reason == "area"
    assert refused[0].colony_id not in {p.colony_id for p in j.picks(rep.run_id)}
    assert all(np.hypot(s[0] - tiny[0], s[1] - tiny[1]) > 0.005 for s in h.world.samples)


def test_demo_figures_score_the_run_against_the_scene(harness) -> None:
    from colonypick.sim.scene import ColonyModel, PlateModel, Scene
    from colonypick.stack.demo import figures_of, score_run

    h = harness(World(colonies=list(COLONIES), unreachable_near=(0.020, -0.002)))
    rep = h.run()
    h.wait_state("DONE")
    scene = Scene(
        plate=PlateModel(center_m=(0.0, 0.0), agar_z_m=0.0),
        colonies=[ColonyModel(id=i + 1, x_m=x, y_m=y, radius_m=r)
                  for i, (x, y, r) in enumerate(COLONIES)],
    )  # fmt: skip
    j = h.journal()
    scores = score_run(j, rep.run_id, scene)
    assert len(scores) == 4  # the unreachable one never reached its sample
    assert {s.scene_colony for s in scores} == {1, 2, 3, 4}
    figs = figures_of(j, rep.run_id, scene, scores, 12.5, "r.md")
    assert set(figs) == {
        "colonies_in_scene", "pickable", "picked", "failed", "inside_rate", "touching_in_scene",
        "touching_picked", "pick_error_mm_mean", "pick_error_mm_max", "compute_ms_per_pick_median",
        "cycle_s_per_colony_median", "wall_s", "report",
    }  # fmt: skip
    assert figs["colonies_in_scene"] == 5 and figs["pickable"] == 5
    assert figs["picked"] == 4 and figs["failed"] == 1
    assert figs["inside_rate"] == 1.0 and figs["pick_error_mm_max"] == 0.0
    assert figs["touching_in_scene"] == 0 and figs["touching_picked"] == 0
    assert 0 < figs["compute_ms_per_pick_median"] < 1000
    assert 0 < figs["cycle_s_per_colony_median"] < 5
    # a scene shifted by 4 mm makes every pick miss by a few mm
    moved = scene.model_copy(
        update={"colonies": [c.model_copy(update={"x_m": c.x_m + 0.004}) for c in scene.colonies]}
    )
    miss = figures_of(j, rep.run_id, moved, score_run(j, rep.run_id, moved), 1.0, "r.md")
    assert miss["inside_rate"] == 0.0 and miss["pick_error_mm_mean"] > 2.0
    # a colony the scene says touches colony 1, which was picked: a pick of a touching colony
    x1, y1, r1 = COLONIES[0]
    pair = scene.model_copy(update={"colonies": [*scene.colonies, ColonyModel(
        id=6, x_m=x1 + r1 + 0.0007, y_m=y1, radius_m=0.0008)]})
    both = figures_of(j, rep.run_id, pair, score_run(j, rep.run_id, pair), 1.0, "r.md")
    assert both["touching_in_scene"] == 2 and both["touching_picked"] == 1


def test_a_device_fault_while_hovering_waits_then_the_run_starts_over(harness) -> None:
    h = harness(World(colonies=list(COLONIES), fault_on_move=1))
    rep = h.run()
    st = h.wait_state("FAULT")
    assert st.reason == "device_fault: arm/move: servo 2 stalled"
    assert not h.journal().is_planned(rep.run_id)
    h.control("resume")
    st = h.wait_state("DONE")
    assert st.counts.picked == 5 and st.counts.failed == 0


def _run_and_resume_at_once(orch: Orchestrator) -> dict[str, Any]:
    """orchestrator/run and a resume released together; what each answered."""
    barrier = threading.Barrier(2)
    answers: dict[str, Any] = {}

    def run() -> None:
        barrier.wait()
        try:
            answers["run"] = orch.start_run(RunRequest())
        except ServiceError as exc:  # the resume came first: a run is in progress
            answers["run"] = exc.code

    def resume() -> None:
        barrier.wait()
        answers["resume"] = orch.control(ControlRequest(action="resume")).state

    both = [threading.Thread(target=run), threading.Thread(target=resume)]
    for t in both:
        t.start()
    for t in both:
        t.join(10)
    return answers


def test_a_run_and_a_resume_at_once_start_one_run_thread(router, tmp_path) -> None:
    # orchestrator/run and orchestrator/control are served on threads of their own: a run and a
    # resume that arrive together must not both start the journal's unfinished run
    cfg = OrchestratorConfig.model_validate(orchestrator_yaml(tmp_path, router.endpoint))
    session = open_session(cfg.bus)
    journal = Journal(cfg.journal_file())
    events: list[Event] = []
    orch = Orchestrator(session, cfg, journal, events.append)
    try:
        for n in range(10):
            run_id = f"race-{n}"
            journal.create_run(run_id, "local", RunRequest().model_dump(mode="json"))
            answers = _run_and_resume_at_once(orch)
            assert set(answers) == {"run", "resume"}
            # no service is up: the one run thread waits for them and stays alive
            threads = [t for t in threading.enumerate() if t.name == f"run:{run_id}"]
            assert len(threads) == 1, f"round {n}: {len(threads)} run threads"
            # the run thread emits its start on its own: wait for it, then count (under load a
            # count taken at once could see none yet)
            def started(rid: str = run_id) -> list[Event]:
                return [e for e in events if e.event == "run.start.started" and e.run_id == rid]

            assert wait_for(lambda: started(), timeout=10), f"round {n}: never started"
            assert len(started()) == 1, f"round {n}: started {len(started())} times"
            ran = answers["run"]
            assert ran == "busy" or (ran.run_id == run_id and ran.resumed), ran
            with pytest.raises(RuntimeError, match="in progress"):
                orch.machine.launch(run_id)  # the machine itself never starts a second
            orch.control(ControlRequest(action="abort"))
            assert orch.wait(timeout_s=10)
            assert journal.run(run_id).state == "aborted"
    finally:
        orch.close()
        journal.close()
        session.close()


def test_a_sample_lost_before_its_dispense_fails_the_colony_and_keeps_its_well(harness) -> None:
    # moves: hover, above, down, (aspirate), back up: the syringe empties during that retract,
    # as when the arm's firmware reboots with a sample in it; slow moves let arm/state tell it
    h = harness(World(colonies=[COLONIES[0]], move_s=0.4, spill_on_move=4))
    rep = h.run()
    st = h.wait_state("DONE")
    assert st.counts.picked == 0 and st.counts.failed == 1
    j = h.journal()
    (p,) = j.picks(rep.run_id)
    assert p.outcome == "failed" and "sample_lost" in (p.reason or "")
    assert h.world.dispenses == []  # nothing pushed into the well
    assert [w.colony_id for w in j.used_wells("default")] == [p.colony_id]  # the well stays used
