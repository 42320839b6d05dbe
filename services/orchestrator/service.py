"""`colonypick serve orchestrator`: orchestrator/run, /control, /status, /destinations, /events.

At start-up the service opens the station's journal and, unless `auto_resume` is off, resumes the
unfinished run it finds there (a crash or SIGKILL mid-run loses nothing).
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

from colonypick.schemas.common import Empty
from colonypick.schemas.orchestrator import (
    ControlRequest,
    DestinationsReply,
    DestinationsRequest,
    Event,
    RunReply,
    RunRequest,
    StatusReply,
)
from colonypick.services.common import bus
from colonypick.services.common.args import bus_overrides
from colonypick.services.common.config import load_config
from colonypick.services.common.service import Service, StartRefused, run_service
from colonypick.services.orchestrator.config import OrchestratorConfig
from colonypick.services.orchestrator.journal import Journal, JournalInUse, JournalLock
from colonypick.services.orchestrator.runner import Orchestrator

logger = logging.getLogger(__name__)


class OrchestratorHandlers:
    """The orchestrator's endpoints around its `Orchestrator` and the journal it writes.

    Args:
        orchestrator: runs, control and status over the station's state machine.
        journal: the station's journal (closed with the handlers).
    """

    def __init__(self, orchestrator: Orchestrator, journal: Journal) -> None:
        self.orchestrator = orchestrator
        self.journal = journal

    def run(self, req: RunRequest) -> RunReply:
        """orchestrator/run: start a run; answers at once with its id."""
        return self.orchestrator.start_run(req)

    def control(self, req: ControlRequest) -> StatusReply:
        """orchestrator/control: pause, resume or abort the run."""
        return self.orchestrator.control(req)

    def destinations(self, req: DestinationsRequest) -> DestinationsReply:
        """orchestrator/destinations: list, show or retire the station's destinations."""
        return self.orchestrator.destinations(req)

    def status(self, _req: Empty) -> StatusReply:
        """orchestrator/status: where the run is."""
        return self.orchestrator.status()

    def info(self) -> dict[str, Any]:
        """The `extra` of orchestrator/info: the journal, the state and the run."""
        st = self.orchestrator.status()
        return {"journal": str(self.journal.path), "state": st.state, "run_id": st.run_id}

    def close(self) -> None:
        """Stop the state machine (the run stays unfinished in the journal), then the journal."""
        try:
            self.orchestrator.close()
        finally:
            self.journal.close()


def setup(svc: Service, cfg: OrchestratorConfig) -> OrchestratorHandlers:
    """Open the journal, declare the orchestrator's endpoints and resume an unfinished run."""
    try:  # before anything: a second orchestrator on this journal stops here
        lock = JournalLock(cfg.journal_file())
    except JournalInUse as exc:
        raise StartRefused(str(exc)) from exc
    svc.on_close(lock.close)  # closers run in reverse: the lock goes last, after the journal
    journal = Journal(cfg.journal_file())
    events = svc.publisher(svc.keys.orchestrator_events)

    def publish(ev: Event) -> None:
        bus.publish(events, ev)

    handlers = OrchestratorHandlers(Orchestrator(svc.session, cfg, journal, publish), journal)
    svc.on_close(handlers.close)
    # run/control answer at once; status may be asked while either works.
    svc.answer("run", handlers.run)
    svc.answer("control", handlers.control)
    svc.answer("status", handlers.status, workers=2)
    svc.answer("destinations", handlers.destinations)
    svc.info_extra = handlers.info
    if cfg.auto_resume:
        handlers.orchestrator.resume_unfinished()
    return handlers


def load(args: argparse.Namespace) -> OrchestratorConfig:
    """The orchestrator config from `--config`, the environment and the bus flags."""
    return load_config(
        OrchestratorConfig, getattr(args, "config", None), "orchestrator", bus_overrides(args)
    )


def main(args: argparse.Namespace) -> int:
    """Entry of `colonypick serve orchestrator`; returns the exit code."""
    return run_service("orchestrator", load(args), setup)
