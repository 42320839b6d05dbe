"""Configuration of the camera service (section `camera` of the station YAML).

Env overrides: `COLONYPICK_CAMERA__<FIELD>`, e.g. `COLONYPICK_CAMERA__BACKEND=replay`.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, model_validator

from colonypick.schemas.common import MAX_IMAGE_SIDE_PX
from colonypick.services.common.config import ServiceConfig

Backend = Literal["device", "replay", "sim"]


class CameraConfig(ServiceConfig):
    """Which camera backend to run and how."""

    path_fields: ClassVar[tuple[str, ...]] = (
        "replay_dir", "scene", "intrinsics_file", "rig_file", "urdf",
    )  # fmt: skip

    backend: Backend = Field(
        default="device",
        description="`device` (OpenCV VideoCapture), `replay` (a folder of images, cycling) or "
        "`sim` (renders the scene from the camera link's pose at the joints arm/state reports).",
    )
    device: int | str = Field(
        default=0, description="VideoCapture index or path/URL (e.g. /dev/video0)."
    )
    width: int = Field(
        default=640, gt=0, le=MAX_IMAGE_SIDE_PX, description="Frame width asked of the device [px]."
    )
    height: int = Field(
        default=480, gt=0, le=MAX_IMAGE_SIDE_PX,
        description="Frame height asked of the device [px].",
    )
    warmup_frames: int = Field(
        default=2,
        ge=0,
        description="Frames grabbed and dropped before each capture (stale buffers).",
    )
    replay_dir: str | None = Field(default=None, description="Folder of images for `replay`.")
    scene: str | None = Field(
        default=None,
        description="Scene YAML for `sim`; None = the packaged colonypick/sim/scenes/default.yaml.",
    )
    intrinsics_file: str | None = Field(
        default=None,
        description="Intrinsics JSON/YAML written by `colonypick camera calibrate`, sent in every "
        "frame header (`sim` without `rig_file` always sends its own exact intrinsics).",
    )
    rig_file: str | None = Field(
        default=None,
        description="Rig errors YAML (`colonypick.sim.rig.RigErrors`) of an imperfect simulated "
        "rig (`sim` only): the frames show the true world (true scene, camera pose and "
        "intrinsics) and carry the nominal intrinsics (or `intrinsics_file`'s); None = the "
        "exact rig.",
    )
    urdf: str | None = Field(
        default=None,
        description="Nominal URDF of the arm the true one is made from (`sim` with `rig_file`); "
        "None = the shipped reference arm.",
    )
    camera_link: str = Field(default="camera_optical", description="URDF link of the camera (sim).")
    arm_state_max_age_s: float = Field(
        default=2.0, gt=0, description="Older arm/state counts as unknown (sim) [s]."
    )
    fk_timeout_s: float = Field(default=2.0, gt=0, description="Timeout of the ik/fk call [s].")
    preview_hz: float = Field(
        default=1.0, ge=0, description="Rate of camera/preview frames [Hz]; 0 = no preview."
    )
    preview_width: int = Field(default=320, gt=0, description="Width of preview frames [px].")
    preview_quality: int = Field(default=70, ge=10, le=100, description="JPEG quality of previews.")

    @model_validator(mode="after")
    def _rig_is_sim_only(self) -> CameraConfig:
        """A rig describes the simulated world: refuse it on a real camera or a replay."""
        if self.backend != "sim" and (self.rig_file is not None or self.urdf is not None):
            named = [f for f in ("rig_file", "urdf") if getattr(self, f) is not None]
            raise ValueError(
                f"{' and '.join(named)} describe the simulated camera: they need `backend: sim`, "
                f"not `backend: {self.backend}`"
            )
        return self

