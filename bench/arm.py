"""Arm figures: round trip at 115200 baud in simavr, pulse error, firmware flash and RAM.

    python bench/arm.py [--pings 200] [--json]

Runs the compiled firmware in simavr (throttled to real time) behind its pty and drives it with
the real driver. Prints one line per figure; with --json the last line is one JSON object.
Targets (issue 4): round trip median <= 10 ms, pulse error <= 10 us, the firmware within the Uno.
``pulse_error_us_max`` is the settled pulse after each move; ``pulse_error_us_max_under_traffic``
the worst single frame while serial frames come and go (the log keeps only changes of a pulse, so
a frame that does not appear in it equals the one before).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from colonypick.services.arm.driver import ArmDriver
from colonypick.services.arm.jointmap import JointMap
from colonypick.services.arm.simavr import FLASH_BYTES, RAM_BYTES, SimArm, build


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pings", type=int, default=200, help="pings per round-trip figure")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON last")
    args = ap.parse_args()

    res = build(with_sim=True)
    jm = JointMap.load()
    fig: dict[str, float | int | bool] = {
        "firmware_flash_bytes": res.flash_bytes,
        "firmware_flash_fraction": round(res.flash_bytes / FLASH_BYTES, 4),
        "firmware_ram_bytes": res.ram_bytes,
        "firmware_ram_fraction": round(res.ram_bytes / RAM_BYTES, 4),
        "baudrate": 115200,
    }
    with SimArm(res.elf, res.sim, pulses=True) as sim:
        for stream_hz in (0, 25):
            drv = ArmDriver(sim.port, stream_hz=stream_hz, limits=jm.firmware_limits())
            drv.connect()
            try:
                rtt = [drv.ping() * 1000 for _ in range(args.pings)]
            finally:
                drv.close()
            tag = "" if stream_hz == 0 else f"_stream{stream_hz}hz"
            fig[f"roundtrip_ms_median{tag}"] = round(statistics.median(rtt), 3)
            fig[f"roundtrip_ms_p95{tag}"] = round(sorted(rtt)[int(0.95 * len(rtt))], 3)

        drv = ArmDriver(sim.port, stream_hz=25, limits=jm.firmware_limits())
        drv.connect()
        try:
            errors = []
            for f in (0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0):
                pose = {}
                for name, cal in jm.joints.items():
                    lo, hi = cal.effective_limits()
                    pose[name] = lo + f * (hi - lo)
                targets = jm.to_cdeg(pose)
                drv.move(targets)
                drv.wait_idle(drv.reply_status_index, 20.0)
                time.sleep(0.1)
                for ch, cdeg in targets.items():
                    measured = sim.pulse_us(ch)
                    assert measured is not None
                    errors.append(abs(measured - drv.channels[ch].pulse_us(cdeg)))
            fig["pulse_error_us_max"] = round(max(errors), 3)
            fig["pulse_error_us_mean"] = round(statistics.mean(errors), 3)
            fig["pulse_samples"] = len(errors)

            # every frame's pulse, not only the settled one, while frames come and go (status
            # stream at 25 Hz plus requests back to back): the UART ISRs meeting a servo edge
            pose = {n: jm.joints[n].home for n in jm.names}
            targets = jm.to_cdeg(pose)
            drv.move(targets)
            drv.wait_idle(drv.reply_status_index, 20.0)
            time.sleep(0.1)
            sim.start_log()
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end:
                drv.ping()
                drv.status()
            log = sim.stop_log()
            stray = [abs(us - drv.channels[ch].pulse_us(targets[ch])) for ch, us, _ in log]
            fig["pulse_error_us_max_under_traffic"] = round(max(stray, default=0.0), 3)

            drv.move({0: 9000})
            drv.wait_idle(drv.reply_status_index, 10.0)
            t = time.monotonic()
            planned = drv.move({0: 0})  # 90 deg at the firmware's top speed
            drv.wait_idle(drv.reply_status_index, 10.0)
            fig["move_90deg_planned_s"] = planned / 1000
            fig["move_90deg_measured_s"] = round(time.monotonic() - t, 3)
        finally:
            drv.close()
    fig["passed"] = bool(
        fig["roundtrip_ms_median"] <= 10.0
        and fig["pulse_error_us_max"] <= 10.0
        and fig["pulse_error_us_max_under_traffic"] <= 10.0
        and res.flash_bytes < FLASH_BYTES
        and res.ram_bytes < RAM_BYTES
    )
    for k, v in fig.items():
        print(f"{k}: {v}")
    if args.json:
        print(json.dumps(fig))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
