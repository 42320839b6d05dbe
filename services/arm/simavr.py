"""Build the Uno firmware and the simavr harness (``make`` in ``firmware/``), and run the sim.

`build()` compiles both (into ``firmware/build/`` in a checkout, else a per-user cache per source
digest: see `build_dir`) and reports flash and RAM use;
`SimArm` starts ``armsim`` on the compiled ELF and gives the pseudo-terminal it serves, the same
firmware as on the Uno behind a serial port, with measured pulse widths.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from colonypick.services.arm.jointmap import JointMap
    from colonypick.sim.rig import RigErrors

log = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Ask Linux to SIGTERM armsim when its parent dies (no orphaned sims after a SIGKILL).

    A ``preexec_fn`` for `subprocess.Popen`; does nothing off Linux.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except OSError:
        pass

FLASH_BYTES = 32256
"""Uno flash for a sketch (32 KiB less the 512 B Optiboot bootloader)."""
RAM_BYTES = 2048
"""ATmega328P SRAM."""

LEDGER_ENV = "COLONYPICK_SIM_LEDGER"
"""Bench and test only (bench/soak.py sets it, never a config): the file of a ledger of what the
simulated arm did. `SimArm` appends one JSON line to it at each start of the firmware
(``{"boot": pid, "wall": s}``) and at each change of a channel's measured pulse width
(``{"pid", "ch", "us", "t": simulated s, "wall": s}``), flushed, so it outlives a SIGKILL."""


def firmware_dir() -> Path:
    """The firmware sources, or ``COLONYPICK_FIRMWARE_DIR`` when set.

    They are the package ``colonypick.firmware``: the checkout's ``firmware/`` in an editable
    install, package data in a wheel.
    """
    env = os.environ.get("COLONYPICK_FIRMWARE_DIR")
    if env:
        return Path(env)
    import colonypick.firmware

    return Path(colonypick.firmware.__file__).resolve().parent


def sources_digest(sources: Path) -> str:
    """SHA-256 (first 12 hex digits) of the Makefile and every C source and header."""
    h = hashlib.sha256()
    for path in sorted([sources / "Makefile", *sources.rglob("*.c"), *sources.rglob("*.h")]):
        if path.is_file() and "build" not in path.relative_to(sources).parts:
            h.update(path.relative_to(sources).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:12]


def build_dir(sources: Path) -> Path:
    """Where make writes the firmware.

    ``build/`` beside the sources of a checkout (a ``pyproject.toml`` above them, writable), else
    a per-user cache named by the sources' digest: an installed package's folder is no place for
    build outputs, and make compares only times, so two installs of different versions sharing one
    cache folder could each run the other's firmware.
    """
    if (sources.parent / "pyproject.toml").is_file() and os.access(sources, os.W_OK):
        return sources / "build"
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "colonypick" / f"firmware-{sources_digest(sources)}"


class FirmwareError(RuntimeError):
    """The firmware or the harness could not be built or started."""


@dataclass(frozen=True)
class BuildResult:
    """What `build` produced: paths and the firmware's memory use [bytes]."""

    elf: Path
    hex: Path
    sim: Path | None
    flash_bytes: int
    ram_bytes: int
    test_elf: Path | None = None
    """The simulator-only build with test commands (``Z``: hang the main loop); never flash it."""

    def summary(self) -> str:
        """Flash and RAM use as a person reads it."""
        return (
            f"flash {self.flash_bytes} B ({100 * self.flash_bytes / FLASH_BYTES:.1f}% of "
            f"{FLASH_BYTES}), RAM {self.ram_bytes} B ({100 * self.ram_bytes / RAM_BYTES:.1f}% of "
            f"{RAM_BYTES})"
        )


_build_lock = threading.Lock()


def memory_use(elf: Path) -> tuple[int, int]:
    """(flash, RAM) bytes of an AVR ELF: flash = .text + .data, RAM = .data + .bss + .noinit."""
    out = subprocess.run(
        ["avr-size", "-A", str(elf)], check=True, capture_output=True, text=True
    ).stdout
    sizes: dict[str, int] = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sizes[parts[0]] = int(parts[1])
    flash = sizes.get(".text", 0) + sizes.get(".data", 0)
    ram = sizes.get(".data", 0) + sizes.get(".bss", 0) + sizes.get(".noinit", 0)
    return flash, ram


def build(with_sim: bool = True, directory: Path | None = None) -> BuildResult:
    """Run ``make`` (and ``make sim``) in the firmware folder; raise `FirmwareError` on failure.

    Make's own timestamps keep this cheap when nothing changed.
    """
    d = directory or firmware_dir()
    if shutil.which("avr-gcc") is None:
        raise FirmwareError("avr-gcc not found: apt-get install gcc-avr avr-libc")
    targets = ["all"] + (["sim"] if with_sim else [])
    out = build_dir(d)
    with _build_lock:
        proc = subprocess.run(
            ["make", "-C", str(d), f"BUILD={out}", *targets], capture_output=True, text=True
        )
    if proc.returncode != 0:
        raise FirmwareError(f"make failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    elf = out / "colonypick_arm.elf"
    flash, ram = memory_use(elf)
    return BuildResult(
        elf=elf,
        hex=out / "colonypick_arm.hex",
        sim=(out / "armsim") if with_sim else None,
        flash_bytes=flash,
        ram_bytes=ram,
        test_elf=(out / "colonypick_arm_test.elf") if with_sim else None,
    )


def pulse_ranges(sources: Path | None = None) -> dict[int, tuple[float, float]]:
    """Each channel's (min, max) pulse width [us] from the firmware's ``src/channels.h``.

    The linear map of 0..180 deg onto these widths is the firmware's (`pos_to_ticks`); the sim's
    servo plant reads the pulses back through it. Raises `FirmwareError` when the table is missing.
    """
    path = (sources or firmware_dir()) / "src" / "channels.h"
    try:
        text = path.read_text()
    except OSError as exc:
        raise FirmwareError(f"cannot read the channel table {path}: {exc}") from exc

    def row(name: str) -> list[float]:
        m = re.search(rf"#define\s+{name}\s+\{{([^}}]*)\}}", text)
        if m is None:
            raise FirmwareError(f"channels.h has no {name}")
        return [float(v) for v in m.group(1).split(",")]

    lo, hi = row("CH_PULSE_MIN_US"), row("CH_PULSE_MAX_US")
    if len(lo) != len(hi):
        raise FirmwareError("channels.h: CH_PULSE_MIN_US and CH_PULSE_MAX_US differ in length")
    return {ch: (a, b) for ch, (a, b) in enumerate(zip(lo, hi, strict=True))}


HOLD_S = 0.025
"""A pulse width held longer than this [simulated s] (one 20 ms frame and a bit) is a position."""
GLITCH_US = 0.2
"""A one-frame width that comes back to within this [us] of the one before is jitter."""


class RigServos:
    """The simulated servos of an imperfect rig, between the firmware's pulses and the joints.

    Every pulse width armsim measures is fed in order (`feed`); a servo channel (a joint of
    ``rig.SERVO_JOINTS``) goes through `colonypick.sim.rig.pulse_to_deg` with the channel's own
    pulse range and a `ServoPlant` (deadband, gain, zero); any other channel (the syringe's linear
    actuator) is exact. `true_joints` turns the horns' true angles into joint values with the
    NOMINAL joint map (the shipped one): how a servo is bolted to its joint does not change when a
    lab calibrates. Thread-safe.
    """

    def __init__(
        self,
        rig: RigErrors,
        joint_map: JointMap | None = None,
        ranges: dict[int, tuple[float, float]] | None = None,
    ) -> None:
        from colonypick.services.arm.jointmap import JointMap
        from colonypick.sim.rig import SERVO_JOINTS, ServoPlant

        self.rig = rig
        self.map = joint_map or JointMap.load()
        self.ranges = ranges or pulse_ranges()
        self.plant = ServoPlant(rig)
        self._servo = set(SERVO_JOINTS)
        self._exact: dict[str, float] = {}  # channels without a plant: servo deg as commanded
        # channel -> (us, since simulated t, since wall time) of a width not yet fed
        self._pending: dict[int, tuple[float, float, float]] = {}
        self._committed: dict[int, float] = {}  # channel -> the last width fed to the plant [us]
        self._lock = threading.Lock()
        self.fed = 0
        """Pulse widths fed since the last reset."""

    def feed(self, channel: int, us: float, t: float | None = None) -> None:
        """The firmware's pulse on `channel` is now `us` wide [us] since simulated time `t` [s].

        Fed every change, in order. A width that lasted a single servo frame and then went back
        to within `GLITCH_US` of the one before is dropped: the jitter of the simulated Uno's
        interrupt latency (a UART interrupt delays an edge by up to about a microsecond, 0.1 deg,
        for one 20 ms frame), which a real horn's inertia does not follow. Without `t` a width
        goes straight to the plant.
        """
        try:
            name = self.map.by_channel(channel)
        except KeyError:
            return  # a channel no joint uses
        with self._lock:
            self.fed += 1
            if t is None:
                self._pending.pop(channel, None)
                self._commit(channel, name, us)
                return
            held = self._pending.get(channel)
            if held is not None:
                p_us, p_t, _ = held
                before = self._committed.get(channel)
                glitch = (
                    t - p_t < HOLD_S
                    and before is not None
                    and abs(us - before) <= GLITCH_US < abs(p_us - before)
                )
                if not glitch:
                    self._commit(channel, name, p_us)
            self._pending[channel] = (us, t, time.monotonic())
            self._tick(t)

    def tick(self, t: float) -> None:
        """Simulated time is `t` [s]: a width held for more than a frame reaches the plant."""
        with self._lock:
            self._tick(t)

    def _tick(self, t: float | None = None, wall: float | None = None) -> None:
        """Feed the widths held since simulated `t` - HOLD_S, or since `wall` - HOLD_S."""
        for ch, (us, since, since_wall) in list(self._pending.items()):
            if (t is not None and t - since >= HOLD_S) or (
                wall is not None and wall - since_wall >= HOLD_S
            ):
                del self._pending[ch]
                self._commit(ch, self.map.by_channel(ch), us)

    def settle(self, timeout_s: float = 1.0) -> None:
        """Wait until every width seen has been held a frame and a bit of SIMULATED time.

        For a look at the truth right after a motion ended (a syringe stroke): the last width
        of the motion is then a position, not a glitch that could still come back. The harness's
        clock lines (every 100 ms of simulated time) commit them, so this costs up to about
        that; only if simulated time stalls for `timeout_s` of wall time are the widths taken
        as they are. Wall time never commits a width otherwise: on a loaded host simavr runs up
        to 200 ms behind it, and a one-frame glitch whose return was not read yet would reach
        the plant for good.
        """
        time.sleep(HOLD_S + 0.005)  # the motion's last width is out on the pin and read
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if not self._pending:
                    return
            time.sleep(0.01)
        with self._lock:
            self._tick(wall=time.monotonic())

    def _commit(self, channel: int, name: str, us: float) -> None:
        from colonypick.sim.rig import pulse_to_deg

        self._committed[channel] = us
        lo, hi = self.ranges.get(channel, (500.0, 2500.0))
        deg = pulse_to_deg(us, lo, hi)
        if name in self._servo:
            self.plant.command(name, deg)
        else:
            self._exact[name] = deg

    def servo_deg(self, name: str) -> float | None:
        """Where joint `name`'s servo really is [deg] (None before its first pulse)."""
        with self._lock:
            if name in self._servo:
                return self.plant.servo_deg(name)
            return self._exact.get(name)

    def true_joints(self) -> dict[str, float]:
        """The true joint values [rad, m] of every joint that has had a pulse."""
        out: dict[str, float] = {}
        for name, cal in self.map.joints.items():
            deg = self.servo_deg(name)
            if deg is not None:
                out[name] = cal.from_servo(deg)
        return out

    def reset(self) -> None:
        """The firmware rebooted: every horn starts afresh at its next pulse."""
        with self._lock:
            self.plant.reset()
            self._exact.clear()
            self._pending.clear()
            self._committed.clear()
            self.fed = 0


class SimArm:
    """The compiled firmware running in simavr behind a pseudo-terminal (``armsim``).

    Use as a context manager. ``port`` is the pty path (or ``link`` when given: a symlink that
    survives restarts, so a driver can reconnect to a restarted sim). With ``pulses=True`` the
    harness's measured pulse widths are kept in `pulses` (channel -> (width_us, sim_time_s)),
    and the simulated time of the newest host line in `last_rx_s`.

    On Linux the harness gets SIGTERM when the thread that started it ends (PR_SET_PDEATHSIG),
    so a killed service leaves no sim behind: start it from a thread that lives as long as it.

    With ``auto_reset=True`` the firmware is reset whenever a host opens the port, as a real Uno
    is (the DTR pulse of its USB chip). `unplug` and `plug` pull the cable and put it back.

    With ``servos`` (an imperfect rig's `RigServos`; it implies ``pulses=True``) every measured
    pulse width is fed to it in order, and `true_joints` says where the joints really are; a
    start of the harness resets it (a new boot), as does `reboot_servos`.
    """

    def __init__(
        self,
        elf: Path | None = None,
        sim: Path | None = None,
        link: Path | None = None,
        pulses: bool = False,
        start_timeout_s: float = 10.0,
        auto_reset: bool = False,
        servos: RigServos | None = None,
    ) -> None:
        if elf is None or sim is None:
            res = build(with_sim=True)
            elf = elf or res.elf
            sim = sim or res.sim
        assert sim is not None
        self.elf = Path(elf)
        self.sim = Path(sim)
        self.link = link
        self.ledger_path = os.environ.get(LEDGER_ENV) or None
        self._ledger: Any = None
        self.servos = servos
        self.report_pulses = pulses or self.ledger_path is not None or servos is not None
        self.auto_reset = auto_reset
        self.plugged = False
        """The cable is in: the pty exists (False after `unplug`, until `plug`)."""
        self._cable = threading.Condition()
        self.start_timeout_s = start_timeout_s
        self.proc: subprocess.Popen[str] | None = None
        self.pty: str | None = None
        self.pulses: dict[int, tuple[float, float]] = {}
        self.pulse_log: list[tuple[int, float, float]] = []
        self.keep_log = False
        self.last_rx_s: float | None = None
        """Simulated time [s] at which the end of the newest host line reached the UART."""
        self.rx_count = 0
        self.sim_time_s = 0.0
        """The simulated clock [s], every 100 ms of it (needs ``pulses=True``)."""
        self._lock = threading.Lock()
        self._reader: threading.Thread | None = None

    @property
    def port(self) -> str:
        """The serial port path to open (the symlink when one was asked for)."""
        if self.link is not None:
            return str(self.link)
        if self.pty is None:
            raise FirmwareError("sim not started")
        return self.pty

    def start(self) -> SimArm:
        """Start the harness and wait for its pty line."""
        cmd = [str(self.sim)]
        if self.report_pulses:
            cmd.append("--pulses")
        if self.link is not None:
            cmd += ["--link", str(self.link)]
        if self.auto_reset:
            cmd.append("--auto-reset")
        cmd.append(str(self.elf))
        if self.servos is not None:
            self.servos.reset()  # a new boot of the firmware
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            preexec_fn=die_with_parent,
        )
        assert self.proc.stdout is not None
        deadline = time.monotonic() + self.start_timeout_s
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                raise FirmwareError(f"armsim exited with {self.proc.wait()}")
            if line.startswith("pty "):
                self.pty = line.split()[1]
                self.plugged = True
                break
        else:
            self.stop()
            raise FirmwareError("armsim printed no pty")
        if self.ledger_path is not None:
            self._ledger = open(self.ledger_path, "a", encoding="utf-8")  # noqa: SIM115
            self._ledger_write({"boot": self.proc.pid, "wall": time.time()})
        self._reader = threading.Thread(target=self._read, name="armsim-stdout", daemon=True)
        self._reader.start()
        log.info("simulated arm on %s (pid %d)", self.port, self.proc.pid)
        return self

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            parts = line.split()
            if len(parts) == 4 and parts[0] == "pulse":
                ch, us, t = int(parts[1]), float(parts[2]), float(parts[3])
                with self._lock:
                    self.pulses[ch] = (us, t)
                    if self.servos is not None:
                        self.servos.feed(ch, us, t)
                    if self.keep_log:
                        self.pulse_log.append((ch, us, t))
                    if self._ledger is not None:
                        row = {"pid": self.proc.pid, "ch": ch, "us": us, "t": t}
                        self._ledger_write({**row, "wall": time.time()})
            elif len(parts) == 2 and parts[0] == "rx":
                with self._lock:
                    self.last_rx_s = float(parts[1])
                    self.rx_count += 1
            elif len(parts) == 2 and parts[0] == "t":
                with self._lock:
                    self.sim_time_s = float(parts[1])
                    if self.servos is not None:
                        self.servos.tick(self.sim_time_s)
            elif len(parts) == 2 and parts[0] == "pty":
                with self._cable:
                    self.pty = parts[1]
                    self.plugged = True
                    self._cable.notify_all()
            elif parts == ["unplugged"]:
                with self._cable:
                    self.plugged = False
                    self._cable.notify_all()

    def _cable_signal(self, sig: int, plugged: bool, timeout_s: float) -> None:
        if not self.alive():
            raise FirmwareError("sim not running")
        assert self.proc is not None
        with self._cable:
            self.proc.send_signal(sig)
            if not self._cable.wait_for(lambda: self.plugged == plugged, timeout_s):
                raise FirmwareError(f"armsim did not {'plug' if plugged else 'unplug'} the cable")

    def unplug(self, timeout_s: float = 5.0) -> None:
        """Pull the cable: the pty closes (the host's port fails) and the link goes away.

        The firmware runs on without a host: its host-silence watchdog stops a motion.
        """
        self._cable_signal(signal.SIGUSR1, False, timeout_s)

    def plug(self, timeout_s: float = 5.0) -> str:
        """Put the cable back: a new pty (the link points at it); returns the port to open.

        With ``auto_reset`` the firmware reboots when the host opens it, as an Uno does.
        """
        self._cable_signal(signal.SIGUSR2, True, timeout_s)
        return self.port

    def _ledger_write(self, row: dict[str, Any]) -> None:
        """Append one row to the stroke ledger, flushed (it must outlive a SIGKILL)."""
        self._ledger.write(json.dumps(row) + "\n")
        self._ledger.flush()

    def start_log(self) -> None:
        """Start keeping every change of a pulse width in `pulse_log` (cleared first)."""
        with self._lock:
            self.pulse_log.clear()
            self.keep_log = True

    def stop_log(self) -> list[tuple[int, float, float]]:
        """Stop logging; returns the (channel, width_us, sim_time_s) changes kept since start."""
        with self._lock:
            self.keep_log = False
            return list(self.pulse_log)

    def last_rx(self) -> tuple[int, float | None]:
        """(host lines seen, simulated time [s] of the newest) (needs ``pulses=True``)."""
        with self._lock:
            return self.rx_count, self.last_rx_s

    def pulse_us(self, channel: int) -> float | None:
        """The last measured pulse width of ``channel`` [us], None before the first pulse."""
        with self._lock:
            p = self.pulses.get(channel)
        return None if p is None else p[0]

    def true_joints(self) -> dict[str, float]:
        """Where the joints really are [rad, m], from the pulses ({} without ``servos``)."""
        return self.servos.true_joints() if self.servos is not None else {}

    def reboot_servos(self) -> None:
        """The firmware rebooted inside the harness (a reset): the servos start afresh.

        Pulses arrive only on change, so each channel's last measured width is fed again: the
        horn starts where the rebooted firmware tells it to be.
        """
        if self.servos is None:
            return
        with self._lock:
            self.servos.reset()
            for ch, (us, _t) in sorted(self.pulses.items()):
                self.servos.feed(ch, us)  # at once: the horn starts where it is told

    def alive(self) -> bool:
        """The harness process is running."""
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """Kill the harness at once (a pulled cable, as the host sees it)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5)
        if self.link is not None and self.link.is_symlink():
            self.link.unlink()

    def stop(self) -> None:
        """Stop the harness cleanly (SIGTERM, then kill)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self._reader is not None:
            self._reader.join(timeout=2)
        with self._lock:
            if self._ledger is not None:
                self._ledger.close()
                self._ledger = None

    def __enter__(self) -> SimArm:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
