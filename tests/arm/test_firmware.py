"""The compiled Uno firmware, run in simavr: protocol, limits, motion and pulses."""

from __future__ import annotations

import itertools
import time

import pytest
import serial

from colonypick.services.arm import protocol
from colonypick.services.arm.driver import ArmDriver, Nack
from colonypick.services.arm.simavr import FLASH_BYTES, RAM_BYTES, SimArm
from tests.arm.conftest import needs_toolchain
from tests.arm.test_protocol import examples

pytestmark = needs_toolchain


def raw_port(sim: SimArm) -> serial.Serial:
    s = serial.serial_for_url(sim.port, baudrate=115200, timeout=1.0)
    time.sleep(0.2)
    s.reset_input_buffer()
    return s


def test_it_fits_the_uno_with_headroom(built):
    assert 2000 < built.flash_bytes < FLASH_BYTES // 2
    assert 100 < built.ram_bytes < RAM_BYTES * 3 // 5


def test_it_answers_every_example_byte_for_byte(sim):
    s = raw_port(sim)
    for host, reply in examples():
        s.write(host)
        assert s.readline() == reply, host


def test_it_sends_a_boot_banner_after_a_reset(sim):
    # at power-up the banner goes out before any port is open; a reboot shows it on an open one
    s = raw_port(sim)
    s.write(protocol.encode(3, "X"))
    assert protocol.decode(s.readline()).args == ("X",)
    banner = protocol.parse_banner(protocol.decode(s.readline()))
    assert banner.name == "colonypick-arm" and banner.version == "1.0.0"
    assert banner.watchdog  # the reboot goes through the watchdog


def test_a_repeated_seq_is_answered_again_not_executed_again(sim):
    s = raw_port(sim)
    # this host pauses on purpose: a host-silence timeout longer than its pauses
    s.write(protocol.encode(39, "W", 5000))
    assert protocol.decode(s.readline()).args == ("W", "5000")
    move = protocol.encode(40, "M", 2000, 0, 4500)  # 45 deg in 2 s
    s.write(move)
    first = s.readline()
    assert protocol.decode(first).args == ("M", "2000")
    time.sleep(1.0)
    s.write(move)  # the host did not see the ack and sends the same frame again
    assert s.readline() == first  # executed again, it would plan about 1 s from half-way
    status = protocol.encode(41, "S")
    s.write(status)
    st1 = s.readline()
    time.sleep(0.3)
    s.write(status)
    assert s.readline() == st1  # the same stale report: not re-executed
    s.write(protocol.encode(42, "S"))
    assert protocol.parse_status(protocol.decode(s.readline())).current_cdeg != (
        protocol.parse_status(protocol.decode(st1)).current_cdeg
    )


def test_the_same_seq_with_another_command_is_executed(sim):
    s = raw_port(sim)
    s.write(protocol.encode(50, "M", 0, 0, 8000))
    assert protocol.decode(s.readline()).args[0] == "M"
    s.write(protocol.encode(50, "M", 0, 0, 10000))  # a host restarted with the same counter
    s.readline()
    s.write(protocol.encode(51, "S"))
    assert protocol.parse_status(protocol.decode(s.readline())).target_cdeg[0] == 10000


def test_the_firmware_refuses_targets_outside_its_limits_and_nothing_moves(driver):
    before = driver.status()
    with pytest.raises(Nack) as e:
        driver.move({4: 9500})  # past the syringe channel's compiled hard limit
    assert e.value.code == "limit"
    with pytest.raises(Nack):
        driver.move({2: 16600})  # past the soft limit the host sent (elbow 75 deg)
    with pytest.raises(Nack):
        driver.move({0: 9000, 4: 7300})  # one bad channel refuses the whole command
    with pytest.raises(Nack) as e:
        driver.request("L", 4, 0, 9100)  # the host cannot widen the hard limits
    assert e.value.code == "limit"
    assert driver.status().target_cdeg == before.target_cdeg


def test_garbage_and_bad_checksums_are_refused_and_nothing_moves(driver):
    before = driver.status()
    bad = protocol.encode(1, "M", 0, 0, 1000).replace(b"1000", b"1001")
    assert [n.args for n in driver.send_raw(b"\x00\xff garbage\n", 0.15)] == [("frame",)]
    assert [n.args for n in driver.send_raw(bad, 0.15)] == [("crc",)]
    assert [n.args for n in driver.send_raw(b"$" + b"1" * 200 + b"\n", 0.15)] == [("long",)]
    assert driver.status().target_cdeg == before.target_cdeg
    assert driver.ping() < 0.1  # and it still answers


def test_motion_is_speed_limited_with_no_step_in_velocity(driver, built):
    driver.stream_hz = 50
    driver.apply_settings()
    ch = driver.channels[0]
    samples: list[tuple[float, int]] = []
    driver.on_status.append(lambda st: samples.append((time.monotonic(), st.current_cdeg[0])))
    t0 = time.monotonic()
    planned = driver.move({0: 1000})  # 80 deg at full speed
    driver.wait_idle(driver.reply_status_index, 5.0)
    took = time.monotonic() - t0
    # trapezoid: 80 deg at 120 deg/s with 400 deg/s^2 -> 0.667 + 0.3 s
    cruise_ms = 8000 / ch.vmax_cdeg_s * 1000 + ch.vmax_cdeg_s / ch.amax_cdeg_s2 * 1000
    assert planned == pytest.approx(cruise_ms, abs=2)
    assert took == pytest.approx(planned / 1000, rel=0.3)  # real time, not simulated time
    pos = [p for _, p in samples]
    steps = [b - a for a, b in itertools.pairwise(pos)]  # cdeg per 20 ms frame
    assert min(steps) >= -ch.vmax_cdeg_s * 0.02 * 1.05  # never faster than vmax
    dv = [b - a for a, b in itertools.pairwise(steps)]
    assert max(abs(x) for x in dv) <= ch.amax_cdeg_s2 * 0.02 * 0.02 * 1.1 + 2  # bounded accel
    assert pos[-1] == 1000


def test_stop_holds_where_it_is_at_once(driver, sim):
    driver.move({1: 1000})
    time.sleep(0.4)
    st = driver.stop()
    assert not st.moving and st.stopped
    assert 1000 < st.current_cdeg[1] < 9000
    assert st.target_cdeg[1] == st.current_cdeg[1]
    time.sleep(0.2)
    held = sim.pulse_us(1)
    time.sleep(0.3)
    assert sim.pulse_us(1) == pytest.approx(held, abs=0.2)
    assert held == pytest.approx(driver.channels[1].pulse_us(st.current_cdeg[1]), abs=1.0)


@pytest.mark.parametrize("targets", [{0: 0, 1: 4500, 2: 13500, 3: 18000, 4: 7200}])
def test_pulses_match_the_commanded_angles_within_a_microsecond(driver, sim, targets):
    sim.keep_log = True
    driver.move(targets)
    driver.wait_idle(driver.reply_status_index, 5.0)
    time.sleep(0.1)
    for ch, cdeg in targets.items():
        assert sim.pulse_us(ch) == pytest.approx(driver.channels[ch].pulse_us(cdeg), abs=1.0)
    # during the move each frame gave a new width: the frames are 20 ms apart (50 Hz)
    t = [ts for c, _, ts in sim.pulse_log if c == 0]
    gaps = [b - a for a, b in itertools.pairwise(t)]
    assert len(gaps) > 20
    assert sorted(gaps)[len(gaps) // 2] == pytest.approx(0.020, abs=1e-4)


def test_a_reboot_sends_a_banner_with_the_watchdog_cause(driver):
    flags = []
    driver.on_reset.append(lambda b: flags.append(b.watchdog))
    driver.move({0: 3000})
    driver.reboot()
    deadline = time.monotonic() + 3
    while not flags and time.monotonic() < deadline:
        time.sleep(0.05)
    assert flags == [True]
    st = driver.status()
    assert st.fault_names() == ["watchdog_reset"]
    assert st.current_cdeg[0] == 9000  # back at home after the reset
    driver.clear_faults()
    assert driver.status().fault_names() == []


def test_the_driver_restores_its_limits_after_a_firmware_reset(driver, joint_map):
    lo, hi = joint_map.firmware_limits()[2]
    driver.reboot()
    deadline = time.monotonic() + 3
    while time.monotonic() < deadline and driver.resets < 1:
        time.sleep(0.02)
    while time.monotonic() < deadline:
        c = protocol.parse_channel(driver.request("C", 2))
        if (c.lo, c.hi) == (lo, hi) and driver.resets >= 1:
            break
        time.sleep(0.05)
    assert (c.lo, c.hi) == (lo, hi) != (c.hard_lo, c.hard_hi)
    with pytest.raises(Nack):
        driver.move({2: hi + 100})


def test_driver_syncs_by_ping_when_the_banner_went_out_before_the_port_opened(sim):
    time.sleep(0.3)  # banner long gone
    d = ArmDriver(sim.port)
    d.connect(timeout_s=3)
    try:
        assert d.firmware == "colonypick-arm 1.0.0"
        assert len(d.channels) == 5
    finally:
        d.close()
