"""Exactly-once sampling and dispensing: the orchestrator SIGKILLed at every phase of a pick.

The real stack in simulation (the router, the rendered camera, vision's U-Net, the IK model and
the arm with the real firmware in simavr, so the syringe volume is the firmware's) runs under a
supervisor; only the orchestrator dies. A test-only hook (`COLONYPICK_TEST_KILL_FILE`, see
`machine.test_kill_point`) makes it SIGKILL itself at named points of a pick, one after another:
the restarted orchestrator resumes the run from the journal and goes on to the next point. The
points are before and after each journal write and each command of the pick (the aspirate and
dispense intents, the strokes, their outcomes, the needle lifted, the pick closed). Twice more
the test itself SIGKILLs the orchestrator while a stroke is on the wire: the moment the firmware
reports the plunger moving for that stroke (on arm/state), whatever the machine's load; the
journal then holds the stroke's intent and not its outcome, which the test checks. Then, from the
journal and from every arm/state the firmware published: each colony was drawn once and
dispensed once, into a well no other colony got, no well was claimed twice, and the syringe is
empty at the end.
"""

from __future__ import annotations

import io
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from colonypick.schemas.arm import ArmState
from colonypick.schemas.common import Empty
from colonypick.schemas.keys import Keys
from colonypick.schemas.orchestrator import Event, RunReply, RunRequest, StatusReply
from colonypick.services.common.bus import BusConfig, CallError, call, decode_sample, open_session
from colonypick.services.orchestrator.journal import Journal
from colonypick.services.orchestrator.machine import TEST_KILL_ENV
from colonypick.stack.demo import station_config
from colonypick.stack.supervisor import Supervisor, free_port, stack_specs
from tests.orchestrator.test_stack import IK_MODEL, VISION_WEIGHTS, small_scene

pytestmark = pytest.mark.skipif(
    not (IK_MODEL.exists() and VISION_WEIGHTS.exists()),
    reason="the shipped IK model and U-Net weights are not in this checkout",
)

# In the order a pick reaches them; each is armed once the one before it has fired, and fires
# the next time a (restarted) orchestrator reaches it. The comments say where each one lands.
KILL_POINTS = [
    # colony 1: every point a chain of resumes reaches, one kill each
    "approach.journalled",  # phase approach, the arm not moved
    "aspirate.before_intent",  # the needle in the colony, no intent yet: redone
    "aspirate.intent",  # the intent stored, the stroke not sent: the volume says so, sent again
    "aspirate.sent",  # drawn, `sampled` not stored: the volume says so, not drawn again
    "dispense.before_intent",  # over the well, no dispense intent yet
    "dispense.intent",  # the intent stored, the stroke not sent: dispensed now
    "dispense.sent",  # dispensed, `dispensed` not stored: not dispensed again
    "lifted",  # the needle up, the pick not closed
    "done",  # closed, the next colony not begun
    # colony 2: right after each outcome is stored
    "sampled",
    "dispensed",
]
# colony 3: while each stroke is on the wire (the firmware finishes it), killed by the test
ON_THE_WIRE = ["aspirate", "dispense"]
N_COLONIES = 3
# Strokes long enough (300 uL: about 0.5 s of plunger travel; the default 2 uL take 43 ms) that
# the firmware's reports show each under way well before its reply can reach the orchestrator.
STROKE_UL = 300.0


class Striker:
    """SIGKILLs the orchestrator while the stroke it is armed for is on the wire.

    Armed with an action, it waits for the orchestrator's `arm.<action>.started` (sent just before
    the command), then for the first arm/state whose plunger moves that way (the firmware runs the
    stroke), and kills at once, from the subscriber's thread, recording the journal's phases of
    the run at that instant.
    """

    def __init__(self, sup: Supervisor, journal_path: str) -> None:
        self.sup, self.journal_path = sup, journal_path
        self.lock = threading.Lock()
        self.want: str | None = None
        self.started = False
        self.run_id: str | None = None
        self.fired: list[tuple[str, int, list[str]]] = []  # (action, pid, phases at the kill)

    def arm(self, action: str) -> None:
        with self.lock:
            self.want, self.started = action, False

    def on_event(self, ev: Event) -> None:
        with self.lock:
            if self.want is not None and ev.event == f"arm.{self.want}.started":
                self.started = True

    def on_state(self, st: ArmState) -> None:
        with self.lock:
            if self.want is None or not self.started or not st.moving:
                return
            travel = st.targets.get("syringe_plunger", 0.0) - st.joints.get("syringe_plunger", 0.0)
            if (travel if self.want == "aspirate" else -travel) <= 1e-6:
                return
            pid = self.sup.kill("orchestrator")
            assert self.run_id is not None
            j = Journal(self.journal_path)
            try:
                phases = [p.phase for p in j.picks(self.run_id)]
            finally:
                j.close()
            self.fired.append((self.want, pid, phases))
            self.want = None


class Log(io.StringIO):
    """The supervisor's output, written from its threads."""

    def __init__(self) -> None:
        super().__init__()
        self.lock = threading.Lock()

    def write(self, s: str) -> int:
        with self.lock:
            return super().write(s)


def _status(session, keys) -> StatusReply | None:
    try:
        return call(session, keys.orchestrator_status, Empty(), StatusReply, timeout_s=1.0)
    except CallError:
        return None


def _wait(pred, timeout_s: float, what: str, log: Log):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}:\n{log.getvalue()[-4000:]}")


def _strokes(trace: list[ArmState]) -> list[tuple[float, np.ndarray]]:
    """(volume change [uL], joints at rest after it) for each change of the resting volume."""
    out: list[tuple[float, np.ndarray]] = []
    last: float | None = None
    for s in trace:
        if s.moving or not s.connected:
            continue
        held = round(s.held_ul, 2)
        if last is not None and abs(held - last) > 0.05:
            q = np.array([v for k, v in sorted(s.joints.items()) if k != "syringe_plunger"])
            out.append((held - last, q))
        last = held
    return out


def test_sigkill_at_every_phase_of_a_pick_samples_and_dispenses_each_colony_once(
    tmp_path: Path,
) -> None:
    from colonypick.sim.scene import load_scene

    scene_path = small_scene(tmp_path, N_COLONIES)
    scene = load_scene(scene_path)
    cfg = station_config(scene, str(scene_path), tmp_path, str(tmp_path / "runs"))
    cfg["orchestrator"].update(retry_wait_s=0.2, aspirate_ul=STROKE_UL, dispense_ul=STROKE_UL)
    cfg_path = tmp_path / "station.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    kill_file = tmp_path / "kill-points"
    kill_file.write_text("".join(p + "\n" for p in KILL_POINTS))
    port = free_port()
    specs = stack_specs(port, config=str(cfg_path), sim=True)
    for spec in specs:
        if spec.name == "orchestrator":
            # test only, and for the orchestrator only: never in a real config
            spec.env = {**spec.env, TEST_KILL_ENV: str(kill_file)}
    log = Log()
    sup = Supervisor(specs, out=log, backoff_initial_s=0.1, backoff_max_s=0.2, stop_grace_s=5)
    keys = Keys("local")
    trace: list[ArmState] = []
    events: list[Event] = []

    striker = Striker(sup, cfg["orchestrator"]["journal_path"])

    def on_state(sample) -> None:
        st = decode_sample(sample, ArmState)[0]
        trace.append(st)
        striker.on_state(st)

    def on_event(sample) -> None:
        ev = decode_sample(sample, Event)[0]
        events.append(ev)
        striker.on_event(ev)

    try:
        sup.start()
        with open_session(BusConfig(connect=[f"tcp/127.0.0.1:{port}"])) as session:
            sub = session.declare_subscriber(keys.arm_state, on_state)
            ev_sub = session.declare_subscriber(keys.orchestrator_events, on_event)
            _wait(lambda: _status(session, keys) and not _status(session, keys).missing_services,
                  240, "the stack", log)  # fmt: skip
            _wait(lambda: trace, 30, "arm/state", log)
            assert trace[-1].held_ul == pytest.approx(0.0, abs=0.05)  # an empty syringe
            run = call(session, keys.orchestrator_run, RunRequest(), RunReply, timeout_s=10)
            striker.run_id = run.run_id
            # the file's points fired (colonies 1 and 2), then the strokes on the wire (colony 3)
            _wait(lambda: sup.restarts("orchestrator") >= len(KILL_POINTS), 400,
                  "the file's kill points", log)  # fmt: skip
            for n, action in enumerate(ON_THE_WIRE, 1):
                striker.arm(action)
                _wait(lambda n=n: len(striker.fired) >= n, 120, f"{action} on the wire", log)
                sup.wait_running("orchestrator", timeout_s=60, other_than=striker.fired[-1][1])

            def finished() -> StatusReply | None:
                s = _status(session, keys)
                if s is None or s.run_id != run.run_id:
                    return None
                return s if s.state in ("DONE", "FAULT") else None

            done = _wait(finished, 400, "the end of the run", log)
            n = len(trace)  # the arm at rest after the run, as the firmware reports it
            _wait(lambda: len(trace) > n + 1 and not trace[-1].moving, 30, "arm/state", log)
            sub.undeclare()
            ev_sub.undeclare()
    finally:
        sup.stop()
    text = log.getvalue()
    assert done.state == "DONE", (done, text[-4000:])
    # every kill point fired, each in its own orchestrator process
    assert kill_file.read_text().strip() == "", (kill_file.read_text(), text[-4000:])
    kills = len(KILL_POINTS) + len(ON_THE_WIRE)
    assert text.count("orchestrator exited with -9") == kills
    assert sup.restarts("orchestrator") == kills
    # each stroke killed on the wire: its intent journalled, its outcome not (the phase named)
    intent = {"aspirate": "aspirating", "dispense": "dispensing"}
    assert [(a, phases.count(intent[a])) for a, _pid, phases in striker.fired] == [
        ("aspirate", 1), ("dispense", 1)
    ], striker.fired  # fmt: skip

    j = Journal(cfg["orchestrator"]["journal_path"])
    picks = j.picks(run.run_id)
    assert len(picks) == N_COLONIES, [(p.colony_id, p.outcome, p.reason) for p in picks]
    assert all(p.outcome == "picked" and p.phase == "done" for p in picks), [
        (p.colony_id, p.outcome, p.reason) for p in picks
    ]
    # each pick inside its own colony of the scene (the scene is the ground truth)
    hit = [scene.colony_at(p.reached_point[0], p.reached_point[1]) for p in picks]
    assert all(c is not None for c in hit) and len({c.id for c in hit}) == N_COLONIES
    # each into its own well, and no other well of the plate claimed (none given twice)
    wells = [p.well for p in picks]
    assert len(set(wells)) == N_COLONIES
    dest = cfg["orchestrator"]["default_destination"]
    assert sorted(w.well for w in j.used_wells(dest)) == sorted(wells)

    # the firmware's syringe: one draw and one dispense per colony, alternating, never two
    # samples at once, each draw at another colony and each dispense over another well
    vol = float(cfg["orchestrator"].get("aspirate_ul", 2.0))
    strokes = _strokes(trace)
    assert [round(d / vol) for d, _ in strokes] == [1, -1] * N_COLONIES, [d for d, _ in strokes]
    assert max(s.held_ul for s in trace) <= vol + 0.1
    for sign in (1, -1):
        qs = [q for d, q in strokes if np.sign(d) == sign]
        gaps = [np.linalg.norm(a - b) for i, a in enumerate(qs) for b in qs[i + 1 :]]
        assert min(gaps) > 1e-3, gaps
    assert trace[-1].held_ul == pytest.approx(0.0, abs=0.05)  # the syringe empty at the end
    # the strokes sent, as the orchestrators announced them just before sending (a dispense of
    # an empty syringe moves nothing, so the volume alone could not show one sent twice)
    names = [e.event for e in events]
    assert names.count("arm.aspirate.started") == N_COLONIES, names
    assert names.count("arm.dispense.started") == N_COLONIES, names
    # and the strokes whose outcome a killed orchestrator never stored were judged, not resent
    assert names.count("pick.sample.recovered") >= 1 and names.count("pick.dispense.recovered") >= 1
