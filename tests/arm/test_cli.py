"""`colonypick arm ...` as a user runs it (subprocesses of this checkout's CLI)."""

from __future__ import annotations

import json

import pytest

from services.arm.jointmap import JointMap
from tests.arm.conftest import needs_toolchain
from tests.conftest import run_cli

pytestmark = needs_toolchain


def test_firmware_build_prints_flash_and_ram(built):
    res = run_cli("arm", "firmware", "build", "--json")
    assert res.returncode == 0, res.stderr
    figures = json.loads(res.stdout.strip().splitlines()[-1])
    assert figures["firmware_flash_bytes"] == built.flash_bytes
    assert figures["firmware_ram_bytes"] == built.ram_bytes
    assert "flash" in res.stdout and "RAM" in res.stdout


def test_selftest_sim_passes_and_prints_its_figures_last(built):
    res = run_cli("arm", "selftest", "--sim", "--json", timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    figures = json.loads(res.stdout.strip().splitlines()[-1])
    for key in ("firmware_flash_bytes", "firmware_ram_bytes", "roundtrip_ms_median",
                "pulse_error_us_max", "out_of_limit_rejected", "bad_frames_rejected", "passed"):
        assert key in figures
    assert figures["passed"] is True
    assert figures["out_of_limit_rejected"] is True and figures["bad_frames_rejected"] is True
    assert figures["pulse_error_us_max"] <= 10.0


def test_calibrate_fits_a_flipped_and_shifted_joint_from_stdin(built, tmp_path):
    out = tmp_path / "cal.yaml"
    # base_yaw: at the -30/+30 deg presets (servo 60 / 120) the user measures +35 / -25 deg:
    # the servo turns the other way and its zero is 5 deg off (servo 95 at the joint's zero).
    # The plunger: jog 1 servo degree at the first preset, then accept both as commanded.
    script = "35\n-25\nj+1\n\n\n"
    res = run_cli("arm", "calibrate", "--sim", "--joints", "base_yaw,syringe_plunger",
                  "--out", str(out), input=script, timeout=120)
    assert res.returncode == 0, res.stderr
    jm = JointMap.load(out)
    yaw = jm.joints["base_yaw"]
    assert yaw.sign == -1
    assert yaw.offset_deg == pytest.approx(95.0, abs=0.01)
    plunger = jm.joints["syringe_plunger"]
    assert plunger.sign == 1
    # the jog moved the servo 1 deg past the commanded 2 mm: the fitted offset says so
    assert plunger.offset_deg == pytest.approx(0.5, abs=0.05)
    untouched = JointMap.load()
    assert jm.joints["elbow_pitch"] == untouched.joints["elbow_pitch"]


def test_calibrate_quit_saves_nothing(built, tmp_path):
    out = tmp_path / "cal.yaml"
    res = run_cli("arm", "calibrate", "--sim", "--joints", "base_yaw", "--out", str(out),
                  input="q\n", timeout=60)
    assert res.returncode == 1
    assert not out.exists()
