"""One station, one orchestrator: a second one on the same journal, or a second stack on the same
port, is refused before it can run anybody's run twice.

The orchestrators here are real `colonypick serve orchestrator` processes on a real router; the
second `colonypick up` is the real command against a port something already listens on.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
from pathlib import Path

import yaml

from tests.conftest import ROOT, Router, colonypick_cmd, free_port, run_cli, wait_for


def _serve(cfg: Path, router: Router) -> subprocess.Popen[str]:
    return subprocess.Popen(
        colonypick_cmd("serve", "orchestrator", "--config", str(cfg), "--connect",
                       router.endpoint),
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )  # fmt: skip


def _alive(router: Router) -> bool:
    replies = router.session.liveliness().get("colonypick/local/alive/orchestrator", timeout=1.0)
    return any(r.ok is not None for r in replies)


def test_a_second_orchestrator_on_the_journal_is_refused_and_a_killed_ones_lock_goes_with_it(
    router: Router, tmp_path: Path
) -> None:
    cfg = tmp_path / "station.yaml"
    journal = tmp_path / "journal.sqlite"
    orch = {"journal_path": str(journal), "runs_dir": str(tmp_path / "runs")}
    cfg.write_text(yaml.safe_dump({"orchestrator": orch}))
    first = _serve(cfg, router)
    second = third = None
    try:
        assert wait_for(lambda: _alive(router), timeout=60), "the first orchestrator never came up"
        second = _serve(cfg, router)
        out, _ = second.communicate(timeout=60)
        assert second.returncode == 1, out
        assert f"another orchestrator (pid {first.pid}) has the journal" in out, out
        assert "Traceback" not in out  # a refusal, said in one line
        assert first.poll() is None  # the first one serves on
        # SIGKILL: no closer runs, the kernel drops the lock with the process
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        third = _serve(cfg, router)
        lock = tmp_path / "journal.sqlite.lock"
        # the killed one's token may linger a moment: wait for the third's own lock
        assert wait_for(lambda: third.poll() is not None or lock.read_text().strip()
                        == str(third.pid), timeout=60)  # fmt: skip
        assert third.poll() is None, third.communicate(timeout=5)[0]
        assert wait_for(lambda: _alive(router), timeout=60)
    finally:
        for p in (first, second, third):
            if p is not None and p.poll() is None:
                p.terminate()
                p.communicate(timeout=30)


def test_up_on_a_port_that_is_taken_refuses_before_it_starts_anything(tmp_path: Path) -> None:
    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        res = run_cli("up", "--sim", "--port", str(port), timeout=60)
    assert res.returncode == 1, res.stdout + res.stderr
    assert f"port {port} on 127.0.0.1 is taken" in res.stderr
    assert "colonypick up: router on" not in res.stdout  # nothing was started
