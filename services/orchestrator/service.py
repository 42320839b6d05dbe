"""`colonypick serve orchestrator`: orchestrator/run, /control, /status and /events.

At start-up the service opens the station's journal and, unless `auto_resume` is off, resumes the
unfinished run it finds there (a crash or SIGKILL mid-run loses nothing).
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

from colonypick.schemas.common import Empty
from colonypick.schemas.orchestrator import ControlRequest, Event, RunRequest
from colonypick.services.common import bus
from colonypick.services.common.config import load_config
from colonypick.services.common.service import Service, run_service
from colonypick.services.orchestrator.config import OrchestratorConfig
from colonypick.services.orchestrator.journal import Journal
from colonypick.services.orchestrator.runner import Orchestrator

logger = logging.getLogger(__name__)


def setup_orchestrator(svc: Service, cfg: OrchestratorConfig) -> Orchestrator:
    """Declare the orchestrator's endpoints on `svc`; returns the state machine (already serving).

    The journal and the state machine are closed when the service closes.
    """
    journal = Journal(cfg.journal_file())
    events = svc.publisher(svc.keys.orchestrator_events)

    def publish(ev: Event) -> None:
        bus.publish(events, ev)

    orch = Orchestrator(svc.session, cfg, journal, publish)
    svc.on_close(journal.close)
    svc.on_close(orch.close)
    # run/control answer at once; status may be asked while either works.
    svc.serve(svc.keys.orchestrator_run, RunRequest, orch.start_run)
    svc.serve(svc.keys.orchestrator_control, ControlRequest, orch.control)
    svc.serve(svc.keys.orchestrator_status, Empty, lambda _r: orch.status(), workers=2)

    def extra() -> dict[str, Any]:
        st = orch.status()
        return {"journal": str(journal.path), "state": st.state, "run_id": st.run_id}

    svc.info_extra = extra
    if cfg.auto_resume:
        orch.resume_unfinished()
    return orch


def load(args: argparse.Namespace) -> OrchestratorConfig:
    """The orchestrator config from `--config`, the environment and the bus flags."""
    from colonypick.services.common.args import bus_overrides

    return load_config(
        OrchestratorConfig, getattr(args, "config", None), "orchestrator", bus_overrides(args)
    )


def main(args: argparse.Namespace) -> int:
    """Entry of `colonypick serve orchestrator`; returns the exit code."""
    cfg = load(args)

    def setup(svc: Service) -> None:
        setup_orchestrator(svc, cfg)

    return run_service("orchestrator", cfg, setup)
