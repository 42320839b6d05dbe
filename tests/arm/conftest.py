"""Fixtures of the arm tests: the real firmware built once, run in simavr per test."""

from __future__ import annotations

import contextlib
import os
import pty
import select
import shutil
import threading
import tty
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from colonypick.services.arm.driver import ArmDriver
from colonypick.services.arm.jointmap import JointMap
from colonypick.services.arm.simavr import BuildResult, SimArm, build

needs_toolchain = pytest.mark.skipif(
    shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists(),
    reason="needs gcc-avr, avr-libc and libsimavr-dev",
)


@pytest.fixture(scope="session")
def built() -> BuildResult:
    """The firmware and the simavr harness, compiled once (make caches in firmware/build/)."""
    if shutil.which("avr-gcc") is None:
        pytest.skip("gcc-avr is not installed")
    return build(with_sim=True)


@pytest.fixture
def sim(built: BuildResult) -> Iterator[SimArm]:
    """The firmware running in simavr, with measured pulses."""
    s = SimArm(built.elf, built.sim, pulses=True).start()
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture
def joint_map() -> JointMap:
    """The reference arm's joint map."""
    return JointMap.load()


@pytest.fixture
def driver(sim: SimArm, joint_map: JointMap) -> Iterator[ArmDriver]:
    """A synchronised driver on the sim, with the reference arm's limits."""
    d = ArmDriver(sim.port, limits=joint_map.firmware_limits())
    d.connect()
    try:
        yield d
    finally:
        d.close()


class LossyLink:
    """A pty between the driver and the sim that can drop lines in either direction.

    ``drop_reply`` / ``drop_request`` are predicates on one line; a line for which one returns
    True is swallowed once (a burst of noise on the cable).
    """

    def __init__(self, target: str) -> None:
        self.master, slave = pty.openpty()
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        self._slave = slave
        self.target = os.open(target, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(self.target)
        self.drop_reply: Callable[[bytes], bool] = lambda _line: False
        self.drop_request: Callable[[bytes], bool] = lambda _line: False
        self.dropped: list[bytes] = []
        self._run = True
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        bufs = {self.master: b"", self.target: b""}
        while self._run:
            r, _, _ = select.select([self.master, self.target], [], [], 0.05)
            for fd in r:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    return
                bufs[fd] += data
                while b"\n" in bufs[fd]:
                    line, bufs[fd] = bufs[fd].split(b"\n", 1)
                    line += b"\n"
                    if fd == self.master:  # host -> firmware
                        if self.drop_request(line):
                            self.dropped.append(line)
                            self.drop_request = lambda _line: False
                            continue
                        os.write(self.target, line)
                    else:
                        if self.drop_reply(line):
                            self.dropped.append(line)
                            self.drop_reply = lambda _line: False
                            continue
                        os.write(self.master, line)

    def close(self) -> None:
        self._run = False
        self._thread.join(timeout=1)
        for fd in (self.master, self._slave, self.target):
            with contextlib.suppress(OSError):
                os.close(fd)


@pytest.fixture
def lossy(sim: SimArm) -> Iterator[LossyLink]:
    """A lossy link in front of the sim."""
    link = LossyLink(sim.port)
    try:
        yield link
    finally:
        link.close()
