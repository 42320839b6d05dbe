"""The joint map: radians and metres <-> servo degrees, limits, the calibration file."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from colonypick.services.arm.jointmap import JointCalibration, JointMap, JointMapError

URDF = Path(__file__).resolve().parents[2] / "robots" / "reference_arm.urdf"
NAMES = ["base_yaw", "shoulder_pitch", "elbow_pitch", "wrist_pitch", "syringe_plunger"]


def test_the_default_map_matches_the_urdf_joints_channels_and_limits():
    jm = JointMap.load()
    assert jm.names == NAMES  # servo channels 0-4 in the order of docs/architecture.md, Firmware
    root = ET.parse(URDF).getroot()
    for j in root.findall("joint"):
        name = j.get("name")
        if name in NAMES:
            lim = j.find("limit")
            assert lim is not None
            assert jm.joints[name].lower == pytest.approx(float(lim.attrib["lower"]))
            assert jm.joints[name].upper == pytest.approx(float(lim.attrib["upper"]))
            assert jm.joints[name].type == j.get("type")
    assert JointMap.from_urdf(URDF, NAMES) == jm


def test_zero_is_the_servo_centre_and_the_plunger_zero_is_retracted():
    jm = JointMap.load()
    servo = jm.check({n: 0.0 for n in NAMES})
    assert servo == {"base_yaw": 90, "shoulder_pitch": 90, "elbow_pitch": 90,
                     "wrist_pitch": 90, "syringe_plunger": 0}
    assert jm.check({"base_yaw": math.radians(30)})["base_yaw"] == pytest.approx(120.0)
    # 20 mm of plunger on an actuator with 50 mm over 180 deg
    assert jm.check({"syringe_plunger": 0.02})["syringe_plunger"] == pytest.approx(72.0)


def test_sign_and_offset_as_the_papers_arm_needed():
    # the paper's joint read 45..225 deg where the servo takes 0..180: offset -45 deg
    cal = JointCalibration(channel=0, offset_deg=-45.0, scale=180 / math.pi,
                           lower=math.radians(45), upper=math.radians(225))
    assert cal.to_servo(math.radians(45)) == pytest.approx(0.0)
    assert cal.to_servo(math.radians(225)) == pytest.approx(180.0)
    flipped = cal.model_copy(update={"sign": -1, "offset_deg": 225.0})
    assert flipped.to_servo(math.radians(45)) == pytest.approx(180.0)
    for q in (0.9, 2.0, 3.5):
        assert flipped.from_servo(flipped.to_servo(q)) == pytest.approx(q)


def test_a_servo_range_narrower_than_the_urdf_narrows_the_limits():
    cal = JointCalibration(channel=0, offset_deg=90.0, scale=180 / math.pi, lower=-1.5708,
                           upper=1.5708, servo_min_deg=30.0, servo_max_deg=150.0)
    lo, hi = cal.effective_limits()
    assert (math.degrees(lo), math.degrees(hi)) == pytest.approx((-60.0, 60.0))
    jm = JointMap(joints={"j": cal})
    with pytest.raises(JointMapError) as e:
        jm.check({"j": math.radians(61)})
    assert e.value.code == "out_of_limits"
    assert jm.firmware_limits() == {0: (3000, 15000)}


@pytest.mark.parametrize(
    ("joints", "code"),
    [
        ({"base_yaw": 0.1, "gripper": 0.0}, "invalid_request"),
        ({"base_yaw": float("nan")}, "invalid_request"),
        ({"base_yaw": float("inf")}, "invalid_request"),
        ({"elbow_pitch": 1.40}, "out_of_limits"),
        ({"base_yaw": 0.1, "syringe_plunger": 0.021}, "out_of_limits"),
        ({"syringe_plunger": -0.001}, "out_of_limits"),
    ],
)
def test_bad_joints_are_refused_with_a_typed_code(joints, code):
    with pytest.raises(JointMapError) as e:
        JointMap.load().check(joints)
    assert e.value.code == code


def test_targets_on_the_limits_stay_inside_the_firmware_limits():
    jm = JointMap.load()
    limits = jm.firmware_limits()
    for name, cal in jm.joints.items():
        for q in (cal.lower, cal.upper):
            (ch, cdeg), = jm.to_cdeg({name: q}).items()
            assert limits[ch][0] <= cdeg <= limits[ch][1]


def test_from_cdeg_inverts_to_cdeg_within_a_hundredth_of_a_degree():
    jm = JointMap.load()
    pose = {"base_yaw": 0.3, "shoulder_pitch": -0.7, "elbow_pitch": 1.1, "wrist_pitch": -1.2,
            "syringe_plunger": 0.0123}
    cd = jm.to_cdeg(pose)
    back = jm.from_cdeg([cd[c] for c in range(5)])
    for n, q in pose.items():
        tol = math.radians(0.01) if n != "syringe_plunger" else 0.05 / 18000
        assert back[n] == pytest.approx(q, abs=tol)


def test_save_and_load_round_trip(tmp_path):
    jm = JointMap.load()
    jm.joints["wrist_pitch"] = jm.joints["wrist_pitch"].model_copy(
        update={"sign": -1, "offset_deg": 93.5})
    p = tmp_path / "cal.yaml"
    jm.save(p)
    again = JointMap.load(p)
    assert again == jm
    assert again.check({"wrist_pitch": math.radians(10)})["wrist_pitch"] == pytest.approx(83.5)


def test_two_joints_on_one_channel_are_refused():
    cal = JointCalibration(channel=1, offset_deg=90, scale=57.3, lower=-1, upper=1)
    with pytest.raises(ValueError):
        JointMap(joints={"a": cal, "b": cal})


def test_a_calibration_file_with_nan_or_an_impossible_offset_is_refused(tmp_path):
    jm = JointMap.load()
    data = jm.model_dump(mode="json")
    data["joints"]["base_yaw"]["offset_deg"] = float("nan")
    with pytest.raises(ValueError):
        JointMap.model_validate(data)
    # an offset that puts the whole servo range outside the joint's limits: nothing could move
    data["joints"]["base_yaw"]["offset_deg"] = 500000.0
    with pytest.raises(ValueError, match="maps to no joint value"):
        JointMap.model_validate(data)


def test_a_huge_value_is_refused_with_a_readable_message():
    with pytest.raises(JointMapError) as e:
        JointMap.load().check({"base_yaw": 1e308})
    assert e.value.code == "out_of_limits" and len(str(e.value)) < 120


@pytest.mark.parametrize("name", NAMES)
def test_both_sides_of_every_joint_limit_are_refused_just_past_and_accepted_on(name):
    jm = JointMap.load()
    lo, hi = jm.joints[name].effective_limits()
    tol = jm.tolerance
    limits = jm.firmware_limits()
    ch = jm.joints[name].channel
    for q in (lo - 2 * tol, lo - 0.01, lo - 1.0, hi + 2 * tol, hi + 0.01, hi + 1.0):
        with pytest.raises(JointMapError) as e:
            jm.check({name: q})
        assert e.value.code == "out_of_limits", q
        assert e.value.details["joint"] == name
        with pytest.raises(JointMapError):
            jm.to_cdeg({name: q})  # refused, never clamped onto the limit
        # one joint past its limit refuses a request whose other joints are fine
        with pytest.raises(JointMapError):
            jm.check({**{n: jm.joints[n].home for n in NAMES}, name: q})
    for q in (lo, hi, lo - tol / 2, hi + tol / 2, (lo + hi) / 2):
        (cdeg,) = jm.to_cdeg({name: q}).values()
        assert limits[ch][0] <= cdeg <= limits[ch][1], q
    # the limits map to the two ends of the firmware's range, lower to lower
    assert jm.to_cdeg({name: lo})[ch] == limits[ch][0]
    assert jm.to_cdeg({name: hi})[ch] == limits[ch][1]


@pytest.mark.parametrize("sign", [1, -1])
def test_a_narrowed_servo_range_holds_on_both_sides_for_either_sign(sign):
    cal = JointCalibration(channel=0, offset_deg=90.0, sign=sign, scale=180 / math.pi,
                           lower=-1.5708, upper=1.5708, servo_min_deg=20.0, servo_max_deg=170.0)
    jm = JointMap(joints={"j": cal})
    lo, hi = cal.effective_limits()
    assert sorted(math.degrees(v) * sign for v in (lo, hi)) == pytest.approx([-70.0, 80.0])
    for q in (lo - 3 * jm.tolerance, hi + 3 * jm.tolerance):
        with pytest.raises(JointMapError) as e:
            jm.check({"j": q})
        assert e.value.code == "out_of_limits"
    servo = sorted(jm.check({"j": q})["j"] for q in (lo, hi))
    assert servo == pytest.approx([20.0, 170.0])
    assert jm.firmware_limits() == {0: (2000, 17000)}


def test_the_syringe_stroke_both_ways():
    jm = JointMap.load()
    # empty (plunger at its lower limit) and full (its upper limit) are both allowed ...
    assert jm.to_cdeg({"syringe_plunger": 0.0}) == {4: 0}
    assert jm.to_cdeg({"syringe_plunger": 0.02}) == {4: 7200}
    # ... and 0.3 mm past either end is refused (a stroke past empty or past full)
    for q in (-0.0003, 0.0203):
        with pytest.raises(JointMapError) as e:
            jm.check({"syringe_plunger": q})
        assert e.value.code == "out_of_limits"
