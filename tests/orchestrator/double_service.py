"""Run one test double as its own process: `python -m tests.orchestrator.double_service NAME
--connect ENDPOINT --world world.json` (used by the fault tests under the supervisor)."""

from __future__ import annotations

import argparse
import json
import signal
import threading
from pathlib import Path

from colonypick.services.common.bus import BusConfig, open_session
from tests.orchestrator.doubles import Station, World


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("name", choices=["camera", "vision", "ik", "arm"])
    ap.add_argument("--connect", required=True)
    ap.add_argument("--world", required=True)
    args = ap.parse_args()
    spec = json.loads(Path(args.world).read_text())
    world = World(
        colonies=[tuple(c) for c in spec["colonies"]],
        move_s=spec.get("move_s", 0.05),
        segment_s=spec.get("segment_s", 0.0),
        samples_path=spec.get("samples_path"),
        vision_channel=spec.get("vision_channel"),
        vision_threshold=spec.get("vision_threshold", 128),
    )
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    with open_session(BusConfig(connect=[args.connect])) as session:
        station = Station(session, world, services=(args.name,))
        print(f"double {args.name} ready", flush=True)
        stop.wait()
        station.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
