"""The driver against the real firmware in simavr: retransmission, resets, a pulled cable."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from colonypick.services.arm import protocol
from colonypick.services.arm.driver import ArmDriver, FirmwareReset, LinkDown
from colonypick.services.arm.simavr import SimArm
from tests.arm.conftest import LossyLink, needs_toolchain
from tests.conftest import wait_for

pytestmark = needs_toolchain


def _points_to(fd: Path, path: str | None) -> bool:
    try:
        target = os.readlink(fd)
    except OSError:
        return False
    return path is not None and (target == path or target.startswith(path + " "))  # (deleted)


def test_a_lost_reply_is_retransmitted_and_the_move_executed_once(lossy: LossyLink):
    # a re-ack takes ms: one resend, never two; a host-silence timeout longer than that wait
    d = ArmDriver(lossy.port, reply_timeout_s=1.0, silence_timeout_ms=10000)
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
    # a re-ack takes ms: one resend, never two; a host-silence timeout longer than that wait
    d = ArmDriver(lossy.port, reply_timeout_s=1.0, silence_timeout_ms=10000)
    d.connect()
    try:
        lossy.drop_request = lambda line: b" M " in line
        d.move({1: 12000})
        assert d.retransmissions == 1
        assert d.status().target_cdeg[1] == 12000
    finally:
        d.close()


def test_a_garbled_command_is_sent_again_at_once(lossy: LossyLink):
    d = ArmDriver(lossy.port)
    d.connect()
    # from here on a resend on a timeout would come only after a minute: the move can finish
    # within the wait below only if the firmware's crc nack triggered the resend
    d.reply_timeout_s = 60.0
    try:
        orig = lossy.drop_request

        def corrupt(line: bytes) -> bool:
            if b" M " in line:
                os.write(lossy.target, line.replace(b"M", b"N", 1))  # noise on the cable
                return True
            return orig(line)

        lossy.drop_request = corrupt
        done: list[int] = []
        mover = threading.Thread(target=lambda: done.append(d.move({3: 6000})), daemon=True)
        mover.start()
        mover.join(timeout=30)
        assert done, "the garbled move was not sent again before its reply timeout"
        assert d.retransmissions == 1
        assert d.status().target_cdeg[3] == 6000
    finally:
        d.close()


def test_a_move_in_flight_during_a_reset_is_not_sent_again(lossy: LossyLink):
    d = ArmDriver(lossy.port)
    d.connect()
    d.reply_timeout_s = 10.0  # the reset below comes long before a retransmission could
    try:
        # the move's ack is lost and the firmware reboots before the host retransmits: the
        # reboot is sent the moment the ack is swallowed, whatever the machine's load
        def drop_ack_and_reboot(line: bytes) -> bool:
            if b" A M " not in line:
                return False
            os.write(lossy.target, protocol.encode(60000, "X"))
            return True

        lossy.drop_reply = drop_ack_and_reboot
        resets = d.resets
        with pytest.raises(FirmwareReset):
            d.move({0: 2000})
        assert d.retransmissions == 0 and len(lossy.dropped) == 1
        assert wait_for(lambda: d.resets == resets + 1, timeout=30)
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
        # a slow move (40 s): the kill lands mid-way, and a driver that did not notice it would
        # leave the waiter hanging for its whole 120 s
        d.move({0: 1000}, duration_ms=40000)
        errors: list[Exception] = []

        def waiter() -> None:
            try:
                d.wait_idle(d.reply_status_index, 120.0)
            except Exception as exc:
                errors.append(exc)

        w = threading.Thread(target=waiter, daemon=True)
        w.start()
        assert wait_for(lambda: (st := d.last_status) is not None and st.moving
                        and st.current_cdeg[0] < 9000, timeout=30)  # fmt: skip
        pty_path = sim.pty
        sim.kill()
        w.join(timeout=30)
        assert not w.is_alive(), "the waiter did not hear of the link's loss"
        assert errors and isinstance(errors[0], LinkDown)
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
    errors: list[Exception] = []

    def connect() -> None:
        try:
            d.connect(timeout_s=0.6)  # loop:// echoes our frames: they are not replies
        except Exception as exc:
            errors.append(exc)

    t = threading.Thread(target=connect, daemon=True)
    t.start()
    t.join(timeout=30)  # its own timeout is 0.6 s: a hang would outlast this generous deadline
    assert not t.is_alive(), "connect hung on a port that never answers"
    assert len(errors) == 1 and isinstance(errors[0], LinkDown), errors
    assert "no answer" in str(errors[0])
    d.close()
    with pytest.raises(LinkDown):
        ArmDriver("/dev/does-not-exist").connect(timeout_s=0.2)


def test_a_second_driver_on_the_same_port_is_refused(driver: ArmDriver):
    other = ArmDriver(driver.url)
    sent = driver.frames_sent
    with pytest.raises(LinkDown, match="cannot open"):
        other.connect(timeout_s=0.5)
    # the first one is undisturbed: it answers a ping at the first try
    driver.ping()
    assert driver.retransmissions == 0 and driver.frames_sent == sent + 1


def test_a_failing_status_callback_does_not_stop_the_reader(driver: ArmDriver):
    calls: list[int] = []

    def broken(_st: protocol.Status) -> None:
        calls.append(1)
        raise RuntimeError("a subscriber's bug")

    driver.on_status.append(broken)
    n = driver.status_index()
    # the stream keeps coming (25 Hz) and every report reaches the callback
    assert wait_for(lambda: len(calls) >= 5, timeout=30)
    assert driver.status_index() >= n + 5
    driver.ping()
