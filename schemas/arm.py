"""arm/move, arm/syringe, arm/home, arm/stop, arm/state and arm/info.

Joint values are URDF units (radians, metres for the plunger). The arm service converts them to
servo degrees through the joint map and checks them against the limits before anything reaches
the port.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, Field, StrictFloat, field_validator

from colonypick.schemas.common import (
    MAX_ITEMS,
    MAX_JOINTS,
    MAX_MOVE_S,
    MAX_PATH_LEN,
    MAX_TIMEOUT_S,
    MAX_VOLUME_UL,
    PART_CONFIG,
    Joints,
    Message,
    Name,
    Text,
)


def _finite_joints(v: dict[str, float]) -> dict[str, float]:
    for name, q in v.items():
        if not math.isfinite(q):
            raise ValueError(f"joint {name!r} is not a finite number")
    return v


class MoveRequest(Message):
    """Move some or all joints to targets."""

    joints: dict[Name, StrictFloat] = Field(
        min_length=1, max_length=MAX_JOINTS,
        description="Target joint positions [rad, m] by URDF joint name.",
    )
    duration_s: float | None = Field(
        default=None,
        gt=0,
        le=MAX_MOVE_S,
        description="Move time [s]; None = as fast as the firmware's speed limits allow.",
    )
    wait: bool = Field(
        default=True, description="Reply only when the motion has finished (or faulted)."
    )
    timeout_s: float = Field(
        default=30.0, gt=0, le=MAX_TIMEOUT_S, description="Give up waiting after this [s]."
    )

    _v = field_validator("joints")(_finite_joints)


class MoveReply(Message):
    """What was sent, after the joint map, and where the arm ended."""

    accepted: bool = Field(description="The firmware acknowledged the command.")
    commanded: Joints = Field(description="Targets as sent [rad, m].")
    servo_deg: Joints = Field(description="The same targets in servo degrees.")
    reached: Joints | None = Field(
        default=None, description="Joints as reported after the motion [rad, m] (with wait)."
    )
    elapsed_s: float = Field(description="Time from command to reply [s].")


class SyringeRequest(Message):
    """Aspirate or dispense a volume."""

    action: Literal["aspirate", "dispense"] = Field(description="Draw liquid in or push it out.")
    volume_ul: float = Field(gt=0, le=MAX_VOLUME_UL, description="Volume [uL].")
    wait: bool = Field(default=True, description="Reply when the plunger has stopped.")
    timeout_s: float = Field(
        default=30.0, gt=0, le=MAX_TIMEOUT_S, description="Give up waiting after this [s]."
    )

    @field_validator("volume_ul")
    @classmethod
    def _finite(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("volume must be finite")
        return v


class SyringeReply(Message):
    """Plunger position and the volume held after the action."""

    plunger_m: float = Field(
        allow_inf_nan=True,
        description="Plunger joint position [m]; NaN when not known (a stroke whose reply was "
        "lost, recovered from `arm/state` by the orchestrator).",
    )
    held_ul: float = Field(ge=0, description="Volume in the syringe now [uL].")
    elapsed_s: float = Field(description="Time from command to reply [s].")


class HomeRequest(Message):
    """Go to the home pose."""

    wait: bool = Field(default=True, description="Reply when the motion has finished.")
    timeout_s: float = Field(
        default=30.0, gt=0, le=MAX_TIMEOUT_S, description="Give up waiting after this [s]."
    )


class StopRequest(Message):
    """Hold where you are, at once."""


class JointsReply(Message):
    """Joints after home or stop."""

    joints: Joints = Field(description="Joints as reported [rad, m].")


class ArmState(Message):
    """Published on arm/state at >= 10 Hz from the firmware's status reports."""

    stamp: float = Field(description="Unix time of the report [s].")
    connected: bool = Field(description="The serial link is up and synchronised.")
    joints: Joints = Field(description="Joints as reached [rad, m].")
    targets: Joints = Field(description="Current motion targets [rad, m].")
    moving: bool = Field(description="Any channel still moving.")
    fault: Text | None = Field(default=None, description="Active fault, e.g. `device_fault: ...`.")
    pulse_us: list[int] = Field(
        default_factory=list, max_length=MAX_JOINTS, description="Pulse width per channel [us]."
    )
    held_ul: float = Field(default=0.0, ge=0, description="Volume in the syringe [uL].")
    stopped: bool = Field(
        default=False, description="Held where it was by arm/stop; the next move or home "
        "releases it.",
    )
    latched_faults: list[Name] = Field(
        default_factory=list,
        max_length=MAX_ITEMS,
        description="Faults the firmware latched since they were last cleared: watchdog_reset, "
        "uart_overrun, brownout (the arm still works; a lab should know its Uno rebooted).",
    )
    booted_s: float | None = Field(
        default=None,
        ge=0.0,
        description="Unix time at which the arm service found the firmware's current run [s]: at "
        "every (re)connection (opening an Uno's port reboots it) and every reset banner. A newer "
        "value means the firmware rebooted since: its boot drove every servo home, the plunger "
        "to 0, so held_ul no longer tells what happened to what the syringe held.",
    )


class ChannelLimit(BaseModel):
    """The limits of one joint as the arm service enforces them."""

    model_config = PART_CONFIG

    joint: Name = Field(description="URDF joint name.")
    channel: int = Field(ge=0, lt=MAX_JOINTS, description="Servo channel on the Uno.")
    lower: float = Field(description="Lower limit [rad or m].")
    upper: float = Field(description="Upper limit [rad or m].")


class ArmInfo(Message):
    """Arm details (in `ServiceInfo.extra` of `arm/info`)."""

    port: str = Field(max_length=MAX_PATH_LEN, description="Serial URL in use.")
    connected: bool = Field(description="Link up.")
    firmware: Text | None = Field(default=None, description="Firmware banner/version.")
    limits: list[ChannelLimit] = Field(
        max_length=MAX_JOINTS, description="Per-joint limits enforced by the service."
    )
