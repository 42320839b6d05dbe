"""Synthetic plate generator speed: milliseconds per 640x480 image with masks, PNGs included.

    .venv/bin/python bench/synth.py [--n 40] [--workers 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from colonypick.services.vision.synth import generate  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=40, help="images to render")
    ap.add_argument("--workers", type=int, default=1, help="worker processes")
    ap.add_argument("--seed", type=int, default=123)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        generate(Path(tmp), args.n, args.seed, workers=args.workers)
        wall = time.perf_counter() - t0
        written = len(list((Path(tmp) / "images").glob("*.png")))
    assert written == args.n, f"expected {args.n} images, found {written}"
    ms = wall / args.n * 1e3
    print(f"synthetic plates: {ms:.1f} ms per image (wall, {args.workers} worker(s), n={args.n})")
    print(json.dumps({"synth_ms_per_image": round(ms, 1), "workers": args.workers, "n": args.n}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
