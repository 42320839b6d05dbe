"""SIGKILL each service mid-run under the supervisor (`colonypick up`'s engine): the run completes
after the restart with every pickable colony picked exactly once, checked in the journal.

The router and the orchestrator are the real `colonypick router` / `colonypick serve orchestrator`
processes; camera, vision, ik and arm are the test doubles (tests/orchestrator/doubles.py), each
in its own process, so a kill loses its state as a real crash does.
"""

from __future__ import annotations

import io
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from colonypick.schemas.common import Empty
from colonypick.schemas.keys import Keys
from colonypick.schemas.orchestrator import RunReply, RunRequest, StatusReply
from colonypick.services.common.bus import BusConfig, CallError, call, open_session
from colonypick.services.orchestrator.journal import Journal
from colonypick.stack.supervisor import ChildSpec, Supervisor, colonypick_argv, free_port
from tests.orchestrator.doubles import orchestrator_yaml

COLONIES = [(0.010, 0.012, 0.0012), (-0.015, 0.004, 0.0010), (0.004, -0.018, 0.0015),
            (-0.008, -0.010, 0.0011)]  # fmt: skip


class Log(io.StringIO):
    def __init__(self) -> None:
        super().__init__()
        self.lock = threading.Lock()

    def write(self, s: str) -> int:
        with self.lock:
            return super().write(s)


def _stack(tmp: Path, port: int) -> tuple[list[ChildSpec], Path, Path]:
    endpoint = f"tcp/127.0.0.1:{port}"
    samples = tmp / "samples.jsonl"
    world = tmp / "world.json"
    world.write_text(json.dumps({"colonies": COLONIES, "move_s": 0.08, "segment_s": 0.6,
                                 "samples_path": str(samples)}))  # fmt: skip
    orch = orchestrator_yaml(tmp, endpoint, retry_wait_s=0.2, call_timeout_s=1.5)
    cfg = tmp / "station.yaml"
    cfg.write_text(yaml.safe_dump({"orchestrator": orch}))
    specs = [ChildSpec("router", colonypick_argv("router", "--listen", endpoint),
                       ready_tcp=("127.0.0.1", port))]  # fmt: skip
    for name in ("camera", "vision", "ik", "arm"):
        argv = [sys.executable, "-m", "tests.orchestrator.double_service", name,
                "--connect", endpoint, "--world", str(world)]  # fmt: skip
        specs.append(ChildSpec(name, argv))
    specs.append(
        ChildSpec("orchestrator", colonypick_argv("serve", "orchestrator", "--config", str(cfg)))
    )
    return specs, samples, Path(orch["runs_dir"]) / "journal-local.sqlite"


def _status(session, keys) -> StatusReply | None:
    try:
        return call(session, keys.orchestrator_status, Empty(), StatusReply, timeout_s=1.0)
    except CallError:
        return None


def _wait(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


# When to kill each victim so that the kill lands in the middle of its work.
KILL_WHEN = {
    # before the capture if we are quick enough, else while segmenting (0.6 s)
    "camera": lambda st: st.state in ("IDLE", "HOVER", "CAPTURE", "SEGMENT"),
    "vision": lambda st: st.state == "SEGMENT",
    "ik": lambda st: st.state in ("APPROACH", "RETRACT", "DISPENSE") and st.counts.picked >= 1,
    "arm": lambda st: st.state in ("APPROACH", "DISPENSE") and st.counts.picked >= 1,
    "orchestrator": lambda st: st.state in ("APPROACH", "SAMPLE") and st.counts.picked >= 1,
}


@pytest.mark.parametrize("victim", list(KILL_WHEN))
def test_sigkill_mid_run_then_the_run_completes_exactly_once(tmp_path: Path, victim: str) -> None:
    port = free_port()
    specs, samples, journal_path = _stack(tmp_path, port)
    log = Log()
    sup = Supervisor(specs, out=log, backoff_initial_s=0.3, stop_grace_s=3)
    keys = Keys("local")
    try:
        sup.start()
        with open_session(BusConfig(connect=[f"tcp/127.0.0.1:{port}"])) as session:
            _wait(lambda: _status(session, keys), 60, "the orchestrator")
            _wait(lambda: all(
                list(session.liveliness().get(keys.alive(n), timeout=0.5))
                for n in ("camera", "vision", "ik", "arm")), 60, "the doubles")  # fmt: skip
            run = call(session, keys.orchestrator_run, RunRequest(), RunReply, timeout_s=5)
            st = _wait(lambda: (s := _status(session, keys)) and KILL_WHEN[victim](s) and s,
                       60, f"the moment to kill {victim}")  # fmt: skip
            old = sup.kill(victim)
            sup.wait_running(victim, timeout_s=30, other_than=old)
            done = _wait(
                lambda: (s := _status(session, keys)) and s.state in ("DONE", "FAULT") and s,
                120,
                "the end of the run",
            )
        assert done.state == "DONE", (done, log.getvalue()[-3000:])
        assert done.run_id == run.run_id and st.run_id == run.run_id
        assert sup.restarts(victim) == 1
    finally:
        sup.stop()
    j = Journal(journal_path)
    picks = j.picks(run.run_id)
    assert j.run(run.run_id).state == "done"
    assert len(picks) == len(COLONIES)
    assert all(p.outcome == "picked" for p in picks), [(p.colony_id, p.reason) for p in picks]
    assert sorted(p.slot for p in picks) == list(range(len(COLONIES)))
    # every colony reached exactly once in the journal...
    hit = [int(np.argmin([np.hypot(p.reached_point[0] - x, p.reached_point[1] - y)
                          for x, y, _ in COLONIES])) for p in picks]  # fmt: skip
    assert sorted(hit) == list(range(len(COLONIES)))
    # ...and the arm aspirated at every colony, at most once more for the interrupted one
    pts = [json.loads(line) for line in samples.read_text().splitlines()]
    at = [int(np.argmin([np.hypot(p[0] - x, p[1] - y) for x, y, _ in COLONIES])) for p in pts]
    assert set(at) == set(range(len(COLONIES)))
    assert len(at) <= len(COLONIES) + 1
    assert f"{victim} exited with -9" in log.getvalue()
