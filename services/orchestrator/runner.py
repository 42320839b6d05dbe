"""`Orchestrator`: what the orchestrator service answers, over the pick sequence of one station.

The work is split by role:

- `client.py`: the other services (camera, vision, ik, arm): which are alive, the typed calls,
  and the one retry and error policy;
- `machine.py`: the state machine, IDLE -> HOVER -> CAPTURE -> SEGMENT -> PLAN -> per colony
  (APPROACH -> SAMPLE -> RETRACT -> DISPENSE) -> DONE, with PAUSED and FAULT, on its own thread;
- `journal.py`: every step, written before and after its motion, so a restart resumes;
- `events.py`: the lifecycle events published on orchestrator/events.

This module starts runs, passes the operator's pause / resume / abort on and reports the status.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Callable, Sequence
from typing import Any

from colonypick.schemas.orchestrator import (
    ControlRequest,
    Counts,
    DestinationInfo,
    DestinationsReply,
    DestinationsRequest,
    Event,
    RunReply,
    RunRequest,
    StatusReply,
    UsedWell,
)
from colonypick.services.common.bus import ServiceError
from colonypick.services.common.select import SelectError, parse_selection
from colonypick.services.orchestrator.client import (
    PLUNGER_JOINTS,
    ColonyFailed,
    DeviceFault,
    RunFault,
    StationClient,
    arm_joints,
)
from colonypick.services.orchestrator.config import OrchestratorConfig
from colonypick.services.orchestrator.journal import Journal, JournalError
from colonypick.services.orchestrator.machine import END_MESSAGE, PickMachine, RunAborted

__all__ = [
    "END_MESSAGE",
    "PLUNGER_JOINTS",
    "ColonyFailed",
    "DeviceFault",
    "Orchestrator",
    "RunAborted",
    "RunFault",
    "arm_joints",
    "new_run_id",
]

logger = logging.getLogger(__name__)


def new_run_id() -> str:
    """A sortable, unique run id: `YYYYmmdd-HHMMSS-xxxxxx`."""
    return time.strftime("%Y%m%d-%H%M%S", time.gmtime()) + "-" + uuid.uuid4().hex[:6]


class Orchestrator:
    """The orchestrator of one station: runs, control and status over its state machine.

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
        self.machine = PickMachine(session, cfg, journal, publish)
        self.station: StationClient = self.machine.station
        self.keys = self.station.keys

    def missing(self, services: Sequence[str] | None = None) -> list[str]:
        """Needed services (or `services`) that have no liveliness token now."""
        return self.station.missing(self.cfg.needed_services if services is None else services)

    def status(self) -> StatusReply:
        """Where the run is (`orchestrator/status`)."""
        run_id, state, colony, reason = self.machine.snapshot()
        counts = Counts()
        record: str | None = None
        wells: list[str] = []
        destination: str | None = None
        if run_id is not None:
            c = self.journal.counts(run_id)
            counts = Counts(
                found=c["found"],
                pickable=c["pickable"],
                planned=c["planned"],
                picked=c["picked"],
                failed=c["failed"],
                remaining=c["remaining"] if c["planned"] else c["pickable"],
            )
            if reason is None and state == "DONE":
                reason = self.journal.run(run_id).message
            destination = (
                self.journal.run(run_id).request.get("destination")
                or self.cfg.default_destination
            )
            held = [p for p in self.journal.picks(run_id) if p.well and p.slot is not None]
            wells = [p.well for p in sorted(held, key=lambda p: p.slot or 0) if p.well]
            folder = self.machine.record_dir(run_id)
            if self.journal.run(run_id).state in ("done", "aborted", "fault") and (
                folder / "report.html"
            ).is_file():
                record = str(folder.resolve())
        return StatusReply(
            state=state,
            run_id=run_id,
            current_colony=colony,
            counts=counts,
            reason=reason,
            missing_services=self.missing(),
            destination=destination,
            wells=wells,
            record=record,
        )

    def busy(self) -> bool:
        """Whether a run thread is working."""
        return self.machine.busy()

    def start_run(self, req: RunRequest) -> RunReply:
        """Start a new run, or resume the unfinished one of this station."""
        with self.machine.lock:
            if self.busy():
                run_id = self.machine.snapshot()[0]
                raise ServiceError("busy", f"run {run_id} is in progress", {"run_id": run_id})
            if req.destination is not None and req.destination not in self.cfg.destinations:
                raise ServiceError(
                    "invalid_request",
                    f"unknown destination {req.destination!r}; known: "
                    f"{', '.join(sorted(self.cfg.destinations))}",
                    {"known": sorted(self.cfg.destinations)},
                )
            if req.select is not None:
                try:
                    parse_selection(req.select)
                except SelectError as exc:
                    raise ServiceError("invalid_request", str(exc), exc.details()) from None
            unfinished = self.journal.unfinished_run(self.cfg.bus.station)
            if unfinished is not None and req.dry_run:
                # a dry run must never turn into the resumed run, which picks
                raise ServiceError(
                    "invalid_request",
                    f"run {unfinished.run_id} is unfinished: resume or abort it before a dry run",
                    {"run_id": unfinished.run_id},
                )
            if unfinished is not None:
                self.machine.launch(unfinished.run_id)
                return RunReply(
                    run_id=unfinished.run_id, state=self.machine.snapshot()[1], resumed=True
                )
            run_id = new_run_id()
            self.journal.create_run(run_id, self.cfg.bus.station, req.model_dump(mode="json"))
            self.machine.launch(run_id)
            return RunReply(run_id=run_id, state=self.machine.snapshot()[1], resumed=False)

    def resume_unfinished(self) -> str | None:
        """Resume the station's unfinished run from the journal; its id, or None.

        None when there is no unfinished run, or a run thread is already working (an
        orchestrator/run that came at the same time): the check and the start are one step under
        the machine's lock, so two requests never start two threads on one run.
        """
        with self.machine.lock:
            if self.busy():
                return None
            run = self.journal.unfinished_run(self.cfg.bus.station)
            if run is None:
                return None
            logger.info("resuming run %s from the journal (state %s)", run.run_id, run.state)
            self.machine.launch(run.run_id)
            return run.run_id

    def destinations(self, req: DestinationsRequest) -> DestinationsReply:
        """List the destinations, show one's wells, or retire one's plate (a new one starts at A1).

        Raises ServiceError `invalid_request` for an unknown name, `busy` when retiring a
        destination an unfinished pick of a run holds.
        """
        names = sorted(self.cfg.destinations)
        if req.action != "list":
            if req.name is None:
                raise ServiceError("invalid_request", f"{req.action} needs a destination name")
            if req.name not in self.cfg.destinations:
                raise ServiceError(
                    "invalid_request",
                    f"unknown destination {req.name!r}; known: {', '.join(names)}",
                    {"known": names},
                )
            names = [req.name]
        retired: int | None = None
        if req.action == "retire":
            assert req.name is not None
            with self.machine.lock:
                try:
                    retired = self.journal.retire(req.name)
                except JournalError as exc:
                    raise ServiceError("busy", str(exc)) from exc
        out = []
        for name in names:
            dest = self.cfg.destinations[name]
            wells = dest.well_names()
            used = self.journal.used_wells(name)
            taken = {w.slot for w in used}
            out.append(
                DestinationInfo(
                    name=name,
                    kind=dest.kind,
                    default=name == self.cfg.default_destination,
                    plate=self.journal.plate_generation(name),
                    n_wells=len(wells),
                    n_used=len(taken),
                    next_well=next((w for k, w in enumerate(wells) if k not in taken), None),
                    used=[
                        UsedWell(well=w.well, run_id=w.run_id, colony_id=w.colony_id) for w in used
                    ]
                    if req.action != "list"
                    else [],
                    free=[w for k, w in enumerate(wells) if k not in taken]
                    if req.action != "list"
                    else [],
                )
            )
        return DestinationsReply(destinations=out, retired_wells=retired)

    def control(self, req: ControlRequest) -> StatusReply:
        """Pause, resume or abort the current run."""
        if req.action == "pause":
            if not self.busy():
                raise ServiceError("not_ready", "no run in progress to pause")
            self.machine.pause()
            self.machine.emit("run.pause.started")
        elif req.action == "resume":
            self.machine.resume()
            # with no run thread (auto_resume off, an internal fault) the journal's run starts again
            self.resume_unfinished()
            self.machine.emit("run.resume.completed")
        else:
            if not self.busy():
                raise ServiceError("not_ready", "no run in progress to abort")
            self.machine.abort()
            self.machine.emit("run.abort.started")
        return self.status()

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the run thread (the run stays unfinished in the journal) and undeclare."""
        self.machine.close(timeout_s)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for the run thread to end; True if it did."""
        return self.machine.wait(timeout_s)
