"""Configuration of the arm service (section ``arm`` of the station YAML)."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import Field, model_validator

from colonypick.services.common.config import ServiceConfig

log = logging.getLogger(__name__)

Backend = Literal["serial", "sim"]
Approach = Literal["none", "below"]

DEFAULT_PORT = "/dev/ttyACM0"


class ArmConfig(ServiceConfig):
    """The serial link, the joint map, the syringe and the state stream of the arm service."""

    path_fields: ClassVar[tuple[str, ...]] = (
        "calibration", "sim_link", "firmware_dir", "rig_file", "truth_path",
    )

    backend: Backend = Field(
        default="serial",
        description="`serial` (the arm on `port`) or `sim` (the compiled firmware in simavr, on "
        "the pty it opens; `port` is not used).",
    )
    port: str = Field(
        default=DEFAULT_PORT,
        description="Serial URL (pyserial serial_for_url): a device, a simavr pty, loop://.",
    )
    baudrate: int = Field(default=115200, gt=0, description="Serial speed [baud].")
    calibration: Path | None = Field(
        default=None, description="Joint map YAML (default: the reference arm's, in the package)."
    )
    sim_link: Path | None = Field(
        default=None,
        description="With backend `sim`: also point this symlink at the sim's pty (other tools).",
    )
    firmware_dir: Path | None = Field(
        default=None,
        description="The firmware/ folder to build with backend `sim` (default: the package's).",
    )
    rig_file: Path | None = Field(
        default=None,
        description="With backend `sim` only: the imperfect rig's errors (a RigErrors YAML, "
        "colonypick/sim/rig.py) the simulated servos carry; none = the exact servos of before.",
    )
    truth_path: Path | None = Field(
        default=None,
        description="With `rig_file`: append what the simulated arm really did at each syringe "
        "stroke here (JSON lines of TruthRow).",
    )
    approach_from: Approach = Field(
        default="none",
        description="`below` (sim only, an experiment): a move on which a servo would arrive "
        "turning down (its angle falling) goes first to `backlash_margin_deg` below its target, "
        "then up to it, so every servo arrives from the same side of its gear play "
        "(anti-backlash); `none`: straight. The first leg is an overshoot in joint space, not "
        "over the target: on a pick's descent it would drag the needle sideways through the agar "
        "(7 mm off, 2.5 mm above it, then across), so real hardware refuses it until the "
        "orchestrator keeps it to moves in the air.",
    )
    backlash_margin_deg: float = Field(
        default=2.0, gt=0.0, le=10.0,
        description="How far below the target [servo deg] an `approach_from: below` move turns.",
    )
    state_hz: float = Field(default=20.0, ge=10.0, le=50.0, description="arm/state rate [Hz].")
    stream_hz: int = Field(
        default=25,
        ge=10,
        le=50,
        description="Status reports the firmware pushes [Hz]; arm/state is made from them.",
    )
    reply_timeout_s: float = Field(default=0.2, gt=0, description="Wait per frame try [s].")
    retries: int = Field(default=3, ge=0, description="Retransmissions of an unanswered frame.")
    silence_timeout_ms: int = Field(
        default=1000, ge=100, le=60000,
        description="The firmware stops a motion when no frame came from the host for this long "
        "[ms]; the driver keeps the link alive at a quarter of it.",
    )
    connect_timeout_s: float = Field(default=5.0, gt=0, description="Sync by ping for [s].")
    reconnect_interval_s: float = Field(default=0.5, gt=0, description="Retry a lost port [s].")
    stale_status_s: float = Field(
        default=1.0, gt=0, description="No status report for this long: check the link [s]."
    )
    speed_scale: float = Field(
        default=1.0,
        gt=0,
        le=1.0,
        description="Fraction of the firmware's rated servo speed and acceleration to use.",
    )
    syringe_joint: str = Field(default="syringe_plunger", description="Joint of the plunger.")
    syringe_bore_m: float = Field(
        default=0.007979,
        gt=0,
        description="Inner diameter of the syringe barrel [m] (1 ml over 20 mm of plunger).",
    )

    @model_validator(mode="before")
    @classmethod
    def _port_sim_is_backend_sim(cls, data: Any) -> Any:
        """Read the old spelling `port: sim` as `backend: sim`, saying so once."""
        if isinstance(data, dict) and data.get("port") == "sim":
            log.warning("arm config: `port: sim` is deprecated; write `backend: sim`")
            data = {k: v for k, v in data.items() if k != "port"}
            data["backend"] = "sim"
        return data

    @model_validator(mode="after")
    def _rig_is_sim_only(self) -> ArmConfig:
        """A rig and its truth describe the simulated world: refuse them on real hardware."""
        if self.backend != "sim":
            named = [f for f in ("rig_file", "truth_path") if getattr(self, f) is not None]
            if named:
                raise ValueError(
                    f"{' and '.join(named)} describe the simulated arm: they need `backend: sim`, "
                    f"not `backend: {self.backend}`"
                )
        if self.backend != "sim" and self.approach_from != "none":
            raise ValueError(
                "approach_from is for the simulated arm only: its first leg overshoots in joint "
                "space and would drag the needle through the agar on a descent"
            )
        if self.truth_path is not None and self.rig_file is None:
            raise ValueError("truth_path needs rig_file (the rig whose truth it records)")
        return self

    def ul_per_m(self) -> float:
        """Microlitres per metre of plunger travel (the barrel's cross-section)."""
        return math.pi * (self.syringe_bore_m / 2.0) ** 2 * 1e9
