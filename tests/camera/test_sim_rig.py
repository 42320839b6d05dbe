"""The sim camera on an imperfect rig: the true world in the picture, the nominal in the header.

A real Zenoh router; the test publishes `arm/state` (the belief) and `SimTruth` (what the servos
really did) as the simulated arm does, and checks the rendered frames against the pinhole
projection of the true and of the nominal world.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from colonypick.schemas.arm import ArmState
from colonypick.schemas.camera import CaptureRequest, FrameHeader
from colonypick.schemas.ik import FKReply, FKRequest
from colonypick.services.camera.config import CameraConfig
from colonypick.services.camera.service import setup
from colonypick.services.common import bus
from colonypick.services.common.config import ConfigError, load_config
from colonypick.services.common.geometry import PinholeCamera, look_at
from colonypick.services.common.service import Service
from colonypick.sim import rig as rigs
from colonypick.sim.scene import SceneRenderer, load_scene, scene_path
from tests.conftest import wait_for, wait_serving

ROOT = Path(__file__).resolve().parents[2]
HOVER = {"base_yaw": 0.0, "shoulder_pitch": 0.1950, "elbow_pitch": 0.0382, "wrist_pitch": 0.5522}
# the servos did not quite reach what the firmware believes: a few tenths of a degree each
TRUE = {k: v + d for (k, v), d in zip(HOVER.items(), (0.004, -0.006, 0.005, 0.003), strict=True)}


@pytest.fixture
def client(bus_config):
    with bus.open_session(bus_config) as s:
        yield s


def start(bus_config, client, **cfg_kw):
    cfg = CameraConfig(bus=bus_config, preview_hz=0, backend="sim", **cfg_kw)
    sess = bus.open_session(bus_config)
    svc = Service("camera", sess, bus_config.station)
    cam = setup(svc, cfg)
    svc.start()
    wait_serving(client, bus_config.station, "camera")
    return svc, sess, cam


def capture(client, keys):
    hdr, data = bus.call_blob(
        client, keys.camera_capture, CaptureRequest(encoding="image/png"), FrameHeader, 10.0
    )
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return hdr, np.ascontiguousarray(img[..., ::-1])  # RGB, as the renderer makes it


class World:
    """Publishes arm/state and sim/truth every 50 ms, as the simulated arm does."""

    def __init__(self, session, keys, truth: bool = True) -> None:
        self.believed = dict(HOVER)
        self.true = dict(TRUE)
        self.touches: list[tuple[float, float, float]] = []
        self._stop = threading.Event()
        self._state = session.declare_publisher(keys.arm_state)
        self._truth = session.declare_publisher(rigs.truth_key(keys.station)) if truth else None
        self._t = threading.Thread(target=self._loop, daemon=True)
        self._t.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            now = time.time()
            st = ArmState(
                stamp=now, connected=True, joints=self.believed, targets=self.believed,
                moving=False,
            )  # fmt: skip
            bus.publish(self._state, st)
            if self._truth is not None:
                tr = rigs.SimTruth(
                    stamp=now, joints=self.true, believed=self.believed,
                    touches=list(self.touches),
                )  # fmt: skip
                bus.publish(self._truth, tr)
            self._stop.wait(0.05)

    def close(self) -> None:
        self._stop.set()
        self._t.join()
        self._state.undeclare()
        if self._truth is not None:
            self._truth.undeclare()


def seen(cam, touches=None) -> bool:
    """Whether the camera holds the newest arm state, and a SimTruth with `touches` if given."""
    be = cam.backend
    if be._state.get(10.0) is None:
        return False
    if touches is None:
        return True
    tr = be._truth.get(10.0)
    return tr is not None and [tuple(t) for t in tr[0].touches] == touches


def blob_centres(rgb) -> np.ndarray:
    """Centroids (N, 2) [px] of the bright blobs (colonies) of a frame."""
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    agar = float(np.median(gray[gray > 60]))
    mask = (gray > agar + 25).astype(np.uint8)
    _, _, stats, cents = cv2.connectedComponentsWithStats(mask)
    return cents[1:][stats[1:, cv2.CC_STAT_AREA] >= 12]


def fk_routed(session, keys) -> bool:
    """Whether `session` reaches an ik/fk queryable (routing settles after declaring)."""
    try:
        bus.call(session, keys.ik_fk, FKRequest(joints=dict(HOVER), links=[]), FKReply, 2.0)
    except (bus.NoReply, bus.CallTimeout):
        return False
    return True


def nearest(points: np.ndarray, uv) -> float:
    return float(np.min(np.hypot(points[:, 0] - uv[0], points[:, 1] - uv[1])))


# ---------------------------------------------------------------------------------------------
def test_ideal_rig_renders_the_frames_of_before(bus_config, client, tmp_path):
    from colonypick.services.ik.service import pose_from_matrix

    # ik/fk answered from the URDF (yourdfpy FK: what ik answers, as test_camera_service checks)
    kin = rigs.Kinematics((ROOT / "robots" / "reference_arm.urdf").read_text())
    lock = threading.Lock()

    def fk(req: FKRequest) -> FKReply:
        with lock:
            return FKReply(
                poses={k: pose_from_matrix(kin.pose(dict(req.joints), k)) for k in req.links}
            )

    rig_file = tmp_path / "ideal.yaml"
    rigs.save_rig(rigs.draw_rig("ideal", 3), rig_file)
    svc, sess, cam = start(bus_config, client, rig_file=str(rig_file))
    served = bus.serve(client, svc.keys.ik_fk, FKRequest, fk)
    world = World(client, svc.keys)  # a SimTruth with other joints: the ideal rig ignores them
    try:
        assert cam.backend.rig is None and cam.backend.kinematics is None
        assert wait_for(lambda: fk_routed(sess, svc.keys), timeout=10)
        assert wait_for(lambda: seen(cam, []), timeout=10)
        hdr, img = capture(client, svc.keys)
        # the pose of ik/fk at the believed joints, the scene camera, frame seed 1: the old path
        T = kin.pose(HOVER, "camera_optical")
        old, _ = SceneRenderer(load_scene()).render(T, frame_seed=1)
        assert np.array_equal(img, old)
        assert hdr.camera_pose is not None and np.allclose(hdr.camera_pose, T, atol=1e-12)
        assert hdr.intrinsics == load_scene().camera.camera().to_intrinsics()
        # the touches a SimTruth lists are drawn on the exact rig too (the second look needs them)
        c = max(load_scene().colonies, key=lambda c: c.radius_m)
        tip = (c.x_m, c.y_m, load_scene().plate.agar_z_m)
        world.touches = [tip]
        assert wait_for(lambda: seen(cam, [tip]), timeout=10)
        hdr2, img2 = capture(client, svc.keys)
        marked, _ = SceneRenderer(load_scene()).render(T, frame_seed=hdr2.seq, touches=[tip])
        assert np.array_equal(img2, marked)
        assert not np.array_equal(img2, SceneRenderer(load_scene()).render(T, hdr2.seq)[0])
    finally:
        world.close()
        served.undeclare()
        svc.close()
        sess.close()


def test_realistic_rig_shows_the_true_world_and_reports_the_nominal(bus_config, client, tmp_path):
    rig = rigs.draw_rig("realistic", 7)
    rig_file = tmp_path / "rig.yaml"
    rigs.save_rig(rig, rig_file)
    scene = load_scene()
    svc, sess, cam = start(bus_config, client, rig_file=str(rig_file), arm_state_max_age_s=1.0)
    world = World(client, svc.keys, truth=False)
    try:
        # the belief alone is not enough: the camera of an imperfect rig needs the truth
        assert wait_for(lambda: seen(cam), timeout=10)
        with pytest.raises(bus.RemoteError) as err:
            capture(client, svc.keys)
        assert err.value.error.code == "not_ready" and "sim/truth" in err.value.error.message
        world.close()
        world = World(client, svc.keys)
        assert wait_for(lambda: seen(cam, []), timeout=10)
        hdr, img = capture(client, svc.keys)
        nominal_cam = scene.camera.camera()
        # the header: what the software knows (believed joints, nominal intrinsics, no pose)
        assert hdr.joints == HOVER and hdr.camera_pose is None
        assert hdr.intrinsics == nominal_cam.to_intrinsics()
        assert hdr.intrinsics != rigs.true_camera(nominal_cam, rig).to_intrinsics()
        # the picture: the true scene from the true pose through the true lens
        nominal_urdf = (ROOT / "robots" / "reference_arm.urdf").read_text()
        T_true = rigs.Kinematics(rigs.true_urdf(nominal_urdf, rig)).pose(TRUE, "camera_optical")
        T_nom = rigs.Kinematics(nominal_urdf).pose(HOVER, "camera_optical")
        assert np.allclose(cam.backend.last_pose, T_true, atol=1e-12)
        true_scene = rigs.true_scene(scene, rig)
        true_cam = rigs.true_camera(nominal_cam, rig)
        blobs = blob_centres(img)
        shifts, checked = [], 0
        isolated = set(scene.isolated(1.0e-3))  # touching colonies are one blob in the image
        for c, ct in zip(scene.colonies, true_scene.colonies, strict=True):
            if c.id not in isolated:
                continue
            uv_true = true_cam.project([[ct.x_m, ct.y_m, true_scene.plate.agar_z_m]], T_true)[0]
            uv_nom = nominal_cam.project([[c.x_m, c.y_m, scene.plate.agar_z_m]], T_nom)[0]
            if not (10 < uv_true[0] < 630 and 10 < uv_true[1] < 470):
                continue
            checked += 1
            assert nearest(blobs, uv_true) < 1.5  # every colony where the truth puts it
            shifts.append(float(np.hypot(*(uv_true - uv_nom))))
        assert checked >= 5
        # ... which is well away from where the nominal model expects it
        assert min(shifts) > 6.0, shifts
        # the dish centre: the same
        uv_c = true_cam.project([[*true_scene.plate.center_m, true_scene.plate.agar_z_m]], T_true)
        uv_n = nominal_cam.project([[*scene.plate.center_m, scene.plate.agar_z_m]], T_nom)
        assert np.hypot(*(uv_c - uv_n)[0]) > 6.0

        # a touch (the true tip at an aspirate) marks the colony where the needle went down
        c = max(true_scene.colonies, key=lambda c: c.radius_m)
        tip = (c.x_m, c.y_m, true_scene.plate.agar_z_m - 0.0003)
        world.touches = [tip]
        assert wait_for(lambda: seen(cam, [tip]), timeout=10)
        hdr2, img2 = capture(client, svc.keys)
        before, _ = cam.backend.renderer.render(T_true, frame_seed=hdr2.seq)
        diff = np.abs(img2.astype(int) - before.astype(int)).max(axis=2)
        u, v = true_cam.project([list(tip)], T_true)[0]
        yy, xx = np.mgrid[: diff.shape[0], : diff.shape[1]]
        near = np.hypot(xx - u, yy - v) < 6
        assert diff[near].max() > 40 and diff[~near].max() == 0
    finally:
        world.close()
        svc.close()
        sess.close()


def test_with_a_rig_the_header_carries_the_calibrated_intrinsics(bus_config, client, tmp_path):
    from colonypick.schemas.camera import CameraIntrinsics
    from colonypick.services.camera.calibrate import save_intrinsics

    rig_file = tmp_path / "rig.yaml"
    rigs.save_rig(rigs.draw_rig("realistic", 2), rig_file)
    # what `camera calibrate` wrote, at twice the size the sim camera renders
    calib = CameraIntrinsics(
        width=1280, height=960, fx=1170.0, fy=1168.0, cx=645.0, cy=471.0,
        dist=[-0.05, 0.01, 0.0, 0.0, 0.0],
    )  # fmt: skip
    intr_file = tmp_path / "intrinsics.json"
    save_intrinsics(calib, intr_file)
    svc, sess, cam = start(
        bus_config, client, rig_file=str(rig_file), intrinsics_file=str(intr_file)
    )
    world = World(client, svc.keys)
    try:
        assert wait_for(lambda: seen(cam, []), timeout=10)
        hdr, _ = capture(client, svc.keys)
        assert hdr.intrinsics is not None and (hdr.intrinsics.width, hdr.intrinsics.height) == (
            640, 480,
        )  # fmt: skip
        assert hdr.intrinsics.fx == pytest.approx(585.0) and hdr.intrinsics.cx == pytest.approx(
            322.25
        )
        assert hdr.intrinsics.dist == calib.dist
    finally:
        world.close()
        svc.close()
        sess.close()


def test_the_station_file_names_the_rig_relative_to_itself(tmp_path, monkeypatch):
    from colonypick.services.common.config import load_config

    (tmp_path / "lab").mkdir()
    station = tmp_path / "lab" / "station.yaml"
    station.write_text("camera: {backend: sim, rig_file: rig.yaml, urdf: arms/mine.urdf}\n")
    monkeypatch.chdir(tmp_path)
    cfg = load_config(CameraConfig, station, "camera")
    assert Path(cfg.rig_file) == tmp_path / "lab" / "rig.yaml"
    assert Path(cfg.urdf) == tmp_path / "lab" / "arms" / "mine.urdf"


def test_a_rig_on_a_real_camera_or_a_replay_is_refused(tmp_path):
    station = tmp_path / "station.yaml"
    for backend in ("device", "replay"):
        station.write_text(f"camera: {{backend: {backend}, rig_file: rig.yaml}}\n")
        with pytest.raises(ConfigError, match="rig_file describe the simulated camera"):
            load_config(CameraConfig, station, "camera")


def test_a_bad_rig_file_is_a_config_error(bus_config, tmp_path):
    bad = tmp_path / "rig.yaml"
    bad.write_text("joints: {base_yaw: {backlash_deg: -1}}\n")
    cfg = CameraConfig(bus=bus_config, preview_hz=0, backend="sim", rig_file=str(bad))
    with bus.open_session(bus_config) as sess:
        svc = Service("camera", sess, bus_config.station)
        with pytest.raises(ConfigError, match="rig_file"):
            setup(svc, cfg)
        svc.close()


# ---------------------------------------------------------------------------------------------
# touch marks, at the renderer
# ---------------------------------------------------------------------------------------------
def hover_view():
    scene = load_scene()
    r = SceneRenderer(scene)
    cx, cy = scene.plate.center_m
    z = scene.plate.agar_z_m
    return scene, r, look_at((cx, cy, z + 0.16), (cx, cy, z)), z  # the hover height


def changed(a, b, cam: PinholeCamera, pose, points, radius_px=6.0):
    """(max change within radius_px of each point, max change elsewhere)."""
    diff = np.abs(a.astype(int) - b.astype(int)).max(axis=2)
    yy, xx = np.mgrid[: diff.shape[0], : diff.shape[1]]
    near_any = np.zeros(diff.shape, bool)
    at = []
    for uv in cam.project([list(p) for p in points], pose):
        near = np.hypot(xx - uv[0], yy - uv[1]) < radius_px
        at.append(int(diff[near].max()))
        near_any |= near
    return at, int(diff[~near_any].max())


def test_touch_marks_change_the_pixels_at_the_touch_and_nowhere_else():
    scene, r, T, z = hover_view()
    big = max(scene.colonies, key=lambda c: c.radius_m)
    small = min(scene.colonies, key=lambda c: c.radius_m)
    bare = (scene.plate.center_m[0] - 0.02, scene.plate.center_m[1] - 0.02, z - 0.0005)
    assert scene.colony_at(bare[0], bare[1]) is None
    touches = [(big.x_m + 0.0003, big.y_m, z - 0.0005), (small.x_m, small.y_m, z), bare]
    before, labels = r.render(T, frame_seed=4)
    after, labels2 = r.render(T, frame_seed=4, touches=touches)
    at, elsewhere = changed(before, after, r.camera, T, touches)
    assert elsewhere == 0  # nothing but the touches changed
    assert at[0] > 60 and at[1] > 40  # a dent in each colony: clear at the hover resolution
    assert 2 <= at[2] <= 25  # a faint dimple on the bare agar
    assert np.array_equal(labels, labels2)  # a touched colony is still there
    # the dent is darker than the colony it is in (a pit, not a highlight)
    u, v = r.camera.project([list(touches[0])], T)[0].round().astype(int)
    assert after[v - 1 : v + 2, u - 1 : u + 2].mean() < before[v - 1 : v + 2, u - 1 : u + 2].mean()
    # deterministic, and the plain render is untouched by the marked one
    again, _ = r.render(T, frame_seed=4, touches=touches)
    assert np.array_equal(again, after)
    assert np.array_equal(r.render(T, frame_seed=4)[0], before)


def test_a_tip_that_stayed_above_the_colony_leaves_no_mark():
    scene, r, T, z = hover_view()
    c = max(scene.colonies, key=lambda c: c.radius_m)
    before, _ = r.render(T, frame_seed=2)
    high = [(c.x_m, c.y_m, z + 0.002), (0.0, 0.0, z)]  # 2 mm above it; far off the dish
    assert r.touch_marks(high) == []
    assert np.array_equal(r.render(T, frame_seed=2, touches=high)[0], before)
    with pytest.raises(ValueError, match="finite"):
        r.render(T, touches=[(c.x_m, float("nan"), z)])
    with pytest.raises(ValueError, match="finite"):
        r.render(T, touches=[(c.x_m, c.y_m)])


# ---------------------------------------------------------------------------------------------
# the second look: was the colony touched? (rig.find_touch, on two frames only)
# ---------------------------------------------------------------------------------------------
def jpeg(rgb):
    _, buf = cv2.imencode(
        ".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 92]
    )
    return np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])


@pytest.mark.parametrize("name", ["default", "blue-white"])
def test_find_touch_tells_a_touched_colony_from_a_missed_one(name):
    scene = load_scene(scene_path(name))
    rig = rigs.draw_rig("realistic", 5)
    nominal_urdf = (ROOT / "robots" / "reference_arm.urdf").read_text()
    kin = rigs.Kinematics(rigs.true_urdf(nominal_urdf, rig))
    world = rigs.true_scene(scene, rig)
    r = SceneRenderer(world, rigs.true_camera(scene.camera.camera(), rig))
    first = kin.pose(HOVER, "camera_optical")
    # the arm comes back to the hover pose through its backlash: the second look is a few px off
    back = dict(HOVER, shoulder_pitch=HOVER["shoulder_pitch"] - np.radians(0.5))
    back["elbow_pitch"] += np.radians(0.4)
    second = kin.pose(back, "camera_optical")
    before, labels = r.render(first, frame_seed=1)
    before = jpeg(before)  # as the camera service sends them
    z = world.plate.agar_z_m
    isolated = set(scene.isolated(1.0e-3))
    checked = 0
    for i, c in enumerate(world.colonies):
        if c.id not in isolated or i % 2:  # every other isolated colony: fast enough
            continue
        ys, xs = np.nonzero(labels == i + 1)
        box = (int(xs.min()) - 1, int(ys.min()) - 1, int(xs.max()) + 2, int(ys.max()) + 2)
        tip = (c.x_m - 0.3 * c.radius_m, c.y_m + 0.2 * c.radius_m, z - 0.0004)
        beside = (c.x_m + c.radius_m + 0.0006, c.y_m, z - 0.0004)  # on the agar just beside it
        touched = jpeg(r.render(second, frame_seed=2, touches=[tip])[0])
        missed = jpeg(r.render(second, frame_seed=3, touches=[beside])[0])
        found = rigs.find_touch(before, touched, box)
        uv = r.camera.project([list(tip)], second)[0]
        assert found is not None, c.id
        assert np.hypot(found[0] - uv[0], found[1] - uv[1]) < 1.5  # where the needle went
        assert rigs.find_touch(before, missed, box) is None, c.id
        checked += 1
    assert checked >= 4
    with pytest.raises(ValueError, match="one size"):
        rigs.find_touch(before, before[:10], (0, 0, 5, 5))
    with pytest.raises(ValueError, match="outside"):
        rigs.find_touch(before, before, (630, 0, 700, 5))
