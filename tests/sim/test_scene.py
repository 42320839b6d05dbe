"""The scene file: loading, validation, random scenes, footprints and rendering from a pose."""

from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from colonypick.services.common.geometry import look_at, make_pose
from colonypick.sim.scene import (
    DEFAULT_SCENE,
    DestinationModel,
    SceneError,
    SceneRenderer,
    load_scene,
    random_scene,
    save_scene,
)
from colonypick.sim.scoring import score_pick

HOVER_R = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def test_default_scene_loads_and_matches_the_reference_arm_layout():
    scene = load_scene()
    assert DEFAULT_SCENE.exists()
    assert scene.plate.center_m == (0.18, 0.0) and scene.plate.agar_z_m == pytest.approx(0.01)
    assert len(scene.colonies) >= 15
    # several pickable ones and some touching groups a picker must refuse
    gaps = scene.gaps_m()
    assert sum(g >= 3e-3 for g in gaps.values()) >= 10
    assert sum(g <= 0.0 for g in gaps.values()) >= 4


def test_save_and_load_round_trip(tmp_path):
    scene = random_scene(7)
    save_scene(scene, tmp_path / "s.yaml")
    assert load_scene(tmp_path / "s.yaml") == scene


def test_random_scene_is_deterministic_and_inside_the_dish():
    a, b, c = random_scene(3), random_scene(3), random_scene(4)
    assert a == b and a != c
    cx, cy = a.plate.center_m
    for col in a.colonies:
        outline = a.outline_base(col)
        assert np.hypot(outline[:, 0] - cx, outline[:, 1] - cy).max() < a.plate.dish_radius_m
    isolated = a.isolated(3e-3)
    assert len(isolated) >= 10
    assert len(a.colonies) - len(isolated) >= 4  # the touching or merged groups


def test_bad_scenes_are_clear_errors(tmp_path):
    data = random_scene(1).model_dump(mode="json")
    data["colonies"][0]["x_m"] = 0.5  # far outside the dish
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(SceneError, match="outside the dish"):
        load_scene(p)
    data = random_scene(1).model_dump(mode="json")
    data["colonies"][1]["id"] = data["colonies"][0]["id"]
    p.write_text(yaml.safe_dump(data))
    with pytest.raises(SceneError, match="unique"):
        load_scene(p)
    p.write_text("plate: [unclosed")
    with pytest.raises(SceneError, match="YAML"):
        load_scene(p)
    with pytest.raises(SceneError):
        load_scene(tmp_path / "missing.yaml")


def test_footprints_score_the_centre_as_inside_and_a_miss_in_millimetres():
    scene = load_scene()
    fps = scene.footprints()
    assert [f.colony_id for f in fps] == [c.id for c in scene.colonies]
    c = scene.colonies[-1]
    s = score_pick((c.x_m, c.y_m, scene.plate.agar_z_m), fps[-1])
    assert s.inside and s.error_m == 0.0
    miss = score_pick((c.x_m + c.radius_m + 1e-3, c.y_m, scene.plate.agar_z_m), fps[-1])
    assert not miss.inside and miss.error_m == pytest.approx(1e-3, abs=3e-4)
    assert scene.colony_at(c.x_m, c.y_m) is not None
    assert scene.colony_at(scene.plate.center_m[0] + 0.042, 0.0) is None


def test_plate_yaw_moves_colonies_with_the_plate():
    scene = random_scene(5)
    turned = scene.model_copy(update={"plate": scene.plate.model_copy(update={"yaw_rad": 0.5})})
    c = scene.colonies[0]
    # the same base point maps to plate coordinates turned by -yaw
    p0 = scene.to_plate(np.array([[c.x_m, c.y_m]]))[0]
    p1 = turned.to_plate(np.array([[c.x_m, c.y_m]]))[0]
    assert math.atan2(p1[1], p1[0]) == pytest.approx(math.atan2(p0[1], p0[0]) - 0.5, abs=1e-9)
    assert np.allclose(turned.to_base(turned.to_plate(np.array([[0.2, 0.01]]))), [[0.2, 0.01]])


def test_destination_slots():
    wells = DestinationModel(kind="well_plate_96", center_m=(0.1, 0.15)).slots()
    assert len(wells) == 96
    xs = sorted({round(w[0], 6) for w in wells})
    assert len(xs) == 8 and xs[1] - xs[0] == pytest.approx(0.009)
    dish = DestinationModel().slots()
    assert len(dish) > 40
    assert all(math.hypot(x - 0.09, y - 0.1559) <= 0.036 + 1e-9 for x, y, _ in dish)


def test_renderer_draws_each_colony_where_the_camera_sees_it():
    scene = load_scene()
    r = SceneRenderer(scene)
    T = make_pose(HOVER_R, (0.180, 0.0, 0.170))
    rgb, labels = r.render(T, frame_seed=1)
    assert rgb.shape == (480, 640, 3)
    cam = r.camera
    ids = r.label_ids(labels)
    assert set(ids.values()) == {c.id for c in scene.colonies}
    for i, c in enumerate(scene.colonies, start=1):
        u, v = cam.project([[c.x_m, c.y_m, scene.plate.agar_z_m]], T)[0]
        ys, xs = np.nonzero(labels == i)
        if c.shape == "round" and scene.gaps_m()[c.id] > 0:
            assert math.hypot(xs.mean() - u, ys.mean() - v) < 0.6
    # sensor noise differs per frame, the scene does not
    rgb2, labels2 = r.render(T, frame_seed=2)
    assert np.array_equal(labels, labels2) and not np.array_equal(rgb, rgb2)
    assert np.abs(rgb.astype(int) - rgb2.astype(int)).mean() < 3
    # from a tilted pose the picture and the labels move consistently
    T2 = look_at((0.15, 0.03, 0.2), (0.18, 0.0, 0.01))
    _, labels3 = r.render(T2)
    c = scene.colonies[-1]
    u, v = cam.project([[c.x_m, c.y_m, scene.plate.agar_z_m]], T2)[0]
    assert labels3[round(v), round(u)] == len(scene.colonies)
