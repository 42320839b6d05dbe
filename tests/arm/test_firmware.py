"""The compiled Uno firmware, run in simavr: protocol, limits, motion and pulses."""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable

import pytest
import serial

from colonypick.services.arm import protocol
from colonypick.services.arm.driver import ArmDriver, Nack
from colonypick.services.arm.simavr import FLASH_BYTES, RAM_BYTES, SimArm
from tests.arm.conftest import needs_toolchain
from tests.arm.test_protocol import examples

pytestmark = needs_toolchain


SYNC_SEQ = 65001  # no example or test below uses it


def raw_port(sim: SimArm) -> serial.Serial:
    """The sim's port, read up to the reply of a ping: whatever came before it is dropped.

    The read timeout is generous: it only bounds a firmware that never answers.
    """
    s = serial.serial_for_url(sim.port, baudrate=115200, timeout=10.0)
    s.write(protocol.encode(SYNC_SEQ, "P"))
    while True:
        line = s.readline()
        assert line, "the firmware did not answer the sync ping"
        try:
            f = protocol.decode(line)
        except protocol.ProtocolError:
            continue  # the tail of a banner or stream cut by the port's opening
        if f.seq == SYNC_SEQ and f.kind == "A":
            return s


def wait_until(pred: Callable[[], object], what: str, timeout_s: float = 30.0) -> object:
    """Poll `pred` until it is true; fail after the (generous) deadline."""
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def sim_time_after(driver: ArmDriver, sim: SimArm, t_s: float) -> None:
    """Ping until a host line reached the firmware at simulated time `t_s` or later.

    What the firmware did in between (its pulses, in `sim.pulse_log`) then covers that much of
    its own time, however slowly simavr ran on this machine.
    """

    def late() -> bool:
        driver.ping()
        t = sim.last_rx()[1]
        return t is not None and t >= t_s

    wait_until(late, f"simulated time {t_s:.3f} s")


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
    # this host pauses on purpose (it waits for the pulses): a host-silence timeout longer than
    # any pause of a loaded machine
    s.write(protocol.encode(39, "W", 60000))
    assert protocol.decode(s.readline()).args == ("W", "60000")
    home = wait_until(lambda: sim.pulse_us(0), "the first pulse")
    move = protocol.encode(40, "M", 0, 0, 4500)  # 45 deg as fast as allowed (0.675 s)
    s.write(move)
    first = s.readline()
    assert protocol.decode(first).args == ("M", "675")
    # the servo on its way (its pulse changed): executed again from here, the plan is shorter
    wait_until(lambda: abs(sim.pulse_us(0) - home) > 5, "the move to start")
    s.write(move)  # the host did not see the ack and sends the same frame again
    assert s.readline() == first
    # a slow move (6 s), and a status asked twice with one seq while the servo moves on
    s.write(protocol.encode(41, "M", 6000, 0, 13500))
    assert protocol.decode(s.readline()).args == ("M", "6000")
    status = protocol.encode(42, "S")
    s.write(status)
    st1 = s.readline()
    at = protocol.parse_status(protocol.decode(st1))
    assert at.moving
    p1 = sim.pulse_us(0)
    wait_until(lambda: abs(sim.pulse_us(0) - p1) > 5, "the servo to move on")
    s.write(status)
    assert s.readline() == st1  # the same stale report: not re-executed
    s.write(protocol.encode(43, "S"))
    assert protocol.parse_status(protocol.decode(s.readline())).current_cdeg != at.current_cdeg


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


def test_garbage_and_bad_checksums_are_refused_and_nothing_moves(sim):
    s = raw_port(sim)
    s.write(protocol.encode(60, "S"))
    before = protocol.parse_status(protocol.decode(s.readline()))
    bad = protocol.encode(61, "M", 0, 0, 1000).replace(b"1000", b"1001")
    for data, code in ((b"\x00\xff garbage\n", "frame"), (bad, "crc"),
                       (b"$" + b"1" * 200 + b"\n", "long")):  # fmt: skip
        s.write(data)
        nack = protocol.decode(s.readline())
        assert (nack.seq, nack.kind, nack.args) == (0, "N", (code,)), data
    s.write(protocol.encode(62, "S"))  # and it still answers, nothing moved
    after = protocol.parse_status(protocol.decode(s.readline()))
    assert after.target_cdeg == before.target_cdeg and not after.moving


def test_motion_is_speed_limited_with_no_step_in_velocity(driver, sim):
    driver.stream_hz = 50
    driver.apply_settings()
    ch = driver.channels[0]
    samples: list[int] = []
    driver.on_status.append(lambda st: samples.append(st.current_cdeg[0]))
    sim.start_log()
    planned = driver.move({0: 1000})  # 80 deg at full speed
    driver.wait_idle(driver.reply_status_index, 30.0)
    # trapezoid: 80 deg at 120 deg/s with 400 deg/s^2 -> 0.667 + 0.3 s
    cruise_ms = 8000 / ch.vmax_cdeg_s * 1000 + ch.vmax_cdeg_s / ch.amax_cdeg_s2 * 1000
    assert planned == pytest.approx(cruise_ms, abs=2)
    # the servo's pulses took the planned time in the firmware's own (simulated) time, which
    # load on this machine does not stretch: from the frame of the first change to the frame of
    # the last, within 3 frames (20 ms each; the first and last steps are under the timer's
    # resolution); 10 % off the planned speed is 5 frames
    widths = [(us, t) for c, us, t in sim.stop_log() if c == 0]
    took = widths[-1][1] - widths[0][1] + 0.020
    assert took == pytest.approx(planned / 1000, abs=0.060)
    pos = samples
    steps = [b - a for a, b in itertools.pairwise(pos)]  # cdeg per 20 ms frame
    assert min(steps) >= -ch.vmax_cdeg_s * 0.02 * 1.05  # never faster than vmax
    dv = [b - a for a, b in itertools.pairwise(steps)]
    assert max(abs(x) for x in dv) <= ch.amax_cdeg_s2 * 0.02 * 0.02 * 1.1 + 2  # bounded accel
    assert pos[-1] == 1000


def test_stop_holds_where_it_is_at_once(driver, sim):
    planned = driver.move({1: 1000}, duration_ms=8000)  # slow: the stop lands mid-way
    assert planned == 8000
    wait_until(lambda: (st := driver.last_status) is not None and st.current_cdeg[1] < 8000,
               "the move to be under way")  # fmt: skip
    sim.start_log()
    st = driver.stop()
    assert not st.moving and st.stopped
    assert 1000 < st.current_cdeg[1] < 9000
    assert st.target_cdeg[1] == st.current_cdeg[1]
    _n, t_stop = sim.last_rx()
    assert t_stop is not None
    # half a second of the firmware's own time after the stop: from the frames after the one
    # the stop reached on, every pulse is the held width (the timer's 1/16 us jitter aside)
    sim_time_after(driver, sim, t_stop + 0.5)
    held = sim.pulse_us(1)
    assert held == pytest.approx(driver.channels[1].pulse_us(st.current_cdeg[1]), abs=1.0)
    later = [us for c, us, t in sim.stop_log() if c == 1 and t > t_stop + 0.045]
    assert all(us == pytest.approx(held, abs=0.2) for us in later), later


@pytest.mark.parametrize("targets", [{0: 0, 1: 4500, 2: 13500, 3: 18000, 4: 7200}])
def test_pulses_match_the_commanded_angles_within_a_microsecond(driver, sim, targets):
    sim.keep_log = True
    driver.move(targets)
    st = driver.wait_idle(driver.reply_status_index, 30.0)
    assert st.current_cdeg == tuple(targets[c] for c in sorted(targets))
    # the pulse of the frame after the last step reaches the harness's report a moment later

    def widths_match() -> bool:
        return all(
            (us := sim.pulse_us(ch)) is not None
            and abs(us - driver.channels[ch].pulse_us(cdeg)) <= 1.0
            for ch, cdeg in targets.items()
        )

    assert wait_until(widths_match, "the final pulse widths")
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
    wait_until(lambda: flags, "the banner")
    assert flags == [True]
    st = driver.status()
    assert st.fault_names() == ["watchdog_reset"]
    assert st.current_cdeg[0] == 9000  # back at home after the reset
    driver.clear_faults()
    assert driver.status().fault_names() == []


def test_the_driver_restores_its_limits_after_a_firmware_reset(driver, joint_map):
    lo, hi = joint_map.firmware_limits()[2]
    driver.reboot()
    wait_until(lambda: driver.resets >= 1, "the reset")

    def restored() -> protocol.ChannelConfig | None:
        c = protocol.parse_channel(driver.request("C", 2))
        return c if (c.lo, c.hi) == (lo, hi) else None

    c = wait_until(restored, "the limits sent again")
    assert (c.lo, c.hi) == (lo, hi) != (c.hard_lo, c.hard_hi)
    with pytest.raises(Nack):
        driver.move({2: hi + 100})


def test_driver_syncs_by_ping_when_the_banner_went_out_before_the_port_opened(sim):
    # the firmware is running (its servo frames come), so its boot banner went out before this
    # port was opened: the driver must sync by ping
    wait_until(lambda: sim.pulse_us(0) is not None, "the first servo frame")
    d = ArmDriver(sim.port)
    d.connect(timeout_s=3)
    try:
        assert d.firmware == "colonypick-arm 1.0.0"
        assert len(d.channels) == 5
    finally:
        d.close()
