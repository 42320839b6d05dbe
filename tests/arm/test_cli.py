"""`colonypick arm ...` as a user runs it (subprocesses of this checkout's CLI)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from colonypick.services.arm.jointmap import JointMap
from tests.arm.conftest import needs_toolchain
from tests.conftest import ROOT, colonypick_cmd, run_cli

pytestmark = needs_toolchain


def test_firmware_build_prints_flash_and_ram(built):
    res = run_cli("arm", "firmware", "build", "--json")
    assert res.returncode == 0, res.stderr
    figures = json.loads(res.stdout)  # with --json, stdout is the JSON object alone
    assert figures["firmware_flash_bytes"] == built.flash_bytes
    assert figures["firmware_ram_bytes"] == built.ram_bytes
    assert "flash" in res.stderr and "RAM" in res.stderr
    text = run_cli("arm", "firmware", "build")
    assert "flash" in text.stdout and "RAM" in text.stdout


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


def _armsim_children(pid: int) -> list[int]:
    kids: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            kids += [int(k) for k in (task / "children").read_text().split()]
    return [k for k in kids if "armsim" in _cmdline(k)]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_text()
    except OSError:
        return ""


def _gone(pid: int, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if "armsim" not in _cmdline(pid):  # exited (a zombie has an empty cmdline)
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("how", ["serve", "sim"])
def test_a_killed_cli_leaves_no_simulator_behind(built, router, how):
    args = (
        ["serve", "arm", "--sim", "--connect", router.endpoint]
        if how == "serve"
        else ["arm", "firmware", "sim"]
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(colonypick_cmd(*args), cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sims: list[int] = []
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not sims:
            sims = _armsim_children(proc.pid)
            time.sleep(0.1)
        assert sims, "no armsim started"
        proc.kill()  # SIGKILL: no handler of ours runs
        proc.wait(timeout=5)
        assert all(_gone(p) for p in sims)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in sims:  # ours: never leave one running, even when the test fails
            if "armsim" in _cmdline(pid):
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGKILL)


def test_firmware_flash_runs_the_makefiles_upload_on_the_cached_build(built):
    from colonypick.services.arm.cli import flash
    from colonypick.services.arm.simavr import firmware_dir

    ran: list[list[str]] = []

    def dry_run(argv: list[str]) -> int:
        ran.append(argv)
        # `make -n` prints what the real upload would run, without running it
        out = subprocess.run([*argv, "-n"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        ran.append([w for ln in out.stdout.splitlines() if not ln.startswith("make")
                    for w in ln.split()])
        return 0

    assert flash("/dev/ttyACM7", runner=dry_run, which=lambda _name: "/usr/bin/avrdude") == 0
    argv, upload = ran
    assert argv == ["make", "-C", str(firmware_dir()), f"BUILD={built.hex.parent}", "flash",
                    "PORT=/dev/ttyACM7"]
    # the hex `firmware build` made is the one uploaded, and nothing is compiled again
    assert upload[0] == "avrdude" and "avr-gcc" not in upload
    assert upload[upload.index("-P"):upload.index("-P") + 2] == ["-P", "/dev/ttyACM7"]
    assert f"flash:w:{built.hex}:i" in upload


def test_firmware_flash_without_avrdude_says_how_to_install_it(built):
    from colonypick.services.arm.cli import FlashError, flash

    ran: list[list[str]] = []
    with pytest.raises(FlashError, match="apt-get install avrdude"):
        flash("/dev/ttyACM0", runner=lambda argv: ran.append(argv) or 0, which=lambda _n: None)
    assert ran == []


def test_firmware_flash_command_needs_a_port_and_reports_a_missing_avrdude(built, tmp_path):
    res = run_cli("arm", "firmware", "flash")
    assert res.returncode == 64 and "--port" in res.stderr
    # a PATH without avrdude, as on a fresh machine (make and the compiler found by full path)
    env = {**os.environ, "PATH": str(tmp_path)}
    res = subprocess.run([*colonypick_cmd("arm", "firmware", "flash", "--port", "/dev/null")],
                         capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 1, res.stderr
    assert "apt-get install avrdude" in res.stderr
