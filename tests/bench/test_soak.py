"""bench/soak.py end to end, at its smallest: one run on a random scene, the orchestrator
SIGKILLed while an aspirate is on the wire, the run resumed; the arm's ledger, not the journal,
says every pick happened once, into its own well, and the figure line is one JSON object.

Needs the shipped weights (the real stack in simulation); skipped on a checkout without them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.orchestrator.test_stack import IK_MODEL, REPO, VISION_WEIGHTS

pytestmark = pytest.mark.skipif(
    not (IK_MODEL.exists() and VISION_WEIGHTS.exists()),
    reason="the shipped IK model and U-Net weights are not in this checkout",
)

KEYS = {"runs", "picks", "picks_lost", "picks_doubled", "dispenses_doubled", "wells_reused",
        "kills", "elapsed_s"}  # fmt: skip


@pytest.mark.slow  # a smoke run of bench/soak.py, which is the deliverable
def test_one_run_with_the_orchestrator_killed_mid_aspirate_loses_and_doubles_nothing(
    tmp_path: Path,
) -> None:
    proc = subprocess.run(
        [sys.executable, str(REPO / "bench" / "soak.py"), "--runs", "1", "--colonies", "1",
         "--kills", "1", "--services", "orchestrator", "--phases", "aspirate", "--seed", "5",
         "--json", "--keep", str(tmp_path / "soak")],
        capture_output=True, text=True, timeout=300, cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert proc.stdout.strip(), proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(out) >= KEYS, out
    assert proc.returncode == 0, (out, proc.stderr[-3000:])
    assert out["runs"] == 1
    # the kill landed where it was asked, and the run went on past it
    assert out["kills"]["by_service"] == {"orchestrator": 1}, out
    assert out["kills"]["by_phase"] == {"aspirate": 1}, out
    assert out["picks_lost"] == out["picks_doubled"] == 0, out
    assert out["dispenses_doubled"] == out["wells_reused"] == 0, out
    # every colony the journal calls picked is one the arm drew and pushed into its well
    assert out["picks"] >= 1 and out["picks"] == out["journal_picked"], out
    ledger = (tmp_path / "soak" / "ledger.jsonl").read_text().splitlines()
    assert sum('"boot"' in line for line in ledger) == 1  # only the orchestrator died
