"""compose.yaml (and its GPU and secure overrides) validates with Compose v2, for each profile.

Compose's own parser is the binary bundled in the compose-go wheel; no Docker engine is needed.
"""

from __future__ import annotations

import importlib.util
import json
import os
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
SECURE = REPO / "compose.secure.yaml"


def _config(*args: str, file: Path | None = None, override: Path | None = None,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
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
        env={**os.environ, **(env or {})},
    )


def _model(profile: str, override: Path | None = None, env: dict[str, str] | None = None
           ) -> dict:
    proc = _config("--profile", profile, "config", "--format", "json", override=override,
                   env=env)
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


@pytest.fixture(scope="module")
def secure_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder made by `colonypick secure init` (what compose.secure.yaml mounts)."""
    from colonypick.secure import init

    d = tmp_path_factory.mktemp("compose") / "lab-secure"
    init(d)
    return d


@pytest.mark.parametrize("profile", ["sim", "hardware"])
def test_the_secure_override_runs_every_service_as_its_identity_over_mtls(
        profile: str, secure_dir: Path) -> None:
    env = {"COLONYPICK_SECURE_DIR": str(secure_dir)}
    plain = _model(profile)["services"]
    services = _model(profile, override=SECURE, env=env)["services"]
    assert set(services) == set(plain)
    for name, svc in services.items():
        cmd = svc["command"]
        zc = Path(cmd[cmd.index("--zenoh-config") + 1])
        if name == "router":
            assert zc == secure_dir / "router.json5" and "--listen" not in cmd  # the file's tls
            continue
        identity = name.removesuffix("-sim")
        assert cmd[:3] == ["colonypick", "serve", identity], name
        assert zc == secure_dir / f"{identity}.json5" and zc.is_file(), name
        assert cmd[cmd.index("--connect") + 1] == "tls/router:7447", name
        assert ("--sim" in cmd) == ("--sim" in plain[name]["command"]), name
    # the plain file's own mounts stay (the orchestrator's runs, the config)
    assert {v["target"] for v in plain["orchestrator"]["volumes"]} <= {
        v["target"] for v in services["orchestrator"]["volumes"]}


def _identity(name: str, svc: dict) -> str:
    cmd = svc["command"]
    return Path(cmd[cmd.index("--zenoh-config") + 1]).stem


def _secrets(secure_dir: Path, svc: dict) -> set[Path]:
    """What `svc` mounts from the secure folder (each at its own path, read-only)."""
    out = set()
    for v in svc.get("volumes", []):
        if Path(v["source"]).is_relative_to(secure_dir) or Path(v["target"]).is_relative_to(
                secure_dir):
            assert v["type"] == "bind" and v["source"] == v["target"], v  # the paths hold
            assert v["read_only"], v
            out.add(Path(v["source"]))
    return out


@pytest.mark.parametrize("profile", ["sim", "hardware"])
def test_each_secure_service_mounts_only_its_own_key_and_config(profile: str, secure_dir: Path
                                                                 ) -> None:
    """The CA's key and the other identities' keys are in no container."""
    env = {"COLONYPICK_SECURE_DIR": str(secure_dir)}
    services = _model(profile, override=SECURE, env=env)["services"]
    # `operator` (profile "operator", the CLI's identity, run on demand) too
    services["operator"] = _model("operator", override=SECURE, env=env)["services"]["operator"]
    keys = set(secure_dir.rglob("*-key.pem")) | {secure_dir / "ca-key.pem"}
    assert len(keys) > 2
    for name, svc in services.items():
        identity = _identity(name, svc)
        got = _secrets(secure_dir, svc)
        zc = secure_dir / f"{identity}.json5"
        tls = json.loads("\n".join(zc.read_text().splitlines()[1:]))["transport"]["link"]["tls"]
        named = {Path(v) for k, v in tls.items() if isinstance(v, str) and v.startswith("/")}
        # exactly the CA's certificate, its own key pair and its own config: what its file names
        assert got == named | {zc}, (name, sorted(map(str, got)))
        assert got & keys == {secure_dir / "certs" / f"{identity}-key.pem"}, name
        assert secure_dir / "ca-key.pem" not in got, name


def test_the_secure_override_wants_the_folder_named() -> None:
    env = {k: v for k, v in os.environ.items() if k != "COLONYPICK_SECURE_DIR"}
    proc = subprocess.run(
        [str(_compose_binary()), "-f", str(REPO / "compose.yaml"), "-f", str(SECURE),
         "config", "--quiet"],
        capture_output=True, text=True, timeout=60, cwd=REPO, env=env)
    assert proc.returncode != 0 and "COLONYPICK_SECURE_DIR" in proc.stderr
