"""The guided calibration driven through a text stream, on the real firmware in simavr."""

from __future__ import annotations

import io

import pytest

from colonypick.services.arm.calibrate import calibrate
from colonypick.services.arm.driver import ArmDriver
from colonypick.services.arm.jointmap import JointMap
from tests.arm.conftest import needs_toolchain

pytestmark = needs_toolchain


def test_nan_and_inf_are_not_taken_as_a_jog_or_a_measurement(driver: ArmDriver, joint_map):
    said: list[str] = []
    # at the -30 deg preset: a NaN jog, an infinite measurement, then the real one; then +30
    script = io.StringIO("jnan\ninf\nnan\n-25\n35\n")
    new = calibrate(driver, joint_map, script, said.append, joints=["base_yaw"])
    assert any("not a jog" in s for s in said) and sum("not a number" in s for s in said) == 2
    yaw = new.joints["base_yaw"]
    assert yaw.sign == 1 and yaw.offset_deg == pytest.approx(85.0, abs=0.01)


def test_a_typo_in_a_measurement_leaves_the_joint_unchanged(driver: ArmDriver, joint_map):
    said: list[str] = []
    new = calibrate(driver, joint_map, io.StringIO("1e6\n-25\n"), said.append, joints=["base_yaw"])
    assert new.joints["base_yaw"] == JointMap.load().joints["base_yaw"]
    assert any("calibration unchanged" in s for s in said)
