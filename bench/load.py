"""Load: N concurrent clients per endpoint against real services; answered, busy, latency, RSS.

Starts the router and the services as `colonypick up` does (vision, ik, orchestrator; the arm in
simavr with `--arm`), or uses a live stack with `--connect`. Then, for each endpoint and each N in
`--clients`, N client threads (over a few Zenoh sessions) call the endpoint back to back for
`--duration` seconds, never backing off (a flood, not a polite client), and it prints per N:

- sent, answered ok, `busy`, other errors (typed errors, timeouts, no reply);
- p50 / p99 latency of the answered calls and p99 of the `busy` replies [ms];
- the peak RSS of each service process during the round (VmRSS sampled every 50 ms, VmHWM from
  `/proc/<pid>/status`; the pid and host come from each service's `info`): flat in N when every
  endpoint's queue is bounded.

`--queue-depth D` starts the services with `COLONYPICK_<SERVICE>__QUEUE_DEPTH=D` (e.g. 4096 to see
a queue as good as unbounded). One JSON object last with `--json`.

    .venv/bin/python bench/load.py [--quick] [--clients 1,8,32,128] [--duration 2]
                                   [--endpoints ik/solve,vision/segment,...] [--arm]
                                   [--connect tcp/127.0.0.1:7447 --station local]
                                   [--queue-depth D] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from pydantic import BaseModel  # noqa: E402

from colonypick.schemas.common import Empty, Point3, ServiceInfo  # noqa: E402
from colonypick.schemas.endpoints import lookup  # noqa: E402
from colonypick.schemas.ik import SolveRequest  # noqa: E402
from colonypick.schemas.keys import Keys, key  # noqa: E402
from colonypick.schemas.vision import SegmentRequest  # noqa: E402
from colonypick.services.common import bus  # noqa: E402

DEFAULT_ENDPOINTS = ("ik/solve", "ik/info", "vision/segment", "orchestrator/status")
CALL_TIMEOUT_S = 15.0


FRAME = {"width": 640, "height": 480, "encoding": "jpeg"}  # --frame, --encoding


def plate_image(width: int = 640, height: int = 480, encoding: str = "jpeg", seed: int = 0
                ) -> bytes:
    """A frame of a dish with a few dozen colonies and sensor noise.

    JPEG at quality 92 as the camera sends by default, or PNG (which the noise keeps large).
    """
    rng = np.random.default_rng(seed)
    img = np.full((height, width, 3), (70, 80, 90), np.uint8)
    cv2.circle(img, (width // 2, height // 2), int(0.45 * height), (150, 170, 180), -1)
    for _ in range(40):
        r = float(rng.uniform(0, 0.38 * height))
        a = float(rng.uniform(0, 2 * np.pi))
        x, y = int(width / 2 + r * np.cos(a)), int(height / 2 + r * np.sin(a))
        cv2.circle(img, (x, y), int(rng.integers(3, 9)), (230, 235, 240), -1)
    noise = rng.integers(-6, 7, img.shape, dtype=np.int16)
    img = np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)
    if encoding == "png":
        ok, buf = cv2.imencode(".png", img)
    else:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert ok
    return bytes(buf.tobytes())


_FRAMES: dict[tuple[int, int, str], bytes] = {}


def _frame() -> bytes:
    k = (int(FRAME["width"]), int(FRAME["height"]), str(FRAME["encoding"]))
    if k not in _FRAMES:
        _FRAMES[k] = plate_image(*k)
    return _FRAMES[k]


def request_of(path: str) -> tuple[BaseModel, bytes | None]:
    """A valid request (and image bytes) for the endpoint `path`."""
    if path == "ik/solve":
        return SolveRequest(targets=[Point3(x=0.18, y=0.0, z=0.01)]), None
    if path == "vision/segment":
        return SegmentRequest(), _frame()
    row = lookup(*path.split("/", 1))
    if row.request is Empty:
        return Empty(), None
    raise SystemExit(f"bench/load.py has no request for {path}; pick another --endpoints")


# process memory -----------------------------------------------------------------------------------


def proc_kib(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM [KiB] of `pid` from /proc (psutil's rss where /proc has none)."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        try:
            import psutil  # type: ignore[import-untyped]

            return {"VmRSS": int(psutil.Process(pid).memory_info().rss // 1024)}
        except Exception:
            return {}
    out: dict[str, int] = {}
    for line in lines:
        name, _, rest = line.partition(":")
        if name in ("VmRSS", "VmHWM"):
            out[name] = int(rest.split()[0])
    return out


class RssSampler:
    """Samples the VmRSS of some processes every `period_s`; `peaks()` since the last `reset()`."""

    def __init__(self, pids: dict[str, int], period_s: float = 0.05):
        self.pids = pids
        self.period_s = period_s
        self._peak: dict[str, int] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            for name, pid in self.pids.items():
                rss = proc_kib(pid).get("VmRSS")
                if rss is not None:
                    with self._lock:
                        self._peak[name] = max(self._peak.get(name, 0), rss)

    def reset(self) -> None:
        """Start a new round."""
        with self._lock:
            self._peak = {}

    def peaks(self) -> dict[str, dict[str, float]]:
        """Per service: peak VmRSS of the round and VmHWM now [MiB]."""
        with self._lock:
            peak = dict(self._peak)
        out: dict[str, dict[str, float]] = {}
        for name, pid in self.pids.items():
            hwm = proc_kib(pid).get("VmHWM")
            out[name] = {
                "rss_peak_mib": round(peak.get(name, 0) / 1024, 1),
                "hwm_mib": round(hwm / 1024, 1) if hwm is not None else float("nan"),
            }
        return out

    def close(self) -> None:
        """Stop sampling."""
        self._stop.set()
        self._thread.join(timeout=2)


# one round ----------------------------------------------------------------------------------------


@dataclass
class Tally:
    """What the clients of one round got."""

    sent: int = 0
    ok: int = 0
    busy: int = 0
    other: dict[str, int] = field(default_factory=dict)
    ok_ms: list[float] = field(default_factory=list)
    busy_ms: list[float] = field(default_factory=list)
    depth: int | None = None

    def add(self, other: Tally) -> None:
        """Merge another client's tally."""
        self.sent += other.sent
        self.ok += other.ok
        self.busy += other.busy
        for k, v in other.other.items():
            self.other[k] = self.other.get(k, 0) + v
        self.ok_ms += other.ok_ms
        self.busy_ms += other.busy_ms
        self.depth = self.depth or other.depth


def pct(xs: list[float], q: float) -> float:
    """The `q` quantile of `xs` (nan when empty)."""
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def one_client(
    session: Any, k: str, req: BaseModel, blob: bytes | None, reply: type[BaseModel],
    until: list[float], start: threading.Barrier,
) -> Tally:  # fmt: skip
    """Call `k` back to back until `until[0]` (monotonic, set before `start`); never backs off."""
    t = Tally()
    start.wait()
    while time.monotonic() < until[0]:
        t0 = time.perf_counter()
        t.sent += 1
        try:
            if blob is not None:
                bus.call_blob(session, k, req, reply, CALL_TIMEOUT_S, blob=blob)
            else:
                bus.call(session, k, req, reply, CALL_TIMEOUT_S)
            t.ok += 1
            t.ok_ms.append(1000 * (time.perf_counter() - t0))
        except bus.RemoteError as exc:
            if exc.code == "busy":
                t.busy += 1
                t.busy_ms.append(1000 * (time.perf_counter() - t0))
                t.depth = (exc.error.details or {}).get("queue_depth")
            else:
                t.other[exc.code] = t.other.get(exc.code, 0) + 1
        except bus.CallError as exc:
            name = type(exc).__name__
            t.other[name] = t.other.get(name, 0) + 1
    return t


def round_of(
    sessions: list[Any], k: str, path: str, n: int, duration_s: float
) -> tuple[Tally, float]:
    """N clients on `k` for `duration_s`; the merged tally and the wall time [s]."""
    req, blob = request_of(path)
    row = lookup(*path.split("/", 1))
    results: list[Tally] = []
    lock = threading.Lock()
    start = threading.Barrier(n + 1)
    until = [0.0]

    def client(i: int) -> None:
        t = one_client(sessions[i % len(sessions)], k, req, blob, row.reply, until, start)
        with lock:
            results.append(t)

    threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(n)]
    for th in threads:
        th.start()
    until[0] = time.monotonic() + duration_s
    t0 = time.monotonic()
    start.wait()
    for th in threads:
        th.join(timeout=duration_s + CALL_TIMEOUT_S + 10)
    total = Tally()
    for r in results:
        total.add(r)
    return total, time.monotonic() - t0


# the stack ----------------------------------------------------------------------------------------


@contextmanager
def own_stack(services: list[str], env: dict[str, str], log: Path) -> Iterator[str]:
    """The router and `services` as `colonypick up` starts them; yields the router endpoint."""
    from colonypick.stack.supervisor import Supervisor, free_port, stack_specs

    port = free_port()
    specs = stack_specs(port, sim="arm" in services, services=services, env=env)
    with open(log, "w") as out, Supervisor(specs, out=out, cwd=Path(tempfile.mkdtemp())) as sup:
        del sup
        yield f"tcp/127.0.0.1:{port}"


def wait_infos(session: Any, station: str, services: list[str], timeout_s: float
               ) -> dict[str, ServiceInfo]:
    """Each service's `info` once it answers."""
    keys = Keys(station)
    out: dict[str, ServiceInfo] = {}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and len(out) < len(services):
        for s in services:
            if s not in out:
                with suppress(bus.CallError):
                    out[s] = bus.call(session, keys.info(s), Empty(), ServiceInfo, timeout_s=2.0)
        time.sleep(0.2)
    missing = [s for s in services if s not in out]
    if missing:
        raise SystemExit(f"no answer from {missing} within {timeout_s} s")
    return out


def main() -> int:
    """Run the load rounds and print the table (and JSON with `--json`)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clients", default=None, help="N per round, comma-separated "
                    "(default 1,8,32,128; --quick 1,8,32)")  # fmt: skip
    ap.add_argument("--duration", type=float, default=None,
                    help="seconds per round (default 2; --quick 1)")  # fmt: skip
    ap.add_argument("--endpoints", default=",".join(DEFAULT_ENDPOINTS))
    ap.add_argument("--quick", action="store_true", help="fewer, shorter rounds")
    ap.add_argument("--arm", action="store_true", help="also start the arm (simavr), load arm/info")
    ap.add_argument("--connect", default=None, help="a live stack's router instead of our own")
    ap.add_argument("--station", default="local")
    ap.add_argument("--queue-depth", type=int, default=None,
                    help="start the services with this queue bound (own stack only)")  # fmt: skip
    ap.add_argument("--sessions", type=int, default=4, help="client Zenoh sessions (shared)")
    ap.add_argument("--frame", default="640x480", help="vision/segment frame size WxH")
    ap.add_argument("--encoding", choices=("jpeg", "png"), default="jpeg",
                    help="vision/segment frame encoding (png: a few MB at 1920x1080)")  # fmt: skip
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    w, _, h = args.frame.partition("x")
    FRAME.update(width=int(w), height=int(h), encoding=args.encoding)
    clients = [int(x) for x in (args.clients or ("1,8,32" if args.quick else "1,8,32,128")
                                ).split(",")]  # fmt: skip
    duration = args.duration or (1.0 if args.quick else 2.0)
    paths = [p for p in args.endpoints.split(",") if p]
    if args.arm and "arm/info" not in paths:
        paths.append("arm/info")
    for p in paths:
        request_of(p)  # refuse an endpoint without a request before starting anything
    services = list(dict.fromkeys(p.split("/", 1)[0] for p in paths))

    env = {"PYTHONPATH": str(ROOT), "COLONYPICK_VISION__THREADS": "1"}
    if args.queue_depth is not None:
        env.update({f"COLONYPICK_{s.upper()}__QUEUE_DEPTH": str(args.queue_depth)
                    for s in services})  # fmt: skip
    log = Path(tempfile.gettempdir()) / "colonypick-load-stack.log"
    rows: list[dict[str, Any]] = []
    with ExitStack() as stack:
        if args.connect:
            endpoint = args.connect
        else:
            start_order = [s for s in ("vision", "ik", "arm", "orchestrator") if s in services]
            endpoint = stack.enter_context(own_stack(start_order, env, log))
        cfg = bus.BusConfig(connect=[endpoint], station=args.station)
        sessions = [stack.enter_context(bus.open_session(cfg)) for _ in range(args.sessions)]
        infos = wait_infos(sessions[0], args.station, services, timeout_s=120)
        here = socket.gethostname()
        pids = {s: i.pid for s, i in infos.items() if i.host == here}
        sampler = RssSampler(pids)
        stack.callback(sampler.close)
        if "vision/segment" in paths:
            print(f"# vision/segment frame {args.frame} {args.encoding}, "
                  f"{len(_frame()) / 1e6:.2f} MB")
        print(f"# stack {endpoint} ({'live' if args.connect else 'own'}), station {args.station}"
              f", {duration:g} s per round, services' output in {log if not args.connect else '-'}")
        print(f"# {'endpoint':<20} {'N':>4} {'sent':>7} {'ok':>6} {'busy':>7} {'other':>6} "
              f"{'p50 ms':>8} {'p99 ms':>8} {'busy p99':>8}  peak RSS MiB (HWM)")
        for path in paths:
            k = key(args.station, *path.split("/", 1))
            # warm up (vision loads its network on the first frame)
            round_of(sessions, k, path, 1, 0.5)
            for n in clients:
                sampler.reset()
                tally, wall = round_of(sessions, k, path, n, duration)
                mem = sampler.peaks()
                other = sum(tally.other.values())
                rss = " ".join(f"{s}={m['rss_peak_mib']:.0f}({m['hwm_mib']:.0f})"
                               for s, m in mem.items())  # fmt: skip
                print(f"  {path:<20} {n:>4} {tally.sent:>7} {tally.ok:>6} {tally.busy:>7} "
                      f"{other:>6} {pct(tally.ok_ms, 0.5):>8.1f} {pct(tally.ok_ms, 0.99):>8.1f} "
                      f"{pct(tally.busy_ms, 0.99):>8.1f}  {rss}", flush=True)
                rows.append({
                    "endpoint": path, "clients": n, "seconds": round(wall, 2),
                    "sent": tally.sent, "ok": tally.ok, "busy": tally.busy,
                    "other": tally.other, "queue_depth": tally.depth,
                    "p50_ms": round(pct(tally.ok_ms, 0.5), 2),
                    "p99_ms": round(pct(tally.ok_ms, 0.99), 2),
                    "busy_p99_ms": round(pct(tally.busy_ms, 0.99), 2),
                    "memory_mib": mem,
                })  # fmt: skip
    if args.json:
        print(json.dumps({"duration_s": duration, "queue_depth": args.queue_depth,
                          "frame": FRAME,
                          "rounds": rows}))  # fmt: skip
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
