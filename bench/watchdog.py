"""Host-silence watchdog figure: time from the host's last frame to the servo stopped, in simavr.

    python bench/watchdog.py [--runs 3] [--timeout-ms 1000] [--json]

Runs the compiled firmware in simavr, starts a long move with the real driver (its keep-alive
off: the host goes silent after the move's frame) and measures, in simulated time, from the end
of the host's last line at the UART (armsim's ``rx`` line) to the servo's last change of pulse
width (its ``pulse`` lines). With --json the last line is one JSON object.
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
from colonypick.services.arm.simavr import SimArm, build


def one_run(sim: SimArm, timeout_ms: int) -> dict[str, float]:
    """One silent-host stop: latency [ms], where it held and where it was going [cdeg]."""
    d = ArmDriver(sim.port, stream_hz=10, keepalive_s=1e9, silence_timeout_ms=timeout_ms)
    d.connect()
    try:
        d.clear_faults()
        start = d.status().current_cdeg[0]
        target = 17000 if start < 9000 else 1000
        sim.start_log()
        d.move({0: target}, duration_ms=timeout_ms * 4)
        index = d.reply_status_index
        deadline = time.monotonic() + 30
        while True:
            st = d.last_status
            if d.status_index() > index and st is not None and not st.moving:
                break
            if time.monotonic() > deadline:
                raise RuntimeError("the arm never stopped")
            time.sleep(0.01)
        log = sim.stop_log()
        _, last_rx = sim.last_rx()
        if not st.host_silent or last_rx is None:
            raise RuntimeError(f"not stopped by the watchdog: {st}")
        last_change = max(t for ch, _, t in log if ch == 0)
        d.clear_faults()
        return {
            "latency_ms": (last_change - last_rx) * 1000,
            "held_cdeg": st.current_cdeg[0],
            "target_cdeg": target,
        }
    finally:
        d.close()


def main() -> int:
    """Measure and print the figure."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--timeout-ms", type=int, default=1000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res = build(with_sim=True)
    runs = []
    with SimArm(res.elf, res.sim, pulses=True) as sim:
        for _ in range(args.runs):
            runs.append(one_run(sim, args.timeout_ms))
    lat = [r["latency_ms"] for r in runs]
    out = {
        "silence_timeout_ms": args.timeout_ms,
        "runs": len(runs),
        "last_frame_to_stopped_ms_median": round(statistics.median(lat), 1),
        "last_frame_to_stopped_ms_max": round(max(lat), 1),
        "held_short_of_target": all(r["held_cdeg"] != r["target_cdeg"] for r in runs),
    }
    print(f"host-silence timeout {args.timeout_ms} ms: last frame to servo stopped "
          f"median {out['last_frame_to_stopped_ms_median']} ms, max "
          f"{out['last_frame_to_stopped_ms_max']} ms over {len(runs)} runs (simulated time)")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
