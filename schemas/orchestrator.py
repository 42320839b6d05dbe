"""orchestrator/run, orchestrator/control, orchestrator/status and orchestrator/events."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field

from colonypick.schemas.common import Message
from colonypick.schemas.vision import PickStrategy

State = Literal[
    "IDLE",
    "HOVER",
    "CAPTURE",
    "SEGMENT",
    "PLAN",
    "APPROACH",
    "SAMPLE",
    "RETRACT",
    "DISPENSE",
    "DONE",
    "PAUSED",
    "FAULT",
]


class RunRequest(Message):
    """Start a picking run."""

    plate: str = Field(default="plate", description="Name of the source plate, for the journal.")
    strategy: PickStrategy = Field(default="inscribed", description="Pick point strategy.")
    destination: Literal["dish", "well_plate_96"] | None = Field(
        default=None, description="Destination layout; None = the configured one."
    )
    max_colonies: int | None = Field(
        default=None, ge=1, description="Pick at most this many; None = every pickable colony."
    )


class RunReply(Message):
    """The run that was started (or resumed)."""

    run_id: str = Field(description="Journal id of the run.")
    state: State = Field(description="State right after the request.")
    resumed: bool = Field(default=False, description="An unfinished run was resumed instead.")


class ControlRequest(Message):
    """Pause, resume or abort the current run."""

    action: Literal["pause", "resume", "abort"] = Field(description="What to do.")


class Counts(Message):
    """Colony counts of a run."""

    found: int = Field(default=0, description="Colonies detected.")
    pickable: int = Field(default=0, description="Colonies that passed the filters.")
    picked: int = Field(default=0, description="Picked and dispensed.")
    failed: int = Field(default=0, description="Marked failed with a reason.")
    remaining: int = Field(default=0, description="Pickable and not yet attempted.")


class StatusReply(Message):
    """Where the orchestrator is."""

    state: State = Field(description="Current state.")
    run_id: str | None = Field(default=None, description="Current or last run.")
    current_colony: int | None = Field(default=None, description="Colony being picked (its id).")
    counts: Counts = Field(default_factory=Counts, description="Progress counts.")
    reason: str | None = Field(default=None, description="Why PAUSED or FAULT, or the end message.")
    missing_services: list[str] = Field(
        default_factory=list, description="Needed services without a liveliness token."
    )


class Event(Message):
    """One lifecycle event on orchestrator/events."""

    stamp: float = Field(description="Unix time [s].")
    run_id: str | None = Field(default=None, description="Run it belongs to.")
    event: str = Field(description="`<component>.<operation>.started|completed|failed`.")
    state: State = Field(description="State when it happened.")
    details: dict[str, Any] = Field(default_factory=dict, description="Context (colony, error).")
