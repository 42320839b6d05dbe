"""Configuration of the IK service (section ``ik`` of the station YAML file)."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic import Field

from colonypick.schemas.common import MAX_POINTS
from colonypick.services.common.config import ServiceConfig
from colonypick.services.common.geometry import JOINT_LIMIT_TOLERANCE

#: The trained model for the reference arm that ships with the package.
DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "reference_arm"
#: The reference arm's camera link (`camera_optical`) as the tip, for `tip: camera_optical`.
DEFAULT_CAMERA_MODEL = Path(__file__).resolve().parent / "models" / "reference_arm_camera"


class IKConfig(ServiceConfig):
    """``colonypick serve ik`` settings; env overrides ``COLONYPICK_IK__<FIELD>``."""

    path_fields: ClassVar[tuple[str, ...]] = ("model", "extra_models", "urdf")

    model: str = Field(
        default=str(DEFAULT_MODEL),
        description="Model folder from `colonypick ik train` (its robot.urdf is the robot).",
    )
    extra_models: list[str] | None = Field(
        default=None,
        description="More model folders of the same URDF for other tip links; None = the "
        "shipped camera_optical model when `model` is the shipped reference-arm model.",
    )
    urdf: str | None = Field(
        default=None, description="Use this URDF instead of the model's copy (hash must match)."
    )
    camera_link: str = Field(
        default="camera_optical", description="Camera link reported by `ik/fk` by default."
    )
    approach_axis: tuple[float, float, float] = Field(
        default=(0.0, 0.0, 1.0),
        description="The tool (syringe) axis in the tip link's frame, for the approach constraint.",
    )
    max_targets: int = Field(
        default=MAX_POINTS, gt=0, le=MAX_POINTS,
        description="Most targets in one request (at most the schema's MAX_POINTS).",
    )
    limit_tolerance: float = Field(
        default=JOINT_LIMIT_TOLERANCE, ge=0, le=0.1,
        description="Slack on the URDF joint limits `ik/fk` and `near` are checked against "
        "[rad or m] (the arm's joint map uses the same default).",
    )
    workers: int = Field(default=1, ge=1, description="Handler threads per endpoint.")

    def resolved_extra_models(self) -> list[str]:
        """``extra_models``, or the shipped camera model next to the shipped default model."""
        if self.extra_models is not None:
            return list(self.extra_models)
        same = Path(self.model).resolve() == DEFAULT_MODEL
        return [str(DEFAULT_CAMERA_MODEL)] if same and DEFAULT_CAMERA_MODEL.is_dir() else []
