"""`colonypick arm calibrate`: a guided joint-by-joint calibration of the joint map.

For each joint the arm goes to two preset poses (the other joints at home). At each the user may
jog the servo (``j+2``, ``j-0.5``: servo degrees) and then types the joint angle they measure
(degrees; millimetres for the plunger), or presses Enter to accept the commanded value. From the
two (servo angle, measured angle) pairs the joint's sign and offset are fitted (the scale too with
``fit_scale``) and the map is saved. Everything is read from a text stream, so a script (or a
test) can drive it: ``s`` skips a joint, ``q`` aborts without saving.

A `measure` callback may answer instead of a person (the simulated world does: it knows the
true joint angle): it is asked the measured joint value at each preset, no prompt is read. With
``approach_deg`` each preset is reached twice, once from below and once from above (that many
servo degrees past it first), and the mean of the two measurements is fitted: a servo's backlash
puts the horn half its deadband short on the side it came from, and the mean is the middle.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Protocol, TextIO

from colonypick.services.arm.jointmap import JointCalibration, JointMap

log = logging.getLogger(__name__)

PRESETS_DEG = (-30.0, 30.0)
"""Preset joint angles of a revolute joint [deg], clipped to its limits."""
PRESETS_MM = (2.0, 15.0)
"""Preset positions of a prismatic joint [mm]."""


class CalibrationAborted(Exception):
    """The user typed ``q``."""


class Driver(Protocol):
    """What calibration needs of an arm: `ArmDriver`, or an adapter over the arm service."""

    @property
    def reply_status_index(self) -> int:
        """The index of the newest status report (to wait after)."""
        ...

    def move(self, targets_cdeg: dict[int, int], /) -> object:
        """Move channels to servo centidegrees."""
        ...

    def wait_idle(self, after_index: int, timeout_s: float, /) -> object:
        """Block until the arm has stopped."""
        ...


Measure = Callable[[str, float, float], float]
"""``measure(joint, commanded q [rad or m], servo_deg)`` -> the measured q [rad or m]."""


def _display(cal: JointCalibration, q: float) -> float:
    return math.degrees(q) if cal.type == "revolute" else q * 1000.0


def _from_display(cal: JointCalibration, v: float) -> float:
    return math.radians(v) if cal.type == "revolute" else v / 1000.0


def fit(
    cal: JointCalibration, points: list[tuple[float, float]], fit_scale: bool = False
) -> JointCalibration:
    """A new calibration from (servo_deg, measured q [rad or m]) pairs (at least two).

    The sign follows the slope; the offset is the mean residual; the scale stays unless
    ``fit_scale``.
    """
    if len(points) < 2:
        raise ValueError("need two points")
    (s1, q1), (s2, q2) = points[0], points[-1]
    if abs(q2 - q1) < 1e-9:
        raise ValueError("the two measured angles are the same: cannot tell the direction")
    slope = (s2 - s1) / (q2 - q1)
    sign = 1 if slope > 0 else -1
    scale = abs(slope) if fit_scale else cal.scale
    offset = sum(s - sign * scale * q for s, q in points) / len(points)
    # validated, not model_copy'd: a typo in a measurement must not become a calibration file
    new = JointCalibration.model_validate(
        {**cal.model_dump(), "sign": sign, "offset_deg": offset, "scale": scale}
    )
    lo, hi = new.effective_limits()
    if not lo - 1e-9 <= new.home <= hi + 1e-9:
        raise ValueError(
            f"the fit puts home ({_display(new, new.home):.1f}) outside the joint's range "
            f"[{_display(new, lo):.1f}, {_display(new, hi):.1f}]: check the measurements"
        )
    return new


def _measured(
    driver: Driver,
    cal: JointCalibration,
    name: str,
    q: float,
    cdeg: int,
    measure: Measure,
    approach_deg: float,
    timeout_s: float,
) -> float:
    """The measured value at preset `q` (servo `cdeg`), from below and above with approach."""
    sides = (-1, 1) if approach_deg > 0 else (0,)
    got = []
    for side in sides:
        if side:
            past = min(max(cdeg + side * round(approach_deg * 100), 0), 18000)
            driver.move({cal.channel: past})
            driver.wait_idle(driver.reply_status_index, timeout_s)
            driver.move({cal.channel: cdeg})
            driver.wait_idle(driver.reply_status_index, timeout_s)
        got.append(float(measure(name, q, cdeg / 100.0)))
    return sum(got) / len(got)


def calibrate(
    driver: Driver,
    joint_map: JointMap,
    inp: TextIO | None,
    out: Callable[[str], None],
    joints: list[str] | None = None,
    fit_scale: bool = False,
    timeout_s: float = 20.0,
    measure: Measure | None = None,
    approach_deg: float = 0.0,
) -> JointMap:
    """Run the guided calibration; returns the new map (the caller saves it).

    ``out`` prints one prompt or message. The measurements come from ``inp`` (a person), or
    from ``measure`` when it is given (then ``inp`` is not read, and ``approach_deg`` > 0
    measures each preset from both sides, see the module docstring). Raises
    `CalibrationAborted` on ``q`` or end of input, ValueError when neither is given.
    """
    if measure is None and inp is None:
        raise ValueError("calibrate needs a text stream to read or a measure callback")
    if approach_deg < 0 or not math.isfinite(approach_deg):
        raise ValueError(f"approach_deg must be >= 0, got {approach_deg}")
    jm = joint_map.model_copy(deep=True)
    home = jm.home()
    for name in joints or jm.names:
        cal = jm.joints[name]
        presets = PRESETS_DEG if cal.type == "revolute" else PRESETS_MM
        unit = "deg" if cal.type == "revolute" else "mm"
        lo, hi = cal.effective_limits()
        points: list[tuple[float, float]] = []
        out(f"== {name} (channel {cal.channel}) ==")
        skipped = False
        for p in presets:
            q = min(max(_from_display(cal, p), lo), hi)
            servo = cal.to_servo(q)
            cdeg = round(servo * 100)
            pose = {**home, name: q}
            targets = jm.to_cdeg(pose)
            targets[cal.channel] = cdeg
            driver.move(targets)
            driver.wait_idle(driver.reply_status_index, timeout_s)
            if measure is not None:
                m = _measured(driver, cal, name, q, cdeg, measure, approach_deg, timeout_s)
                out(f"{name}: commanded {_display(cal, q):.1f} {unit}, measured "
                    f"{_display(cal, m):.2f} {unit}")  # fmt: skip
                points.append((cdeg / 100.0, m))
                continue
            assert inp is not None
            while True:
                out(
                    f"{name}: commanded {_display(cal, q):.1f} {unit} "
                    f"(servo {cdeg / 100:.2f} deg). "
                    f"Jog with j+N / j-N (servo deg), then type the measured {unit} "
                    "(Enter = as commanded, s = skip joint, q = quit):"
                )
                line = inp.readline()
                if not line:
                    raise CalibrationAborted("end of input")
                text = line.strip()
                if text == "q":
                    raise CalibrationAborted("aborted by the user")
                if text == "s":
                    skipped = True
                    break
                if text.startswith("j"):
                    try:
                        step = float(text[1:])
                    except ValueError:
                        step = math.nan
                    if not math.isfinite(step):
                        out(f"not a jog: {text!r}")
                        continue
                    cdeg = min(max(cdeg + round(step * 100), 0), 18000)
                    try:
                        driver.move({cal.channel: cdeg})
                        driver.wait_idle(driver.reply_status_index, timeout_s)
                    except Exception as exc:
                        out(f"jog refused: {exc}")
                    continue
                try:
                    measured = _from_display(cal, float(text)) if text else q
                except ValueError:
                    measured = math.nan
                if not math.isfinite(measured):
                    out(f"not a number: {text!r}")
                    continue
                points.append((cdeg / 100.0, measured))
                break
            if skipped:
                break
        if skipped:
            out(f"{name}: skipped, calibration unchanged")
            continue
        try:
            new = fit(cal, points, fit_scale=fit_scale)
        except ValueError as exc:
            out(f"{name}: {exc}; calibration unchanged")
            continue
        jm.joints[name] = new
        out(
            f"{name}: sign {new.sign:+d}, offset {new.offset_deg:.2f} deg, "
            f"scale {new.scale:.4f} deg/{'rad' if cal.type == 'revolute' else 'm'}"
        )
        try:
            driver.move(jm.to_cdeg(home))
            driver.wait_idle(driver.reply_status_index, timeout_s)
        except Exception as exc:
            out(f"could not return {name} home with the new calibration: {exc}")
    return JointMap.model_validate(jm.model_dump())
