"""ik/solve, ik/fk and ik/info."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, Field, field_validator

from colonypick.schemas.common import (
    MAX_DISTANCE_M,
    MAX_ITEMS,
    MAX_JOINTS,
    MAX_LINKS,
    MAX_POINTS,
    PART_CONFIG,
    ErrorReply,
    Joints,
    Message,
    Name,
    Point3,
    Pose,
)


class Approach(BaseModel):
    """Orientation constraint on the tool: its axis pointing down within a tolerance."""

    model_config = PART_CONFIG

    axis_down: bool = Field(default=True, description="Require the tool axis to point down (-z).")
    tolerance_rad: float = Field(
        default=0.035, gt=0, le=math.pi, description="Allowed angle between tool axis and -z [rad]."
    )


class SolveRequest(Message):
    """Joint angles that put the tip at each target."""

    targets: list[Point3] = Field(
        min_length=1, max_length=MAX_POINTS, description="Target points, in the `base` frame."
    )
    tip: Name | None = Field(default=None, description="Tip link; None = the model's tip link.")
    tolerance_m: float = Field(
        default=1e-4, gt=0, le=MAX_DISTANCE_M,
        description="A solution is accepted only within this distance [m]."
    )
    approach: Approach | None = Field(default=None, description="Optional orientation constraint.")
    near: Joints | None = Field(
        default=None,
        description="Current joints [rad, m]: among valid answers, return the closest to these.",
    )
    allow_partial: bool = Field(
        default=False,
        description="With several targets: return per-target results instead of failing the whole "
        "request with `unreachable` when some target cannot be reached.",
    )

    @field_validator("targets")
    @classmethod
    def _base_frame(cls, v: list[Point3]) -> list[Point3]:
        for p in v:
            if p.frame != "base":
                raise ValueError(f"targets must be in the 'base' frame, got {p.frame!r}")
        return v


class IKSolution(BaseModel):
    """A checked answer for one target."""

    model_config = PART_CONFIG

    joints: Joints = Field(description="Joint positions [rad, m] by URDF joint name.")
    reached: Point3 = Field(description="FK of `joints`: where the tip actually is.")
    error_m: float = Field(ge=0, description="Distance from reached to target [m].")
    raw_error_m: float = Field(
        ge=0, description="Error of the MDN prediction before refinement [m]."
    )
    mode: int = Field(
        description="Index of the mixture component that won; -1 when the start from `near` "
        "won, -2 when a training-set neighbour or random start did (no mode converged). A "
        "pitch-conditioned model queried at several pitches (no approach constraint) numbers "
        "its components pitch_index * K + component."
    )
    mode_weight: float = Field(description="Mixture weight of that component.")
    approach_error_rad: float | None = Field(
        default=None, description="Angle between tool axis and -z [rad], when asked."
    )


class IKResult(BaseModel):
    """Per-target outcome: a solution or a typed error."""

    model_config = PART_CONFIG

    target: Point3 = Field(description="The target as given.")
    solution: IKSolution | None = Field(default=None, description="Set when reachable.")
    error: ErrorReply | None = Field(default=None, description="Set when not (`unreachable`).")


class SolveReply(Message):
    """Results in the order of the targets."""

    results: list[IKResult] = Field(max_length=MAX_POINTS, description="One result per target.")
    latency_ms: float = Field(ge=0, description="Time spent solving [ms].")


class FKRequest(Message):
    """Link poses at given joints."""

    joints: Joints = Field(
        description="Joint positions [rad, m], each within its URDF limits (else "
        "`out_of_limits`); missing joints = 0."
    )
    links: list[Name] | None = Field(
        default=None, max_length=MAX_LINKS,
        description="Links to report; None = the tip and the camera link."
    )


class FKReply(Message):
    """Poses in the `base` frame."""

    poses: dict[Name, Pose] = Field(
        max_length=MAX_LINKS,
        description="base_T_link for each requested link.",
    )


class JointInfo(BaseModel):
    """One joint of the chain."""

    model_config = PART_CONFIG

    name: Name = Field(description="URDF joint name.")
    kind: Literal["revolute", "prismatic", "continuous"] = Field(description="URDF joint type.")
    lower: float = Field(description="Lower limit [rad or m].")
    upper: float = Field(description="Upper limit [rad or m].")
    velocity: float | None = Field(default=None, description="Velocity limit [rad/s or m/s].")
    masked: bool = Field(default=False, description="Does not move the tip (e.g. the plunger).")


class IKInfo(Message):
    """Robot and model description (also in `ServiceInfo.extra` of `ik/info`)."""

    robot: Name = Field(description="URDF robot name.")
    urdf_sha256: Name = Field(description="Hash of the URDF the model was trained on.")
    base_link: Name = Field(description="Root link (the `base` frame).")
    tip_link: Name = Field(description="Default tip link.")
    joints: list[JointInfo] = Field(
        max_length=MAX_JOINTS, description="Joints of the chain in order."
    )
    links: list[Name] = Field(
        max_length=MAX_LINKS, description="Links whose pose `ik/fk` can report."
    )
    metrics: dict[Name, float] = Field(
        default_factory=dict, max_length=MAX_ITEMS,
        description="Model evaluation figures.",
    )
