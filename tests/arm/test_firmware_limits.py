"""Both sides of every limit in the real firmware (simavr): soft, hard, pulse and syringe bounds.

A target one centidegree outside either soft limit of any channel is refused with ``limit`` and
nothing moves (targets, positions and measured pulses unchanged); a target exactly on a limit is
accepted and reached; no accepted target gives a pulse outside the channel's pulse range.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest

from colonypick.schemas.arm import MoveReply, MoveRequest, SyringeReply, SyringeRequest
from colonypick.services.arm import protocol
from colonypick.services.arm.driver import ArmDriver, Nack
from colonypick.services.arm.jointmap import JointMap
from colonypick.services.arm.simavr import SimArm
from colonypick.services.common.bus import RemoteError, call
from tests.arm.conftest import needs_toolchain
from tests.arm.test_service import K, Running
from tests.conftest import wait_for

pytestmark = needs_toolchain


def _config(driver: ArmDriver, ch: int) -> protocol.ChannelConfig:
    return protocol.parse_channel(driver.request("C", ch))


def _pulses(sim: SimArm) -> dict[int, float | None]:
    return {ch: sim.pulse_us(ch) for ch in range(5)}


def _refused(driver: ArmDriver, targets: dict[int, int]) -> None:
    with pytest.raises(Nack) as e:
        driver.move(targets)
    assert e.value.code == "limit", targets


def _reach(driver: ArmDriver, sim: SimArm, targets: dict[int, int]) -> None:
    """Move to ``targets`` (which must be accepted) and wait for the pulses to show it."""
    driver.move(targets)
    st = driver.wait_idle(driver.reply_status_index, 15.0)
    for ch, cdeg in targets.items():
        assert st.current_cdeg[ch] == cdeg
    want = {ch: driver.channels[ch].pulse_us(cdeg) for ch, cdeg in targets.items()}
    assert wait_for(
        lambda: all(abs((sim.pulse_us(c) or 0.0) - us) <= 1.0 for c, us in want.items()), 5.0
    ), (_pulses(sim), want)


def test_one_cdeg_past_either_soft_limit_of_every_channel_is_refused_and_nothing_moves(
    driver, sim, joint_map
):
    assert wait_for(lambda: None not in _pulses(sim).values(), 5.0)
    before = driver.status()
    pulses = {ch: driver.channels[ch].pulse_us(before.current_cdeg[ch]) for ch in range(5)}
    sim.start_log()
    limits = joint_map.firmware_limits()
    for ch in range(5):
        lo, hi = limits[ch]
        cfg = _config(driver, ch)
        assert (cfg.lo, cfg.hi) == (lo, hi)  # the host's soft limits are in force
        for bad in (lo - 1, lo - 500, hi + 1, cfg.hard_hi + 1, -32000, 32000):
            _refused(driver, {ch: bad})
        # one bad channel, below its lower limit, refuses a command whose others are fine
        other = (ch + 1) % 5
        _refused(driver, {other: limits[other][0], ch: lo - 1})
        _refused(driver, {ch: lo - 1, other: limits[other][1]})
    st = driver.status()
    assert st.target_cdeg == before.target_cdeg
    assert st.current_cdeg == before.current_cdeg and not st.moving
    # the edges jitter by a couple of microseconds while the UART is busy; a refused target that
    # moved would drift by 5.5 us per 0.5 deg and more
    for ch, us, _t in sim.stop_log():
        assert us == pytest.approx(pulses[ch], abs=3.0), (ch, us)
    assert wait_for(
        lambda: all(abs((sim.pulse_us(c) or 0.0) - pulses[c]) <= 1.0 for c in pulses), 5.0
    ), (_pulses(sim), pulses)


def test_targets_exactly_on_the_limits_are_accepted_and_reached(driver, sim, joint_map):
    limits = joint_map.firmware_limits()
    _reach(driver, sim, {ch: lo for ch, (lo, _) in limits.items()})
    _reach(driver, sim, {ch: hi for ch, (_, hi) in limits.items()})
    # the syringe channel's stroke both ways: full (the soft upper limit) and empty again
    _reach(driver, sim, {4: limits[4][0]})


def test_the_pulses_at_the_hard_limits_are_the_pulse_bounds_and_never_beyond(driver, sim):
    cfgs = {ch: _config(driver, ch) for ch in range(5)}
    for ch, c in cfgs.items():  # the host may open its soft limits up to the hard ones
        driver.request("L", ch, c.hard_lo, c.hard_hi)
    sim.start_log()
    _reach(driver, sim, {ch: c.hard_lo for ch, c in cfgs.items()})
    for ch, c in cfgs.items():
        assert c.hard_lo == 0  # 0 cdeg is the shortest pulse: exactly the minimum width
        assert sim.pulse_us(ch) == pytest.approx(c.pulse_min_us, abs=1.0)
    _reach(driver, sim, {ch: c.hard_hi for ch, c in cfgs.items()})
    for ch, c in cfgs.items():
        us = c.pulse_min_us + (c.pulse_max_us - c.pulse_min_us) * c.hard_hi / 18000
        assert sim.pulse_us(ch) == pytest.approx(us, abs=1.0)
    assert sim.pulse_us(0) == pytest.approx(cfgs[0].pulse_max_us, abs=1.0)  # 180 deg: the max
    log = sim.stop_log()
    assert len(log) > 50
    for ch, us, _t in log:  # every width on the way stayed inside the channel's pulse range
        # (the measured edges jitter by up to 2 us while the UART is busy)
        assert cfgs[ch].pulse_min_us - 3.0 <= us <= cfgs[ch].pulse_max_us + 3.0, (ch, us)
    for ch, c in cfgs.items():  # still one past the hard limits is refused, both sides
        _refused(driver, {ch: c.hard_lo - 1})
        _refused(driver, {ch: c.hard_hi + 1})


def test_soft_limits_set_by_the_host_hold_on_both_sides_and_cannot_pass_the_hard_ones(driver):
    for ch in range(5):
        c = _config(driver, ch)
        lo, hi = c.hard_lo + 1000, c.hard_hi - 1000
        driver.request("L", ch, lo, hi)
        for bad in (lo - 1, hi + 1):
            _refused(driver, {ch: bad})
        assert driver.move({ch: lo}) >= 0 and driver.move({ch: hi}) >= 0
        assert driver.status().target_cdeg[ch] == hi
        for args in ((c.hard_lo - 1, hi), (lo, c.hard_hi + 1), (hi, lo)):
            with pytest.raises(Nack) as e:
                driver.request("L", ch, *args)
            assert e.value.code == "limit", (ch, args)
        back = _config(driver, ch)
        assert (back.lo, back.hi) == (lo, hi)  # a refused L changed nothing
    driver.stop()


@pytest.fixture
def service(router, session, built, tmp_path) -> Iterator[Running]:
    """The arm service on the test's router, driving the firmware in simavr."""
    r = Running(router, session, built, tmp_path)
    try:
        yield r
    finally:
        r.close()


def test_arm_move_over_the_bus_refuses_just_past_either_limit_and_reaches_both(service, session):
    assert service.ctl is not None and service.ctl.driver is not None
    drv = service.ctl.driver
    jm = JointMap.load()
    past = {n: (0.01 if jm.joints[n].type == "revolute" else 0.0003) for n in jm.names}
    before, sent = drv.status(), drv.frames_sent
    for name in jm.names:
        lo, hi = jm.joints[name].effective_limits()
        for q in (lo - past[name], hi + past[name]):
            with pytest.raises(RemoteError) as e:
                call(session, K.arm_move, MoveRequest(joints={name: q}), MoveReply, 10)
            assert e.value.error.code == "out_of_limits", (name, q)
    st = drv.status()
    assert st.target_cdeg == before.target_cdeg and not st.moving
    # the ten refused moves sent no frame to the port (refused before the firmware): only this
    # test's status request and at most a poll of the service's went out
    assert drv.frames_sent - sent <= 3
    for side in (0, 1):
        target = {n: jm.joints[n].effective_limits()[side] for n in jm.names}
        rep = call(session, K.arm_move, MoveRequest(joints=target), MoveReply, 30)
        assert rep.accepted and rep.reached is not None
        for n, q in target.items():
            tol = math.radians(0.02) if jm.joints[n].type == "revolute" else 2e-6
            assert rep.reached[n] == pytest.approx(q, abs=tol), (side, n)


def test_the_syringe_volume_over_the_bus_both_ways(service, session):
    def syringe(action: str, ul: float) -> SyringeReply:
        req = SyringeRequest(action=action, volume_ul=ul)  # type: ignore[arg-type]
        return call(session, K.arm_syringe, req, SyringeReply, 20)

    full = syringe("aspirate", 1000.0)  # exactly the capacity: 20 mm of a 1 ml syringe
    assert full.held_ul == pytest.approx(1000.0, abs=1.0)
    for action in ("aspirate", "dispense"):
        if action == "dispense":
            assert syringe("dispense", 1000.0).held_ul == pytest.approx(0.0, abs=1.0)
        with pytest.raises(RemoteError) as e:
            syringe(action, 6.0)  # past full, then past empty, by more than the 5 uL slack
        assert e.value.error.code == "out_of_limits", action
