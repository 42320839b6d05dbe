"""Pipeline benchmark: the whole simulated stack picks the default scene's plate.

Runs `colonypick demo` in-process (router and services as child processes, the firmware in
simavr at its real servo speeds, the rendered camera, the trained U-Net and IK model) and prints
the figures next to the targets of issue 6, then one JSON object as the last line.

    python bench/pipeline.py [--scene FILE] [--json]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from colonypick.stack.demo import DemoError, run_demo

TARGETS = {
    "inside_rate": (">=", 0.95),
    "touching_picked": ("<=", 0),
    "pick_error_mm_mean": ("<=", 1.0),
    "compute_ms_per_pick_median": ("<=", 150.0),
    "cycle_s_per_colony_median": ("<=", 15.0),
    "wall_s": ("<=", 600.0),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=None, help="scene YAML (default: the built-in scene)")
    ap.add_argument("--runs-dir", default="runs", help="where the report goes")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--json", action="store_true", help="print the figures as JSON last")
    ap.add_argument("--verbose", action="store_true", help="copy the services' logs to stderr")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    try:
        figs = run_demo(
            args.scene, args.runs_dir, timeout_s=args.timeout, log_children=args.verbose
        )
    except DemoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    figs["all_pickable_picked"] = figs["pickable"] > 0 and figs["picked"] == figs["pickable"]
    print(f"{'figure':<30} {'value':>12}   target")
    for key, value in figs.items():
        target = TARGETS.get(key)
        mark = ""
        if target is not None and isinstance(value, (int, float)):
            op, lim = target
            ok = value >= lim if op == ">=" else value <= lim
            mark = f"{op} {lim}  {'ok' if ok else 'MISSED'}"
        print(f"{key:<30} {value!s:>12}   {mark}")
    if args.json:
        print(json.dumps(figs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
