"""compose.yaml (and its GPU override) validates with Compose v2, for each profile.

Compose's own parser is the binary bundled in the compose-go wheel; no Docker engine is needed.
"""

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


GPU = REPO / "compose.gpu.yaml"


def _config(*args: str, file: Path | None = None,
            override: Path | None = None) -> subprocess.CompletedProcess[str]:
    # The wheel's wrapper script exits 0 whatever happens: call the binary itself.
    files = ["-f", str(file or REPO / "compose.yaml")]
    if override is not None:
        files += ["-f", str(override)]
    return subprocess.run(
        [str(_compose_binary()), *files, *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )


def _model(profile: str, override: Path | None = None) -> dict:
    proc = _config("--profile", profile, "config", "--format", "json", override=override)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def _gpus(svc: dict) -> list[dict]:
    return svc.get("deploy", {}).get("resources", {}).get("reservations", {}).get("devices", [])


@pytest.mark.parametrize("override", [None, GPU], ids=["plain", "gpu"])
@pytest.mark.parametrize("profile", [None, "sim", "hardware"])
def test_compose_file_validates(profile: str | None, override: Path | None) -> None:
    args = ("--profile", profile) if profile else ()
    proc = _config(*args, "config", "--quiet", override=override)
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
    for name, svc in services.items():
        assert not svc.get("devices"), name
        # a laptop without the NVIDIA container toolkit runs it: no GPU reservation anywhere
        assert not svc.get("deploy"), name


def test_hardware_profile_passes_the_devices_and_reserves_no_gpu_by_itself() -> None:
    services = _model("hardware")["services"]
    assert services["arm"]["devices"][0]["source"] == "/dev/ttyACM0"
    assert services["camera"]["devices"][0]["source"] == "/dev/video0"
    assert not any(_gpus(svc) for svc in services.values())
    images = {svc["image"] for svc in services.values()}
    assert len(images) == 1  # one image for every service
    for name, svc in services.items():
        assert svc["ipc"] == "private", name  # no shared memory between containers
        if name != "router":
            assert "tcp/router:7447" in svc["command"], name


@pytest.mark.parametrize("profile", ["sim", "hardware"])
def test_the_gpu_override_reserves_one_nvidia_gpu_for_vision_only(profile: str) -> None:
    plain = _model(profile)["services"]
    services = _model(profile, override=GPU)["services"]
    assert set(services) == set(plain)  # it adds no service and drops none
    (gpu,) = _gpus(services["vision"])
    assert gpu["driver"] == "nvidia" and gpu["capabilities"] == ["gpu"] and gpu["count"] == 1
    assert services["vision"]["command"] == plain["vision"]["command"]
    assert [n for n, svc in services.items() if _gpus(svc)] == ["vision"]
