"""Soak: consecutive simulated runs under SIGKILLs of random services at random phases of a pick.

    python bench/soak.py [--runs 3] [--seed 0] [--colonies 4] [--kills 3] [--json] [--keep DIR]

The real stack in simulation (`colonypick up --sim`'s children: the router, the rendered camera,
vision's U-Net, the IK model and the arm with the firmware in simavr) runs under the stack's own
`Supervisor`, which restarts a child that dies, as `colonypick up` does. Each of `--runs` runs
picks a new random scene (`colonypick.sim.scene.random_scene`, seeded from `--seed`: `--colonies`
isolated colonies and one touching group; the camera is restarted to render it) into the same
destination, whose used wells the journal keeps from run to run. During each run `--kills`
SIGKILLs (the child's process group: the arm service takes its simavr firmware with it, which
boots again from scratch) hit a random service (orchestrator, arm, ik, vision, camera) at a random
phase, told by the orchestrator's events on orchestrator/events: `hover` (run.hover.started),
`capture` (camera.capture.started), `segment` (vision.segment.started), `approach`
(pick.colony.started), `aspirate` (arm.aspirate.started), `sampled` (pick.sample.completed),
`dispense` (arm.dispense.started), `dispensed` (arm.dispense.completed), for pick phases at a
random colony of the run, each 0-0.5 s after its event (so some land mid-motion or mid-stroke).
The bench then acts as the user of docs/deployment.md would: the supervisor restarts the child,
a restarted orchestrator resumes the journal's run by itself, a run in FAULT gets `resume`
(`colonypick resume`), and an orchestrator that is up with the run unfinished but not running it
gets `orchestrator/run` again (`colonypick run` resumes it).

Ground truth is not the journal's belief: it is what the arm did. With `COLONYPICK_SIM_LEDGER`
set (by this bench, for the arm service only) the simulated arm (`SimArm` in
services/arm/simavr.py) appends to a ledger file every change of the syringe channel's pulse
width, measured by simavr on the firmware's output pin, with every channel's pulse width at that
moment, and a line at each boot of the firmware. A stroke is a burst of plunger changes: up is a
draw, down a push. Its tip position is the forward kinematics (the IK model's URDF, tip
`syringe_tip`) of the joints those pulse widths give through the firmware's pulse range
(firmware/src/channels.h) and the arm's joint map. A draw is at the scene colony whose outline
holds the tip (`Scene.colony_at`, the tip within 2 mm of the agar); a push is into the
destination slot within 3 mm of the tip, the tip within 3 mm of its height. The syringe's content
follows the strokes; a boot of the firmware (which drives the plunger home, empty) with a sample
in the syringe spills it.

The last stdout line (with --json) is one JSON object:

- `runs`: runs that ended DONE; `runs_started`;
- `picks`: colonies of the scenes drawn by the arm and pushed into a well (ground truth);
- `picks_lost`: colonies whose drawn sample never reached a well (pushed elsewhere, spilled by a
  firmware boot or a homing, or left in the syringe) unless the journal says so, plus colonies the
  journal records `picked` that the arm did not draw, or whose sample it did not push into the
  journal's well; `spilled_and_journalled_failed`: samples the injected fault spilled (a killed
  arm service reboots the Uno, its plunger goes home) whose colony the journal failed there;
- `picks_doubled`: draws beyond the first at one colony (a colony sampled twice), plus draws
  while the syringe held another sample;
- `dispenses_doubled`: pushes beyond the first of one colony's sample;
- `wells_reused`: wells (of one destination plate) that received samples of more than one colony,
  counted once per extra colony;
- `kills`: every kill by service and by phase (`kills_total`, and `kills_missed`: planned kills
  whose phase did not come before the run ended); `resumes`: `resume` and `run` calls the bench
  sent as the user;
- `journal_picked`, `journal_failed` (with the reasons in `failed_reasons`), `draws_off_colony`,
  `pushes_off_well`, `spills` (firmware boots with a sample in), `samples_mixed` (draws over a
  sample, in `picks_doubled` too), `elapsed_s` (the whole soak, stack start included);
- `lost`: each lost colony (run, scene colony id), why, its journal row (vision's colony id,
  phase, outcome, well, the volumes stored with its intents) and the kills near it.

The work folder (`--keep DIR`, else a temporary one, kept when a count is not 0) holds
`stack.log` (every child's output), `ledger.jsonl`, `events.jsonl`, the journal and each run's
scene (`scene-K.yaml`).

The four of `picks_lost`, `picks_doubled`, `dispenses_doubled` and `wells_reused` must be 0;
the exit status is 0 when they are and every run ended DONE, else 1. A colony the orchestrator
chose to fail rather than risk a double (a stroke it could not judge) is `journal_failed`, not
lost, when the arm never drew it or its sample is still accounted for.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np
import yaml

from colonypick.schemas.common import Empty
from colonypick.schemas.keys import Keys
from colonypick.schemas.orchestrator import (
    ControlRequest,
    DestinationsReply,
    DestinationsRequest,
    Event,
    RunReply,
    RunRequest,
    StatusReply,
)
from colonypick.services.arm.config import ArmConfig
from colonypick.services.arm.jointmap import JointMap
from colonypick.services.arm.simavr import LEDGER_ENV
from colonypick.services.common.bus import BusConfig, CallError, call, decode_sample, open_session
from colonypick.services.ik.kinematics import Kinematics
from colonypick.services.orchestrator.journal import Journal
from colonypick.sim.scene import Scene, random_scene, save_scene
from colonypick.stack.demo import station_config
from colonypick.stack.supervisor import Supervisor, free_port, stack_specs

ROOT = Path(__file__).resolve().parents[1]
URDF = ROOT / "services" / "ik" / "models" / "reference_arm" / "robot.urdf"
TIP = "syringe_tip"
SERVICES = ("orchestrator", "arm", "ik", "vision", "camera")
PHASES = {
    "hover": "run.hover.started",
    "capture": "camera.capture.started",
    "segment": "vision.segment.started",
    "approach": "pick.colony.started",
    "aspirate": "arm.aspirate.started",
    "sampled": "pick.sample.completed",
    "dispense": "arm.dispense.started",
    "dispensed": "arm.dispense.completed",
}
PICK_PHASES = ("approach", "aspirate", "sampled", "dispense", "dispensed")
# firmware/src/channels.h: CH_PULSE_MIN_US / CH_PULSE_MAX_US, the pulse at 0 and at 180 deg
PULSE_MIN_US = (500, 500, 500, 500, 1000)
PULSE_MAX_US = (2500, 2500, 2500, 2500, 2000)
PLUNGER_CHANNEL = 4  # the reference arm's syringe_plunger (services/arm/calibration)
QUIET_S = 0.055  # a plunger width that held this long is real (jitter lasts one 20 ms frame)
STROKE_US = 0.3  # a stroke moves the plunger's pulse by more (2 uL: 1 us; still jitter 0.06 us)
EMPTY_US = 0.25  # a plunger within this of its home pulse is empty
DRAW_DEPTH_M = 2e-3  # a draw counts at a colony with the tip within this of the agar
WELL_XY_M = 3e-3  # a push counts in the slot within this of the tip, horizontally
WELL_Z_M = 3e-3  # ... and the tip within this of the slot's height
RUN_TIMEOUT_S = 900.0


def log(msg: str) -> None:
    """Progress for a person, on stderr."""
    print(f"[soak {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


@dataclass
class Kill:
    """One planned (then done) SIGKILL."""

    service: str
    phase: str
    nth: int  # fire at the nth occurrence of the phase's event in the run (0 = first)
    delay_s: float
    run: int
    done: bool = False
    state: str | None = None  # the orchestrator state of the trigger event
    wall: float = 0.0  # when it was sent [Unix s]


@dataclass
class RunWindow:
    """One run: its scene and the wall-clock window its strokes fall in."""

    index: int
    scene: Scene
    run_id: str | None = None
    start: float = 0.0
    end: float = math.inf
    state: str | None = None
    generation: int = 0  # the destination plate's generation (a retired plate is a new one)


@dataclass
class Stroke:
    """One burst of plunger changes of the simulated arm, as the ledger saw it."""

    pid: int
    wall: float
    before_us: float
    after_us: float
    tip: np.ndarray
    kind: str = ""  # draw, push, or boot (the firmware starting, the plunger home)


class Events:
    """Every orchestrator event, in arrival order, from the subscriber's thread."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[Event] = []

    def add(self, sample: Any) -> None:
        """The subscriber's callback."""
        ev = decode_sample(sample, Event)[0]
        with self.lock:
            self.items.append(ev)

    def since(self, index: int) -> list[Event]:
        """Events from `index` on."""
        with self.lock:
            return self.items[index:]

    def __len__(self) -> int:
        with self.lock:
            return len(self.items)


class Soak:
    """The stack, the bus session and the kills of one soak."""

    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args = args
        self.work = work
        self.rng = np.random.default_rng(args.seed)
        self.keys = Keys("local")
        self.scene_path = work / "scene.yaml"
        self.ledger = work / "ledger.jsonl"
        self.events = Events()
        self.kills: list[Kill] = []
        self.resumes = 0
        self.windows: list[RunWindow] = []
        self.generation = 0
        self.session: Any = None
        self.sup: Supervisor | None = None
        self.cfg: dict[str, Any] = {}

    # scenes -------------------------------------------------------------------------------------

    def scene(self, k: int) -> Scene:
        """Run k's random scene: `--colonies` isolated colonies and one group, no ink on the lid."""
        s = random_scene(int(self.args.seed) * 1000 + k, n_isolated=self.args.colonies, n_groups=1)
        plate = s.plate.model_copy(update={"marker": 0})
        return s.model_copy(update={"plate": plate})

    # bus ----------------------------------------------------------------------------------------

    def status(self) -> StatusReply | None:
        """The orchestrator's status, or None when it does not answer."""
        try:
            return call(self.session, self.keys.orchestrator_status, Empty(), StatusReply,
                        timeout_s=1.5)  # fmt: skip
        except CallError:
            return None

    def ready(self, timeout_s: float) -> None:
        """Wait until every service runs and the orchestrator misses none of them."""
        assert self.sup is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.status()
            up = all(self.sup.pid(n) is not None for n in SERVICES)
            if st is not None and not st.missing_services and up:
                return
            time.sleep(0.25)
        raise RuntimeError(
            f"the stack is not up after {timeout_s:.0f} s; see {self.work}/stack.log"
        )

    # the stack ----------------------------------------------------------------------------------

    def start(self) -> None:
        """Write the first scene and the station config, start the stack and subscribe."""
        first = self.scene(0)
        save_scene(first, self.scene_path)
        save_scene(first, self.work / "scene-0.yaml")
        cfg = station_config(first, str(self.scene_path), self.work, str(self.work / "runs"))
        cfg["orchestrator"].update(retry_wait_s=0.2)
        self.cfg = cfg
        cfg_path = self.work / "station.yaml"
        cfg_path.write_text(yaml.safe_dump(cfg))
        port = free_port()
        specs = stack_specs(port, config=str(cfg_path), sim=True)
        for spec in specs:
            if spec.name == "arm":  # the bench's ledger, for the simulated arm only
                spec.env = {**spec.env, LEDGER_ENV: str(self.ledger)}
        self.logf = open(self.work / "stack.log", "w", buffering=1)  # noqa: SIM115
        self.sup = Supervisor(specs, out=self.logf, backoff_initial_s=0.2, backoff_max_s=1.0,
                              stop_grace_s=3)  # fmt: skip
        self.sup.start()
        self._session_cm = open_session(BusConfig(connect=[f"tcp/127.0.0.1:{port}"]))
        self.session = self._session_cm.__enter__()
        self.sub = self.session.declare_subscriber(self.keys.orchestrator_events, self.events.add)
        log(f"stack starting (port {port}, work {self.work})")
        self.ready(300)
        log("stack up")

    def stop(self) -> None:
        """Undeclare, close the session, stop every child."""
        if self.session is not None:
            self.sub.undeclare()
            self._session_cm.__exit__(None, None, None)
            self.session = None
        if self.sup is not None:
            self.sup.stop()
            self.sup = None
            self.logf.close()
        with open(self.work / "events.jsonl", "w") as f:
            for ev in self.events.since(0):
                f.write(ev.model_dump_json() + "\n")

    def new_scene(self, k: int) -> Scene:
        """Run k's scene into the camera: the scene file rewritten, the camera restarted."""
        assert self.sup is not None
        scene = self.scene(k)
        save_scene(scene, self.scene_path)
        save_scene(scene, self.work / f"scene-{k}.yaml")
        pid = self.sup.kill("camera", signal.SIGTERM)
        self.sup.wait_running("camera", timeout_s=60, other_than=pid)
        self.ready(120)
        return scene

    def free_wells(self) -> int:
        """Free wells of the station's destination; retire its plate when too few are left."""
        dest = self.cfg["orchestrator"]["default_destination"]
        rep = call(self.session, self.keys.orchestrator_destinations,
                   DestinationsRequest(action="show", name=dest), DestinationsReply,
                   timeout_s=5)  # fmt: skip
        free = len(rep.destinations[0].free)
        if free < self.args.colonies + 2:
            call(self.session, self.keys.orchestrator_destinations,
                 DestinationsRequest(action="retire", name=dest), DestinationsReply,
                 timeout_s=5)  # fmt: skip
            self.generation += 1
            log(f"destination {dest} retired: a new plate (generation {self.generation})")
        return free

    # one run ------------------------------------------------------------------------------------

    def plan_kills(self, k: int) -> list[Kill]:
        """`--kills` random (service, phase, colony, delay) for run k, in the order they fire."""
        out = []
        phases, services = self.args.phases, self.args.services
        for _ in range(self.args.kills):
            phase = phases[int(self.rng.integers(0, len(phases)))]
            nth = (
                int(self.rng.integers(0, max(1, self.args.colonies - 1)))
                if phase in PICK_PHASES
                else 0
            )
            out.append(Kill(
                service=services[int(self.rng.integers(0, len(services)))], phase=phase, nth=nth,
                delay_s=float(self.rng.uniform(0.0, 0.5)), run=k,
            ))  # fmt: skip
        return out

    def run(self, k: int) -> RunWindow:
        """Run k to its end, firing its kills; returns its window."""
        assert self.sup is not None
        scene = self.scene(0) if k == 0 else self.new_scene(k)
        self.free_wells()
        win = RunWindow(index=k, scene=scene, generation=self.generation, start=time.time())
        self.windows.append(win)
        pending = self.plan_kills(k)
        self.kills += pending
        ev_from = len(self.events)
        rep = call(self.session, self.keys.orchestrator_run, RunRequest(), RunReply, timeout_s=10)
        win.run_id = rep.run_id
        log(
            f"run {k} ({rep.run_id}): {len(scene.colonies)} colonies; kills planned "
            + ", ".join(f"{x.service}@{x.phase}#{x.nth}+{x.delay_s:.2f}s" for x in pending)
        )
        seen: Counter[str] = Counter()  # each phase's events of this run so far
        scanned = ev_from
        deadline = time.monotonic() + RUN_TIMEOUT_S
        idle_since: float | None = None
        faults = 0
        while time.monotonic() < deadline:
            evs = self.events.since(scanned)
            scanned += len(evs)
            fired = None
            for ev in evs:
                if ev.run_id != win.run_id:
                    continue
                phase = next((p for p, name in PHASES.items() if name == ev.event), None)
                if phase is None:
                    continue
                seen[phase] += 1
                fired = next((x for x in pending if x.phase == phase and seen[phase] > x.nth),
                             None)  # fmt: skip
                if fired is not None:
                    pending.remove(fired)
                    self.fire(fired, ev)
                    break
            if fired is not None:
                # the events that came while the service restarted are counted, not fired on
                for ev in self.events.since(scanned):
                    phase = next((p for p, name in PHASES.items() if name == ev.event), None)
                    if phase is not None and ev.run_id == win.run_id:
                        seen[phase] += 1
                scanned = len(self.events)
            st = self.status()
            if st is not None and st.run_id == win.run_id and st.state == "DONE":
                win.state = "DONE"
                break
            if st is not None and st.run_id == win.run_id and st.state == "FAULT":
                faults += 1
                if faults > 20:
                    win.state = f"FAULT: {st.reason}"
                    break
                log(f"run {k}: FAULT ({st.reason}); resume, as `colonypick resume`")
                self.control("resume")
            elif st is not None and st.state == "IDLE" and not st.missing_services:
                idle_since = idle_since or time.monotonic()
                if time.monotonic() - idle_since > 10.0:
                    if st.run_id == win.run_id and st.reason:  # the run ended, not DONE
                        win.state = f"IDLE: {st.reason}"
                        break
                    log(f"run {k}: the orchestrator is idle; `colonypick run` resumes the run")
                    self.resumes += 1
                    idle_since = None
                    try:
                        call(self.session, self.keys.orchestrator_run, RunRequest(), RunReply,
                             timeout_s=10)  # fmt: skip
                    except CallError as exc:
                        log(f"run: {exc}")
            else:
                idle_since = None
            time.sleep(0.2)
        else:
            win.state = "timeout"
        win.end = time.time()
        log(f"run {k}: {win.state}")
        return win

    def control(self, action: str) -> None:
        """`colonypick resume | pause | abort` on the station's run."""
        self.resumes += 1
        try:
            call(self.session, self.keys.orchestrator_control, ControlRequest(action=action),
                 StatusReply, timeout_s=10)  # fmt: skip
        except CallError as exc:
            log(f"{action}: {exc}")
        time.sleep(1.0)  # the resume homes the arm first

    def fire(self, kill: Kill, ev: Event) -> None:
        """SIGKILL the planned service's process group after its delay; wait until it is back."""
        assert self.sup is not None
        time.sleep(kill.delay_s)
        try:
            pid = self.sup.kill(kill.service, signal.SIGKILL)
        except RuntimeError as exc:  # not running: the kill is missed
            log(f"kill {kill.service}@{kill.phase}: {exc}")
            return
        kill.done = True
        kill.state = ev.state
        kill.wall = time.time()
        log(
            f"killed {kill.service} (pid {pid}) at {kill.phase} (+{kill.delay_s:.2f} s, "
            f"state {ev.state})"
        )
        self.sup.wait_running(kill.service, timeout_s=60, other_than=pid)
        self.ready(300)


# ground truth ---------------------------------------------------------------------------------


class Geometry:
    """Pulse widths to joints (the arm's joint map) to the tip point (the IK model's URDF)."""

    def __init__(self) -> None:
        self.jm = JointMap.load(ArmConfig().calibration)
        self.kin = Kinematics.from_file(URDF, TIP)

    def tip(self, widths: list[float]) -> np.ndarray:
        """The syringe tip in base [m] for pulse widths [us] of channels 0..n."""
        joints: dict[str, float] = {}
        for name in self.jm.names:
            cal = self.jm.joints[name]
            c = cal.channel
            deg = (widths[c] - PULSE_MIN_US[c]) * 180.0 / (PULSE_MAX_US[c] - PULSE_MIN_US[c])
            joints[name] = cal.from_servo(deg)
        q = np.array([joints[j.name] for j in self.kin.chain_joints])
        return np.asarray(self.kin.fk(q), dtype=float)


def strokes(ledger: Path, geo: Geometry) -> list[Stroke]:
    """The ledger's strokes and firmware boots, in order.

    simavr measures the software-timed pulses to 0.06 us while the arm stands still, but a
    width wobbles by up to 2 us for a single frame while other channels change (a 2 uL stroke
    moves the plunger's pulse by 1 us). So a plunger width counts only once it has held for
    `QUIET_S` (three 20 ms frames) or to the end of that firmware's run; a stroke is a change of
    more than `STROKE_US` between two such widths, at the pose the channels had when the second
    began (a stroke during a motion, as in homing, shows where that motion left the plunger).
    """
    out: list[Stroke] = []
    n_ch = len(PULSE_MIN_US)
    cur: list[float | None] = [None] * n_ch
    rest: float | None = None  # the plunger's last held width
    held: tuple[float, float, float, list[float | None]] | None = None  # (us, t, wall, pose)
    pid = -1

    def settle() -> None:
        nonlocal rest, held
        if held is None:
            return
        v, _, wall, pose = held
        held = None
        if rest is not None and abs(v - rest) > STROKE_US and all(x is not None for x in pose):
            tip = geo.tip([float(x) for x in pose])  # type: ignore[arg-type]
            kind = "draw" if v > rest else "push"
            out.append(Stroke(pid=pid, wall=wall, before_us=rest, after_us=v, tip=tip, kind=kind))
        rest = v

    if not ledger.exists():
        return out
    for line in ledger.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a SIGKILL
            continue
        if "boot" in row or row["pid"] != pid:
            settle()
            pid = int(row.get("boot", row.get("pid")))
            cur, rest = [None] * n_ch, None
            if "boot" in row:
                out.append(Stroke(pid=pid, wall=row["wall"], before_us=0.0,
                                  after_us=float(PULSE_MIN_US[PLUNGER_CHANNEL]),
                                  tip=np.zeros(3), kind="boot"))  # fmt: skip
                continue
        ch, t = int(row["ch"]), float(row["t"])
        if not 0 <= ch < n_ch:
            continue
        if ch == PLUNGER_CHANNEL:
            if held is not None and t - held[1] >= QUIET_S:
                settle()
            held = (float(row["us"]), t, float(row["wall"]), list(cur))
        cur[ch] = float(row["us"])
        if ch == PLUNGER_CHANNEL and held is not None:
            held = (held[0], held[1], held[2], list(cur))
    settle()
    return out


def judge(soak: Soak, geo: Geometry) -> dict[str, Any]:
    """Compare the arm's strokes with the scenes and the destination; the counts of the doc."""
    cfg = soak.cfg["orchestrator"]
    slots = [tuple(s) for s in cfg["destinations"][cfg["default_destination"]]["slots"]]
    agar_z = float(cfg["agar_z_m"])
    empty_us = float(PULSE_MIN_US[PLUNGER_CHANNEL])

    def window(wall: float) -> RunWindow | None:
        for w in soak.windows:
            if w.start <= wall <= w.end:
                return w
        return None

    content: list[tuple[int, int] | None] = []  # (run, scene colony id) or None (off colony)
    draws: Counter[tuple[int, int]] = Counter()
    pushes: dict[tuple[int, int], list[tuple[int, int] | None]] = defaultdict(list)
    well_of: dict[tuple[int, int], set[tuple[int, int]]] = defaultdict(set)
    fate: dict[tuple[int, int], str] = {}  # why a drawn sample did not reach a well
    draw_walls: list[tuple[float, tuple[int, int]]] = []
    n: Counter[str] = Counter()
    gen = 0
    for s in strokes(soak.ledger, geo):
        w = window(s.wall)
        if w is not None:
            gen = w.generation
        if s.kind == "boot":
            for c in content:
                if c is not None:
                    fate[c] = "spilled: the firmware booted (plunger home) with the sample in"
                    n["spills"] += 1
            content = []
            continue
        x, y, z = (float(v) for v in s.tip)
        if s.kind == "draw":
            col = None
            if w is not None and abs(z - agar_z) <= DRAW_DEPTH_M:
                c = w.scene.colony_at(x, y)
                col = None if c is None else (w.index, c.id)
            if col is None:
                n["draws_off_colony"] += 1
            else:
                draws[col] += 1
                draw_walls.append((s.wall, col))
            if any(c is not None for c in content):
                n["samples_mixed"] += 1
            content.append(col)
            continue
        well = None
        for i, (sx, sy, sz) in enumerate(slots):
            if math.hypot(x - sx, y - sy) <= WELL_XY_M and abs(z - sz) <= WELL_Z_M:
                well = (gen, i)
        if well is None:
            n["pushes_off_well"] += 1
        for c in content:
            if c is None:
                continue
            pushes[c].append(well)
            if well is None:
                fate[c] = f"pushed outside every well, at ({x:.4f}, {y:.4f}, {z:.4f}) m"
            else:
                well_of[well].add(c)
        if s.after_us - empty_us <= EMPTY_US:
            content = []
    for c in content:
        if c is not None:
            fate[c] = "still in the syringe at the end"
    lost: dict[tuple[int, int], str] = {}
    delivered = set()
    for c in draws:
        if any(wl is not None for wl in pushes.get(c, [])):
            delivered.add(c)
        else:
            lost[c] = fate.get(c, "drawn, never pushed")
    # the journal's belief, checked against the arm
    journal_rows: dict[tuple[int, int], dict[str, Any]] = {}
    j = Journal(cfg["journal_path"])
    journal_picked = journal_failed = 0
    reasons: Counter[str] = Counter()
    for w in soak.windows:
        if w.run_id is None:
            continue
        for p in j.picks(w.run_id):
            if p.outcome == "failed":
                journal_failed += 1
                reasons[(p.reason or "")[:80]] += 1
            if p.outcome != "picked":
                continue
            journal_picked += 1
            c = None
            if p.reached_point is not None:
                hit = w.scene.colony_at(p.reached_point[0], p.reached_point[1])
                c = None if hit is None else (w.index, hit.id)
            row = {"colony_id": p.colony_id, "phase": p.phase, "outcome": p.outcome,
                   "well": p.well, "held_before_ul": p.held_before_ul,
                   "dispense_before_ul": p.dispense_before_ul}  # fmt: skip
            if c is None or draws[c] == 0:
                c = c or (w.index, -p.colony_id)
                lost[c] = "journal picked, never drawn by the arm"
                journal_rows[c] = row
            elif p.slot is None or (w.generation, p.slot) not in set(pushes.get(c, [])):
                arm = f"; the arm: {fate[c]}" if c in fate else ""
                lost[c] = f"journal picked into {p.well}, not pushed there by the arm{arm}"
                journal_rows[c] = row
    # a sample the fault itself spilled (a killed arm service reboots the Uno, whose plunger goes
    # home) is lost to the lab whatever the software does: it counts as lost only when the
    # journal does not say so (the colony failed at the point it was drawn, its well kept)
    failed_at: set[tuple[int, int]] = set()
    for w in soak.windows:
        if w.run_id is None:
            continue
        for p in j.picks(w.run_id):
            at = p.reached_point or p.target  # failed mid-aspirate: its planned sample point
            if p.outcome == "failed" and at is not None:
                hit = w.scene.colony_at(at[0], at[1])
                if hit is not None:
                    failed_at.add((w.index, hit.id))
    recorded = {c: why for c, why in lost.items() if c in failed_at and why.startswith("spilled")}
    for c in recorded:
        del lost[c]
    doubled = sum(v - 1 for v in draws.values() if v > 1) + n["samples_mixed"]
    return {
        "picks": len(delivered - set(lost) - set(recorded)),
        "picks_lost": len(lost),
        "spilled_and_journalled_failed": len(recorded),
        "picks_doubled": doubled,
        "dispenses_doubled": sum(len(v) - 1 for v in pushes.values() if len(v) > 1),
        "wells_reused": sum(len(v) - 1 for v in well_of.values() if len(v) > 1),
        "journal_picked": journal_picked,
        "journal_failed": journal_failed,
        "failed_reasons": dict(reasons),
        "draws_off_colony": n["draws_off_colony"],
        "pushes_off_well": n["pushes_off_well"],
        "spills": n["spills"],
        "samples_mixed": n["samples_mixed"],
        "lost": [
            {
                "run": c[0],
                "colony": c[1],
                "why": why,
                "journal": journal_rows.get(c),
                "kills_near": near_kills(soak, c, draw_walls),
            }
            for c, why in sorted(lost.items())
        ],
    }


def near_kills(
    soak: Soak, colony: tuple[int, int], draw_walls: list[tuple[float, tuple[int, int]]]
) -> list[str]:
    """The kills from 2 s before a colony's draw to the next draw (or its run's end)."""
    times = [t for t, c in draw_walls if c == colony]
    if not times:
        return []
    t0 = times[0]
    later = [t for t, _ in draw_walls if t > t0]
    run = soak.windows[colony[0]] if 0 <= colony[0] < len(soak.windows) else None
    t1 = min(later) if later else (run.end if run is not None else math.inf)
    return [f"{k.service}@{k.phase}+{k.delay_s:.2f}s (state {k.state})"
            for k in soak.kills if k.done and t0 - 2.0 <= k.wall <= t1]  # fmt: skip


def main() -> int:
    """Run the soak and print its figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="consecutive runs, one scene each")
    ap.add_argument("--seed", type=int, default=0, help="seed of the scenes and the kills")
    ap.add_argument("--colonies", type=int, default=4, help="isolated colonies per scene")
    ap.add_argument("--kills", type=int, default=3, help="SIGKILLs per run")
    ap.add_argument(
        "--services",
        default=",".join(SERVICES),
        help="the services to kill, comma-separated (default: all five)",
    )
    ap.add_argument(
        "--phases",
        default=",".join(PHASES),
        help="the phases to kill at, comma-separated (default: all)",
    )
    ap.add_argument("--json", action="store_true", help="last stdout line: one JSON object")
    ap.add_argument("--keep", type=Path, default=None, help="work here and keep it (logs, ledger)")
    args = ap.parse_args()
    if args.runs < 1 or args.colonies < 1 or args.kills < 0:
        ap.error("--runs and --colonies must be >= 1, --kills >= 0")
    args.services = [x for x in args.services.split(",") if x]
    args.phases = [x for x in args.phases.split(",") if x]
    bad = sorted(set(args.services) - set(SERVICES)) + sorted(set(args.phases) - set(PHASES))
    if bad or not args.services or not args.phases:
        ap.error(
            f"unknown or no service or phase {bad}; services {SERVICES}, phases {list(PHASES)}"
        )
    t0 = time.monotonic()
    work = args.keep or Path(tempfile.mkdtemp(prefix="colonypick-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    soak = Soak(args, work)
    try:
        soak.start()
        for k in range(args.runs):
            soak.run(k)
    finally:
        soak.stop()
    res = judge(soak, Geometry())
    by_service = Counter(x.service for x in soak.kills if x.done)
    by_phase = Counter(x.phase for x in soak.kills if x.done)
    out = {
        "runs": sum(w.state == "DONE" for w in soak.windows),
        "runs_started": len(soak.windows),
        **{
            k: res[k]
            for k in ("picks", "picks_lost", "picks_doubled", "dispenses_doubled", "wells_reused")
        },
        "kills": {
            "by_service": dict(by_service),
            "by_phase": dict(by_phase),
            "list": [f"{x.service}@{x.phase}" for x in soak.kills if x.done],
        },
        "kills_total": sum(by_service.values()),
        "kills_missed": sum(not x.done for x in soak.kills),
        "resumes": soak.resumes,
        **{
            k: v
            for k, v in res.items()
            if k
            not in ("picks", "picks_lost", "picks_doubled", "dispenses_doubled", "wells_reused")
        },
        "seed": args.seed,
        "elapsed_s": round(time.monotonic() - t0, 1),
    }
    bad = out["picks_lost"] + out["picks_doubled"] + out["dispenses_doubled"] + out["wells_reused"]
    print(
        f"soak: {out['runs']}/{out['runs_started']} runs DONE, {out['picks']} picks, "
        f"{out['kills_total']} kills; lost {out['picks_lost']}, doubled {out['picks_doubled']}, "
        f"dispensed twice {out['dispenses_doubled']}, wells reused {out['wells_reused']} "
        f"({out['elapsed_s']} s)",
        file=sys.stderr,
    )
    if args.keep is None and bad == 0 and out["runs"] == out["runs_started"]:
        shutil.rmtree(work, ignore_errors=True)
    else:
        print(f"soak: logs, ledger and journal kept in {work}", file=sys.stderr)
    if args.json:
        print(json.dumps(out))
    return 0 if bad == 0 and out["runs"] == out["runs_started"] else 1


if __name__ == "__main__":
    sys.exit(main())
