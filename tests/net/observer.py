"""The tests' eyes inside the router's namespace: events and status as JSON lines on stdout.

`python observer.py --connect ENDPOINT [--station NAME]` subscribes to orchestrator/events and asks
orchestrator/status every 0.2 s; it prints one JSON object per line:

- `{"kind": "event", "event": {...}}` for every event;
- `{"kind": "status", "status": {...}}` whenever the state, reason, colony or counts change,
  `{"kind": "status", "status": null}` when the status goes unanswered (once per silence);
- `{"kind": "reply", "op": ..., "reply": {...}}` or `{"kind": "error", ...}` for a command.

Commands come on stdin, one per line: `run <RunRequest JSON>`, `abort`, `arm` (the latest
arm/state), `cut_on EVENT SKIP DEV` (`ip link set DEV down` in the observer's own namespace,
at once, on event EVENT after letting SKIP of them pass; a `cut` line says so), `quit`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time

from colonypick.schemas.arm import ArmState
from colonypick.schemas.common import Empty
from colonypick.schemas.keys import Keys
from colonypick.schemas.orchestrator import (
    ControlRequest,
    Event,
    RunReply,
    RunRequest,
    StatusReply,
)
from colonypick.services.common.bus import (
    BusConfig,
    CallError,
    Latest,
    call,
    decode_sample,
    open_session,
)

_out = threading.Lock()


def say(obj: dict) -> None:
    """One JSON line on stdout."""
    with _out:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()


def main() -> int:
    """Observe until `quit` or end of input."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--station", default="local")
    args = ap.parse_args()
    keys = Keys(args.station)
    stop = threading.Event()
    with open_session(BusConfig(connect=[args.connect], station=args.station)) as session:
        cut_on: list[tuple[str, int, str]] = []  # (event, how many to let pass, device)

        def on_event(sample: object) -> None:
            try:
                ev, _ = decode_sample(sample, Event)  # type: ignore[arg-type]
            except Exception as exc:  # a bad event is worth seeing too
                say({"kind": "bad_event", "error": str(exc)})
                return
            if cut_on and cut_on[0][0] == ev.event:
                name, skip, dev = cut_on[0]
                if skip > 0:
                    cut_on[0] = (name, skip - 1, dev)
                else:
                    # at once, in the callback: the command this event announces is in flight
                    proc = subprocess.run(["ip", "link", "set", dev, "down"], capture_output=True,
                                          text=True, timeout=20)  # fmt: skip
                    cut_on.clear()
                    say({"kind": "cut", "dev": dev, "rc": proc.returncode, "err": proc.stderr})
            say({"kind": "event", "t": time.time(), "event": ev.model_dump(mode="json")})

        sub = session.declare_subscriber(keys.orchestrator_events, on_event)
        arm_state = Latest(session, keys.arm_state, ArmState)

        def poll() -> None:
            last: object = ()
            while not stop.is_set():
                try:
                    st = call(session, keys.orchestrator_status, Empty(), StatusReply,
                              timeout_s=1.0)  # fmt: skip
                    now = st.model_dump(mode="json")
                    seen = {k: now[k] for k in ("state", "reason", "current_colony", "counts",
                                                "run_id", "missing_services")}  # fmt: skip
                except CallError:
                    now, seen = None, None
                if seen != last:
                    say({"kind": "status", "t": time.time(), "status": now})
                    last = seen
                stop.wait(0.2)

        poller = threading.Thread(target=poll, daemon=True)
        poller.start()
        say({"kind": "ready"})
        for line in sys.stdin:
            op, _, rest = line.strip().partition(" ")
            try:
                if op == "run":
                    req = RunRequest.model_validate_json(rest or "{}")
                    rep = call(session, keys.orchestrator_run, req, RunReply, timeout_s=10.0)
                    say({"kind": "reply", "op": op, "reply": rep.model_dump(mode="json")})
                elif op == "abort":
                    st = call(session, keys.orchestrator_control, ControlRequest(action="abort"),
                              StatusReply, timeout_s=10.0)  # fmt: skip
                    say({"kind": "reply", "op": op, "reply": st.model_dump(mode="json")})
                elif op == "cut_on":  # cut_on EVENT SKIP DEV: take DEV down at that event
                    name, skip, dev = rest.split()
                    cut_on[:] = [(name, int(skip), dev)]
                    say({"kind": "reply", "op": op, "reply": None})
                elif op == "arm":
                    latest = arm_state.get(max_age_s=2.0)
                    state = None if latest is None else latest[0].model_dump(mode="json")
                    say({"kind": "reply", "op": op, "reply": state})
                elif op == "quit":
                    break
            except Exception as exc:
                say({"kind": "error", "op": op, "error": f"{type(exc).__name__}: {exc}"})
        stop.set()
        poller.join(timeout=3)
        sub.undeclare()
        arm_state.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
