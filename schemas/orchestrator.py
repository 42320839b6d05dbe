"""orchestrator/run, /control, /status, /destinations and /events."""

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
    destination: str | None = Field(
        default=None,
        min_length=1,
        max_length=64,
        description="Name of the destination (a plate or dish of the station config, e.g. "
        "`plate-1`); None = the config's default.",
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


class DestinationsRequest(Message):
    """List the station's destinations, show one's wells, or retire one's plate."""

    action: Literal["list", "show", "retire"] = Field(default="list", description="What to do.")
    name: str | None = Field(
        default=None, description="The destination (needed by `show` and `retire`)."
    )


class UsedWell(Message):
    """A well of the current plate that a pick holds."""

    well: str = Field(description="Well name: A1..H12 on a 96-well plate, S1, S2, ... on a dish.")
    run_id: str = Field(description="The run that dispensed (or is dispensing) there.")
    colony_id: int = Field(description="The colony of that run.")


class DestinationInfo(Message):
    """One named destination and the state of its current plate."""

    name: str = Field(description="Destination name (station config).")
    kind: Literal["plate96", "dish"] = Field(description="Layout.")
    default: bool = Field(default=False, description="The destination of runs that name none.")
    plate: int = Field(description="Number of the current plate (1, then +1 after each retire).")
    n_wells: int = Field(description="Wells (slots) of the layout.")
    n_used: int = Field(description="Wells of the current plate already used.")
    next_well: str | None = Field(
        default=None, description="Where the next pick goes; None = full."
    )
    used: list[UsedWell] = Field(default_factory=list, description="Used wells (`show`).")
    free: list[str] = Field(default_factory=list, description="Free wells in fill order (`show`).")


class DestinationsReply(Message):
    """The destinations asked for (after the retire, for `retire`)."""

    destinations: list[DestinationInfo] = Field(description="One per destination asked for.")
    retired_wells: int | None = Field(
        default=None, description="`retire`: how many used wells the retired plate had."
    )
