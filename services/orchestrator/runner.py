"""The picking state machine of one station.

IDLE -> HOVER -> CAPTURE -> SEGMENT -> PLAN -> for each target (APPROACH -> SAMPLE -> RETRACT ->
DISPENSE) -> DONE, with PAUSED and FAULT from anywhere.

`Orchestrator` drives one run at a time on its own thread and talks to the other services only
over Zenoh (`colonypick.services.common.bus.call`). Every step is written to the journal before
and after its
motion, so a restarted orchestrator resumes where the last one stopped (see `journal.py`).

Failure handling, never silent (each is an event and, for a colony, a reason in the journal):

- a needed service without its liveliness token, or a call that gets no reply: PAUSED with the
  reason, the step is retried when the service is back;
- `busy` / `not_ready` replies: retried after `retry_wait_s` (PAUSED after a few);
- `unreachable`, `out_of_limits`, `invalid_request`, `internal` for a colony: that colony is marked
  failed with the reason and the run goes on;
- `device_fault`: the colony is marked failed, the run goes to FAULT and waits for `resume` (which
  homes the arm) or `abort`;
- a frame that does not decode: captured again up to `capture_retries` times, then FAULT.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel

from colonypick.schemas.arm import (
    ArmState,
    HomeRequest,
    JointsReply,
    MoveReply,
    MoveRequest,
    SyringeReply,
    SyringeRequest,
)
from colonypick.schemas.camera import CameraIntrinsics, CaptureRequest, FrameHeader
from colonypick.schemas.common import ErrorCode, ErrorReply, Point3
from colonypick.schemas.ik import Approach, FKReply, FKRequest, IKSolution, SolveReply, SolveRequest
from colonypick.schemas.keys import Keys, parse_alive
from colonypick.schemas.orchestrator import (
    ControlRequest,
    Counts,
    Event,
    RunReply,
    RunRequest,
    State,
    StatusReply,
)
from colonypick.schemas.vision import SegmentReply, SegmentRequest
from colonypick.services.common.bus import (
    CallError,
    CallTimeout,
    Latest,
    NoReply,
    RemoteError,
    ServiceError,
    call,
    call_blob,
)
from colonypick.services.common.geometry import GeometryError, HandEyeCorrection, PinholeCamera
from colonypick.services.orchestrator.config import DestinationConfig, OrchestratorConfig
from colonypick.services.orchestrator.journal import (
    DetectionRecord,
    Journal,
    JournalError,
    PickRecord,
)
from colonypick.services.orchestrator.planner import Candidate, plan_picks

logger = logging.getLogger(__name__)

Rep = TypeVar("Rep", bound=BaseModel)

END_MESSAGE = "nothing found: all samples collected"
PLUNGER_JOINTS = ("syringe_plunger",)
_RETRYABLE = ("busy", "not_ready")


class RunAborted(Exception):
    """The operator aborted the run."""


class ColonyFailed(Exception):
    """The colony cannot be picked; the run goes on. `code` is the error class."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class DeviceFault(Exception):
    """The arm reported a device fault."""


class RunFault(Exception):
    """The run cannot go on without the operator (FAULT)."""


def new_run_id() -> str:
    """A sortable, unique run id: `YYYYmmdd-HHMMSS-xxxxxx`."""
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + "-" + uuid.uuid4().hex[:6]


def arm_joints(joints: dict[str, float]) -> dict[str, float]:
    """The joints of a solution that the arm should move (the plunger is left alone)."""
    return {k: v for k, v in joints.items() if k not in PLUNGER_JOINTS}


class Orchestrator:
    """The state machine of one station.

    Args:
        session: an open Zenoh session.
        cfg: the orchestrator config.
        journal: the station's journal.
        publish: called with every lifecycle event (the service publishes it on
            orchestrator/events).
    """

    def __init__(
        self,
        session: Any,
        cfg: OrchestratorConfig,
        journal: Journal,
        publish: Callable[[Event], None] | None = None,
    ) -> None:
        self.session = session
        self.cfg = cfg
        self.journal = journal
        self.keys = Keys(cfg.bus.station)
        self._publish = publish
        self._lock = threading.RLock()
        self._state: State = "IDLE"
        self._resume_state: State = "IDLE"
        self._run_id: str | None = None
        self._colony: int | None = None
        self._reason: str | None = None
        self._thread: threading.Thread | None = None
        self._pause = threading.Event()
        self._abort = threading.Event()
        self._resume_fault = threading.Event()
        self._closing = threading.Event()
        self._alive: set[str] = set()
        self._alive_changed = threading.Condition(self._lock)
        self._joints: dict[str, float] = {}
        self._alive_sub = session.liveliness().declare_subscriber(
            self.keys.alive_all, self._on_alive, history=True
        )
        self._arm_state = Latest(session, self.keys.arm_state, ArmState)
        # the syringe volume the last stroke's reply gave, and when (monotonic); forgotten when
        # the arm service goes or is homed (its firmware may have restarted)
        self._last_held_ul: float | None = None
        self._last_held_t = 0.0
        self._query_alive()

    # liveliness -----------------------------------------------------------------------------------

    def _on_alive(self, sample: Any) -> None:
        parsed = parse_alive(str(sample.key_expr))
        if parsed is None:
            return
        name = parsed[1]
        gone = str(sample.kind).upper().endswith("DELETE")
        with self._lock:
            if gone:
                self._alive.discard(name)
                if name == "arm":
                    self._last_held_ul = None
            else:
                self._alive.add(name)
            self._alive_changed.notify_all()
        logger.info("service %s %s", name, "lost" if gone else "alive")

    def _query_alive(self) -> None:
        try:
            for reply in self.session.liveliness().get(self.keys.alive_all, timeout=1.0):
                if reply.ok is not None:
                    parsed = parse_alive(str(reply.ok.key_expr))
                    if parsed:
                        with self._lock:
                            self._alive.add(parsed[1])
        except Exception:  # the subscriber's history covers it
            logger.debug("liveliness query failed", exc_info=True)

    def missing(self, services: Sequence[str] | None = None) -> list[str]:
        """Needed services (or `services`) that have no liveliness token now."""
        want = self.cfg.needed_services if services is None else services
        with self._lock:
            return [s for s in want if s not in self._alive]

    # state ----------------------------------------------------------------------------------------

    def _set_state(self, state: State, reason: str | None = None) -> None:
        with self._lock:
            self._state = state
            if state not in ("PAUSED", "FAULT"):
                self._resume_state = state
            self._reason = reason

    def _event(self, event: str, **details: Any) -> None:
        with self._lock:
            ev = Event(
                stamp=time.time(),
                run_id=self._run_id,
                event=event,
                state=self._state,
                details=details,
            )
        log = logger.warning if event.endswith(".failed") else logger.info
        log("%s %s", event, details or "")
        if self._publish is not None:
            try:
                self._publish(ev)
            except Exception:
                logger.exception("could not publish %s", event)

    def status(self) -> StatusReply:
        """Where the run is (`orchestrator/status`)."""
        with self._lock:
            run_id, state, colony, reason = self._run_id, self._state, self._colony, self._reason
        counts = Counts()
        if run_id is not None:
            c = self.journal.counts(run_id)
            counts = Counts(
                found=c["found"],
                pickable=c["pickable"],
                picked=c["picked"],
                failed=c["failed"],
                remaining=c["remaining"] if c["planned"] else c["pickable"],
            )
            if reason is None and state == "DONE":
                reason = self.journal.run(run_id).message
        return StatusReply(
            state=state,
            run_id=run_id,
            current_colony=colony,
            counts=counts,
            reason=reason,
            missing_services=self.missing(),
        )

    def busy(self) -> bool:
        """Whether a run thread is working."""
        return self._thread is not None and self._thread.is_alive()

    # control --------------------------------------------------------------------------------------

    def start_run(self, req: RunRequest) -> RunReply:
        """Start a new run, or resume the unfinished one of this station."""
        with self._lock:
            if self.busy():
                raise ServiceError(
                    "busy", f"run {self._run_id} is in progress", {"run_id": self._run_id}
                )
            unfinished = self.journal.unfinished_run(self.cfg.bus.station)
            if unfinished is not None:
                self._launch(unfinished.run_id)
                return RunReply(run_id=unfinished.run_id, state=self._state, resumed=True)
            run_id = new_run_id()
            self.journal.create_run(run_id, self.cfg.bus.station, req.model_dump(mode="json"))
            self._launch(run_id)
            return RunReply(run_id=run_id, state=self._state, resumed=False)

    def resume_unfinished(self) -> str | None:
        """Resume the station's unfinished run from the journal (at start-up); its id or None."""
        run = self.journal.unfinished_run(self.cfg.bus.station)
        if run is None:
            return None
        logger.info("resuming run %s from the journal (state %s)", run.run_id, run.state)
        with self._lock:
            self._launch(run.run_id)
        return run.run_id

    def control(self, req: ControlRequest) -> StatusReply:
        """Pause, resume or abort the current run."""
        if req.action == "pause":
            if not self.busy():
                raise ServiceError("not_ready", "no run in progress to pause")
            self._pause.set()
            self._event("run.pause.started")
        elif req.action == "resume":
            self._pause.clear()
            self._resume_fault.set()
            with self._lock:
                self._alive_changed.notify_all()
            if not self.busy() and self.journal.unfinished_run(self.cfg.bus.station) is not None:
                self.resume_unfinished()
            self._event("run.resume.completed")
        else:
            if not self.busy():
                raise ServiceError("not_ready", "no run in progress to abort")
            self._abort.set()
            with self._lock:
                self._alive_changed.notify_all()
            self._event("run.abort.started")
        return self.status()

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the run thread (the run stays unfinished in the journal) and undeclare."""
        self._closing.set()
        with self._lock:
            self._alive_changed.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
        try:
            self._alive_sub.undeclare()
        except Exception:
            logger.debug("liveliness subscriber already undeclared")
        self._arm_state.close()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for the run thread to end; True if it did."""
        if self._thread is None:
            return True
        self._thread.join(timeout=timeout_s)
        return not self._thread.is_alive()

    def _launch(self, run_id: str) -> None:
        self._pause.clear()
        self._abort.clear()
        self._resume_fault.clear()
        self._run_id = run_id
        self._colony = None
        self._set_state("IDLE")
        self._thread = threading.Thread(
            target=self._run_thread, args=(run_id,), name=f"run:{run_id}", daemon=True
        )
        self._thread.start()

    # waiting --------------------------------------------------------------------------------------

    def _checkpoint(self) -> None:
        """Honour abort, shutdown and operator pause between steps."""
        if self._closing.is_set():
            raise _Closing()
        if self._abort.is_set():
            raise RunAborted()
        if self._pause.is_set():
            self._paused("paused by the operator", lambda: not self._pause.is_set())

    def _paused(self, reason: str, until: Callable[[], bool]) -> None:
        """Stay PAUSED with `reason` until `until()` holds (abort and shutdown still work)."""
        assert self._run_id is not None
        self._set_state("PAUSED", reason)
        self.journal.set_run_state(self._run_id, "paused", reason)
        self._event("run.pause.completed", reason=reason)
        with self._lock:
            while not until():
                if self._closing.is_set():
                    raise _Closing()
                if self._abort.is_set():
                    raise RunAborted()
                self._alive_changed.wait(timeout=0.2)
        self._set_state(self._resume_state)
        self.journal.set_run_state(self._run_id, "running")
        self._event("run.resume.completed")

    def _need(self, services: Sequence[str]) -> None:
        """Block (PAUSED) while one of `services` has no liveliness token."""
        self._checkpoint()
        missing = self.missing(services)
        if missing:
            self._paused(
                f"waiting for {', '.join(missing)} (no liveliness token)",
                lambda: not self.missing(services),
            )

    def _call(
        self,
        service: str,
        key: str,
        request: BaseModel,
        reply_type: type[Rep],
        timeout_s: float,
        blob: bytes | None = None,
        with_blob: bool = False,
        done: Callable[[], Any] | None = None,
    ) -> Any:
        """Call `key` until it answers: waits for the service, retries transient failures.

        Returns the reply (or `(reply, bytes)` with `with_blob`). Raises `RemoteError` for a
        typed error that is not transient. `done`: for a command that must not run twice, asked
        after a call went unanswered; a reply from it means the command took effect, and it is
        returned instead of sending the command again.
        """
        transient = 0
        while True:
            self._need([service])
            try:
                if with_blob or blob is not None:
                    return call_blob(self.session, key, request, reply_type, timeout_s, blob=blob)
                return call(self.session, key, request, reply_type, timeout_s)
            except RemoteError as exc:
                if exc.code not in _RETRYABLE:
                    raise
                transient += 1
                what = f"{service} answered {exc.code}: {exc.error.message}"
            except (NoReply, CallTimeout) as exc:
                if done is not None and (rep := done()) is not None:
                    return rep
                transient += 1
                what = f"{service} did not answer: {exc}"
            except CallError as exc:  # a reply that does not match the schema
                raise RemoteError(
                    key, _error("internal", f"bad reply from {service}: {exc}")
                ) from exc
            self._event(f"{service}.call.failed", key=key, error=what, attempt=transient)
            if transient >= 3:
                until = time.monotonic() + self.cfg.retry_wait_s
                self._paused(what, lambda t=until: time.monotonic() >= t)  # type: ignore[misc]
            else:
                self._sleep(self.cfg.retry_wait_s)

    def _sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._checkpoint()
            time.sleep(min(0.05, max(0.0, end - time.monotonic())))

    # the service calls ----------------------------------------------------------------------------

    def _move(self, joints: dict[str, float]) -> dict[str, float]:
        """Move the arm (wait=true); returns the joints the firmware reached [rad]."""
        target = arm_joints(joints)
        req = MoveRequest(joints=target, wait=True, timeout_s=self.cfg.move_timeout_s)
        self._event("arm.move.started", joints=target)
        try:
            rep: MoveReply = self._call(
                "arm", self.keys.arm_move, req, MoveReply, self.cfg.move_timeout_s + 5.0
            )
        except RemoteError as exc:
            self._event("arm.move.failed", code=exc.code, error=exc.error.message)
            if exc.code == "device_fault":
                raise DeviceFault(f"arm/move: {exc.error.message}") from exc
            raise ColonyFailed(exc.code, f"arm/move: {exc.error.message}") from exc
        reached = dict(rep.reached or rep.commanded)
        self._joints.update(reached)
        self._event("arm.move.completed", reached=reached, elapsed_s=rep.elapsed_s)
        return reached

    def _syringe(self, action: str, volume_ul: float) -> SyringeReply:
        req = SyringeRequest(
            action=action,
            volume_ul=volume_ul,
            timeout_s=self.cfg.move_timeout_s,
        )
        self._event(f"arm.{action}.started", volume_ul=volume_ul)
        before = self._held_ul()

        def done() -> SyringeReply | None:
            # the reply was lost, not necessarily the stroke: never draw or push twice
            if not self._stroke_done(action, before, volume_ul):
                return None
            latest = self._arm_state.get(max_age_s=2.0)
            held = float(latest[0].held_ul) if latest is not None else 0.0
            self._event(f"arm.{action}.recovered", held_ul=held)
            return SyringeReply(plunger_m=float("nan"), held_ul=held, elapsed_s=0.0)

        try:
            rep: SyringeReply = self._call(
                "arm", self.keys.arm_syringe, req, SyringeReply, self.cfg.move_timeout_s + 5.0,
                done=done,
            )
        except RemoteError as exc:
            self._event(f"arm.{action}.failed", code=exc.code, error=exc.error.message)
            if exc.code == "device_fault":
                raise DeviceFault(f"arm/syringe: {exc.error.message}") from exc
            raise ColonyFailed(exc.code, f"arm/syringe: {exc.error.message}") from exc
        self._last_held_ul, self._last_held_t = rep.held_ul, time.monotonic()
        self._event(f"arm.{action}.completed", held_ul=rep.held_ul)
        return rep

    def _solve(self, points: Sequence[Sequence[float]], tip: str | None = None) -> list[IKSolution]:
        """IK for each point (x, y, z) [m, base], syringe pointing down, near the current joints."""
        req = SolveRequest(
            targets=[Point3(x=p[0], y=p[1], z=p[2]) for p in points],
            tip=tip,
            tolerance_m=self.cfg.ik_tolerance_m,
            approach=Approach(axis_down=True, tolerance_rad=self.cfg.axis_tolerance_rad),
            near=arm_joints(self._current_joints()) or None,
            allow_partial=True,
        )
        try:
            rep: SolveReply = self._call(
                "ik", self.keys.ik_solve, req, SolveReply, self.cfg.call_timeout_s
            )
        except RemoteError as exc:
            raise ColonyFailed(exc.code, f"ik/solve: {exc.error.message}") from exc
        out: list[IKSolution] = []
        for p, r in zip(points, rep.results, strict=True):
            if r.solution is None:
                msg = r.error.message if r.error else "no solution"
                code = r.error.code if r.error else "unreachable"
                raise ColonyFailed(code, f"({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m: {msg}")
            out.append(r.solution)
        return out

    def _fk(self, joints: dict[str, float], link: str) -> np.ndarray:
        """Pose base_T_link (4, 4) at `joints` from ik/fk."""
        try:
            rep: FKReply = self._call(
                "ik",
                self.keys.ik_fk,
                FKRequest(joints=joints, links=[link]),
                FKReply,
                self.cfg.call_timeout_s,
            )
        except RemoteError as exc:
            raise ColonyFailed(exc.code, f"ik/fk: {exc.error.message}") from exc
        return np.asarray(rep.poses[link].matrix, dtype=float)

    def _current_joints(self) -> dict[str, float]:
        latest = self._arm_state.get(max_age_s=2.0)
        if latest is not None:
            state: ArmState = latest[0]
            return dict(state.joints)
        return dict(self._joints)

    def _held_ul(self) -> float | None:
        """The syringe volume now [uL], None when it is not known.

        As arm/state reports it, unless the last stroke's reply is newer than that report
        (arm/state may still show the volume from before the stroke); a report that came later
        wins, so a syringe moved by some other client since is seen.
        """
        latest = self._arm_state.get(max_age_s=2.0)
        at = self._arm_state.received_at()
        if self._last_held_ul is not None and (latest is None or at is None
                                               or at <= self._last_held_t + 0.2):
            return self._last_held_ul
        return None if latest is None else float(latest[0].held_ul)

    def _stroke_done(self, action: str, before_ul: float | None, volume_ul: float) -> bool | None:
        """Whether a syringe stroke sent when it held `before_ul` has happened.

        It has when the volume moved by half the stroke or more the right way, once the plunger
        is at rest (it finishes a stroke begun before a crash). None when that cannot be told
        (no volume stored, no fresh arm/state).
        """
        if before_ul is None or before_ul < 0:
            return None
        deadline = time.monotonic() + min(self.cfg.move_timeout_s, 10.0)
        while True:
            latest = self._arm_state.get(max_age_s=2.0)
            if latest is not None and not latest[0].moving:
                moved = (float(latest[0].held_ul) - before_ul) * (1 if action == "aspirate" else -1)
                return moved >= 0.5 * volume_ul
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.1)

    def _aspirated(self, rec: PickRecord) -> bool:
        """Whether the aspirate sent before a crash happened.

        False when that cannot be told: then it is redone, as a pick that crashed before its
        sample is.
        """
        done = self._stroke_done("aspirate", rec.held_before_ul, self.cfg.aspirate_ul)
        if done is None:
            logger.warning("colony %d: cannot tell whether its aspirate happened; redoing it",
                           rec.colony_id)
        return bool(done)

    # the run --------------------------------------------------------------------------------------

    def _run_thread(self, run_id: str) -> None:
        try:
            self.journal.set_run_state(run_id, "running")
            self._event("run.start.started")
            while True:
                try:
                    if not self.journal.is_planned(run_id):
                        self._prepare(run_id)
                    self._pick_all(run_id)
                    break
                except RunFault as exc:
                    self._fault_wait(run_id, str(exc), None)
                except DeviceFault as exc:
                    self._fault_wait(run_id, f"device_fault: {exc}", None)
            self._colony = None
            self.journal.set_run_state(run_id, "done", END_MESSAGE)
            self._set_state("DONE", END_MESSAGE)
            self._event(
                "run.start.completed", message=END_MESSAGE, counts=self.journal.counts(run_id)
            )
        except RunAborted:
            for p in self.journal.picks(run_id):
                if p.outcome is None:
                    self.journal.finish_pick(run_id, p.colony_id, "skipped", "aborted")
            self.journal.set_run_state(run_id, "aborted", "aborted by the operator")
            self._set_state("IDLE", "aborted by the operator")
            self._event("run.abort.completed")
        except _Closing:
            logger.info("run %s left unfinished for the next start", run_id)
        except Exception as exc:
            logger.exception("run %s failed", run_id)
            reason = f"internal: {type(exc).__name__}: {exc}"
            self.journal.set_run_state(run_id, "fault", reason)
            self._set_state("FAULT", reason)
            self._event("run.start.failed", error=reason)

    def _prepare(self, run_id: str) -> None:
        """HOVER -> CAPTURE -> SEGMENT -> PLAN: the journal gets detections and the pick list."""
        run = self.journal.run(run_id)
        request = RunRequest.model_validate(run.request)
        attempt = 0
        while True:
            attempt += 1
            t0 = time.perf_counter()
            self._set_state("HOVER")
            hover = self._hover()
            self.journal.add_run_phase_time(run_id, "hover", time.perf_counter() - t0)
            t0 = time.perf_counter()
            self._set_state("CAPTURE")
            header, image, decoded = self._capture(run_id)
            self.journal.add_run_phase_time(run_id, "capture", time.perf_counter() - t0)
            if decoded is None:
                if attempt >= self.cfg.capture_retries:
                    self._fault_wait(run_id, "camera frames do not decode", None)
                    attempt = 0
                continue
            t0 = time.perf_counter()
            self._set_state("SEGMENT")
            seg = self._segment(image, header, request)
            self.journal.add_run_phase_time(run_id, "segment", time.perf_counter() - t0)
            if seg is None:
                if attempt >= self.cfg.capture_retries:
                    self._fault_wait(run_id, "vision cannot read the camera frames", None)
                    attempt = 0
                continue
            break
        t0 = time.perf_counter()
        self._set_state("PLAN")
        self._plan(run_id, request, hover if header.joints is None else header.joints, header, seg)
        self.journal.add_run_phase_time(run_id, "plan", time.perf_counter() - t0)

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
                joints = self._solve([tuple(goal)])[0].joints
            except ColonyFailed as exc:
                raise RunFault(f"no hover pose over the plate: {exc}") from exc
            cam = self._fk(joints, self.cfg.camera_link)[:3, 3]
            err = want - cam
            if float(np.linalg.norm(err)) < 1e-3:
                break
            goal = goal + err
        return joints

    def _hover(self) -> dict[str, float]:
        self._need(["arm"])
        joints = self.hover_joints()
        self._event("run.hover.started", joints=joints)
        try:
            reached = self._move(joints)
        except ColonyFailed as exc:
            raise RunFault(f"cannot reach the hover pose: {exc}") from exc
        self._event("run.hover.completed", reached=reached)
        return reached

    def _capture(self, run_id: str) -> tuple[FrameHeader, bytes, np.ndarray | None]:
        import cv2

        self._event("camera.capture.started")
        try:
            header, image = self._call(
                "camera",
                self.keys.camera_capture,
                CaptureRequest(encoding="image/png"),
                FrameHeader,
                self.cfg.call_timeout_s,
                with_blob=True,
            )
        except RemoteError as exc:
            self._event("camera.capture.failed", code=exc.code, error=exc.error.message)
            if exc.code == "device_fault":
                raise RunFault(f"camera: {exc.error.message}") from exc
            return _placeholder_header(), b"", None
        data = image or b""
        decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
        if decoded is None or decoded.shape[:2] != (header.height, header.width):
            self._event(
                "camera.capture.failed",
                error="frame does not decode" if decoded is None else "frame size differs",
                bytes=len(data),
            )
            return header, data, None
        ext = "png" if header.encoding == "image/png" else "jpg"
        folder = Path(self.cfg.runs_dir) / run_id
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"capture.{ext}"
        path.write_bytes(data)
        joints = header.joints or self._current_joints()
        self.journal.set_capture(
            run_id, str(path), joints, {"header": header.model_dump(mode="json")}
        )
        self._event("camera.capture.completed", seq=header.seq, path=str(path))
        return header, data, decoded

    def _segment(
        self, image: bytes, header: FrameHeader, request: RunRequest
    ) -> SegmentReply | None:
        self._event("vision.segment.started")
        try:
            seg, _mask = self._call(
                "vision",
                self.keys.vision_segment,
                SegmentRequest(strategy=request.strategy),
                SegmentReply,
                self.cfg.segment_timeout_s,
                blob=image,
            )
        except RemoteError as exc:
            self._event("vision.segment.failed", code=exc.code, error=exc.error.message)
            if exc.code == "invalid_request":
                return None  # the image: capture again
            raise RunFault(f"vision/segment: {exc.code}: {exc.error.message}") from exc
        self._event(
            "vision.segment.completed", found=len(seg.colonies), pickable=seg.n_pickable,
            model=seg.model, total_ms=seg.timing.total_ms,
        )  # fmt: skip
        return seg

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
        base_t_cam = self._fk(hover_joints, self.cfg.camera_link)
        if self.cfg.hand_eye:
            base_t_cam = HandEyeCorrection.from_dict(self.cfg.hand_eye).apply(base_t_cam)
        run = self.journal.run(run_id)
        info = dict(run.camera_info or {})
        info["base_t_camera"] = base_t_cam.tolist()
        info["intrinsics"] = cam.to_intrinsics().model_dump(mode="json")
        self.journal.set_capture(run_id, run.image_path or "", hover_joints, info)
        dets: list[DetectionRecord] = []
        cands: list[Candidate] = []
        for c in seg.colonies:
            target: list[float] | None = None
            reason = c.reject_reason
            try:
                p = cam.backproject_to_height([[c.pick.u, c.pick.v]], base_t_cam, self.cfg.agar_z_m)
                target = [float(v) for v in p[0]]
            except GeometryError as exc:
                reason = reason or f"no point on the agar: {exc}"
            pickable = c.pickable and target is not None
            dets.append(
                DetectionRecord(
                    colony_id=c.id, pick_u=c.pick.u, pick_v=c.pick.v, pickable=pickable,
                    centroid_u=c.centroid.u, centroid_v=c.centroid.v, area_px=c.area_px,
                    bbox=[float(b) for b in c.bbox], score=c.score,
                    reason=None if pickable else (reason or "not pickable"), target=target,
                )
            )  # fmt: skip
            cands.append(
                Candidate(c.id, tuple(target) if target else None, pickable, reason)  # type: ignore[arg-type]
            )
        self.journal.add_detections(run_id, dets)
        dest = self._destination(request)
        start = self.cfg.plate_center_m
        plan = plan_picks(cands, start, dest.points(), request.max_colonies)
        self.journal.plan(run_id, plan.order)
        self._event(
            "run.plan.completed", planned=len(plan.order), excluded=plan.excluded,
            travel_m=plan.travel_m,
        )  # fmt: skip

    def _destination(self, request: RunRequest) -> DestinationConfig:
        dest = self.cfg.destination
        if request.destination is not None and request.destination != dest.kind:
            dest = dest.model_copy(update={"kind": request.destination, "slots": None})
        return dest

    def _pick_all(self, run_id: str) -> None:
        request = RunRequest.model_validate(self.journal.run(run_id).request)
        slots = self._destination(request).points()
        while True:
            self._checkpoint()
            pick = self.journal.next_pick(run_id)
            if pick is None:
                return
            self._colony = pick.colony_id
            try:
                self._pick_one(run_id, pick, slots)
            except ColonyFailed as exc:
                self._fail_colony(run_id, pick.colony_id, f"{exc.code}: {exc.message}")
            except DeviceFault as exc:
                reason = f"device_fault: {exc}"
                self._fail_colony(run_id, pick.colony_id, reason)
                self._fault_wait(run_id, reason, pick.colony_id)
            except RunFault as exc:
                self._fault_wait(run_id, str(exc), pick.colony_id)

    def _fail_colony(self, run_id: str, colony_id: int, reason: str) -> None:
        try:
            self.journal.finish_pick(run_id, colony_id, "failed", reason)
        except JournalError:
            logger.exception("colony %d could not be marked failed", colony_id)
        self._event("pick.colony.failed", colony=colony_id, reason=reason)

    def _fault_wait(self, run_id: str, reason: str, colony: int | None) -> None:
        """FAULT until the operator resumes (the arm is homed first) or aborts."""
        self._resume_fault.clear()
        self._set_state("FAULT", reason)
        self.journal.set_run_state(run_id, "fault", reason)
        self._event("run.fault.started", reason=reason, colony=colony)
        with self._lock:
            while not self._resume_fault.is_set():
                if self._closing.is_set():
                    raise _Closing()
                if self._abort.is_set():
                    raise RunAborted()
                self._alive_changed.wait(timeout=0.2)
        self.journal.set_run_state(run_id, "running", f"resumed after: {reason}")
        self._set_state(self._resume_state)
        self._last_held_ul = None
        try:
            self._call(
                "arm",
                self.keys.arm_home,
                HomeRequest(timeout_s=self.cfg.move_timeout_s),
                JointsReply,
                self.cfg.move_timeout_s + 5.0,
            )
        except RemoteError as exc:
            self._event("arm.home.failed", code=exc.code, error=exc.error.message)
        self._event("run.fault.completed")

    def _pick_one(
        self, run_id: str, pick: PickRecord, slots: list[tuple[float, float, float]]
    ) -> None:
        cid = pick.colony_id
        try:
            rec = self.journal.begin_pick(run_id, cid, n_slots=len(slots))
        except JournalError as exc:
            raise ColonyFailed("out_of_limits", str(exc)) from exc
        assert rec.target is not None and rec.slot is not None
        tx, ty, _tz = rec.target
        agar = self.cfg.agar_z_m
        above = (tx, ty, agar + self.cfg.approach_height_m)
        sample = (tx, ty, agar - self.cfg.sample_depth_m)
        sx, sy, sz = slots[rec.slot]
        slot_above = (sx, sy, sz + self.cfg.approach_height_m)
        slot_pt = (sx, sy, sz)
        self._event("pick.colony.started", colony=cid, slot=rec.slot, attempt=rec.attempts)

        t0 = time.perf_counter()
        sol = self._solve([above, sample, slot_above, slot_pt])
        compute = time.perf_counter() - t0
        self.journal.update_pick(run_id, cid, compute_s=compute, phase_time=("compute", compute))
        q_above, q_sample, q_slot_above, q_slot = (s.joints for s in sol)

        if rec.phase == "aspirate" and self._aspirated(rec):
            # crashed between the aspirate command and its journal entry, and the syringe
            # shows it happened: the colony is sampled, where the arm still is
            reached = self._current_joints()
            tip = self._fk(reached, self.cfg.tip_link)[:3, 3]
            self.journal.update_pick(
                run_id, cid, phase="sampled", joints_reached=arm_joints(reached),
                reached_point=[float(v) for v in tip],
            )  # fmt: skip
            self._event("pick.sample.recovered", colony=cid, reached_point=[float(v) for v in tip])
        elif rec.phase in ("pending", "approach", "aspirate"):
            if rec.phase != "aspirate":
                self.journal.update_pick(
                    run_id, cid, phase="approach", joints_sent=arm_joints(q_sample),
                    target=rec.target,
                )  # fmt: skip
            t0 = time.perf_counter()
            self._set_state("APPROACH")
            self._checkpoint()
            self._move(q_above)
            reached = self._move(q_sample)
            self.journal.update_pick(run_id, cid, phase_time=("approach", time.perf_counter() - t0))
            t0 = time.perf_counter()
            self._set_state("SAMPLE")
            held = self._held_ul()
            self.journal.update_pick(
                run_id, cid, phase="aspirate", held_before_ul=-1.0 if held is None else held
            )
            self._syringe("aspirate", self.cfg.aspirate_ul)
            tip = self._fk(reached, self.cfg.tip_link)[:3, 3]
            self.journal.update_pick(
                run_id, cid, phase="sampled", joints_reached=arm_joints(reached),
                reached_point=[float(v) for v in tip],
                phase_time=("sample", time.perf_counter() - t0),
            )  # fmt: skip
            self._event("pick.sample.completed", colony=cid, reached_point=[float(v) for v in tip])
        t0 = time.perf_counter()
        self._set_state("RETRACT")
        self._move(q_above)
        self.journal.update_pick(run_id, cid, phase_time=("retract", time.perf_counter() - t0))
        t0 = time.perf_counter()
        self._set_state("DISPENSE")
        self._move(q_slot_above)
        self._move(q_slot)
        self._syringe("dispense", self.cfg.dispense_ul)
        self._move(q_slot_above)
        self.journal.update_pick(run_id, cid, phase_time=("dispense", time.perf_counter() - t0))
        self.journal.finish_pick(run_id, cid, "picked")
        self._event("pick.colony.completed", colony=cid, slot=rec.slot)


class _Closing(Exception):
    """The orchestrator is shutting down; the run stays unfinished."""


def _error(code: ErrorCode, message: str) -> Any:
    return ErrorReply(code=code, message=message)


def _placeholder_header() -> FrameHeader:
    return FrameHeader(seq=-1, stamp=0.0, width=1, height=1, encoding="image/png", source="sim")


def angle_deg(rad: float) -> float:
    """Radians to degrees, for display."""
    return rad * 180.0 / math.pi
