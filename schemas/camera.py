"""camera/capture, camera/preview and the camera model.

A frame travels as raw encoded bytes (`image/jpeg` or `image/png`) in the payload with a
`FrameHeader` as JSON in the attachment.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field, field_validator

from colonypick.schemas.common import (
    MAX_IMAGE_SIDE_PX,
    MAX_PATH_LEN,
    MAX_PIXEL_COORD,
    PART_CONFIG,
    Joints,
    Matrix4,
    Message,
)

Encoding = Literal["image/jpeg", "image/png"]


class CameraIntrinsics(BaseModel):
    """Pinhole intrinsics with OpenCV distortion (k1, k2, p1, p2, k3), for one image size."""

    model_config = PART_CONFIG

    width: int = Field(
        gt=0, le=MAX_IMAGE_SIDE_PX, description="Image width the intrinsics are for [px]."
    )
    height: int = Field(
        gt=0, le=MAX_IMAGE_SIDE_PX, description="Image height the intrinsics are for [px]."
    )
    fx: float = Field(gt=0, le=MAX_PIXEL_COORD, description="Focal length along u [px].")
    fy: float = Field(gt=0, le=MAX_PIXEL_COORD, description="Focal length along v [px].")
    cx: float = Field(
        ge=-MAX_PIXEL_COORD, le=MAX_PIXEL_COORD, description="Principal point u [px]."
    )
    cy: float = Field(
        ge=-MAX_PIXEL_COORD, le=MAX_PIXEL_COORD, description="Principal point v [px]."
    )
    dist: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 0.0],
        max_length=8,
        description="OpenCV distortion coefficients (k1, k2, p1, p2, k3).",
    )
    rms_px: float | None = Field(
        default=None, ge=0,
        description="Reprojection RMS of the calibration that produced these [px]."
    )

    @field_validator("dist")
    @classmethod
    def _five(cls, v: list[float]) -> list[float]:
        if len(v) not in (4, 5, 8):
            raise ValueError("dist must have 4, 5 or 8 coefficients")
        return v


class CaptureRequest(Message):
    """Ask the camera for one fresh frame."""

    encoding: Encoding = Field(default="image/jpeg", description="Encoding of the returned frame.")
    jpeg_quality: int = Field(default=92, ge=10, le=100, description="JPEG quality (1-100).")


class FrameHeader(Message):
    """Header of one frame (the attachment of a capture reply or a preview sample)."""

    seq: int = Field(ge=0, description="Frame counter of this camera since start.")
    stamp: float = Field(ge=0, description="Unix time the frame was exposed [s].")
    width: int = Field(gt=0, le=MAX_IMAGE_SIDE_PX, description="Image width [px].")
    height: int = Field(gt=0, le=MAX_IMAGE_SIDE_PX, description="Image height [px].")
    encoding: Encoding = Field(description="Encoding of the payload bytes.")
    source: Literal["device", "replay", "sim"] = Field(description="Which backend produced it.")
    intrinsics: CameraIntrinsics | None = Field(
        default=None, description="Calibrated intrinsics for this image size, if known."
    )
    joints: Joints | None = Field(
        default=None,
        description="Arm joints [rad, m] reported when the frame was taken (sim), if known.",
    )
    name: str | None = Field(
        default=None, max_length=MAX_PATH_LEN, description="File name for the replay backend."
    )
    camera_pose: Matrix4 | None = Field(
        default=None,
        description="base_T_camera (4x4, row-major, metres) the frame was rendered from (sim "
        "backend only: the camera link's FK pose at `joints`).",
    )
