"""A run with a selection picks only the colonies that meet it, and says why not the others.

The orchestrator against the doubles on real Zenoh (tests/orchestrator/test_runner.py's harness):
the camera double draws blue and white colonies through the real pinhole model, the vision double
measures their colour with the real vision code, the orchestrator turns pixels into millimetres
with the camera model at the capture pose and selects at PLAN.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from colonypick.services.common.bus import RemoteError
from tests.orchestrator.doubles import World
from tests.orchestrator.test_runner import COLONIES, _nearest, harness  # noqa: F401

WHITE, BLUE = (235, 232, 215), (90, 150, 235)
RGB = [WHITE, BLUE, WHITE, BLUE, WHITE]


def test_a_run_with_a_selection_picks_only_the_white_colonies(harness) -> None:  # noqa: F811
    h = harness(World(colonies=list(COLONIES), colony_rgb=list(RGB)))
    rep = h.run(plate="x-gal", select='colour == "white" and diameter_mm >= 2')
    st = h.wait_state("DONE")
    assert st.counts.found == 5 and st.counts.picked == 3, st
    hit = {_nearest(p, COLONIES)[0] for p in h.world.samples}
    assert hit == {0, 2, 4}
    journal = h.journal()
    dets = {d.colony_id: d for d in journal.detections(rep.run_id)}
    by_colony = {_nearest(d.target, COLONIES)[0]: d for d in dets.values()}
    for k, d in by_colony.items():
        f = d.features
        assert f is not None and f["colour"] == ("white" if RGB[k] == WHITE else "blue")
        # 0.3 mm per pixel at the agar (f = 500 px, 0.15 m above it): a disc of radius r
        assert f["mm_per_px"] == pytest.approx(0.3, rel=0.01)
        assert f["diameter_mm"] == pytest.approx(2000 * COLONIES[k][2], rel=0.15)
        assert f["selected"] is (RGB[k] == WHITE)
        if RGB[k] == BLUE:
            assert not d.pickable
            assert d.reason == 'not selected: colour == "white" (colour is blue)'
    # the record shows the features and the reasons
    page = (Path(h.cfg.runs_dir) / rep.run_id / "report.html").read_text()
    assert "not selected: colour ==" in page and "<th>diameter [mm]</th>" in page
    assert '<td class="t">blue</td>' in page and '<td class="t">white</td>' in page
    journal.close()


def test_a_bad_selection_is_refused_before_a_run_starts(harness) -> None:  # noqa: F811
    h = harness()
    with pytest.raises(RemoteError) as err:
        h.run(plate="p", select='colour == "white" and size > 2')
    assert err.value.code == "invalid_request"
    assert err.value.error.details["column"] == 23 and "size" in err.value.error.message
    assert h.status().run_id is None
    h.run(plate="p", select="circularity >= 0.5 and area_mm2 > 0.5")  # and it keeps serving
    assert h.wait_state("DONE").counts.picked == 5


def _picked(j, run_id: str, cid: int, target: list[float]) -> None:
    j.begin_pick(run_id, cid)
    j.update_pick(run_id, cid, phase="approach", target=target)
    j.update_pick(run_id, cid, phase="sampled", reached_point=target)
    j.update_pick(run_id, cid, phase="dispensing", dispense_before_ul=2.0)
    j.update_pick(run_id, cid, phase="dispensed")
    j.finish_pick(run_id, cid, "picked")


def test_the_demo_counts_picks_of_colonies_the_selection_does_not_keep(tmp_path) -> None:
    from colonypick.services.orchestrator.journal import DetectionRecord, Journal
    from colonypick.sim.scene import load_scene, scene_path
    from colonypick.stack.demo import selection_figures, truth_features

    scene = load_scene(scene_path("blue-white"))
    truth = truth_features(scene)
    white = [c for c in scene.colonies if c.colour == "white"]
    blue = [c for c in scene.colonies if c.colour == "blue"]
    assert len(white) == 11 and len(blue) == 10
    assert {truth[c.id]["colour"] for c in white} == {"white"}
    assert truth[white[0].id]["diameter_mm"] == pytest.approx(2000 * white[0].radius_m, rel=0.02)
    j = Journal(tmp_path / "j.sqlite")
    z = scene.plate.agar_z_m
    picked = [white[0], white[1], blue[0]]
    j.create_run("r", "local", {"plate": "bw"})
    j.add_detections("r", [
        DetectionRecord(colony_id=k, pick_u=0, pick_v=0, pickable=True, target=[c.x_m, c.y_m, z],
                        features={"colour": c.colour, "selected": c.colour == "white"})
        for k, c in enumerate(picked, start=1)
    ])  # fmt: skip
    j.plan("r", [1, 2, 3])
    for k, c in enumerate(picked, start=1):
        _picked(j, "r", k, [c.x_m, c.y_m, z])
    figs = selection_figures(j, "r", scene, 'colour == "white"')
    assert figs == {"select": 'colour == "white"', "selected": 11, "picked_not_selected": 1}
    figs = selection_figures(j, "r", scene, 'colour in ["white", "blue"]')
    assert figs["selected"] == 21 and figs["picked_not_selected"] == 0
    # the features come back from the journal as they went in
    assert j.detections("r")[2].features == {"colour": "blue", "selected": False}
    j.close()


def test_a_journal_written_before_features_opens_and_gains_the_column(tmp_path) -> None:
    import sqlite3

    from colonypick.services.orchestrator.journal import DetectionRecord, Journal

    path = tmp_path / "old.sqlite"
    j = Journal(path)
    j.close()
    db = sqlite3.connect(path)
    db.execute("ALTER TABLE detections DROP COLUMN features")
    db.commit()
    db.close()
    j = Journal(path)
    j.create_run("r", "local", {})
    j.add_detections("r", [DetectionRecord(colony_id=1, pick_u=1, pick_v=2, pickable=True,
                                           features={"diameter_mm": 1.5})])
    assert j.detections("r")[0].features == {"diameter_mm": 1.5}
    j.close()
