"""The orchestrator's client of the station's other services: camera, vision, ik and arm.

It knows which services are alive (their liveliness tokens), what the arm last reported
(arm/state), and makes the typed calls. Every call goes through one path, `StationClient.request`,
which holds the whole failure policy:

- a service without its liveliness token, or a call that gets no reply: the run waits (PAUSED
  with the reason, through `Waits`) and the call is sent again when the service is back;
- `busy` (the service's queue is full: a vision worker shared by several stations): sent again
  after a short backoff (the reply's `retry_after_s` hint, doubling, at most `retry_wait_s`) for as
  long as the endpoint's timeout; no event, no pause, the colony does not fail. A service busy for
  longer than that counts as one transient failure, as below;
- `busy` past that and `not_ready` replies: sent again after `retry_wait_s` (PAUSED after a few);
- any other typed error (and a reply that does not match its schema, as `internal`) is never
  sent again: it becomes the failure its endpoint's policy names (`ColonyFailed`, `DeviceFault`,
  `RunFault` or `Retake`) after a `<event>.failed` event.

The per-endpoint methods (`move`, `syringe`, `home`, `solve`, `fk`, `capture`, `segment`) build
the request, call `request` and read the reply. An endpoint's key, models and bytes are its row of
the endpoint table (`colonypick.schemas.endpoints`); the client's `Endpoint` adds only its policy.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from pydantic import BaseModel

from colonypick.schemas import endpoints as contract
from colonypick.schemas.arm import (
    ArmState,
    HomeRequest,
    MoveReply,
    MoveRequest,
    SyringeReply,
    SyringeRequest,
)
from colonypick.schemas.camera import CaptureRequest, FrameHeader
from colonypick.schemas.common import ErrorReply, Point3
from colonypick.schemas.ik import Approach, FKReply, FKRequest, IKSolution, SolveReply, SolveRequest
from colonypick.schemas.keys import Keys, parse_alive
from colonypick.schemas.keys import key as key_expr
from colonypick.schemas.vision import PickStrategy, SegmentReply, SegmentRequest
from colonypick.services.common.bus import (
    CallError,
    CallTimeout,
    Latest,
    NoReply,
    RemoteError,
    call_blob,
    call_endpoint,
)
from colonypick.services.orchestrator.config import OrchestratorConfig

logger = logging.getLogger(__name__)

PLUNGER_JOINTS = ("syringe_plunger",)
RETRYABLE = ("busy", "not_ready")
# transient failures in a row after which the run shows PAUSED while it waits to try again
PAUSE_AFTER = 3
# the first wait after a `busy` reply without a hint [s]; doubled up to `retry_wait_s`
BUSY_BACKOFF_S = 0.02


STROKE_DONE = 0.9
"""Share of a stroke the syringe must have moved for an interrupted stroke to count as done."""
STROKE_NOT_DONE = 0.1
"""Share of a stroke under which an interrupted stroke counts as not done (sent again)."""


MOVE_SHORT_TOLERANCE = 1e-3
"""A move whose reached joint is further than this from its target [rad, m] stopped short.

The firmware's reached position is its own commanded one (hobby servos report none), which ends
on the target to within a centidegree (1.7e-4 rad); 1e-3 rad is about 0.2 mm of tip on the
reference arm, under the 0.5 mm the needle goes into the agar."""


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


class Retake(Exception):
    """The frame cannot be used: capture again. `reason` is the fault after too many retakes."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def arm_joints(joints: dict[str, float]) -> dict[str, float]:
    """The joints of a solution that the arm should move (the plunger is left alone)."""
    return {k: v for k, v in joints.items() if k not in PLUNGER_JOINTS}


class Waits(Protocol):
    """How a call waits: the run's state machine, which honours pause, abort and shutdown."""

    def need(self, services: Sequence[str]) -> None:
        """Return once every one of `services` has its liveliness token (PAUSED meanwhile)."""

    def paused(self, reason: str, until: Callable[[], bool]) -> None:
        """Stay PAUSED with `reason` until `until()` holds."""

    def sleep(self, seconds: float) -> None:
        """Sleep `seconds`, still honouring abort and shutdown."""


# A policy turns a typed error (code, message) into the failure to raise; None: the call's
# caller goes on without a reply.
Policy = Callable[[str, str], Exception | None]


def colony_failure(where: str) -> Policy:
    """Every error fails the colony: `ColonyFailed(code, "<where>: <message>")`."""
    return lambda code, message: ColonyFailed(code, f"{where}: {message}")


def arm_failure(where: str) -> Policy:
    """A device fault is a `DeviceFault` (the run waits for the operator); else the colony fails."""

    def policy(code: str, message: str) -> Exception:
        if code == "device_fault":
            return DeviceFault(f"{where}: {message}")
        return ColonyFailed(code, f"{where}: {message}")

    return policy


def _camera_failure(code: str, message: str) -> Exception:
    if code == "device_fault":
        return RunFault(f"camera: {message}")
    return Retake("camera frames do not decode")


def _vision_failure(code: str, message: str) -> Exception:
    if code == "invalid_request":  # the image: capture again
        return Retake("vision cannot read the camera frames")
    return RunFault(f"vision/segment: {code}: {message}")


def _ignore(code: str, message: str) -> None:
    return None


@dataclass(frozen=True)
class Endpoint:
    """One endpoint as the orchestrator calls it: its row of the contract and the policy.

    The key, the request and reply models and whether bytes travel are the endpoint table's
    (`colonypick.schemas.endpoints`); only the timeout, the failure policy and the event are the
    orchestrator's. Build one with `Endpoint.of`.

    Attributes:
        row: the endpoint's row of the table.
        station: the station whose service is called.
        timeout_s: how long one call waits for its reply [s].
        failure: what a typed error that is not transient becomes.
        event: the `<event>.failed` published on such an error (None: no event).
    """

    row: contract.Endpoint
    station: str
    timeout_s: float
    failure: Policy
    event: str | None = None

    @classmethod
    def of(
        cls, station: str, path: str, timeout_s: float, failure: Policy, event: str | None = None
    ) -> Endpoint:
        """The endpoint `path` (`<service>/<endpoint>`) of `station` with the orchestrator's policy.

        Raises:
            KeyError: `path` is not in the endpoint table.
            ValueError: it is a publisher, which is not called.
        """
        service, _, name = path.partition("/")
        row = contract.lookup(service, name)
        if row.kind != "queryable":
            raise ValueError(f"{path} is a publisher: subscribe to it")
        return cls(row, station, timeout_s, failure, event)

    @property
    def service(self) -> str:
        """The service that serves it (its liveliness token is waited for)."""
        return self.row.service

    @property
    def key(self) -> str:
        """The key expression on this station."""
        return key_expr(self.station, self.row.service, self.row.name)

    @property
    def reply(self) -> type[BaseModel]:
        """The reply model."""
        return self.row.reply

    @property
    def blob(self) -> bool:
        """Bytes travel one way or the other: called with `call_blob`, replies `(model, bytes)`."""
        return self.row.request_bytes or self.row.reply_bytes


@dataclass(frozen=True)
class Frame:
    """A captured frame that decodes at its header's size: its header, bytes and BGR image."""

    header: FrameHeader
    data: bytes
    image: np.ndarray


class StationClient:
    """Liveness of, and typed calls to, the camera, vision, ik and arm of one station.

    Args:
        session: an open Zenoh session.
        cfg: the orchestrator config (keys' station, timeouts, retry wait, IK tolerances).
        waits: how calls wait (the state machine).
        emit: the event emitter, `emit(name, **details)`.
    """

    def __init__(
        self,
        session: Any,
        cfg: OrchestratorConfig,
        waits: Waits,
        emit: Callable[..., None],
    ) -> None:
        self.session = session
        self.cfg = cfg
        self.keys = keys = Keys(cfg.bus.station)
        self._waits = waits
        self._emit = emit
        self._lock = threading.RLock()
        # notified whenever a service comes or goes; waits on it are woken by `wake` too
        self.changed = threading.Condition(self._lock)
        self._alive: set[str] = set()
        self._joints: dict[str, float] = {}
        # the syringe volume the last stroke's reply gave, and when (monotonic); forgotten when
        # the arm service goes or is homed (its firmware may have restarted)
        self._last_held_ul: float | None = None
        self._last_held_t = 0.0

        arm_s = cfg.move_timeout_s + 5.0
        call_s = cfg.call_timeout_s

        def ep(path: str, timeout_s: float, failure: Policy, event: str | None = None) -> Endpoint:
            return Endpoint.of(keys.station, path, timeout_s, failure, event)

        self.ep_move = ep("arm/move", arm_s, arm_failure("arm/move"), "arm.move")
        self.ep_syringe = {
            action: ep("arm/syringe", arm_s, arm_failure("arm/syringe"), f"arm.{action}")
            for action in ("aspirate", "dispense")
        }
        self.ep_home = ep("arm/home", arm_s, _ignore, "arm.home")
        self.ep_solve = ep("ik/solve", call_s, colony_failure("ik/solve"))
        self.ep_fk = ep("ik/fk", call_s, colony_failure("ik/fk"))
        self.ep_capture = ep("camera/capture", call_s, _camera_failure, "camera.capture")
        self.ep_segment = ep("vision/segment", cfg.segment_timeout_s, _vision_failure,
                             "vision.segment")  # fmt: skip

        self._alive_sub = session.liveliness().declare_subscriber(
            keys.alive_all, self._on_alive, history=True
        )
        self._arm_state = Latest(session, keys.arm_state, ArmState)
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
            self.changed.notify_all()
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

    def missing(self, services: Sequence[str]) -> list[str]:
        """Those of `services` that have no liveliness token now."""
        with self._lock:
            return [s for s in services if s not in self._alive]

    def wake(self) -> None:
        """Wake whoever waits on `changed` (an operator's resume or abort)."""
        with self._lock:
            self.changed.notify_all()

    def close(self) -> None:
        """Undeclare the liveliness and arm/state subscribers."""
        try:
            self._alive_sub.undeclare()
        except Exception:
            logger.debug("liveliness subscriber already undeclared")
        self._arm_state.close()

    # the one call path ----------------------------------------------------------------------------

    def request(
        self,
        ep: Endpoint,
        request: BaseModel,
        blob: bytes | None = None,
        done: Callable[[], Any] | None = None,
    ) -> Any:
        """Call `ep` until it answers; a typed error becomes the failure `ep.failure` names.

        Returns the reply (`(reply, bytes | None)` for a blob endpoint), or None where the policy
        lets an error pass. `done`: for a command that must not run twice, asked after a call
        went unanswered; a reply from it means the command took effect, and it is returned
        instead of sending the command again.
        """
        try:
            return self._answered(ep, request, blob, done)
        except RemoteError as exc:
            if ep.event is not None:
                self._emit(f"{ep.event}.failed", code=exc.code, error=exc.error.message)
            failure = ep.failure(exc.code, exc.error.message)
            if failure is None:
                return None
            raise failure from exc

    def _answered(
        self,
        ep: Endpoint,
        request: BaseModel,
        blob: bytes | None,
        done: Callable[[], Any] | None,
    ) -> Any:
        """The reply of `ep`, sent again on transient failures; raises `RemoteError` otherwise."""
        service = ep.service
        want = ep.row.request
        if ep.blob and want is not None and not isinstance(request, want):
            # `call_endpoint` refuses a wrong request on the JSON endpoints; the same here
            raise TypeError(f"{ep.row.path} takes {want.__name__}, not {type(request).__name__}")
        transient = 0
        busy_until: float | None = None  # the deadline of a run of `busy` replies
        backoff = BUSY_BACKOFF_S
        while True:
            self._waits.need([service])
            try:
                if ep.blob:
                    return call_blob(self.session, ep.key, request, ep.reply, ep.timeout_s,
                                     blob=blob)  # fmt: skip
                return call_endpoint(self.session, ep.station, ep.row.path, request, ep.timeout_s)
            except RemoteError as exc:
                # Only a full queue (the bus's busy, with its queue_depth) is waited out quietly;
                # a service's own busy (another motion in progress) is a failure the operator sees.
                if exc.code == "busy" and "queue_depth" in (exc.error.details or {}):
                    now = time.monotonic()
                    if busy_until is None:
                        busy_until, backoff = now + ep.timeout_s, BUSY_BACKOFF_S
                    hint = exc.retry_after_s
                    wait = min(max(backoff, hint or 0.0), self.cfg.retry_wait_s)
                    if now + wait < busy_until:  # still within the call's deadline
                        logger.debug("%s busy, again in %.3f s", ep.key, wait)
                        self._waits.sleep(wait)
                        backoff = min(backoff * 2, self.cfg.retry_wait_s)
                        continue
                busy_until = None  # busy for a whole timeout, or another outcome: a new run
                if exc.code not in RETRYABLE:
                    raise
                transient += 1
                what = f"{service} answered {exc.code}: {exc.error.message}"
            except (NoReply, CallTimeout) as exc:
                busy_until = None
                if done is not None and (rep := done()) is not None:
                    return rep
                transient += 1
                what = f"{service} did not answer: {exc}"
            except CallError as exc:  # a reply that does not match the schema
                bad = ErrorReply(code="internal", message=f"bad reply from {service}: {exc}")
                raise RemoteError(ep.key, bad) from exc
            self._emit(f"{service}.call.failed", key=ep.key, error=what, attempt=transient)
            if transient >= PAUSE_AFTER:
                until = time.monotonic() + self.cfg.retry_wait_s
                self._waits.paused(what, lambda t=until: time.monotonic() >= t)  # type: ignore[misc]
            else:
                self._waits.sleep(self.cfg.retry_wait_s)

    # the arm --------------------------------------------------------------------------------------

    def move(self, joints: dict[str, float]) -> dict[str, float]:
        """Move the arm (wait=true); returns the joints the firmware reached [rad]."""
        target = arm_joints(joints)
        req = MoveRequest(joints=target, wait=True, timeout_s=self.cfg.move_timeout_s)
        self._emit("arm.move.started", joints=target)
        rep: MoveReply = self.request(self.ep_move, req)
        reached = dict(rep.reached or rep.commanded)
        with self._lock:
            self._joints.update(reached)
        self._emit("arm.move.completed", reached=reached, elapsed_s=rep.elapsed_s)
        short = {
            k: abs(reached[k] - v)
            for k, v in target.items()
            if k in reached and abs(reached[k] - v) > MOVE_SHORT_TOLERANCE
        }
        if rep.reached is not None and short:
            # an arm/stop ends a move where it is, and the arm answers it: the
            # needle is not where the pick needs it, so nothing may be drawn or pushed there
            worst = max(short, key=lambda k: short[k])
            raise RunFault(
                f"the arm stopped short of its target ({worst} {short[worst]:.4f} off; "
                "arm/stop?): check the arm, then resume"
            )
        return reached

    def syringe(self, action: str, volume_ul: float) -> SyringeReply:
        """Aspirate or dispense `volume_ul`; a stroke whose reply is lost is never sent twice."""
        req = SyringeRequest(action=action, volume_ul=volume_ul, timeout_s=self.cfg.move_timeout_s)
        self._emit(f"arm.{action}.started", volume_ul=volume_ul)
        before = self.held_ul()

        def done() -> SyringeReply | None:
            # the reply was lost, not necessarily the stroke: never draw or push twice
            if not self.stroke_done(action, before, volume_ul):
                return None
            latest = self._arm_state.get(max_age_s=2.0)
            held = float(latest[0].held_ul) if latest is not None else 0.0
            self._emit(f"arm.{action}.recovered", held_ul=held)
            return SyringeReply(plunger_m=float("nan"), held_ul=held, elapsed_s=0.0)

        rep: SyringeReply = self.request(self.ep_syringe[action], req, done=done)
        with self._lock:
            self._last_held_ul, self._last_held_t = rep.held_ul, time.monotonic()
        self._emit(f"arm.{action}.completed", held_ul=rep.held_ul)
        return rep

    def home(self) -> None:
        """Home the arm (after a fault); a failure is an `arm.home.failed` event, not raised."""
        with self._lock:
            self._last_held_ul = None
        self.request(self.ep_home, HomeRequest(timeout_s=self.cfg.move_timeout_s))

    def current_joints(self) -> dict[str, float]:
        """The joints [rad] arm/state reports, else those the last move reached."""
        latest = self._arm_state.get(max_age_s=2.0)
        if latest is not None:
            state: ArmState = latest[0]
            return dict(state.joints)
        with self._lock:
            return dict(self._joints)

    def held_ul(self) -> float | None:
        """The syringe volume now [uL], None when it is not known.

        As arm/state reports it, unless the last stroke's reply is newer than that report
        (arm/state may still show the volume from before the stroke); a report that came later
        wins, so a syringe moved by some other client since is seen.
        """
        latest = self._arm_state.get(max_age_s=2.0)
        at = self._arm_state.received_at()
        with self._lock:
            last, last_t = self._last_held_ul, self._last_held_t
        if last is not None and (latest is None or at is None or at <= last_t + 0.2):
            return last
        return None if latest is None else float(latest[0].held_ul)

    def stroke_done(self, action: str, before_ul: float | None, volume_ul: float) -> bool | None:
        """Whether a syringe stroke sent when it held `before_ul` has happened.

        Once the plunger is at rest (it finishes a stroke begun before a crash): True when the
        volume moved by at least `STROKE_DONE` of the stroke the right way, False when by at most
        `STROKE_NOT_DONE`. None when that cannot be told: no volume stored, no fresh arm/state of
        a connected arm, or a stroke stopped part-way.
        """
        if before_ul is None or before_ul < 0:
            return None
        deadline = time.monotonic() + min(self.cfg.move_timeout_s, 10.0)
        while True:
            latest = self._arm_state.get(max_age_s=2.0)
            # a state of an arm whose link is down repeats the last volume it heard: no verdict
            if latest is not None and latest[0].connected and not latest[0].moving:
                moved = (float(latest[0].held_ul) - before_ul) * (1 if action == "aspirate" else -1)
                if moved <= STROKE_NOT_DONE * volume_ul:
                    return False
                if moved >= STROKE_DONE * volume_ul:
                    return True
                # a stroke stopped part-way (the host-silence watchdog): neither sending it again
                # (a second draw) nor taking it as done (a short sample) is honest
                return None
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.1)

    # ik -------------------------------------------------------------------------------------------

    def solve(self, points: Sequence[Sequence[float]], tip: str | None = None) -> list[IKSolution]:
        """IK for each point (x, y, z) [m, base], syringe pointing down, near the current joints.

        A point without a solution fails the colony with the ik service's code for it.
        """
        req = SolveRequest(
            targets=[Point3(x=p[0], y=p[1], z=p[2]) for p in points],
            tip=tip,
            tolerance_m=self.cfg.ik_tolerance_m,
            approach=Approach(axis_down=True, tolerance_rad=self.cfg.axis_tolerance_rad),
            near=arm_joints(self.current_joints()) or None,
            allow_partial=True,
        )
        rep: SolveReply = self.request(self.ep_solve, req)
        out: list[IKSolution] = []
        for p, r in zip(points, rep.results, strict=True):
            if r.solution is None:
                msg = r.error.message if r.error else "no solution"
                code = r.error.code if r.error else "unreachable"
                raise ColonyFailed(code, f"({p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}) m: {msg}")
            out.append(r.solution)
        return out

    def fk(self, joints: dict[str, float], link: str) -> np.ndarray:
        """Pose base_T_link (4, 4) at `joints` from ik/fk."""
        rep: FKReply = self.request(self.ep_fk, FKRequest(joints=joints, links=[link]))
        return np.asarray(rep.poses[link].matrix, dtype=float)

    # camera and vision ----------------------------------------------------------------------------

    def capture(self) -> Frame:
        """A PNG frame from the camera that decodes at its header's size.

        Raises `Retake` for a frame that does not decode (or any camera error but a device
        fault, which is a `RunFault`). The caller saves it and publishes `camera.capture.completed`.
        """
        import cv2

        from colonypick.services.common.images import ImageError, decode_checked

        self._emit("camera.capture.started")
        header, image = self.request(self.ep_capture, CaptureRequest(encoding="image/png"))
        data = image or b""
        refused = None
        try:  # measured from its header first: a camera's frame is no more trusted than a request
            decoded: np.ndarray | None = decode_checked(
                data, max_pixels=self.cfg.max_frame_pixels, flags=cv2.IMREAD_COLOR
            )
        except ImageError as exc:
            decoded, refused = None, str(exc)
        if decoded is None or decoded.shape[:2] != (header.height, header.width):
            self._emit(
                "camera.capture.failed",
                error=refused or ("frame does not decode" if decoded is None
                                  else "frame size differs"),
                bytes=len(data),
            )  # fmt: skip
            raise Retake("camera frames do not decode")
        return Frame(header, data, decoded)

    def segment(self, image: bytes, strategy: PickStrategy) -> SegmentReply:
        """The colonies vision finds in `image` (encoded bytes) with `strategy`.

        Raises `Retake` when vision cannot read the image, `RunFault` for any other error.
        """
        self._emit("vision.segment.started")
        seg, _mask = self.request(self.ep_segment, SegmentRequest(strategy=strategy), blob=image)
        self._emit(
            "vision.segment.completed", found=len(seg.colonies), pickable=seg.n_pickable,
            model=seg.model, total_ms=seg.timing.total_ms,
        )  # fmt: skip
        return seg
