"""The rig-error model (colonypick/sim/rig.py): servo plant, drawn errors, true geometry, truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from colonypick.robots import urdf
from colonypick.services.common.geometry import PinholeCamera
from colonypick.sim import rig as R  # noqa: N812 - short, as in the maths
from colonypick.sim.scene import random_scene

NOMINAL = urdf("reference_arm").read_text()
POSE = {"base_yaw": 0.4, "shoulder_pitch": -0.5, "elbow_pitch": 0.7, "wrist_pitch": 0.3}


# ---- the servo plant ----------------------------------------------------------------------------
def test_the_deadband_lags_on_the_side_the_horn_came_from_both_ways():
    p = R.ServoPlant(R.RigErrors(joints={"base_yaw": R.JointError(backlash_deg=1.0)}))
    assert p.servo_deg("base_yaw") is None
    p.command("base_yaw", 90.0)
    assert p.servo_deg("base_yaw") == pytest.approx(90.0)  # switched on where it is told
    p.command("base_yaw", 95.0)
    assert p.servo_deg("base_yaw") == pytest.approx(94.5)  # up: half the band short
    p.command("base_yaw", 94.8)  # turning back inside the play moves nothing
    assert p.servo_deg("base_yaw") == pytest.approx(94.5)
    p.command("base_yaw", 90.0)
    assert p.servo_deg("base_yaw") == pytest.approx(90.5)  # down: half the band above
    p.command("base_yaw", 95.0)
    from_below = p.servo_deg("base_yaw")
    p.command("base_yaw", 100.0)
    p.command("base_yaw", 95.0)
    assert p.servo_deg("base_yaw") - from_below == pytest.approx(1.0)  # the whole band
    p.reset()
    assert p.servo_deg("base_yaw") is None


def test_gain_and_zero_turn_about_the_servo_centre():
    p = R.ServoPlant(R.RigErrors(joints={"elbow_pitch": R.JointError(zero_deg=1.5, gain=0.02)}))
    p.command("elbow_pitch", 90.0)
    assert p.servo_deg("elbow_pitch") == pytest.approx(91.5)  # the gain does nothing at 90
    p.command("elbow_pitch", 140.0)
    assert p.servo_deg("elbow_pitch") == pytest.approx(90 + 50 * 1.02 + 1.5)
    p.command("elbow_pitch", 40.0)
    assert p.servo_deg("elbow_pitch") == pytest.approx(90 - 50 * 1.02 + 1.5)
    p.command("base_yaw", 40.0)  # a joint the rig names nothing for is exact
    assert p.servo_deg("base_yaw") == pytest.approx(40.0)


def test_pulse_widths_map_linearly_onto_the_channel_range():
    assert R.pulse_to_deg(1500.0) == pytest.approx(90.0)
    assert R.pulse_to_deg(500.0) == pytest.approx(0.0)
    assert R.pulse_to_deg(2500.0) == pytest.approx(180.0)
    assert R.pulse_to_deg(1500.0, 1000.0, 2000.0) == pytest.approx(90.0)  # the syringe's range
    assert R.pulse_to_deg(500.5) == pytest.approx(0.5 * 0.09)  # a 0.5 us tick is 0.045 deg


# ---- drawn rigs ---------------------------------------------------------------------------------
def test_draw_rig_is_determined_by_its_seed():
    a, b = R.draw_rig("realistic", 5), R.draw_rig("realistic", 5)
    assert a == b
    assert a != R.draw_rig("realistic", 6)
    assert R.draw_rig("ideal", 5).ideal and not a.ideal
    with pytest.raises(ValueError, match="unknown rig profile"):
        R.draw_rig("sloppy", 1)  # type: ignore[arg-type]


def test_drawn_errors_stay_inside_and_fill_their_spreads():
    s = R.REALISTIC
    rigs = [R.draw_rig("realistic", seed) for seed in range(200)]

    def check(values: list[float], half: float) -> None:
        v = np.abs(np.asarray(values))
        assert v.max() <= half
        assert v.max() > 0.9 * half  # the spread is used, not a fraction of it

    check([r.joint(j).zero_deg for r in rigs for j in R.SERVO_JOINTS], s.zero_deg)
    check([r.joint(j).gain for r in rigs for j in R.SERVO_JOINTS], s.gain)
    check([v for r in rigs for j in R.LINK_JOINTS for v in r.links_mm[j]], s.link_mm)
    check([r.camera.focal_scale for r in rigs], s.focal)
    check([v for r in rigs for v in r.camera.principal_px], s.principal_px)
    check([v for r in rigs for v in r.camera.mount_mm], s.mount_mm)
    check([v for r in rigs for v in r.camera.mount_deg], s.mount_deg)
    check([v for r in rigs for v in r.plate_mm], s.plate_mm)
    check([r.agar_mm for r in rigs], s.agar_mm)
    bl = [r.joint(j).backlash_deg for r in rigs for j in R.SERVO_JOINTS]
    assert s.backlash_deg[0] <= min(bl) and max(bl) <= s.backlash_deg[1]
    zeros = [r.joint("base_yaw").zero_deg for r in rigs]
    assert abs(np.mean(zeros)) < 0.5  # centred on nothing


def test_a_rig_survives_its_yaml(tmp_path):
    rig = R.draw_rig("realistic", 3)
    R.save_rig(rig, tmp_path / "rig.yaml")
    assert R.load_rig(tmp_path / "rig.yaml") == rig
    (tmp_path / "bad.yaml").write_text("joints: {base_yaw: {backlash_deg: -1}}\n")
    with pytest.raises(ValueError, match="backlash_deg"):
        R.load_rig(tmp_path / "bad.yaml")


# ---- the true geometry --------------------------------------------------------------------------
def test_true_urdf_moves_the_named_origins_and_the_tip_by_about_that_much():
    nominal = R.Kinematics(NOMINAL)
    zero = {j: 0.0 for j in POSE}
    one = R.RigErrors(links_mm={"syringe_tip_joint": (0.0, 0.0, 1.0)})
    moved = R.Kinematics(R.true_urdf(NOMINAL, one))
    for q in (zero, POSE):  # the needle 1 mm longer, at any pose
        gap = moved.point(q) - nominal.point(q)
        assert np.linalg.norm(gap) * 1000 == pytest.approx(1.0, abs=1e-6)
    # the elbow's origin moved sideways in its parent: the tip moves by the same 1 mm there
    side = R.Kinematics(R.true_urdf(NOMINAL, R.RigErrors(links_mm={"elbow_pitch": (0, 1.0, 0)})))
    assert 1000 * np.linalg.norm(side.point(POSE) - nominal.point(POSE)) == pytest.approx(1.0)
    # the camera's mount: the camera moves, the tip does not
    cam = R.RigErrors(camera=R.CameraError(mount_mm=(2.0, 0.0, 0.0)))
    mounted = R.Kinematics(R.true_urdf(NOMINAL, cam))
    gap = mounted.point(POSE, "camera_link") - nominal.point(POSE, "camera_link")
    assert 1000 * np.linalg.norm(gap) == pytest.approx(2.0)
    assert np.allclose(mounted.point(POSE), nominal.point(POSE), atol=1e-12)
    turned = R.RigErrors(camera=R.CameraError(mount_deg=(0.0, 1.0, 0.0)))
    optical = R.Kinematics(R.true_urdf(NOMINAL, turned)).pose(POSE, "camera_optical")
    z_nom = nominal.pose(POSE, "camera_optical")[:3, 2]
    angle = math.degrees(math.acos(float(np.clip(optical[:3, 2] @ z_nom, -1, 1))))
    assert angle == pytest.approx(1.0, abs=1e-6)
    # a realistic rig: the tip moves by no more than its link errors add up to, and not nothing
    rig = R.draw_rig("realistic", 2)
    bound = sum(float(np.linalg.norm(rig.links_mm[j])) for j in R.LINK_JOINTS)
    real = R.Kinematics(R.true_urdf(NOMINAL, rig))
    gap_mm = 1000 * np.linalg.norm(real.point(POSE) - nominal.point(POSE))
    assert 0.1 < gap_mm <= bound + 1e-9
    ideal = R.Kinematics(R.true_urdf(NOMINAL, R.draw_rig("ideal")))
    assert np.allclose(ideal.point(POSE), nominal.point(POSE), atol=1e-12)


def test_true_camera_scales_the_focal_length_and_moves_the_principal_point():
    nom = PinholeCamera(640, 480, 600.0, 601.0, 320.0, 240.0, (0.01, 0.0, 0.0, 0.0, 0.0))
    rig = R.RigErrors(camera=R.CameraError(focal_scale=0.03, principal_px=(5.0, -7.0), k1=-0.04))
    cam = R.true_camera(nom, rig)
    assert (cam.width, cam.height) == (640, 480)
    assert cam.fx == pytest.approx(618.0) and cam.fy == pytest.approx(601.0 * 1.03)
    assert (cam.cx, cam.cy) == pytest.approx((325.0, 233.0))
    assert cam.dist[0] == pytest.approx(-0.03) and cam.dist[1:] == nom.dist[1:]
    assert R.true_camera(nom, R.draw_rig("ideal")) == nom


def test_true_scene_moves_the_dish_and_its_colonies_and_the_agar_but_not_the_destination():
    scene = random_scene(4, n_isolated=4, n_groups=1)
    rig = R.RigErrors(plate_mm=(1.5, -2.0), agar_mm=0.4)
    true = R.true_scene(scene, rig)
    assert true.plate.center_m == pytest.approx(
        (scene.plate.center_m[0] + 0.0015, scene.plate.center_m[1] - 0.002)
    )
    assert true.plate.agar_z_m == pytest.approx(scene.plate.agar_z_m + 0.0004)
    assert len(true.colonies) == len(scene.colonies)
    for a, b in zip(scene.colonies, true.colonies, strict=True):
        assert (b.x_m - a.x_m, b.y_m - a.y_m) == pytest.approx((0.0015, -0.002))
        assert b.radius_m == a.radius_m and b.id == a.id
    assert true.destination == scene.destination
    assert scene.plate.agar_z_m != true.plate.agar_z_m  # the nominal one is left as it was


# ---- truth --------------------------------------------------------------------------------------
def test_read_truth_keeps_every_whole_row_and_drops_a_torn_one(tmp_path):
    path = tmp_path / "truth.jsonl"
    assert R.read_truth(path) == []
    rows = [
        R.TruthRow(wall=1.0, event="aspirate", believed={"base_yaw": 0.1}, true={"base_yaw": 0.11}),
        R.TruthRow(wall=2.0, event="dispense", believed={"base_yaw": 0.2}, true={"base_yaw": 0.19}),
    ]
    for row in rows:
        R.append_truth(path, row)
    with open(path, "a", encoding="utf-8") as f:
        f.write('{"wall": 3.0, "event": "aspi')  # killed mid-write
    assert R.read_truth(path) == rows
    assert R.truth_key("bench-2") == "colonypick/bench-2/sim/truth"
