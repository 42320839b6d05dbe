"""The pick sequence of one run, as a state machine on its own thread.

IDLE -> HOVER -> CAPTURE -> SEGMENT -> PLAN -> for each target (APPROACH -> SAMPLE -> RETRACT ->
DISPENSE) -> DONE, with PAUSED and FAULT from anywhere:

- HOVER: the arm takes the camera above the plate centre;
- CAPTURE: one frame, saved beside the run, decoded (captured again if it does not decode);
- SEGMENT: vision finds the colonies and their pick points [px];
- PLAN: each pick point is back-projected onto the agar [m, base] and the planner orders them;
- per colony: APPROACH above it and down into it, SAMPLE (aspirate), RETRACT, DISPENSE into the
  next free well of the run's named destination (claimed in the journal, across runs).

Every step is written to the journal before and after its motion, so a restarted orchestrator
resumes where the last one stopped (see `journal.py`). Each syringe stroke is exactly-once: its
intent (`aspirating` / `dispensing`, with the volume read just before) is journalled before it is
sent and its outcome (`sampled` / `dispensed`) once its reply came; a resumed pick with an intent
and no outcome asks the arm's syringe volume whether the stroke happened, and a stroke is never
sent without a known volume before it. The calls to the other services, and what
their failures become, are `client.py`'s. No syringe decision is made across a firmware reboot
(`ArmState.booted_s`: a pulled cable, a power cut, a restarted arm service): FAULT asks the
person instead. Here a failed colony is recorded and the run goes on,
a device fault or `RunFault` waits in FAULT for the operator's resume (which homes the arm) or
abort, and an operator's pause waits in PAUSED between steps.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from colonypick.schemas.camera import CameraIntrinsics, FrameHeader
from colonypick.schemas.orchestrator import Event, RunRequest, State
from colonypick.schemas.vision import SegmentReply
from colonypick.services.common.geometry import GeometryError, HandEyeCorrection, PinholeCamera
from colonypick.services.common.select import colony_features, parse_selection
from colonypick.services.orchestrator.client import (
    STROKE_DONE,
    ColonyFailed,
    DeviceFault,
    Frame,
    Retake,
    RunFault,
    StationClient,
    arm_joints,
)
from colonypick.services.orchestrator.config import DestinationConfig, OrchestratorConfig
from colonypick.services.orchestrator.events import Emitter
from colonypick.services.orchestrator.journal import (
    DestinationFull,
    DetectionRecord,
    Journal,
    JournalError,
    PickRecord,
)
from colonypick.services.orchestrator.planner import Candidate, plan_picks

logger = logging.getLogger(__name__)

T = TypeVar("T")

END_MESSAGE = "nothing found: all samples collected"
# how long a stroke waits for a fresh arm/state to know the volume before it [s]
FRESH_STATE_WAIT_S = 3.0


TEST_KILL_ENV = "COLONYPICK_TEST_KILL_FILE"
"""TEST ONLY: names a file of kill points for `test_kill_point`; never set it in production."""


def test_kill_point(name: str) -> None:
    """TEST ONLY: SIGKILL this process at the named point of a pick, when a test armed it.

    Inert unless the environment variable `COLONYPICK_TEST_KILL_FILE` names a file (only the
    exactly-once tests set it; no config or deployment does). Its first line is the armed point,
    `name` or `name@delay_s`: at that point the line is removed from the file (so the restarted
    orchestrator goes on to the next one) and the process SIGKILLs itself, at once or, with a
    delay, from a timer thread while the run goes on (so the kill lands inside the command that
    follows, e.g. while a stroke is on the wire).
    """
    path = os.environ.get(TEST_KILL_ENV)
    if not path:
        return
    try:
        lines = [ln.strip() for ln in Path(path).read_text().splitlines() if ln.strip()]
    except OSError:
        return
    if not lines or lines[0].split("@")[0] != name:
        return
    point, _, delay = lines[0].partition("@")
    tmp = Path(path + ".tmp")
    with open(tmp, "w") as f:
        f.write("".join(ln + "\n" for ln in lines[1:]))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    logger.warning("TEST ONLY: SIGKILL at %s%s", point, f" in {delay} s" if delay else "")
    if not delay:
        os.kill(os.getpid(), signal.SIGKILL)
    timer = threading.Timer(float(delay), os.kill, (os.getpid(), signal.SIGKILL))
    timer.daemon = True
    timer.start()


class RunClient(StationClient):
    """The station client of a run, whose check for a lost stroke outlasts a lost link.

    When a syringe command's reply is lost, `StationClient.syringe` asks `stroke_done` whether
    the stroke happened before sending it again; that needs a fresh arm/state, which cannot come
    while the orchestrator's own link is down. Then the answer "cannot be told" sent the stroke
    a second time once the link was back: a colony drawn twice. Here the check waits (PAUSED,
    "waiting for arm") until the arm is reachable again and asks once more; only an arm that
    stayed reachable the whole time without telling its volume leaves it untold. Likewise the
    volume before a stroke waits for a fresh arm/state (`held_ul`).
    """

    def __init__(
        self,
        session: Any,
        cfg: OrchestratorConfig,
        waits: PickMachine,
        emit: Callable[..., None],
    ) -> None:
        super().__init__(session, cfg, waits, emit)
        self._run_waits = waits
        self._trusted_boot_s: float | None = None

    # a firmware reboot (a pulled cable, a power cut, the arm service restarted: opening an Uno's
    # port reboots it) drives every servo home, the plunger to 0: the syringe volume after it
    # says nothing about what the syringe held, so no syringe decision is made across one

    def forget_boot(self) -> None:
        """Trust the arm's next firmware run (at a run's start, and after a fault's resume)."""
        self._trusted_boot_s = None

    def arm_boot(self) -> tuple[float, float] | None:
        """(`ArmState.booted_s`, `held_ul`) of a fresh arm/state of a connected arm, else None.

        None too from an arm service that does not tell when its firmware run began.
        """
        latest = self._arm_state.get(max_age_s=2.0)
        if latest is None or not latest[0].connected or latest[0].booted_s is None:
            return None
        return float(latest[0].booted_s), float(latest[0].held_ul)

    def arm_names_boots(self) -> bool | None:
        """Whether a fresh arm/state of a connected arm tells its firmware run; None: no state."""
        latest = self._arm_state.get(max_age_s=2.0)
        if latest is None or not latest[0].connected:
            return None
        return latest[0].booted_s is not None

    def check_boot(self, colony_id: int | None, what: str) -> None:
        """RunFault when the arm's firmware rebooted since the run last knew its syringe.

        The firmware run the run knows is the first one seen after `forget_boot`; a connected
        arm/state naming a newer one (`ArmState.booted_s`) means a reboot since. Without a
        connected arm/state nothing is decided here (the volume is unknown then anyway).
        """
        boot = self.arm_boot()
        if boot is None:
            return
        if self._trusted_boot_s is None:
            self._trusted_boot_s = boot[0]
        elif boot[0] != self._trusted_boot_s:
            raise RunFault(reboot_message(colony_id, what, boot[1]))

    def held_ul(self) -> float | None:
        """`StationClient.held_ul`, waiting a moment for a fresh arm/state when there is none.

        Right after the arm, or the orchestrator's own link, came back, the volume is not known
        until the next arm/state (the last stroke's reply is forgotten when the arm goes). A
        stroke sent then, with no volume before it, could not be judged if its reply were lost:
        so wait (PAUSED while the arm is missing) up to `FRESH_STATE_WAIT_S` for one.
        """
        held = super().held_ul()
        deadline = time.monotonic() + FRESH_STATE_WAIT_S
        while held is None and time.monotonic() < deadline:
            if self.missing(["arm"]):
                self._run_waits.need(["arm"])
                deadline = time.monotonic() + FRESH_STATE_WAIT_S
            time.sleep(0.05)
            held = super().held_ul()
        return held

    def fresh_held_ul(self, after: float) -> float | None:
        """The syringe volume [uL] of an arm/state received after `after` (`time.monotonic()`).

        Waits up to `FRESH_STATE_WAIT_S` for one; None when none came.
        """
        deadline = time.monotonic() + FRESH_STATE_WAIT_S
        while time.monotonic() < deadline:
            at = self._arm_state.received_at()
            latest = self._arm_state.get(max_age_s=FRESH_STATE_WAIT_S)
            if at is not None and at > after and latest is not None:
                return float(latest[0].held_ul)
            time.sleep(0.02)
        return None

    def stroke_done(self, action: str, before_ul: float | None, volume_ul: float) -> bool | None:
        """`StationClient.stroke_done`, asked again once a missing arm is back."""
        if before_ul is None or before_ul < 0:
            return None
        while True:
            was_missing = bool(self.missing(["arm"]))
            # the volume before was read under the firmware run the run knows (`_held_before`)
            self.check_boot(None, f"{action} (its reply lost)")
            done = super().stroke_done(action, before_ul, volume_ul)
            # the volume it judged from must be of the same firmware run (a reboot while it
            # waited for a connected arm/state would read the boot's 0 uL)
            self.check_boot(None, f"{action} (its reply lost)")
            if done is not None or not (was_missing or self.missing(["arm"])):
                return done
            logger.info("the arm is out of reach: its %s is judged once it is back", action)
            self._run_waits.need(["arm"])


def reboot_message(colony_id: int | None, what: str, held_ul: float) -> str:
    """The FAULT reason when the arm's firmware rebooted in the middle of a syringe decision."""
    whose = "the colony's" if colony_id is None else f"colony {colony_id}'s"
    return (
        f"the arm's firmware rebooted (a pulled cable, a power cut or the arm service restarted: "
        f"opening an Uno's port reboots it) before {whose} {what} could be judged: "
        f"its boot drove the plunger home, so its {held_ul:.1f} uL says nothing about what the "
        "syringe held; check the syringe and the colony, then resume"
    )


class RunAborted(Exception):
    """The operator aborted the run."""


class Closing(Exception):
    """The orchestrator is shutting down; the run stays unfinished."""


class PickMachine:
    """The state machine of one station: one run at a time, on its own thread.

    Args:
        session: an open Zenoh session (for its `StationClient`).
        cfg: the orchestrator config.
        journal: the station's journal.
        publish: called with every lifecycle event.
    """

    def __init__(
        self,
        session: Any,
        cfg: OrchestratorConfig,
        journal: Journal,
        publish: Callable[[Event], None] | None = None,
    ) -> None:
        self.cfg = cfg
        self.journal = journal
        self._lock = threading.RLock()
        self._state: State = "IDLE"
        self._resume_state: State = "IDLE"
        self._run_id: str | None = None
        self._colony: int | None = None
        self._reason: str | None = None
        self._thread: threading.Thread | None = None
        self._pause = threading.Event()
        # set while the needle may be down (in the agar or a well): the operator's pause waits
        # for the colony to finish, so that a paused arm always stands with its needle up
        self._pause_deferred = False
        self._abort = threading.Event()
        self._resume_fault = threading.Event()
        self._closing = threading.Event()
        self.events = Emitter(publish, self._context)
        self.emit = self.events.emit
        self.station: RunClient = RunClient(session, cfg, self, self.emit)

    # where it is ----------------------------------------------------------------------------------

    def _context(self) -> tuple[str | None, State]:
        with self._lock:
            return self._run_id, self._state

    @property
    def lock(self) -> threading.RLock:
        """The lock of the state; held by whoever checks `busy()` before `launch`."""
        return self._lock

    def snapshot(self) -> tuple[str | None, State, int | None, str | None]:
        """The run id, state, current colony and reason, read together."""
        with self._lock:
            return self._run_id, self._state, self._colony, self._reason

    def _set_state(self, state: State, reason: str | None = None) -> None:
        with self._lock:
            self._state = state
            if state not in ("PAUSED", "FAULT"):
                self._resume_state = state
            self._reason = reason

    def busy(self) -> bool:
        """Whether a run thread is working."""
        return self._thread is not None and self._thread.is_alive()

    # what the operator asks -----------------------------------------------------------------------

    def launch(self, run_id: str) -> None:
        """Start (or resume, from the journal) run `run_id` on a new thread.

        Raises:
            RuntimeError: a run thread is working; there is never a second one (callers check
                `busy()` under `lock` first, as the check and the start must be one step).
        """
        with self._lock:
            if self.busy():
                raise RuntimeError(f"run {self._run_id} is in progress; {run_id} not started")
            self._pause.clear()
            self._abort.clear()
            self._resume_fault.clear()
            self._run_id = run_id
            self._colony = None
            self._set_state("IDLE")
            self._thread = threading.Thread(
                target=self._run, args=(run_id,), name=f"run:{run_id}", daemon=True
            )
            self._thread.start()

    def pause(self) -> None:
        """Pause at the next step."""
        self._pause.set()

    def resume(self) -> None:
        """Leave an operator's pause or a FAULT."""
        self._pause.clear()
        self._resume_fault.set()
        self.station.wake()

    def abort(self) -> None:
        """Abort the run at the next step or wait."""
        self._abort.set()
        self.station.wake()

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the run thread (the run stays unfinished in the journal) and undeclare."""
        self._closing.set()
        self.station.wake()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
        self.station.close()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for the run thread to end; True if it did."""
        if self._thread is None:
            return True
        self._thread.join(timeout=timeout_s)
        return not self._thread.is_alive()

    # the run --------------------------------------------------------------------------------------

    def _run(self, run_id: str) -> None:
        try:
            self.station.forget_boot()
            self.journal.set_run_state(run_id, "running")
            self.emit("run.start.started")
            while True:
                try:
                    if not self.journal.is_planned(run_id):
                        self._prepare(run_id)
                    if self._dry_run(run_id):
                        return
                    self._pick_all(run_id)
                    break
                except RunFault as exc:
                    self._fault_wait(run_id, str(exc), None)
                except DeviceFault as exc:
                    self._fault_wait(run_id, f"device_fault: {exc}", None)
            full = self._left_for_want_of_wells(run_id)
            if full is not None:
                raise full
            with self._lock:
                self._colony = None
            self.journal.set_run_state(run_id, "done", END_MESSAGE)
            self._record(run_id)
            self._set_state("DONE", END_MESSAGE)
            counts = self.journal.counts(run_id)
            self.emit("run.start.completed", message=END_MESSAGE, counts=counts)
        except DestinationFull as exc:
            # no free well: nothing more can be dispensed, so the run ends here, saying why
            message = str(exc)
            with self._lock:
                self._colony = None
            for p in self.journal.picks(run_id):
                if p.outcome is None:
                    self.journal.finish_pick(
                        run_id, p.colony_id, "skipped", f"destination {exc.destination} is full"
                    )
            self.journal.set_run_state(run_id, "done", message)
            self._record(run_id)
            self._set_state("DONE", message)
            self.emit("run.destination.full", destination=exc.destination, message=message)
            counts = self.journal.counts(run_id)
            self.emit("run.start.completed", message=message, counts=counts)
        except RunAborted:
            for p in self.journal.picks(run_id):
                if p.outcome is None:
                    self.journal.finish_pick(run_id, p.colony_id, "skipped", "aborted")
            self.journal.set_run_state(run_id, "aborted", "aborted by the operator")
            self._record(run_id)
            self._set_state("IDLE", "aborted by the operator")
            self.emit("run.abort.completed")
        except Closing:
            logger.info("run %s left unfinished for the next start", run_id)
        except Exception as exc:
            logger.exception("run %s failed", run_id)
            reason = f"internal: {type(exc).__name__}: {exc}"
            self.journal.set_run_state(run_id, "fault", reason)
            self._record(run_id)
            self._set_state("FAULT", reason)
            self.emit("run.start.failed", error=reason)

    def _dry_run(self, run_id: str) -> bool:
        """End a dry run after its plan: each planned pick skipped, naming the well it would get.

        False for a run that picks. The arm went no further than the hover pose; no well is
        claimed (`begin_pick` claims them), so the destination is as it was.
        """
        request = RunRequest.model_validate(self.journal.run(run_id).request)
        if not request.dry_run:
            return False
        name, dest = self._destination(request)
        used = {w.slot for w in self.journal.used_wells(name)}
        free = [w for k, w in enumerate(dest.well_names()) if k not in used]
        planned = [p for p in self.journal.picks(run_id) if p.outcome is None]
        for k, p in enumerate(planned):
            well = f"{name} {free[k]}" if k < len(free) else f"no free well of {name}"
            self.journal.finish_pick(run_id, p.colony_id, "skipped", f"dry run: would go to {well}")
        message = f"dry run: {len(planned)} colonies planned, nothing picked"
        with self._lock:
            self._colony = None
        self.journal.set_run_state(run_id, "done", message)
        self._record(run_id)
        self._set_state("DONE", message)
        self.emit("run.start.completed", message=message, counts=self.journal.counts(run_id))
        return True

    def record_dir(self, run_id: str) -> Path:
        """The folder of run `run_id`'s record (`runs_dir/<id>`, on this machine)."""
        return Path(self.cfg.runs_dir) / run_id

    def _record(self, run_id: str) -> None:
        """Write the run record of an ended run; a failure to write it is logged, never raised.

        The record is for people: a full disk or a broken image must not turn a finished run
        into a fault, and `colonypick report RUN_ID` can write it again from the journal.
        """
        from colonypick.services.orchestrator.report import write_report

        try:
            path = write_report(
                self.journal, run_id, self.cfg.runs_dir, layouts=self.cfg.destinations
            )
        except Exception as exc:
            logger.exception("run %s: the run record could not be written", run_id)
            self.emit("run.record.failed", error=f"{type(exc).__name__}: {exc}")
            return
        self.emit("run.record.completed", path=str(path.parent.resolve()))

    def _phase(self, run_id: str, state: State, step: Callable[..., T], *args: Any) -> T:
        """`step(*args)` in `state`; its time goes to the journal (also when it asks a retake)."""
        t0 = time.perf_counter()
        self._set_state(state)
        try:
            out = step(*args)
        except Retake:
            self.journal.add_run_phase_time(run_id, state.lower(), time.perf_counter() - t0)
            raise
        self.journal.add_run_phase_time(run_id, state.lower(), time.perf_counter() - t0)
        return out

    def _prepare(self, run_id: str) -> None:
        """HOVER -> CAPTURE -> SEGMENT -> PLAN: the journal gets detections and the pick list."""
        request = RunRequest.model_validate(self.journal.run(run_id).request)
        attempt = 0
        while True:
            attempt += 1
            try:
                hover = self._phase(run_id, "HOVER", self._hover)
                frame = self._phase(run_id, "CAPTURE", self._capture, run_id)
                seg = self._phase(
                    run_id, "SEGMENT", self.station.segment, frame.data, request.strategy
                )
            except Retake as exc:
                if attempt >= self.cfg.capture_retries:
                    self._fault_wait(run_id, exc.reason, None)
                    attempt = 0
                continue
            break
        joints = hover if frame.header.joints is None else frame.header.joints
        self._phase(run_id, "PLAN", self._plan, run_id, request, joints, frame.header, seg)

    def _hover(self) -> dict[str, float]:
        self.need(["arm"])
        joints = self.hover_joints()
        self.emit("run.hover.started", joints=joints)
        try:
            reached = self.station.move(joints)
        except ColonyFailed as exc:
            raise RunFault(f"cannot reach the hover pose: {exc}") from exc
        self.emit("run.hover.completed", reached=reached)
        return reached

    def hover_joints(self) -> dict[str, float]:
        """Joints [rad] that put the camera above the plate centre, looking down.

        The configured `hover_joints`, or else found with the syringe tip's IK: the camera sits
        beside the syringe on the tool, so the tip target is shifted by the camera's offset (from
        `ik/fk` of the camera link) until the camera is within 1 mm of the wanted point.
        """
        if self.cfg.hover_joints is not None:
            return dict(self.cfg.hover_joints)
        x, y = self.cfg.plate_center_m
        want = np.array([x, y, self.cfg.agar_z_m + self.cfg.hover_height_m])
        goal = want.copy()
        joints: dict[str, float] = {}
        for _ in range(6):
            try:
                joints = self.station.solve([tuple(goal)])[0].joints
            except ColonyFailed as exc:
                raise RunFault(f"no hover pose over the plate: {exc}") from exc
            cam = self.station.fk(joints, self.cfg.camera_link)[:3, 3]
            err = want - cam
            if float(np.linalg.norm(err)) < 1e-3:
                break
            goal = goal + err
        return joints

    def _capture(self, run_id: str) -> Frame:
        """A decoded frame, saved in the run's folder and journalled with its joints."""
        frame = self.station.capture()
        header = frame.header
        ext = "png" if header.encoding == "image/png" else "jpg"
        folder = Path(self.cfg.runs_dir) / run_id
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"capture.{ext}"
        path.write_bytes(frame.data)
        joints = header.joints or self.station.current_joints()
        self.journal.set_capture(
            run_id, str(path), joints, {"header": header.model_dump(mode="json")}
        )
        self.emit("camera.capture.completed", seq=header.seq, path=str(path))
        return frame

    def camera_model(self, header: FrameHeader) -> PinholeCamera:
        """The pinhole model of a frame: its header's intrinsics, else the configured ones."""
        if header.intrinsics is not None:
            return PinholeCamera.from_intrinsics(header.intrinsics)
        if self.cfg.intrinsics is not None:
            return PinholeCamera.from_intrinsics(
                CameraIntrinsics.model_validate(self.cfg.intrinsics)
            )
        raise RunFault("no camera intrinsics: calibrate the camera (colonypick camera calibrate)")

    def _plan(
        self,
        run_id: str,
        request: RunRequest,
        hover_joints: dict[str, float],
        header: FrameHeader,
        seg: SegmentReply,
    ) -> None:
        cam = self.camera_model(header)
        base_t_cam = self.station.fk(hover_joints, self.cfg.camera_link)
        if self.cfg.hand_eye:
            base_t_cam = HandEyeCorrection.from_dict(self.cfg.hand_eye).apply(base_t_cam)
        run = self.journal.run(run_id)
        info = dict(run.camera_info or {})
        info["base_t_camera"] = base_t_cam.tolist()
        info["intrinsics"] = cam.to_intrinsics().model_dump(mode="json")
        self.journal.set_capture(run_id, run.image_path or "", hover_joints, info)
        dets: list[DetectionRecord] = []
        cands: list[Candidate] = []
        judged = self._select(request, cam, base_t_cam, seg)
        for c in seg.colonies:
            target: list[float] | None = None
            reason = c.reject_reason
            try:
                p = cam.backproject_to_height([[c.pick.u, c.pick.v]], base_t_cam, self.cfg.agar_z_m)
                target = [float(v) for v in p[0]]
            except GeometryError as exc:
                reason = reason or f"no point on the agar: {exc}"
            features, why = judged[c.id]
            reason = reason or why
            pickable = c.pickable and target is not None and why is None
            dets.append(
                DetectionRecord(
                    colony_id=c.id, pick_u=c.pick.u, pick_v=c.pick.v, pickable=pickable,
                    centroid_u=c.centroid.u, centroid_v=c.centroid.v, area_px=c.area_px,
                    bbox=[float(b) for b in c.bbox], score=c.score,
                    reason=None if pickable else (reason or "not pickable"), target=target,
                    features=features,
                )
            )  # fmt: skip
            cands.append(
                Candidate(c.id, tuple(target) if target else None, pickable, reason)  # type: ignore[arg-type]
            )
        self.journal.add_detections(run_id, dets)
        name, dest = self._destination(request)
        used = {w.slot for w in self.journal.used_wells(name)}
        free = [p for k, p in enumerate(dest.points()) if k not in used]
        if not free:
            raise DestinationFull(name, len(dest.points()))
        start = self.cfg.plate_center_m
        # the k-th pick goes to the k-th free well (begin_pick claims them in that order)
        plan = plan_picks(cands, start, free, request.max_colonies)
        self.journal.plan(run_id, plan.order)
        self.emit(
            "run.plan.completed", planned=len(plan.order), excluded=plan.excluded,
            travel_m=plan.travel_m,
        )  # fmt: skip

    def _select(
        self, request: RunRequest, cam: PinholeCamera, base_t_cam: np.ndarray, seg: SegmentReply
    ) -> dict[int, tuple[dict[str, Any], str | None]]:
        """Each colony's features in mm and, under the run's selection, why it is not selected.

        A pixel's size [mm] is measured where the colony lies: the back-projections onto the agar
        of its centroid and the pixels one to the right and one below (the camera model at the
        capture pose). `features["selected"]` is whether the colony meets the selection (None
        without one); the reason names the clause that failed, e.g. ``not selected: colour ==
        "white" (colour is blue)`` (docs/architecture.md, Selection).
        """
        selection = parse_selection(request.select) if request.select else None
        out: dict[int, tuple[dict[str, Any], str | None]] = {}
        for c in seg.colonies:
            u, v = c.centroid.u, c.centroid.v
            try:
                pts = cam.backproject_to_height(
                    [[u, v], [u + 1, v], [u, v + 1]], base_t_cam, self.cfg.agar_z_m
                )
                mm_per_px = 500.0 * float(
                    np.linalg.norm(pts[1] - pts[0]) + np.linalg.norm(pts[2] - pts[0])
                )
            except GeometryError:
                mm_per_px = math.nan
            features: dict[str, Any] = {"mm_per_px": None, "selected": None}
            why: str | None = None
            if math.isfinite(mm_per_px):
                features = {**colony_features(c, mm_per_px), "mm_per_px": round(mm_per_px, 6)}
                features["selected"] = None
            if selection is not None:
                explained = selection.explain(features)
                features["selected"] = explained is None
                why = None if explained is None else f"not selected: {explained}"
            out[c.id] = (features, why)
        return out

    def _destination(self, request: RunRequest) -> tuple[str, DestinationConfig]:
        """(name, layout) of the run's destination; RunFault if the config no longer has it."""
        try:
            return self.cfg.destination(request.destination)
        except KeyError as exc:
            raise RunFault(str(exc.args[0])) from exc

    def _left_for_want_of_wells(self, run_id: str) -> DestinationFull | None:
        """DestinationFull when the run's destination is full and pickable colonies were left."""
        request = RunRequest.model_validate(self.journal.run(run_id).request)
        name, dest = self._destination(request)
        n = len(dest.points())
        if len(self.journal.used_wells(name)) < n:
            return None
        c = self.journal.counts(run_id)
        wanted = (
            c["pickable"]
            if request.max_colonies is None
            else min(c["pickable"], request.max_colonies)
        )
        return DestinationFull(name, n) if c["planned"] < wanted else None

    def _pick_all(self, run_id: str) -> None:
        request = RunRequest.model_validate(self.journal.run(run_id).request)
        name, dest = self._destination(request)
        slots = dest.points()
        wells = dest.well_names()
        while True:
            self._checkpoint()
            pick = self.journal.next_pick(run_id)
            if pick is None:
                return
            with self._lock:
                self._colony = pick.colony_id
            try:
                self._pick_one(run_id, pick, slots, name, wells)
            except ColonyFailed as exc:
                self._fail_colony(run_id, pick.colony_id, f"{exc.code}: {exc.message}")
            except DeviceFault as exc:
                reason = f"device_fault: {exc}"
                self._fail_colony(run_id, pick.colony_id, reason)
                self._fault_wait(run_id, reason, pick.colony_id)
            except RunFault as exc:
                self._fault_wait(run_id, str(exc), pick.colony_id)
                self._after_fault_homing(run_id, pick.colony_id)

    def _pick_one(
        self,
        run_id: str,
        pick: PickRecord,
        slots: list[tuple[float, float, float]],
        destination: str,
        wells: list[str],
    ) -> None:
        """APPROACH -> SAMPLE -> RETRACT -> DISPENSE for one colony, resumed at its phase.

        Its well is the first free one of `destination` (claimed in the journal with the pick);
        DestinationFull goes up to end the run.
        """
        cid = pick.colony_id
        try:
            rec = self.journal.begin_pick(run_id, cid, destination=destination, wells=wells)
        except DestinationFull:
            raise
        except JournalError as exc:
            raise ColonyFailed("out_of_limits", str(exc)) from exc
        assert rec.target is not None and rec.slot is not None
        if rec.phase in ("pending", "approach"):
            self._check_syringe_empty(cid)
        tx, ty, _tz = rec.target
        agar = self.cfg.agar_z_m
        above = (tx, ty, agar + self.cfg.approach_height_m)
        sample = (tx, ty, agar - self.cfg.sample_depth_m)
        sx, sy, sz = slots[rec.slot]
        slot_above = (sx, sy, sz + self.cfg.approach_height_m)
        slot_pt = (sx, sy, sz)
        self.emit(
            "pick.colony.started", colony=cid, slot=rec.slot, destination=destination,
            well=rec.well, attempt=rec.attempts,
        )  # fmt: skip

        self._checkpoint()  # the last point the operator's pause stops at before this colony
        self._pause_deferred = True
        try:
            self._pick_down(run_id, rec, destination, above, sample, slot_above, slot_pt)
        finally:
            self._pause_deferred = False

    def _pick_down(
        self,
        run_id: str,
        rec: PickRecord,
        destination: str,
        above: tuple[float, float, float],
        sample: tuple[float, float, float],
        slot_above: tuple[float, float, float],
        slot_pt: tuple[float, float, float],
    ) -> None:
        """The motions of one colony, from its IK to the needle up over its well."""
        st = self.station
        cid = rec.colony_id
        assert rec.slot is not None
        t0 = time.perf_counter()
        sol = st.solve([above, sample, slot_above, slot_pt])
        compute = time.perf_counter() - t0
        self.journal.update_pick(run_id, cid, compute_s=compute, phase_time=("compute", compute))
        q_above, q_sample, q_slot_above, q_slot = (s.joints for s in sol)

        phase = rec.phase
        # an intent stored, its outcome not: the syringe tells whether the stroke happened
        if phase == "aspirating" and self._stroke_happened(rec, "aspirate"):
            reached = st.current_joints()
            tip = [float(v) for v in st.fk(reached, self.cfg.tip_link)[:3, 3]]
            self.journal.update_pick(
                run_id, cid, phase="sampled", joints_reached=arm_joints(reached),
                reached_point=tip,
            )  # fmt: skip
            self.emit("pick.sample.recovered", colony=cid, reached_point=tip)
            phase = "sampled"
        if phase in ("pending", "approach", "aspirating"):
            if phase == "pending":
                self.journal.update_pick(
                    run_id, cid, phase="approach", joints_sent=arm_joints(q_sample),
                    target=rec.target,
                )  # fmt: skip
                test_kill_point("approach.journalled")
            t0 = time.perf_counter()
            self._set_state("APPROACH")
            st.move(q_above)
            reached = st.move(q_sample)
            self.journal.update_pick(run_id, cid, phase_time=("approach", time.perf_counter() - t0))
            t0 = time.perf_counter()
            self._set_state("SAMPLE")
            self._stroke(run_id, cid, "aspirate")
            tip = [float(v) for v in st.fk(reached, self.cfg.tip_link)[:3, 3]]
            self.journal.update_pick(
                run_id, cid, phase="sampled", joints_reached=arm_joints(reached),
                reached_point=tip, phase_time=("sample", time.perf_counter() - t0),
            )  # fmt: skip
            test_kill_point("sampled")
            self.emit("pick.sample.completed", colony=cid, reached_point=tip)
            phase = "sampled"
        if phase == "dispensing" and self._stroke_happened(rec, "dispense"):
            self.journal.update_pick(run_id, cid, phase="dispensed")
            self.emit("pick.dispense.recovered", colony=cid, well=rec.well)
            phase = "dispensed"
        if phase in ("sampled", "dispensing"):
            t0 = time.perf_counter()
            if phase == "sampled":
                self._set_state("RETRACT")
                st.move(q_above)
                self.journal.update_pick(
                    run_id, cid, phase_time=("retract", time.perf_counter() - t0)
                )
                t0 = time.perf_counter()
            self._check_sample(cid)
            self._set_state("DISPENSE")
            st.move(q_slot_above)
            st.move(q_slot)
            self._stroke(run_id, cid, "dispense")
            self.journal.update_pick(
                run_id, cid, phase="dispensed", phase_time=("dispense", time.perf_counter() - t0)
            )
            test_kill_point("dispensed")
            phase = "dispensed"
        # dispensed: the needle comes up out of the well, and the pick is closed
        self._set_state("DISPENSE")
        st.move(q_slot_above)
        test_kill_point("lifted")
        self.journal.finish_pick(run_id, cid, "picked")
        test_kill_point("done")
        self.emit(
            "pick.colony.completed", colony=cid, slot=rec.slot, destination=destination,
            well=rec.well,
        )  # fmt: skip

    def _stroke(self, run_id: str, colony_id: int, action: str) -> None:
        """Journal the intent of `action` with the volume before it, then send the stroke.

        The intent (`aspirating` / `dispensing`) is written before the command leaves, so a
        crash at any point leaves either no intent (nothing sent) or one a resume can judge.
        """
        held = self._held_before(colony_id, action)
        boot = self.station.arm_boot()  # the firmware run that volume belongs to
        boot_s = None if boot is None else boot[0]
        test_kill_point(f"{action}.before_intent")
        if action == "aspirate":
            self.journal.update_pick(
                run_id, colony_id, phase="aspirating", held_before_ul=held, intent_boot_s=boot_s
            )
            volume = self.cfg.aspirate_ul
        else:
            self.journal.update_pick(
                run_id, colony_id, phase="dispensing", dispense_before_ul=held,
                intent_boot_s=boot_s,
            )  # fmt: skip
            volume = self.cfg.dispense_ul
        test_kill_point(f"{action}.intent")
        self.station.syringe(action, volume)
        test_kill_point(f"{action}.sent")

    def _check_syringe_empty(self, colony_id: int) -> None:
        """RunFault unless the syringe is empty before a colony's first stroke.

        A pick that failed after its aspirate (a fault on the way to its well) leaves its sample
        in the syringe: drawing the next colony on top of it would put two colonies in one well.
        The run waits in FAULT until the operator has emptied it (and resumes). The volume is
        read from an arm/state that arrived after this check began (one from before a fault's
        homing may predate the last stroke); with none, the stroke's own check decides. After a
        firmware reboot the run has not seen a person resume from, its 0 uL is the boot's, not
        an empty syringe: RunFault (`RunClient.check_boot`).
        """
        held = self.station.fresh_held_ul(time.monotonic())
        self.station.check_boot(colony_id, "empty-syringe check")
        if held is not None and held > 0.5 * self.cfg.aspirate_ul:
            raise RunFault(
                f"the syringe holds {held:.1f} uL (the sample of a pick that failed after its "
                f"aspirate) before colony {colony_id}: empty it, then resume"
            )

    def _check_sample(self, colony_id: int) -> None:
        """ColonyFailed when the syringe no longer holds the colony's sample, before its dispense.

        A firmware reboot (the arm service killed, the cable pulled: an Uno resets when its port
        is opened) drives the plunger home wherever the needle is, and the sample is gone. The
        colony is then failed, not dispensed: its well stays used (it is past `sampled`), and
        nothing is recorded as picked that no well holds. RunFault as `_held_before` when the
        volume is unknown or the firmware rebooted since the run last knew it.
        """
        held = self._held_before(colony_id, "dispense")
        if held < STROKE_DONE * self.cfg.dispense_ul:
            raise ColonyFailed(
                "sample_lost",
                f"the syringe holds {held:.1f} uL before the dispense of {self.cfg.dispense_ul:g} "
                "uL: the sample was lost (a firmware reboot empties it); the well is kept as used",
            )

    def _held_before(self, colony_id: int, action: str) -> float:
        """The syringe volume [uL] just before a stroke, to store with its intent.

        A stroke is never sent without it: were the orchestrator to crash before the stroke's
        reply, nothing else could tell whether it happened. RunFault when arm/state gives none,
        and when the firmware rebooted since the run last knew the syringe (`check_boot`).
        """
        held = self.station.held_ul()
        self.station.check_boot(colony_id, action)
        if held is None:
            raise RunFault(
                f"colony {colony_id}: the syringe volume is unknown (no arm/state); its {action} "
                "is not sent until it is"
            )
        return held

    def _stroke_happened(self, rec: PickRecord, action: str) -> bool:
        """Whether the `action` stroke whose intent a crashed orchestrator stored has happened.

        Judged from the volume stored with the intent and the arm's volume now (`stroke_done`:
        moved by 90 % of the stroke the right way: it happened; by 10 % or less: it did not, and
        is sent again; in between: unknown). An intent stored without a volume (a journal of
        schema 1 whose arm/state was missing) is taken as not happened, as before. RunFault
        when the arm is reachable but tells no volume: guessing could draw a colony twice or
        lose its sample; and when the arm's firmware run began after the pick did (a reboot
        since the intent's volume was read: the boot's 0 uL tells nothing about the stroke).
        """
        before = rec.held_before_ul if action == "aspirate" else rec.dispense_before_ul
        volume = self.cfg.aspirate_ul if action == "aspirate" else self.cfg.dispense_ul
        if before is None or before < 0:
            logger.warning(
                "colony %d: its %s intent has no volume; sending it again", rec.colony_id, action
            )
            return False
        # the intent's volume is of the firmware run it names: any other run (a reboot since)
        # tells nothing about the stroke. Equality only: booted_s is the arm host's clock.
        boot = self._fresh_boot()
        if boot is None and self.station.arm_names_boots() is False:
            pass  # an arm service older than booted_s: nothing to compare (as before it)
        elif boot is None:
            raise RunFault(
                f"colony {rec.colony_id}: cannot tell whether its {action} happened (no fresh "
                "arm/state of a connected arm names its firmware run); check the arm, then resume"
            )
        elif rec.intent_boot_s is not None:
            if boot[0] != rec.intent_boot_s:
                raise RunFault(reboot_message(rec.colony_id, action, boot[1]))
        elif rec.started_s is not None and boot[0] > rec.started_s:
            # an intent journalled before it named its firmware run: the older, same-host rule
            raise RunFault(reboot_message(rec.colony_id, action, boot[1]))
        done = self.station.stroke_done(action, before, volume)
        if done is None:
            raise RunFault(
                f"colony {rec.colony_id}: cannot tell whether its {action} happened (no syringe "
                "volume on arm/state, or a stroke stopped part-way); check the arm, then resume"
            )
        logger.info(
            "colony %d: its %s before the restart %s", rec.colony_id, action,
            "happened" if done else "did not happen; sending it",
        )  # fmt: skip
        return done

    def _fresh_boot(self) -> tuple[float, float] | None:
        """`arm_boot()`, waiting (PAUSED while the arm is missing) up to `FRESH_STATE_WAIT_S`."""
        deadline = time.monotonic() + FRESH_STATE_WAIT_S
        boot = self.station.arm_boot()
        while boot is None and time.monotonic() < deadline:
            if self.station.arm_names_boots() is False:
                return None  # connected, fresh, and it names no firmware runs
            if self.station.missing(["arm"]):
                self.need(["arm"])
                deadline = time.monotonic() + FRESH_STATE_WAIT_S
            time.sleep(0.05)
            boot = self.station.arm_boot()
        return boot

    def _after_fault_homing(self, run_id: str, colony_id: int) -> None:
        """Fail a colony that was mid-stroke when its run faulted, keeping its well.

        The homing of a fault's resume brings the plunger home (empty) too: an open intent can
        no longer be judged from the volume (`aspirating` would read as not done and be drawn
        twice) and a held sample is gone. So such a colony is failed, never stroked again; its
        well stays used where it may hold the sample (`WELL_HELD_PHASES`).
        """
        try:
            phase = self.journal.pick(run_id, colony_id).phase
        except JournalError:
            return
        if phase in ("aspirating", "sampled", "dispensing"):
            self._fail_colony(
                run_id, colony_id,
                f"device_fault: the run faulted with the pick {phase}; the homing after it emptied "
                "the syringe, so its stroke is not sent again",
            )  # fmt: skip

    def _fail_colony(self, run_id: str, colony_id: int, reason: str) -> None:
        try:
            self.journal.finish_pick(run_id, colony_id, "failed", reason)
        except JournalError:
            logger.exception("colony %d could not be marked failed", colony_id)
        self.emit("pick.colony.failed", colony=colony_id, reason=reason)

    # waiting --------------------------------------------------------------------------------------

    def _fault_wait(self, run_id: str, reason: str, colony: int | None) -> None:
        """FAULT until the operator resumes (the arm is homed first) or aborts."""
        self._resume_fault.clear()
        self._set_state("FAULT", reason)
        self.journal.set_run_state(run_id, "fault", reason)
        self.emit("run.fault.started", reason=reason, colony=colony)
        self._wait_until(self._resume_fault.is_set)
        self.journal.set_run_state(run_id, "running", f"resumed after: {reason}")
        with self._lock:
            self._set_state(self._resume_state)
        self.station.home()
        self.station.forget_boot()  # the person has looked: the arm's firmware run now is known
        self.emit("run.fault.completed")

    def _checkpoint(self) -> None:
        """Honour abort and shutdown between steps, and the operator's pause where the needle is up.

        During a colony's motions the pause waits for the colony to end (a few seconds of arm
        motion); a service going missing still pauses where it happens (`need`).
        """
        if self._closing.is_set():
            raise Closing()
        if self._abort.is_set():
            raise RunAborted()
        if self._pause.is_set() and not self._pause_deferred:
            self.paused("paused by the operator", lambda: not self._pause.is_set())

    def _wait_until(self, until: Callable[[], bool]) -> None:
        """Block until `until()` holds; woken when a service comes or goes, or the operator acts."""
        changed = self.station.changed
        with changed:
            while not until():
                if self._closing.is_set():
                    raise Closing()
                if self._abort.is_set():
                    raise RunAborted()
                changed.wait(timeout=0.2)

    def paused(self, reason: str, until: Callable[[], bool]) -> None:
        """Stay PAUSED with `reason` until `until()` holds (abort and shutdown still work)."""
        assert self._run_id is not None
        self._set_state("PAUSED", reason)
        self.journal.set_run_state(self._run_id, "paused", reason)
        self.emit("run.pause.completed", reason=reason)
        self._wait_until(until)
        with self._lock:
            self._set_state(self._resume_state)
        self.journal.set_run_state(self._run_id, "running")
        self.emit("run.resume.completed")

    def need(self, services: Sequence[str]) -> None:
        """Block (PAUSED) while one of `services` has no liveliness token."""
        self._checkpoint()
        missing = self.station.missing(services)
        if missing:
            self.paused(
                f"waiting for {', '.join(missing)} (no liveliness token)",
                lambda: not self.station.missing(services),
            )

    def sleep(self, seconds: float) -> None:
        """Sleep `seconds` in steps, honouring abort, shutdown and pause."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._checkpoint()
            time.sleep(min(0.05, max(0.0, end - time.monotonic())))
