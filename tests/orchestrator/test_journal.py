"""The journal on real SQLite files: rules, crash safety, resume, export."""

from __future__ import annotations

import csv
import io
import json
import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from colonypick.services.orchestrator.journal import DetectionRecord, Journal, JournalError

REPO = Path(__file__).resolve().parents[2]


def _dets(n: int, unpickable: tuple[int, ...] = ()) -> list[DetectionRecord]:
    return [
        DetectionRecord(
            colony_id=i,
            pick_u=100.0 + i,
            pick_v=200.0 + i,
            pickable=i not in unpickable,
            reason="isolation" if i in unpickable else None,
            target=[0.2 + 0.01 * i, 0.0, 0.01],
        )
        for i in range(1, n + 1)
    ]


def _planned(tmp_path: Path, n: int = 4) -> Journal:
    j = Journal(tmp_path / "journal.sqlite")
    j.create_run("r1", "local", {"plate": "p"})
    j.add_detections("r1", _dets(n))
    j.plan("r1", list(range(1, n + 1)))
    return j


def _pick_through(j: Journal, cid: int) -> None:
    j.begin_pick("r1", cid)
    j.update_pick("r1", cid, phase="approach", joints_sent={"base_yaw": 0.1})
    j.update_pick(
        "r1",
        cid,
        phase="sampled",
        joints_reached={"base_yaw": 0.1001},
        reached_point=[0.2, 0.0, 0.01],
    )
    j.update_pick("r1", cid, phase="dispensing", dispense_before_ul=2.0)
    j.update_pick("r1", cid, phase="dispensed")
    j.finish_pick("r1", cid, "picked")


def test_it_uses_wal_on_a_real_file(tmp_path: Path) -> None:
    j = Journal(tmp_path / "j.sqlite")
    assert j.journal_mode() == "wal"
    assert (tmp_path / "j.sqlite").exists()


def test_it_refuses_to_pick_a_colony_twice(tmp_path: Path) -> None:
    j = _planned(tmp_path)
    _pick_through(j, 1)
    with pytest.raises(JournalError, match="already finished"):
        j.begin_pick("r1", 1)
    with pytest.raises(JournalError, match="already finished"):
        j.finish_pick("r1", 1, "picked")
    assert j.counts("r1")["picked"] == 1


def test_it_refuses_a_picked_outcome_before_the_sample(tmp_path: Path) -> None:
    j = _planned(tmp_path)
    j.begin_pick("r1", 1)
    j.update_pick("r1", 1, phase="approach")
    with pytest.raises(JournalError, match="cannot be picked"):
        j.finish_pick("r1", 1, "picked")
    with pytest.raises(JournalError, match="cannot go back"):
        j.update_pick("r1", 1, phase="pending")


def test_it_plans_only_pickable_detections_once(tmp_path: Path) -> None:
    j = Journal(tmp_path / "j.sqlite")
    j.create_run("r1", "local", {})
    j.add_detections("r1", _dets(3, unpickable=(2,)))
    with pytest.raises(JournalError, match="not pickable"):
        j.plan("r1", [1, 2, 3])
    assert not j.is_planned("r1")  # the failed plan left nothing behind
    with pytest.raises(JournalError, match="twice"):
        j.plan("r1", [1, 1])
    j.plan("r1", [3, 1])
    with pytest.raises(JournalError, match="already planned"):
        j.plan("r1", [3, 1])
    assert [p.colony_id for p in j.picks("r1")] == [3, 1]
    assert j.counts("r1") == {
        "found": 3,
        "pickable": 2,
        "planned": 2,
        "picked": 0,
        "failed": 0,
        "skipped": 0,
        "remaining": 2,
    }


def test_slots_are_assigned_in_order_kept_on_retry_and_freed_on_failure(tmp_path: Path) -> None:
    j = _planned(tmp_path, 4)
    assert j.begin_pick("r1", 1).slot == 0
    assert j.begin_pick("r1", 1).slot == 0  # a retry keeps its slot
    assert j.pick("r1", 1).attempts == 2
    assert j.begin_pick("r1", 2).slot == 1
    j.finish_pick("r1", 2, "failed", "unreachable: too far")  # nothing was put in slot 1
    assert j.pick("r1", 2).slot is None
    assert j.begin_pick("r1", 3).slot == 1
    with pytest.raises(JournalError, match="destination full"):
        j.begin_pick("r1", 4, n_slots=2)


def test_next_pick_resumes_the_interrupted_one_first(tmp_path: Path) -> None:
    j = _planned(tmp_path, 3)
    _pick_through(j, 1)
    j.begin_pick("r1", 2)
    j.update_pick("r1", 2, phase="sampled")
    nxt = j.next_pick("r1")
    assert nxt is not None and nxt.colony_id == 2 and nxt.phase == "sampled"
    with pytest.raises(JournalError, match="cannot be picked from phase sampled"):
        j.finish_pick("r1", 2, "picked")  # not dispensed yet
    j.update_pick("r1", 2, phase="dispensed")
    j.finish_pick("r1", 2, "picked")
    nxt = j.next_pick("r1")
    assert nxt is not None and nxt.colony_id == 3 and nxt.phase == "pending"
    j.finish_pick("r1", 3, "failed", "arm fault")
    assert j.next_pick("r1") is None


CRASHER = textwrap.dedent(
    """
    import os, signal, sys
    from colonypick.services.orchestrator.journal import Journal, DetectionRecord
    j = Journal(sys.argv[1])
    j.create_run("r1", "local", {"plate": "p"})
    j.add_detections("r1", [DetectionRecord(colony_id=i, pick_u=1.0, pick_v=2.0, pickable=True,
                                             target=[0.2, 0.0, 0.01]) for i in (1, 2, 3)])
    j.plan("r1", [1, 2, 3])
    j.set_run_state("r1", "running")
    j.begin_pick("r1", 1); j.update_pick("r1", 1, phase="approach")
    j.update_pick("r1", 1, phase="sampled"); j.update_pick("r1", 1, phase="dispensed")
    j.finish_pick("r1", 1, "picked")
    j.begin_pick("r1", 2); j.update_pick("r1", 2, phase="approach")
    j.update_pick("r1", 2, phase="sampled")
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_a_killed_writer_loses_nothing_and_the_run_resumes(tmp_path: Path) -> None:
    db = tmp_path / "station.sqlite"
    proc = subprocess.run(
        [sys.executable, "-c", CRASHER, str(db)], cwd=REPO, capture_output=True, timeout=60
    )
    assert proc.returncode == -9, proc.stderr.decode()
    j = Journal(db)
    run = j.unfinished_run("local")
    assert run is not None and run.run_id == "r1" and run.state == "running"
    assert j.unfinished_run("other") is None
    picks = {p.colony_id: p for p in j.picks("r1")}
    assert picks[1].outcome == "picked" and picks[1].phase == "done"
    assert picks[2].outcome is None and picks[2].phase == "sampled" and picks[2].slot == 1
    nxt = j.next_pick("r1")
    assert nxt is not None and nxt.colony_id == 2
    j.update_pick("r1", 2, phase="dispensed")
    j.finish_pick("r1", 2, "picked")
    _ = j.begin_pick("r1", 3)
    j.update_pick("r1", 3, phase="approach")
    j.update_pick("r1", 3, phase="sampled")
    j.update_pick("r1", 3, phase="dispensed")
    j.finish_pick("r1", 3, "picked")
    j.set_run_state("r1", "done", "nothing found: all samples collected")
    assert j.unfinished_run("local") is None
    assert j.counts("r1")["picked"] == 3
    assert sorted(p.slot for p in j.picks("r1")) == [0, 1, 2]


def test_export_json_and_csv_carry_every_pick(tmp_path: Path) -> None:
    j = _planned(tmp_path, 2)
    _pick_through(j, 1)
    j.begin_pick("r1", 2)
    j.finish_pick("r1", 2, "failed", "unreachable: outside the workspace")
    data = json.loads(j.export_json("r1", tmp_path / "run.json"))
    assert (tmp_path / "run.json").exists()
    assert [p["outcome"] for p in data["picks"]] == ["picked", "failed"]
    assert data["picks"][0]["joints_reached"] == {"base_yaw": 0.1001}
    rows = list(csv.DictReader(io.StringIO(j.export_csv("r1", tmp_path / "run.csv"))))
    assert len(rows) == 2
    assert rows[0]["outcome"] == "picked" and float(rows[0]["reached_x_m"]) == pytest.approx(0.2)
    assert rows[1]["reason"].startswith("unreachable")


def test_a_journal_from_before_the_aspirate_phase_opens_and_gains_its_column(
        tmp_path: Path) -> None:
    import sqlite3

    path = tmp_path / "old.sqlite"
    Journal(path).close()
    db = sqlite3.connect(path)
    db.execute("ALTER TABLE picks DROP COLUMN held_before_ul")  # as the first schema wrote it
    db.commit()
    db.close()
    j = Journal(path)
    j.create_run("r", "local", {})
    j.add_detections("r", [DetectionRecord(colony_id=1, pick_u=1.0, pick_v=2.0, pickable=True,
                                           target=[0.1, 0.0, 0.0])])
    j.plan("r", [1])
    j.begin_pick("r", 1, n_slots=1)
    j.update_pick("r", 1, phase="aspirate", held_before_ul=20.0)
    rec = j.pick("r", 1)
    assert rec.phase == "aspirating" and rec.held_before_ul == 20.0
    with pytest.raises(JournalError, match="cannot be picked"):
        j.finish_pick("r", 1, "picked")  # the sample is not known to be taken
    with pytest.raises(JournalError, match="cannot go back"):
        j.update_pick("r", 1, phase="approach")


WELLS = ["A1", "A2", "A3", "A4"]


@pytest.mark.parametrize(
    ("phases", "kept"),
    [
        ([], False),
        (["approach"], False),
        (["approach", "aspirating"], False),  # the syringe may hold it, the well does not
        (["approach", "aspirating", "sampled"], True),
        (["approach", "aspirating", "sampled", "dispensing"], True),
        (["approach", "aspirating", "sampled", "dispensing", "dispensed"], True),
    ],
)
def test_a_failed_pick_keeps_its_well_once_it_may_hold_the_sample(
    tmp_path: Path, phases: list[str], kept: bool
) -> None:
    j = _planned(tmp_path, 2)
    assert j.begin_pick("r1", 1, destination="plate", wells=WELLS).well == "A1"
    for ph in phases:
        j.update_pick("r1", 1, phase=ph)
    j.finish_pick("r1", 1, "failed", "arm fault")
    assert [w.well for w in j.used_wells("plate")] == (["A1"] if kept else [])
    # the next colony never gets a well that may hold colony 1's sample
    assert j.begin_pick("r1", 2, destination="plate", wells=WELLS).well == ("A2" if kept else "A1")
    j.finish_pick("r1", 2, "skipped", "aborted")
    assert [w.well for w in j.used_wells("plate")] == (["A1"] if kept else [])


def test_a_journal_of_schema_1_opens_and_its_interrupted_pick_resumes(tmp_path: Path) -> None:
    path = tmp_path / "v1.sqlite"
    j = _planned(tmp_path, 2)
    j.close()
    (tmp_path / "journal.sqlite").rename(path)
    # as schema 1 left it: no dispense column, the intent named `aspirate`, version 1
    db = sqlite3.connect(path)
    db.execute("ALTER TABLE picks DROP COLUMN dispense_before_ul")
    db.execute("UPDATE meta SET value='1' WHERE key='schema_version'")
    db.execute(
        "UPDATE picks SET phase='aspirate', held_before_ul=0.0, slot=0, attempts=1"
        " WHERE colony_id=1"
    )
    db.commit()
    db.close()
    j = Journal(path)
    assert j.schema_version() == 2
    nxt = j.next_pick("r1")
    assert nxt is not None and nxt.colony_id == 1
    assert nxt.phase == "aspirating" and nxt.held_before_ul == 0.0
    assert nxt.dispense_before_ul is None
    assert j.begin_pick("r1", 1).slot == 0  # it keeps its slot
    for ph, vol in (("sampled", None), ("dispensing", 2.0), ("dispensed", None)):
        j.update_pick("r1", 1, phase=ph, dispense_before_ul=vol)
    assert j.pick("r1", 1).dispense_before_ul == 2.0
    j.finish_pick("r1", 1, "picked")
    assert j.next_pick("r1").colony_id == 2  # type: ignore[union-attr]
    j.close()
    assert Journal(path).schema_version() == 2  # opening again changes nothing


def test_a_journal_of_a_newer_schema_is_refused_not_misread(tmp_path: Path) -> None:
    """An orchestrator rolled back must not resume picks whose phases it does not know."""
    path = tmp_path / "journal.sqlite"
    Journal(path).close()
    db = sqlite3.connect(path)
    db.execute("UPDATE meta SET value='99' WHERE key='schema_version'")
    db.commit()
    db.close()
    with pytest.raises(JournalError, match="schema 99, newer"):
        Journal(path)
    db = sqlite3.connect(path)  # and the file is left as it was
    assert db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0] == "99"
    db.close()


def test_a_read_only_reader_sees_a_live_writers_picks_and_cannot_change_or_migrate_anything(
    tmp_path: Path,
) -> None:
    path = tmp_path / "journal.sqlite"
    with pytest.raises(JournalError, match="no journal"):
        Journal(path, readonly=True)
    assert not path.exists()  # a reader creates nothing
    j = _planned(tmp_path, 3)
    reader = Journal(path, readonly=True)
    _pick_through(j, 1)  # the orchestrator writes on while the reader is open
    assert [p.outcome for p in reader.picks("r1")] == ["picked", None, None]
    with pytest.raises(sqlite3.OperationalError, match="readonly"):
        reader.finish_pick("r1", 2, "skipped")
    assert [p.outcome for p in j.picks("r1")] == ["picked", None, None]
    reader.close()
    # a journal of an older schema is left for the orchestrator to migrate, not misread
    j._db.execute("UPDATE meta SET value='1' WHERE key='schema_version'")
    j.close()
    with pytest.raises(JournalError, match=r"schema 1.*migrates it"):
        Journal(path, readonly=True)
    raw = sqlite3.connect(path)
    assert raw.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0] == "1"
    raw.close()


def test_report_migrates_an_archived_older_journal_but_only_reads_a_live_orchestrators(
    tmp_path: Path,
) -> None:
    from colonypick.services.orchestrator.journal import JournalLock

    path = tmp_path / "journal.sqlite"
    j = _planned(tmp_path, 2)
    j._db.execute("UPDATE meta SET value='1' WHERE key='schema_version'")
    j.close()

    def report() -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, "-m", "colonypick.cli", "report", "--list", "--journal", str(path)],
            capture_output=True, text=True, timeout=60, cwd=REPO,
        )  # fmt: skip

    live = JournalLock(path)  # an orchestrator holds it: the report only reads, and says why not
    res = report()
    assert res.returncode == 1 and "migrates it" in res.stderr, res.stderr
    live.close()
    res = report()  # nobody holds it: the report opens it as an orchestrator would
    assert res.returncode == 0 and "r1" in res.stdout, res.stdout + res.stderr
    assert Journal(path, readonly=True).schema_version() > 1
