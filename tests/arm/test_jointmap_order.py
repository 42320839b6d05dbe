"""A calibration whose limits are out of order is refused, whichever of the two ranges it is.

tests/arm/test_jointmap.py covers a servo range that maps to no joint value; a servo range
written backwards (min above max) passes that check (its two ends are sorted), so only the
order check refuses it.
"""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from colonypick.services.arm.jointmap import JointCalibration

BASE = {"channel": 0, "offset_deg": 90.0, "scale": 180 / math.pi, "lower": -1.0, "upper": 1.0}


@pytest.mark.parametrize("bad", [
    {"servo_min_deg": 170.0, "servo_max_deg": 20.0},  # the servo range backwards, URDF in order
    {"lower": 1.0, "upper": -1.0},  # the URDF limits backwards, servo range in order
])
def test_limits_out_of_order_are_refused(bad: dict) -> None:
    with pytest.raises(ValidationError, match="limits out of order"):
        JointCalibration(**{**BASE, **bad})


def test_the_same_limits_in_order_are_accepted() -> None:
    cal = JointCalibration(**{**BASE, "servo_min_deg": 60.0, "servo_max_deg": 170.0})
    assert cal.effective_limits() == pytest.approx((math.radians(60 - 90), 1.0))
