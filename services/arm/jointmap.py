"""The joint map: URDF joint values (rad, m) <-> servo degrees, per joint, from a calibration file.

For each joint ``servo_deg = offset_deg + sign * scale * q`` where ``q`` is the URDF value [rad or
m] and ``scale`` is servo degrees per radian (180/pi for a servo horn on the joint) or per metre
(the plunger: 180 deg of RC scale over the actuator's stroke). ``sign`` flips an axis that turns
the other way; ``offset_deg`` moves the zero (the paper's arm needed 45-225 -> 0-180). A joint is
usable between its URDF limits ``lower``/``upper`` and inside the servo range
``servo_min_deg``/``servo_max_deg``; anything else is refused before it reaches the port.

The file is YAML (written by ``colonypick arm calibrate``)::

    robot: colonypick_reference_arm
    joints:
      base_yaw: {channel: 0, type: revolute, offset_deg: 90.0, sign: 1, scale: 57.29578,
                 lower: -1.5708, upper: 1.5708, servo_min_deg: 0.0, servo_max_deg: 180.0}
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from colonypick.services.common.geometry import JointLimitError, check_joint_limits

DEFAULT_CALIBRATION = Path(__file__).resolve().parent / "calibration" / "reference_arm.yaml"
"""The joint map of the reference arm shipped with the package."""

JointType = Literal["revolute", "prismatic"]


class JointMapError(ValueError):
    """A joint value the map cannot turn into a servo angle; ``code`` is the typed error code."""

    def __init__(self, code: str, message: str, details: dict[str, object] | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.details = details or {}


class JointCalibration(BaseModel):
    """One joint's mapping to its servo channel."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    channel: int = Field(ge=0, le=15, description="Servo channel on the Uno.")
    type: JointType = Field(default="revolute", description="URDF joint type.")
    offset_deg: float = Field(description="Servo angle at q = 0 [deg].")
    sign: Literal[-1, 1] = Field(default=1, description="+1 if servo and joint turn the same way.")
    scale: float = Field(gt=0, description="Servo degrees per radian (revolute) or per metre.")
    lower: float = Field(description="URDF lower limit [rad or m].")
    upper: float = Field(description="URDF upper limit [rad or m].")
    servo_min_deg: float = Field(default=0.0, ge=0, le=180, description="Servo range low [deg].")
    servo_max_deg: float = Field(default=180.0, ge=0, le=180, description="Servo range high [deg].")
    home: float = Field(default=0.0, description="Home position [rad or m].")

    @model_validator(mode="after")
    def _ordered(self) -> JointCalibration:
        if self.lower > self.upper or self.servo_min_deg > self.servo_max_deg:
            raise ValueError("limits out of order")
        lo, hi = self.effective_limits()
        if lo > hi:
            raise ValueError(
                f"the servo range {self.servo_min_deg:g}..{self.servo_max_deg:g} deg maps to no "
                f"joint value inside [{self.lower:g}, {self.upper:g}]: offset or scale is wrong"
            )
        return self

    def to_servo(self, q: float) -> float:
        """Servo angle [deg] of joint value ``q`` [rad or m] (no limit check)."""
        return self.offset_deg + self.sign * self.scale * q

    def from_servo(self, deg: float) -> float:
        """Joint value [rad or m] of servo angle ``deg``."""
        return (deg - self.offset_deg) / (self.sign * self.scale)

    def effective_limits(self) -> tuple[float, float]:
        """(lower, upper) [rad or m]: the URDF limits narrowed by the servo range."""
        a, b = self.from_servo(self.servo_min_deg), self.from_servo(self.servo_max_deg)
        lo, hi = min(a, b), max(a, b)
        return max(self.lower, lo), min(self.upper, hi)

    def servo_limits_deg(self) -> tuple[float, float]:
        """(min, max) servo angle [deg] of `effective_limits`: what the firmware is told."""
        lo, hi = self.effective_limits()
        a, b = self.to_servo(lo), self.to_servo(hi)
        return min(a, b), max(a, b)


class JointMap(BaseModel):
    """Every joint of one arm, by URDF joint name."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    robot: str = Field(default="colonypick_reference_arm", description="URDF robot name.")
    joints: dict[str, JointCalibration] = Field(description="Calibration per URDF joint name.")
    tolerance: float = Field(
        default=1e-4, ge=0, description="Slack on the limits for rounding [rad or m]."
    )

    @field_validator("joints")
    @classmethod
    def _unique_channels(cls, v: dict[str, JointCalibration]) -> dict[str, JointCalibration]:
        channels = [j.channel for j in v.values()]
        if len(set(channels)) != len(channels):
            raise ValueError("two joints share a servo channel")
        return v

    # ---- files ----
    @classmethod
    def load(cls, path: str | Path | None = None) -> JointMap:
        """Read a calibration file (default: the reference arm's)."""
        p = Path(path) if path is not None else DEFAULT_CALIBRATION
        data = yaml.safe_load(p.read_text())
        return cls.model_validate(data)

    def save(self, path: str | Path) -> None:
        """Write the calibration file (YAML)."""
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(yaml.safe_dump(self.model_dump(mode="json"), sort_keys=False))

    @classmethod
    def from_urdf(cls, urdf: str | Path, names: list[str] | None = None) -> JointMap:
        """A default map from a URDF: zero at the servo centre, limits from the URDF.

        Revolute joints: offset 90 deg, scale 180/pi. Prismatic joints (the plunger): offset 0,
        180 deg over 50 mm of actuator stroke (an L16-50). ``names``: the joints in channel order
        (default: every movable joint in file order).
        """
        root = ET.parse(str(urdf)).getroot()
        found: dict[str, tuple[str, float, float]] = {}
        for j in root.findall("joint"):
            jtype = j.get("type", "fixed")
            if jtype not in ("revolute", "prismatic"):
                continue
            lim = j.find("limit")
            lo = float(lim.get("lower", "0")) if lim is not None else -math.pi
            hi = float(lim.get("upper", "0")) if lim is not None else math.pi
            found[j.get("name", "")] = (jtype, lo, hi)
        order = names or list(found)
        joints: dict[str, JointCalibration] = {}
        for ch, name in enumerate(order):
            jtype, lo, hi = found[name]
            if jtype == "revolute":
                cal = JointCalibration(
                    channel=ch, type="revolute", offset_deg=90.0, scale=180.0 / math.pi,
                    lower=lo, upper=hi,
                )
            else:
                cal = JointCalibration(
                    channel=ch, type="prismatic", offset_deg=0.0, scale=180.0 / 0.05,
                    lower=lo, upper=hi, home=lo,
                )
            joints[name] = cal
        return cls(robot=root.get("name", "robot"), joints=joints)

    # ---- conversions ----
    @property
    def names(self) -> list[str]:
        """Joint names in channel order."""
        return sorted(self.joints, key=lambda n: self.joints[n].channel)

    def by_channel(self, channel: int) -> str:
        """The joint name on ``channel``."""
        for name, j in self.joints.items():
            if j.channel == channel:
                return name
        raise KeyError(channel)

    def check(self, joints: dict[str, float]) -> dict[str, float]:
        """Servo degrees for ``joints`` after checking every value; raises `JointMapError`.

        Codes: ``invalid_request`` (unknown joint, NaN), ``out_of_limits`` (outside the URDF
        limits or the servo range). Nothing is partially accepted.
        """
        limits = {name: self.joints[name].effective_limits() for name in self.names}
        try:
            check_joint_limits(joints, limits, self.tolerance)
        except JointLimitError as exc:
            raise JointMapError(exc.code, exc.message, exc.details) from None
        out: dict[str, float] = {}
        for name, q in joints.items():
            cal = self.joints[name]
            out[name] = min(max(cal.to_servo(q), cal.servo_min_deg), cal.servo_max_deg)
        return out

    def to_cdeg(self, joints: dict[str, float]) -> dict[int, int]:
        """Firmware targets (channel -> centidegrees) of checked ``joints``."""
        servo = self.check(joints)
        limits = self.firmware_limits()
        out: dict[int, int] = {}
        for name, deg in servo.items():
            ch = self.joints[name].channel
            lo, hi = limits[ch]
            out[ch] = min(max(round(deg * 100), lo), hi)  # a value on the limit stays inside
        return out

    def from_cdeg(self, cdeg: tuple[int, ...] | list[int]) -> dict[str, float]:
        """URDF joint values of a firmware position report (indexed by channel)."""
        out: dict[str, float] = {}
        for name, cal in self.joints.items():
            if cal.channel < len(cdeg):
                out[name] = cal.from_servo(cdeg[cal.channel] / 100.0)
        return out

    def firmware_limits(self) -> dict[int, tuple[int, int]]:
        """Soft limits for the firmware (channel -> (lo, hi) cdeg), rounded inwards."""
        out: dict[int, tuple[int, int]] = {}
        for cal in self.joints.values():
            lo, hi = cal.servo_limits_deg()
            out[cal.channel] = (math.ceil(lo * 100 - 1e-6), math.floor(hi * 100 + 1e-6))
        return out

    def home(self) -> dict[str, float]:
        """The home pose [rad, m]."""
        return {n: j.home for n, j in self.joints.items()}
