"""The run record the orchestrator writes after every run, and `colonypick report` (real SQLite,
real Zenoh, real images through OpenCV, the real CLI in a subprocess)."""

from __future__ import annotations

import csv
import io
import json
import subprocess
from pathlib import Path

import cv2
import pytest

from colonypick.services.orchestrator import report as report_mod
from colonypick.stack.supervisor import colonypick_argv
from tests.orchestrator.test_destinations import named
from tests.orchestrator.test_runner import COLONIES, harness  # noqa: F401


def _grid(path: Path) -> list[list[str]]:
    return list(csv.reader(io.StringIO(path.read_text())))


def test_every_run_leaves_a_record_with_its_wells_and_the_plate_map(harness) -> None:  # noqa: F811
    h = harness(**named())
    first = h.run(plate="red")
    h.wait_state("DONE")
    second = h.run(plate="<b>blue</b>", max_colonies=2)
    st = h.wait_state("DONE")
    assert st.run_id == second.run_id
    # the status names the record's folder, which the orchestrator wrote itself
    assert st.record is not None
    folder = Path(st.record)
    assert folder == (Path(h.cfg.runs_dir) / second.run_id).resolve()
    for name in ("report.html", "report.md", "picks.csv", "plate_map.csv", "plate_map.png",
                 "run.json", "overlay.png"):  # fmt: skip
        assert (folder / name).stat().st_size > 0, name
    assert (Path(h.cfg.runs_dir) / first.run_id / "report.html").is_file()

    with h.journal() as j:
        picks = [p for p in j.picks(second.run_id) if p.outcome == "picked"]
    assert [p.well for p in picks] == ["A6", "A7"]  # the first run's five wells stay used
    rows = list(csv.DictReader(io.StringIO((folder / "picks.csv").read_text())))
    got = {r["colony_id"]: (r["destination"], r["well"]) for r in rows if r["outcome"] == "picked"}
    assert got == {str(p.colony_id): ("plate-1", p.well) for p in picks}

    # the map is the plate on the bench: both runs' wells, each named by its source plate
    grid = _grid(folder / "plate_map.csv")
    assert grid[0] == ["plate-1 plate 1", *map(str, range(1, 13))]
    assert [r[0] for r in grid[1:]] == list("ABCDEFGH")
    a = grid[1][1:]
    assert all(c.startswith("red:") for c in a[:5]), a
    assert [c.split(":")[0] for c in a[5:7]] == ["<b>blue</b>"] * 2
    assert all(c == "" for row in grid[2:] for c in row[1:]) and a[7:] == [""] * 5
    assert {int(c.split(":")[1]) for c in a[5:7]} == {p.colony_id for p in picks}

    # user text is escaped in the page; every pick shows its well
    html = (folder / "report.html").read_text()
    assert "<b>blue</b>" not in html and "&lt;b&gt;blue&lt;/b&gt;" in html
    assert ">A6<" in html and ">A7<" in html
    assert html.count("pickable, not planned (max_colonies 2)") == len(COLONIES) - 2
    img = cv2.imread(str(folder / "plate_map.png"))
    assert img is not None and img.shape[1] > 12 * 30
    # the page's images are beside it
    for src in ("overlay.png", "plate_map.png"):
        assert f'src="{src}"' in html


def test_report_rebuilds_a_record_from_the_journal_alone(harness, tmp_path) -> None:  # noqa: F811
    h = harness(**named())
    rep = h.run(plate="p7")
    h.wait_state("DONE")
    h.stop_orchestrator()
    journal = h.cfg.journal_file()
    out = tmp_path / "sent"

    def report(*argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            colonypick_argv("report", *argv, "--journal", journal), capture_output=True,
            text=True, timeout=120,
        )  # fmt: skip

    done = report(rep.run_id, "--out", str(out), "--json")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.splitlines()[-1])["folder"] == str(out.resolve())
    # the captured photo comes along, so the folder stands alone
    assert (out / "capture.png").stat().st_size > 0
    assert (out / "report.html").read_text().count("ok\">picked<") == len(COLONIES)
    assert _grid(out / "plate_map.csv")[1][1:6] == [
        f"p7:{p.colony_id}" for p in sorted(h.journal().picks(rep.run_id), key=lambda p: p.slot)
    ]

    listed = report("--list", "--json")
    assert listed.returncode == 0
    assert [r["run_id"] for r in json.loads(listed.stdout)["runs"]] == [rep.run_id]

    unknown = report("20990101-000000-ffffff")
    assert unknown.returncode == 1
    assert "20990101-000000-ffffff" in unknown.stderr and "--list" in unknown.stderr
    missing = subprocess.run(
        colonypick_argv("report", "--journal", str(tmp_path / "none.sqlite")),
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert missing.returncode == 64 and "no journal" in missing.stderr


def test_a_record_that_cannot_be_written_never_fails_the_run(harness, monkeypatch) -> None:  # noqa: F811
    def broken(*a: object, **k: object) -> Path:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(report_mod, "write_report", broken)
    h = harness(**named())
    rep = h.run()
    st = h.wait_state("DONE", "FAULT")
    assert st.state == "DONE" and st.counts.picked == len(COLONIES)
    assert st.record is None
    failed = [e for e in h.events if e.event == "run.record.failed"]
    assert failed and "No space left" in str(failed[0].details["error"])
    assert failed[0].run_id == rep.run_id


def test_a_dry_run_plans_and_records_but_moves_no_further_than_the_hover_pose(
    harness, router  # noqa: F811
) -> None:
    h = harness(**named())
    proc = subprocess.run(
        colonypick_argv("run", "--dry-run", "--json", "--max-colonies", "3",
                        "--connect", router.endpoint, "--timeout", "60"),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["state"] == "DONE" and out["planned"] == 3 and out["picked"] == 0
    assert out["wells"] == [] and "dry run" in out["reason"]
    assert Path(out["report"]).is_file() and Path(out["csv"]).is_file()
    assert "run record:" in proc.stderr
    # the hover move only: no approach, no stroke
    assert h.world.moves == 1 and h.world.syringe_calls == 0 and h.world.samples == []
    with h.journal() as j:
        reasons = [p.reason for p in j.picks(out["run_id"])]
        assert j.used_wells("plate-1") == []
    assert reasons == [f"dry run: would go to plate-1 {w}" for w in ("A1", "A2", "A3")]
    # the wells the dry run named are the ones a real run then takes
    rep = h.run(max_colonies=3)
    st = h.wait_state("DONE")
    assert st.run_id == rep.run_id and st.wells == ["A1", "A2", "A3"]
    assert st.counts.planned == 3 and st.counts.picked == 3


def test_a_dry_run_never_turns_into_the_unfinished_run_it_would_resume(harness) -> None:  # noqa: F811
    from colonypick.services.common.bus import RemoteError
    from tests.orchestrator.doubles import World

    h = harness(World(colonies=list(COLONIES), move_s=0.3), auto_resume=False, **named())
    rep = h.run()
    h.wait_state("APPROACH", "SAMPLE", "RETRACT", "DISPENSE")
    h.stop_orchestrator()  # the run is left unfinished in the journal
    h.start_orchestrator()
    moves = h.world.moves
    with pytest.raises(RemoteError) as exc:
        h.run(dry_run=True)
    assert exc.value.error.code == "invalid_request" and rep.run_id in exc.value.error.message
    assert h.status().state == "IDLE" and h.world.moves == moves  # nothing was resumed
