"""Configuration of the orchestrator (section `orchestrator` of the station YAML).

Lengths are metres in the `base` frame, angles radians, volumes microlitres, times seconds.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from colonypick.services.common.config import ServiceConfig


class DestinationConfig(BaseModel):
    """Where picked colonies are dispensed: a grid of slots filled row by row.

    `dish` is a grid of spots on a second agar dish; `well_plate_96` an 8 x 12 plate at 9 mm pitch.
    Explicit `slots` replace the grid.
    """

    model_config = ConfigDict(extra="forbid")

    kind: Literal["dish", "well_plate_96"] = Field(default="dish", description="Layout name.")
    origin_m: tuple[float, float] = Field(
        # A 4 x 6 grid centred on the reference layout's destination dish (robots/README.md).
        default=(0.1035, 0.1784), description="(x, y) of the first slot (A1) in base [m]."
    )
    pitch_m: float = Field(default=0.009, gt=0, description="Slot spacing [m].")
    rows: int = Field(default=4, ge=1, description="Rows of slots (along -x).")
    cols: int = Field(default=6, ge=1, description="Columns of slots (along -y).")
    z_m: float = Field(default=0.012, description="Height the tip dispenses at [m].")
    slots: list[tuple[float, float, float]] | None = Field(
        default=None, description="Explicit slot points (x, y, z) in base [m], in fill order."
    )

    def points(self) -> list[tuple[float, float, float]]:
        """Every slot (x, y, z) [m] in fill order."""
        if self.slots is not None:
            return [tuple(s) for s in self.slots]  # type: ignore[misc]
        rows, cols = (8, 12) if self.kind == "well_plate_96" else (self.rows, self.cols)
        x0, y0 = self.origin_m
        return [
            (x0 - r * self.pitch_m, y0 - c * self.pitch_m, self.z_m)
            for r in range(rows)
            for c in range(cols)
        ]


class OrchestratorConfig(ServiceConfig):
    """Everything the picking state machine needs that is not asked of another service."""

    journal_path: str | None = Field(
        default=None,
        description="SQLite journal of the station; None = <runs_dir>/journal-<station>.sqlite.",
    )
    runs_dir: str = Field(default="runs", description="Folder of run images and reports.")
    plate_center_m: tuple[float, float] = Field(
        default=(0.18, 0.0), description="(x, y) of the source plate centre in base [m]."
    )
    agar_z_m: float = Field(default=0.010, description="Height of the agar surface in base [m].")
    hover_height_m: float = Field(
        default=0.16, gt=0, description="Camera height above the agar when hovering [m]."
    )
    hover_joints: dict[str, float] | None = Field(
        default=None,
        description="Joints [rad] of the hover pose; None = ik/solve of the camera link pointing "
        "down above the plate centre.",
    )
    camera_link: str = Field(default="camera_optical", description="URDF link of the camera.")
    tip_link: str = Field(default="syringe_tip", description="URDF link of the syringe tip.")
    intrinsics: dict[str, float | int | list[float]] | None = Field(
        default=None,
        description="Fallback camera intrinsics (colonypick.schemas.camera.CameraIntrinsics "
        "fields) when the frame header has none.",
    )
    hand_eye: dict[str, list[float] | float | None] | None = Field(
        default=None,
        description="Hand-eye correction of the camera pose (HandEyeCorrection.to_dict()).",
    )
    approach_height_m: float = Field(
        default=0.02, gt=0, description="Height above the target for approach and retract [m]."
    )
    sample_depth_m: float = Field(
        default=0.0005, ge=0, description="How far below the agar surface the tip samples [m]."
    )
    aspirate_ul: float = Field(default=2.0, gt=0, description="Volume drawn per colony [uL].")
    dispense_ul: float = Field(default=2.0, gt=0, description="Volume pushed out per colony [uL].")
    destination: DestinationConfig = Field(
        default_factory=DestinationConfig, description="Destination layout."
    )
    ik_tolerance_m: float = Field(default=2e-4, gt=0, description="IK acceptance distance [m].")
    axis_tolerance_rad: float = Field(
        default=0.05, gt=0, description="Allowed tilt of the syringe from vertical [rad]."
    )
    call_timeout_s: float = Field(default=5.0, gt=0, description="Timeout of quick calls [s].")
    segment_timeout_s: float = Field(default=30.0, gt=0, description="Timeout of vision [s].")
    move_timeout_s: float = Field(default=40.0, gt=0, description="Timeout of one arm motion [s].")
    capture_retries: int = Field(default=3, ge=1, description="Frames tried before giving up.")
    retry_wait_s: float = Field(default=0.5, gt=0, description="Wait before retrying a call [s].")
    needed_services: list[str] = Field(
        default_factory=lambda: ["camera", "vision", "ik", "arm"],
        description="Services whose liveliness the run waits for (PAUSED while one is missing).",
    )
    auto_resume: bool = Field(
        default=True, description="Resume an unfinished run from the journal at start-up."
    )

    @model_validator(mode="after")
    def _check(self) -> OrchestratorConfig:
        if self.hover_joints is not None and not self.hover_joints:
            raise ValueError("hover_joints must name at least one joint")
        return self

    def journal_file(self) -> str:
        """Path of the journal file for this station."""
        return self.journal_path or f"{self.runs_dir}/journal-{self.bus.station}.sqlite"
