"""Query round trip through `colonypick router` for small, medium and image-sized payloads.

Three processes, as in a deployment: the router, an echo service (a `serve_blob` queryable, so the
payload goes through the same code as an image to vision/segment) and this client. Prints median and
p99 per payload size, and one JSON object last.

    .venv/bin/python bench/bus.py [--n 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

from pydantic import Field

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from colonypick.schemas.common import Message  # noqa: E402
from colonypick.services.common import bus  # noqa: E402

SIZES = {"64 B": 64, "64 KiB": 64 * 1024, "640x480 JPEG (100 KiB)": 100 * 1024}


class Ping(Message):
    n: int = Field(description="payload size")


def serve_forever(endpoint: str) -> None:
    with bus.open_session(bus.BusConfig(connect=[endpoint])) as s:
        small = bus.serve(s, "bench/json", Ping, lambda req: req)
        blob = bus.serve_blob(s, "bench/blob", Ping, lambda req, data: Ping(n=len(data)))
        print("READY", flush=True)
        signal.sigwait({signal.SIGTERM, signal.SIGINT})
        small.undeclare()
        blob.undeclare()


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=2000, help="round trips per size")
    ap.add_argument("--serve", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        serve_forever(args.serve)
        return 0
    sys.path.insert(0, str(ROOT / "tests"))
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    router = subprocess.Popen(
        [sys.executable, "-m", "colonypick.cli", "router", "--listen", endpoint],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert router.stdout is not None
    router.stdout.readline()
    server = subprocess.Popen(
        [sys.executable, __file__, "--serve", endpoint], env=env, stdout=subprocess.PIPE, text=True
    )
    assert server.stdout is not None
    server.stdout.readline()
    results: dict[str, dict[str, float]] = {}
    try:
        with bus.open_session(bus.BusConfig(connect=[endpoint])) as s:
            deadline = time.monotonic() + 5
            while True:
                try:
                    bus.call(s, "bench/json", Ping(n=0), Ping, timeout_s=1)
                    break
                except bus.NoReply:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.05)
            for label, size in SIZES.items():
                data = os.urandom(size)
                times: list[float] = []
                for i in range(args.n + 50):
                    t0 = time.perf_counter()
                    if size <= 64:
                        bus.call(s, "bench/json", Ping(n=size), Ping, timeout_s=2)
                    else:
                        reply, _ = bus.call_blob(s, "bench/blob", Ping(n=size), Ping, 2, data)
                        assert reply.n == size
                    if i >= 50:  # warm-up excluded
                        times.append((time.perf_counter() - t0) * 1e3)
                med, p99 = statistics.median(times), percentile(times, 0.99)
                results[label] = {"median_ms": round(med, 3), "p99_ms": round(p99, 3)}
                print(f"{label:>24}: median {med:.3f} ms   p99 {p99:.3f} ms   (n={args.n})")
    finally:
        for p in (server, router):
            p.send_signal(signal.SIGTERM)
            p.wait(timeout=10)
    print(json.dumps({"bus_roundtrip": results, "n": args.n}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
