"""orchestrator/run, /control, /status, /destinations and /events."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from colonypick.schemas.common import (
    MAX_COLONIES,
    MAX_ITEMS,
    MAX_LABEL_LEN,
    MAX_NAME_LEN,
    Details,
    Message,
    Name,
    Text,
)
from colonypick.schemas.vision import PickStrategy

MAX_SELECT_LEN = 1024
"""Longest selection expression [characters] (`services/common/select.py` says the same)."""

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

    plate: str = Field(
        default="plate", min_length=1, max_length=MAX_LABEL_LEN,
        description="Name of the source plate, for the journal.",
    )
    strategy: PickStrategy = Field(default="inscribed", description="Pick point strategy.")
    destination: str | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_NAME_LEN,
        description="Name of the destination (a plate or dish of the station config, e.g. "
        "`plate-1`); None = the config's default.",
    )
    max_colonies: int | None = Field(
        default=None, ge=1, le=MAX_COLONIES,
        description="Pick at most this many; None = every pickable colony."
    )
    select: str | None = Field(
        default=None, min_length=1, max_length=MAX_SELECT_LEN,
        description="Which colonies to pick, in the lab's words: an expression over colony "
        'features in physical units, e.g. `colour == "white" and diameter_mm >= 0.8 and '
        'isolation_mm >= 1 and rim_mm >= 5` (docs/architecture.md, Selection); a colony that '
        "fails it is not pickable, the reason naming the clause. A bad expression is "
        "`invalid_request` (details.column) before a run starts. None = every pickable colony.",
    )
    dry_run: bool = Field(
        default=False,
        description="Hover, capture, segment, select and plan, write the record with the plan, "
        "and pick nothing: the arm goes no further than the hover pose.",
    )


class RunReply(Message):
    """The run that was started (or resumed)."""

    run_id: Name = Field(description="Journal id of the run.")
    state: State = Field(description="State right after the request.")
    resumed: bool = Field(default=False, description="An unfinished run was resumed instead.")


class ControlRequest(Message):
    """Pause, resume or abort the current run."""

    action: Literal["pause", "resume", "abort"] = Field(description="What to do.")


class Counts(Message):
    """Colony counts of a run."""

    found: int = Field(default=0, ge=0, description="Colonies detected.")
    pickable: int = Field(default=0, ge=0, description="Colonies that passed the filters.")
    planned: int = Field(default=0, ge=0, description="Colonies in the run's pick plan.")
    picked: int = Field(default=0, ge=0, description="Picked and dispensed.")
    failed: int = Field(default=0, ge=0, description="Marked failed with a reason.")
    remaining: int = Field(default=0, ge=0, description="Pickable and not yet attempted.")


class StatusReply(Message):
    """Where the orchestrator is."""

    state: State = Field(description="Current state.")
    run_id: Name | None = Field(default=None, description="Current or last run.")
    current_colony: int | None = Field(default=None, description="Colony being picked (its id).")
    counts: Counts = Field(default_factory=Counts, description="Progress counts.")
    reason: Text | None = Field(
        default=None,
        description="Why PAUSED or FAULT, or the end message.",
    )
    missing_services: list[Name] = Field(
        default_factory=list, max_length=MAX_ITEMS,
        description="Needed services without a liveliness token."
    )
    destination: Name | None = Field(
        default=None, description="The run's destination (a name of the station config)."
    )
    wells: list[Name] = Field(
        default_factory=list, max_length=MAX_ITEMS,
        description="The destination wells this run dispensed into (or holds), in fill order.",
    )
    record: Text | None = Field(
        default=None,
        description="Folder of the run's record (report.html, picks.csv, ...) on the "
        "orchestrator's machine, once the run has ended and it is written.",
    )


class Event(Message):
    """One lifecycle event on orchestrator/events."""

    stamp: float = Field(ge=0, description="Unix time [s].")
    run_id: Name | None = Field(default=None, description="Run it belongs to.")
    event: Text = Field(description="`<component>.<operation>.started|completed|failed`.")
    state: State = Field(description="State when it happened.")
    details: Details = Field(default_factory=dict, description="Context (colony, error).")


class DestinationsRequest(Message):
    """List the station's destinations, show one's wells, or retire one's plate."""

    action: Literal["list", "show", "retire"] = Field(default="list", description="What to do.")
    name: str | None = Field(
        default=None, min_length=1, max_length=MAX_NAME_LEN,
        description="The destination (needed by `show` and `retire`).",
    )


class UsedWell(Message):
    """A well of the current plate that a pick holds."""

    well: Name = Field(description="Well name: A1..H12 on a 96-well plate, S1, S2, ... on a dish.")
    run_id: Name = Field(description="The run that dispensed (or is dispensing) there.")
    colony_id: int = Field(ge=0, le=MAX_COLONIES, description="The colony of that run.")


class DestinationInfo(Message):
    """One named destination and the state of its current plate."""

    name: Name = Field(description="Destination name (station config).")
    kind: Literal["plate96", "dish"] = Field(description="Layout.")
    default: bool = Field(default=False, description="The destination of runs that name none.")
    plate: int = Field(
        ge=1, description="Number of the current plate (1, then +1 after each retire)."
    )
    n_wells: int = Field(ge=0, le=MAX_ITEMS, description="Wells (slots) of the layout.")
    n_used: int = Field(ge=0, le=MAX_ITEMS, description="Wells of the current plate already used.")
    next_well: Name | None = Field(
        default=None, description="Where the next pick goes; None = full."
    )
    used: list[UsedWell] = Field(
        default_factory=list, max_length=MAX_ITEMS, description="Used wells (`show`)."
    )
    free: list[Name] = Field(
        default_factory=list, max_length=MAX_ITEMS, description="Free wells in fill order (`show`)."
    )


class DestinationsReply(Message):
    """The destinations asked for (after the retire, for `retire`)."""

    destinations: list[DestinationInfo] = Field(
        max_length=MAX_ITEMS,
        description="One per destination asked for.",
    )
    retired_wells: int | None = Field(
        default=None, ge=0, description="`retire`: how many used wells the retired plate had."
    )
