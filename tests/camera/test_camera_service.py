"""The camera service on a real Zenoh router: device (fake VideoCapture), replay, sim."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path
from unittest.mock import create_autospec

import cv2
import numpy as np
import pytest

from colonypick.schemas.arm import ArmState
from colonypick.schemas.camera import CameraIntrinsics, CaptureRequest, FrameHeader
from colonypick.schemas.ik import FKReply, FKRequest
from colonypick.services.camera.backends import DeviceBackend, ReplayBackend
from colonypick.services.camera.config import CameraConfig
from colonypick.services.camera.service import encode, scale_intrinsics, setup
from colonypick.services.common import bus
from colonypick.services.common.bus import ServiceError
from colonypick.services.common.service import Service
from tests.conftest import wait_for, wait_serving

ROOT = Path(__file__).resolve().parents[2]
# the shared data folder sits beside the checkout
DATA = ROOT.parent / "shared" / "data" / "colony_v1i_yolov8" / "Original_img"
HOVER = {"base_yaw": 0.0, "shoulder_pitch": 0.1950, "elbow_pitch": 0.0382, "wrist_pitch": 0.5522}


@pytest.fixture
def client(bus_config):
    with bus.open_session(bus_config) as s:
        yield s


def start(bus_config, client, be=None, **cfg_kw):
    cfg = CameraConfig(bus=bus_config, preview_hz=0, **cfg_kw)
    sess = bus.open_session(bus_config)
    svc = Service("camera", sess, bus_config.station)
    cam = setup(svc, cfg, be)
    svc.start()
    wait_serving(client, bus_config.station, "camera")
    return svc, sess, cam


def stop(svc, sess):
    svc.close()
    sess.close()


def capture(client, keys, encoding="image/png", timeout_s=5.0):
    hdr, data = bus.call_blob(
        client, keys.camera_capture, CaptureRequest(encoding=encoding), FrameHeader, timeout_s
    )
    assert data is not None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return hdr, img


def fake_capture(frame=None, opened=True):
    cap = create_autospec(cv2.VideoCapture, instance=True)
    cap.isOpened.return_value = opened
    cap.read.return_value = (frame is not None, frame)
    cap.grab.return_value = True
    return cap


def test_device_backend_serves_frames_from_the_videocapture(bus_config, client):
    bgr = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    cap = fake_capture(bgr)
    be = DeviceBackend(2, 640, 480, warmup_frames=1, capture_factory=lambda dev: cap)
    svc, sess, _ = start(bus_config, client, be)
    try:
        hdr, img = capture(client, svc.keys)
        assert hdr.source == "device" and (hdr.width, hdr.height) == (640, 480)
        assert np.array_equal(img, bgr)  # PNG: exact, and the channel order is preserved
        assert cap.grab.call_count == 1
        cap.set.assert_any_call(cv2.CAP_PROP_FRAME_WIDTH, 640.0)
        hdr2, jpg = capture(client, svc.keys, encoding="image/jpeg")
        assert hdr2.seq == hdr.seq + 1 and jpg.shape == bgr.shape
    finally:
        stop(svc, sess)
    cap.release.assert_called()


def test_missing_device_is_a_device_fault_and_the_service_keeps_serving(bus_config, client):
    caps = [fake_capture(opened=False), fake_capture(np.zeros((480, 640, 3), np.uint8))]
    be = DeviceBackend(0, capture_factory=lambda dev: caps.pop(0))
    svc, sess, _ = start(bus_config, client, be)
    try:
        with pytest.raises(bus.RemoteError) as err:
            capture(client, svc.keys)
        assert err.value.error.code == "device_fault"
        # the camera is plugged in: the next capture reopens it and works
        _hdr, img = capture(client, svc.keys)
        assert img.shape == (480, 640, 3)
    finally:
        stop(svc, sess)


def test_a_device_that_stops_delivering_frames_is_a_device_fault(bus_config, client):
    cap = fake_capture(None)
    be = DeviceBackend(0, capture_factory=lambda dev: cap)
    svc, sess, _ = start(bus_config, client, be)
    try:
        with pytest.raises(bus.RemoteError) as err:
            capture(client, svc.keys)
        assert err.value.error.code == "device_fault"
        cap.release.assert_called()
    finally:
        stop(svc, sess)


@pytest.mark.skipif(not DATA.exists(), reason=f"the shared photos {DATA} are not here")
def test_replay_cycles_the_folder_and_skips_undecodable_files(bus_config, client, tmp_path):
    names = sorted(p.name for p in DATA.iterdir())[:2]
    for n in names:
        (tmp_path / n).write_bytes((DATA / n).read_bytes())
    (tmp_path / "00_broken.jpg").write_bytes(b"not a jpeg at all")
    svc, sess, _ = start(bus_config, client, backend="replay", replay_dir=str(tmp_path))
    try:
        seen = []
        for _ in range(3):
            hdr, img = capture(client, svc.keys)
            seen.append(hdr.name)
            assert hdr.source == "replay"
            ref = cv2.imread(str(tmp_path / str(hdr.name)))
            assert ref is not None and np.array_equal(img, ref)
        assert seen == [names[0], names[1], names[0]]
    finally:
        stop(svc, sess)


def test_empty_replay_folder_is_a_device_fault(bus_config, client, tmp_path):
    svc, sess, _ = start(bus_config, client, backend="replay", replay_dir=str(tmp_path))
    try:
        with pytest.raises(bus.RemoteError) as err:
            capture(client, svc.keys)
        assert err.value.error.code == "device_fault"
        assert "no images" in err.value.error.message
    finally:
        stop(svc, sess)


def test_headers_carry_calibrated_intrinsics_scaled_to_the_frame(bus_config, client, tmp_path):
    intr = CameraIntrinsics(width=1280, height=960, fx=1200, fy=1190, cx=640, cy=480)
    f = tmp_path / "intr.json"
    f.write_text(intr.model_dump_json())
    img_dir = tmp_path / "imgs"
    img_dir.mkdir()
    cv2.imwrite(str(img_dir / "a.png"), np.zeros((480, 640, 3), np.uint8))
    svc, sess, _ = start(
        bus_config, client, backend="replay", replay_dir=str(img_dir), intrinsics_file=str(f)
    )
    try:
        hdr, _ = capture(client, svc.keys)
        assert hdr.intrinsics is not None
        assert hdr.intrinsics.width == 640 and hdr.intrinsics.fx == pytest.approx(600)
        assert hdr.intrinsics.cx == pytest.approx(319.75)
    finally:
        stop(svc, sess)


def test_preview_publishes_small_jpeg_frames(bus_config, client, tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.full((480, 640, 3), 90, np.uint8))
    cfg = CameraConfig(bus=bus_config, preview_hz=20, backend="replay", replay_dir=str(tmp_path))
    sess = bus.open_session(bus_config)
    svc = Service("camera", sess, bus_config.station)
    got = []
    sub = client.declare_subscriber(
        svc.keys.camera_preview, lambda s: got.append(bus.decode_sample(s, FrameHeader))
    )
    setup(svc, cfg)
    svc.start()
    try:
        assert wait_for(lambda: len(got) >= 2, timeout=10)
        hdr, data = got[-1]
        assert data is not None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None
        assert hdr.encoding == "image/jpeg" and img.shape == (240, 320, 3)
        assert abs(int(img.mean()) - 90) <= 2
    finally:
        sub.undeclare()
        stop(svc, sess)


# ---------------------------------------------------------------------------------------------
# sim backend: the real URDF kinematics answer ik/fk on the bus, the test publishes arm/state
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def kinematics():
    from colonypick.services.ik.kinematics import Kinematics

    return Kinematics.from_file(ROOT / "robots" / "reference_arm.urdf", "syringe_tip")


def serve_fk(session, keys, kin):
    def fk(req: FKRequest) -> FKReply:
        from colonypick.services.ik.service import pose_from_matrix

        q = np.array([req.joints.get(n, 0.0) for n in kin.joint_names])
        poses = kin.link_poses(q, req.links)
        return FKReply(poses={k: pose_from_matrix(v) for k, v in poses.items()})

    return bus.serve(session, keys.ik_fk, FKRequest, fk)


def fk_routed(session, keys) -> bool:
    try:
        bus.call(session, keys.ik_fk, FKRequest(joints=dict(HOVER), links=[]), FKReply, 2.0)
    except (bus.NoReply, bus.CallTimeout):
        return False
    return True


def publish_state(session, keys, joints, stop_evt):
    pub = session.declare_publisher(keys.arm_state)

    def loop():
        while not stop_evt.is_set():
            st = ArmState(
                stamp=time.time(), connected=True, joints=joints, targets=joints, moving=False
            )
            bus.publish(pub, st)
            stop_evt.wait(0.05)
        pub.undeclare()

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    return t


def arm_state_seen(cam, joints) -> bool:
    """Whether the sim camera's newest arm state (of the last 10 s) has exactly ``joints``."""
    latest = cam.backend._state.get(10.0)
    return latest is not None and dict(latest[0].joints) == joints


def test_sim_without_arm_state_is_not_ready(bus_config, client):
    svc, sess, _ = start(bus_config, client, backend="sim", arm_state_max_age_s=0.5)
    try:
        with pytest.raises(bus.RemoteError) as err:
            capture(client, svc.keys)
        assert err.value.error.code == "not_ready"
    finally:
        stop(svc, sess)


def test_sim_without_ik_is_not_ready(bus_config, client):
    svc, sess, cam = start(bus_config, client, backend="sim", fk_timeout_s=0.5)
    evt = threading.Event()
    t = publish_state(client, svc.keys, dict(HOVER), evt)
    try:
        # once the camera holds an arm state, what it lacks is ik/fk (waited for, not slept)
        assert wait_for(lambda: arm_state_seen(cam, dict(HOVER)), timeout=10)
        with pytest.raises(bus.RemoteError) as err:
            capture(client, svc.keys)
        assert err.value.error.code == "not_ready"
        assert "ik/fk" in err.value.error.message
    finally:
        evt.set()
        t.join()
        stop(svc, sess)


def test_sim_renders_the_scene_from_the_camera_link_pose(bus_config, client, kinematics):
    from colonypick.services.common.geometry import PinholeCamera
    from colonypick.sim.scene import load_scene

    scene = load_scene()
    svc, sess, cam = start(bus_config, client, backend="sim")
    fk_served = serve_fk(client, svc.keys, kinematics)
    evt = threading.Event()
    joints = dict(HOVER)
    t = publish_state(client, svc.keys, joints, evt)
    try:
        # the camera's own session must route ik/fk to the client's queryable before it renders
        assert wait_for(lambda: fk_routed(sess, svc.keys), timeout=10)
        assert wait_for(lambda: arm_state_seen(cam, joints), timeout=10)
        hdr, img = capture(client, svc.keys, timeout_s=10)
        assert hdr.source == "sim" and hdr.joints == joints and hdr.intrinsics is not None
        pcam = PinholeCamera.from_intrinsics(hdr.intrinsics)
        q = np.array([joints.get(n, 0.0) for n in kinematics.joint_names])
        T = kinematics.link_poses(q, ["camera_optical"])["camera_optical"]
        assert hdr.camera_pose is not None and np.allclose(hdr.camera_pose, T, atol=1e-9)
        # every colony appears where the pinhole model projects it from the FK pose: the
        # renderer's own label image agrees, and the pixel is brighter than the agar around it
        labels = cam.backend.last_labels
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(float)
        agar = np.median(gray[labels == 0][gray[labels == 0] > 60])
        for i, c in enumerate(scene.colonies, start=1):
            u, v = pcam.project([[c.x_m, c.y_m, scene.plate.agar_z_m]], T)[0]
            assert labels[round(v), round(u)] == i or c.shape != "round"
            assert gray[round(v), round(u)] > agar + 20
        # the dish centre is in the middle of the frame at the hover pose
        u0, v0 = pcam.project([[*scene.plate.center_m, scene.plate.agar_z_m]], T)[0]
        assert math.hypot(u0 - 319.5, v0 - 239.5) < 20
        # turn the base: the plate moves in the picture
        joints["base_yaw"] = 0.15
        assert wait_for(lambda: arm_state_seen(cam, joints), timeout=10)
        hdr2, img2 = capture(client, svc.keys, timeout_s=10)
        assert hdr2.joints["base_yaw"] == pytest.approx(0.15)
        assert np.abs(img2.astype(int) - img.astype(int)).mean() > 5
    finally:
        evt.set()
        t.join()
        fk_served.undeclare()
        stop(svc, sess)


def test_encode_and_scale_helpers():
    rgb = np.zeros((10, 20, 3), np.uint8)
    rgb[..., 0] = 200  # red
    png = encode(rgb, "image/png")
    back = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert back is not None and back[0, 0].tolist() == [0, 0, 200]  # BGR on disk
    intr = CameraIntrinsics(width=640, height=480, fx=500, fy=500, cx=319.5, cy=239.5)
    half = scale_intrinsics(intr, 320, 240)
    assert (half.fx, half.cx, half.cy) == (250, 159.5, 119.5)
    assert scale_intrinsics(intr, 640, 480) is intr
    with pytest.raises(ServiceError):
        ReplayBackend("/nonexistent/folder").grab()


def test_handeye_cli_asks_ik_fk_for_the_camera_pose(
    router, bus_config, client, kinematics, tmp_path
):
    import json

    from colonypick.services.camera.calibrate import save_intrinsics
    from colonypick.services.common.geometry import (
        PinholeCamera,
        invert_pose,
        make_pose,
        rotvec_to_matrix,
    )
    from colonypick.sim.checkerboard import render_checkerboard
    from tests.conftest import run_cli

    keys = Service("test", client, bus_config.station).keys
    served = serve_fk(client, keys, kinematics)
    try:
        q = np.array([HOVER.get(n, 0.0) for n in kinematics.joint_names])
        fk_pose = kinematics.link_poses(q, ["camera_optical"])["camera_optical"]
        true_pose = fk_pose @ make_pose(rotvec_to_matrix([0.0, 0.015, -0.01]), (0.0, 0.002, 0.0))
        cam = PinholeCamera(640, 480, 579.0, 579.0, 319.5, 239.5)
        board = make_pose(None, (0.14, -0.025, 0.010))
        img = render_checkerboard(cam, invert_pose(true_pose) @ board, (9, 6), 0.010)
        cv2.imwrite(str(tmp_path / "b.png"), img)
        save_intrinsics(cam.to_intrinsics(), tmp_path / "i.json")
        r = run_cli(
            "camera",
            "handeye",
            "--image",
            str(tmp_path / "b.png"),
            "--intrinsics",
            str(tmp_path / "i.json"),
            "--joints",
            json.dumps(HOVER),
            "--board-origin",
            "0.14,-0.025,0.010",
            "--out",
            str(tmp_path / "he.json"),
            "--json",
            "--connect",
            router.endpoint,
        )
        assert r.returncode == 0, r.stderr
        fig = json.loads(r.stdout.strip().splitlines()[-1])
        assert fig["error_before_mm"] > 1.0 and fig["error_after_mm"] < 0.1
    finally:
        served.undeclare()


def test_serve_camera_process_answers_captures_and_stops_on_sigterm(router, client, tmp_path):
    import os
    import signal
    import subprocess

    from tests.conftest import colonypick_cmd

    cv2.imwrite(str(tmp_path / "a.png"), np.full((120, 160, 3), 77, np.uint8))
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "COLONYPICK_CAMERA__BACKEND": "replay",
        "COLONYPICK_CAMERA__REPLAY_DIR": str(tmp_path),
    }
    proc = subprocess.Popen(
        colonypick_cmd("serve", "camera", "--connect", router.endpoint),
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        keys = Service("test", client, "local").keys

        wait_serving(client, "local", "camera", timeout=30)
        hdr, img = capture(client, keys)
        assert hdr.source == "replay" and img.shape == (120, 160, 3) and int(img.mean()) == 77
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out
