"""The demo's figures from truth (issue 20, parts 4 and 5's figures), without a full demo.

A real SQLite journal written with the Journal API, a truth JSONL written with `append_truth`, the
true tip by FK of the reference arm's (true) URDF; colonies placed where those joints put the tip.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import yaml

from colonypick.services.orchestrator.journal import DetectionRecord, Journal
from colonypick.sim.rig import RigErrors, TruthRow, append_truth, draw_rig, true_scene
from colonypick.sim.scene import ColonyModel, PlateModel, Scene
from colonypick.stack import demo

J1 = {"base_yaw": 0.0, "shoulder_pitch": 0.3, "elbow_pitch": -0.6, "wrist_pitch": 0.3}
J2 = {**J1, "base_yaw": 0.12}
J_RETRY_FIRST = {**J2, "base_yaw": 0.2}  # a first aspirate of pick 2, far off: a retry follows


@pytest.fixture(scope="module")
def tip_of() -> Any:
    return demo.tip_function(None)


def _scene(t1: np.ndarray, t2: np.ndarray) -> Scene:
    """Colony 1 isolated at tip 1, colony 2 at tip 2 with colony 3 touching it, colony 4 alone."""
    centre = ((t1[0] + t2[0]) / 2, (t1[1] + t2[1]) / 2)
    d = np.array([t2[0] - t1[0], t2[1] - t1[1]]) / np.hypot(t2[0] - t1[0], t2[1] - t1[1])
    far = (centre[0] - 12e-3 * d[1], centre[1] + 12e-3 * d[0])
    return Scene(
        plate=PlateModel(center_m=centre, agar_z_m=float(t1[2])),
        colonies=[
            ColonyModel(id=1, x_m=float(t1[0]), y_m=float(t1[1]), radius_m=1.5e-3),
            ColonyModel(id=2, x_m=float(t2[0]), y_m=float(t2[1]), radius_m=1.5e-3),
            # touching 2 from the side away from colony 1
            ColonyModel(id=3, x_m=float(t2[0] + 2.9e-3 * d[0]), y_m=float(t2[1] + 2.9e-3 * d[1]),
                        radius_m=1.5e-3),
            ColonyModel(id=4, x_m=far[0], y_m=far[1], radius_m=1.5e-3),
        ],
    )  # fmt: skip


def _pick(j: Journal, run: str, cid: int, truth: Path | None, rows: list[tuple[str, dict]],
          reached: list[float]) -> None:  # fmt: skip
    j.begin_pick(run, cid, n_slots=96)
    time.sleep(0.01)
    for event, joints in rows:
        if truth is not None:
            append_truth(truth, TruthRow(wall=time.time(), event=event, believed=J1, true=joints))
        time.sleep(0.01)
    for ph in ("approach", "aspirating", "sampled", "dispensing", "dispensed"):
        j.update_pick(run, cid, phase=ph, reached_point=reached if ph == "sampled" else None)
    time.sleep(0.01)
    j.finish_pick(run, cid, "picked")


@pytest.fixture
def run(tmp_path: Path, tip_of: Any) -> dict[str, Any]:
    """A run of 2 picks: colony 1 (isolated) and colony 2 (touching 3), with a truth file.

    The journal's reached points (the firmware's belief) lie 4 mm off; the truth is exact for
    pick 1 and the second of two aspirates for pick 2. Targets are 0.3 mm from the true tips.
    """
    t1, t2 = tip_of(J1), tip_of(J2)
    scene = _scene(t1, t2)
    truth = tmp_path / "truth.jsonl"
    j = Journal(tmp_path / "journal.sqlite")
    j.create_run("r1", "local", {})
    j.add_detections("r1", [
        DetectionRecord(cid, 0.0, 0.0, True, target=[float(t[0]) + 3e-4, float(t[1]), float(t[2])])
        for cid, t in ((1, t1), (2, t2))
    ])  # fmt: skip
    j.plan("r1", [1, 2])
    append_truth(truth, TruthRow(wall=time.time(), event="aspirate", believed=J1, true=J2))
    time.sleep(0.01)  # a stroke before any pick (calibration, say): in no pick's window
    belief = [[float(t[0]) + 4e-3, float(t[1]), float(t[2])] for t in (t1, t2)]
    _pick(j, "r1", 1, truth, [("aspirate", J1), ("dispense", J1)], belief[0])
    _pick(j, "r1", 2, truth, [("aspirate", J_RETRY_FIRST), ("aspirate", J2), ("dispense", J2)],
          belief[1])  # fmt: skip
    yield {"journal": j, "scene": scene, "truth": truth, "t1": t1, "t2": t2}
    j.close()


def test_true_tips_come_from_the_aspirate_rows_in_each_picks_window(run, tip_of) -> None:
    from colonypick.sim.rig import read_truth
    from colonypick.sim.scoring import truth_tips

    picks = run["journal"].picks("r1")
    tips = truth_tips(picks, read_truth(run["truth"]), tip_of)
    assert tips[1].from_truth and tips[1].aspirates == 1
    assert tips[2].from_truth and tips[2].aspirates == 2  # a retry; the last one counts
    assert np.allclose(tips[1].tip, run["t1"]) and np.allclose(tips[2].tip, run["t2"])
    # no truth file: the journal's belief (FK of the reached joints), 4 mm off
    fallback = truth_tips(picks, [], tip_of)
    assert not fallback[1].from_truth and fallback[1].aspirates == 0
    assert fallback[1].tip[0] == pytest.approx(run["t1"][0] + 4e-3)


def test_a_pick_in_a_touching_colony_is_mixed_never_inside(run, tip_of) -> None:
    j, scene = run["journal"], run["scene"]
    assert scene.gaps_m()[2] <= 0 < scene.gaps_m()[1]
    ts = demo.truth_scores(j, "r1", scene, run["truth"], tip_of)
    assert {t.colony_id: t.outcome for t in ts} == {1: "inside", 2: "mixed"}
    figs = demo.figures_of(j, "r1", scene, demo.scored_from_truth(ts), 1.0, "r.md")
    assert figs["inside_rate"] == 0.5  # the old scoring said 1.0
    tf = demo.truth_figures(j, "r1", scene, ts)
    assert tf["mixed_picks"] == 1 and tf["wrong_colony_picks"] == 0
    assert tf["tips_from_truth"] == 2
    assert tf["retries"] is None and tf["verified_rate"] is None


def test_isolated_missed_counts_the_isolated_colonies_no_pick_landed_in(run, tip_of) -> None:
    j, scene = run["journal"], run["scene"]
    ts = demo.truth_scores(j, "r1", scene, run["truth"], tip_of)
    tf = demo.truth_figures(j, "r1", scene, ts)
    # 1 and 4 are isolated (2 and 3 touch); 1 was picked
    assert tf["isolated_in_scene"] == 2
    assert tf["isolated_missed"] == 1 and tf["isolated_missed_ids"] == [4]


def test_target_error_is_the_true_tip_against_the_planned_point(run, tip_of) -> None:
    j, scene = run["journal"], run["scene"]
    tf = demo.truth_figures(j, "r1", scene, demo.truth_scores(j, "r1", scene, run["truth"], tip_of))
    assert tf["target_error_mm_mean"] == pytest.approx(0.3, abs=1e-3)
    # without truth the belief is used: 4 mm off the tip, 3.7 mm off the target
    tb = demo.truth_figures(j, "r1", scene, demo.truth_scores(j, "r1", scene, None, tip_of))
    assert tb["tips_from_truth"] == 0
    assert tb["target_error_mm_mean"] == pytest.approx(3.7, abs=1e-3)
    assert tb["mixed_picks"] == 0 and tb["isolated_missed_ids"] == [1, 4]  # belief missed both


def test_footprints_come_from_the_true_scene(run, tip_of) -> None:
    j, scene = run["journal"], run["scene"]
    moved = true_scene(scene, RigErrors(plate_mm=(0.0, 5.0)))
    ts = demo.truth_scores(j, "r1", moved, run["truth"], tip_of)
    assert {t.outcome for t in ts} == {"outside"}
    assert min(t.error_m for t in ts) > 3e-3


def test_the_true_urdf_moves_the_scored_tip() -> None:
    rig = RigErrors(links_mm={"syringe_tip_joint": (2.0, 0.0, 0.0)})
    a, b = demo.tip_function(None)(J1), demo.tip_function(rig)(J1)
    assert 1.9e-3 < float(np.linalg.norm(a - b)) < 2.1e-3


def test_the_station_file_names_the_rig_and_keeps_the_nominal_plate(tmp_path: Path) -> None:
    scene = Scene()
    plain = demo.station_config(scene, None, tmp_path, "runs")
    assert "arm" not in plain and "camera" not in plain
    cfg = demo.station_config(scene, "s.yaml", tmp_path, "runs", tmp_path / "rig.yaml",
                              tmp_path / "truth.jsonl")  # fmt: skip
    assert cfg["arm"] == {"backend": "sim", "rig_file": str(tmp_path / "rig.yaml"),
                          "truth_path": str(tmp_path / "truth.jsonl")}  # fmt: skip
    assert cfg["camera"] == {"scene": "s.yaml", "backend": "sim",
                             "rig_file": str(tmp_path / "rig.yaml")}  # fmt: skip
    assert cfg["orchestrator"]["plate_center_m"] == list(scene.plate.center_m)
    merged = demo.merge_config(cfg, {"arm": {"calibration": "a.yaml"}, "orchestrator": {"x": 1}})
    assert merged["arm"]["calibration"] == "a.yaml" and merged["arm"]["rig_file"]
    assert merged["orchestrator"]["x"] == 1 and "x" not in cfg["orchestrator"]


def test_figures_over_scenes_sum_counts_and_weight_means_by_picks() -> None:
    a = {"picked": 2, "pickable": 2, "mixed_picks": 0, "isolated_missed": 1, "inside_rate": 1.0,
         "target_error_mm_mean": 0.2, "pick_error_mm_max": 0.0}  # fmt: skip
    b = {"picked": 6, "pickable": 7, "mixed_picks": 1, "isolated_missed": 0, "inside_rate": 0.5,
         "target_error_mm_mean": 0.6, "pick_error_mm_max": 1.2}  # fmt: skip
    al = demo.all_figures([a, b])
    assert al["picked"] == 8 and al["mixed_picks"] == 1 and al["isolated_missed"] == 1
    assert al["inside_rate"] == pytest.approx((2 * 1.0 + 6 * 0.5) / 8)
    assert al["target_error_mm_mean"] == pytest.approx(0.5)
    assert al["pick_error_mm_max"] == 1.2 and al["all_pickable_picked"] is False
    assert al["target_error_mm_mean_uncalibrated"] is None


def test_the_error_field_draws_an_arrow_per_pick(tmp_path: Path) -> None:
    from colonypick.services.orchestrator.report import draw_error_field

    big = [(0.18, 0.0, 2e-3, 0.0)]
    small = [(0.18, 0.0, 1e-4, 0.0)]
    path = draw_error_field([("before", big), ("after", small)], [], (0.18, 0.0, 0.0435),
                            tmp_path / "error_field.png")  # fmt: skip
    img = cv2.imread(str(path))
    assert img is not None
    half = img.shape[1] // 2
    red = (img[:, :, 2] > 180) & (img[:, :, 1] < 60) & (img[:, :, 0] < 60)
    green = (img[:, :, 1] > 130) & (img[:, :, 0] < 60) & (img[:, :, 2] < 60)
    assert red[:, :half].sum() > 20 and red[:, half:].sum() == 0  # 2 mm: red, before only
    assert green[:, half:].sum() > 0 and green[:, :half].sum() == 0


def test_calibrate_without_the_calibration_module_is_a_clear_error(monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "colonypick.stack.calibrate", None)
    with pytest.raises(demo.DemoError, match="--no-calibrate"):
        demo._calibrator()


@pytest.mark.parametrize("argv", [
    ["--rig", "perfect"], ["--rig-seed", "-1"], ["--rig-seed", "x"], ["--scenes", "0"],
    ["--seed", "-2"], ["--scenes", "2", "--scene", "default"],
])  # fmt: skip
def test_bad_demo_flags_exit_64(argv: list[str], tmp_path: Path, capsys) -> None:
    from colonypick.cli import main

    try:
        code = main(["demo", "--runs-dir", str(tmp_path), *argv])
    except SystemExit as exc:  # argparse's usage error
        code = exc.code
    assert code == 64
    assert "error" in capsys.readouterr().err
    assert not (tmp_path / ".demo").exists()  # nothing was started


def test_the_realistic_rig_is_drawn_and_saved_as_the_demo_names_it(tmp_path: Path) -> None:
    from colonypick.sim.rig import load_rig, save_rig

    rig = draw_rig("realistic", 1)
    save_rig(rig, tmp_path / "rig.yaml")
    assert load_rig(tmp_path / "rig.yaml") == rig and not rig.ideal
    assert yaml.safe_load((tmp_path / "rig.yaml").read_text())["seed"] == 1


def test_scenes_runs_one_demo_per_random_scene_seed(tmp_path: Path, monkeypatch) -> None:
    from colonypick.sim.scene import load_scene, random_scene

    seen: list[Scene] = []

    def one(scene_path: str, runs_dir: str, **kw: Any) -> dict[str, Any]:
        assert kw == {"rig": None}
        seen.append(load_scene(scene_path))
        n = len(seen[-1].colonies)
        return {"picked": n, "pickable": n, "mixed_picks": len(seen) - 1, "inside_rate": 1.0,
                "report": f"r{len(seen)}"}  # fmt: skip

    monkeypatch.setattr(demo, "run_demo", one)
    out = demo.run_scenes(2, seed=3, runs_dir=str(tmp_path), rig=None)
    assert [s.colonies for s in seen] == [random_scene(3).colonies, random_scene(4).colonies]
    assert [f["scene_seed"] for f in out["scenes"]] == [3, 4]
    assert out["all"]["scenes"] == 2 and out["all"]["mixed_picks"] == 1
    assert out["all"]["picked"] == sum(len(s.colonies) for s in seen)
    with pytest.raises(ValueError, match="at least 1"):
        demo.run_scenes(0, runs_dir=str(tmp_path))
