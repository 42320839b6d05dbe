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
