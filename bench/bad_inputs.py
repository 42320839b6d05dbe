"""Bad inputs against a live station: every queryable gets malformed requests; all must be typed.

Against `colonypick up --sim` (started here on a free port, in a temporary folder, unless
`--connect` names a running one), every queryable of the endpoint table gets a set of malformed
requests, sent as raw Zenoh queries as a stranger on the network would: bad UTF-8, not JSON, wrong
types, NaN and Infinity, 1 MB strings, 50,000-deep JSON, unknown fields, and per endpoint
out-of-limit joints, negative or huge volumes, huge timeouts, a 100,000-character plate name, and
for `vision/segment` corrupt, truncated, 1x1, grey, 16-bit and RGBA images, a 20000 x 20000 PNG
bomb (1.2 MB on the wire, 1.2 GB decoded), JPEG and BMP headers of huge images, a format whose size
cannot be read up front (Radiance HDR) and a payload over the byte limit.

Each reply is classed: a typed error (an `ErrorReply`; `internal` counted apart), an accepted
request (a normal reply: bad input that got through), an untyped error, or no reply (silent).
Prints one line per probe, then: count, % typed, # internal, # accepted, # untyped/silent, max and
p99 refusal latency, and whether every service is alive after with the same pid (the supervisor
restarts a service that died). A `orchestrator/run` that is accepted is aborted at once; no probe
is a valid motion.

    .venv/bin/python bench/bad_inputs.py            # starts its own `colonypick up --sim`
    .venv/bin/python bench/bad_inputs.py --connect tcp/127.0.0.1:7447 --json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from colonypick.schemas.common import MAX_POINTS, ErrorReply  # noqa: E402
from colonypick.schemas.endpoints import SERVICES, TABLE  # noqa: E402
from colonypick.schemas.keys import Keys  # noqa: E402
from colonypick.services.common.bus import BusConfig, BusError, open_session  # noqa: E402

MB = 1024 * 1024


# ------------------------------------------------------------------------------- payloads


def png_bomb(width: int, height: int, rows: int = 100) -> bytes:
    """A valid black RGB PNG of `width` x `height` that is tiny on the wire.

    Built in milliseconds without ever holding the image: one deflate chunk of `rows` black rows
    ends in a full flush (no reference back), so it is repeated as often as needed; the Adler-32
    of all-zero data is known in closed form. 20000 x 20000 is 1.2 MB encoded, 1.2 GB decoded.
    """
    row = bytes(1 + 3 * width)  # filter byte 0, then black pixels
    co = zlib.compressobj(9, zlib.DEFLATED, -15)
    chunk = co.compress(row * rows) + co.flush(zlib.Z_FULL_FLUSH)
    n, rest = divmod(height, rows)
    tail = b""
    if rest:
        c2 = zlib.compressobj(9, zlib.DEFLATED, -15)
        tail = c2.compress(row * rest) + c2.flush(zlib.Z_FULL_FLUSH)
    final = zlib.compressobj(9, zlib.DEFLATED, -15).flush()  # the empty last block
    adler = (((height * len(row)) % 65521) << 16) | 1
    idat = b"\x78\xda" + chunk * n + tail + final + struct.pack(">I", adler)

    def png_chunk(kind: bytes, data: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + data))
        return struct.pack(">I", len(data)) + kind + data + crc

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", idat)
            + png_chunk(b"IEND", b""))


def jpeg_with_size(width: int, height: int) -> bytes:
    """A small real JPEG whose frame header (SOF0) is rewritten to state `width` x `height`."""
    import cv2
    import numpy as np

    data = bytearray(cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes())
    i = data.index(b"\xff\xc0")  # SOF0: marker, length (2), precision (1), height (2), width (2)
    data[i + 5:i + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def bmp_with_size(width: int, height: int) -> bytes:
    """A BMP header stating `width` x `height` (24-bit) with almost no pixel data."""
    header = struct.pack("<IiiHHIIiiII", 40, width, height, 1, 24, 0, 0, 2835, 2835, 0, 0)
    body = header + bytes(64)
    return b"BM" + struct.pack("<IHHI", 14 + len(body), 0, 0, 54) + body


def _images() -> dict[str, bytes]:
    import cv2
    import numpy as np

    def enc(ext: str, img: Any) -> bytes:
        return cv2.imencode(ext, img)[1].tobytes()

    ok_png = enc(".png", np.full((240, 320, 3), 90, np.uint8))
    return {
        "empty payload": b"",
        "corrupt bytes": os.urandom(4096),
        "PNG magic then junk": b"\x89PNG\r\n\x1a\n" + os.urandom(512),
        "truncated PNG": ok_png[: len(ok_png) // 2],
        "1x1 PNG": enc(".png", np.zeros((1, 1, 3), np.uint8)),
        "grey PNG": enc(".png", np.zeros((240, 320), np.uint8)),
        "16-bit PNG": enc(".png", np.zeros((240, 320, 3), np.uint16)),
        "RGBA PNG without a dish": enc(".png", np.zeros((240, 320, 4), np.uint8)),
        "PNG bomb 20000x20000": png_bomb(20000, 20000),
        "JPEG header 60000x60000": jpeg_with_size(60000, 60000),
        "BMP header 30000x30000": bmp_with_size(30000, 30000),
        "Radiance HDR (size not read up front)": enc(".hdr", np.zeros((64, 64, 3), np.float32)),
        "payload of 65 MiB": b"\x89PNG\r\n\x1a\n" + bytes(65 * MB),
    }


# --------------------------------------------------------------------------------- probes


@dataclass
class Probe:
    """One malformed request: the endpoint, what it is, its header (JSON) and its bytes."""

    endpoint: str
    what: str
    header: bytes
    blob: bytes | None = None


def _j(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=True).encode()


def probes() -> list[Probe]:
    """Every probe: the generic ones on every queryable, then each endpoint's own."""
    big = "a" * MB
    deep = ("[" * 50_000 + "]" * 50_000).encode()
    generic = {
        "bad UTF-8": b"\xff\xfe\xfa{",
        "not JSON": b"{not json",
        "a JSON array": b"[1, 2, 3]",
        "50,000-deep JSON": deep,
        "1 MB unknown field": _j({"x": big}),
        "1 MB schema_version": _j({"schema_version": big}),
        "schema_version a number": _j({"schema_version": 1}),
    }
    segment_ok = b"\x89PNG\r\n\x1a\n" + bytes(16)  # never read: the header is refused first
    out: list[Probe] = []
    for e in TABLE:
        if e.kind != "queryable":
            continue
        for what, header in generic.items():
            out.append(Probe(e.path, what, header, segment_ok if e.request_bytes else None))
    inf, nan = math.inf, math.nan
    own: dict[str, list[tuple[str, Any]]] = {
        "camera/capture": [
            ("unknown encoding", {"encoding": "image/gif"}),
            ("jpeg_quality 1e308", {"jpeg_quality": 1e308}),
            ("jpeg_quality NaN", {"jpeg_quality": nan}),
            ("jpeg_quality a string", {"jpeg_quality": "high"}),
        ],
        "ik/solve": [
            ("target NaN", {"targets": [{"x": nan, "y": 0, "z": 0}]}),
            ("target Infinity", {"targets": [{"x": inf, "y": 0, "z": 0}]}),
            ("target 1e308 m", {"targets": [{"x": 1e308, "y": 0, "z": 0.1}]}),
            ("no targets", {"targets": []}),
            ("targets a string", {"targets": "all"}),
            ("4097 targets (one past MAX_POINTS)", {"targets": [{"x": 0.2, "y": 0, "z": 0.05}]
                                                    * (MAX_POINTS + 1)}),
            ("1 MB tip", {"targets": [{"x": 0.2, "y": 0, "z": 0.05}], "tip": big}),
            ("near base_yaw 1e308", {"targets": [{"x": 0.2, "y": 0, "z": 0.05}],
                                     "near": {"base_yaw": 1e308, "shoulder_pitch": 0,
                                              "elbow_pitch": 0, "wrist_pitch": 0}}),
            ("negative tolerance", {"targets": [{"x": 0.2, "y": 0, "z": 0.05}],
                                    "tolerance_m": -1}),
            ("target in the camera frame", {"targets": [{"x": 0.2, "y": 0, "z": 0.05,
                                                         "frame": "camera"}]}),
        ],
        "ik/fk": [
            ("base_yaw 1e308", {"joints": {"base_yaw": 1e308}}),
            ("base_yaw -Infinity", {"joints": {"base_yaw": -inf}}),
            ("base_yaw NaN", {"joints": {"base_yaw": nan}}),
            ("elbow 4 rad", {"joints": {"elbow_pitch": 4.0}}),
            ("unknown joint", {"joints": {"knee": 0.1}}),
            ("1 MB joint name", {"joints": {big: 0.1}}),
            ("1 MB link name", {"joints": {}, "links": [big]}),
            ("10,000 links", {"joints": {}, "links": ["syringe_tip"] * 10_000}),
        ],
        "arm/move": [
            ("base_yaw 1e308", {"joints": {"base_yaw": 1e308}}),
            ("shoulder 3 rad", {"joints": {"shoulder_pitch": 3.0}}),
            ("base_yaw NaN", {"joints": {"base_yaw": nan}}),
            ("no joints", {"joints": {}}),
            ("joint a string", {"joints": {"base_yaw": "left"}}),
            ("duration -1 s", {"joints": {"base_yaw": 0.0}, "duration_s": -1}),
            ("duration 1e308 s", {"joints": {"base_yaw": 0.0}, "duration_s": 1e308}),
            ("timeout NaN", {"joints": {"base_yaw": 0.0}, "timeout_s": nan}),
            ("1 MB joint name", {"joints": {big: 0.0}}),
            ("100 joints", {"joints": {f"j{i}": 0.0 for i in range(100)}}),
        ],
        "arm/syringe": [
            ("volume -5 uL", {"action": "aspirate", "volume_ul": -5}),
            ("volume 0", {"action": "dispense", "volume_ul": 0}),
            ("volume 1e308 uL", {"action": "aspirate", "volume_ul": 1e308}),
            ("volume NaN", {"action": "aspirate", "volume_ul": nan}),
            ("volume 5000 uL (over the 1 mL syringe)", {"action": "aspirate", "volume_ul": 5000}),
            ("unknown action", {"action": "squirt", "volume_ul": 5}),
        ],
        "arm/home": [
            ("wait a string", {"wait": "maybe"}),
            ("timeout -1 s", {"timeout_s": -1}),
            ("timeout 1e308 s", {"timeout_s": 1e308}),
        ],
        "arm/stop": [("unknown field", {"now": True})],
        "orchestrator/run": [
            ("100,000-character plate name", {"plate": "p" * 100_000}),
            ("empty plate name", {"plate": ""}),
            ("1 MB destination", {"destination": big}),
            ("max_colonies -1", {"max_colonies": -1}),
            ("max_colonies 1e308", {"max_colonies": 1e308}),
            ("max_colonies 10**30", {"max_colonies": 10**30}),
            ("unknown strategy", {"strategy": "random"}),
        ],
        "orchestrator/control": [
            ("unknown action", {"action": "explode"}),
            ("action a number", {"action": 5}),
        ],
        "orchestrator/destinations": [
            ("unknown action", {"action": "burn"}),
            ("1 MB name", {"action": "show", "name": big}),
            ("show an unknown destination", {"action": "show", "name": "nowhere"}),
        ],
        "vision/segment": [
            ("threshold NaN", {"threshold": nan}),
            ("min_area_px -1", {"min_area_px": -1}),
            ("min_area_px 1e308", {"min_area_px": 1e308}),
            ("unknown strategy", {"strategy": "random"}),
            ("return_mask a list", {"return_mask": [1]}),
        ],
    }
    for path, items in own.items():
        for what, obj in items:
            out.append(Probe(path, what, _j(obj), segment_ok if path == "vision/segment" else None))
    for what, blob in _images().items():
        out.append(Probe("vision/segment", what, b"{}", blob))
    return out


# ---------------------------------------------------------------------------------- sending


@dataclass
class Outcome:
    """How one probe was answered."""

    probe: Probe
    kind: str  # typed | internal | accepted | untyped | silent
    code: str
    latency_ms: float
    message: str


def send(session: zenoh.Session, keys: Keys, probe: Probe, timeout_s: float) -> Outcome:
    """Send one probe as a raw query and class its reply."""
    service, name = probe.endpoint.split("/")
    key = keys.endpoint(service, name)
    blob_ep = probe.blob is not None
    kwargs: dict[str, Any] = {"timeout": timeout_s}
    if blob_ep:
        kwargs["attachment"] = probe.header
        if probe.blob:
            kwargs["payload"] = probe.blob
    else:
        kwargs["payload"] = probe.header
    t0 = time.perf_counter()
    replies = list(session.get(key, **kwargs))
    ms = (time.perf_counter() - t0) * 1e3
    if not replies:
        return Outcome(probe, "silent", "-", ms, "no reply")
    r = replies[0]
    if r.ok is not None:
        return Outcome(probe, "accepted", "ok", ms, "a normal reply")
    raw = bytes(r.err.payload.to_bytes()) if r.err is not None else b""
    try:
        err = ErrorReply.model_validate_json(raw)
    except Exception:
        return Outcome(probe, "untyped", "-", ms, raw[:80].decode("utf-8", "replace"))
    kind = "internal" if err.code == "internal" else "typed"
    return Outcome(probe, kind, err.code, ms, err.message[:100])


def services_alive(session: zenoh.Session, keys: Keys) -> dict[str, int | None]:
    """The pid each service's info answers with (None: no answer)."""
    out: dict[str, int | None] = {}
    for s in SERVICES:
        pid = None
        for r in session.get(keys.info(s), timeout=5.0):
            if r.ok is not None:
                pid = json.loads(bytes(r.ok.payload.to_bytes())).get("pid")
        out[s] = pid
    return out


def _tokens(session: zenoh.Session, keys: Keys) -> set[str]:
    names = set()
    for r in session.liveliness().get(keys.alive_all, timeout=3.0):
        if r.ok is not None:
            names.add(str(r.ok.key_expr).rsplit("/", 1)[-1])
    return names


# ------------------------------------------------------------------------------------ stack


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_stack(workdir: Path) -> tuple[subprocess.Popen[bytes], str]:
    """`colonypick up --sim` on a free port in `workdir` (its own process group)."""
    port = _free_port()
    exe = Path(sys.executable).parent / "colonypick"
    log = open(workdir / "up.log", "wb")  # noqa: SIM115 - lives as long as the stack
    proc = subprocess.Popen([str(exe), "up", "--sim", "--port", str(port)], cwd=workdir,
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    return proc, f"tcp/127.0.0.1:{port}"


def stop_stack(proc: subprocess.Popen[bytes]) -> None:
    """SIGINT to the supervisor (it stops its children), then wait."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _session(endpoint: str, station: str, wait_s: float = 60.0) -> zenoh.Session:
    """A session to `endpoint`, tried again while a stack just started has no router yet."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return open_session(BusConfig(connect=[endpoint], station=station))
        except BusError:
            if time.monotonic() > deadline:
                raise
            time.sleep(1.0)


def main() -> int:
    """Run every probe, print the table and the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", default=None, help="a running station's router endpoint")
    ap.add_argument("--station", default="local")
    ap.add_argument("--timeout", type=float, default=15.0, help="per probe [s]")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON last")
    args = ap.parse_args()

    proc = None
    tmp = None
    endpoint = args.connect
    if endpoint is None:
        tmp = tempfile.TemporaryDirectory(prefix="bad-inputs-")
        proc, endpoint = start_stack(Path(tmp.name))
        print(f"started colonypick up --sim on {endpoint} in {tmp.name}", file=sys.stderr)
    keys = Keys(args.station)
    try:
        with _session(endpoint, args.station) as session:
            deadline = time.monotonic() + 180
            while _tokens(session, keys) != set(SERVICES):
                if time.monotonic() > deadline:
                    print("error: the stack did not come up", file=sys.stderr)
                    return 2
                time.sleep(1.0)
            before = services_alive(session, keys)
            todo = probes()
            outcomes: list[Outcome] = []
            for p in todo:
                o = send(session, keys, p, args.timeout)
                outcomes.append(o)
                if p.endpoint == "orchestrator/run" and o.kind == "accepted":
                    session.get(keys.endpoint("orchestrator", "control"),
                                payload=_j({"action": "abort"}), timeout=10.0)
                print(f"{o.kind:9s} {o.code:16s} {o.latency_ms:8.1f} ms  {p.endpoint:26s} "
                      f"{p.what}: {o.message}", flush=True)
            time.sleep(1.0)
            after = services_alive(session, keys)
            tokens = _tokens(session, keys)
    finally:
        if proc is not None:
            stop_stack(proc)
        if tmp is not None:
            tmp.cleanup()

    n = len(outcomes)
    count = {k: sum(o.kind == k for o in outcomes) for k in
             ("typed", "internal", "accepted", "untyped", "silent")}
    refused = sorted(o.latency_ms for o in outcomes if o.kind in ("typed", "internal"))
    p99 = refused[min(len(refused) - 1, math.ceil(0.99 * len(refused)) - 1)] if refused else 0.0
    alive = all(after[s] is not None and after[s] == before[s] for s in SERVICES) and (
        tokens == set(SERVICES))
    # a payload over the byte limit has to arrive before it can be counted: its time is the
    # transfer; the others are what the services spend
    small = sorted(o.latency_ms for o in outcomes if o.kind in ("typed", "internal")
                   and len(o.probe.header) + len(o.probe.blob or b"") <= 16 * MB)
    bomb = next(o for o in outcomes if o.probe.what.startswith("PNG bomb"))
    figures = {
        "requests": n,
        "typed_pct": round(100.0 * count["typed"] / n, 1),
        "internal": count["internal"],
        "accepted": count["accepted"],
        "untyped_or_silent": count["untyped"] + count["silent"],
        "refusal_ms_max": round(refused[-1], 1) if refused else None,
        "refusal_ms_p99": round(p99, 1),
        "refusal_ms_max_up_to_16MiB": round(small[-1], 1) if small else None,
        "png_bomb_ms": round(bomb.latency_ms, 1),
        "endpoints": len({o.probe.endpoint for o in outcomes}),
        "services_alive_same_pid": alive,
        "pids_before": before,
        "pids_after": after,
    }
    print(f"\n{n} malformed requests to {figures['endpoints']} queryables: "
          f"{figures['typed_pct']}% typed errors, {count['internal']} internal, "
          f"{count['accepted']} accepted, {figures['untyped_or_silent']} untyped or silent; "
          f"refusals max {figures['refusal_ms_max']} ms (of requests up to 16 MiB: "
          f"{figures['refusal_ms_max_up_to_16MiB']} ms), p99 {figures['refusal_ms_p99']} ms "
          f"(PNG bomb {figures['png_bomb_ms']} ms); every service alive with the same pid: "
          f"{alive}")
    if args.json:
        print(json.dumps(figures))
    ok = count["typed"] == n and alive
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
