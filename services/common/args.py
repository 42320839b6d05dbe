"""The bus flags every command and service shares, and how they override the station config.

The flags are `--config`, `--connect`, `--listen`, `--mode`, `--station` and `--zenoh-config` (a
Zenoh JSON5 file such as a client config of `colonypick secure init`; its `connect` endpoints are
used unless `--connect` is given).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_bus_flags(parser: argparse.ArgumentParser) -> None:
    """Add `--config`, `--connect`, `--listen`, `--mode`, `--station` unless already there."""
    have = set(parser._option_string_actions)
    if "--config" not in have:
        parser.add_argument("--config", default=None, help="station YAML config file")
    if "--connect" not in have:
        parser.add_argument(
            "--connect",
            action="append",
            default=None,
            metavar="ENDPOINT",
            help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
        )
    if "--listen" not in have:
        parser.add_argument(
            "--listen",
            action="append",
            default=None,
            metavar="ENDPOINT",
            help="endpoint to listen on",
        )
    if "--mode" not in have:
        parser.add_argument("--mode", choices=["client", "peer"], default=None, help="Zenoh mode")
    if "--station" not in have:
        parser.add_argument("--station", default=None, help="station name (default: local)")
    if "--zenoh-config" not in have:
        parser.add_argument(
            "--zenoh-config",
            default=None,
            metavar="FILE",
            help="Zenoh JSON5 file (TLS identity, e.g. DIR/operator.json5 of `colonypick secure "
            "init`); its connect endpoints unless --connect is given",
        )


def bus_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The bus fields given on the command line, for `load_config(..., overrides=...)`."""
    bus: dict[str, Any] = {}
    for name in ("connect", "listen", "mode", "station", "zenoh_config"):
        value = getattr(args, name, None)
        if value is not None:
            bus[name] = value
    if "zenoh_config" in bus and not Path(bus["zenoh_config"]).is_file():
        from colonypick.services.common.config import ConfigError

        raise ConfigError(f"--zenoh-config: no such file: {bus['zenoh_config']}")
    if "zenoh_config" in bus and "connect" not in bus:
        bus["connect"] = _file_endpoints(bus["zenoh_config"])
    return {"bus": bus} if bus else {}


def _file_endpoints(path: str) -> list[str]:
    """The `connect` endpoints of a Zenoh JSON5 file; [] when it names none or cannot be read.

    An unreadable file is reported by the session that opens it, with Zenoh's own message.
    """
    import json

    import zenoh

    try:
        endpoints = json.loads(zenoh.Config.from_file(path).get_json("connect/endpoints"))
    except Exception:
        return []
    return [str(e) for e in endpoints] if isinstance(endpoints, list) else []


def bus_config(args: argparse.Namespace, section: str = "bus") -> Any:
    """The `BusConfig` for a command that is not a service (query, status, run)."""
    from colonypick.services.common.bus import BusConfig
    from colonypick.services.common.config import ServiceConfig, load_config

    cfg = load_config(ServiceConfig, getattr(args, "config", None), section, bus_overrides(args))
    return cfg.bus if isinstance(cfg.bus, BusConfig) else BusConfig.model_validate(cfg.bus)
