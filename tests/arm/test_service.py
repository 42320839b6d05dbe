"""The arm service over real Zenoh, driving the real firmware in simavr."""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from colonypick.schemas.arm import (
    ArmState,
    HomeRequest,
    JointsReply,
    MoveReply,
    MoveRequest,
    StopRequest,
    SyringeReply,
    SyringeRequest,
)
from colonypick.schemas.common import ServiceInfo
from colonypick.schemas.keys import Keys
from colonypick.services.arm.config import ArmConfig
from colonypick.services.arm.service import ArmHandlers, setup
from colonypick.services.arm.simavr import BuildResult, SimArm
from colonypick.services.common.bus import RemoteError, call, zenoh_config
from colonypick.services.common.service import Service, run_service
from tests.arm.conftest import needs_toolchain
from tests.conftest import wait_for, wait_serving

pytestmark = needs_toolchain
K = Keys("local")


class Running:
    """The arm service in a thread, on the test's router, on a sim behind a stable symlink."""

    def __init__(self, router, session: zenoh.Session, built: BuildResult, tmp: Path) -> None:
        self.built = built
        self.link = tmp / "arm.pty"
        self.sim = SimArm(built.elf, built.sim, link=self.link).start()
        self.cfg = ArmConfig(bus=router.client_config(), port=str(self.link))
        self.ready = threading.Event()
        self.svc: Service | None = None
        self.ctl: ArmHandlers | None = None

        def on_ready(svc: Service, ctl: ArmHandlers) -> None:
            self.svc, self.ctl = svc, ctl
            self.ready.set()

        self.thread = threading.Thread(
            target=run_service, args=("arm", self.cfg, setup), kwargs={"ready": on_ready},
            daemon=True,
        )
        self.thread.start()
        assert self.ready.wait(20), "the arm service did not start"
        wait_serving(session, "local", "arm")

    def restart_sim(self) -> None:
        self.sim = SimArm(self.built.elf, self.built.sim, link=self.link).start()

    def close(self) -> None:
        if self.svc is not None:
            self.svc.stop_event.set()
        self.thread.join(timeout=10)
        self.sim.stop()


@pytest.fixture
def arm(router, session, built, tmp_path) -> Iterator[Running]:
    r = Running(router, session, built, tmp_path)
    try:
        yield r
    finally:
        r.close()


def states(session: zenoh.Session, seconds: float) -> list[ArmState]:
    """The arm/state reports of the next `seconds`, and at least one (waited for: a loaded
    machine may publish none in a short window)."""
    got: list[ArmState] = []
    sub = session.declare_subscriber(
        K.arm_state, lambda s: got.append(ArmState.model_validate_json(s.payload.to_bytes()))
    )
    time.sleep(seconds)
    wait_for(lambda: got, timeout=30)
    sub.undeclare()
    return got


def state_where(session: zenoh.Session, pred, what: str, timeout_s: float = 30.0) -> ArmState:
    """The first arm/state from now on for which `pred` holds; fails after the deadline."""
    got: list[ArmState] = []

    def on(sample: zenoh.Sample) -> None:
        st = ArmState.model_validate_json(sample.payload.to_bytes())
        if pred(st):
            got.append(st)

    sub = session.declare_subscriber(K.arm_state, on)
    try:
        assert wait_for(lambda: got, timeout=timeout_s), f"no arm/state {what}"
    finally:
        sub.undeclare()
    return got[0]


def test_move_with_wait_replies_after_the_motion_with_the_joints_reached(arm, session):
    target = {"base_yaw": 0.6, "shoulder_pitch": -0.3, "elbow_pitch": 0.4}
    rep = call(session, K.arm_move, MoveRequest(joints=target), MoveReply, 20)
    assert rep.accepted and rep.reached is not None
    for name, q in target.items():
        assert rep.reached[name] == pytest.approx(q, abs=math.radians(0.02))
    assert rep.servo_deg["base_yaw"] == pytest.approx(90 + math.degrees(0.6), abs=0.01)
    # 34 deg at the firmware's 120 deg/s with 400 deg/s^2: real servo time, not instant
    assert rep.elapsed_s > 0.5
    st = states(session, 0.3)[-1]
    assert st.connected and not st.moving and st.fault is None
    assert st.joints["base_yaw"] == pytest.approx(0.6, abs=1e-3)


def test_duration_stretches_the_move(arm, session):
    rep = call(session, K.arm_move, MoveRequest(joints={"wrist_pitch": 0.2}, duration_s=1.5),
               MoveReply, 20)
    # at least the 1.5 s asked for (the move alone takes 0.4 s); a loaded machine only adds
    assert 1.45 <= rep.elapsed_s < 15


@pytest.mark.parametrize(
    ("payload", "code"),
    [
        ({"joints": {"elbow_pitch": 1.6}}, "out_of_limits"),
        ({"joints": {"base_yaw": 0.2, "syringe_plunger": 0.05}}, "out_of_limits"),
        ({"joints": {"gripper": 0.1}}, "invalid_request"),
        ({"joints": {}}, "invalid_request"),
        ('{"joints": {"base_yaw": NaN}}', "invalid_request"),
        ("not json", "invalid_request"),
    ],
)
def test_bad_moves_get_a_typed_error_and_nothing_moves(arm, session, payload, code):
    before = states(session, 0.2)[-1]
    body = payload if isinstance(payload, str) else json.dumps(payload)
    replies = list(session.get(K.arm_move, payload=body.encode(), timeout=5))
    assert len(replies) == 1 and replies[0].err is not None
    err = json.loads(replies[0].err.payload.to_bytes())
    assert err["code"] == code
    after = states(session, 0.2)[-1]
    assert after.targets == before.targets and not after.moving
    # and the service still serves
    assert call(session, K.arm_move, MoveRequest(joints={"base_yaw": 0.0}), MoveReply, 10).accepted


def test_state_is_published_at_10_hz_or_more_with_every_joint(arm, session):
    got = states(session, 1.0)
    assert len(got) >= 10
    assert set(got[-1].joints) == {
        "base_yaw", "shoulder_pitch", "elbow_pitch", "wrist_pitch", "syringe_plunger"
    }
    assert got[-1].pulse_us == [1500, 1500, 1500, 1500, 1000]


def test_syringe_aspirates_and_dispenses_microlitres(arm, session):
    rep = call(session, K.arm_syringe, SyringeRequest(action="aspirate", volume_ul=150),
               SyringeReply, 20)
    assert rep.held_ul == pytest.approx(150, abs=1.0)
    assert rep.plunger_m == pytest.approx(0.003, abs=2e-5)  # 50 uL per mm of a 1 ml syringe
    with pytest.raises(RemoteError) as e:
        call(session, K.arm_syringe, SyringeRequest(action="dispense", volume_ul=200),
             SyringeReply, 10)
    assert e.value.error.code == "out_of_limits"
    with pytest.raises(RemoteError) as e:
        call(session, K.arm_syringe, SyringeRequest(action="aspirate", volume_ul=900),
             SyringeReply, 10)
    assert e.value.error.code == "out_of_limits"  # 150 + 900 > 1000 uL
    rep = call(session, K.arm_syringe, SyringeRequest(action="dispense", volume_ul=100),
               SyringeReply, 20)
    assert rep.held_ul == pytest.approx(50, abs=1.0)
    # a dispense of more than it holds is refused, even by the 2 uL of one colony's sample
    # (the joint map's 1e-4 m tolerance is 5 uL of plunger: it used to be clamped and "done")
    with pytest.raises(RemoteError) as e:
        call(session, K.arm_syringe, SyringeRequest(action="dispense", volume_ul=52),
             SyringeReply, 10)  # fmt: skip
    assert e.value.error.code == "out_of_limits"
    rep = call(session, K.arm_syringe, SyringeRequest(action="dispense", volume_ul=50),
               SyringeReply, 20)  # fmt: skip
    assert rep.held_ul == pytest.approx(0, abs=0.2)
    with pytest.raises(RemoteError) as e:
        call(session, K.arm_syringe, SyringeRequest(action="dispense", volume_ul=2),
             SyringeReply, 10)  # fmt: skip
    assert e.value.error.code == "out_of_limits" and "holds 0.0" in e.value.error.message


def test_stop_holds_a_move_where_it_is(arm, session):
    # a slow move (6 s), stopped once the firmware reports it under way
    call(session, K.arm_move, MoveRequest(joints={"shoulder_pitch": -1.4}, duration_s=6.0,
         wait=False), MoveReply, 10)  # fmt: skip
    state_where(session, lambda st: st.moving and st.joints["shoulder_pitch"] < -0.2,
                "with the move under way")  # fmt: skip
    rep = call(session, K.arm_stop, StopRequest(), JointsReply, 5)
    assert -1.4 < rep.joints["shoulder_pitch"] < -0.1
    st = states(session, 0.3)[-1]
    assert not st.moving and st.stopped
    assert st.targets["shoulder_pitch"] == pytest.approx(rep.joints["shoulder_pitch"], abs=1e-3)
    home = call(session, K.arm_home, HomeRequest(), JointsReply, 20)
    assert home.joints["shoulder_pitch"] == pytest.approx(0.0, abs=1e-3)
    assert not states(session, 0.3)[-1].stopped  # the next motion releases the stop


def test_info_names_the_port_the_firmware_and_the_limits(arm, session):
    from colonypick.schemas.common import Empty

    info = call(session, K.arm_info, Empty(), ServiceInfo, 5)
    assert info.service == "arm"
    assert info.extra["connected"] and info.extra["firmware"] == "colonypick-arm 1.0.0"
    limits = {lim["joint"]: lim for lim in info.extra["limits"]}
    assert limits["elbow_pitch"]["upper"] == pytest.approx(1.309, abs=1e-4)


def test_a_pulled_cable_mid_move_is_a_device_fault_at_once_and_never_replayed(arm, session):
    result: dict[str, object] = {}

    def long_move() -> None:
        t = time.monotonic()
        try:
            req = MoveRequest(joints={"base_yaw": -1.5}, duration_s=40.0, timeout_s=60.0)
            call(session, K.arm_move, req, MoveReply, 90)
        except RemoteError as exc:
            result["code"] = exc.error.code
        result["t"] = time.monotonic() - t
        result["at"] = time.monotonic()

    mover = threading.Thread(target=long_move, daemon=True)
    mover.start()
    state_where(session, lambda st: st.moving and st.joints["base_yaw"] < -0.05,
                "with the move under way")  # fmt: skip
    arm.sim.kill()
    # at once: the 40 s move had nearly all of it to go, and its call waits up to 90 s
    mover.join(timeout=20)
    assert not mover.is_alive(), "the pulled cable was not noticed"
    assert result["code"] == "device_fault"
    got = states(session, 0.3)
    assert got and not got[-1].connected
    assert (got[-1].fault or "").startswith("device_fault")
    with pytest.raises(RemoteError) as e:
        call(session, K.arm_move, MoveRequest(joints={"base_yaw": 0.1}), MoveReply, 5)
    assert e.value.error.code == "device_fault"
    arm.restart_sim()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        got = states(session, 0.2)
        if got and got[-1].connected:
            break
    assert got[-1].connected and got[-1].fault is None
    # the fresh firmware sits at home: the move that was in flight was not sent again, neither
    # while reconnecting nor after it
    assert got[-1].targets["base_yaw"] == pytest.approx(0.0, abs=1e-3)
    later = states(session, 0.6)
    assert later and all(s.targets["base_yaw"] == pytest.approx(0.0, abs=1e-3) for s in later)
    rep = call(session, K.arm_move, MoveRequest(joints={"base_yaw": 0.3}), MoveReply, 20)
    assert rep.reached is not None
    assert rep.reached["base_yaw"] == pytest.approx(0.3, abs=1e-3)


def test_the_service_starts_its_own_sim_with_backend_sim(router, built, tmp_path):
    # the port names nothing: with backend sim the service must use the sim's own pty
    cfg = ArmConfig(
        bus=router.client_config(), backend="sim", port=str(tmp_path / "no-such-tty"),
        sim_link=tmp_path / "sim.pty",
    )
    ready = threading.Event()
    holder: dict[str, Service | ArmHandlers] = {}

    def on_ready(svc: Service, ctl: ArmHandlers) -> None:
        holder["svc"], holder["ctl"] = svc, ctl
        ready.set()

    t = threading.Thread(
        target=run_service, args=("arm", cfg, setup), kwargs={"ready": on_ready}, daemon=True
    )
    t.start()
    try:
        assert ready.wait(20)
        ctl = holder["ctl"]
        assert isinstance(ctl, ArmHandlers) and ctl.sim is not None
        assert (tmp_path / "sim.pty").is_symlink()
        with zenoh.open(zenoh_config(router.client_config())) as s:
            wait_serving(s, "local", "arm")
            rep = call(s, K.arm_move, MoveRequest(joints={"wrist_pitch": -0.2}), MoveReply, 20)
            assert rep.reached is not None
            assert rep.reached["wrist_pitch"] == pytest.approx(-0.2, abs=1e-3)
            # its sim dies: the service starts a new one and reconnects by itself
            first = ctl.sim
            first.kill()
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline and not (
                ctl.sim is not first and ctl.driver is not None and ctl.driver.connected
            ):
                time.sleep(0.1)
            assert ctl.sim is not first and ctl.sim.alive()
            rep = call(s, K.arm_move, MoveRequest(joints={"wrist_pitch": 0.1}), MoveReply, 20)
            assert rep.reached is not None
            assert rep.reached["wrist_pitch"] == pytest.approx(0.1, abs=1e-3)
        sim_proc = ctl.sim.proc
        assert sim_proc is not None
    finally:
        svc = holder["svc"]
        assert isinstance(svc, Service)
        svc.stop_event.set()
        t.join(timeout=10)
    assert sim_proc.poll() is not None  # the service stopped its sim


def test_a_firmware_reboot_shows_as_a_latched_fault_on_arm_state(arm, session):
    assert states(session, 0.3)[-1].latched_faults == []
    assert arm.ctl is not None and arm.ctl.driver is not None
    arm.ctl.driver.reboot()  # the watchdog resets the Uno, as a brownout or a hang would
    deadline = time.monotonic() + 5
    while "watchdog_reset" not in states(session, 0.2)[-1].latched_faults:
        assert time.monotonic() < deadline, "arm/state never showed the reboot"
