"""Configuration of the orchestrator (section `orchestrator` of the station YAML).

Lengths are metres in the `base` frame, angles radians, volumes microlitres, times seconds.
"""

from __future__ import annotations

import math
import re
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from colonypick.services.common.config import ServiceConfig

PLATE_ROWS = "ABCDEFGH"
"""Row letters of a 96-well plate."""

DEFAULT_DESTINATION = "plate-1"
"""The destination a run uses when neither the request nor the config names one."""

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def well_name(kind: str, slot: int) -> str:
    """The name of slot `slot` (0-based, fill order) of a destination of `kind`.

    96-well plates are filled row-major, the plate-reader convention: A1, A2, ..., A12, B1, ...
    H12. Dish spots are S1, S2, ...
    """
    if kind == "plate96":
        return f"{PLATE_ROWS[slot // 12]}{slot % 12 + 1}"
    return f"S{slot + 1}"


class DestinationConfig(BaseModel):
    """One named destination: a 96-well plate (`plate96`) or a dish of spots (`dish`).

    The slots form a grid from `origin_m` (well A1 / spot S1): rows step along -x, columns along
    -y, the whole grid turned by `yaw_rad` about z. A `plate96` is 8 x 12 wells at 9 mm (`rows`,
    `cols` are ignored); a `dish` is `rows` x `cols` spots. Explicit `slots` replace the grid (a
    `plate96` then needs all 96, in the order A1..A12, B1, ... H12). Slots are filled row-major.
    """

    model_config = ConfigDict(extra="forbid")

    kind: Literal["plate96", "dish"] = Field(default="dish", description="Layout name.")
    origin_m: tuple[float, float] = Field(
        # A 4 x 6 grid centred on the reference layout's destination dish (robots/README.md).
        default=(0.1035, 0.1784),
        description="(x, y) of the first slot (A1 / S1) in base [m].",
    )
    yaw_rad: float = Field(default=0.0, description="Turn of the slot grid about z [rad].")
    pitch_m: float = Field(default=0.009, gt=0, description="Slot spacing [m].")
    rows: int = Field(default=4, ge=1, description="Rows of slots of a dish (along -x).")
    cols: int = Field(default=6, ge=1, description="Columns of slots of a dish (along -y).")
    z_m: float = Field(default=0.012, description="Height the tip dispenses at [m].")
    slots: list[tuple[float, float, float]] | None = Field(
        default=None, description="Explicit slot points (x, y, z) in base [m], in fill order."
    )

    @model_validator(mode="before")
    @classmethod
    def _legacy_kind(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("kind") == "well_plate_96":
            data = {**data, "kind": "plate96"}  # the name before destinations were named
        return data

    @model_validator(mode="after")
    def _check(self) -> DestinationConfig:
        if self.kind == "plate96" and self.slots is not None and len(self.slots) != 96:
            raise ValueError(f"a plate96 has 96 wells; {len(self.slots)} slots given")
        if self.slots is not None and not self.slots:
            raise ValueError("slots must list at least one point")
        return self

    def points(self) -> list[tuple[float, float, float]]:
        """Every slot (x, y, z) [m] in fill order."""
        if self.slots is not None:
            return [tuple(s) for s in self.slots]  # type: ignore[misc]
        rows, cols = (8, 12) if self.kind == "plate96" else (self.rows, self.cols)
        x0, y0 = self.origin_m
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        out = []
        for r in range(rows):
            for k in range(cols):
                dx, dy = -r * self.pitch_m, -k * self.pitch_m
                out.append((x0 + c * dx - s * dy, y0 + s * dx + c * dy, self.z_m))
        return out

    def well_names(self) -> list[str]:
        """The name of every slot, in fill order (A1..H12, or S1, S2, ...)."""
        return [well_name(self.kind, i) for i in range(len(self.points()))]


def plate96_at(center_m: tuple[float, float], yaw_rad: float, z_m: float) -> DestinationConfig:
    """A 96-well plate (9 mm pitch) centred on `center_m`, its grid turned by `yaw_rad`."""
    p = 0.009
    dx, dy = -3.5 * p, -5.5 * p  # centre of the grid, from A1, before the turn
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    a1 = (center_m[0] - (c * dx - s * dy), center_m[1] - (s * dx + c * dy))
    return DestinationConfig(kind="plate96", origin_m=a1, yaw_rad=yaw_rad, pitch_m=p, z_m=z_m)


def _default_destinations() -> dict[str, DestinationConfig]:
    # The simulated station (robots/README.md): the destination spot 60 degrees to the left of
    # the base axis, 0.18 m out. The plate's rows run along the radius so every well stays within
    # the reachable ring; the dish is the 4 x 6 grid of spots on the same spot of the bench.
    return {
        "plate-1": plate96_at((0.090, 0.1559), math.pi / 3, 0.012),
        "dish-1": DestinationConfig(),
    }


class OrchestratorConfig(ServiceConfig):
    """Everything the picking state machine needs that is not asked of another service."""

    path_fields: ClassVar[tuple[str, ...]] = ("journal_path", "runs_dir")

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
    destinations: dict[str, DestinationConfig] = Field(
        default_factory=_default_destinations,
        description="Named destinations (plates and dishes); a run picks one by name.",
    )
    default_destination: str = Field(
        default=DEFAULT_DESTINATION, description="The destination of a run that names none."
    )
    ik_tolerance_m: float = Field(default=2e-4, gt=0, description="IK acceptance distance [m].")
    axis_tolerance_rad: float = Field(
        default=0.05, gt=0, description="Allowed tilt of the syringe from vertical [rad]."
    )
    call_timeout_s: float = Field(default=5.0, gt=0, description="Timeout of quick calls [s].")
    segment_timeout_s: float = Field(default=30.0, gt=0, description="Timeout of vision [s].")
    move_timeout_s: float = Field(default=40.0, gt=0, description="Timeout of one arm motion [s].")
    capture_retries: int = Field(default=3, ge=1, description="Frames tried before giving up.")
    max_frame_pixels: int = Field(
        default=4096 * 4096, ge=1, le=16384 * 16384,
        description="Most pixels a camera frame's header may state before it is decoded (a "
        "20 MP camera needs 5472 x 3648); keep vision's max_pixels as large.",
    )
    retry_wait_s: float = Field(default=0.5, gt=0, description="Wait before retrying a call [s].")
    needed_services: list[str] = Field(
        default_factory=lambda: ["camera", "vision", "ik", "arm"],
        description="Services whose liveliness the run waits for (PAUSED while one is missing).",
    )
    auto_resume: bool = Field(
        default=True, description="Resume an unfinished run from the journal at start-up."
    )

    @model_validator(mode="before")
    @classmethod
    def _legacy_destination(cls, data: Any) -> Any:
        """An old single `destination:` section is one destination named `default`."""
        if isinstance(data, dict) and "destination" in data:
            if "destinations" in data:
                raise ValueError(
                    "both `destination` and `destinations` are set: keep only `destinations` "
                    "(a map of named destinations, each with its kind and layout)"
                )
            data = dict(data)
            data["destinations"] = {"default": data.pop("destination")}
            data.setdefault("default_destination", "default")
        return data

    @model_validator(mode="after")
    def _check(self) -> OrchestratorConfig:
        if self.hover_joints is not None and not self.hover_joints:
            raise ValueError("hover_joints must name at least one joint")
        if not self.destinations:
            raise ValueError("destinations must name at least one destination")
        for name in self.destinations:
            if not _NAME.match(name):
                raise ValueError(
                    f"destination name {name!r}: use letters, digits, '-', '_' and '.' (at most 64)"
                )
        if self.default_destination not in self.destinations:
            raise ValueError(
                f"default_destination {self.default_destination!r} is not one of the "
                f"destinations {sorted(self.destinations)}"
            )
        return self

    def destination(self, name: str | None) -> tuple[str, DestinationConfig]:
        """(name, layout) of the destination `name` (None = the default); KeyError if unknown."""
        key = self.default_destination if name is None else name
        if key not in self.destinations:
            raise KeyError(
                f"unknown destination {key!r}; known: {', '.join(sorted(self.destinations))}"
            )
        return key, self.destinations[key]

    def journal_file(self) -> str:
        """Path of the journal file for this station."""
        return self.journal_path or f"{self.runs_dir}/journal-{self.bus.station}.sqlite"
