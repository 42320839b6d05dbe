"""The state machine's paths that matter, once more against the real services.

tests/orchestrator/test_runner.py drives the orchestrator against doubles (an exact IK, an arm
without limits, the agar at z = 0) so that a fault can be staged at an exact step. Here the same
paths run against the real ones (`realstack.py`): the rendered camera (the one stand-in, for the
USB camera), vision's U-Net, the IK model with its checked refinement, and the arm service on the
real firmware in simavr, one stack for the module. Where the arm went is read from what the
firmware reported (the joints it reached, the syringe volume on every arm/state) and checked
against the scene, the ground truth:

- a full run, its orchestrator closed mid-pick (the first sample in the syringe) and started
  again, resumes and picks every colony the arm can reach, inside it, at the agar's real height
  (the scene's agar is 10 mm above the table: a pick point back-projected onto z = 0 lands
  0.8-1.8 mm off), draws each once and dispenses each once into its own well; the colony past the
  arm's reach is failed as `unreachable`, never visited, and its well goes to the next colony;
- an operator's pause waits for the needle to come up and holds; resume goes on; abort ends it;
- an `arm/stop` while the needle goes down into a colony: no sample is drawn where the arm stopped.
"""

from __future__ import annotations

import numpy as np
import pytest

from colonypick.schemas.arm import HomeRequest, JointsReply, StopRequest
from colonypick.services.common.bus import call
from tests.conftest import wait_for
from tests.orchestrator.realstack import FAR_ID, REACHABLE_IDS, Orch, RealStack, real_stack
from tests.orchestrator.test_exactly_once import _strokes

__all__ = ["real_stack"]  # the module's fixture

ASPIRATE_UL = 2.0  # the orchestrator's default stroke


@pytest.fixture
def orch(real_stack: RealStack, tmp_path):
    """An orchestrator with its own journal on the module's stack, the syringe empty (the arm
    homed if a test before left a sample in it) before it starts."""
    assert real_stack.session is not None
    assert wait_for(lambda: real_stack.states(), timeout=30)
    if real_stack.states()[-1].held_ul > 0.05:
        call(real_stack.session, real_stack.keys.arm_home, HomeRequest(timeout_s=30),
             JointsReply, 40)  # fmt: skip
    o = Orch(real_stack, real_stack.orchestrator_config(tmp_path / "journal.sqlite"))
    try:
        yield o
    finally:
        o.close()


def _volumes(stack: RealStack, since: int) -> list[int]:
    """The strokes the firmware made since arm/state number `since`: +1 a draw, -1 a dispense."""
    return [round(d / ASPIRATE_UL) for d, _q in _strokes(stack.states()[since:])]


def _check_picks_inside(stack: RealStack, picks) -> list[int]:
    """Each pick inside a colony of the scene, at its sample depth; the scene colonies hit."""
    agar = stack.scene.plate.agar_z_m
    hit = []
    for p in picks:
        truth = stack.scene.colony_at(p.reached_point[0], p.reached_point[1])
        assert truth is not None, (p.colony_id, p.reached_point)
        # the pick point back-projected onto the agar's real height: the plan's target is on the
        # agar and within a third of the colony's radius of its centre (onto z = 0 it would be
        # 0.8-1.8 mm off, more than the radius)
        assert p.target[2] == pytest.approx(agar, abs=1e-6)
        off = float(np.hypot(p.target[0] - truth.x_m, p.target[1] - truth.y_m))
        assert off < truth.radius_m / 3, (p.colony_id, off, truth.radius_m)
        # and where the firmware's joints put the tip: just under the agar, over the target
        assert p.reached_point[2] == pytest.approx(agar - 0.0005, abs=2e-4)
        assert np.hypot(p.reached_point[0] - p.target[0], p.reached_point[1] - p.target[1]) < 2e-4
        hit.append(truth.id)
    return hit


def test_a_full_run_closed_mid_pick_resumes_and_picks_every_reachable_colony_once(
    real_stack: RealStack, orch: Orch
) -> None:
    since = len(real_stack.states())
    rep = orch.run()
    orch.wait_event("pick.sample.completed")
    orch.stop()  # mid-pick: the first sample in the syringe, its well not yet reached
    j = orch.journal()
    assert j.unfinished_run("local").run_id == rep.run_id
    assert [p.phase for p in j.picks(rep.run_id)].count("sampled") == 1
    orch.start()  # resumes at start-up
    st = orch.wait_state("DONE")
    assert st.run_id == rep.run_id
    assert st.reason == "nothing found: all samples collected"
    assert st.counts.found == 4 and st.counts.pickable == 4
    assert st.counts.picked == 3 and st.counts.failed == 1
    j = orch.journal()
    picks = j.picks(rep.run_id)
    done = [p for p in picks if p.outcome == "picked"]
    hit = _check_picks_inside(real_stack, done)
    assert sorted(hit) == sorted(REACHABLE_IDS)  # each reachable colony exactly once
    (far,) = [p for p in picks if p.outcome == "failed"]
    assert (far.reason or "").startswith("unreachable"), far.reason
    truth = real_stack.scene.colony_at(far.target[0], far.target[1])
    assert truth is not None and truth.id == FAR_ID
    assert far.slot is None and far.well is None and far.reached_point is None
    # the wells: one each, the first three of the destination, none claimed twice
    wells = [p.well for p in done]
    assert len(set(wells)) == 3 and sorted(p.slot for p in done) == [0, 1, 2]
    dest = real_stack.station_cfg["orchestrator"]["default_destination"]
    assert sorted(w.well for w in j.used_wells(dest)) == sorted(wells)
    # the firmware's syringe: one draw then one dispense per colony, never two samples at once
    assert wait_for(lambda: _volumes(real_stack, since) == [1, -1] * 3, timeout=10), _volumes(
        real_stack, since
    )
    names = [e.event for e in orch.events]
    assert names.count("arm.aspirate.started") == 3 and names.count("arm.dispense.started") == 3


def test_a_pause_waits_for_the_needle_to_come_up_resume_goes_on_and_abort_ends(
    real_stack: RealStack, orch: Orch
) -> None:
    since = len(real_stack.states())
    rep = orch.run()
    first = orch.wait_event("arm.aspirate.started")  # the needle in a colony
    orch.control("pause")
    st = orch.wait_state("PAUSED")
    assert st.reason == "paused by the operator"
    # the colony under way was finished first: dispensed, the needle up over its well
    picks = orch.journal().picks(rep.run_id)
    assert [p.outcome for p in picks].count("picked") == 1
    assert [p for p in picks if p.outcome is None and p.phase != "pending"] == []
    # the firmware's stroke reaches this test on arm/state, which may trail the run's PAUSED
    assert wait_for(lambda: _volumes(real_stack, since) == [1, -1], timeout=10), _volumes(
        real_stack, since
    )
    held = len(real_stack.states())
    assert orch.wait_state("PAUSED").counts.picked == 1  # it holds
    assert not any(s.moving for s in real_stack.states()[held:])
    orch.control("resume")
    orch.wait_event("pick.colony.started", after=first + 1)  # on to the next colony
    orch.control("abort")
    orch.wait_state("IDLE")
    j = orch.journal()
    assert j.run(rep.run_id).state == "aborted"
    outcomes = [p.outcome for p in j.picks(rep.run_id)]
    assert outcomes.count("picked") == 1 and None not in outcomes and "skipped" in outcomes


def test_an_arm_stop_while_the_needle_goes_down_draws_no_sample_where_it_stopped(
    real_stack: RealStack, orch: Orch
) -> None:
    assert real_stack.session is not None
    rep = orch.run(max_colonies=1)  # the plan's first colony (a reachable one on this scene)
    start = orch.wait_event("pick.colony.started")
    above = orch.wait_event("arm.move.started", after=start + 1)
    down = orch.wait_event("arm.move.started", after=above + 1)  # the needle into the colony
    sent = orch.events[down].details["joints"]
    # the firmware's report of that move under way, then the operator's stop
    n = len(real_stack.states())

    def descending() -> bool:
        return any(s.moving and s.targets.get("shoulder_pitch") == pytest.approx(
            sent["shoulder_pitch"], abs=0.02) for s in real_stack.states()[n:])  # fmt: skip

    assert wait_for(descending, timeout=60), "the descent was never reported"
    stopped = call(real_stack.session, real_stack.keys.arm_stop, StopRequest(), JointsReply, 10)
    if max(abs(stopped.joints[k] - v) for k, v in sent.items()) < 0.005:
        pytest.skip("the stop reached the firmware after the descent had ended")
    st = orch.wait_state("DONE", "FAULT", "PAUSED", timeout_s=120)
    # the move that stopped short is a FAULT for the person, not a pick
    assert st.state == "FAULT" and "stopped short" in (st.reason or ""), st
    # no sample drawn where the arm stopped: a colony journalled as sampled (or picked) was
    # sampled just under the agar, inside its colony
    sampled = [p for p in orch.journal().picks(rep.run_id) if p.reached_point is not None]
    agar = real_stack.scene.plate.agar_z_m
    for p in sampled:
        assert p.reached_point[2] == pytest.approx(agar - 0.0005, abs=2e-4), (p, st)
    _check_picks_inside(real_stack, sampled)
