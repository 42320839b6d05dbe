"""The cable pulled mid-move, with the real firmware in simavr behind the pty.

armsim pulls the cable on SIGUSR1 (the pty closes: the host's port fails at once; the firmware
runs on, hearing nothing) and puts it back on SIGUSR2 (a new pty behind the same link). With
``--auto-reset`` a host opening the port resets the firmware, as an Uno's USB chip does (DTR):
after a reconnect the firmware is fresh, at home, its syringe volume 0 whatever it held. Without
it (servos powered on their own, auto-reset disabled) the firmware's host-silence watchdog is
what stops the motion, and the reconnected host reads where it holds.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from colonypick.schemas.arm import HomeRequest, MoveRequest
from colonypick.services.arm.config import ArmConfig
from colonypick.services.arm.driver import ArmDriver, HostSilence, LinkDown
from colonypick.services.arm.service import ArmHandlers
from colonypick.services.arm.simavr import BuildResult, SimArm
from colonypick.services.common.bus import ServiceError

from .conftest import needs_toolchain

pytestmark = needs_toolchain


def wait_for(cond: Callable[[], object], timeout_s: float = 15.0, what: str = "") -> None:
    """Wait until ``cond()`` is true; fail after a generous deadline."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what or cond}")
        time.sleep(0.01)


def moving(d: ArmDriver, ch: int) -> Callable[[], bool]:
    """A status newer than now shows channel ``ch`` under way."""
    n = d.status_index()
    return lambda: (
        d.status_index() > n and d.last_status is not None
        and bool(d.last_status.moving_mask & (1 << ch))
    )  # fmt: skip


def test_a_pulled_cable_stops_the_motion_and_the_reconnected_host_reads_where_it_holds(
    built: BuildResult, tmp_path: Path
) -> None:
    link = tmp_path / "arm"
    with SimArm(built.elf, built.sim, link=link, pulses=True) as sim:  # no auto-reset
        d = ArmDriver(str(link), stream_hz=10, silence_timeout_ms=300)
        d.connect()
        try:
            boot = d.boot_id
            d.move({0: 17000}, duration_ms=8000)  # 80 deg in 8 s: the cable goes long before
            wait_for(moving(d, 0), what="the move under way")
            sim.start_log()
            sim.unplug()
            with pytest.raises(LinkDown) as e:
                d.wait_idle(d.reply_status_index, 15.0)
            assert "port lost" in str(e.value) and not d.connected
            assert not link.exists()  # the port is gone until the cable is back
            with pytest.raises(LinkDown):
                d.connect(timeout_s=0.5)
            _, rx_s = sim.last_rx()  # the host's last line before the cable went
            assert rx_s is not None
            wait_for(lambda: sim.sim_time_s > rx_s + 0.3 + 0.2, what="0.5 s of simulated time")
            sim.plug()
            d.connect()
            st = d.status()
            log = [(us, t) for ch, us, t in sim.stop_log() if ch == 0]  # complete: it is idle
            assert log
            assert st.host_silent and st.stopped and not st.moving
            assert 9000 < st.current_cdeg[0] < 16900 and st.target_cdeg[0] == st.current_cdeg[0]
            assert d.boot_id != boot  # a new connection: the host assumes nothing
            # the firmware, hearing nothing, stopped the servo one timeout after the cable went
            # (simulated time; a held pulse still wavers by the 0.5 us tick and ISR latency)
            final = log[-1][0]
            moved = [t for us, t in log if abs(us - final) > 1.5]
            if moved:
                print(f"\ncable pulled: last host frame to servo stopped "
                      f"{(moved[-1] - rx_s) * 1000:.1f} ms (sim time, timeout 300 ms)")
            assert moved and 0.3 - 2 * 0.020 <= moved[-1] - rx_s <= 0.3 + 3 * 0.020
            with pytest.raises(HostSilence):
                d.move({0: 9000})  # told once, acknowledged (F): the next move runs
            d.move({0: 9000})
            assert d.wait_idle(d.reply_status_index, 15.0).current_cdeg[0] == 9000
        finally:
            d.close()


def test_the_service_faults_at_once_reconnects_when_the_port_returns_and_sees_the_reboot(
    built: BuildResult, tmp_path: Path
) -> None:
    link = tmp_path / "arm"
    with SimArm(built.elf, built.sim, link=link, auto_reset=True) as sim:
        ctl = ArmHandlers(ArmConfig(port=str(link), reconnect_interval_s=0.1))
        ctl.start()
        try:
            d = ctl.driver
            assert d is not None and d.connected
            before = ctl.state()
            assert before.connected and before.booted_s is not None
            rep = ctl.move(MoveRequest(joints={"syringe_plunger": 0.01}, duration_s=0.5))
            assert rep.reached is not None
            assert ctl.state().held_ul > 0  # the syringe holds something

            errors: list[ServiceError] = []

            def long_move() -> None:
                try:
                    ctl.move(MoveRequest(joints={"base_yaw": 1.2}, duration_s=8.0))
                except ServiceError as exc:
                    errors.append(exc)

            t = threading.Thread(target=long_move)
            t.start()
            wait_for(moving(d, 0), what="the move under way")
            sim.unplug()
            t.join(timeout=10)
            assert not t.is_alive()
            assert errors and errors[0].code == "device_fault" and "port lost" in str(errors[0])
            down = ctl.state()
            assert not down.connected and down.fault and "port lost" in down.fault
            with pytest.raises(ServiceError) as e:
                ctl.home(HomeRequest())
            assert e.value.code == "device_fault"

            sim.plug()
            wait_for(lambda: ctl.state().connected, what="the service reconnected")
            after = ctl.state()
            # opening the port rebooted the Uno: at home, the syringe at 0, and a new boot says so
            assert after.booted_s is not None and after.booted_s > before.booted_s
            assert after.held_ul == 0.0 and after.joints["base_yaw"] == pytest.approx(0.0)
            assert d.banner is not None and d.banner.reset_cause & 0x02  # an external reset
            rep = ctl.move(MoveRequest(joints={"base_yaw": 0.2}))
            assert rep.reached is not None and rep.reached["base_yaw"] == pytest.approx(0.2, 1e-3)
        finally:
            ctl.close()


def test_the_keep_alive_ends_with_its_caller_and_f_keeps_other_latched_faults(
    sim: SimArm,
) -> None:
    d = ArmDriver(sim.port, stream_hz=10, silence_timeout_ms=300, keepalive_margin_s=0.0)
    d.connect()
    try:
        # a caller that watches 0.5 s of a 3 s move: the keep-alive ends with it, and the
        # firmware's watchdog stops the arm (nobody keeps an arm moving for a caller gone)
        d.move({0: 15000}, duration_ms=3000, watch_s=0.5)
        with pytest.raises(HostSilence) as e:
            d.wait_idle(d.reply_status_index, 15.0)  # streamed: waiting sends nothing
        assert e.value.status is not None and 9000 < e.value.status.current_cdeg[0] < 15000
        assert not d.status().host_silent  # the only latched fault: cleared (F)
        polls = d.keepalive_polls
        # without watch_s: the plan (3 s) plus the margin: the move finishes
        d.move({0: 9000}, duration_ms=3000)
        st = d.wait_idle(d.reply_status_index, 15.0)
        assert st.current_cdeg[0] == 9000 and not st.host_silent
        assert d.keepalive_polls > polls

        # another fault latched beside host_silent: the driver does not clear it away
        d.send_raw(b"$" + b"9" * 100 + b"\n")  # a line too long: uart_overrun
        assert "uart_overrun" in d.status().fault_names()
        d.move({0: 15000}, duration_ms=3000, watch_s=0.3)
        with pytest.raises(HostSilence) as e:
            d.wait_idle(d.reply_status_index, 15.0)
        assert "also latched: uart_overrun" in str(e.value)
        assert {"uart_overrun", "host_silent"} <= set(d.status().fault_names())
        with pytest.raises(HostSilence):
            d.move({0: 9000})  # refused while it stays latched
        d.clear_faults()  # a person's (the service's home does it)
        d.move({0: 9000})
        assert d.wait_idle(d.reply_status_index, 15.0).current_cdeg[0] == 9000
    finally:
        d.close()


def test_the_services_home_clears_a_silence_stop_kept_beside_another_fault(sim: SimArm) -> None:
    ctl = ArmHandlers(ArmConfig(port=sim.port, silence_timeout_ms=300))
    ctl.start()
    try:
        d = ctl.driver
        assert d is not None
        d.send_raw(b"$" + b"9" * 100 + b"\n")
        d.keepalive_s = 1e9  # the host stalls
        with pytest.raises(ServiceError) as e:
            ctl.move(MoveRequest(joints={"base_yaw": 1.2}, duration_s=3.0))
        assert e.value.code == "device_fault" and "also latched: uart_overrun" in str(e.value)
        d.keepalive_s = 0.075
        with pytest.raises(ServiceError):
            ctl.move(MoveRequest(joints={"base_yaw": 0.0}))  # still refused
        rep = ctl.home(HomeRequest())
        assert rep.joints["base_yaw"] == pytest.approx(0.0, abs=1e-3)
        assert d.status().fault_names() == []
    finally:
        ctl.close()
