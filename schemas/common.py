"""Types every endpoint shares: base message, typed error, points, frames, service info."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator

SCHEMA_VERSION = "1.0"
"""Version of the wire contract. A breaking change to any model bumps the major number."""

# ------------------------------------------------------------------------------------ bounds
# Every string and list on the bus has a maximum length, every number with a physical meaning a
# range (docs/architecture.md, Messages). The bounds are generous for a real station and finite
# for everything else: a request past one is `invalid_request` at the bus, before any handler.

MAX_NAME_LEN = 64
"""Names and ids: joints, links, services, stations, plates, destinations, wells, runs, models."""
MAX_LABEL_LEN = 256
"""Labels a person types for the journal: the source plate's name ("E. coli K12, LB, 18-12")."""
MAX_TEXT_LEN = 4096
"""Free text for a person: error messages, reasons, faults, event names."""
MAX_PATH_LEN = 1024
"""File paths, serial URLs, host names."""
MAX_POINTS = 4096
"""Lists of points: the targets of one ik/solve and their results (ik's `max_targets`). A run asks
four at a time; 4096 is parsed and refused in well under 100 ms, 100,000 took a second."""
MAX_JOINTS = 32
"""Joints of one arm: every dict keyed by joint name, per-channel lists."""
MAX_LINKS = 256
"""Links of one URDF."""
MAX_COLONIES = 65_535
"""Colonies of one image: the instance mask is uint16, so no more labels exist."""
MAX_ITEMS = 2_048
"""Any other list or map: wells of a plate (1536 at most), destinations, services, faults,
metrics, the keys of a `details` or `extra` map."""
MAX_DISTANCE_M = 100.0
"""Largest coordinate of a point or pose [m]: far beyond any arm's reach, still finite."""
MAX_PIXEL_COORD = 100_000.0
"""Largest pixel coordinate [px], either sign (a point may lie off the image)."""
MAX_IMAGE_SIDE_PX = 16_384
"""Largest image side a header may state [px] (the vision service accepts less by default)."""
MAX_AREA_PX = float(MAX_IMAGE_SIDE_PX * MAX_IMAGE_SIDE_PX)
"""Largest area in pixels [px^2]: a whole image of the largest side."""
MAX_TIMEOUT_S = 3600.0
"""Longest timeout or duration any request may ask for [s]."""
MAX_MOVE_S = 600.0
"""Longest duration of one motion [s]: what the firmware accepts."""
MAX_VOLUME_UL = 10_000.0
"""Largest syringe volume [uL]: ten times the reference arm's 1 mL syringe."""
MAX_VERSION_LEN = 64
"""Version strings (`schema_version`, the package version)."""

Name = Annotated[str, Field(max_length=MAX_NAME_LEN)]
"""A name or id (see `MAX_NAME_LEN`)."""


def _clip_text(v: Any) -> Any:
    if isinstance(v, str) and len(v) > MAX_TEXT_LEN:
        return v[: MAX_TEXT_LEN - 3] + "..."
    return v


Text = Annotated[str, BeforeValidator(_clip_text), Field(max_length=MAX_TEXT_LEN)]
"""Free text for a person in a reply or sample (see `MAX_TEXT_LEN`): a longer one, such as an
error message quoting a long input, is cut to the limit rather than turning the reply into a
failure. No request field is free text: a request's strings are names, refused past their limit."""
Metres = Annotated[float, Field(ge=-MAX_DISTANCE_M, le=MAX_DISTANCE_M)]
"""A coordinate [m] within `MAX_DISTANCE_M`."""
Pixels = Annotated[float, Field(ge=-MAX_PIXEL_COORD, le=MAX_PIXEL_COORD)]
"""A pixel coordinate [px] within `MAX_PIXEL_COORD`."""
Joints = Annotated[dict[Name, float], Field(max_length=MAX_JOINTS)]
"""Joint values [rad, m] by URDF joint name. Finite; their range is each joint's URDF limits,
checked by the service that knows the URDF (`out_of_limits`)."""
Details = Annotated[dict[Name, Any], Field(max_length=MAX_ITEMS)]
"""A map of structured context (`details`, `extra`)."""
Matrix4 = Annotated[
    list[Annotated[list[Metres], Field(min_length=4, max_length=4)]],
    Field(min_length=4, max_length=4),
]
"""A 4x4 homogeneous transform, row-major [m]."""

PART_CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False)
"""The config of every nested model: unknown fields refused, NaN and infinity refused."""

ErrorCode = Literal[
    "invalid_request",
    "unreachable",
    "out_of_limits",
    "busy",
    "not_ready",
    "device_fault",
    "internal",
]
"""The typed failure of any endpoint (docs/architecture.md, Messages)."""

ERROR_CODES: tuple[str, ...] = get_args(ErrorCode)
"""The error codes as a tuple, in the order `ErrorCode` lists them."""

Frame = Literal["base", "camera"]
"""Named 3D frames: `base` is the arm's URDF root, `camera` the OpenCV optical frame (z out of the
lens, x right, y down)."""


class Message(BaseModel):
    """Base of every message on the bus: strict fields and a schema version."""

    model_config = ConfigDict(
        extra="forbid", frozen=False, populate_by_name=True, allow_inf_nan=False
    )

    schema_version: str = Field(
        default=SCHEMA_VERSION,
        max_length=MAX_VERSION_LEN,
        description="Version of the message contract this was built against.",
    )


class Empty(Message):
    """A request with no parameters (info, home, stop, status)."""


class ErrorReply(Message):
    """The typed failure every queryable answers instead of silence."""

    code: ErrorCode = Field(description="Machine-readable failure class.")
    message: Text = Field(description="What went wrong, for a person.")
    details: Details | None = Field(
        default=None, description="Optional structured context (offending field, limits, indices)."
    )


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be a finite number (no NaN or infinity)")
    return value


class Point3(BaseModel):
    """A point in a named 3D frame, in metres."""

    model_config = PART_CONFIG

    x: Metres = Field(description="x coordinate [m].")
    y: Metres = Field(description="y coordinate [m].")
    z: Metres = Field(description="z coordinate [m].")
    frame: Frame = Field(default="base", description="Frame the coordinates are expressed in.")

    @field_validator("x", "y", "z")
    @classmethod
    def _check_finite(cls, v: float) -> float:
        return _finite(v)

    def as_tuple(self) -> tuple[float, float, float]:
        """The coordinates as (x, y, z) in metres."""
        return (self.x, self.y, self.z)


class PixelPoint(BaseModel):
    """A point in the `image` frame: pixels, origin at the top-left corner, u right, v down."""

    model_config = PART_CONFIG

    u: Pixels = Field(description="Column [px], 0 at the left edge.")
    v: Pixels = Field(description="Row [px], 0 at the top edge.")

    @field_validator("u", "v")
    @classmethod
    def _check_finite(cls, v: float) -> float:
        return _finite(v)


class Pose(BaseModel):
    """A rigid transform of a link in the `base` frame."""

    model_config = PART_CONFIG

    position: tuple[Metres, Metres, Metres] = Field(
        description="Translation (x, y, z) [m] in base."
    )
    quaternion_xyzw: tuple[float, float, float, float] = Field(
        description="Orientation as a unit quaternion (x, y, z, w)."
    )
    matrix: Matrix4 = Field(
        description="The same transform as a 4x4 homogeneous matrix base_T_link, row-major."
    )


class ServiceInfo(Message):
    """What every live service says about itself on `<service>/info`."""

    service: Name = Field(description="Service name (camera, vision, ik, arm, orchestrator).")
    station: Name = Field(description="Station the service belongs to.")
    host: str = Field(max_length=MAX_PATH_LEN, description="Hostname of the machine running it.")
    pid: int = Field(ge=0, description="Process id on that host.")
    version: str = Field(max_length=MAX_VERSION_LEN,
                         description="colonypick version of the process.")
    started_at: float = Field(ge=0, description="Unix time the service started [s].")
    uptime_s: float = Field(description="Seconds since start [s].")
    extra: Details = Field(
        default_factory=dict, description="Service-specific details (model, port, backend, ...)."
    )
