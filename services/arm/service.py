"""`colonypick serve arm`: the one process that opens the arm's serial port.

Endpoints: ``arm/move``, ``arm/syringe``, ``arm/home``, ``arm/stop`` (and ``arm/info`` through
`run_service`), publisher ``arm/state`` at ``state_hz`` from the firmware's status reports.

Every target goes through the joint map's checks before anything is written to the port; the
firmware checks it again against its own limits. A lost link answers ``device_fault`` at once
(a move waiting for its motion included), the service reconnects in the background, and a move
that was in flight is never sent again; the fault keeps why the link went (a pulled cable) while
it reconnects. ``arm/state.booted_s`` changes at every connection and firmware reset (opening an
Uno's port reboots it), so a client can tell its syringe volume is the boot's. With
``backend: sim`` (``--sim``) the service builds the firmware and runs it in simavr itself, and
restarts it if it dies.

With a ``rig_file`` (sim only: docs/architecture.md, The imperfect rig) the simulated servos carry
the rig's errors: every pulse the firmware emits goes through the rig's servo plant, and the
service publishes `SimTruth` (true and believed joints, the true tip, the true tip at every
aspirate so far) on ``colonypick/<station>/sim/truth`` with every ``arm/state``, and appends a
`TruthRow` to ``truth_path`` at every syringe stroke. No decision of the service reads the truth.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import threading
import time
from typing import Any

from colonypick.schemas.arm import (
    ArmInfo,
    ArmState,
    ChannelLimit,
    HomeRequest,
    JointsReply,
    MoveReply,
    MoveRequest,
    StopRequest,
    SyringeReply,
    SyringeRequest,
)
from colonypick.services.arm.config import ArmConfig
from colonypick.services.arm.driver import (
    ArmDriver,
    FirmwareReset,
    LinkDown,
    LinkError,
    LinkTimeout,
    Nack,
)
from colonypick.services.arm.jointmap import JointMap, JointMapError
from colonypick.services.arm.protocol import ProtocolError
from colonypick.services.arm.simavr import FirmwareError, RigServos, SimArm, build, pulse_ranges
from colonypick.services.common import bus
from colonypick.services.common.args import bus_overrides
from colonypick.services.common.bus import ServiceError
from colonypick.services.common.config import load_config
from colonypick.services.common.service import Service, run_service
from colonypick.sim import rig as rigmod

log = logging.getLogger(__name__)

SYRINGE_SLACK_UL = 0.2
"""How far past empty or full [uL] a stroke may go (rounding of the plunger's position)."""

MAX_DURATION_S = 600.0
"""The longest move duration the firmware takes (``M`` accepts 0..600000 ms)."""


class ArmHandlers:
    """The arm service without the bus: joint map + driver + syringe bookkeeping.

    Handlers take and return the `colonypick.schemas.arm` models and raise `ServiceError` with a
    typed code.
    """

    def __init__(self, cfg: ArmConfig, joint_map: JointMap | None = None) -> None:
        self.cfg = cfg
        self.map = joint_map or JointMap.load(cfg.calibration)
        if cfg.syringe_joint not in self.map.joints:
            raise ValueError(f"syringe joint {cfg.syringe_joint!r} is not in the joint map")
        self.sim: SimArm | None = None
        self.port = cfg.port
        self.driver: ArmDriver | None = None
        self._motion = threading.Lock()
        self._stop = threading.Event()
        self._supervisor: threading.Thread | None = None
        self.last_fault: str | None = "not connected"
        self._lost: str | None = None  # why the link went down, until it is back
        self._stops = 0  # arm/stop calls so far (a stop between two legs holds the last one)
        # the imperfect rig (sim only): the true arm's kinematics and the true tip at aspirates
        self.rig: rigmod.RigErrors | None = None
        self._world: rigmod.Kinematics | None = None
        self._world_lock = threading.Lock()  # yourdfpy keeps one configuration
        self.touches: list[rigmod.Vec3] = []
        if cfg.rig_file is not None and cfg.backend == "sim":
            self.rig = rigmod.load_rig(cfg.rig_file)
            self._world = rigmod.true_kinematics(self.rig)

    # ---- life cycle ----
    def start(self) -> None:
        """Start the sim (backend `sim`), connect (or keep retrying in the background)."""
        if self.cfg.backend == "sim":
            self._start_sim()
        self.driver = ArmDriver(
            self.port,
            baudrate=self.cfg.baudrate,
            reply_timeout_s=self.cfg.reply_timeout_s,
            retries=self.cfg.retries,
            stream_hz=self.cfg.stream_hz,
            limits=self.map.firmware_limits(),
            silence_timeout_ms=self.cfg.silence_timeout_ms,
        )
        self.driver.on_disconnect.append(self._on_disconnect)
        self.driver.on_reset.append(self._on_reset)
        self._try_connect()
        self._supervisor = threading.Thread(target=self._supervise, name="arm-link", daemon=True)
        self._supervisor.start()

    def _start_sim(self) -> None:
        try:
            res = build(with_sim=True, directory=self.cfg.firmware_dir)
        except FirmwareError as exc:
            raise RuntimeError(f"cannot build the firmware for the sim: {exc}") from exc
        log.info("firmware built: %s", res.summary())
        servos = None
        if self.rig is not None:
            # the physical servo-to-joint relation: the shipped joint map, not the calibrated one
            servos = RigServos(self.rig, ranges=pulse_ranges(self.cfg.firmware_dir))
        self.sim = SimArm(res.elf, res.sim, link=self.cfg.sim_link, servos=servos).start()
        self.port = self.sim.port
        if self.driver is not None:
            self.driver.url = self.port

    def _speeds(self) -> dict[int, tuple[int, int]]:
        if self.cfg.speed_scale >= 1.0 or self.driver is None:
            return {}
        s = self.cfg.speed_scale
        return {
            c.channel: (max(100, int(c.vmax_cdeg_s * s)), max(100, int(c.amax_cdeg_s2 * s)))
            for c in self.driver.channels
        }

    def _try_connect(self) -> bool:
        assert self.driver is not None
        try:
            self.driver.connect(timeout_s=self.cfg.connect_timeout_s)
            if self.cfg.speed_scale < 1.0 and not self.driver.speeds:
                self.driver.speeds = self._speeds()
                self.driver.apply_settings()
            st = self.driver.status()
            if st.fault_names():
                log.warning("firmware reports %s (cleared)", ", ".join(st.fault_names()))
                self.driver.clear_faults()
        except (LinkError, ProtocolError) as exc:  # ProtocolError: something else answers
            # why the link went (a pulled cable) stays in the fault, beside the reconnect's news
            why = f"{self._lost}; reconnecting: {exc}" if self._lost else str(exc)
            self.last_fault = f"device_fault: {why}"
            log.warning("arm not connected: %s", exc)
            return False
        self.last_fault = None
        self._lost = None
        return True

    def _on_disconnect(self, reason: str) -> None:
        self._lost = reason
        self.last_fault = f"device_fault: {reason}"

    def _on_reset(self, banner: object) -> None:
        log.warning("firmware reset: %s", banner)
        if self.sim is not None:
            self.sim.reboot_servos()

    def _supervise(self) -> None:
        while not self._stop.wait(self.cfg.reconnect_interval_s):
            try:
                self._supervise_once()
            except Exception:  # the reconnecting thread must outlive any surprise
                log.exception("arm link supervisor")

    def _supervise_once(self) -> None:
        """One look at the link: restart a dead sim, reconnect, check a silent stream."""
        assert self.driver is not None
        d = self.driver
        if self.sim is not None and not self.sim.alive():
            log.error("the simulated arm died; restarting it")
            try:
                self.sim.stop()
                self._start_sim()
            except (FirmwareError, RuntimeError) as exc:
                log.error("sim restart failed: %s", exc)
                return
        if not d.connected:
            if self._try_connect():
                log.info("arm link back on %s", self.port)
            return
        if d.last_status_age_s > self.cfg.stale_status_s:
            # no stream: the firmware rebooted with its banner lost, or the link is stuck
            try:
                d.apply_settings()
            except LinkError as exc:
                log.warning("arm link stale: %s", exc)
                d.close()
                self.last_fault = f"device_fault: {exc}"

    def close(self) -> None:
        """Stop the supervisor, close the port, stop the sim."""
        self._stop.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout=3)
        if self.driver is not None:
            self.driver.close()
        if self.sim is not None:
            self.sim.stop()

    # ---- helpers ----
    def _driver(self) -> ArmDriver:
        d = self.driver
        if d is None or not d.connected:
            reason = self.last_fault or "the arm is not connected"
            raise ServiceError("device_fault", reason, {"port": self.port})
        return d

    def _fault(self, exc: LinkError, what: str) -> ServiceError:
        if isinstance(exc, Nack):
            if exc.code == "limit":
                return ServiceError("out_of_limits", f"{what}: the firmware refused: {exc}")
            return ServiceError("internal", f"{what}: {exc}")
        if isinstance(exc, FirmwareReset):
            return ServiceError("device_fault", f"{what}: the firmware reset mid-command")
        if isinstance(exc, LinkTimeout | LinkDown):
            return ServiceError("device_fault", f"{what}: {exc}", {"port": self.port})
        return ServiceError("device_fault", f"{what}: {exc}")

    def _joints_now(self) -> dict[str, float]:
        st = self.driver.last_status if self.driver is not None else None
        return self.map.from_cdeg(st.current_cdeg) if st is not None else {}

    def _move(
        self, joints: dict[str, float], duration_s: float | None, wait: bool, timeout_s: float
    ) -> tuple[dict[int, int], dict[str, float] | None, float]:
        t0 = time.monotonic()
        try:
            targets = self.map.to_cdeg(joints)
        except JointMapError as exc:
            raise ServiceError(exc.code, str(exc), exc.details) from exc  # type: ignore[arg-type]
        if duration_s is not None and not (0.0 <= duration_s <= MAX_DURATION_S):
            raise ServiceError(
                "invalid_request",
                f"duration_s = {duration_s} s: a move takes 0..{MAX_DURATION_S:.0f} s",
                {"duration_s": duration_s},
            )
        if wait and duration_s is not None and duration_s > timeout_s:
            raise ServiceError(
                "invalid_request",
                f"duration_s = {duration_s} s is longer than timeout_s = {timeout_s} s",
                {"duration_s": duration_s, "timeout_s": timeout_s},
            )
        d = self._driver()
        if not self._motion.acquire(blocking=False):
            raise ServiceError("busy", "another motion is in progress")
        try:
            resets = d.resets
            try:
                d.move(targets, round((duration_s or 0.0) * 1000))
                index = d.reply_status_index
                if not wait:
                    return targets, None, time.monotonic() - t0
            except LinkError as exc:
                raise self._fault(exc, "move") from exc
            try:
                st = d.wait_idle(index, timeout_s)
            except LinkTimeout as exc:
                # the caller gets an error: do not leave the arm moving where it does not know
                stopped = False
                with contextlib.suppress(LinkError):
                    d.stop()
                    stopped = True
                raise ServiceError(
                    "device_fault",
                    f"move: {exc} (timeout_s = {timeout_s} s); "
                    + ("the arm was stopped" if stopped else "stopping it failed too"),
                    {"port": self.port, "timeout_s": timeout_s, "stopped": stopped},
                ) from exc
            except LinkError as exc:
                raise self._fault(exc, "move") from exc
            if d.resets != resets:
                raise ServiceError("device_fault", "the firmware reset during the move")
            return targets, self.map.from_cdeg(st.current_cdeg), time.monotonic() - t0
        finally:
            self._motion.release()

    # ---- handlers ----
    def approach(self, joints: dict[str, float]) -> dict[str, float] | None:
        """The first leg of an anti-backlash move to `joints` (``approach_from: below``).

        Every servo joint of `joints` whose servo angle would fall (from where the firmware is
        taking it now) is sent `backlash_margin_deg` below its target, the others straight to
        theirs; None when no joint would arrive turning down (or the option is off). The syringe
        is never approached: it has no play to take up.
        """
        if self.cfg.approach_from == "none" or self.driver is None:
            return None
        st = self.driver.last_status
        if st is None:
            return None
        margin = self.cfg.backlash_margin_deg
        pre = dict(joints)
        down = False
        for name, q in joints.items():
            cal = self.map.joints.get(name)
            if cal is None or name == self.cfg.syringe_joint or cal.channel >= len(st.target_cdeg):
                continue  # an unknown joint is refused by the move itself
            now_deg = st.target_cdeg[cal.channel] / 100.0
            to_deg = cal.to_servo(q)
            if to_deg < now_deg - 0.005:
                pre[name] = cal.from_servo(to_deg - margin)
                down = True
        return pre if down else None

    def move(self, req: MoveRequest) -> MoveReply:
        """arm/move: check, send, and (with ``wait``) reply with the joints as reached.

        With ``approach_from: below`` a move on which a servo would arrive turning down is made
        in two legs (`approach`): the first (with the request's duration) waited for, the last
        (the margin) as fast as the firmware goes; both are checked before either is sent. An
        arm/stop during the first leg holds the arm there, the last leg is not sent, and the reply
        says where it was held.
        """
        t0 = time.monotonic()
        pre = self.approach(req.joints)
        if pre is not None:
            legs = (
                (req.joints, ""),
                (pre, f" (the approach from {self.cfg.backlash_margin_deg:g} deg below the "
                      "target: approach_from)"),
            )  # fmt: skip
            for leg, why in legs:
                try:
                    self.map.check(leg)
                except JointMapError as exc:
                    code = exc.code
                    msg = f"{exc}{why}"
                    raise ServiceError(code, msg, exc.details) from exc  # type: ignore[arg-type]
            stops = self._stops
            targets, reached, _ = self._move(pre, req.duration_s, True, req.timeout_s)
            st = self.driver.last_status if self.driver is not None else None
            # a stop during the first leg, or after it ended and before the last is sent
            stopped = (st is not None and st.stopped) or self._stops != stops
            if not stopped:  # held by arm/stop on the way: the last leg is not sent
                # the last leg is the margin's: as fast as the firmware goes
                targets, reached, _ = self._move(req.joints, None, req.wait, req.timeout_s)
            elapsed = time.monotonic() - t0
        else:
            targets, reached, elapsed = self._move(
                req.joints, req.duration_s, req.wait, req.timeout_s
            )
        servo = {self.map.by_channel(ch): c / 100.0 for ch, c in targets.items()}
        commanded = {n: self.map.joints[n].from_servo(deg) for n, deg in servo.items()}
        return MoveReply(
            accepted=True, commanded=commanded, servo_deg=servo, reached=reached, elapsed_s=elapsed
        )

    def held_ul(self, plunger_m: float | None = None) -> float:
        """Volume in the syringe [uL] for a plunger position [m] (default: as last reported)."""
        if plunger_m is None:
            plunger_m = self._joints_now().get(self.cfg.syringe_joint, 0.0)
        lower = self.map.joints[self.cfg.syringe_joint].lower
        return max(0.0, (plunger_m - lower) * self.cfg.ul_per_m())

    def syringe(self, req: SyringeRequest) -> SyringeReply:
        """arm/syringe: aspirate or dispense ``volume_ul`` by moving the plunger."""
        d = self._driver()
        name = self.cfg.syringe_joint
        cal = self.map.joints[name]
        # from where the plunger is going (asked now, not from the last streamed report), not
        # where it is: an aspirate right after one without wait must count what is being drawn
        try:
            st = d.status()
        except LinkError as exc:
            raise self._fault(exc, "syringe") from exc
        now = self.map.from_cdeg(st.target_cdeg).get(name, cal.lower)
        delta = req.volume_ul / self.cfg.ul_per_m()
        target = now + delta if req.action == "aspirate" else now - delta
        lo, hi = cal.effective_limits()
        # the slack is a volume, not the joint map's angle tolerance (1e-4 m of plunger is 5 uL:
        # a 2 uL dispense from an empty syringe was clamped to nothing and answered as done)
        # ...and at least one centidegree of the plunger's servo (a coarse plunger rounds more)
        slack = max(SYRINGE_SLACK_UL / self.cfg.ul_per_m(), 0.01 / cal.scale)
        if target > hi + slack:
            raise ServiceError(
                "out_of_limits",
                f"aspirating {req.volume_ul:.1f} uL would overfill the syringe "
                f"(holds {self.held_ul(now):.1f} of {self.held_ul(hi):.1f} uL)",
                {"held_ul": self.held_ul(now), "capacity_ul": self.held_ul(hi)},
            )
        if target < lo - slack:
            raise ServiceError(
                "out_of_limits",
                f"cannot dispense {req.volume_ul:.1f} uL: "
                f"the syringe holds {self.held_ul(now):.1f}",
                {"held_ul": self.held_ul(now)},
            )
        target = min(max(target, lo), hi)
        _, reached, elapsed = self._move({name: target}, None, req.wait, req.timeout_s)
        if self.rig is not None:
            self._record_stroke(req.action)
        plunger = (reached or {}).get(name, target)
        return SyringeReply(plunger_m=plunger, held_ul=self.held_ul(plunger), elapsed_s=elapsed)

    def home(self, req: HomeRequest) -> JointsReply:
        """arm/home: every joint to its home position.

        Home is the recovery a person asks for (a fault's resume, the CLI): a host-silence stop
        that the driver left latched beside another fault is cleared here, the others named in
        the log, or the firmware would refuse the homing itself.
        """
        d = self._driver()
        st = d.last_status
        if st is not None and st.host_silent and len(st.fault_names()) > 1:
            log.warning("homing clears the latched faults %s", ", ".join(st.fault_names()))
            try:
                d.clear_faults()
            except LinkError as exc:
                raise self._fault(exc, "home") from exc
        _, reached, _ = self._move(self.map.home(), None, req.wait, req.timeout_s)
        return JointsReply(joints=reached if reached is not None else self.map.home())

    def stop(self, _req: StopRequest) -> JointsReply:
        """arm/stop: hold every joint where it is, at once."""
        d = self._driver()
        self._stops += 1  # before S: a two-leg move that has not sent its last leg yet sees it
        try:
            st = d.stop()
        except LinkError as exc:
            raise self._fault(exc, "stop") from exc
        return JointsReply(joints=self.map.from_cdeg(st.current_cdeg))

    def state(self) -> ArmState:
        """The `ArmState` to publish now."""
        d = self.driver
        st = d.last_status if d is not None else None
        connected = d is not None and d.connected
        fault = None if connected else (self.last_fault or "device_fault: not connected")
        if st is None:
            return ArmState(
                stamp=time.time(), connected=connected, joints={}, targets={}, moving=False,
                fault=fault,
            )
        pulses: list[int] = []
        if d is not None and d.channels:
            pulses = [
                round(c.pulse_us(st.current_cdeg[c.channel]))
                for c in d.channels
                if c.channel < len(st.current_cdeg)
            ]
        joints = self.map.from_cdeg(st.current_cdeg)
        return ArmState(
            stamp=time.time(),
            connected=connected,
            joints=joints,
            targets=self.map.from_cdeg(st.target_cdeg),
            moving=st.moving and connected,
            fault=fault,
            pulse_us=pulses,
            held_ul=self.held_ul(joints.get(self.cfg.syringe_joint)),
            stopped=st.stopped,
            latched_faults=st.fault_names(),
            booted_s=d.booted_s if d is not None else None,
        )

    # ---- the simulated world's truth (a rig only) ----
    def true_joints(self) -> dict[str, float]:
        """Where the simulated joints really are [rad, m] ({} without a rig or a pulse yet)."""
        return self.sim.true_joints() if self.sim is not None else {}

    def true_tip(self, joints: dict[str, float]) -> rigmod.Vec3 | None:
        """The true needle tip in base [m] at true `joints` (None without every servo joint)."""
        if self._world is None or not all(j in joints for j in rigmod.SERVO_JOINTS):
            return None
        with self._world_lock:
            p = self._world.point(joints, "syringe_tip")
        return (float(p[0]), float(p[1]), float(p[2]))

    def _record_stroke(self, action: str) -> None:
        """A syringe stroke: keep the true tip of an aspirate, append a truth row."""
        if self.sim is not None and self.sim.servos is not None:
            self.sim.servos.settle()  # the plunger's last width, fed as a position
        true = self.true_joints()
        if action == "aspirate":
            tip = self.true_tip(true)
            if tip is not None:
                self.touches.append(tip)
        if self.cfg.truth_path is not None:
            row = rigmod.TruthRow(
                wall=time.time(),
                event="aspirate" if action == "aspirate" else "dispense",
                believed=self._joints_now(),
                true=true,
            )
            rigmod.append_truth(self.cfg.truth_path, row)

    def truth(self, state: ArmState) -> rigmod.SimTruth:
        """The `SimTruth` published beside `state` (believed = its joints)."""
        true = self.true_joints()
        return rigmod.SimTruth(
            stamp=state.stamp,
            joints=true,
            believed=dict(state.joints),
            tip=self.true_tip(true),
            touches=list(self.touches),
        )

    def info(self) -> ArmInfo:
        """Details for ``arm/info``."""
        limits = []
        for name in self.map.names:
            cal = self.map.joints[name]
            lo, hi = cal.effective_limits()
            limits.append(ChannelLimit(joint=name, channel=cal.channel, lower=lo, upper=hi))
        d = self.driver
        return ArmInfo(
            port=self.port,
            connected=d is not None and d.connected,
            firmware=d.firmware if d is not None else None,
            limits=limits,
        )


def load(args: argparse.Namespace) -> ArmConfig:
    """The `ArmConfig` from ``--config``, the environment and the command line."""
    overrides: dict[str, Any] = bus_overrides(args)
    if getattr(args, "sim", False):
        overrides["backend"] = "sim"
    if getattr(args, "port", None):
        overrides["port"] = args.port
    return load_config(ArmConfig, getattr(args, "config", None), "arm", overrides)


def setup(svc: Service, cfg: ArmConfig) -> ArmHandlers:
    """Connect the arm (or start its sim) and declare its endpoints and the arm/state stream."""
    arm = ArmHandlers(cfg)
    svc.on_close(arm.close)
    arm.start()
    svc.answer("move", arm.move)
    svc.answer("syringe", arm.syringe)
    svc.answer("home", arm.home)
    # a stop must not wait behind a move, nor find its queue full of other callers' stops
    svc.answer("stop", arm.stop, workers=2, queue_depth=64)
    svc.info_extra = lambda: arm.info().model_dump(mode="json")
    produce = arm.state
    if arm.rig is not None:
        truth_pub = svc.publisher(rigmod.truth_key(svc.station))

        def produce() -> ArmState:
            st = arm.state()
            bus.publish(truth_pub, arm.truth(st))
            return st

    svc.publish_every("state", 1.0 / cfg.state_hz, produce)
    return arm


def main(args: argparse.Namespace) -> int:
    """Entry point of `colonypick serve arm [--sim]`."""
    return run_service("arm", load(args), setup)
