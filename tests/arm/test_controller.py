"""The arm service's handlers without the bus, on the real firmware in simavr."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator

import pytest

from colonypick.schemas.arm import HomeRequest, MoveRequest, SyringeRequest
from colonypick.services.arm.config import ArmConfig
from colonypick.services.arm.driver import ArmDriver
from colonypick.services.arm.service import ArmHandlers
from colonypick.services.arm.simavr import SimArm
from colonypick.services.common.bus import ServiceError
from tests.arm.conftest import needs_toolchain
from tests.conftest import wait_for

pytestmark = needs_toolchain


def _moving(drv: ArmDriver, channel: int) -> bool:
    """Whether the newest status shows ``channel`` moving away from where it was told to go."""
    st = drv.last_status
    return st is not None and st.moving and st.current_cdeg[channel] != st.target_cdeg[channel]


@pytest.fixture
def slow(sim: SimArm) -> Iterator[ArmHandlers]:
    ctl = ArmHandlers(ArmConfig(port=sim.port, speed_scale=0.5))
    ctl.start()
    try:
        yield ctl
    finally:
        ctl.close()


def test_speed_scale_slows_every_channel_in_the_firmware(slow: ArmHandlers):
    assert slow.driver is not None
    assert [c.vmax_cdeg_s for c in slow.driver.channels] == [6000, 6000, 6000, 6000, 3600]
    rep = slow.move(MoveRequest(joints={"base_yaw": -1.2}))  # 68.8 deg at 60 deg/s
    assert rep.elapsed_s > 68.8 / 60


def test_a_firmware_reset_during_a_move_is_a_device_fault(slow: ArmHandlers):
    assert slow.driver is not None
    drv = slow.driver

    def reboot_once_moving() -> None:
        # reboot once the move is under way (waited for, not slept: on a loaded machine a fixed
        # delay may fall before the move or after it)
        if wait_for(lambda: _moving(drv, 1), timeout=10, interval=0.01):
            drv.reboot()

    rebooter = threading.Thread(target=reboot_once_moving)
    rebooter.start()
    with pytest.raises(ServiceError) as e:
        slow.move(MoveRequest(joints={"shoulder_pitch": 1.2}))
    rebooter.join(timeout=15)
    assert e.value.code == "device_fault"
    # the service keeps serving: its settings were restored after the banner
    assert wait_for(lambda: drv.channels[0].vmax_cdeg_s == 6000, timeout=10)
    home = slow.home(HomeRequest())
    assert home.joints["shoulder_pitch"] == pytest.approx(0.0, abs=1e-3)


def test_busy_while_another_motion_waits(slow: ArmHandlers):
    assert slow.driver is not None
    drv = slow.driver
    first: list[object] = []
    t = threading.Thread(
        target=lambda: first.append(slow.move(MoveRequest(joints={"wrist_pitch": 1.0})))
    )
    t.start()
    # the first motion is under way (the arm moves towards it), not a fixed time later
    assert wait_for(lambda: _moving(drv, 3), timeout=10, interval=0.01)
    with pytest.raises(ServiceError) as e:
        slow.move(MoveRequest(joints={"wrist_pitch": -1.0}))
    assert e.value.code == "busy"
    t.join(timeout=15)
    assert len(first) == 1 and first[0].accepted  # type: ignore[attr-defined]
    assert drv.status().target_cdeg[3] == 9000 + round(math.degrees(1.0) * 100)


@pytest.mark.parametrize(
    ("req", "code"),
    [
        (MoveRequest(joints={"elbow_pitch": 1.6}), "out_of_limits"),
        (MoveRequest(joints={"base_yaw": 0.2, "gripper": 0.0}), "invalid_request"),
        # the firmware takes 0..600 s: refused here, not by a nack from the port (the schema
        # refuses these too; built unvalidated, they test the handler's own check)
        (MoveRequest.model_construct(joints={"base_yaw": 0.2}, duration_s=1e9, wait=False),
         "invalid_request"),
        (MoveRequest.model_construct(joints={"base_yaw": 0.2}, duration_s=float("inf")),
         "invalid_request"),
        # it could only ever time out, with the arm still moving
        (MoveRequest(joints={"base_yaw": 0.2}, duration_s=5.0, timeout_s=1.0), "invalid_request"),
    ],
)
def test_bad_moves_are_refused_before_anything_reaches_the_port(slow: ArmHandlers, req, code):
    assert slow.driver is not None
    sent = slow.driver.frames_sent
    with pytest.raises(ServiceError) as e:
        slow.move(req)
    assert e.value.code == code
    assert slow.driver.frames_sent == sent
    assert slow.move(MoveRequest(joints={"base_yaw": 0.05})).accepted  # and it still serves


def test_a_move_that_outlasts_its_timeout_is_stopped_not_left_running(slow: ArmHandlers):
    assert slow.driver is not None
    with pytest.raises(ServiceError) as e:
        slow.move(MoveRequest(joints={"base_yaw": -1.5}, timeout_s=0.4))  # 86 deg at 60 deg/s
    assert e.value.code == "device_fault" and "stopped" in str(e.value)
    drv = slow.driver
    assert wait_for(lambda: not drv.status().moving, timeout=10)
    st = drv.status()
    assert not st.moving and st.stopped
    assert 1000 < st.current_cdeg[0] < 8500 and st.target_cdeg[0] == st.current_cdeg[0]


def test_the_syringe_counts_from_where_the_plunger_is_going(slow: ArmHandlers):
    slow.syringe(SyringeRequest(action="aspirate", volume_ul=600, wait=False))
    # the plunger has barely moved: counting from its position would let this overfill
    with pytest.raises(ServiceError) as e:
        slow.syringe(SyringeRequest(action="aspirate", volume_ul=500))
    assert e.value.code == "out_of_limits"
    rep = slow.syringe(SyringeRequest(action="dispense", volume_ul=200))
    assert rep.held_ul == pytest.approx(400, abs=1.0)
