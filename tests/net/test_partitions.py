"""Faults of the network: the station spread over network namespaces as on two machines.

The router in one namespace, the vision worker in a second, camera, ik and arm (the sim backends:
the firmware in simavr, the rendered camera) in a third and the orchestrator in a fourth, each
linked to the router's by its own veth pair on a private /30 (`tests/net/netns.py`). Then:

- the link to vision is cut (`ip link set down`) before the run's SEGMENT step, or during it
  (the frame slowed to 2 Mbit/s by tbf, so that the cut lands while it travels): the run pauses
  "waiting for vision", resumes when the link is back, and every colony is picked once;
- the orchestrator's own link to the router is cut while it picks, in the very callback of the
  event that announces its command (the second colony's move into the agar, its aspirate, its
  dispense), so the command's reply is lost: it pauses "waiting for arm", goes on when the link
  is back, and no colony is lost, sampled twice or given a second well, the syringe never drawn
  twice;
- the link to vision is slowed (netem delay where the kernel has sch_netem, tbf rate where it has
  sch_tbf; each skips, saying why, without): the segment step takes at least what the link
  imposes, and nothing is lost.

Every check is on the journal (the orchestrator's SQLite file), the status and events seen from the
router's namespace, the orchestrator's log and arm/state, never on a time. They need root and a
kernel that allows network namespaces; they skip, saying why, elsewhere.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from colonypick.services.orchestrator.journal import Journal
from tests.net.netns import netns_refusal, qdisc_refusal
from tests.net.stack import NetStack, is_event, is_status

REPO = Path(__file__).resolve().parents[2]
IK_MODEL = REPO / "services" / "ik" / "models" / "reference_arm" / "model.pt"
VISION_WEIGHTS = REPO / "services" / "vision" / "weights" / "default.pt"

_REFUSAL = netns_refusal()
pytestmark = [
    pytest.mark.skipif(_REFUSAL is not None, reason=_REFUSAL or ""),
    pytest.mark.skipif(
        not (IK_MODEL.exists() and VISION_WEIGHTS.exists()),
        reason="the shipped IK model and U-Net weights are not in this checkout",
    ),
    pytest.mark.timeout(240),
]

COLONIES = 3
# short call timeouts: a lost reply is noticed in seconds (a sim move takes under one)
ORCHESTRATOR = {"move_timeout_s": 10.0, "call_timeout_s": 4.0, "segment_timeout_s": 20.0}


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[NetStack]:
    """The station over its namespaces, up; everything removed afterwards, pass or fail."""
    st = NetStack(tmp_path, COLONIES, ORCHESTRATOR)
    try:
        st.start()
        yield st
    finally:
        st.close()
        print(st.topo.logs())  # shown with a failure


def start_run(st: NetStack) -> tuple[str, int]:
    """Start a run through the observer; its id and the observer's mark before it."""
    assert st.observer is not None
    mark = st.observer.mark()
    st.observer.send('run {"plate": "netns"}')
    _, rep = st.observer.wait(lambda ln: ln.get("kind") in ("reply", "error"), 30, mark)
    assert rep["kind"] == "reply", rep
    return rep["reply"]["run_id"], mark


def wait_end(st: NetStack, run_id: str, since: int, timeout_s: float = 180) -> dict[str, Any]:
    """The run's final status (DONE or FAULT, as the observer saw it)."""
    assert st.observer is not None
    _, line = st.observer.wait(
        is_status(lambda s: s["run_id"] == run_id and s["state"] in ("DONE", "FAULT")),
        timeout_s, since,
    )  # fmt: skip
    return line["status"]


def assert_every_colony_once(st: NetStack, run_id: str, status: dict[str, Any]) -> None:
    """The journal: every scene colony picked exactly once, each into its own well, none failed.

    And the syringe was never drawn twice: it held nothing before each aspirate (a second
    aspirate of one colony would leave its volume in the syringe for the next).
    """
    assert status["state"] == "DONE", status
    j = Journal(st.journal_path)
    try:
        counts = j.counts(run_id)
        picks = j.picks(run_id)
        wells = j.used_wells(st.cfg["orchestrator"]["default_destination"])
        run = j.run(run_id)
    finally:
        j.close()
    assert run.state == "done", run
    assert counts["planned"] == counts["pickable"] == COLONIES, counts
    assert counts["picked"] == COLONIES and counts["failed"] == 0, counts
    assert [p.outcome for p in picks] == ["picked"] * COLONIES, [(p.colony_id, p.reason)
                                                                 for p in picks]  # fmt: skip
    assert len({p.colony_id for p in picks}) == COLONIES
    assert len({p.slot for p in picks}) == COLONIES and len(wells) == COLONIES
    assert sorted(w.colony_id for w in wells) == sorted(p.colony_id for p in picks)
    assert all(p.attempts == 1 for p in picks), [(p.colony_id, p.attempts) for p in picks]
    # the ground truth: each reached point lies inside its own colony of the scene
    hit = [st.scene.colony_at(*p.reached_point[:2]) for p in picks if p.reached_point]
    assert len(hit) == COLONIES and all(c is not None for c in hit), hit
    assert {c.id for c in hit if c} == {c.id for c in st.scene.colonies}
    held = [p.held_before_ul for p in picks]
    assert all(h is not None and abs(h) < 0.5 for h in held), held
    assert status["counts"]["picked"] == COLONIES
    # and after the last colony the syringe is empty again (arm/state, seen by the observer)
    assert st.observer is not None
    mark = st.observer.mark()
    st.observer.send("arm")
    _, rep = st.observer.wait(lambda ln: ln.get("op") == "arm", 10, mark)
    assert rep["kind"] == "reply" and rep["reply"] is not None, rep
    assert abs(rep["reply"]["held_ul"]) < 0.5, rep["reply"]


TBF = ("tbf", ("rate", "2mbit", "burst", "32kbit", "latency", "400ms"))  # 2 Mbit/s (sch_tbf)
NETEM = ("netem", ("delay", "300ms"))  # every packet 300 ms late (sch_netem)


def _needs_qdisc(kind: str, args: tuple[str, ...]) -> Any:
    """A skip mark for a kernel without qdisc `kind` (asked only where namespaces work)."""
    why = None if _REFUSAL is not None else qdisc_refusal(kind, *args)
    return pytest.mark.skipif(why is not None, reason=why or "")


@pytest.mark.parametrize(
    "when",
    [
        "before-segment",
        # the frame crawls to vision at 2 Mbit/s, so the cut lands while it is on its way
        pytest.param("during-segment", marks=_needs_qdisc(*TBF)),
    ],
)
def test_vision_cut_off_at_segment_pauses_and_resumes(stack: NetStack, when: str) -> None:
    ob = stack.observer
    assert ob is not None
    if when == "during-segment":
        stack.topo.qdisc("v", TBF[0], *TBF[1])
    at = stack.log_size("orchestrator")
    run_id, mark = start_run(stack)
    if when == "before-segment":
        # cut while the arm takes the camera over the plate: the segment request goes out on a
        # dead link
        i, _ = ob.wait(is_event("run.hover.started"), 60, mark)
    else:
        i, _ = ob.wait(is_event("vision.segment.started"), 60, mark)
    stack.topo.cut("v")
    # PAUSED, saying why, as `colonypick status` shows it. (Its event may be lost: the router,
    # closing the dead link with a frame stuck in its send buffer, can stall for the lease and
    # drop the orchestrator's session for a moment too; the orchestrator's log keeps it.)
    i, line = ob.wait(
        is_status(lambda s: s["run_id"] == run_id and s["state"] == "PAUSED"
                  and (s["reason"] or "").startswith("waiting for vision")),
        60, i,
    )  # fmt: skip
    assert "vision" in line["status"]["missing_services"]
    stack.wait_log("orchestrator", ["run.pause.completed {'reason': 'waiting for vision"], 10, at)
    # nothing was segmented, planned or picked without vision
    j = Journal(stack.journal_path)
    try:
        counts = j.counts(run_id)
    finally:
        j.close()
    assert counts["found"] == counts["planned"] == counts["picked"] == 0, counts
    stack.topo.mend("v")
    status = wait_end(stack, run_id, i)
    stack.wait_log("orchestrator", ["run.resume.completed"], 10, at)
    assert_every_colony_once(stack, run_id, status)


@pytest.mark.parametrize("during", ["arm.move.started", "arm.aspirate.started",
                                    "arm.dispense.started"])  # fmt: skip
def test_orchestrator_cut_off_while_picking_loses_and_doubles_nothing(
    stack: NetStack, during: str
) -> None:
    ob = stack.observer
    assert ob is not None
    # the second colony's command (its move down into the agar, its aspirate, its dispense) is in
    # flight when the cable is pulled: its reply is lost. The observer pulls it (the router's
    # end) in the event's own callback, the moment it hears of the command
    skip = {"arm.move.started": 8, "arm.aspirate.started": 1, "arm.dispense.started": 1}[during]
    dev = stack.topo.links["o"].router_dev
    m = ob.mark()
    ob.send(f"cut_on {during} {skip} {dev}")
    ob.wait(lambda ln: ln.get("kind") == "reply" and ln["op"] == "cut_on", 10, m)
    at = stack.log_size("orchestrator")
    run_id, mark = start_run(stack)
    i, cut = ob.wait(lambda ln: ln.get("kind") == "cut", 90, mark)
    assert cut["rc"] == 0, cut
    stack.topo.cut("o")  # its other end too, as a pulled cable
    # the router loses the orchestrator: its status goes unanswered
    i, _ = ob.wait(lambda ln: ln.get("kind") == "status" and ln["status"] is None, 60, i)
    # keep it cut until the orchestrator has lost the arm and has given up on the reply: a
    # move is sent again once the arm is back; a stroke is judged then (its log says which)
    stack.wait_log("orchestrator", ["service arm lost"], 60, at)
    stack.wait_log("orchestrator", ["arm.call.failed", "is judged once it is back"], 60, at)
    stack.topo.mend("o")
    status = wait_end(stack, run_id, i)
    # cut off, it paused for the arm (its events went nowhere; its log has them)
    stack.wait_log("orchestrator", ["run.pause.completed {'reason': 'waiting for arm"], 5, at)
    assert_every_colony_once(stack, run_id, status)


SLOW = {"netem-delay": (*NETEM, True), "tbf-rate": (*TBF, False)}


@pytest.mark.parametrize(
    "shape",
    [
        # vision answers slowly: every packet to it and from it 300 ms late
        pytest.param("netem-delay", marks=_needs_qdisc(*NETEM)),
        # the frame crawls to vision at 2 Mbit/s, for kernels without sch_netem
        pytest.param("tbf-rate", marks=_needs_qdisc(*TBF)),
    ],
)
def test_a_slow_link_to_vision_slows_the_run_and_loses_nothing(stack: NetStack, shape: str) -> None:
    kind, args, both = SLOW[shape]
    ob = stack.observer
    assert ob is not None
    stack.topo.qdisc("v", kind, *args, both_ends=both)
    run_id, mark = start_run(stack)
    status = wait_end(stack, run_id, mark)
    assert_every_colony_once(stack, run_id, status)
    # the shaping did slow the segment step: a bound the link itself sets, not a timing
    j = Journal(stack.journal_path)
    try:
        run = j.run(run_id)
    finally:
        j.close()
    assert run.image_path is not None
    if kind == "netem":
        least = 2 * 0.300  # the request out and the reply back, each 300 ms late
    else:
        least = 0.9 * Path(run.image_path).stat().st_size * 8 / 2e6  # the frame at 2 Mbit/s
    assert run.phase_times["segment"] >= least, (run.phase_times, least)
    assert not any(e["event"] == "vision.segment.failed" for e in ob.events(mark))
