"""The live page's figures: bus event to the page's DOM, the page's weight, the view's CPU.

    .venv/bin/python bench/view.py [--events 200] [--json]

A router and `colonypick view` (a subprocess, as a lab runs it) on loopback; Debian's chromium
(Playwright) opens the page. The bench publishes `orchestrator/events` samples one at a time,
each stamped with `time.time()` as it leaves, and the page's `MutationObserver` on the event log
notes `Date.now()` when its line appears: the latency is the difference (one machine, one
clock), median and p95. Then 4 Hz camera previews (320x240 JPEG) stream for 10 s and the view
process's CPU is read from /proc (user + system time over wall time). The page's weight is the
bytes of its HTML, JS and CSS as served. The last stdout line is one JSON object.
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
import urllib.request
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from colonypick.schemas.camera import FrameHeader  # noqa: E402
from colonypick.schemas.orchestrator import Event  # noqa: E402
from colonypick.services.common import bus  # noqa: E402
from colonypick.stack.supervisor import colonypick_argv, free_port  # noqa: E402

CHROMIUM = "/usr/bin/chromium"


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    """Run the bench; print the figures, the JSON last."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", type=int, default=200, help="events to time")
    ap.add_argument("--json", action="store_true", help="only the JSON line on stdout")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    port, http = free_port(), free_port()
    router = subprocess.Popen(colonypick_argv("router", "--listen", f"tcp/127.0.0.1:{port}"),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    view = None
    try:
        time.sleep(1.0)
        view = subprocess.Popen(
            colonypick_argv("view", "--port", str(http), "--connect", f"tcp/127.0.0.1:{port}"),
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        url = f"http://127.0.0.1:{http}/"
        deadline = time.monotonic() + 60
        while True:
            try:
                urllib.request.urlopen(url, timeout=2).read()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.3)
        weight = sum(
            len(urllib.request.urlopen(url + p, timeout=5).read())
            for p in ("", "static/app.js", "static/style.css")
        )
        session = bus.open_session(bus.BusConfig(connect=[f"tcp/127.0.0.1:{port}"]))
        events = session.declare_publisher("colonypick/local/orchestrator/events")
        previews = session.declare_publisher("colonypick/local/camera/preview")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            page = browser.new_page()
            page.goto(url)
            page.wait_for_selector("[data-testid=events]", state="attached")
            page.evaluate("""() => {
                window.seen = {};
                new MutationObserver((ms) => { for (const m of ms) for (const n of m.addedNodes) {
                    const k = /bench (\\d+)/.exec(n.textContent);
                    if (k) window.seen[k[1]] = Date.now();
                }}).observe(document.querySelector('[data-testid=events]'), {childList: true});
            }""")
            time.sleep(2.0)  # the stream is open
            sent: dict[int, float] = {}
            for k in range(args.events):
                sent[k] = time.time()
                bus.publish(events, Event(stamp=sent[k], event=f"bench {k}.completed",
                                          state="IDLE"))  # fmt: skip
                time.sleep(0.02)
            page.wait_for_function(f"Object.keys(window.seen).length >= {args.events}",
                                   timeout=60_000)  # fmt: skip
            seen = page.evaluate("window.seen")
            lat = sorted((seen[str(k)] / 1000 - sent[k]) * 1000 for k in sent)
            # previews: 4 Hz for 10 s, the view's CPU meanwhile
            import cv2

            img = np.random.default_rng(0).integers(0, 255, (240, 320, 3), np.uint8)
            jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 70])[1].tobytes()
            header = FrameHeader(seq=0, stamp=time.time(), width=320, height=240,
                                 encoding="image/jpeg", source="sim")  # fmt: skip
            c0, w0 = _cpu_s(view.pid), time.monotonic()
            while time.monotonic() - w0 < 10.0:
                bus.publish(previews, header, jpeg)
                time.sleep(0.25)
            cpu = (_cpu_s(view.pid) - c0) / (time.monotonic() - w0)
            browser.close()
        session.close()
    finally:
        for p in (view, router):
            if p is not None:
                p.send_signal(signal.SIGTERM)
                p.wait(timeout=30)
    out = {
        "events": len(lat),
        "event_to_dom_ms_median": round(statistics.median(lat), 1),
        "event_to_dom_ms_p95": round(lat[int(0.95 * (len(lat) - 1))], 1),
        "page_kb": round(weight / 1024, 1),
        "view_cpu_percent_previews_4hz": round(100 * cpu, 1),
    }
    if not args.json:
        for k, v in out.items():
            print(f"{k}: {v}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
