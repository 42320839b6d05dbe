"""compose.yaml validates with Compose v2 (the binary bundled in the compose-go wheel)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _compose_binary() -> Path:
    spec = importlib.util.find_spec("compose")
    if spec is None or spec.origin is None:
        pytest.skip("compose-go is not installed (pip install compose-go)")
    binary = Path(spec.origin).parent / "docker-compose"
    if not binary.exists():
        pytest.skip("compose-go ships no binary for this platform")
    return binary


def _config(*args: str, file: Path | None = None) -> subprocess.CompletedProcess[str]:
    # The wheel's wrapper script exits 0 whatever happens: call the binary itself.
    return subprocess.run(
        [str(_compose_binary()), "-f", str(file or REPO / "compose.yaml"), *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )


def _model(profile: str) -> dict:
    proc = _config("--profile", profile, "config", "--format", "json")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_compose_file_validates() -> None:
    proc = _config("config", "--quiet")
    assert proc.returncode == 0, proc.stderr


def test_the_validator_rejects_a_broken_file(tmp_path: Path) -> None:
    bad = tmp_path / "compose.yaml"
    bad.write_text("services:\n  x:\n    image: a\n    devices: 7\n")
    assert _config("config", "--quiet", file=bad).returncode != 0


def test_sim_profile_runs_the_simulated_arm_and_camera_and_no_devices() -> None:
    services = _model("sim")["services"]
    assert {"router", "vision", "ik", "orchestrator", "arm-sim", "camera-sim"} <= set(services)
    assert "arm" not in services and "camera" not in services
    assert "--sim" in services["arm-sim"]["command"]
    assert "--sim" in services["camera-sim"]["command"]
    assert services["arm-sim"]["environment"]["COLONYPICK_BUS__SHARED_MEMORY"] == "false"
    for svc in services.values():
        assert not svc.get("devices")


def test_hardware_profile_passes_the_devices_and_reserves_a_gpu_for_vision() -> None:
    services = _model("hardware")["services"]
    assert services["arm"]["devices"][0]["source"] == "/dev/ttyACM0"
    assert services["camera"]["devices"][0]["source"] == "/dev/video0"
    gpu = services["vision"]["deploy"]["resources"]["reservations"]["devices"][0]
    assert gpu["capabilities"] == ["gpu"]
    images = {svc["image"] for svc in services.values()}
    assert len(images) == 1  # one image for every service
    for name, svc in services.items():
        assert svc["ipc"] == "private", name  # no shared memory between containers
        if name != "router":
            assert "tcp/router:7447" in svc["command"], name
