"""The real stack in simulation: `colonypick up --sim` with the firmware in simavr, the rendered
camera, the trained U-Net and IK model.

- the demo picks a small scene and scores every pick;
- under `colonypick up`, each service is SIGKILLed in turn in the middle of one run (camera while
  hovering, vision while segmenting, then the orchestrator, ik and arm while picking): the run
  completes after the restarts with every planned colony picked exactly once (the journal).

These need the shipped weights; they are skipped on a checkout without them.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from colonypick.schemas.common import Empty
from colonypick.schemas.keys import Keys
from colonypick.schemas.orchestrator import ControlRequest, RunReply, RunRequest, StatusReply
from colonypick.services.common.bus import BusConfig, BusError, CallError, call, open_session
from colonypick.services.orchestrator.journal import Journal
from colonypick.stack.demo import station_config
from colonypick.stack.supervisor import colonypick_argv, free_port

REPO = Path(__file__).resolve().parents[2]
IK_MODEL = REPO / "services" / "ik" / "models" / "reference_arm" / "model.pt"
VISION_WEIGHTS = REPO / "services" / "vision" / "weights" / "default.pt"

pytestmark = pytest.mark.skipif(
    not (IK_MODEL.exists() and VISION_WEIGHTS.exists()),
    reason="the shipped IK model and U-Net weights are not in this checkout",
)


def small_scene(tmp: Path, n: int = 3) -> Path:
    from colonypick.sim.scene import load_scene, save_scene

    scene = load_scene()
    keep = set(scene.isolated(4e-3)[:n])
    # No marker writing on the lid: telling ink from colonies is the vision tests' business;
    # here every detection should be a colony, so a miss means the chain is wrong.
    plate = scene.plate.model_copy(update={"marker": 0})
    small = scene.model_copy(
        update={"plate": plate, "colonies": [c for c in scene.colonies if c.id in keep]}
    )
    path = tmp / "scene.yaml"
    save_scene(small, path)
    return path


@pytest.mark.slow  # CI runs the whole demo itself (.ci/wheel-demo)
def test_the_demo_picks_a_small_plate_inside_every_colony(tmp_path: Path) -> None:
    scene = small_scene(tmp_path, 3)
    proc = subprocess.run(
        colonypick_argv("demo", "--json", "--quiet", "--scene", str(scene),
                        "--runs-dir", str(tmp_path / "runs"), "--timeout", "300"),
        capture_output=True, text=True, timeout=420, cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    figs = json.loads(proc.stdout.strip().splitlines()[-1])
    assert figs["colonies_in_scene"] == 3
    assert figs["pickable"] >= 2
    assert figs["picked"] == figs["pickable"] and figs["failed"] == 0
    assert figs["inside_rate"] >= 0.95
    assert figs["touching_picked"] == 0
    assert figs["pick_error_mm_mean"] <= 1.0
    report = Path(figs["report"])
    text = report.read_text()
    assert (report.parent / "overlay.png").exists() and "| picked |" in text
    # with --quiet the services' logs go to a file; the last lines say everything stopped
    (log,) = (tmp_path / "runs" / ".demo").glob("*/services.log")
    assert log.read_text().rstrip().endswith("stopped router (0)")
    # every colony of the scene was hit (the scene is the ground truth, not vision's count)
    from colonypick.sim.scene import load_scene

    truth = load_scene(scene)
    (db,) = (tmp_path / "runs" / ".demo").glob("*/journal.sqlite")
    j = Journal(db)
    run_id = report.parent.name
    hit = [truth.colony_at(*p.reached_point[:2]) for p in j.picks(run_id)]
    assert {c.id for c in hit if c is not None} == {c.id for c in truth.colonies}


def _status(session, keys) -> StatusReply | None:
    try:
        return call(session, keys.orchestrator_status, Empty(), StatusReply, timeout_s=1.0)
    except CallError:
        return None


def _pids(port: int) -> dict[str, int]:
    out = subprocess.run(
        colonypick_argv("status", "--json", "--connect", f"tcp/127.0.0.1:{port}"),
        capture_output=True, text=True, timeout=30, cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    data = json.loads(out.stdout.strip().splitlines()[-1])
    return {s["service"]: s["pid"] for s in data["services"] if "pid" in s}


def _session(port: int, up: subprocess.Popen[bytes], tmp_path: Path) -> Any:
    """A client session on `up`'s router, once it listens (a loaded machine starts it late)."""
    deadline = time.monotonic() + 120
    while True:
        try:
            return open_session(BusConfig(connect=[f"tcp/127.0.0.1:{port}"]))
        except BusError:
            assert up.poll() is None, (tmp_path / "up.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "the router never came up"
            time.sleep(0.5)


ORDER = ["HOVER", "CAPTURE", "SEGMENT", "PLAN", "APPROACH", "SAMPLE", "RETRACT", "DISPENSE"]


def test_sigkill_each_service_mid_run_under_colonypick_up(tmp_path: Path) -> None:
    from colonypick.sim.scene import load_scene

    scene_path = small_scene(tmp_path, 3)
    scene = load_scene(scene_path)
    cfg = station_config(scene, str(scene_path), tmp_path, str(tmp_path / "runs"))
    cfg_path = tmp_path / "station.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg))
    port = free_port()
    log = open(tmp_path / "up.log", "w")  # noqa: SIM115
    up = subprocess.Popen(
        colonypick_argv("up", "--sim", "--port", str(port), "--config", str(cfg_path)),
        cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    keys = Keys("local")
    killed: list[str] = []
    try:
        with _session(port, up, tmp_path) as session:
            deadline = time.monotonic() + 240
            while set(_pids(port)) < {"camera", "vision", "ik", "arm", "orchestrator"}:
                assert time.monotonic() < deadline, (tmp_path / "up.log").read_text()[-3000:]
                time.sleep(1)
            run = call(session, keys.orchestrator_run, RunRequest(), RunReply, timeout_s=10)
            plan = [("camera", "HOVER", 0), ("vision", "SEGMENT", 0),
                    ("orchestrator", "APPROACH", 1), ("ik", "RETRACT", 1),
                    ("arm", "APPROACH", 2)]  # fmt: skip
            for victim, state, picked in plan:
                deadline = time.monotonic() + 180
                while True:
                    st = _status(session, keys)
                    if (
                        st is not None
                        and st.state in ORDER
                        and st.counts.picked >= picked
                        and (ORDER.index(st.state) >= ORDER.index(state))
                    ):
                        break
                    if st is not None and st.state in ("DONE", "FAULT"):
                        break
                    assert time.monotonic() < deadline, f"never reached {state} for {victim}"
                    time.sleep(0.05)
                if st is not None and st.state in ("DONE", "FAULT"):
                    break
                pid = _pids(port)[victim]
                os.kill(pid, signal.SIGKILL)
                killed.append(victim)
                deadline = time.monotonic() + 90
                while _pids(port).get(victim) in (None, pid):
                    assert time.monotonic() < deadline, f"{victim} did not come back"
                    time.sleep(0.5)
            # the arm service's restart rebooted its firmware: the run asks a person before
            # its next syringe decision (FAULT "...rebooted..."), who resumes, as here
            deadline = time.monotonic() + 300
            resumes = 0
            while True:
                st = _status(session, keys)
                if st is not None and st.state == "FAULT" and "rebooted" in (st.reason or ""):
                    assert resumes < 3, st
                    call(session, keys.orchestrator_control, ControlRequest(action="resume"),
                         StatusReply, timeout_s=10)  # fmt: skip
                    resumes += 1
                elif st is not None and st.state in ("DONE", "FAULT"):
                    break
                assert time.monotonic() < deadline, "the run did not finish"
                time.sleep(0.2)
        assert st.state == "DONE", st
        assert ("arm" in killed) == (resumes >= 1)  # a reboot is never passed over silently
        assert st.run_id == run.run_id
    finally:
        up.send_signal(signal.SIGTERM)
        code = up.wait(timeout=60)
        log.close()
    assert code == 0
    assert len(killed) >= 4, killed
    j = Journal(cfg["orchestrator"]["journal_path"])
    picks = j.picks(run.run_id)
    # every colony picked, but for one case: the arm's SIGKILL landed after a colony's sample was
    # drawn (the status read that set the kill off is late on a loaded machine), so its sample
    # went with the reboot's homing. That colony is failed, not drawn again, and keeps its well.
    failed = [p for p in picks if p.outcome != "picked"]
    assert len(failed) <= ("arm" in killed), [(p.colony_id, p.reason) for p in picks]
    for p in failed:
        assert p.outcome == "failed" and "sampled" in (p.reason or ""), p
        assert p.well is not None, p
    done = [p for p in picks if p.outcome == "picked"]
    assert done and len({p.well for p in picks if p.well}) == len([p for p in picks if p.well])
    hit = [scene.colony_at(p.reached_point[0], p.reached_point[1]) for p in done]
    ids = [c.id for c in hit if c is not None]
    assert len(ids) == len(done) and len(set(ids)) == len(ids)  # inside, each colony once
    text = (tmp_path / "up.log").read_text()
    for victim in killed:
        assert f"{victim} exited with -9" in text
