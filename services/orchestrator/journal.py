"""The run journal: one SQLite file (WAL) per station that survives a crash.

Tables:

- `runs`: one row per run (id, station, state, request, the captured image, hover joints, phase
  times, timestamps, final message).
- `detections`: every colony vision found in the run's image, pickable or not, with its pixel pick
  point, its target on the agar in the base frame and the reason it was left out.
- `picks`: one row per planned colony in travel order, with the destination, its slot and well
  name, the target, the joints sent, the joints the firmware reached, the tip point those joints
  give, the phase reached, the outcome and timestamps.
- `plates`: the plates (generations) each named destination has had: `retire` ends the current one
  and the next claim starts a new, empty one.
- `wells`: every well (slot) of a destination's plate that a pick has claimed, across runs and
  restarts. A well is claimed in the transaction that gives the pick its slot, so a crash never
  frees or double-books one; it is freed only when its pick fails before its sample (`pending`,
  `approach`, `aspirating`: nothing can have been dispensed then). A pick that fails once
  `sampled` or later keeps its well: a dispense may have put the sample there.

A pick goes `pending -> approach -> aspirating -> sampled -> dispensing -> dispensed -> done`.
`aspirating` and `dispensing` are intents, written before the stroke is sent, each with the
syringe volume read just before it (`held_before_ul`, `dispense_before_ul`); `sampled` and
`dispensed` are written once the stroke's reply came. A restarted orchestrator decides from the
phase and the arm's syringe volume now: an intent whose volume has moved by the stroke happened
(go on), one whose volume has not did not (send it again, safely); a pick before its aspirate is
redone from the approach, one `sampled` goes on to its dispense with the slot it already had, one
`dispensed` only lifts the needle and closes; one `done` is never touched again. So no colony is
drawn twice or dispensed twice, and no well gets two colonies.

Schema 2 added `dispensing` / `dispensed` and `picks.dispense_before_ul`; a journal of schema 1
opens as it is (the column is added, its `aspirate` phase reads as `aspirating`).
All lengths are metres, angles radians, times Unix seconds.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 2

RUN_ACTIVE_STATES = ("created", "running", "paused", "fault")
"""Run states a restarted orchestrator resumes."""
RUN_FINAL_STATES = ("done", "aborted", "failed")

PICK_PHASES = (
    "pending", "approach", "aspirating", "sampled", "dispensing", "dispensed", "done",
)  # fmt: skip
# phases after which the pick's well may hold its sample: a failed pick keeps its well
WELL_HELD_PHASES = ("sampled", "dispensing", "dispensed", "done")
# the phase names of schema 1, read (and accepted from callers) as their schema-2 names
PHASE_ALIASES = {"aspirate": "aspirating"}
PICK_OUTCOMES = ("picked", "failed", "skipped")

_DDL = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    run_id TEXT PRIMARY KEY,
    station TEXT NOT NULL,
    state TEXT NOT NULL,
    request TEXT NOT NULL,
    image_path TEXT,
    hover_joints TEXT,
    camera_info TEXT,
    phase_times TEXT NOT NULL DEFAULT '{}',
    message TEXT,
    created_s REAL NOT NULL,
    updated_s REAL NOT NULL,
    finished_s REAL
);
CREATE TABLE IF NOT EXISTS detections (
    run_id TEXT NOT NULL REFERENCES runs(run_id),
    colony_id INTEGER NOT NULL,
    centroid_u REAL, centroid_v REAL,
    pick_u REAL NOT NULL, pick_v REAL NOT NULL,
    area_px REAL, bbox TEXT, score REAL,
    pickable INTEGER NOT NULL,
    reason TEXT,
    target TEXT,
    features TEXT,
    PRIMARY KEY (run_id, colony_id)
);
CREATE TABLE IF NOT EXISTS picks (
    run_id TEXT NOT NULL REFERENCES runs(run_id),
    colony_id INTEGER NOT NULL,
    order_idx INTEGER NOT NULL,
    phase TEXT NOT NULL DEFAULT 'pending',
    outcome TEXT,
    reason TEXT,
    slot INTEGER,
    target TEXT,
    joints_sent TEXT,
    joints_reached TEXT,
    reached_point TEXT,
    compute_s REAL,
    attempts INTEGER NOT NULL DEFAULT 0,
    phase_times TEXT NOT NULL DEFAULT '{}',
    started_s REAL,
    finished_s REAL,
    held_before_ul REAL,
    dispense_before_ul REAL,
    intent_boot_s REAL,
    PRIMARY KEY (run_id, colony_id),
    FOREIGN KEY (run_id, colony_id) REFERENCES detections(run_id, colony_id)
);
CREATE UNIQUE INDEX IF NOT EXISTS picks_slot ON picks(run_id, slot) WHERE slot IS NOT NULL;
CREATE TABLE IF NOT EXISTS plates (
    destination TEXT NOT NULL,
    generation INTEGER NOT NULL,
    started_s REAL NOT NULL,
    retired_s REAL,
    PRIMARY KEY (destination, generation)
);
CREATE TABLE IF NOT EXISTS wells (
    destination TEXT NOT NULL,
    generation INTEGER NOT NULL,
    slot INTEGER NOT NULL,
    well TEXT NOT NULL,
    run_id TEXT NOT NULL,
    colony_id INTEGER NOT NULL,
    claimed_s REAL NOT NULL,
    PRIMARY KEY (destination, generation, slot),
    FOREIGN KEY (destination, generation) REFERENCES plates(destination, generation)
);
"""


class JournalError(RuntimeError):
    """A journal operation that breaks its rules (unknown run, colony picked twice, bad phase)."""


class DestinationFull(JournalError):
    """Every slot of a destination's plate is used: retire it or choose another."""

    def __init__(self, destination: str, n_slots: int) -> None:
        super().__init__(
            f"destination {destination} is full: retire it or choose another "
            f"(all {n_slots} wells used)"
        )
        self.destination = destination
        self.n_slots = n_slots


@dataclass
class WellRecord:
    """One used well of a destination: which plate of it, which slot, and the pick that holds it."""

    destination: str
    plate: int
    slot: int
    well: str
    run_id: str
    colony_id: int
    claimed_s: float


@dataclass
class DetectionRecord:
    """One colony found by vision in a run's image.

    Pixel values are in the `image` frame; `target` is (x, y, z) on the agar in `base` [m], or None
    when the pixel could not be turned into a point.
    """

    colony_id: int
    pick_u: float
    pick_v: float
    pickable: bool
    centroid_u: float | None = None
    centroid_v: float | None = None
    area_px: float | None = None
    bbox: list[float] | None = None
    score: float | None = None
    reason: str | None = None
    target: list[float] | None = None
    # what a selection judges, in mm (docs/architecture.md, Selection); None before selection
    features: dict[str, Any] | None = None


@dataclass
class PickRecord:
    """One planned pick and everything measured about it (SI units, Unix seconds)."""

    run_id: str
    colony_id: int
    order_idx: int
    phase: str
    outcome: str | None = None
    reason: str | None = None
    slot: int | None = None
    target: list[float] | None = None
    joints_sent: dict[str, float] | None = None
    joints_reached: dict[str, float] | None = None
    reached_point: list[float] | None = None
    compute_s: float | None = None
    attempts: int = 0
    phase_times: dict[str, float] = field(default_factory=dict)
    started_s: float | None = None
    finished_s: float | None = None
    held_before_ul: float | None = None  # syringe volume when the aspirate was sent [uL]
    dispense_before_ul: float | None = None  # syringe volume when the dispense was sent [uL]
    intent_boot_s: float | None = None  # the arm's firmware run (`booted_s`) of the last intent
    destination: str | None = None  # the named destination the slot belongs to
    well: str | None = None  # the slot's name: A1..H12 on a 96-well plate, S1.. on a dish


@dataclass
class RunRecord:
    """One run: its request, state and what was captured."""

    run_id: str
    station: str
    state: str
    request: dict[str, Any]
    image_path: str | None
    hover_joints: dict[str, float] | None
    camera_info: dict[str, Any] | None
    phase_times: dict[str, float]
    message: str | None
    created_s: float
    updated_s: float
    finished_s: float | None


def _dump(value: Any) -> str | None:
    return None if value is None else json.dumps(value)


def _load(text: str | None) -> Any:
    return None if text is None else json.loads(text)


class JournalInUse(JournalError):
    """Another orchestrator process holds the journal (one station, one orchestrator)."""


class JournalLock:
    """The orchestrator's hold on its journal: an exclusive `flock` on `<journal>.lock`.

    Two orchestrators on one journal would run the same run twice (each resumes it, each claims
    its wells). The lock is the process's for as long as it lives: the kernel drops it when the
    process ends, however it ends, so a restarted orchestrator takes it at once. Readers (the
    report, the view) take no lock. Raises `JournalInUse` naming the holder's pid.
    """

    def __init__(self, journal_path: str | Path) -> None:
        import fcntl
        import os

        self.path = Path(f"{journal_path}.lock")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: Any = open(self.path, "a+", encoding="utf-8")  # noqa: SIM115
        try:
            fcntl.flock(self._f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._f.seek(0)
            holder = self._f.read().strip() or "unknown"
            self._f.close()
            raise JournalInUse(
                f"another orchestrator (pid {holder}) has the journal {journal_path} open: "
                "one station has one orchestrator; stop the other first"
            ) from None
        self._f.seek(0)
        self._f.truncate()
        self._f.write(f"{os.getpid()}\n")
        self._f.flush()

    def close(self) -> None:
        """Let the journal go (idempotent)."""
        if not self._f.closed:
            self._f.close()


class Journal:
    """The SQLite journal of one station; safe to share between threads of one process.

    Every write is its own transaction, committed before the method returns, so a SIGKILL right
    after a call keeps what the call wrote.
    """

    def __init__(self, path: str | Path, readonly: bool = False) -> None:
        """Open (create, migrate) the journal at `path`.

        `readonly=True` is for readers beside a live orchestrator (the report, the view): the file
        must exist at this colonypick's schema, nothing is created or migrated, and a write
        fails in SQLite. Raises `JournalError` for a missing, older or newer journal.
        """
        self.path = Path(path)
        self._lock = threading.RLock()
        if readonly:
            self._open_readonly()
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(
            str(self.path), isolation_level=None, check_same_thread=False, timeout=10.0
        )
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_DDL)
        row = self._db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        if row is not None and int(row[0]) > SCHEMA_VERSION:
            # an older orchestrator does not know the newer phases: it could dispense twice
            self._db.close()
            raise JournalError(
                f"{self.path} is at journal schema {row[0]}, newer than this colonypick's "
                f"{SCHEMA_VERSION}: upgrade colonypick (or use another journal)"
            )
        cols = {r["name"] for r in self._db.execute("PRAGMA table_info(picks)")}
        if "held_before_ul" not in cols:  # a journal written before the aspirate phase existed
            self._db.execute("ALTER TABLE picks ADD COLUMN held_before_ul REAL")
        for col in ("destination TEXT", "well TEXT", "generation INTEGER"):
            if col.split()[0] not in cols:  # written before destinations were named
                self._db.execute(f"ALTER TABLE picks ADD COLUMN {col}")
        if "dispense_before_ul" not in cols:  # schema 1: no dispense intent
            self._db.execute("ALTER TABLE picks ADD COLUMN dispense_before_ul REAL")
        if "intent_boot_s" not in cols:  # written before intents named the firmware run
            self._db.execute("ALTER TABLE picks ADD COLUMN intent_boot_s REAL")
        dcols = {r["name"] for r in self._db.execute("PRAGMA table_info(detections)")}
        if "features" not in dcols:  # written before selection by features
            self._db.execute("ALTER TABLE detections ADD COLUMN features TEXT")
        with self._tx() as db:
            for old, new in PHASE_ALIASES.items():  # schema 1's names of the same phases
                db.execute("UPDATE picks SET phase=? WHERE phase=?", (new, old))
            db.execute(
                "INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)",
                (str(SCHEMA_VERSION),),
            )
            db.execute(
                "UPDATE meta SET value=? WHERE key='schema_version' AND CAST(value AS INTEGER) < ?",
                (str(SCHEMA_VERSION), SCHEMA_VERSION),
            )

    def _open_readonly(self) -> None:
        from urllib.parse import quote

        if not self.path.is_file():
            raise JournalError(f"no journal at {self.path}")
        uri = f"file:{quote(str(self.path.resolve()))}?mode=ro"
        self._db = sqlite3.connect(uri, uri=True, check_same_thread=False, timeout=10.0)
        self._db.row_factory = sqlite3.Row
        try:
            row = self._db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        except sqlite3.DatabaseError as exc:
            self._db.close()
            old = "no such table" in str(exc)
            what = "is not a colonypick journal" if old else "cannot be read"
            raise JournalError(f"{self.path} {what}: {exc}") from exc
        version = int(row[0]) if row is not None else 0
        if version != SCHEMA_VERSION:
            self._db.close()
            raise JournalError(
                f"{self.path} is at journal schema {version}, this colonypick reads "
                f"{SCHEMA_VERSION}: "
                + ("upgrade colonypick" if version > SCHEMA_VERSION else
                   "let this colonypick's orchestrator open it once (it migrates it)")
            )  # fmt: skip

    def schema_version(self) -> int:
        """The schema version the journal file is at (after this opening's migration)."""
        with self._lock:
            row = self._db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        return int(row[0])

    def close(self) -> None:
        """Close the database connection."""
        with self._lock:
            self._db.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def journal_mode(self) -> str:
        """The SQLite journal mode in use (`wal`)."""
        with self._lock:
            return str(self._db.execute("PRAGMA journal_mode").fetchone()[0])

    # runs -----------------------------------------------------------------------------------------

    def create_run(self, run_id: str, station: str, request: dict[str, Any]) -> RunRecord:
        """Record a new run in state `created`; `request` is the run request as a JSON-able dict."""
        now = time.time()
        with self._tx() as db:
            if db.execute("SELECT 1 FROM runs WHERE run_id=?", (run_id,)).fetchone():
                raise JournalError(f"run {run_id!r} already exists")
            db.execute(
                "INSERT INTO runs(run_id, station, state, request, created_s, updated_s)"
                " VALUES (?, ?, 'created', ?, ?, ?)",
                (run_id, station, json.dumps(request), now, now),
            )
        return self.run(run_id)

    def run(self, run_id: str) -> RunRecord:
        """The run `run_id`; raises JournalError if there is none."""
        with self._lock:
            row = self._db.execute("SELECT * FROM runs WHERE run_id=?", (run_id,)).fetchone()
        if row is None:
            raise JournalError(f"no run {run_id!r} in {self.path}")
        return RunRecord(
            run_id=row["run_id"],
            station=row["station"],
            state=row["state"],
            request=json.loads(row["request"]),
            image_path=row["image_path"],
            hover_joints=_load(row["hover_joints"]),
            camera_info=_load(row["camera_info"]),
            phase_times=json.loads(row["phase_times"]),
            message=row["message"],
            created_s=row["created_s"],
            updated_s=row["updated_s"],
            finished_s=row["finished_s"],
        )

    def runs(self) -> list[RunRecord]:
        """Every run, oldest first."""
        with self._lock:
            ids = [r[0] for r in self._db.execute("SELECT run_id FROM runs ORDER BY created_s")]
        return [self.run(i) for i in ids]

    def unfinished_run(self, station: str) -> RunRecord | None:
        """The newest run of `station` that has not reached a final state, or None."""
        marks = ",".join("?" * len(RUN_ACTIVE_STATES))
        with self._lock:
            row = self._db.execute(
                f"SELECT run_id FROM runs WHERE station=? AND state IN ({marks})"
                " ORDER BY created_s DESC LIMIT 1",
                (station, *RUN_ACTIVE_STATES),
            ).fetchone()
        return None if row is None else self.run(row[0])

    def set_run_state(self, run_id: str, state: str, message: str | None = None) -> None:
        """Set the run's state (created, running, paused, fault, done, aborted, failed)."""
        if state not in RUN_ACTIVE_STATES + RUN_FINAL_STATES:
            raise JournalError(f"unknown run state {state!r}")
        now = time.time()
        finished = now if state in RUN_FINAL_STATES else None
        with self._tx() as db:
            cur = db.execute(
                "UPDATE runs SET state=?, message=COALESCE(?, message), updated_s=?,"
                " finished_s=COALESCE(?, finished_s) WHERE run_id=?",
                (state, message, now, finished, run_id),
            )
            if cur.rowcount == 0:
                raise JournalError(f"no run {run_id!r}")

    def set_capture(
        self,
        run_id: str,
        image_path: str,
        hover_joints: dict[str, float],
        camera_info: dict[str, Any] | None = None,
    ) -> None:
        """Record the captured image, the joints it was taken at [rad] and the camera header."""
        with self._tx() as db:
            db.execute(
                "UPDATE runs SET image_path=?, hover_joints=?, camera_info=?, updated_s=?"
                " WHERE run_id=?",
                (image_path, json.dumps(hover_joints), _dump(camera_info), time.time(), run_id),
            )

    def add_run_phase_time(self, run_id: str, phase: str, seconds: float) -> None:
        """Add `seconds` to the run-level time of `phase` (hover, capture, segment, plan, ...)."""
        with self._tx() as db:
            row = db.execute("SELECT phase_times FROM runs WHERE run_id=?", (run_id,)).fetchone()
            if row is None:
                raise JournalError(f"no run {run_id!r}")
            times = json.loads(row[0])
            times[phase] = times.get(phase, 0.0) + float(seconds)
            db.execute("UPDATE runs SET phase_times=? WHERE run_id=?", (json.dumps(times), run_id))

    # detections and the plan ---------------------------------------------------------------------

    def add_detections(self, run_id: str, detections: Sequence[DetectionRecord]) -> None:
        """Record every colony vision found, replacing those of an earlier attempt at the run."""
        with self._tx() as db:
            if db.execute("SELECT 1 FROM picks WHERE run_id=? LIMIT 1", (run_id,)).fetchone():
                raise JournalError(f"run {run_id!r} is already planned; detections are final")
            db.execute("DELETE FROM detections WHERE run_id=?", (run_id,))
            db.executemany(
                "INSERT INTO detections(run_id, colony_id, centroid_u, centroid_v, pick_u, pick_v,"
                " area_px, bbox, score, pickable, reason, target, features)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    (
                        run_id,
                        d.colony_id,
                        d.centroid_u,
                        d.centroid_v,
                        d.pick_u,
                        d.pick_v,
                        d.area_px,
                        _dump(d.bbox),
                        d.score,
                        int(d.pickable),
                        d.reason,
                        _dump(d.target),
                        _dump(d.features),
                    )
                    for d in detections
                ],
            )

    def detections(self, run_id: str) -> list[DetectionRecord]:
        """The run's detections in colony id order."""
        with self._lock:
            rows = self._db.execute(
                "SELECT * FROM detections WHERE run_id=? ORDER BY colony_id", (run_id,)
            ).fetchall()
        return [
            DetectionRecord(
                colony_id=r["colony_id"],
                pick_u=r["pick_u"],
                pick_v=r["pick_v"],
                pickable=bool(r["pickable"]),
                centroid_u=r["centroid_u"],
                centroid_v=r["centroid_v"],
                area_px=r["area_px"],
                bbox=_load(r["bbox"]),
                score=r["score"],
                reason=r["reason"],
                target=_load(r["target"]),
                features=_load(r["features"]),
            )
            for r in rows
        ]

    def plan(self, run_id: str, order: Sequence[int]) -> None:
        """Create one pending pick per colony id in `order` (travel order); only once per run."""
        if len(set(order)) != len(order):
            raise JournalError("a colony appears twice in the plan")
        with self._tx() as db:
            if db.execute("SELECT 1 FROM picks WHERE run_id=? LIMIT 1", (run_id,)).fetchone():
                raise JournalError(f"run {run_id!r} is already planned")
            for idx, cid in enumerate(order):
                det = db.execute(
                    "SELECT pickable, target FROM detections WHERE run_id=? AND colony_id=?",
                    (run_id, cid),
                ).fetchone()
                if det is None:
                    raise JournalError(f"colony {cid} is not a detection of run {run_id!r}")
                if not det["pickable"]:
                    raise JournalError(f"colony {cid} is not pickable")
                db.execute(
                    "INSERT INTO picks(run_id, colony_id, order_idx, target) VALUES (?, ?, ?, ?)",
                    (run_id, cid, idx, det["target"]),
                )

    def is_planned(self, run_id: str) -> bool:
        """Whether the run has its pick list."""
        with self._lock:
            return (
                self._db.execute("SELECT 1 FROM picks WHERE run_id=? LIMIT 1", (run_id,)).fetchone()
                is not None
            )

    # picks ----------------------------------------------------------------------------------------

    def _pick_from_row(self, r: sqlite3.Row) -> PickRecord:
        return PickRecord(
            run_id=r["run_id"],
            colony_id=r["colony_id"],
            order_idx=r["order_idx"],
            phase=r["phase"],
            outcome=r["outcome"],
            reason=r["reason"],
            slot=r["slot"],
            target=_load(r["target"]),
            joints_sent=_load(r["joints_sent"]),
            joints_reached=_load(r["joints_reached"]),
            reached_point=_load(r["reached_point"]),
            compute_s=r["compute_s"],
            attempts=r["attempts"],
            phase_times=json.loads(r["phase_times"]),
            started_s=r["started_s"],
            finished_s=r["finished_s"],
            held_before_ul=r["held_before_ul"],
            dispense_before_ul=r["dispense_before_ul"],
            intent_boot_s=r["intent_boot_s"],
            destination=r["destination"],
            well=r["well"],
        )

    def picks(self, run_id: str) -> list[PickRecord]:
        """Every pick of the run in travel order."""
        with self._lock:
            rows = self._db.execute(
                "SELECT * FROM picks WHERE run_id=? ORDER BY order_idx", (run_id,)
            ).fetchall()
        return [self._pick_from_row(r) for r in rows]

    def pick(self, run_id: str, colony_id: int) -> PickRecord:
        """One pick; raises JournalError if the colony is not planned."""
        with self._lock:
            r = self._db.execute(
                "SELECT * FROM picks WHERE run_id=? AND colony_id=?", (run_id, colony_id)
            ).fetchone()
        if r is None:
            raise JournalError(f"colony {colony_id} is not planned in run {run_id!r}")
        return self._pick_from_row(r)

    def next_pick(self, run_id: str) -> PickRecord | None:
        """The pick to work on: an interrupted one first (resume), then the next pending one."""
        with self._lock:
            r = self._db.execute(
                "SELECT * FROM picks WHERE run_id=? AND outcome IS NULL"
                " ORDER BY (phase = 'pending'), order_idx LIMIT 1",
                (run_id,),
            ).fetchone()
        return None if r is None else self._pick_from_row(r)

    def begin_pick(
        self,
        run_id: str,
        colony_id: int,
        n_slots: int | None = None,
        *,
        destination: str | None = None,
        wells: Sequence[str] | None = None,
    ) -> PickRecord:
        """Start (or restart) work on a pick: count the attempt, give it the next free slot.

        A pick keeps the slot it was given the first time. With `destination` the slot is the
        first well of that destination's current plate that no pick of any run holds (`wells`:
        the slot names in fill order, their count the number of slots), claimed in this same
        transaction; without it, the first slot this run has not used (`n_slots` of them).
        Raises JournalError if the pick is finished, or DestinationFull when every slot is used.
        """
        now = time.time()
        with self._tx() as db:
            r = _open_pick(db, run_id, colony_id, "outcome, slot")
            slot = r["slot"]
            if slot is None and destination is not None:
                names = list(wells or [])
                gen = _current_plate(db, destination, now)
                used = {
                    row[0]
                    for row in db.execute(
                        "SELECT slot FROM wells WHERE destination=? AND generation=?",
                        (destination, gen),
                    )
                }
                free = [k for k in range(len(names)) if k not in used]
                if not free:
                    raise DestinationFull(destination, len(names))
                slot = free[0]
                db.execute(
                    "INSERT INTO wells(destination, generation, slot, well, run_id, colony_id,"
                    " claimed_s) VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (destination, gen, slot, names[slot], run_id, colony_id, now),
                )
                db.execute(
                    "UPDATE picks SET destination=?, well=?, generation=?"
                    " WHERE run_id=? AND colony_id=?",
                    (destination, names[slot], gen, run_id, colony_id),
                )
            elif slot is None:
                used = {
                    row[0]
                    for row in db.execute(
                        "SELECT slot FROM picks WHERE run_id=? AND slot IS NOT NULL", (run_id,)
                    )
                }
                slot = 0
                while slot in used:
                    slot += 1
                if n_slots is not None and slot >= n_slots:
                    raise JournalError(f"destination full: all {n_slots} slots are used")
            db.execute(
                "UPDATE picks SET slot=?, attempts=attempts+1, started_s=COALESCE(started_s, ?)"
                " WHERE run_id=? AND colony_id=?",
                (slot, now, run_id, colony_id),
            )
        return self.pick(run_id, colony_id)

    def update_pick(
        self,
        run_id: str,
        colony_id: int,
        *,
        phase: str | None = None,
        target: Sequence[float] | None = None,
        joints_sent: dict[str, float] | None = None,
        joints_reached: dict[str, float] | None = None,
        reached_point: Sequence[float] | None = None,
        compute_s: float | None = None,
        phase_time: tuple[str, float] | None = None,
        held_before_ul: float | None = None,
        dispense_before_ul: float | None = None,
        intent_boot_s: float | None = None,
    ) -> None:
        """Store what was measured on an unfinished pick; `phase` only moves forward.

        `phase_time` is (phase name, seconds) and adds to that phase's time. `held_before_ul` /
        `dispense_before_ul` are the syringe volumes read just before the aspirate / dispense was
        sent [uL], stored with its intent (`aspirating` / `dispensing`), and `intent_boot_s` the
        arm's firmware run they were read in (`ArmState.booted_s`: compared for equality only,
        as it is another machine's clock). `aspirate` is accepted as schema 1's name of
        `aspirating`.
        """
        if phase is not None:
            phase = PHASE_ALIASES.get(phase, phase)
        with self._tx() as db:
            r = _open_pick(db, run_id, colony_id, "phase, outcome, phase_times")
            sets: list[str] = []
            vals: list[Any] = []
            if phase is not None:
                if phase not in PICK_PHASES:
                    raise JournalError(f"unknown pick phase {phase!r}")
                if PICK_PHASES.index(phase) < PICK_PHASES.index(r["phase"]):
                    raise JournalError(
                        f"colony {colony_id}: phase cannot go back from {r['phase']} to {phase}"
                    )
                sets.append("phase=?")
                vals.append(phase)
            for name, value in (
                ("target", target),
                ("joints_sent", joints_sent),
                ("joints_reached", joints_reached),
                ("reached_point", reached_point),
            ):
                if value is not None:
                    sets.append(f"{name}=?")
                    vals.append(json.dumps(list(value) if not isinstance(value, dict) else value))
            for name, vol in (
                ("held_before_ul", held_before_ul),
                ("dispense_before_ul", dispense_before_ul),
                ("intent_boot_s", intent_boot_s),
            ):
                if vol is not None:
                    sets.append(f"{name}=?")
                    vals.append(float(vol))
            if compute_s is not None:
                sets.append("compute_s=COALESCE(compute_s, 0) + ?")
                vals.append(float(compute_s))
            if phase_time is not None:
                times = json.loads(r["phase_times"])
                times[phase_time[0]] = times.get(phase_time[0], 0.0) + float(phase_time[1])
                sets.append("phase_times=?")
                vals.append(json.dumps(times))
            if sets:
                db.execute(
                    f"UPDATE picks SET {', '.join(sets)} WHERE run_id=? AND colony_id=?",
                    (*vals, run_id, colony_id),
                )

    def finish_pick(
        self, run_id: str, colony_id: int, outcome: str, reason: str | None = None
    ) -> None:
        """Close a pick as picked, failed or skipped (with the reason); only once.

        `picked` needs the pick `dispensed`. A failed or skipped pick frees its well only before
        its sample (see `WELL_HELD_PHASES`): a well that may hold a sample is never given again.
        """
        if outcome not in PICK_OUTCOMES:
            raise JournalError(f"unknown outcome {outcome!r}")
        with self._tx() as db:
            r = _open_pick(db, run_id, colony_id, "outcome, phase, destination, generation, slot")
            if outcome == "picked" and r["phase"] != "dispensed":
                raise JournalError(f"colony {colony_id} cannot be picked from phase {r['phase']}")
            phase = "done" if outcome == "picked" else r["phase"]
            # A failed pick frees its slot only if nothing can have been put there.
            keep_slot = outcome == "picked" or r["phase"] in WELL_HELD_PHASES
            if not keep_slot and r["destination"] is not None and r["slot"] is not None:
                db.execute(
                    "DELETE FROM wells WHERE destination=? AND generation=? AND slot=?"
                    " AND run_id=? AND colony_id=?",
                    (r["destination"], r["generation"], r["slot"], run_id, colony_id),
                )
            db.execute(
                "UPDATE picks SET outcome=?, reason=?, phase=?, finished_s=?,"
                " slot=CASE WHEN ? THEN slot ELSE NULL END,"
                " well=CASE WHEN ? THEN well ELSE NULL END WHERE run_id=? AND colony_id=?",
                (outcome, reason, phase, time.time(), int(keep_slot), int(keep_slot), run_id,
                 colony_id),
            )  # fmt: skip

    def counts(self, run_id: str) -> dict[str, int]:
        """Found, pickable, planned, picked, failed, skipped and remaining picks of the run."""
        with self._lock:
            det = self._db.execute(
                "SELECT COUNT(*), COALESCE(SUM(pickable), 0) FROM detections WHERE run_id=?",
                (run_id,),
            ).fetchone()
            rows = self._db.execute(
                "SELECT COALESCE(outcome, 'remaining'), COUNT(*) FROM picks WHERE run_id=?"
                " GROUP BY 1",
                (run_id,),
            ).fetchall()
        by = {r[0]: r[1] for r in rows}
        return {
            "found": int(det[0]),
            "pickable": int(det[1]),
            "planned": sum(by.values()),
            "picked": by.get("picked", 0),
            "failed": by.get("failed", 0),
            "skipped": by.get("skipped", 0),
            "remaining": by.get("remaining", 0),
        }

    # destinations ---------------------------------------------------------------------------------

    def used_wells(self, destination: str) -> list[WellRecord]:
        """The wells of `destination`'s current plate that picks hold, in slot order."""
        with self._lock:
            row = self._db.execute(
                "SELECT MAX(generation) FROM plates WHERE destination=? AND retired_s IS NULL",
                (destination,),
            ).fetchone()
            if row is None or row[0] is None:
                return []
            rows = self._db.execute(
                "SELECT * FROM wells WHERE destination=? AND generation=? ORDER BY slot",
                (destination, row[0]),
            ).fetchall()
        return [_well_from_row(r) for r in rows]

    def run_plates(self, run_id: str) -> list[tuple[str, int]]:
        """(destination, plate) of every destination plate the run dispensed (or claimed) into."""
        with self._lock:
            rows = self._db.execute(
                "SELECT DISTINCT destination, generation FROM wells WHERE run_id=? "
                "ORDER BY destination, generation",
                (run_id,),
            ).fetchall()
        return [(str(r[0]), int(r[1])) for r in rows]

    def plate_wells(self, destination: str, plate: int) -> list[WellRecord]:
        """Every used well of one plate of `destination` (retired or not), in slot order."""
        with self._lock:
            rows = self._db.execute(
                "SELECT * FROM wells WHERE destination=? AND generation=? ORDER BY slot",
                (destination, plate),
            ).fetchall()
        return [_well_from_row(r) for r in rows]

    def well_history(self, destination: str) -> list[WellRecord]:
        """Every well `destination` has had used, retired plates included, oldest plate first."""
        with self._lock:
            rows = self._db.execute(
                "SELECT * FROM wells WHERE destination=? ORDER BY generation, slot",
                (destination,),
            ).fetchall()
        return [_well_from_row(r) for r in rows]

    def plate_generation(self, destination: str) -> int:
        """The number of `destination`'s current plate (1 for the first; the next after retire)."""
        with self._lock:
            row = self._db.execute(
                "SELECT MAX(generation), SUM(retired_s IS NULL) FROM plates WHERE destination=?",
                (destination,),
            ).fetchone()
        if row[0] is None:
            return 1
        return int(row[0]) if row[1] else int(row[0]) + 1

    def retire(self, destination: str) -> int:
        """Mark `destination`'s current plate taken away; returns how many used wells it had.

        The next claim starts a new, empty plate of that name at its first well; the retired
        plate's wells stay in the history. Raises JournalError while an unfinished pick of an
        active run holds a well of it.
        """
        now = time.time()
        with self._tx() as db:
            row = db.execute(
                "SELECT generation FROM plates WHERE destination=? AND retired_s IS NULL",
                (destination,),
            ).fetchone()
            if row is None:
                return 0
            gen = row[0]
            busy = db.execute(
                "SELECT p.run_id FROM picks p JOIN runs r ON r.run_id = p.run_id"
                " WHERE p.destination=? AND p.generation=? AND p.outcome IS NULL"
                f" AND r.state IN ({','.join('?' * len(RUN_ACTIVE_STATES))}) LIMIT 1",
                (destination, gen, *RUN_ACTIVE_STATES),
            ).fetchone()
            if busy is not None:
                raise JournalError(
                    f"destination {destination} is in use by run {busy[0]}: finish or abort it"
                )
            n = db.execute(
                "SELECT COUNT(*) FROM wells WHERE destination=? AND generation=?",
                (destination, gen),
            ).fetchone()[0]
            db.execute(
                "UPDATE plates SET retired_s=? WHERE destination=? AND generation=?",
                (now, destination, gen),
            )
        return int(n)

    # export ---------------------------------------------------------------------------------------

    def export(self, run_id: str) -> dict[str, Any]:
        """The whole run as one JSON-able dict: run, detections and picks."""
        run = self.run(run_id)
        return {
            "run": asdict(run),
            "counts": self.counts(run_id),
            "detections": [asdict(d) for d in self.detections(run_id)],
            "picks": [asdict(p) for p in self.picks(run_id)],
        }

    def export_json(self, run_id: str, path: str | Path | None = None) -> str:
        """The run as JSON text; also written to `path` when given."""
        text = json.dumps(self.export(run_id), indent=2)
        if path is not None:
            Path(path).write_text(text)
        return text

    def export_csv(self, run_id: str, path: str | Path | None = None) -> str:
        """One CSV row per pick: target, joints, reached point (m, rad), outcome, times."""
        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(
            [
                "run_id", "colony_id", "order_idx", "outcome", "reason", "phase", "slot",
                "destination", "well",
                "target_x_m", "target_y_m", "target_z_m",
                "reached_x_m", "reached_y_m", "reached_z_m",
                "joints_sent_rad", "joints_reached_rad", "compute_s", "attempts",
                "started_s", "finished_s",
            ]
        )  # fmt: skip
        for p in self.picks(run_id):
            none3: list[float | None] = [None, None, None]
            t = list(p.target) if p.target else none3
            q = list(p.reached_point) if p.reached_point else none3
            w.writerow(
                [
                    p.run_id, p.colony_id, p.order_idx, p.outcome or "", p.reason or "", p.phase,
                    "" if p.slot is None else p.slot, p.destination or "", p.well or "", *t, *q,
                    json.dumps(p.joints_sent) if p.joints_sent else "",
                    json.dumps(p.joints_reached) if p.joints_reached else "",
                    "" if p.compute_s is None else p.compute_s, p.attempts,
                    "" if p.started_s is None else p.started_s,
                    "" if p.finished_s is None else p.finished_s,
                ]
            )  # fmt: skip
        text = buf.getvalue()
        if path is not None:
            Path(path).write_text(text)
        return text


def _current_plate(db: sqlite3.Connection, destination: str, now: float) -> int:
    """The generation of `destination`'s current plate, starting a new one if there is none."""
    row = db.execute(
        "SELECT generation FROM plates WHERE destination=? AND retired_s IS NULL", (destination,)
    ).fetchone()
    if row is not None:
        return int(row[0])
    last = db.execute(
        "SELECT COALESCE(MAX(generation), 0) FROM plates WHERE destination=?", (destination,)
    ).fetchone()[0]
    db.execute(
        "INSERT INTO plates(destination, generation, started_s) VALUES (?, ?, ?)",
        (destination, int(last) + 1, now),
    )
    return int(last) + 1


def _well_from_row(r: sqlite3.Row) -> WellRecord:
    return WellRecord(
        destination=r["destination"], plate=r["generation"], slot=r["slot"], well=r["well"],
        run_id=r["run_id"], colony_id=r["colony_id"], claimed_s=r["claimed_s"],
    )  # fmt: skip


def _open_pick(db: sqlite3.Connection, run_id: str, colony_id: int, cols: str) -> sqlite3.Row:
    """The row (`cols`, which must include `outcome`) of an unfinished pick, or JournalError."""
    r = db.execute(
        f"SELECT {cols} FROM picks WHERE run_id=? AND colony_id=?", (run_id, colony_id)
    ).fetchone()
    if r is None:
        raise JournalError(f"colony {colony_id} is not planned in run {run_id!r}")
    if r["outcome"] is not None:
        raise JournalError(f"colony {colony_id} is already finished ({r['outcome']})")
    return r
