"""The arm's device backend is a typed field: `serial` or `sim`, never a magic port value."""

from __future__ import annotations

import argparse
import logging

import pytest

from colonypick.services.arm.config import DEFAULT_PORT, ArmConfig
from colonypick.services.arm.service import load
from colonypick.services.common.config import ConfigError


def _args(tmp_path, yaml_text: str | None = None, **kw) -> argparse.Namespace:
    path = None
    if yaml_text is not None:
        path = tmp_path / "station.yaml"
        path.write_text(yaml_text)
    return argparse.Namespace(config=path, connect=None, listen=None, mode=None, station=None,
                              **kw)


def test_the_default_backend_is_the_serial_port():
    cfg = ArmConfig()
    assert cfg.backend == "serial" and cfg.port == DEFAULT_PORT


def test_sim_flag_sets_the_backend_and_leaves_the_port_alone(tmp_path):
    cfg = load(_args(tmp_path, "arm:\n  port: /dev/ttyUSB3\n", sim=True, port=None))
    assert cfg.backend == "sim" and cfg.port == "/dev/ttyUSB3"
    assert load(_args(tmp_path, sim=False, port=None)).backend == "serial"


def test_backend_sim_in_the_yaml(tmp_path):
    cfg = load(_args(tmp_path, "arm:\n  backend: sim\n", sim=False, port=None))
    assert cfg.backend == "sim"


def test_old_port_sim_reads_as_backend_sim_with_a_deprecation_warning(tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="colonypick.services.arm.config"):
        cfg = load(_args(tmp_path, "arm:\n  port: sim\n", sim=False, port=None))
    assert cfg.backend == "sim" and cfg.port == DEFAULT_PORT
    assert any("write `backend: sim`" in r.getMessage() for r in caplog.records)
    # the command line's --port sim too
    assert load(_args(tmp_path, sim=False, port="sim")).backend == "sim"


def test_an_unknown_backend_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="backend"):
        load(_args(tmp_path, "arm:\n  backend: usb\n", sim=False, port=None))
