"""`colonypick serve camera`: answers camera/capture and publishes camera/preview.

The reply of `camera/capture` is the encoded frame (JPEG or PNG bytes) in the payload with a
`FrameHeader` as JSON in the attachment (`colonypick.services.common.bus.call_blob` reads both).
Failures are
typed replies: `device_fault` (no device, no frame, empty replay folder), `not_ready` (sim before
the arm reports its joints, or without ik), and the service keeps serving.
"""

from __future__ import annotations

import argparse
import logging
import threading
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from colonypick.schemas.camera import CameraIntrinsics, CaptureRequest, Encoding, FrameHeader
from colonypick.services.camera.backends import (
    Backend,
    DeviceBackend,
    Frame,
    ReplayBackend,
    SimBackend,
)
from colonypick.services.camera.config import CameraConfig
from colonypick.services.common.args import bus_overrides
from colonypick.services.common.bus import ServiceError
from colonypick.services.common.config import ConfigError, load_config
from colonypick.services.common.service import Service, run_service

logger = logging.getLogger(__name__)


def encode(rgb: NDArray[np.uint8], encoding: Encoding, jpeg_quality: int = 92) -> bytes:
    """Encode an RGB image (H, W, 3) uint8 as JPEG or PNG bytes."""
    import cv2

    bgr = np.ascontiguousarray(rgb[..., ::-1])
    if encoding == "image/png":
        ok, buf = cv2.imencode(".png", bgr)
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    if not ok:
        raise ServiceError("internal", f"could not encode the frame as {encoding}")
    return bytes(buf.tobytes())


def scale_intrinsics(intr: CameraIntrinsics, width: int, height: int) -> CameraIntrinsics:
    """The same lens at another image size (a camera that resizes; distortion is unchanged)."""
    if intr.width == width and intr.height == height:
        return intr
    sx, sy = width / intr.width, height / intr.height
    return intr.model_copy(
        update={
            "width": width,
            "height": height,
            "fx": intr.fx * sx,
            "fy": intr.fy * sy,
            "cx": (intr.cx + 0.5) * sx - 0.5,
            "cy": (intr.cy + 0.5) * sy - 0.5,
        }
    )


class CameraHandlers:
    """The handlers of the camera service around one backend.

    Args:
        backend: where frames come from.
        intrinsics: calibrated intrinsics to put in headers (scaled to the frame size), if any.
    """

    def __init__(self, backend: Backend, intrinsics: CameraIntrinsics | None = None) -> None:
        self.backend = backend
        self.intrinsics = intrinsics
        self.seq = 0
        self._lock = threading.Lock()

    def frame(self) -> tuple[Frame, int]:
        """Grab one frame and number it."""
        frame = self.backend.grab()
        with self._lock:
            self.seq += 1
            return frame, self.seq

    def header(self, frame: Frame, seq: int, encoding: Encoding) -> FrameHeader:
        """The header describing `frame`."""
        h, w = frame.rgb.shape[:2]
        intr = frame.intrinsics
        if intr is None and self.intrinsics is not None:
            intr = scale_intrinsics(self.intrinsics, w, h)
        return FrameHeader(
            seq=seq,
            stamp=frame.stamp,
            width=w,
            height=h,
            encoding=encoding,
            source=self.backend.source,
            intrinsics=intr,
            joints=frame.joints,
            name=frame.name,
            camera_pose=None if frame.camera_pose is None else frame.camera_pose.tolist(),
        )

    def capture(self, req: CaptureRequest) -> tuple[FrameHeader, bytes]:
        """Handler of camera/capture: (header, encoded frame)."""
        frame, seq = self.frame()
        data = encode(frame.rgb, req.encoding, req.jpeg_quality)
        return self.header(frame, seq, req.encoding), data

    def preview(self, width: int, quality: int) -> tuple[FrameHeader, bytes]:
        """A small JPEG frame for camera/preview."""
        import cv2

        frame, seq = self.frame()
        h, w = frame.rgb.shape[:2]
        if w > width:
            small = np.asarray(
                cv2.resize(frame.rgb, (width, round(h * width / w)), interpolation=cv2.INTER_AREA),
                dtype=np.uint8,
            )
            frame = Frame(small, frame.stamp, frame.joints, frame.name, None, frame.camera_pose)
        return self.header(frame, seq, "image/jpeg"), encode(frame.rgb, "image/jpeg", quality)


def make_backend(cfg: CameraConfig, svc: Service | None = None) -> Backend:
    """The backend the config names (the sim backend needs the service's session).

    Raises:
        ConfigError: a replay without folder, a sim without session, or a bad scene file.
    """
    if cfg.backend == "device":
        return DeviceBackend(cfg.device, cfg.width, cfg.height, cfg.warmup_frames)
    if cfg.backend == "replay":
        if not cfg.replay_dir:
            raise ConfigError("camera backend `replay` needs `replay_dir`")
        return ReplayBackend(cfg.replay_dir)
    if svc is None:
        raise ConfigError("camera backend `sim` needs a Zenoh session")
    from colonypick.sim.scene import SceneError, load_scene

    try:
        scene = load_scene(cfg.scene)
    except SceneError as exc:
        raise ConfigError(str(exc)) from exc
    rig, urdf_text, header = _sim_rig(cfg, scene)
    return SimBackend(
        svc.session,
        svc.keys,
        scene,
        camera_link=cfg.camera_link,
        max_age_s=cfg.arm_state_max_age_s,
        fk_timeout_s=cfg.fk_timeout_s,
        rig=rig,
        urdf_text=urdf_text,
        header_intrinsics=header,
    )


def _sim_rig(cfg: CameraConfig, scene: Any) -> tuple[Any, str | None, CameraIntrinsics | None]:
    """The rig of `cfg.rig_file`, the nominal URDF text and the intrinsics frames report.

    Raises:
        ConfigError: a rig, URDF or intrinsics file that cannot be read.
    """
    if not cfg.rig_file:
        return None, None, None
    import yaml
    from pydantic import ValidationError

    from colonypick.sim.rig import load_rig

    try:
        rig = load_rig(cfg.rig_file)
    except (OSError, ValueError, ValidationError, yaml.YAMLError) as exc:
        raise ConfigError(f"camera rig_file {cfg.rig_file}: {exc}") from exc
    urdf_text = None
    if cfg.urdf:
        try:
            urdf_text = Path(cfg.urdf).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"camera urdf {cfg.urdf}: {exc}") from exc
    header = None
    if cfg.intrinsics_file:
        from colonypick.services.camera.calibrate import load_intrinsics

        cam = scene.camera
        header = scale_intrinsics(load_intrinsics(cfg.intrinsics_file), cam.width, cam.height)
    return rig, urdf_text, header


def setup(svc: Service, cfg: CameraConfig, backend: Backend | None = None) -> CameraHandlers:
    """Declare camera/capture and start the camera/preview stream on `svc`.

    Args:
        svc: the running service.
        cfg: its config.
        backend: use this backend instead of the configured one (tests).
    """
    from colonypick.services.camera.calibrate import load_intrinsics

    intr = load_intrinsics(cfg.intrinsics_file) if cfg.intrinsics_file else None
    be = backend or make_backend(cfg, svc)
    cam = CameraHandlers(be, intr)
    svc.on_close(be.close)
    svc.answer("capture", cam.capture)
    svc.info_extra = lambda: {
        "backend": be.source,
        "frames": cam.seq,
        "intrinsics": cam.intrinsics.model_dump() if cam.intrinsics else None,
    }
    if cfg.preview_hz > 0:
        svc.publish_every(
            "preview",
            1.0 / cfg.preview_hz,
            lambda: cam.preview(cfg.preview_width, cfg.preview_quality),
            first_now=False,
        )
    return cam


def load(args: argparse.Namespace) -> CameraConfig:
    """The camera config from `--config`, the environment, the bus flags and `--sim`."""
    overrides: dict[str, Any] = dict(bus_overrides(args))
    if getattr(args, "sim", False):
        overrides["backend"] = "sim"
    cfg = load_config(CameraConfig, getattr(args, "config", None), "camera", overrides)
    if cfg.backend == "replay" and cfg.replay_dir and not Path(cfg.replay_dir).is_dir():
        logger.warning(
            "replay folder %s does not exist (captures answer device_fault)", cfg.replay_dir
        )
    return cfg


def main(args: argparse.Namespace) -> int:
    """Entry of `colonypick serve camera`; returns the exit code."""
    return run_service("camera", load(args), setup)
