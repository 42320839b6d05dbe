"""The `colonypick arm` command group: firmware build/sim/flash, calibrate, selftest."""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from colonypick.services.common.exitcodes import ExitCode
from colonypick.services.common.output import print_json


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``arm firmware build|sim|flash``, ``arm calibrate`` and ``arm selftest``."""
    arm = subparsers.add_parser("arm", help="the arm: firmware, calibration, self-test")
    sub = arm.add_subparsers(dest="arm_command", required=True)

    fw = sub.add_parser("firmware", help="build the Uno firmware, run it in simavr, flash it")
    fws = fw.add_subparsers(dest="firmware_command", required=True)
    p = fws.add_parser("build", help="compile the firmware (and the simavr harness)")
    p.add_argument("--no-sim", action="store_true", help="skip the simavr harness")
    p.add_argument("--json", action="store_true", help="print the figures as JSON last")
    p.set_defaults(func=cmd_build)
    p = fws.add_parser("sim", help="run the compiled firmware in simavr on a pseudo-terminal")
    p.add_argument("--link", default=None, help="also point this symlink at the pty")
    p.add_argument("--pulses", action="store_true", help="print measured pulse widths")
    p.set_defaults(func=cmd_sim)
    p = fws.add_parser(
        "flash",
        help="build the firmware and upload it to the Uno with avrdude",
        description="Build the firmware (into the same cache `firmware build` uses) and upload it "
        "with avrdude over the Uno's bootloader (115200 baud). Stop `colonypick serve arm` first: "
        "it holds the port.",
    )
    p.add_argument("--port", required=True, help="the Uno's serial port, e.g. /dev/ttyACM0")
    p.set_defaults(func=cmd_flash)

    p = sub.add_parser("calibrate", help="guided joint-by-joint calibration (reads stdin)")
    _port_flags(p)
    p.add_argument("--out", default=None, help="calibration file to write (default: --calibration)")
    p.add_argument("--calibration", default=None, help="joint map to start from")
    p.add_argument("--joints", default=None, help="comma-separated joints (default: all)")
    p.add_argument("--fit-scale", action="store_true", help="fit the scale too (not only sign)")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("selftest", help="check link, limits and pulses end to end")
    _port_flags(p)
    p.add_argument("--calibration", default=None, help="joint map (default: the reference arm's)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON last")
    p.set_defaults(func=cmd_selftest)


def _port_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--port", default=None, help="serial URL (default: the arm config's port)")
    g.add_argument("--sim", action="store_true", help="run the firmware in simavr")


def cmd_build(args: argparse.Namespace) -> int:
    """Build the firmware; print flash and RAM use."""
    from colonypick.services.arm.simavr import FLASH_BYTES, RAM_BYTES, FirmwareError, build

    try:
        res = build(with_sim=not args.no_sim)
    except FirmwareError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.ERROR
    print(f"firmware: {res.hex}")
    print(res.summary())
    if res.sim is not None:
        print(f"simavr harness: {res.sim}")
    if args.json:
        print_json(
            {
                "firmware_flash_bytes": res.flash_bytes,
                "firmware_ram_bytes": res.ram_bytes,
                "flash_fraction": round(res.flash_bytes / FLASH_BYTES, 4),
                "ram_fraction": round(res.ram_bytes / RAM_BYTES, 4),
            }
        )
    return ExitCode.OK


class FlashError(RuntimeError):
    """The firmware cannot be flashed from here (avrdude missing, the build failed)."""


def flash(
    port: str,
    runner: Callable[[list[str]], int] = subprocess.call,
    which: Callable[[str], str | None] = shutil.which,
) -> int:
    """Build the firmware and upload it to the Uno on `port`; return avrdude's exit status.

    The firmware's own Makefile does the upload (`make flash`), pointed at the build folder that
    `simavr.build` chose: an installed package keeps the sources in site-packages, where neither
    `make -C firmware` nor a build folder beside them works. `runner` runs the argv (tests pass
    their own so nothing is flashed), `which` finds avrdude.

    Raises:
        FlashError: avrdude is not installed, or the firmware does not build.
    """
    from colonypick.services.arm.simavr import FirmwareError, build, firmware_dir

    if which("avrdude") is None:
        raise FlashError("avrdude is not installed: sudo apt-get install avrdude")
    try:
        res = build(with_sim=False)
    except FirmwareError as exc:
        raise FlashError(str(exc)) from exc
    argv = ["make", "-C", str(firmware_dir()), f"BUILD={res.hex.parent}", "flash", f"PORT={port}"]
    return runner(argv)


def cmd_flash(args: argparse.Namespace) -> int:
    """Build the firmware and flash it to the Uno on ``--port``."""
    try:
        code = flash(args.port)
    except FlashError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.ERROR
    if code != 0:
        print(
            f"error: avrdude could not flash {args.port} (make exited {code}); is the Uno on "
            "that port, and no `colonypick serve arm` holding it?",
            file=sys.stderr,
        )
        return ExitCode.ERROR
    print(f"firmware flashed to {args.port}")
    return ExitCode.OK


def cmd_sim(args: argparse.Namespace) -> int:
    """Run the harness in the foreground (it prints ``pty PATH``); Ctrl-C stops it."""
    from colonypick.services.arm.simavr import FirmwareError, build, die_with_parent

    try:
        res = build(with_sim=True)
    except FirmwareError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return ExitCode.ERROR
    assert res.sim is not None
    cmd = [str(res.sim)]
    if args.pulses:
        cmd.append("--pulses")
    if args.link:
        cmd += ["--link", args.link]
    cmd.append(str(res.elf))
    try:
        # the harness goes when this process goes, even on SIGTERM or SIGKILL
        return subprocess.call(cmd, preexec_fn=die_with_parent)
    except KeyboardInterrupt:
        return ExitCode.OK


def _port(args: argparse.Namespace) -> str:
    from colonypick.services.arm.service import load

    return args.port or load(args).port


def cmd_calibrate(args: argparse.Namespace) -> int:
    """Guided calibration; prompts on stderr, answers from stdin, the map saved to ``--out``."""
    from colonypick.services.arm.calibrate import CalibrationAborted, calibrate
    from colonypick.services.arm.driver import ArmDriver, LinkError
    from colonypick.services.arm.jointmap import DEFAULT_CALIBRATION, JointMap
    from colonypick.services.arm.simavr import SimArm

    jm = JointMap.load(args.calibration)
    out_path = Path(args.out or args.calibration or "arm_calibration.yaml")
    if out_path.resolve() == DEFAULT_CALIBRATION.resolve() and not args.out:
        out_path = Path("arm_calibration.yaml")
    sim = SimArm().start() if args.sim else None
    try:
        drv = ArmDriver(sim.port if sim else _port(args), limits=jm.firmware_limits())
        drv.connect()
        try:
            new = calibrate(
                drv,
                jm,
                sys.stdin,
                lambda s: print(s, file=sys.stderr, flush=True),
                joints=args.joints.split(",") if args.joints else None,
                fit_scale=args.fit_scale,
            )
        finally:
            drv.close()
    except CalibrationAborted as exc:
        print(f"calibration aborted: {exc}; nothing saved", file=sys.stderr)
        return ExitCode.ERROR
    except LinkError as exc:
        print(f"error: {exc}{_busy_hint(exc)}", file=sys.stderr)
        return ExitCode.NO_REPLY
    finally:
        if sim is not None:
            sim.stop()
    new.save(out_path)
    print(f"calibration saved to {out_path}")
    full = out_path.resolve()
    print(
        f"use it: `calibration: {full}` in the arm section of the station config "
        f"(or COLONYPICK_ARM__CALIBRATION={full}), then restart `colonypick serve arm`",
        file=sys.stderr,
    )
    return ExitCode.OK


def _busy_hint(exc: Exception) -> str:
    """A hint when the port is held by another process (the arm service, most likely)."""
    text = str(exc).lower()
    if "lock" in text or "busy" in text:
        return " (is `colonypick serve arm` running? it holds the port; stop it first)"
    return ""


def cmd_selftest(args: argparse.Namespace) -> int:
    """Run the self-test; exit 0 when it passed."""
    from colonypick.services.arm import selftest
    from colonypick.services.arm.jointmap import JointMap

    jm = JointMap.load(args.calibration)
    port = None if args.sim else _port(args)
    if port is not None:
        print(
            f"selftest on {port}: every joint goes to 20, 50 and 85 % of its range together, at "
            "full speed, then home; keep the workspace clear",
            file=sys.stderr,
            flush=True,
        )
    res = selftest.run(port=port, sim=args.sim, joint_map=jm)
    for k, v in res.items():
        if k != "errors":
            print(f"{k}: {v}", file=sys.stderr if args.json else sys.stdout)
    for e in res["errors"]:
        print(f"error: {e}{_busy_hint(Exception(e))}", file=sys.stderr)
    if args.json:
        print_json(res)
    return ExitCode.OK if res["passed"] else ExitCode.ERROR
