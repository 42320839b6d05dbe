"""The simulated arm of an imperfect rig: the servo plant between the firmware's pulses and the
joints, and the truth the arm service publishes and writes (real firmware in simavr, real Zenoh).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from colonypick.robots import urdf
from colonypick.schemas.arm import (
    ArmState,
    MoveReply,
    MoveRequest,
    SyringeReply,
    SyringeRequest,
)
from colonypick.schemas.keys import Keys
from colonypick.services.arm.config import ArmConfig
from colonypick.services.arm.driver import ArmDriver
from colonypick.services.arm.jointmap import JointMap
from colonypick.services.arm.service import ArmHandlers, setup
from colonypick.services.arm.simavr import BuildResult, RigServos, SimArm
from colonypick.services.common.bus import RemoteError, call
from colonypick.services.common.config import ConfigError, load_config
from colonypick.services.common.service import Service, run_service
from colonypick.sim import rig as R  # noqa: N812 - short, as in the maths
from tests.arm.conftest import needs_toolchain
from tests.conftest import wait_for, wait_serving

K = Keys("local")
NOMINAL = urdf("reference_arm").read_text()
SERVO_NAMES = ("base_yaw", "shoulder_pitch", "elbow_pitch", "wrist_pitch")
TICK_DEG = 0.045
"""The firmware's pulse resolution: Timer1 ticks of 0.5 us over 2000 us for 180 deg."""


def tick_exact(servo_deg: float) -> float:
    """The joint value [rad] whose servo angle is `servo_deg` rounded to whole 1 us pulses.

    0.09 deg is 1 us of pulse: at such an angle the firmware's pulse is exact, so the only
    difference left between the pulse and the firmware's position is the edges' jitter.
    """
    return math.radians(round((servo_deg - 90.0) / 0.09) * 0.09)


class Rigged:
    """The firmware in simavr with a rig's servos, and a driver on it."""

    def __init__(self, built: BuildResult, rig: R.RigErrors) -> None:
        self.map = JointMap.load()
        self.sim = SimArm(built.elf, built.sim, servos=RigServos(rig)).start()
        self.driver = ArmDriver(self.sim.port, limits=self.map.firmware_limits())
        self.driver.connect()

    def move(self, joints: dict[str, float]) -> dict[str, float]:
        """Move, wait until idle and until the servos have settled; the believed joints."""
        self.driver.move(self.map.to_cdeg(joints), 0)
        st = self.driver.wait_idle(self.driver.reply_status_index, 20.0)
        self.sim.servos.settle()  # the harness's clock lines: the last width reaches the plant
        return self.map.from_cdeg(st.current_cdeg)

    def close(self) -> None:
        self.driver.close()
        self.sim.stop()


@pytest.fixture
def realistic() -> R.RigErrors:
    return R.draw_rig("realistic", 7)


@pytest.fixture
def rigged(request, built) -> Iterator[Rigged]:
    r = Rigged(built, request.param)
    try:
        yield r
    finally:
        r.close()


# ---- the plant without the firmware -------------------------------------------------------------
def test_a_one_frame_glitch_is_dropped_and_a_held_width_reaches_the_plant():
    s = RigServos(R.draw_rig("ideal"))
    s.feed(0, 1500.0, 0.00)
    s.tick(0.10)
    assert s.servo_deg("base_yaw") == pytest.approx(90.0)
    s.feed(0, 1501.1, 0.12)  # an edge delayed by an interrupt, for one frame
    s.feed(0, 1500.0, 0.14)
    s.tick(0.30)
    assert s.servo_deg("base_yaw") == pytest.approx(90.0)
    s.feed(0, 1600.0, 0.32)  # a real step: held
    assert s.servo_deg("base_yaw") == pytest.approx(90.0)  # not yet a frame old
    s.tick(0.40)
    assert s.servo_deg("base_yaw") == pytest.approx(9.0 + 90.0)
    # a motion's steps each last one frame and never come back: every one reaches the plant
    for i, us in enumerate((1610.0, 1620.0, 1630.0)):
        s.feed(0, us, 0.42 + 0.02 * i)
    assert s.servo_deg("base_yaw") == pytest.approx((1620.0 - 500) / 2000 * 180)
    # the syringe's channel has its own pulse range (1000..2000 us) and no plant
    s.feed(4, 1500.0)
    assert s.servo_deg("syringe_plunger") == pytest.approx(90.0)
    assert s.true_joints()["syringe_plunger"] == pytest.approx(0.025)


def test_a_reset_starts_the_horns_afresh():
    rig = R.RigErrors(joints={"base_yaw": R.JointError(backlash_deg=2.0)})
    s = RigServos(rig)
    s.feed(0, 1500.0)
    s.feed(0, 1500.0 + 2000 / 180 * 5)  # 5 deg up: the horn lags 1 deg
    assert s.servo_deg("base_yaw") == pytest.approx(94.0)
    s.reset()
    assert s.true_joints() == {}
    s.feed(0, 1500.0 + 2000 / 180 * 5)
    assert s.servo_deg("base_yaw") == pytest.approx(95.0)


# ---- the firmware's pulses through the plant ----------------------------------------------------
@needs_toolchain
@pytest.mark.parametrize("rigged", [R.draw_rig("ideal")], indirect=True)
def test_with_the_ideal_rig_the_true_tip_is_the_believed_tip(rigged):
    nominal = R.Kinematics(NOMINAL)
    target = {
        "base_yaw": tick_exact(103.0),
        "shoulder_pitch": tick_exact(72.0),
        "elbow_pitch": tick_exact(117.0),
        "wrist_pitch": tick_exact(81.0),
    }
    believed = rigged.move(target)
    true = rigged.sim.true_joints()
    for name in SERVO_NAMES:
        # one 16 MHz cycle of edge jitter is 0.0056 deg
        assert math.degrees(true[name] - believed[name]) == pytest.approx(0.0, abs=0.008)
    gap_mm = 1000 * np.linalg.norm(nominal.point(true) - nominal.point(believed))
    # within the edges' jitter of one CPU cycle (at the arm's reach, ~0.03 mm)
    assert gap_mm < 0.05


@needs_toolchain
@pytest.mark.parametrize("rigged", [R.draw_rig("realistic", 7)], indirect=True)
def test_a_realistic_rig_carries_each_servos_zero_and_gain(rigged, realistic):
    target = {"base_yaw": tick_exact(110.0), "elbow_pitch": tick_exact(60.0)}
    rigged.move({"base_yaw": tick_exact(100.0), "elbow_pitch": tick_exact(70.0)})
    believed = rigged.move(target)  # base_yaw comes from below, elbow_pitch from above
    true = rigged.sim.true_joints()
    for name, side in (("base_yaw", -1.0), ("elbow_pitch", +1.0)):
        e = realistic.joint(name)
        b = 90.0 + math.degrees(believed[name])
        horn = b + side * e.backlash_deg / 2  # the deadband lags on the side it came from
        want = 90.0 + (horn - 90.0) * (1.0 + e.gain) + e.zero_deg
        assert 90.0 + math.degrees(true[name]) == pytest.approx(want, abs=0.012), name
        assert abs(want - b) > 0.3  # the drawn errors are not nothing at this angle


@needs_toolchain
@pytest.mark.parametrize("rigged", [R.draw_rig("realistic", 7)], indirect=True)
def test_the_same_target_from_above_and_from_below_differs_by_the_backlash(rigged, realistic):
    q = tick_exact(80.0)
    rigged.move({"shoulder_pitch": q + math.radians(6)})
    from_above = rigged.move({"shoulder_pitch": q})
    t_above = rigged.sim.true_joints()["shoulder_pitch"]
    rigged.move({"shoulder_pitch": q - math.radians(6)})
    from_below = rigged.move({"shoulder_pitch": q})
    t_below = rigged.sim.true_joints()["shoulder_pitch"]
    assert from_above["shoulder_pitch"] == pytest.approx(from_below["shoulder_pitch"], abs=1e-9)
    e = realistic.joint("shoulder_pitch")
    gap = math.degrees(t_above - t_below)
    assert gap == pytest.approx(e.backlash_deg * (1 + e.gain), abs=0.015)
    assert gap > 0.5


# ---- the arm service's truth --------------------------------------------------------------------
class Service_:
    """The arm service with ``backend: sim`` in a thread, on the test's router."""

    def __init__(self, router, session: zenoh.Session, cfg: ArmConfig) -> None:
        self.ready = threading.Event()
        self.svc: Service | None = None
        self.ctl: ArmHandlers | None = None

        def on_ready(svc: Service, ctl: ArmHandlers) -> None:
            self.svc, self.ctl = svc, ctl
            self.ready.set()

        self.thread = threading.Thread(
            target=run_service, args=("arm", cfg, setup), kwargs={"ready": on_ready},
            daemon=True,
        )
        self.thread.start()
        assert self.ready.wait(30), "the arm service did not start"
        wait_serving(session, "local", "arm")

    def close(self) -> None:
        if self.svc is not None:
            self.svc.stop_event.set()
        self.thread.join(timeout=10)


def collect(session: zenoh.Session, key: str, model):
    got: list = []
    sub = session.declare_subscriber(
        key, lambda s: got.append(model.model_validate_json(s.payload.to_bytes()))
    )
    return got, sub


@needs_toolchain
def test_the_sim_arm_publishes_its_truth_and_writes_a_row_at_every_stroke(
    router, session, built, tmp_path, realistic
):
    R.save_rig(realistic, tmp_path / "rig.yaml")
    truth_path = tmp_path / "truth.jsonl"
    cfg = ArmConfig(
        bus=router.client_config(), backend="sim", rig_file=tmp_path / "rig.yaml",
        truth_path=truth_path,
    )
    svc = Service_(router, session, cfg)
    truths, sub = collect(session, R.truth_key("local"), R.SimTruth)
    try:
        target = {"base_yaw": 0.3, "shoulder_pitch": -0.4, "elbow_pitch": 0.5}
        call(session, K.arm_move, MoveRequest(joints=target), MoveReply, 20)
        time.sleep(0.3)
        call(session, K.arm_syringe, SyringeRequest(action="aspirate", volume_ul=50),
             SyringeReply, 20)
        call(session, K.arm_syringe, SyringeRequest(action="dispense", volume_ul=50),
             SyringeReply, 20)
        n = len(truths)
        assert wait_for(lambda: len(truths) > n + 2, timeout=10), "no SimTruth on the bus"
    finally:
        sub.undeclare()
        svc.close()
    last = truths[-1]
    for name, q in target.items():
        assert last.believed[name] == pytest.approx(q, abs=1e-3)
        assert abs(last.joints[name] - last.believed[name]) > math.radians(0.1), name
    world = R.Kinematics(R.true_urdf(NOMINAL, realistic))
    assert last.tip == pytest.approx(tuple(world.point(last.joints)), abs=1e-9)
    believed_tip = R.Kinematics(NOMINAL).point(last.believed)
    assert 1.0 < 1000 * np.linalg.norm(np.asarray(last.tip) - believed_tip) < 30.0
    assert len(last.touches) == 1  # one aspirate, wherever the needle really was
    # the same pose, within the edges' jitter of one CPU cycle (~0.03 mm)
    assert last.touches[0] == pytest.approx(last.tip, abs=1e-4)

    rows = R.read_truth(truth_path)
    assert [r.event for r in rows] == ["aspirate", "dispense"]
    for row in rows:
        assert row.believed["base_yaw"] == pytest.approx(0.3, abs=1e-3)
        # the arm did not move: the same true pose, within the edges' jitter (a cycle or two)
        assert row.true["base_yaw"] == pytest.approx(last.joints["base_yaw"], abs=3e-4)
    assert rows[0].believed["syringe_plunger"] == pytest.approx(0.001, abs=2e-5)  # 50 uL drawn
    assert rows[0].true["syringe_plunger"] == pytest.approx(0.001, abs=2e-5)  # exact actuator


@needs_toolchain
def test_without_a_rig_there_is_no_truth(router, session, built, tmp_path):
    svc = Service_(router, session, ArmConfig(bus=router.client_config(), backend="sim"))
    truths, tsub = collect(session, R.truth_key("local"), R.SimTruth)
    states, ssub = collect(session, K.arm_state, ArmState)
    try:
        assert wait_for(lambda: len(states) > 5, timeout=15)
        call(session, K.arm_syringe, SyringeRequest(action="aspirate", volume_ul=20),
             SyringeReply, 20)
        assert svc.ctl is not None and svc.ctl.rig is None and svc.ctl.sim is not None
        assert svc.ctl.sim.servos is None and svc.ctl.sim.true_joints() == {}
    finally:
        tsub.undeclare()
        ssub.undeclare()
        svc.close()
    assert truths == []
    assert list(tmp_path.iterdir()) == []


# ---- the config -------------------------------------------------------------------------------
def test_a_rig_is_refused_on_real_hardware_and_resolved_against_the_station_file(tmp_path):
    station = tmp_path / "station.yaml"
    station.write_text("arm:\n  backend: serial\n  rig_file: rig.yaml\n")
    with pytest.raises(ConfigError, match=r"rig_file describe the simulated arm.*backend: sim"):
        load_config(ArmConfig, station, "arm")
    station.write_text("arm:\n  backend: sim\n  truth_path: truth.jsonl\n")
    with pytest.raises(ConfigError, match="truth_path needs rig_file"):
        load_config(ArmConfig, station, "arm")
    station.write_text("arm:\n  backend: sim\n  rig_file: rig.yaml\n  truth_path: t.jsonl\n")
    cfg = load_config(ArmConfig, station, "arm")
    assert cfg.rig_file == tmp_path / "rig.yaml" and cfg.truth_path == tmp_path / "t.jsonl"
    assert ArmConfig().rig_file is None and ArmConfig().truth_path is None
    assert ArmConfig().approach_from == "none"  # straight moves unless a station asks
    station.write_text("arm:\n  approach_from: above\n")
    with pytest.raises(ConfigError, match="approach_from"):
        load_config(ArmConfig, station, "arm")
    # its first leg overshoots in joint space: a real arm's descent would drag through the agar
    station.write_text("arm:\n  backend: serial\n  approach_from: below\n")
    with pytest.raises(ConfigError, match="approach_from is for the simulated arm only"):
        load_config(ArmConfig, station, "arm")
    station.write_text("arm:\n  backend: sim\n  approach_from: below\n")
    assert load_config(ArmConfig, station, "arm").approach_from == "below"


def test_the_plant_reads_the_firmwares_channel_table(tmp_path: Path):
    from colonypick.services.arm.simavr import FirmwareError, pulse_ranges

    ranges = pulse_ranges()
    assert ranges[0] == (500.0, 2500.0) and ranges[4] == (1000.0, 2000.0)
    with pytest.raises(FirmwareError, match="channel table"):
        pulse_ranges(tmp_path)


# ---- anti-backlash: every servo arrives from below ---------------------------------------------
@needs_toolchain
def test_approaching_from_below_takes_up_the_backlash(router, session, built, tmp_path, realistic):
    R.save_rig(realistic, tmp_path / "rig.yaml")
    cfg = ArmConfig(
        bus=router.client_config(), backend="sim", rig_file=tmp_path / "rig.yaml",
        approach_from="below",
    )
    svc = Service_(router, session, cfg)
    assert svc.ctl is not None
    ctl = svc.ctl
    q = tick_exact(80.0)

    def arrive(start: float) -> tuple[float, MoveReply]:
        call(session, K.arm_move, MoveRequest(joints={"shoulder_pitch": start}), MoveReply, 20)
        rep = call(session, K.arm_move, MoveRequest(joints={"shoulder_pitch": q}), MoveReply, 20)
        ctl.sim.servos.settle()
        return ctl.true_joints()["shoulder_pitch"], rep

    try:
        t_above, down = arrive(q + math.radians(6))
        t_below, up = arrive(q - math.radians(6))
        with pytest.raises(RemoteError, match="approach_from") as err:
            call(session, K.arm_move, MoveRequest(joints={"elbow_pitch": math.radians(-89.0)}),
                 MoveReply, 20)
        assert err.value.code == "out_of_limits"
        st = ctl.driver.last_status if ctl.driver is not None else None
        assert st is not None and not st.moving  # nothing of the refused move was sent
    finally:
        svc.close()
    for rep in (down, up):
        assert rep.reached is not None
        assert rep.reached["shoulder_pitch"] == pytest.approx(q, abs=math.radians(0.02))
    # without the approach the two differ by the whole play (>0.5 deg: the test above)
    assert math.degrees(t_above - t_below) == pytest.approx(0.0, abs=0.015)
    # the price: a second leg of the margin's 2 deg, and its round trip
    print(f"\napproach from below: {down.elapsed_s:.3f} s down vs {up.elapsed_s:.3f} s up (6 deg)")


@needs_toolchain
def test_the_truth_uses_the_shipped_joint_map_whatever_calibration_the_service_uses(tmp_path):
    # a lab's calibration that says base_yaw's zero is at 92 deg of its servo, on an ideal rig
    jm = JointMap.load()
    cal = jm.model_copy(deep=True)
    cal.joints["base_yaw"] = cal.joints["base_yaw"].model_copy(update={"offset_deg": 92.0})
    cal.save(tmp_path / "cal.yaml")
    R.save_rig(R.draw_rig("ideal"), tmp_path / "rig.yaml")
    cfg = ArmConfig(
        backend="sim", calibration=tmp_path / "cal.yaml", rig_file=tmp_path / "rig.yaml"
    )
    arm = ArmHandlers(cfg)
    arm.start()
    try:
        assert wait_for(lambda: arm.driver is not None and arm.driver.connected, timeout=20)
        rep = arm.move(MoveRequest(joints={"base_yaw": 0.2}))
        arm.sim.servos.settle()
        true = arm.true_joints()
    finally:
        arm.close()
    assert rep.reached is not None and rep.reached["base_yaw"] == pytest.approx(0.2, abs=1e-3)
    assert rep.servo_deg["base_yaw"] == pytest.approx(92.0 + math.degrees(0.2), abs=0.01)
    # the horn is where the pulse says; the shipped map (zero at 90 deg) makes that 2 deg more
    want = 0.2 + math.radians(2.0)
    assert true["base_yaw"] == pytest.approx(want, abs=math.radians(0.03))


PLAY = R.RigErrors(joints={"shoulder_pitch": R.JointError(backlash_deg=1.2)})


@needs_toolchain
@pytest.mark.parametrize("rigged", [PLAY], indirect=True)
def test_a_reboot_of_the_firmware_starts_the_servos_afresh(rigged):
    q = tick_exact(100.0)
    believed = rigged.move({"shoulder_pitch": q})  # up from 90: the horn lags 0.6 deg below
    lagging = rigged.sim.true_joints()["shoulder_pitch"]
    assert math.degrees(believed["shoulder_pitch"] - lagging) == pytest.approx(0.6, abs=0.01)
    rigged.sim.reboot_servos()  # what the arm service does when the firmware's banner says reset
    fresh = rigged.sim.true_joints()["shoulder_pitch"]
    assert math.degrees(fresh - believed["shoulder_pitch"]) == pytest.approx(0.0, abs=0.01)


def test_a_glitch_not_yet_come_back_never_reaches_the_plant_however_late_the_truth_is_read():
    """Only simulated time commits a width: a one-frame glitch pending when the truth is read
    (simavr behind wall time on a loaded host) is dropped when its return comes."""
    rig = R.RigErrors(joints={"shoulder_pitch": R.JointError(backlash_deg=1.0)})
    servos = RigServos(rig)
    ch = servos.map.joints["shoulder_pitch"].channel
    servos.feed(ch, 1400.0, t=0.0)
    servos.tick(0.1)
    servos.feed(ch, 1500.0, t=0.1)  # up to 90 deg: the horn lags at the bottom of its play
    servos.tick(0.2)
    before = servos.servo_deg("shoulder_pitch")
    assert before == pytest.approx(89.5)
    servos.feed(ch, 1501.0, t=0.22)  # one frame 1 us wider (0.09 deg): would push it up for good
    time.sleep(0.05)  # wall time passes, simulated time does not
    servos.true_joints()
    servos.feed(ch, 1500.0, t=0.24)  # back: it was jitter
    servos.tick(0.4)
    assert servos.servo_deg("shoulder_pitch") == before
