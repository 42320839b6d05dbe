"""One YAML file per station, env overrides, command-line overrides, clear errors."""

from __future__ import annotations

import pytest
from pydantic import Field

from colonypick.services.common.config import ConfigError, ServiceConfig, load_config


class ArmLikeConfig(ServiceConfig):
    port: str = Field(default="sim", description="serial URL")
    baud: int = Field(default=115200, description="baud rate")


def test_file_then_env_then_flags(tmp_path, monkeypatch):
    f = tmp_path / "station.yaml"
    f.write_text(
        "bus:\n  connect: [tcp/10.0.0.2:7447]\n  station: bench1\narm:\n  port: /dev/ttyACM0\n"
    )
    cfg = load_config(ArmLikeConfig, f, "arm")
    assert (cfg.port, cfg.bus.station, cfg.bus.connect) == (
        "/dev/ttyACM0",
        "bench1",
        ["tcp/10.0.0.2:7447"],
    )
    monkeypatch.setenv("COLONYPICK_ARM__PORT", "/dev/ttyUSB0")
    monkeypatch.setenv("COLONYPICK_ARM__BAUD", "57600")
    monkeypatch.setenv("COLONYPICK_BUS__STATION", "bench2")
    cfg = load_config(ArmLikeConfig, f, "arm")
    assert (cfg.port, cfg.baud, cfg.bus.station) == ("/dev/ttyUSB0", 57600, "bench2")
    cfg = load_config(ArmLikeConfig, f, "arm", {"bus": {"station": "bench3", "connect": None}})
    assert cfg.bus.station == "bench3"
    assert cfg.bus.connect == ["tcp/10.0.0.2:7447"]


def test_bad_files_and_values_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(ArmLikeConfig, tmp_path / "missing.yaml", "arm")
    bad = tmp_path / "bad.yaml"
    bad.write_text("arm: [1, 2\n")
    with pytest.raises(ConfigError, match="YAML"):
        load_config(ArmLikeConfig, bad, "arm")
    typo = tmp_path / "typo.yaml"
    typo.write_text("arm:\n  prot: /dev/ttyACM0\n")
    with pytest.raises(ConfigError, match="prot"):
        load_config(ArmLikeConfig, typo, "arm")
    station = tmp_path / "station.yaml"
    station.write_text("bus:\n  station: Bad/Name\n")
    with pytest.raises(ConfigError, match="station"):
        load_config(ArmLikeConfig, station, "arm")


def test_paths_in_the_file_are_relative_to_the_file_and_others_to_the_caller(
    tmp_path, monkeypatch
):
    from colonypick.services.arm.config import ArmConfig
    from colonypick.services.ik.config import IKConfig
    from colonypick.services.orchestrator.config import OrchestratorConfig

    lab = tmp_path / "lab"
    lab.mkdir()
    f = lab / "station.yaml"
    f.write_text(
        "bus:\n  zenoh_config: ids/operator.json5\n"
        "arm:\n  calibration: cal/joint_map.yaml\n  port: /dev/ttyACM0\n"
        "ik:\n  extra_models: [models/cam, /opt/m]\n"
        "orchestrator:\n  runs_dir: runs\n"
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    arm = load_config(ArmConfig, "../lab/station.yaml", "arm")
    assert arm.calibration == lab / "cal" / "joint_map.yaml"
    assert arm.port == "/dev/ttyACM0"  # a device, not a file of the station: left as it is
    assert arm.bus.zenoh_config == str(lab / "ids" / "operator.json5")
    ik = load_config(IKConfig, f, "ik")
    assert ik.extra_models == [str(lab / "models" / "cam"), "/opt/m"]
    orch = load_config(OrchestratorConfig, f, "orchestrator")
    assert orch.runs_dir == str(lab / "runs")
    assert orch.journal_file() == str(lab / "runs" / "journal-local.sqlite")
    # a default, the environment and a flag stay relative to the caller
    assert load_config(OrchestratorConfig, None, "orchestrator").runs_dir == "runs"
    monkeypatch.setenv("COLONYPICK_ORCHESTRATOR__RUNS_DIR", "mine")
    assert load_config(OrchestratorConfig, f, "orchestrator").runs_dir == "mine"


def test_colonypick_config_names_the_file_when_no_flag_does(tmp_path, monkeypatch):
    f = tmp_path / "station.yaml"
    f.write_text("bus:\n  station: bench7\narm:\n  port: /dev/ttyUSB3\n")
    monkeypatch.setenv("COLONYPICK_CONFIG", str(f))
    cfg = load_config(ArmLikeConfig, None, "arm")
    assert (cfg.port, cfg.bus.station) == ("/dev/ttyUSB3", "bench7")
    other = tmp_path / "other.yaml"
    other.write_text("arm:\n  port: /dev/ttyS0\n")
    assert load_config(ArmLikeConfig, other, "arm").port == "/dev/ttyS0"  # the flag wins
    monkeypatch.setenv("COLONYPICK_CONFIG", str(tmp_path / "gone.yaml"))
    with pytest.raises(ConfigError, match=r"gone\.yaml"):
        load_config(ArmLikeConfig, None, "arm")


def test_the_example_station_file_is_valid_for_every_service():
    from pathlib import Path

    from colonypick.stack.supervisor import config_models

    example = Path(__file__).resolve().parents[2] / "config" / "station.example.yaml"
    text = example.read_text()
    for name, model in config_models().items():
        cfg = load_config(model, example, name)  # extra="forbid": a stale key fails here
        assert cfg.bus.station == "local"
    orch = load_config(config_models()["orchestrator"], example, "orchestrator")
    assert sorted(orch.destinations) == ["dish-1", "plate-1"]
    # the example's plate-1 is the shipped default plate, to the 0.1 mm it is written with
    from colonypick.services.orchestrator.config import OrchestratorConfig

    shipped = OrchestratorConfig().destinations["plate-1"].points()
    got = orch.destinations["plate-1"].points()
    import numpy as np

    assert np.abs(np.array(got) - np.array(shipped)).max() < 2e-4
    arm = load_config(config_models()["arm"], example, "arm")
    assert arm.calibration == example.parent / "calibration" / "joint_map.yaml"
    assert text.count("#") > 40  # it is the commented one


def test_up_refuses_a_bad_station_file_before_it_starts_anything(tmp_path):
    import subprocess

    from colonypick.stack.supervisor import colonypick_argv

    typo = tmp_path / "typo.yaml"
    typo.write_text("orchestrator:\n  agar_z: 0.01\n")
    proc = subprocess.run(
        colonypick_argv("up", "--sim", "--config", str(typo), "--port", "1"),
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 64, proc.stderr
    assert "agar_z" in proc.stderr and "orchestrator" in proc.stderr
    assert "router on" not in proc.stdout  # nothing was started


def test_a_bus_only_command_reads_the_station_files_bus_section(tmp_path):
    import argparse

    from colonypick.services.common.args import add_bus_flags, bus_config

    f = tmp_path / "station.yaml"
    f.write_text("bus:\n  station: bench9\n  connect: [tcp/10.1.2.3:7447]\narm:\n  port: /dev/x\n")
    p = argparse.ArgumentParser()
    add_bus_flags(p)
    bus = bus_config(p.parse_args(["--config", str(f)]))
    assert (bus.station, bus.connect) == ("bench9", ["tcp/10.1.2.3:7447"])
    bus = bus_config(p.parse_args(["--config", str(f), "--station", "b2"]))
    assert bus.station == "b2"
