"""Colony features on a rendered blue/white screening plate, through the real vision service.

The shipped `blue-white` scene is rendered from above as the simulated camera sees it at the
hover pose, PNG-encoded, segmented by `serve vision` (shipped weights) over a real Zenoh router;
each colony found is matched to the scene colony under it (the render's labels) and its colour
class and diameter are checked against the scene's truth.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from colonypick.services.common.geometry import make_pose
from colonypick.services.common.select import colony_features, parse_selection
from colonypick.sim.scene import SceneRenderer, load_scene, scene_path
from tests.conftest import Router
from tests.vision.test_service import _png, _segment, default_vision  # noqa: F401

DOWN = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
HEIGHT_M = 0.16  # the camera above the agar


@pytest.fixture(scope="module")
def frame() -> Iterator[tuple]:
    scene = load_scene(scene_path("blue-white"))
    r = SceneRenderer(scene)
    x, y = scene.plate.center_m
    T = make_pose(DOWN, (x, y, scene.plate.agar_z_m + HEIGHT_M))
    rgb, labels = r.render(T, frame_seed=1)
    yield scene, r, T, rgb, labels


def test_the_colours_and_sizes_on_a_blue_white_plate_are_the_scenes(
        router: Router, session: zenoh.Session, default_vision: None, frame: tuple  # noqa: F811
) -> None:
    scene, r, T, rgb, labels = frame
    reply, _ = _segment(session, _png(rgb), dish_mode="required")
    assert reply.dish is not None
    truth = {c.id: c for c in scene.colonies}
    ids = r.label_ids(labels)
    # mm per px at the agar, as the orchestrator measures it: the camera model at the pose
    cam = r.camera
    found: dict[int, tuple] = {}
    for c in reply.colonies:
        u, v = round(c.centroid.u), round(c.centroid.v)
        sid = ids.get(int(labels[v, u]))
        if sid is None:
            continue
        p = cam.backproject_to_height([[c.centroid.u, c.centroid.v], [c.centroid.u + 1,
                                       c.centroid.v]], T, scene.plate.agar_z_m)
        mm_per_px = 1000 * float(np.linalg.norm(p[1] - p[0]))
        found[sid] = (c, colony_features(c, mm_per_px))
    assert len(found) >= len(scene.colonies) - 2
    blues = [s for s, (_c, f) in found.items() if truth[s].colour == "blue"]
    whites = [s for s, (_c, f) in found.items() if truth[s].colour == "white"]
    assert len(blues) >= 6 and len(whites) >= 6
    for sid, (c, f) in found.items():
        assert f["colour"] == truth[sid].colour, (sid, c.features)
        gap = scene.gaps_m()[sid]
        if gap > 0.5e-3:  # a colony of its own: its size is its own
            want = 2000 * truth[sid].radius_m
            assert f["diameter_mm"] == pytest.approx(want, rel=0.15), (sid, f)
            assert f["isolation_mm"] is None or f["isolation_mm"] >= 0.5 * 1000 * min(gap, 0.01)
        # the rim: the dish's edge less the colony's distance from the centre and its radius
        centre = math.hypot(truth[sid].x_m - scene.plate.center_m[0],
                            truth[sid].y_m - scene.plate.center_m[1])
        want_rim = 1000 * (scene.plate.dish_radius_m - centre - truth[sid].radius_m)
        assert f["rim_mm"] == pytest.approx(want_rim, abs=2.5), (sid, f)
    # the lab's selection keeps exactly the white colonies
    sel = parse_selection('colour == "white"')
    kept = {s for s, (_c, f) in found.items() if sel.holds(f)}
    assert kept == set(whites)
    blue_why = sel.explain(found[blues[0]][1])
    assert blue_why == 'colour == "white" (colour is blue)'


def test_vision_segment_select_keeps_the_white_colonies_in_mm_from_the_dish(
        frame: tuple, tmp_path) -> None:
    import json

    import cv2

    from tests.conftest import run_cli

    scene, r, _T, rgb, labels = frame
    png = tmp_path / "bw.png"
    cv2.imwrite(str(png), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    out = run_cli("vision", "segment", str(png), "--threads", "1", "--json", "--select",
                  'colour == "white" and diameter_mm >= 1', timeout=180)
    assert out.returncode == 0, out.stderr
    reply = json.loads(out.stdout)
    sel = reply["selection"]
    # the dish's agar disc is 87 mm across: the scale within 3 % of the camera's at the agar
    f = r.camera.fx / HEIGHT_M / 1000  # px per mm at the agar, near the centre
    assert sel["mm_per_px"] == pytest.approx(1 / f, rel=0.03)
    truth = {c.id: c for c in scene.colonies}
    ids = r.label_ids(labels)
    verdict = {v["id"]: v for v in sel["colonies"]}
    for c in reply["colonies"]:
        sid = ids.get(int(labels[round(c["centroid"]["v"]), round(c["centroid"]["u"])]))
        if sid is None:
            continue
        white = truth[sid].colour == "white"
        assert verdict[c["id"]]["selected"] == white  # every colony here is over 1.8 mm
        if not white:
            assert not c["pickable"]
            assert c["reject_reason"] in ("isolation", "edge") or c["reject_reason"].startswith(
                'not selected: colour == "white" (colour is blue')
    assert reply["n_pickable"] == sum(c["pickable"] for c in reply["colonies"])
