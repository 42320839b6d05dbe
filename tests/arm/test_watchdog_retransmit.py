"""A host that only retransmits its last frame is alive to the host-silence watchdog (simavr).

A retransmission (the same seq and checksum as the last frame) is answered again and not
executed again; it still proves the host is there, so a motion goes on while the host repeats
a frame whose reply it lost. The simulator runs no faster than real time, so frames sent every
50 ms of the host's clock come at most 50 ms of simulated time apart: twenty of them inside the
1 s timeout.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import pytest

from colonypick.services.arm import protocol
from colonypick.services.arm.driver import ArmDriver
from colonypick.services.arm.simavr import SimArm

from .conftest import needs_toolchain

pytestmark = needs_toolchain


def wait_for(cond: Callable[[], object], timeout_s: float = 15.0, what: str = "") -> None:
    """Wait until ``cond()`` is true; fail after a generous deadline."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what or cond}")
        time.sleep(0.01)


def test_retransmissions_of_the_last_frame_keep_a_motion_going(sim: SimArm) -> None:
    d = ArmDriver(sim.port, stream_hz=10, keepalive_s=1e9)  # no keep-alive of the driver's own
    d.connect()
    try:
        assert d.silence_timeout_applied_ms == 1000
        d.move({0: 17000}, duration_ms=6000)  # 80 deg in 6 s
        ping = protocol.encode(60000, "P")  # a new frame: executed once ...
        d.send_raw(ping, wait_s=0.05)
        end = time.monotonic() + 2.5  # ... then only repeated, for 2.5 timeouts
        while time.monotonic() < end:
            d.send_raw(ping, wait_s=0.05)
        index = d.status_index()
        wait_for(lambda: d.status_index() > index, what="a status after the retransmissions")
        st = d.last_status
        assert st is not None
        assert not st.host_silent and st.moving, st
        assert st.target_cdeg[0] == 17000  # still on its way
        # once the host is really silent, the watchdog stops it (the frames were what held it)
        wait_for(lambda: d.last_status is not None and d.last_status.host_silent,
                 what="the host-silence stop once the retransmissions end")
    finally:
        d.close()
