"""Camera backends: a USB camera (OpenCV VideoCapture), a folder of images, and the simulator.

Each backend has the same small interface (`source`, `grab() -> Frame`, `close()`) and raises
`ServiceError` with a typed code when it cannot deliver: `device_fault` for a missing or failing
device or an empty folder, `not_ready` for the simulator before the arm has reported its joints.
"""

# Matrix and image-size names (R, T, K, H, W) follow the maths and OpenCV.
# ruff: noqa: N806

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from colonypick.schemas.arm import ArmState
from colonypick.schemas.camera import CameraIntrinsics
from colonypick.schemas.ik import FKReply, FKRequest
from colonypick.schemas.keys import Keys
from colonypick.services.common import bus
from colonypick.services.common.bus import ServiceError

if TYPE_CHECKING:
    from colonypick.sim.rig import RigErrors

logger = logging.getLogger(__name__)

Source = Literal["device", "replay", "sim"]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


@dataclass
class Frame:
    """One captured frame.

    Attributes:
        rgb: (H, W, 3) uint8 RGB image.
        stamp: Unix time it was exposed [s].
        joints: arm joints when it was taken [rad, m] (sim), else None.
        name: file name (replay), else None.
        intrinsics: exact intrinsics when the backend knows them (sim), else None.
        camera_pose: (4, 4) base_T_camera the frame was rendered from (sim), else None.
    """

    rgb: NDArray[np.uint8]
    stamp: float
    joints: dict[str, float] | None = None
    name: str | None = None
    intrinsics: CameraIntrinsics | None = None
    camera_pose: NDArray[np.float64] | None = None


class Backend(Protocol):
    """What the camera service needs of a backend."""

    source: Source

    def grab(self) -> Frame:
        """A fresh frame; raises `ServiceError` (device_fault, not_ready) when there is none."""
        ...

    def close(self) -> None:
        """Release the device."""
        ...


class DeviceBackend:
    """A camera through OpenCV's VideoCapture, opened lazily and reopened after a failure.

    Args:
        device: index (0 = /dev/video0) or path/URL.
        width, height: frame size to ask for [px].
        warmup_frames: frames dropped before each capture, so the frame is fresh.
        capture_factory: makes the capture object (default `cv2.VideoCapture`); tests pass a fake.
    """

    source: Source = "device"

    def __init__(
        self,
        device: int | str = 0,
        width: int = 640,
        height: int = 480,
        warmup_frames: int = 2,
        capture_factory: Callable[[Any], Any] | None = None,
    ) -> None:
        self.device = device
        self.width = width
        self.height = height
        self.warmup_frames = warmup_frames
        self._factory = capture_factory
        self._cap: Any = None
        self._lock = threading.Lock()

    def _open(self) -> Any:
        import cv2

        factory = self._factory or cv2.VideoCapture
        cap = factory(self.device)
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            raise ServiceError(
                "device_fault",
                f"camera device {self.device!r} cannot be opened",
                {"device": str(self.device)},
            )
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(self.width))
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(self.height))
        logger.info("opened camera device %r", self.device)
        return cap

    def grab(self) -> Frame:
        """Read one frame (BGR from OpenCV, returned as RGB)."""
        with self._lock:
            if self._cap is None:
                self._cap = self._open()
            cap = self._cap
            for _ in range(self.warmup_frames):
                cap.grab()
            ok, frame = cap.read()
            if not ok or frame is None or getattr(frame, "size", 0) == 0:
                cap.release()
                self._cap = None
                raise ServiceError(
                    "device_fault",
                    f"camera device {self.device!r} returned no frame",
                    {"device": str(self.device)},
                )
            arr = np.asarray(frame)
            if arr.ndim == 2:
                arr = np.repeat(arr[..., None], 3, axis=2)
            rgb = np.ascontiguousarray(arr[..., 2::-1]).astype(np.uint8, copy=False)
            return Frame(rgb=rgb, stamp=time.time())

    def close(self) -> None:
        """Release the device."""
        with self._lock:
            if self._cap is not None:
                self._cap.release()
                self._cap = None


class ReplayBackend:
    """Images of a folder, in name order, cycling; undecodable files are skipped with a warning.

    Args:
        folder: the folder (not recursive).
    """

    source: Source = "replay"

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self._index = 0
        self._lock = threading.Lock()

    def files(self) -> list[Path]:
        """The image files replayed, in order."""
        if not self.folder.is_dir():
            return []
        return sorted(
            p for p in self.folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
        )

    def grab(self) -> Frame:
        """The next image of the folder."""
        import cv2

        with self._lock:
            files = self.files()
            if not files:
                raise ServiceError(
                    "device_fault",
                    f"replay folder {self.folder} has no images",
                    {"folder": str(self.folder)},
                )
            for _ in range(len(files)):
                path = files[self._index % len(files)]
                self._index += 1
                bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
                if bgr is None:
                    logger.warning("replay: skipping undecodable %s", path.name)
                    continue
                rgb = np.ascontiguousarray(bgr[..., ::-1], dtype=np.uint8)
                return Frame(rgb=rgb, stamp=time.time(), name=path.name)
            raise ServiceError(
                "device_fault",
                f"no image in {self.folder} can be decoded",
                {"folder": str(self.folder)},
            )

    def close(self) -> None:
        """Nothing to release."""


class SimBackend:
    """Renders the scene as the camera link sees it at the joints `arm/state` reports.

    Without a rig (or with the ideal one), at each grab: the newest arm state (subscribed),
    `ik/fk` of the camera link at those joints, then the plate renderer through the scene camera's
    pinhole model. With an imperfect rig (`colonypick.sim.rig.RigErrors`), what the true world
    shows: the true scene (`true_scene`), from the true camera pose (FK of `true_urdf` at the true
    joints of the newest `SimTruth` on `truth_key(station)`), through the true intrinsics
    (`true_camera`); the frame still carries what a real camera service knows: the joints
    `arm/state` reports and the nominal intrinsics (`header_intrinsics`, else the scene camera's),
    and no camera pose. Whenever a `SimTruth` is on the bus, the needle's touches it lists
    (`SimTruth.touches`) are drawn on the plate (`SceneRenderer.render(touches=...)`).

    Args:
        session: open Zenoh session.
        keys: the station's keys.
        scene: a `colonypick.sim.scene.Scene` (the nominal one, as the station file has it).
        camera_link: URDF link of the camera's optical frame.
        max_age_s: an arm state (or a SimTruth) older than this is unknown [s].
        fk_timeout_s: timeout of the ik/fk call [s].
        rig: the rig's errors; None or an ideal rig = the exact rig of before.
        urdf_text: the nominal URDF of the arm (rig only); None = the shipped reference arm.
        header_intrinsics: the intrinsics frames report with a rig (calibration's); None = the
            scene camera's nominal ones.
    """

    source: Source = "sim"

    def __init__(
        self,
        session: Any,
        keys: Keys,
        scene: Any,
        camera_link: str = "camera_optical",
        max_age_s: float = 2.0,
        fk_timeout_s: float = 2.0,
        rig: RigErrors | None = None,
        urdf_text: str | None = None,
        header_intrinsics: CameraIntrinsics | None = None,
    ) -> None:
        from colonypick.sim import rig as rigs
        from colonypick.sim.scene import SceneRenderer

        self.session = session
        self.keys = keys
        self.camera_link = camera_link
        self.max_age_s = max_age_s
        self.fk_timeout_s = fk_timeout_s
        self.rig: rigs.RigErrors | None = None if rig is None or rig.ideal else rig
        self.kinematics: rigs.Kinematics | None = None
        self.header_intrinsics = header_intrinsics
        if self.rig is None:
            self.renderer = SceneRenderer(scene)
        else:
            nominal_cam = scene.camera.camera()
            world: Any = rigs.true_scene(scene, self.rig)
            self.renderer = SceneRenderer(world, rigs.true_camera(nominal_cam, self.rig))
            self.kinematics = rigs.true_kinematics(self.rig, urdf_text)
            if self.header_intrinsics is None:
                self.header_intrinsics = nominal_cam.to_intrinsics()
        self._state = bus.Latest(session, keys.arm_state, ArmState)
        self._truth = bus.Latest(session, rigs.truth_key(keys.station), rigs.SimTruth)
        self._seq = 0
        self._lock = threading.Lock()
        self.last_labels: NDArray[np.uint16] | None = None
        #: base_T_camera the last frame was rendered from (with a rig: the true pose).
        self.last_pose: NDArray[np.float64] | None = None

    def camera_pose(self, joints: dict[str, float]) -> NDArray[np.float64]:
        """base_T_camera (4, 4) from `ik/fk` at `joints`.

        Raises:
            ServiceError: `not_ready` when ik does not answer, `internal` for a bad reply.
        """
        try:
            reply = bus.call(
                self.session,
                self.keys.ik_fk,
                FKRequest(joints=joints, links=[self.camera_link]),
                FKReply,
                timeout_s=self.fk_timeout_s,
            )
        except bus.RemoteError as exc:
            raise ServiceError(
                "not_ready", f"ik/fk refused the camera pose: {exc.error.message}"
            ) from exc
        except bus.CallError as exc:
            raise ServiceError("not_ready", f"ik/fk is not available: {exc}") from exc
        pose = reply.poses.get(self.camera_link)
        if pose is None:
            raise ServiceError("internal", f"ik/fk did not return link {self.camera_link!r}")
        T = np.asarray(pose.matrix, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ServiceError("internal", "ik/fk returned a malformed pose")
        return T

    def grab(self) -> Frame:
        """Render one frame at the arm's current joints."""
        latest = self._state.get(self.max_age_s)
        if latest is None:
            raise ServiceError(
                "not_ready",
                f"no arm/state in the last {self.max_age_s:g} s: the simulated camera needs the "
                "arm's joints",
            )
        state: ArmState = latest[0]
        joints = dict(state.joints)
        if self.kinematics is None:
            truth = self._truth.get()  # touch marks stay: any SimTruth, however old
            touches = truth[0].touches if truth is not None else None
            T = self.camera_pose(joints)
            pose: NDArray[np.float64] | None = T
            intr: CameraIntrinsics | None = self.renderer.camera.to_intrinsics()
        else:
            truth = self._truth.get(self.max_age_s)
            if truth is None:
                raise ServiceError(
                    "not_ready",
                    f"no sim/truth in the last {self.max_age_s:g} s: the simulated camera of an "
                    "imperfect rig needs the arm's true joints",
                )
            touches = truth[0].touches
            with self._lock:  # the URDF's scene graph is one state: one FK at a time
                T = self.kinematics.pose(dict(truth[0].joints), self.camera_link)
            pose = None  # a real camera does not know where it is
            intr = self.header_intrinsics
        with self._lock:
            self._seq += 1
            rgb, labels = self.renderer.render(T, frame_seed=self._seq, touches=touches)
            self.last_labels = labels
            self.last_pose = T
        return Frame(rgb=rgb, stamp=time.time(), joints=joints, intrinsics=intr, camera_pose=pose)

    def close(self) -> None:
        """Stop listening to arm/state and sim/truth."""
        self._state.close()
        self._truth.close()
