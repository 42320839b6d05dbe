"""The driver against the real firmware in simavr: retransmission, resets, a pulled cable."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest

from colonypick.services.arm import protocol
from colonypick.services.arm.driver import ArmDriver, FirmwareReset, LinkDown
from colonypick.services.arm.simavr import SimArm
from tests.arm.conftest import LossyLink, needs_toolchain

pytestmark = needs_toolchain


def _points_to(fd: Path, path: str | None) -> bool:
    try:
        target = os.readlink(fd)
    except OSError:
        return False
    return path is not None and (target == path or target.startswith(path + " "))  # (deleted)


def test_a_lost_reply_is_retransmitted_and_the_move_executed_once(lossy: LossyLink):
    d = ArmDriver(lossy.port, reply_timeout_s=0.2)
    d.connect()
    try:
        lossy.drop_reply = lambda line: b" A M " in line  # the ack of the next move is lost
        planned = d.move({0: 4500}, duration_ms=2000)
        assert d.retransmissions == 1 and len(lossy.dropped) == 1
        # the re-ack is the stored reply of the first execution, not a second plan
        assert planned == 2000
        assert lossy.dropped[0] == protocol.encode(d._seq, "A", "M", "2000")
        st = d.wait_idle(d.reply_status_index, 5.0)
        assert st.current_cdeg[0] == 4500
    finally:
        d.close()


def test_a_lost_command_is_retransmitted(lossy: LossyLink):
    d = ArmDriver(lossy.port, reply_timeout_s=0.2)
    d.connect()
    try:
        lossy.drop_request = lambda line: b" M " in line
        d.move({1: 12000})
        assert d.retransmissions == 1
        assert d.status().target_cdeg[1] == 12000
    finally:
        d.close()


def test_a_garbled_command_is_sent_again_at_once(lossy: LossyLink):
    d = ArmDriver(lossy.port, reply_timeout_s=2.0)  # a timeout would make this test slow
    d.connect()
    try:
        orig = lossy.drop_request

        def corrupt(line: bytes) -> bool:
            if b" M " in line:
                import os

                os.write(lossy.target, line.replace(b"M", b"N", 1))  # noise on the cable
                return True
            return orig(line)

        lossy.drop_request = corrupt
        t = time.monotonic()
        d.move({3: 6000})
        assert time.monotonic() - t < 1.0  # the crc nack triggered the resend, not the timeout
        assert d.retransmissions == 1
    finally:
        d.close()


def test_a_move_in_flight_during_a_reset_is_not_sent_again(lossy: LossyLink):
    d = ArmDriver(lossy.port, reply_timeout_s=0.5)
    d.connect()
    try:
        # the move's ack is lost and the firmware reboots before the host retransmits
        lossy.drop_reply = lambda line: b" A M " in line
        resets = d.resets

        def reboot_soon() -> None:
            time.sleep(0.15)
            import os

            os.write(lossy.target, protocol.encode(60000, "X"))

        threading.Thread(target=reboot_soon).start()
        with pytest.raises(FirmwareReset):
            d.move({0: 2000})
        assert d.retransmissions == 0
        time.sleep(0.5)
        assert d.resets == resets + 1
        assert d.status().target_cdeg[0] == 9000  # at home: the move was not replayed
    finally:
        d.close()


def test_a_killed_sim_is_link_down_at_once_and_the_driver_reconnects(built, tmp_path):
    link = tmp_path / "arm.pty"
    sim = SimArm(built.elf, built.sim, link=link).start()
    d = ArmDriver(str(link))
    try:
        d.connect()
        d.move({0: 1000})
        t = time.monotonic()
        errors: list[Exception] = []

        def waiter() -> None:
            try:
                d.wait_idle(d.reply_status_index, 10.0)
            except Exception as exc:
                errors.append(exc)

        w = threading.Thread(target=waiter)
        w.start()
        time.sleep(0.2)
        pty_path = sim.pty
        sim.kill()
        w.join(timeout=3)
        assert errors and isinstance(errors[0], LinkDown)
        assert time.monotonic() - t < 2.0
        assert not d.connected
        # the device is let go at once (a re-enumerated USB port keeps its /dev/ttyACM0 name)
        fds = Path("/proc/self/fd")
        assert not [f for f in fds.iterdir() if _points_to(f, pty_path)]
        with pytest.raises(LinkDown):
            d.ping()
        sim = SimArm(built.elf, built.sim, link=link).start()
        d.connect()
        assert d.connected and d.status().target_cdeg[0] == 9000  # a fresh firmware, at home
    finally:
        d.close()
        sim.stop()


def test_nothing_answering_is_link_down_not_a_hang():
    d = ArmDriver("loop://", reply_timeout_s=0.05)
    t = time.monotonic()
    with pytest.raises(LinkDown, match="no answer"):
        d.connect(timeout_s=0.6)  # loop:// echoes our frames: they are not replies
    assert time.monotonic() - t < 2.0
    with pytest.raises(LinkDown):
        ArmDriver("/dev/does-not-exist").connect(timeout_s=0.2)



def test_a_second_driver_on_the_same_port_is_refused(driver: ArmDriver):
    other = ArmDriver(driver.url)
    with pytest.raises(LinkDown, match="cannot open"):
        other.connect(timeout_s=0.5)
    assert driver.ping() < 0.1  # the first one is undisturbed


def test_a_failing_status_callback_does_not_stop_the_reader(driver: ArmDriver):
    def broken(_st: protocol.Status) -> None:
        raise RuntimeError("a subscriber's bug")

    driver.on_status.append(broken)
    n = driver.status_index()
    time.sleep(0.3)  # the stream keeps coming (25 Hz) and every report reaches the callback
    assert driver.status_index() >= n + 4
    assert driver.ping() < 0.1
