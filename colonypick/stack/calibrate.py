"""Calibration in the simulated loop: the lab's three steps, the simulated world answering.

`calibrate_station` runs, while the simulated stack of a station file is up, the same steps a
lab runs on real hardware, with the simulated world answering what a person or a target would:

1. **the arm's joint map** (`colonypick arm calibrate --fit-scale`'s `calibrate`): each servo
   joint goes to its two presets through the arm service (`arm/move`), each reached from below
   and from above (the servo's backlash), and the "person with a protractor" reads the true
   joint angle (`SimTruth.joints` on `rig.truth_key(station)`, from the pulses the firmware
   really emits through the servo plant) to 0.1 deg;
2. **the camera's intrinsics** (`colonypick camera calibrate`'s `calibrate_images`): checkerboard
   photos rendered through the true camera (`rig.true_camera`) at several board poses, as the
   photos a lab takes by hand, written as PNGs and read back;
3. **the hand-eye correction** (`colonypick camera handeye`'s `hand_eye_from_board`): a board
   lying at a known place on the plate's seat, photographed from the hover pose (the arm moved
   there with the joint map of step 1), rendered from the true camera pose (FK of the true URDF
   at the true joints) through the true intrinsics, corrected with the intrinsics of step 2;
4. **the tip** (the needle touching marks at known places, as a lab checks its tool offset): the
   tip is sent (nominal IK, the new joint map) onto six corners of the hand-eye board, as a pick
   goes down, and the world says where the needle really lands (`SimTruth.tip`, read to 0.1
   mm as a person reads the prick; the agar's height likewise, as a depth gauge). The link
   errors shift it a millimetre or so, the base servo's backlash turns it about the base axis:
   that map (`fit_tip_field`) moves the corrected camera pose (`tip_aware_hand_eye`), so that
   every colony is seen where the needle must be sent, and the agar height becomes the one at
   which the needle touches the agar.

Each step writes its file in the work folder; the function returns what to merge into the
station YAML plus `figures`: the residuals and each step's error against the rig's truth.
The step functions (`fit_joint_map`, `intrinsics_step`, `hand_eye_step`) need no bus: the tests
run them on the firmware in simavr and on rendered photos.
"""

# R, T, K follow the maths and OpenCV.
# ruff: noqa: N803, N806

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from colonypick.services.arm.calibrate import Driver, Measure, calibrate
from colonypick.services.arm.jointmap import JointCalibration, JointMap
from colonypick.services.common.geometry import PinholeCamera, invert_pose, make_pose
from colonypick.sim.rig import (
    SERVO_JOINTS,
    Kinematics,
    RigErrors,
    SimTruth,
    true_camera,
    true_kinematics,
)

logger = logging.getLogger(__name__)

#: A protractor's resolution [deg]: what a person reads.
PROTRACTOR_DEG = 0.1
#: Servo degrees past each preset before it is reached (more than any servo's half deadband).
APPROACH_DEG = 3.0
#: The intrinsics board (the lab's printed 9x6, 25 mm squares) and the hand-eye board (10 mm).
INTRINSICS_PATTERN = (9, 6)
INTRINSICS_SQUARE_M = 0.025
HANDEYE_PATTERN = (9, 6)
HANDEYE_SQUARE_M = 0.010
CAMERA_LINK = "camera_optical"


class SimCalibrationError(RuntimeError):
    """A calibration step in the simulated loop failed (no truth on the bus, a move refused)."""


#: What a person reads where the needle pricked the board, and the agar's height on a depth
#: gauge [m]: the tip step's measurements are the world's truth to this resolution, as the
#: protractor's are to `PROTRACTOR_DEG`.
GAUGE_M = 1e-4


def gauge(v: float) -> float:
    """A length [m] as a person measures it: rounded to `GAUGE_M`."""
    return round(v / GAUGE_M) * GAUGE_M


def protractor(q_rad: float) -> float:
    """`q_rad` as a person reads it on a protractor: rounded to `PROTRACTOR_DEG` [rad]."""
    return math.radians(round(math.degrees(q_rad) / PROTRACTOR_DEG) * PROTRACTOR_DEG)


# step 1: the joint map ---------------------------------------------------------------------------
def fit_joint_map(
    driver: Driver,
    joint_map: JointMap,
    measure: Measure,
    joints: list[str] | None = None,
    approach_deg: float = APPROACH_DEG,
    out: Callable[[str], None] = logger.info,
) -> JointMap:
    """`arm calibrate --fit-scale` of the servo joints, with `measure` answering for a person.

    `joints` defaults to the rig's servo joints the map has (the plunger has no protractor).
    """
    names = joints or [j for j in SERVO_JOINTS if j in joint_map.names]
    return calibrate(
        driver, joint_map, None, out, joints=names, fit_scale=True, measure=measure,
        approach_deg=approach_deg,
    )  # fmt: skip


def implied_servo_error(nominal: JointCalibration, fitted: JointCalibration) -> tuple[float, float]:
    """(zero offset [deg], gain error) of the servo that a fitted map implies.

    The true servo turns to ``90 + (cmd - 90) * (1 + gain) + zero`` and the world reads its joint
    through the nominal map; the fitted map is the inverse of that, so its slope gives the gain and
    its offset the zero.
    """
    one_g = (nominal.sign * nominal.scale) / (fitted.sign * fitted.scale)
    zero = nominal.offset_deg - 90.0 - (fitted.offset_deg - 90.0) * one_g
    return zero, one_g - 1.0


def joint_map_figures(nominal: JointMap, fitted: JointMap, rig: RigErrors) -> dict[str, Any]:
    """Per servo joint: the fitted zero and gain against the drawn ones, and the worst errors."""
    per: dict[str, Any] = {}
    for name in SERVO_JOINTS:
        if name not in nominal.names or name not in fitted.names:
            continue
        zero, gain = implied_servo_error(nominal.joints[name], fitted.joints[name])
        drawn = rig.joint(name)
        per[name] = {
            "zero_deg_fitted": round(zero, 4),
            "zero_deg_drawn": round(drawn.zero_deg, 4),
            "zero_error_deg": round(zero - drawn.zero_deg, 4),
            "gain_fitted": round(gain, 5),
            "gain_drawn": round(drawn.gain, 5),
            "gain_error": round(gain - drawn.gain, 5),
        }
    return {
        "joints": per,
        "zero_error_deg_max": max((abs(v["zero_error_deg"]) for v in per.values()), default=None),
        "gain_error_max": max((abs(v["gain_error"]) for v in per.values()), default=None),
    }


# step 2: the intrinsics --------------------------------------------------------------------------
def board_views(n: int = 14, seed: int = 0) -> list[NDArray[np.float64]]:
    """`n` camera_T_board poses a person holding the 25 mm board takes: tilted, 0.35-0.5 m off."""
    from colonypick.services.common.geometry import rot_x, rot_y, rot_z

    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R = (
            rot_x(rng.uniform(-0.5, 0.5))
            @ rot_y(rng.uniform(-0.5, 0.5))
            @ rot_z(rng.uniform(-0.3, 0.3))
        )
        t = np.array([rng.uniform(-0.15, 0.0), rng.uniform(-0.1, 0.0), rng.uniform(0.35, 0.5)])
        out.append(make_pose(R, t))
    return out


def intrinsics_step(
    nominal: PinholeCamera, rig: RigErrors, workdir: Path, views: int = 14, seed: int = 0
) -> tuple[Path, PinholeCamera, dict[str, Any]]:
    """Photos of the board through the true camera, then `camera calibrate`'s code on them.

    Writes `workdir/checkerboards/view*.png` and `workdir/camera_intrinsics.json`; returns that
    path, the calibrated camera and the figures (against `rig.true_camera(nominal)`).
    """
    import cv2

    from colonypick.services.camera.calibrate import calibrate_images, read_images, save_intrinsics
    from colonypick.sim.checkerboard import render_checkerboard

    true = true_camera(nominal, rig)
    folder = workdir / "checkerboards"
    folder.mkdir(parents=True, exist_ok=True)
    for k, T in enumerate(board_views(views, seed)):
        img = render_checkerboard(true, T, INTRINSICS_PATTERN, INTRINSICS_SQUARE_M, 0.01, seed + k)
        cv2.imwrite(str(folder / f"view{k:02d}.png"), img)
    res = calibrate_images(read_images(folder), INTRINSICS_PATTERN, INTRINSICS_SQUARE_M)
    path = workdir / "camera_intrinsics.json"
    save_intrinsics(res.intrinsics, path)
    got = PinholeCamera.from_intrinsics(res.intrinsics)
    figures = {
        "rms_px": round(res.rms_px, 4),
        "views_used": len(res.used),
        "fx": round(got.fx, 3),
        "fy": round(got.fy, 3),
        "cx": round(got.cx, 3),
        "cy": round(got.cy, 3),
        "k1": round(got.dist[0], 5),
        "fx_true": round(true.fx, 3),
        "fy_true": round(true.fy, 3),
        "cx_true": round(true.cx, 3),
        "cy_true": round(true.cy, 3),
        "k1_true": round(true.dist[0], 5),
        "focal_error_rel": round(max(abs(got.fx / true.fx - 1), abs(got.fy / true.fy - 1)), 6),
        "principal_error_px": round(float(math.hypot(got.cx - true.cx, got.cy - true.cy)), 4),
        "focal_error_rel_nominal": round(abs(nominal.fx / true.fx - 1), 6),
        "principal_error_px_nominal": round(
            float(math.hypot(nominal.cx - true.cx, nominal.cy - true.cy)), 4
        ),
    }
    return path, got, figures


# step 3: the hand-eye correction -----------------------------------------------------------------
def board_on_plate(center_m: tuple[float, float], z_m: float) -> NDArray[np.float64]:
    """base_T_board of the 10 mm hand-eye board lying centred on `center_m` at height `z_m`."""
    cols, rows = HANDEYE_PATTERN
    x = center_m[0] - (cols - 1) * HANDEYE_SQUARE_M / 2
    y = center_m[1] - (rows - 1) * HANDEYE_SQUARE_M / 2
    return make_pose(None, (x, y, z_m))


def hand_eye_step(
    camera: PinholeCamera,
    believed_pose: NDArray[np.float64],
    true_pose: NDArray[np.float64],
    true_cam: PinholeCamera,
    base_T_board: NDArray[np.float64],
    workdir: Path,
) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    """The board's photo from the true camera, then `camera handeye`'s code with `camera`.

    `believed_pose` is the camera pose the software computes (nominal FK at the joints it
    believes), `true_pose` where the camera really is. Writes `workdir/handeye.png` and
    `workdir/handeye.json`; returns that path, the correction (`to_dict`) and the figures.
    """
    import cv2

    from colonypick.services.camera.calibrate import hand_eye_from_board
    from colonypick.sim.checkerboard import render_checkerboard

    img = render_checkerboard(
        true_cam, invert_pose(true_pose) @ base_T_board, HANDEYE_PATTERN, HANDEYE_SQUARE_M, 0.01
    )
    cv2.imwrite(str(workdir / "handeye.png"), img)
    res = hand_eye_from_board(
        camera, believed_pose, img, HANDEYE_PATTERN, HANDEYE_SQUARE_M, base_T_board
    )
    path = workdir / "handeye.json"
    corr = res.correction.to_dict()
    path.write_text(json.dumps(corr, indent=2))
    fixed = res.correction.apply(believed_pose)

    def angle_deg(A: NDArray[np.float64], B: NDArray[np.float64]) -> float:
        c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2
        return math.degrees(math.acos(min(1.0, max(-1.0, float(c)))))

    figures = {
        "corners": res.corners,
        "board_error_mm_before": round(res.error_before_m * 1000, 4),
        "board_error_mm_after": round(res.error_after_m * 1000, 4),
        "camera_position_error_mm_before": round(
            float(np.linalg.norm(believed_pose[:3, 3] - true_pose[:3, 3])) * 1000, 4
        ),
        "camera_position_error_mm_after": round(
            float(np.linalg.norm(fixed[:3, 3] - true_pose[:3, 3])) * 1000, 4
        ),
        "camera_angle_error_deg_before": round(angle_deg(believed_pose, true_pose), 4),
        "camera_angle_error_deg_after": round(angle_deg(fixed, true_pose), 4),
    }
    return path, corr, figures


# step 4: the tip ---------------------------------------------------------------------------------
def board_marks(base_T_board: NDArray[np.float64]) -> NDArray[np.float64]:
    """Six inner corners of the hand-eye board in base (6, 3) [m]: the tip's marks.

    Its first, middle and last column on its first and last row: 80 x 50 mm over the plate.
    """
    cols, rows = HANDEYE_PATTERN
    ij = [(i, j) for j in (0, rows - 1) for i in (0, (cols - 1) // 2, cols - 1)]
    local = np.array([(i, j, 0.0) for i, j in ij]) * HANDEYE_SQUARE_M
    return np.asarray(local @ base_T_board[:3, :3].T + base_T_board[:3, 3], dtype=np.float64)


def fit_tip_field(aimed: NDArray[np.float64], true: NDArray[np.float64]) -> NDArray[np.float64]:
    """Where the needle lands, ``true ~ F @ aimed``: F (4, 4) a turn about base z and a shift.

    At least two points. The base servo's residual zero and backlash turn every landing point
    about the base axis; the link errors shift it nearly the same everywhere over the plate. The
    turn and the xy shift are the least-squares 2-D fit (Procrustes), the z shift the mean.
    """
    a = np.asarray(aimed, dtype=np.float64)
    b = np.asarray(true, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or len(a) < 2:
        raise ValueError(f"need two or more (x, y, z) pairs, got {a.shape} and {b.shape}")
    ca, cb = a[:, :2].mean(axis=0), b[:, :2].mean(axis=0)
    H = (a[:, :2] - ca).T @ (b[:, :2] - cb)
    yaw = math.atan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = np.zeros(3)
    t[:2] = cb - R[:2, :2] @ ca
    t[2] = float((b[:, 2] - a[:, 2]).mean())
    return make_pose(R, t)


def tip_aware_hand_eye(
    correction: dict[str, Any], believed_pose: NDArray[np.float64], tip_field: NDArray[np.float64]
) -> dict[str, Any]:
    """The hand-eye correction that makes the needle land on what the camera sees.

    The orchestrator sees a colony at P through the corrected camera and sends the tip there with
    the nominal kinematics, which put the needle at ``tip_field @ P`` (`fit_tip_field`). Seeing
    the world from the camera moved by the inverse map (and the agar plane moved the same:
    `calibrate_station` writes `agar_z_m`) shows the colony where the needle must be sent.
    """
    from colonypick.services.common.geometry import HandEyeCorrection, matrix_to_rotvec

    T = invert_pose(tip_field) @ HandEyeCorrection.from_dict(correction).apply(believed_pose)
    C = invert_pose(believed_pose) @ T
    return HandEyeCorrection(
        offset_m=tuple(float(v) for v in C[:3, 3]),  # type: ignore[arg-type]
        rotvec_rad=tuple(float(v) for v in matrix_to_rotvec(C[:3, :3])),  # type: ignore[arg-type]
        rms_error_m=correction.get("rms_error_m"),
    ).to_dict()


# the bus: the arm service and the world's truth --------------------------------------------------
class BusArm:
    """A `Driver` for `calibrate` that moves through the arm service (`arm/move`).

    The service holds the serial port while the stack is up, so calibration asks it: each
    channel's servo centidegrees are turned into the joint the service's own (nominal) map sends
    as exactly those centidegrees. `true_joints` reads the world's truth after a move.
    """

    def __init__(self, session: Any, station: str, service_map: JointMap, timeout_s: float = 30.0):
        from colonypick.schemas.keys import Keys
        from colonypick.services.common import bus
        from colonypick.sim.rig import truth_key

        self.session = session
        self.keys = Keys(station)
        self.map = service_map
        self.timeout_s = timeout_s
        self._truth = bus.Latest(session, truth_key(station), SimTruth)
        self._moved_at = time.monotonic()
        self.cdeg: dict[int, int] = {}

    #: Unused: `move` waits for the end of the motion (the driver's status index, for
    #: `calibrate()`'s `wait_idle` call).
    reply_status_index: int = 0

    def move(self, targets_cdeg: dict[int, int], /) -> object:
        """Move channels to servo centidegrees through `arm/move` (waits for the end)."""
        from colonypick.schemas.arm import MoveReply, MoveRequest
        from colonypick.services.common import bus

        joints = {
            self.map.by_channel(ch): self.map.joints[self.map.by_channel(ch)].from_servo(c / 100.0)
            for ch, c in targets_cdeg.items()
        }
        try:
            rep = bus.call(
                self.session, self.keys.arm_move, MoveRequest(joints=joints, wait=True,
                timeout_s=self.timeout_s), MoveReply, timeout_s=self.timeout_s + 5.0,
            )  # fmt: skip
        except bus.CallError as exc:
            raise SimCalibrationError(f"arm/move {joints}: {exc}") from exc
        if not rep.accepted:
            raise SimCalibrationError(f"arm/move {joints} was not accepted")
        self.cdeg.update(targets_cdeg)
        self._moved_at = time.monotonic()
        return rep

    def wait_idle(self, after_index: int, timeout_s: float, /) -> object:
        """Nothing to wait for: `move` replied at the end of the motion."""
        return None

    def truth(self, settle_s: float = 0.3, timeout_s: float = 5.0) -> SimTruth:
        """The newest `SimTruth` published at least `settle_s` after the last move ended.

        Raises:
            SimCalibrationError: none came (the arm is not the simulated one, or too old a one).
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            got = self._truth.get()
            at = self._truth.received_at()
            if got is not None and at is not None and at >= self._moved_at + settle_s:
                return got[0]
            time.sleep(0.05)
        raise SimCalibrationError(
            f"no sim truth within {timeout_s:.0f} s of a move: calibration in the loop needs "
            "the simulated arm (it publishes SimTruth)"
        )

    def close(self) -> None:
        """Undeclare the truth subscriber."""
        self._truth.close()


def _hover_joints(
    st: Any, cfg: Any, kin: Kinematics, out: Callable[[str], None]
) -> dict[str, float]:
    """The orchestrator's hover pose: its `hover_joints`, else the tip IK shifted (as it does)."""
    if cfg.hover_joints is not None:
        return dict(cfg.hover_joints)
    from colonypick.schemas.ik import Approach

    want = np.array([*cfg.plate_center_m, cfg.agar_z_m + cfg.hover_height_m])
    goal = want.copy()
    joints: dict[str, float] = {}
    for _ in range(6):
        rep = st.solve(
            [tuple(goal)], allow_partial=True,
            approach=Approach(axis_down=True, tolerance_rad=cfg.axis_tolerance_rad),
        )  # fmt: skip
        sol = rep.results[0].solution
        if sol is None:
            raise SimCalibrationError(f"no hover pose over the plate at {goal.tolist()}")
        joints = dict(sol.joints)
        err = want - kin.point(joints, CAMERA_LINK)
        if float(np.linalg.norm(err)) < 1e-3:
            break
        goal = goal + err
    out(f"hover pose: {joints}")
    return joints


def _touch(
    st: Any, arm: BusArm, fitted: JointMap, cfg: Any, point: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Send the tip onto `point` as a pick goes there; the true tip at the end.

    A pick comes from above the destination's first slot, to `approach_height_m` above the
    colony, then down: the servos' backlash is then taken up on the same sides as in a run.
    """
    from colonypick.schemas.ik import Approach

    _, dest = cfg.destination(None)
    sx, sy, sz = dest.points()[0]
    path = [
        (sx, sy, sz + cfg.approach_height_m),
        (float(point[0]), float(point[1]), float(point[2]) + cfg.approach_height_m),
        (float(point[0]), float(point[1]), float(point[2])),
    ]
    for p in path:
        rep = st.solve(
            [p], allow_partial=True,
            approach=Approach(axis_down=True, tolerance_rad=cfg.axis_tolerance_rad),
        )  # fmt: skip
        sol = rep.results[0].solution
        if sol is None:
            raise SimCalibrationError(f"the tip cannot reach {p} (touching a mark)")
        arm.move(fitted.to_cdeg({k: v for k, v in sol.joints.items() if k in fitted.names}))
    tip = arm.truth().tip
    if tip is None:
        raise SimCalibrationError("the sim truth has no tip position")
    return np.array([gauge(v) for v in tip], dtype=np.float64)  # the prick, read to 0.1 mm


def calibrate_station(
    cfg_path: Path,
    port: int,
    station: str,
    workdir: Path,
    rig: RigErrors,
    tip_touch: bool = True,
) -> dict[str, Any]:
    """Calibrate the simulated station of `cfg_path` (its stack up on tcp/127.0.0.1:`port`).

    Returns ``{"arm": {"calibration": path}, "camera": {"intrinsics_file": path},
    "orchestrator": {"hand_eye": {...}, "agar_z_m": z}, "figures": {...}}``: merge all but
    `figures` into the station YAML and restart the stack to use them. Without `tip_touch` the
    hand-eye is the camera's alone and the agar height stays (steps 1-3 of the module docstring).

    Raises:
        SimCalibrationError: the arm did not move, or no sim truth came.
    """
    from colonypick.robots import urdf
    from colonypick.services.arm.config import ArmConfig
    from colonypick.services.camera.calibrate import load_intrinsics
    from colonypick.services.camera.config import CameraConfig
    from colonypick.services.common.config import load_config
    from colonypick.services.orchestrator.config import OrchestratorConfig
    from colonypick.sim.scene import load_scene
    from colonypick.station import Station

    t0 = time.monotonic()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    arm_cfg = load_config(ArmConfig, cfg_path, "arm", {"backend": "sim"})
    cam_cfg = load_config(CameraConfig, cfg_path, "camera", {"backend": "sim"})
    orch = load_config(OrchestratorConfig, cfg_path, "orchestrator")
    nominal_map = JointMap.load(arm_cfg.calibration)
    scene = load_scene(cam_cfg.scene)
    nominal_cam = (
        PinholeCamera.from_intrinsics(load_intrinsics(cam_cfg.intrinsics_file))
        if cam_cfg.intrinsics_file
        else scene.camera.camera()
    )
    urdf_text = Path(urdf("reference_arm")).read_text()
    nominal_kin = Kinematics(urdf_text)
    true_kin = true_kinematics(rig, urdf_text)
    said: list[str] = []

    def out(line: str) -> None:
        said.append(line)
        logger.info("%s", line)

    figures: dict[str, Any] = {}
    with Station(connect=f"tcp/127.0.0.1:{port}", station=station, timeout_s=10.0) as st:
        arm = BusArm(st.session, station, nominal_map)
        try:
            # 1. the joint map: a person reads the true joint on a protractor
            def measure(name: str, q: float, servo_deg: float) -> float:
                return protractor(arm.truth().joints[name])

            fitted = fit_joint_map(arm, nominal_map, measure, out=out)
            cal_path = workdir / "arm_calibration.yaml"
            fitted.save(cal_path)
            figures["joint_map"] = joint_map_figures(nominal_map, fitted, rig)

            # 2. the intrinsics: no arm needed
            intr_path, cam, figures["intrinsics"] = intrinsics_step(nominal_cam, rig, workdir)

            # 3. the hand-eye: the arm at the hover pose with the new joint map
            hover = _hover_joints(st, orch, nominal_kin, out)
            cdeg = fitted.to_cdeg(hover)
            arm.move(cdeg)
            believed = {  # what the software believes, through the new map
                fitted.by_channel(ch): fitted.joints[fitted.by_channel(ch)].from_servo(c / 100)
                for ch, c in cdeg.items()
            }
            truth = arm.truth()
            board = board_on_plate(tuple(orch.plate_center_m), orch.agar_z_m)  # type: ignore[arg-type]
            he_path, corr, figures["hand_eye"] = hand_eye_step(
                cam,
                nominal_kin.pose(believed, CAMERA_LINK),
                true_kin.pose(truth.joints, CAMERA_LINK),
                true_camera(nominal_cam, rig),
                board,
                workdir,
            )
            figures["hand_eye"]["mount_mm_drawn"] = list(rig.camera.mount_mm)
            figures["hand_eye"]["file"] = str(he_path)
            orch_out: dict[str, Any] = {"hand_eye": corr}

            # 4. the tip on the board's corners; the agar where the needle touches it
            if tip_touch:
                marks = board_marks(board)
                landed = np.array([_touch(st, arm, fitted, orch, m) for m in marks])
                F = fit_tip_field(marks, landed)
                # the agar's height as a depth gauge reads it (the sim answers, to 0.1 mm)
                agar_true = gauge(orch.agar_z_m + rig.agar_mm / 1000.0)
                orch_out = {
                    "hand_eye": tip_aware_hand_eye(
                        corr, nominal_kin.pose(believed, CAMERA_LINK), F
                    ),
                    "agar_z_m": round(agar_true - float(F[2, 3]), 6),
                }
                he_path.write_text(json.dumps(orch_out["hand_eye"], indent=2))
                errs = landed - marks
                shift = errs - errs.mean(axis=0)
                fitted_res = landed - (marks @ F[:3, :3].T + F[:3, 3])

                def mm_xy(v: NDArray[np.float64]) -> float:
                    return round(float(np.linalg.norm(v[:, :2], axis=1).mean()) * 1000, 4)

                figures["tip"] = {
                    "marks": len(marks),
                    "error_mm_mean": [round(float(v) * 1000, 4) for v in errs.mean(axis=0)],
                    "error_mm_xy_mean": mm_xy(errs),
                    "field_yaw_deg": round(math.degrees(math.atan2(F[1, 0], F[0, 0])), 4),
                    "field_shift_mm": [round(float(v) * 1000, 4) for v in F[:3, 3]],
                    "residual_mm_xy_mean_shift_only": mm_xy(shift),
                    "residual_mm_xy_mean": mm_xy(fitted_res),
                    "residual_mm_xy_max": round(
                        float(np.linalg.norm(fitted_res[:, :2], axis=1).max()) * 1000, 4
                    ),
                    "errors_mm": [[round(float(v) * 1000, 3) for v in r] for r in errs],
                    "agar_z_m_nominal": orch.agar_z_m,
                    "agar_z_m_calibrated": orch_out["agar_z_m"],
                    "agar_mm_drawn": rig.agar_mm,
                }
            arm.move(fitted.to_cdeg(fitted.home()))
        finally:
            arm.close()
    figures["elapsed_s"] = round(time.monotonic() - t0, 2)
    return {
        "arm": {"calibration": str(cal_path)},
        "camera": {"intrinsics_file": str(intr_path)},
        "orchestrator": orch_out,
        "figures": figures,
    }
