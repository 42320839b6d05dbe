"""`colonypick ik dataset|train|eval|solve` as a user runs them (subprocesses)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import run_cli
from tests.ik.conftest import ROBOTS


@pytest.mark.slow  # train -> eval -> solve on a small dataset: 35 s, opt-in
def test_dataset_train_eval_solve(tmp_path: Path) -> None:
    urdf = str(ROBOTS / "gantry.urdf")
    data = tmp_path / "g.npz"
    r = run_cli("ik", "dataset", "--urdf", urdf, "--tip", "syringe_tip", "--n", "1500",
                "--out", str(data))
    assert r.returncode == 0, r.stderr
    assert data.exists() and "1500 samples" in r.stdout

    model = tmp_path / "model"
    r = run_cli("ik", "train", "--urdf", urdf, "--tip", "syringe_tip", "--dataset", str(data),
                "--epochs", "15", "--out", str(model), "--no-progress", "--json", timeout=120)
    assert r.returncode == 0, r.stderr
    metrics = json.loads(r.stdout.strip().splitlines()[-1])
    assert metrics["n_samples"] == 1500 and (model / "model.pt").exists()

    r = run_cli("ik", "eval", "--model", str(model), "--n", "200", "--json", timeout=120)
    assert r.returncode == 0, r.stderr
    figures = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("success_rate_0_1mm", "success_rate_1mm", "raw_error_mm_median",
                "error_mm_median", "error_mm_p99", "error_mm_max", "joint_error_deg_median",
                "latency_ms_median", "throughput_per_s", "unreachable_rejected_rate",
                "path_max_joint_step_deg", "n_targets"):
        assert key in figures, key
    assert figures["n_targets"] == 200
    assert figures["success_rate_0_1mm"] == 1.0
    assert figures["unreachable_rejected_rate"] == 1.0

    r = run_cli("ik", "solve", "--model", str(model), "0.1", "0.1", "0.05", "--json")
    assert r.returncode == 0, r.stderr
    answer = json.loads(r.stdout.strip().splitlines()[-1])
    assert answer["ok"] and abs(answer["joints"]["axis_z"] - 0.04) < 1e-4

    r = run_cli("ik", "solve", "--model", str(model), "1.0", "0.1", "0.05")
    assert r.returncode == 1 and "unreachable" in r.stderr


def test_train_refuses_a_dataset_of_another_robot(tmp_path: Path) -> None:
    data = tmp_path / "g.npz"
    assert run_cli("ik", "dataset", "--urdf", str(ROBOTS / "gantry.urdf"), "--tip",
                   "syringe_tip", "--n", "100", "--out", str(data)).returncode == 0
    r = run_cli("ik", "train", "--urdf", str(ROBOTS / "reference_arm.urdf"), "--tip",
                "syringe_tip", "--dataset", str(data), "--out", str(tmp_path / "m"))
    assert r.returncode == 64 and "another URDF" in r.stderr


def test_bad_urdf_on_the_command_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot")
    r = run_cli("ik", "dataset", "--urdf", str(bad), "--tip", "x", "--out", str(tmp_path / "d"))
    assert r.returncode == 64 and "does not parse" in r.stderr
    r = run_cli("ik", "dataset", "--urdf", str(ROBOTS / "gantry.urdf"), "--tip", "elbow",
                "--out", str(tmp_path / "d"))
    assert r.returncode == 64 and "no link named 'elbow'" in r.stderr
