"""`colonypick arm selftest`: the link, the limits and the pulses, checked end to end.

Handshake, round-trip latency (pings), every channel to several angles and back (reached position
from the firmware; in the sim also the measured pulse against the pulse the joint map predicts),
out-of-limit commands refused (by the joint map, by the firmware's soft limits and by its hard
limits), garbage, a bad checksum, an over-long line and an unknown command refused, with nothing
moving. The figures come back as one dict (`run`), printed as JSON by the CLI.
"""

from __future__ import annotations

import logging
import statistics
import time
from typing import Any

from colonypick.services.arm import protocol
from colonypick.services.arm.driver import ArmDriver, LinkError, Nack
from colonypick.services.arm.jointmap import JointMap, JointMapError
from colonypick.services.arm.simavr import FirmwareError, SimArm, build

log = logging.getLogger(__name__)

RTT_LIMIT_MS = 10.0
"""Pass mark of the round-trip median [ms]."""
PULSE_LIMIT_US = 10.0
"""Pass mark of the pulse error [us] (about 1 degree)."""
FRACTIONS = (0.2, 0.5, 0.85)
"""Where in each joint's range the channel test goes (then home)."""


def _refused(fn: Any) -> bool:
    try:
        fn()
    except (Nack, JointMapError):
        return True
    return False


def run(
    port: str | None = None,
    sim: bool = False,
    joint_map: JointMap | None = None,
    pings: int = 50,
    move_timeout_s: float = 15.0,
) -> dict[str, Any]:
    """Run the self-test on ``port`` or (``sim``) on the firmware in simavr; returns the figures.

    Keys: firmware_flash_bytes, firmware_ram_bytes (None when it cannot be built here),
    roundtrip_ms_median, pulse_error_us_max (sim only, else None), out_of_limit_rejected,
    bad_frames_rejected, passed, plus handshake, roundtrip_ms_max, channels_ok and errors.
    """
    jm = joint_map or JointMap.load()
    result: dict[str, Any] = {
        "firmware_flash_bytes": None,
        "firmware_ram_bytes": None,
        "handshake": False,
        "roundtrip_ms_median": None,
        "roundtrip_ms_max": None,
        "pulse_error_us_max": None,
        "channels_ok": False,
        "out_of_limit_rejected": False,
        "bad_frames_rejected": False,
        "passed": False,
        "errors": [],
    }
    simarm: SimArm | None = None
    try:
        built = build(with_sim=sim)
        result["firmware_flash_bytes"] = built.flash_bytes
        result["firmware_ram_bytes"] = built.ram_bytes
    except FirmwareError as exc:
        if sim:
            result["errors"].append(f"build: {exc}")
            return result
        built = None
    if sim:
        assert built is not None
        simarm = SimArm(built.elf, built.sim, pulses=True).start()
        port = simarm.port
    if port is None:
        raise ValueError("give a port or sim=True")
    # no status stream during the test: the round trip is the link's, not the queue's
    drv = ArmDriver(port, stream_hz=0, limits=jm.firmware_limits())
    try:
        drv.connect()
        result["handshake"] = True
        rtts = [drv.ping() * 1000.0 for _ in range(pings)]
        result["roundtrip_ms_median"] = round(statistics.median(rtts), 3)
        result["roundtrip_ms_max"] = round(max(rtts), 3)
        _channels(drv, jm, simarm, result, move_timeout_s)
        _limits(drv, jm, result)
        _bad_frames(drv, result)
    except LinkError as exc:
        result["errors"].append(f"link: {exc}")
    finally:
        drv.close()
        if simarm is not None:
            simarm.stop()
    ok = (
        result["handshake"]
        and result["channels_ok"]
        and result["out_of_limit_rejected"]
        and result["bad_frames_rejected"]
        and result["roundtrip_ms_median"] is not None
        and result["roundtrip_ms_median"] <= RTT_LIMIT_MS
    )
    if sim:
        ok = ok and result["pulse_error_us_max"] is not None
        ok = ok and result["pulse_error_us_max"] <= PULSE_LIMIT_US
    result["passed"] = bool(ok) and not result["errors"]
    return result


def _poses(jm: JointMap) -> list[dict[str, float]]:
    poses = []
    for f in FRACTIONS:
        pose = {}
        for name, cal in jm.joints.items():
            lo, hi = cal.effective_limits()
            pose[name] = lo + f * (hi - lo)
        poses.append(pose)
    poses.append(jm.home())
    return poses


def _channels(
    drv: ArmDriver, jm: JointMap, simarm: SimArm | None, result: dict[str, Any], timeout_s: float
) -> None:
    worst = 0.0
    ok = True
    for pose in _poses(jm):
        targets = jm.to_cdeg(pose)
        drv.move(targets)
        st = drv.wait_idle(drv.reply_status_index, timeout_s)
        for ch, want in targets.items():
            if abs(st.current_cdeg[ch] - want) > 1:
                ok = False
                result["errors"].append(f"channel {ch}: reached {st.current_cdeg[ch]} of {want}")
        if simarm is not None:
            time.sleep(0.12)  # a few servo frames at the final position
            for ch, want in targets.items():
                measured = simarm.pulse_us(ch)
                expected = drv.channels[ch].pulse_us(want)
                if measured is None:
                    ok = False
                    result["errors"].append(f"channel {ch}: no pulse measured")
                    continue
                worst = max(worst, abs(measured - expected))
    result["channels_ok"] = ok
    if simarm is not None:
        result["pulse_error_us_max"] = round(worst, 3)


def _limits(drv: ArmDriver, jm: JointMap, result: dict[str, Any]) -> None:
    before = drv.status()
    name = jm.names[0]
    cal = jm.joints[name]
    _, hi = cal.effective_limits()
    ch = cal.channel
    soft_hi = jm.firmware_limits()[ch][1]
    hard_hi = drv.channels[ch].hard_hi
    checks = [
        # the service's own check: beyond the joint's limits, NaN, an unknown joint
        _refused(lambda: jm.to_cdeg({name: hi + 0.1})),
        _refused(lambda: jm.to_cdeg({name: float("nan")})),
        _refused(lambda: jm.to_cdeg({"no_such_joint": 0.0})),
        # the firmware's: past the soft limits the host sent, past the compiled hard limit
        _refused(lambda: drv.move({ch: soft_hi + 50})) if soft_hi < hard_hi else True,
        _refused(lambda: drv.move({ch: hard_hi + 50})),
        _refused(lambda: drv.request("L", ch, 0, hard_hi + 100)),
        _refused(lambda: drv.move({9: 1000})),
    ]
    after = drv.status()
    unmoved = after.target_cdeg == before.target_cdeg
    result["out_of_limit_rejected"] = all(checks) and unmoved
    if not result["out_of_limit_rejected"]:
        result["errors"].append(f"limit checks {checks}, unmoved {unmoved}")


def _bad_frames(drv: ArmDriver, result: dict[str, Any]) -> None:
    before = drv.status()
    good = protocol.encode(1, "M", 0, 0, 1000)
    corrupt = good.replace(b"1000", b"1001")  # checksum no longer matches
    cases = [
        (b"garbage\n", "frame"),
        (corrupt, "crc"),
        (b"$" + b"9" * 100 + b"\n", "long"),
        (b"$1 M 0 0 1000\n", "frame"),  # no checksum at all
    ]
    ok = True
    for data, code in cases:
        nacks = drv.send_raw(data, wait_s=0.15)
        if not any(n.args and n.args[0] == code for n in nacks):
            ok = False
            result["errors"].append(f"{data[:20]!r}: expected nack {code}, got {nacks}")
    ok = ok and _refused(lambda: drv.request("Q"))
    after = drv.status()
    result["bad_frames_rejected"] = ok and after.target_cdeg == before.target_cdeg
