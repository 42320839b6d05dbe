"""Calibration in the simulated loop recovers the rig's drawn errors (colonypick.stack.calibrate).

The joint map: the real firmware in simavr moves through `arm calibrate`'s code; the "person
with a protractor" reads the true joint from the pulse widths simavr measures on the pins,
through the rig's servo plant (deadband, gain, zero). The intrinsics: rendered checkerboard
photos through the true camera. The hand-eye: a board on the plate seen from the true camera
pose of the true (link and mount errors) arm.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from colonypick.robots import urdf
from colonypick.services.arm.jointmap import JointMap
from colonypick.sim.rig import (
    SERVO_JOINTS,
    Kinematics,
    ServoPlant,
    draw_rig,
    pulse_to_deg,
    true_camera,
    true_urdf,
)
from colonypick.sim.scene import load_scene
from colonypick.stack.calibrate import (
    board_marks,
    board_on_plate,
    fit_joint_map,
    fit_tip_field,
    hand_eye_step,
    intrinsics_step,
    joint_map_figures,
    protractor,
    tip_aware_hand_eye,
)
from tests.arm.conftest import built, needs_toolchain  # noqa: F401  (the session fixture)

HOVER = {"base_yaw": 0.0, "shoulder_pitch": 0.1950, "elbow_pitch": 0.0382, "wrist_pitch": 0.5522}
RIG = draw_rig("realistic", seed=5)


def test_protractor_reads_a_tenth_of_a_degree():
    assert math.degrees(protractor(math.radians(12.3449))) == pytest.approx(12.3)
    assert math.degrees(protractor(math.radians(-0.06))) == pytest.approx(-0.1)


@needs_toolchain
def test_the_joint_map_fit_recovers_each_drawn_zero_and_gain_on_the_firmware(built):  # noqa: F811
    from colonypick.services.arm.driver import ArmDriver
    from colonypick.services.arm.simavr import SimArm

    nominal = JointMap.load()
    plant = ServoPlant(RIG)
    by_channel = {nominal.joints[n].channel: n for n in SERVO_JOINTS}
    sim = SimArm(built.elf, built.sim, pulses=True).start()
    asked: list[str] = []
    try:
        drv = ArmDriver(sim.port, limits=nominal.firmware_limits())
        drv.connect()
        sim.start_log()

        def measure(name: str, q: float, servo_deg: float) -> float:
            ch = nominal.joints[name].channel
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:  # the last pulse of the move, measured by simavr
                us = sim.pulse_us(ch)
                if us is not None and abs(pulse_to_deg(us) - servo_deg) < 0.06:
                    break
                time.sleep(0.02)
            for c, us, _t in sim.stop_log():  # every pulse since, through the servos, in order
                if c in by_channel:
                    plant.command(by_channel[c], pulse_to_deg(us))
            sim.start_log()
            true_servo = plant.servo_deg(name)
            assert true_servo is not None
            asked.append(name)
            return protractor(nominal.joints[name].from_servo(true_servo))

        try:
            fitted = fit_joint_map(drv, nominal, measure)
        finally:
            drv.close()
    finally:
        sim.stop()
    assert sorted(set(asked)) == sorted(SERVO_JOINTS) and len(asked) == 4 * 2 * 2
    fig = joint_map_figures(nominal, fitted, RIG)
    # the rig is far off the drawing: the nominal map is several tenths of a degree wrong
    assert max(abs(RIG.joint(n).zero_deg) for n in SERVO_JOINTS) > 1.0
    for name, f in fig["joints"].items():
        assert abs(f["zero_error_deg"]) < 0.2, (name, f)
        assert abs(f["gain_error"]) < 0.005, (name, f)
    assert fig["zero_error_deg_max"] < 0.2 and fig["gain_error_max"] < 0.005


def test_the_intrinsics_are_the_true_cameras_from_rendered_boards(tmp_path):
    nominal = load_scene(None).camera.camera()
    path, cam, fig = intrinsics_step(nominal, RIG, tmp_path, views=12)
    true = true_camera(nominal, RIG)
    assert path.exists() and len(list((tmp_path / "checkerboards").glob("*.png"))) == 12
    assert fig["focal_error_rel_nominal"] > 0.005  # the nominal model is off: the fit is needed
    assert abs(cam.fx / true.fx - 1) < 0.005 and abs(cam.fy / true.fy - 1) < 0.005
    assert math.hypot(cam.cx - true.cx, cam.cy - true.cy) < 2.0
    assert fig["focal_error_rel"] < 0.005 and fig["principal_error_px"] < 2.0


def test_the_hand_eye_puts_the_camera_where_the_true_mount_has_it(tmp_path):
    scene = load_scene(None)
    nominal_cam = scene.camera.camera()
    text = urdf("reference_arm").read_text()
    believed = Kinematics(text).pose(HOVER, "camera_optical")
    true_pose = Kinematics(true_urdf(text, RIG)).pose(HOVER, "camera_optical")
    board = board_on_plate(scene.plate.center_m, scene.plate.agar_z_m)
    true_cam = true_camera(nominal_cam, RIG)
    path, corr, fig = hand_eye_step(true_cam, believed, true_pose, true_cam, board, tmp_path)
    assert path.exists() and set(corr) == {"offset_m", "rotvec_rad", "rms_error_m"}
    assert fig["corners"] == 54
    assert fig["camera_position_error_mm_before"] > 1.0  # the mount and links are off
    assert fig["camera_position_error_mm_after"] < 0.3
    assert fig["camera_angle_error_deg_after"] < 0.05
    assert fig["board_error_mm_after"] < 0.1
    assert np.isfinite(fig["board_error_mm_before"])


def test_the_tip_aware_hand_eye_makes_the_needle_land_on_what_the_camera_saw():
    from colonypick.services.common.geometry import HandEyeCorrection, make_pose, rot_z

    scene = load_scene(None)
    cam = scene.camera.camera()
    text = urdf("reference_arm").read_text()
    believed = Kinematics(text).pose(HOVER, "camera_optical")
    corr = HandEyeCorrection((0.002, -0.001, 0.0015), (0.01, -0.012, 0.02))
    true_pose = corr.apply(believed)
    z = scene.plate.agar_z_m
    marks = board_marks(board_on_plate(scene.plate.center_m, z))
    assert marks.shape == (6, 3) and np.allclose(marks[:, 2], z)
    assert np.ptp(marks[:, 0]) == pytest.approx(0.08) and np.ptp(marks[:, 1]) == pytest.approx(0.05)
    # the needle lands turned 0.4 deg about the base axis and shifted (base backlash, links)
    F = make_pose(rot_z(math.radians(0.4)), (0.0011, -0.0007, -0.0009))
    landed = marks @ F[:3, :3].T + F[:3, 3]
    got = fit_tip_field(marks, landed)
    assert np.allclose(got, F, atol=1e-9)
    fixed = HandEyeCorrection.from_dict(tip_aware_hand_eye(corr.to_dict(), believed, got))
    colonies = marks + np.array([0.01, -0.02, 0.0])  # not only the marks: anywhere on the plate
    uv = cam.project(colonies, true_pose)
    seen = cam.backproject_to_plane(uv, fixed.apply(believed), (0, 0, z - got[2, 3]), (0, 0, 1))
    sent_lands = seen @ F[:3, :3].T + F[:3, 3]
    assert np.abs(sent_lands - colonies).max() < 2e-5
    # the camera's own correction alone leaves the needle off by the field
    plain = cam.backproject_to_plane(uv, true_pose, (0, 0, z), (0, 0, 1))
    assert np.abs(plain @ F[:3, :3].T + F[:3, 3] - colonies).max() > 5e-4
    with pytest.raises(ValueError, match="two or more"):
        fit_tip_field(marks[:1], landed[:1])


@pytest.mark.slow
@needs_toolchain
def test_calibrate_station_on_the_simulated_stack(built, tmp_path):  # noqa: F811
    """The whole loop on the running stack (arm in simavr with the rig, ik): about a minute."""
    import yaml

    from colonypick.services.arm.config import ArmConfig
    from colonypick.services.camera.config import CameraConfig
    from colonypick.services.common.config import load_config
    from colonypick.services.orchestrator.config import OrchestratorConfig
    from colonypick.sim.rig import save_rig
    from colonypick.stack.calibrate import calibrate_station
    from colonypick.stack.demo import station_config, wait_alive
    from colonypick.stack.supervisor import Supervisor, free_port, stack_specs
    from colonypick.station import Station

    save_rig(RIG, tmp_path / "rig.yaml")
    cfg = station_config(load_scene(None), None, tmp_path, str(tmp_path / "runs"))
    cfg["bus"] = {"station": "local"}
    cfg["arm"] = {"backend": "sim", "rig_file": str(tmp_path / "rig.yaml"),
                  "truth_path": str(tmp_path / "truth.jsonl")}  # fmt: skip
    cfg_path = tmp_path / "station.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    port = free_port()
    specs = stack_specs(port, station="local", config=str(cfg_path), sim=True,
                        services=("arm", "ik"))  # fmt: skip
    with open(tmp_path / "services.log", "w") as log:
        sup = Supervisor(specs, out=log)
        try:
            sup.start()
            with Station(connect=f"tcp/127.0.0.1:{port}", station="local", timeout_s=10.0) as c:
                wait_alive(c.session, "local", ("arm", "ik"), 120)
            res = calibrate_station(cfg_path, port, "local", tmp_path / "cal", RIG)
        finally:
            sup.stop()
    fig = res.pop("figures")
    assert fig["joint_map"]["zero_error_deg_max"] < 0.2
    assert fig["joint_map"]["gain_error_max"] < 0.005
    assert fig["intrinsics"]["focal_error_rel"] < 0.005
    assert fig["intrinsics"]["principal_error_px"] < 2.0
    assert fig["hand_eye"]["camera_position_error_mm_before"] > 1.0
    assert fig["hand_eye"]["camera_position_error_mm_after"] < 0.3
    # the turn and shift leave what varies otherwise over the plate: a few tenths
    assert fig["tip"]["residual_mm_xy_mean"] < 0.5
    assert fig["tip"]["residual_mm_xy_mean"] <= fig["tip"]["residual_mm_xy_mean_shift_only"]
    # what it returns is a station file the services take
    merged = {**cfg, **{k: {**cfg.get(k, {}), **v} for k, v in res.items()}}
    cfg_path.write_text(yaml.safe_dump(merged))
    arm = load_config(ArmConfig, cfg_path, "arm")
    assert arm.calibration is not None and JointMap.load(arm.calibration) != JointMap.load()
    assert load_config(CameraConfig, cfg_path, "camera").intrinsics_file
    orch = load_config(OrchestratorConfig, cfg_path, "orchestrator")
    assert orch.hand_eye == res["orchestrator"]["hand_eye"]
    assert orch.agar_z_m == pytest.approx(res["orchestrator"]["agar_z_m"])
