"""Named destinations remember their wells across runs and restarts (real Zenoh, real SQLite)."""

from __future__ import annotations

import json
import subprocess
from typing import Any

import pytest

from colonypick.schemas.orchestrator import DestinationsReply, DestinationsRequest
from colonypick.services.common.bus import RemoteError, call
from colonypick.services.common.config import ConfigError, load_config
from colonypick.services.orchestrator.config import OrchestratorConfig, well_name
from colonypick.services.orchestrator.journal import DestinationFull, Journal
from tests.orchestrator.test_runner import COLONIES, harness  # noqa: F401

PLATE = [[0.2 + 0.002 * (k // 12), -0.05 + 0.008 * (k % 12), 0.0] for k in range(96)]
DISH = [[0.2, -0.05 + 0.01 * k, 0.0] for k in range(7)]


def named(**extra: Any) -> dict[str, Any]:
    """Config of a station with `plate-1` (96 wells, the default) and `dish-1` (7 spots)."""
    cfg: dict[str, Any] = {
        "destinations": {
            "plate-1": {"kind": "plate96", "slots": PLATE},
            "dish-1": {"kind": "dish", "slots": DISH},
        },
        "default_destination": "plate-1",
    }
    cfg.update(extra)
    return cfg


def ask(h: Any, action: str, name: str | None = None) -> DestinationsReply:
    return call(
        h.session, h.station.keys.orchestrator_destinations,
        DestinationsRequest(action=action, name=name), DestinationsReply, 5,  # type: ignore[arg-type]
    )  # fmt: skip


def wells_of(h: Any, run_id: str) -> list[str]:
    with h.journal() as j:
        return [p.well for p in j.picks(run_id) if p.outcome == "picked"]


def test_wells_are_named_row_major_and_the_sim_station_ships_plate_1_and_dish_1() -> None:
    assert [well_name("plate96", k) for k in (0, 1, 11, 12, 95)] == ["A1", "A2", "A12", "B1", "H12"]
    assert well_name("dish", 0) == "S1"
    cfg = OrchestratorConfig()
    assert cfg.default_destination == "plate-1"
    assert cfg.destinations["plate-1"].kind == "plate96"
    assert cfg.destinations["dish-1"].kind == "dish"
    pts = cfg.destinations["plate-1"].points()
    assert len(pts) == 96
    # A1 -> A2 and A1 -> B1 are 9 mm apart and at right angles
    a1, a2, b1 = pts[0], pts[1], pts[12]
    d_col = (a2[0] - a1[0], a2[1] - a1[1])
    d_row = (b1[0] - a1[0], b1[1] - a1[1])
    assert (d_col[0] ** 2 + d_col[1] ** 2) ** 0.5 == pytest.approx(0.009)
    assert (d_row[0] ** 2 + d_row[1] ** 2) ** 0.5 == pytest.approx(0.009)
    assert d_col[0] * d_row[0] + d_col[1] * d_row[1] == pytest.approx(0, abs=1e-12)
    # every well within the arm's reachable ring (135..225 mm from the base axis)
    assert all(0.135 <= (x * x + y * y) ** 0.5 <= 0.225 for x, y, _z in pts)


def test_an_old_single_destination_section_is_one_destination_named_default(tmp_path) -> None:
    cfg = OrchestratorConfig.model_validate({"destination": {"kind": "well_plate_96"}})
    assert cfg.default_destination == "default"
    assert cfg.destinations["default"].kind == "plate96"
    path = tmp_path / "station.yaml"
    path.write_text(
        "orchestrator:\n  destination: {kind: dish}\n  destinations: {dish-1: {kind: dish}}\n"
    )
    with pytest.raises(ConfigError, match="keep only `destinations`"):
        load_config(OrchestratorConfig, str(path), "orchestrator", {})
    with pytest.raises(ValueError, match="not one of the destinations"):
        OrchestratorConfig.model_validate(named(default_destination="plate-9"))
    with pytest.raises(ValueError, match="96 wells"):
        OrchestratorConfig.model_validate({"destinations": {"p": {"kind": "plate96",
                                                                   "slots": DISH}}})  # fmt: skip


def test_two_runs_into_plate_1_use_disjoint_wells_and_a_restart_continues(harness) -> None:  # noqa: F811
    h = harness(**named())
    first = h.run(max_colonies=3).run_id
    h.wait_state("DONE")
    second = h.run(destination="plate-1", max_colonies=2).run_id
    h.wait_state("DONE")
    assert wells_of(h, first) == ["A1", "A2", "A3"]
    assert wells_of(h, second) == ["A4", "A5"]
    # the dispenses went to five different wells of the plate
    assert len({(round(x, 4), round(y, 4)) for x, y, _z in h.world.dispenses}) == 5
    # a new orchestrator on the same journal file continues after the last used well
    h.stop_orchestrator()
    h.start_orchestrator()
    third = h.run(max_colonies=2).run_id
    h.wait_state("DONE")
    assert wells_of(h, third) == ["A6", "A7"]
    shown = ask(h, "show", "plate-1").destinations[0]
    assert [w.well for w in shown.used] == ["A1", "A2", "A3", "A4", "A5", "A6", "A7"]
    assert shown.free[0] == "A8" and len(shown.free) == 89 and shown.next_well == "A8"
    assert {w.run_id for w in shown.used} == {first, second, third}
    listed = {d.name: d for d in ask(h, "list").destinations}
    assert listed["plate-1"].default and listed["plate-1"].n_used == 7
    assert listed["dish-1"].n_used == 0 and listed["dish-1"].next_well == "S1"


def test_a_full_destination_ends_the_run_with_the_message(harness) -> None:  # noqa: F811
    h = harness(**named())
    h.run(destination="dish-1", max_colonies=4)
    h.wait_state("DONE")
    h.run(destination="dish-1")  # 5 colonies, 3 spots left: 3 picked, then the dish is full
    st = h.wait_state("DONE")
    assert st.counts.picked == 3
    assert st.reason is not None and st.reason.startswith(
        "destination dish-1 is full: retire it or choose another"
    )
    h.run(destination="dish-1")  # nothing free left at all: it ends at once, saying so
    st = h.wait_state("DONE")
    assert st.reason is not None and st.reason.startswith(
        "destination dish-1 is full: retire it or choose another"
    )
    assert st.counts.picked == 0
    full = [e for e in h.events if e.event == "run.destination.full"]
    assert full and full[-1].details["destination"] == "dish-1"
    assert "retire it or choose another" in full[-1].details["message"]
    assert len(h.world.dispenses) == 7  # never more dispenses than spots
    assert ask(h, "show", "dish-1").destinations[0].next_well is None


def test_the_journal_claims_each_well_once_and_frees_only_unsampled_ones(harness) -> None:  # noqa: F811
    h = harness(**named())
    h.run(destination="dish-1", max_colonies=4)
    h.wait_state("DONE")
    # a run that planned more picks than are free (another run took wells in between) stops at
    # the claim that finds none
    with h.journal() as j:
        run_id = "r-extra"
        j.create_run(run_id, "local", {"destination": "dish-1"})
    with Journal(h.cfg.journal_file()) as j:
        from colonypick.services.orchestrator.journal import DetectionRecord

        j.add_detections("r-extra", [DetectionRecord(colony_id=k, pick_u=0, pick_v=0,
                                                      pickable=True, target=[0.0, 0.0, 0.0])
                                     for k in range(4)])  # fmt: skip
        j.plan("r-extra", [0, 1, 2, 3])
        names = [f"S{k + 1}" for k in range(7)]
        for k in range(3):
            j.begin_pick("r-extra", k, destination="dish-1", wells=names)
        with pytest.raises(DestinationFull, match="dish-1 is full: retire it or choose another"):
            j.begin_pick("r-extra", 3, destination="dish-1", wells=names)
        # a pick that failed before its sample gives its well back; one after it keeps it
        j.finish_pick("r-extra", 0, "failed", "unreachable")
        j.update_pick("r-extra", 1, phase="approach")
        j.update_pick("r-extra", 1, phase="aspirate")
        j.update_pick("r-extra", 1, phase="sampled")
        j.finish_pick("r-extra", 1, "failed", "dispense lost")
        assert [w.well for w in j.used_wells("dish-1")] == [
            "S1", "S2", "S3", "S4", "S6", "S7"
        ]  # fmt: skip
        assert j.begin_pick("r-extra", 3, destination="dish-1", wells=names).well == "S5"


def test_retire_starts_at_a1_again_and_keeps_the_history(harness) -> None:  # noqa: F811
    h = harness(**named())
    first = h.run(max_colonies=2).run_id
    h.wait_state("DONE")
    rep = ask(h, "retire", "plate-1")
    assert rep.retired_wells == 2
    d = rep.destinations[0]
    assert d.plate == 2 and d.n_used == 0 and d.next_well == "A1"
    second = h.run(max_colonies=2).run_id
    h.wait_state("DONE")
    assert wells_of(h, first) == ["A1", "A2"] and wells_of(h, second) == ["A1", "A2"]
    with h.journal() as j:
        hist = j.well_history("plate-1")
    assert [(w.plate, w.well) for w in hist] == [(1, "A1"), (1, "A2"), (2, "A1"), (2, "A2")]
    assert ask(h, "show", "plate-1").destinations[0].plate == 2


def test_an_unknown_destination_is_refused_naming_the_known_ones(harness) -> None:  # noqa: F811
    h = harness(**named())
    with pytest.raises(RemoteError) as exc:
        h.run(destination="plate-9")
    assert exc.value.code == "invalid_request"
    assert "plate-9" in exc.value.error.message
    assert "dish-1, plate-1" in exc.value.error.message
    with pytest.raises(RemoteError) as exc:
        ask(h, "retire", "plate-9")
    assert exc.value.code == "invalid_request" and "dish-1, plate-1" in exc.value.error.message
    assert h.status().state == "IDLE" and h.status().run_id is None


def test_the_destinations_cli_lists_shows_and_retires(harness, router) -> None:  # noqa: F811
    from colonypick.stack.supervisor import colonypick_argv

    h = harness(**named())
    h.run(max_colonies=2)
    h.wait_state("DONE")

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            colonypick_argv("destinations", *args, "--connect", router.endpoint),
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip

    out = cli("list")
    assert out.returncode == 0, out.stderr
    assert "plate-1 (default): plate96, plate 1, 2/96 wells used, next A3" in out.stdout
    assert "dish-1: dish, plate 1, 0/7 wells used, next S1" in out.stdout
    out = cli("show", "plate-1", "--json")
    assert out.returncode == 0, out.stderr
    shown = json.loads(out.stdout)["destinations"][0]
    assert [w["well"] for w in shown["used"]] == ["A1", "A2"] and shown["free"][0] == "A3"
    out = cli("show", "plate-1")
    assert "used: A1 (run" in out.stdout and "free: A3 A4" in out.stdout
    out = cli("retire", "plate-1")
    assert out.returncode == 0, out.stderr
    assert "plate 2 starts at A1" in out.stdout
    out = cli("show", "nope")
    assert out.returncode == 1 and "unknown destination 'nope'" in out.stderr


def test_every_well_of_the_shipped_destinations_is_reachable_with_the_syringe_down() -> None:
    """plate-1 and dish-1 of the simulated station, at the dispense point and above it."""
    import numpy as np

    from colonypick.services.ik.config import DEFAULT_MODEL
    from colonypick.services.ik.solver import IKSolver, SolveOptions

    solver = IKSolver.load(DEFAULT_MODEL)
    cfg = OrchestratorConfig()
    for name, dest in cfg.destinations.items():
        pts = np.array(dest.points())
        above = pts + np.array([0.0, 0.0, cfg.approach_height_m])
        res = solver.solve(
            np.vstack([pts, above]),
            SolveOptions(approach=True, approach_tolerance_rad=cfg.axis_tolerance_rad),
        )
        assert res.ok.all(), (name, np.vstack([pts, above])[~res.ok])


def test_a_plate_a_pick_is_dispensing_into_cannot_be_retired(harness) -> None:  # noqa: F811
    from tests.orchestrator.doubles import World

    h = harness(World(colonies=list(COLONIES), move_s=0.2), **named())
    h.run()
    h.wait_state("SAMPLE", "RETRACT")
    with pytest.raises(RemoteError) as exc:
        ask(h, "retire", "plate-1")
    assert exc.value.code == "busy" and "in use by run" in exc.value.error.message
    h.control("abort")
    h.wait_state("IDLE")
    assert ask(h, "retire", "plate-1").destinations[0].next_well == "A1"
