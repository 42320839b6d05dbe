"""Test doubles of the camera, vision, ik and arm services, served on a real Zenoh session.

They answer with the real schemas through the real `serve` / `serve_blob`. The world is a toy but
a consistent one: the "arm" has Cartesian joints (base_yaw = x, shoulder_pitch = y, elbow_pitch =
z, in metres), the camera looks straight down from the joint point, the camera double renders the
colonies as white discs through the real pinhole model at the joints the arm reached, and the
vision double finds them in the decoded PNG with OpenCV. A wrong pose, back-projection or plan
shows up as a pick that misses.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from colonypick.schemas.arm import (
    ArmState,
    HomeRequest,
    JointsReply,
    MoveReply,
    MoveRequest,
    SyringeReply,
    SyringeRequest,
)
from colonypick.schemas.camera import CaptureRequest, FrameHeader
from colonypick.schemas.common import ErrorReply, PixelPoint, Point3, Pose
from colonypick.schemas.ik import FKReply, FKRequest, IKResult, IKSolution, SolveReply, SolveRequest
from colonypick.schemas.keys import Keys
from colonypick.schemas.vision import Colony, SegmentReply, SegmentRequest, SegmentTiming
from colonypick.services.common import bus
from colonypick.services.common.bus import ServiceError, serve, serve_blob
from colonypick.services.common.geometry import PinholeCamera, make_pose

JOINTS = ("base_yaw", "shoulder_pitch", "elbow_pitch", "wrist_pitch")
DOWN = np.diag([1.0, -1.0, -1.0])  # camera z (and syringe) pointing down


def fk_point(joints: dict[str, float]) -> np.ndarray:
    return np.array(
        [
            joints.get("base_yaw", 0.0),
            joints.get("shoulder_pitch", 0.0),
            joints.get("elbow_pitch", 0.0),
        ]
    )


def pose_of(joints: dict[str, float]) -> np.ndarray:
    return make_pose(DOWN, fk_point(joints))


@dataclass
class World:
    """Colonies (x, y, radius) [m] on the agar at z = 0, the camera model and fault switches."""

    colonies: list[tuple[float, float, float]]
    camera: PinholeCamera = field(
        default_factory=lambda: PinholeCamera(640, 480, 500.0, 500.0, 319.5, 239.5)
    )
    unreachable_near: tuple[float, float] | None = None  # targets within 3 mm: unreachable
    move_s: float = 0.02
    corrupt_frames: int = 0
    fault_on_move: int | None = None
    moves: int = 0
    segment_s: float = 0.0
    # The vision double thresholds this BGR channel (None: grey) at `vision_threshold`.
    vision_channel: int | None = None
    vision_threshold: int = 128
    # RGB 0-255 of each colony (None: all white): the camera draws them so, and the vision double
    # then measures their features with the real vision code (services/vision/features.py)
    colony_rgb: list[tuple[int, int, int]] | None = None
    samples_path: str | None = None  # aspirate points are appended here too (one JSON line each)
    samples: list[tuple[float, float, float]] = field(default_factory=list)
    dispenses: list[tuple[float, float, float]] = field(default_factory=list)
    joints: dict[str, float] = field(default_factory=lambda: dict.fromkeys(JOINTS, 0.0))
    held_ul: float = 0.0  # the syringe, published on arm/state as the real arm does
    # the reply to aspirate number `hold_aspirate` (1-based) waits for `release`: the syringe has
    # moved, the orchestrator has not heard it (a crash in between can be staged)
    hold_aspirate: int | None = None
    lose_held_aspirate: bool = False  # ...and that aspirate never reached the syringe
    state_muted: bool = False  # no arm/state while set: the arm is up but tells no volume
    syringe_calls: int = 0  # aspirate commands received
    spill_on_move: int | None = None  # at this move (1-based) the syringe empties (a reboot)
    held_reply: threading.Event = field(default_factory=threading.Event)
    release: threading.Event = field(default_factory=threading.Event)
    lock: threading.Lock = field(default_factory=threading.Lock)


class Double:
    """One fake service: its endpoints and its liveliness token."""

    def __init__(self, session: Any, keys: Keys, name: str) -> None:
        self.session, self.keys, self.name = session, keys, name
        self.served: list[bus.Served] = []
        self.token: Any = None

    def alive(self) -> None:
        self.token = self.session.liveliness().declare_token(self.keys.alive(self.name))

    def drop_token(self) -> None:
        if self.token is not None:
            self.token.undeclare()
            self.token = None

    def close(self) -> None:
        self.drop_token()
        for s in self.served:
            s.undeclare()
        self.served.clear()


class Station:
    """All four doubles on one session."""

    def __init__(
        self,
        session: Any,
        world: World,
        station: str = "local",
        services: tuple[str, ...] = ("camera", "vision", "ik", "arm"),
    ) -> None:
        self.session, self.world = session, world
        self.keys = Keys(station)
        self.doubles: dict[str, Double] = {}
        self._stop = threading.Event()
        # A camera without the arm in its process sees the joints on arm/state, as the sim does.
        self._arm_state = bus.Latest(session, self.keys.arm_state, ArmState)
        for name in services:
            self.start(name)
        self._state_pub = session.declare_publisher(self.keys.arm_state)
        self._state_thread = threading.Thread(target=self._publish_state, daemon=True)
        self._state_thread.start()

    def start(self, name: str) -> None:
        d = Double(self.session, self.keys, name)
        k = self.keys
        if name == "camera":
            d.served.append(serve(self.session, k.camera_capture, CaptureRequest, self.capture))  # type: ignore[arg-type]
        elif name == "vision":
            d.served.append(
                serve_blob(self.session, k.vision_segment, SegmentRequest, self.segment)
            )
        elif name == "ik":
            d.served.append(serve(self.session, k.ik_solve, SolveRequest, self.solve))
            d.served.append(serve(self.session, k.ik_fk, FKRequest, self.fk))
        elif name == "arm":
            d.served.append(serve(self.session, k.arm_move, MoveRequest, self.move))
            d.served.append(serve(self.session, k.arm_syringe, SyringeRequest, self.syringe))
            d.served.append(serve(self.session, k.arm_home, HomeRequest, self.home))
        d.alive()
        self.doubles[name] = d

    def stop(self, name: str) -> None:
        self.doubles.pop(name).close()

    def close(self) -> None:
        self._stop.set()
        self._state_thread.join(timeout=2)
        for name in list(self.doubles):
            self.stop(name)
        self._state_pub.undeclare()
        self._arm_state.close()

    def _publish_state(self) -> None:
        while not self._stop.is_set():
            if (
                "arm" in self.doubles
                and self.doubles["arm"].token is not None
                and not self.world.state_muted
            ):
                with self.world.lock:
                    j, held = dict(self.world.joints), self.world.held_ul
                bus.publish(
                    self._state_pub,
                    ArmState(stamp=time.time(), connected=True, joints=j, targets=j, moving=False,
                             held_ul=held),
                )
            self._stop.wait(0.1)

    # camera ----------------------------------------------------------------------------------
    def capture(self, req: CaptureRequest) -> tuple[FrameHeader, bytes]:
        w = self.world
        latest = None if "arm" in self.doubles else self._arm_state.get()
        if "arm" not in self.doubles and latest is None:
            raise ServiceError("not_ready", "no arm/state yet")
        with w.lock:
            joints = dict(w.joints) if latest is None else dict(latest[0].joints)
            corrupt = w.corrupt_frames > 0
            if corrupt:
                w.corrupt_frames -= 1
        cam = w.camera
        img = np.full((cam.height, cam.width, 3), 40, np.uint8)
        T = pose_of(joints)
        depth = float(fk_point(joints)[2])
        for k, (x, y, r) in enumerate(w.colonies):
            uv = cam.project(np.array([[x, y, 0.0]]), T)[0]
            rad = max(1, round(r * cam.fx / depth))
            bgr = (230, 230, 230) if w.colony_rgb is None else tuple(w.colony_rgb[k][::-1])
            cv2.circle(img, (round(uv[0]), round(uv[1])), rad, bgr, -1, cv2.LINE_8)
        ok, png = cv2.imencode(".png", img)
        assert ok
        data = b"\x89PNG garbage" if corrupt else png.tobytes()
        header = FrameHeader(
            seq=0, stamp=time.time(), width=cam.width, height=cam.height, encoding="image/png",
            source="sim", intrinsics=cam.to_intrinsics(), joints=joints,
        )  # fmt: skip
        return header, data

    # vision ----------------------------------------------------------------------------------
    def segment(self, req: SegmentRequest, data: bytes) -> SegmentReply:
        time.sleep(self.world.segment_s)
        w = self.world
        flag = cv2.IMREAD_GRAYSCALE if w.vision_channel is None else cv2.IMREAD_COLOR
        img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
        if img is None:
            raise ServiceError("invalid_request", "image does not decode")
        if w.vision_channel is not None:
            img = img[:, :, w.vision_channel]
        fg = (img > w.vision_threshold).astype(np.uint8)
        n, labels, stats, _cents = cv2.connectedComponentsWithStats(fg)
        colonies = []
        for i in range(1, n):
            x, y, bw, bh, area = (int(v) for v in stats[i])
            ys, xs = np.nonzero(labels == i)
            c = PixelPoint(u=float(xs.mean()), v=float(ys.mean()))
            pickable = area >= 20
            colonies.append(
                Colony(
                    id=i, centroid=c, pick=c, area_px=float(area), bbox=(x, y, bw, bh),
                    circularity=0.9, mean_rgb=(230.0, 230.0, 230.0), score=0.99,
                    inscribed_radius_px=float(np.sqrt(area / np.pi)), pickable=pickable,
                    reject_reason=None if pickable else "area",
                )
            )  # fmt: skip
        if w.colony_rgb is not None:
            colonies = _with_features(colonies, labels, data)
        return SegmentReply(
            width=img.shape[1], height=img.shape[0], colonies=colonies,
            n_pickable=sum(c.pickable for c in colonies), model="double",
            timing=SegmentTiming(decode_ms=0, model_ms=0, post_ms=0, total_ms=0),
        )  # fmt: skip

    # ik ----------------------------------------------------------------------------------------
    def solve(self, req: SolveRequest) -> SolveReply:
        results = []
        for t in req.targets:
            bad = self.world.unreachable_near
            if bad is not None and np.hypot(t.x - bad[0], t.y - bad[1]) < 0.003:
                err = ErrorReply(code="unreachable", message="outside the workspace")
                if not req.allow_partial:
                    raise ServiceError("unreachable", "outside the workspace")
                results.append(IKResult(target=t, error=err))
                continue
            joints = {
                "base_yaw": t.x,
                "shoulder_pitch": t.y,
                "elbow_pitch": t.z,
                "wrist_pitch": 0.0,
            }
            sol = IKSolution(
                joints={**joints, "syringe_plunger": 0.0}, reached=Point3(x=t.x, y=t.y, z=t.z),
                error_m=0.0, raw_error_m=0.0, mode=0, mode_weight=1.0,
            )  # fmt: skip
            results.append(IKResult(target=t, solution=sol))
        return SolveReply(results=results, latency_ms=0.1)

    def fk(self, req: FKRequest) -> FKReply:
        T = pose_of(req.joints)
        pose = Pose(
            position=tuple(T[:3, 3]), quaternion_xyzw=(1.0, 0.0, 0.0, 0.0), matrix=T.tolist()
        )
        return FKReply(poses={link: pose for link in (req.links or ["syringe_tip"])})

    # arm ---------------------------------------------------------------------------------------
    def move(self, req: MoveRequest) -> MoveReply:
        w = self.world
        if "syringe_plunger" in req.joints:
            raise ServiceError("invalid_request", "the orchestrator must not move the plunger")
        with w.lock:
            w.moves += 1
            if w.fault_on_move is not None and w.moves == w.fault_on_move:
                raise ServiceError("device_fault", "servo 2 stalled")
            if w.spill_on_move is not None and w.moves == w.spill_on_move:
                w.held_ul = 0.0  # the plunger went home: the sample is on the bench
        time.sleep(w.move_s)
        with w.lock:
            w.joints.update(req.joints)
            reached = dict(w.joints)
        return MoveReply(
            accepted=True, commanded=req.joints, servo_deg=dict.fromkeys(req.joints, 90.0),
            reached=reached, elapsed_s=w.move_s,
        )  # fmt: skip

    def syringe(self, req: SyringeRequest) -> SyringeReply:
        w = self.world
        with w.lock:
            w.syringe_calls += req.action == "aspirate"
            hold = req.action == "aspirate" and w.syringe_calls == w.hold_aspirate
            held = w.held_ul if hold and w.lose_held_aspirate else self._syringe_moves(req)
        if hold:
            w.held_reply.set()
            w.release.wait(timeout=30)
        return SyringeReply(plunger_m=0.0, held_ul=held, elapsed_s=0.0)

    def _syringe_moves(self, req: SyringeRequest) -> float:
        """The syringe acts at the tip's point (call with the world locked); the volume after."""
        w = self.world
        p = tuple(float(v) for v in fk_point(w.joints))
        (w.samples if req.action == "aspirate" else w.dispenses).append(p)  # type: ignore[arg-type]
        if req.action == "aspirate" and w.samples_path:
            with open(w.samples_path, "a") as f:
                f.write(json.dumps(p) + "\n")
        w.held_ul = max(0.0, w.held_ul + (req.volume_ul if req.action == "aspirate"
                                          else -req.volume_ul))
        return w.held_ul

    def home(self, req: HomeRequest) -> JointsReply:
        with self.world.lock:
            self.world.joints.update(dict.fromkeys(JOINTS, 0.0))
            self.world.joints["elbow_pitch"] = 0.1
            return JointsReply(joints=dict(self.world.joints))


def orchestrator_yaml(tmp: Any, endpoint: str, **extra: Any) -> dict[str, Any]:
    """The orchestrator section for this toy world."""
    cfg: dict[str, Any] = {
        "runs_dir": str(tmp / "runs"),
        "plate_center_m": [0.0, 0.0],
        "agar_z_m": 0.0,
        "hover_joints": {"base_yaw": 0.0, "shoulder_pitch": 0.0, "elbow_pitch": 0.15},
        "approach_height_m": 0.01,
        "sample_depth_m": 0.0005,
        "destination": {"slots": [[0.2, -0.05 + 0.01 * k, 0.0] for k in range(12)]},
        "retry_wait_s": 0.1,
        "call_timeout_s": 2.0,
        "move_timeout_s": 5.0,
        "bus": {"mode": "client", "connect": [endpoint]},
    }
    if "destinations" in extra:  # the named form replaces the single legacy section
        del cfg["destination"]
    cfg.update(extra)
    return cfg


def _with_features(colonies: list[Colony], labels: np.ndarray, data: bytes) -> list[Colony]:
    """The colonies with their mean colour and features, measured by the real vision code."""
    from dataclasses import asdict

    from colonypick.schemas.vision import ColonyFeatures
    from colonypick.services.vision.colony import ColonyProps
    from colonypick.services.vision.features import measure_features

    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR),
                       cv2.COLOR_BGR2RGB)
    props = [
        ColonyProps(
            id=c.id, centroid=(c.centroid.u, c.centroid.v), pick=(c.pick.u, c.pick.v),
            area_px=c.area_px, bbox=c.bbox, circularity=c.circularity,
            mean_rgb=tuple(float(v) for v in rgb[labels == c.id].mean(axis=0)),  # type: ignore[arg-type]
            score=c.score, inscribed_radius_px=c.inscribed_radius_px,
        )
        for c in colonies
    ]  # fmt: skip
    measure_features(props, None, 13.0)
    return [
        c.model_copy(update={"mean_rgb": p.mean_rgb,
                             "features": ColonyFeatures(**asdict(p.features))})
        for c, p in zip(colonies, props, strict=True)
    ]
