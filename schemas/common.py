"""Types every endpoint shares: base message, typed error, points, frames, service info."""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

SCHEMA_VERSION = "1.0"
"""Version of the wire contract. A breaking change to any model bumps the major number."""

ErrorCode = Literal[
    "invalid_request",
    "unreachable",
    "out_of_limits",
    "busy",
    "not_ready",
    "device_fault",
    "internal",
]
"""The typed failure of any endpoint (docs/architecture.md, Errors)."""

ERROR_CODES: tuple[str, ...] = (
    "invalid_request",
    "unreachable",
    "out_of_limits",
    "busy",
    "not_ready",
    "device_fault",
    "internal",
)

Frame = Literal["base", "camera"]
"""Named 3D frames: `base` is the arm's URDF root, `camera` the OpenCV optical frame (z out of the
lens, x right, y down)."""


class Message(BaseModel):
    """Base of every message on the bus: strict fields and a schema version."""

    model_config = ConfigDict(extra="forbid", frozen=False, populate_by_name=True)

    schema_version: str = Field(
        default=SCHEMA_VERSION,
        description="Version of the message contract this was built against.",
    )


class Empty(Message):
    """A request with no parameters (info, home, stop, status)."""


class ErrorReply(Message):
    """The typed failure every queryable answers instead of silence."""

    code: ErrorCode = Field(description="Machine-readable failure class.")
    message: str = Field(description="What went wrong, for a person.")
    details: dict[str, Any] | None = Field(
        default=None, description="Optional structured context (offending field, limits, indices)."
    )


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError("must be a finite number (no NaN or infinity)")
    return value


class Point3(BaseModel):
    """A point in a named 3D frame, in metres."""

    model_config = ConfigDict(extra="forbid")

    x: float = Field(description="x coordinate [m].")
    y: float = Field(description="y coordinate [m].")
    z: float = Field(description="z coordinate [m].")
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

    model_config = ConfigDict(extra="forbid")

    u: float = Field(description="Column [px], 0 at the left edge.")
    v: float = Field(description="Row [px], 0 at the top edge.")

    @field_validator("u", "v")
    @classmethod
    def _check_finite(cls, v: float) -> float:
        return _finite(v)


class Pose(BaseModel):
    """A rigid transform of a link in the `base` frame."""

    model_config = ConfigDict(extra="forbid")

    position: tuple[float, float, float] = Field(description="Translation (x, y, z) [m] in base.")
    quaternion_xyzw: tuple[float, float, float, float] = Field(
        description="Orientation as a unit quaternion (x, y, z, w)."
    )
    matrix: list[list[float]] = Field(
        description="The same transform as a 4x4 homogeneous matrix base_T_link, row-major."
    )


class ServiceInfo(Message):
    """What every live service says about itself on `<service>/info`."""

    service: str = Field(description="Service name (camera, vision, ik, arm, orchestrator).")
    station: str = Field(description="Station the service belongs to.")
    host: str = Field(description="Hostname of the machine running it.")
    pid: int = Field(description="Process id on that host.")
    version: str = Field(description="colonypick version of the process.")
    started_at: float = Field(description="Unix time the service started [s].")
    uptime_s: float = Field(description="Seconds since start [s].")
    extra: dict[str, Any] = Field(
        default_factory=dict, description="Service-specific details (model, port, backend, ...)."
    )
