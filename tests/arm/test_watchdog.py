"""The firmware's two watchdogs in simavr: host silence stops a motion, a hung loop resets.

Times are the simulator's own (``rx`` and ``pulse`` lines of armsim, in simulated cycles), so a
loaded machine cannot make them pass or fail; the host only waits for conditions, with generous
deadlines.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import pytest

from colonypick.schemas.arm import MoveRequest
from colonypick.services.arm import protocol
from colonypick.services.arm.config import ArmConfig
from colonypick.services.arm.driver import ArmDriver, HostSilence, Nack
from colonypick.services.arm.service import ArmHandlers
from colonypick.services.arm.simavr import BuildResult, SimArm
from colonypick.services.common.bus import ServiceError

from .conftest import needs_toolchain

pytestmark = needs_toolchain

FRAME_S = 0.020  # one servo frame: the firmware checks the silence once per frame


def wait_for(cond: Callable[[], object], timeout_s: float = 15.0, what: str = "") -> None:
    """Wait until ``cond()`` is true; fail after a generous deadline."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what or cond}")
        time.sleep(0.01)


@pytest.fixture
def silent_driver(sim: SimArm) -> Iterator[ArmDriver]:
    """A driver whose keep-alive never fires: after its last command the host says nothing.

    The firmware's status stream (firmware to host) goes on: it tells the host what happened,
    and it is no frame from the host.
    """
    d = ArmDriver(sim.port, stream_hz=10, keepalive_s=1e9)
    d.connect()
    try:
        yield d
    finally:
        d.close()


def idle_status(d: ArmDriver, after: int) -> protocol.Status:
    """The first streamed status newer than ``after`` with no channel moving."""
    wait_for(
        lambda: d.status_index() > after and d.last_status is not None
        and not d.last_status.moving,
        what="a status with every channel idle",
    )
    st = d.last_status
    assert st is not None
    return st


def test_a_silent_host_stops_the_arm_where_it_is_within_the_timeout(
    sim: SimArm, silent_driver: ArmDriver
) -> None:
    d = silent_driver
    assert d.silence_timeout_applied_ms == 1000
    sim.start_log()
    planned = d.move({0: 17000}, duration_ms=4000)  # 80 deg in 4 s: far longer than the timeout
    assert planned >= 4000
    index = d.reply_status_index
    st = idle_status(d, index)  # the host goes silent: not one frame from here on
    log = sim.stop_log()
    _, last_rx_s = sim.last_rx()  # the end of the M: the host's last line
    assert last_rx_s is not None

    # stopped where it was, not at the target, and held there
    assert st.host_silent and st.stopped and "host_silent" in st.fault_names()
    assert 9000 < st.current_cdeg[0] < 17000 - 1000
    assert st.target_cdeg[0] == st.current_cdeg[0]

    # in simulated time: the servo's pulse last changed one timeout after the host's last frame
    changes = [t for ch, _, t in log if ch == 0]
    assert changes, "the servo never moved"
    latency = changes[-1] - last_rx_s
    print(f"\nhost silence: last frame to servo stopped {latency * 1000:.1f} ms (sim time, "
          f"timeout {d.silence_timeout_applied_ms} ms)")
    assert 1.0 - FRAME_S <= latency <= 1.0 + 3 * FRAME_S
    width = sim.pulse_us(0)
    assert width is not None and width < 500 + 2000 * 17000 / 18000 - 50  # short of the target

    # the next frame tells why: a move is refused until the host has heard it
    with pytest.raises(HostSilence) as e:
        d.move({0: 9000})
    assert "host-silence watchdog" in str(e.value) and "1000 ms" in str(e.value)
    assert not d.status().host_silent  # acknowledged by the driver (F) once it raised
    d.move({0: 9000})
    assert d.wait_idle(d.reply_status_index, 15.0).current_cdeg[0] == 9000


def test_a_waiting_host_that_stalls_gets_host_silence_with_where_it_holds(sim: SimArm) -> None:
    d = ArmDriver(sim.port, stream_hz=10, keepalive_s=1e9, silence_timeout_ms=300)
    d.connect()
    try:
        assert d.silence_timeout_applied_ms == 300
        d.move({4: 9000}, duration_ms=3000)  # a long syringe stroke
        with pytest.raises(HostSilence) as e:
            d.wait_idle(d.reply_status_index, 15.0)  # streamed: wait_idle sends nothing
        assert e.value.status is not None and e.value.status.host_silent
        held = e.value.status.current_cdeg[4]
        assert 0 < held < 9000 and "holds at" in str(e.value)
        st = d.status()
        assert st.current_cdeg[4] == held and not st.moving and not st.host_silent
    finally:
        d.close()


def test_the_keep_alive_lets_a_move_longer_than_the_timeout_finish(sim: SimArm) -> None:
    d = ArmDriver(sim.port, stream_hz=10, silence_timeout_ms=300)  # keep-alive every 75 ms
    d.connect()
    try:
        d.move({0: 3000, 4: 6000}, duration_ms=2000)  # nobody polls: only the keep-alive speaks
        st = idle_status(d, d.reply_status_index)
        assert (st.current_cdeg[0], st.current_cdeg[4]) == (3000, 6000)
        assert not st.host_silent and st.fault_names() == []
        assert d.keepalive_polls >= 2000 // 300
        polls = d.keepalive_polls
        time.sleep(0.5)
        assert d.keepalive_polls == polls  # idle: the keep-alive is quiet again
    finally:
        d.close()


def test_an_idle_arm_does_not_trip_and_the_timeout_is_bounded(
    sim: SimArm, silent_driver: ArmDriver
) -> None:
    d = silent_driver
    n = d.status_index()
    wait_for(lambda: d.status_index() >= n + 15, what="1.5 s of status stream, host silent")
    assert not d.status().host_silent  # nothing moved: nothing to stop
    for bad in (99, 60001, -1):
        with pytest.raises(Nack) as e:
            d.request("W", bad)
        assert e.value.code == "args"
    assert d.request("W").args == ("W", "1000")  # a refused value changed nothing
    assert d.request("W", 250).args == ("W", "260")  # whole servo frames, rounded up
    with pytest.raises(ValueError):
        ArmDriver(sim.port, silence_timeout_ms=50)


def test_a_hung_main_loop_is_reset_by_the_hardware_watchdog(built: BuildResult) -> None:
    assert built.test_elf is not None
    with SimArm(built.test_elf, built.sim, pulses=True) as sim:
        d = ArmDriver(sim.port, stream_hz=10)
        d.connect()
        try:
            d.clear_faults()
            # what the reader hears, in its order: streamed statuses and banners
            events: list[tuple[str, float]] = []
            on_banner = d._on_banner

            def banner_seen(frame: protocol.Frame) -> None:
                events.append(("B", time.monotonic()))
                on_banner(frame)

            d._on_banner = banner_seen  # type: ignore[method-assign]
            d.on_status.append(lambda st: events.append(("S", time.monotonic())))
            banners: list[protocol.Banner] = []
            d.on_reset.append(banners.append)
            d.move({0: 3000}, duration_ms=2000)
            wait_for(lambda: len(events) >= 3, what="the status stream")
            assert d.request("Z").args == ("Z",)  # the main loop now spins, interrupts on
            mark = len(events)
            wait_for(lambda: banners, what="the banner after the watchdog reset")
            after = events[mark:]
            # hung: the loop that streams at 10 Hz said nothing in the 250 ms before the banner
            assert after and after[0][0] == "B"
            assert banners[0].watchdog and d.resets == 1
            wait_for(lambda: d.connected and d.silence_timeout_applied_ms == 1000,
                     what="settings restored")
            st = d.status()
            assert "watchdog_reset" in st.fault_names()
            assert st.current_cdeg[0] == 9000 and not st.moving  # rebooted at home
        finally:
            d.close()


def test_the_flashed_firmware_has_no_hang_command(driver: ArmDriver) -> None:
    with pytest.raises(Nack) as e:
        driver.request("Z")
    assert e.value.code == "cmd"
    assert driver.status().fault_names() == []


def test_the_service_answers_a_silence_stop_as_a_device_fault_and_serves_on(sim: SimArm) -> None:
    ctl = ArmHandlers(ArmConfig(port=sim.port, silence_timeout_ms=400))  # the config's timeout
    ctl.start()
    try:
        assert ctl.driver is not None
        assert ctl.driver.silence_timeout_applied_ms == 400
        ctl.driver.keepalive_s = 1e9  # the host stalls: its keep-alive says nothing
        with pytest.raises(ServiceError) as e:
            ctl.move(MoveRequest(joints={"base_yaw": 1.2}, duration_s=3.0))
        assert e.value.code == "device_fault" and "host-silence watchdog" in str(e.value)
        assert "400 ms" in str(e.value)
        ctl.driver.keepalive_s = 0.1
        rep = ctl.move(MoveRequest(joints={"base_yaw": 0.0}, duration_s=2.0))  # 5x the timeout
        assert rep.reached is not None and rep.reached["base_yaw"] == pytest.approx(0.0, abs=1e-3)
    finally:
        ctl.close()
