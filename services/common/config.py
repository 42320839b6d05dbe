"""One YAML file for the whole station, one pydantic-settings model per service.

The file has one section per service plus a shared `bus` section::

    bus:
      connect: [tcp/192.168.1.10:7447]
      station: bench1
    vision:
      weights: /opt/colonypick/unet.pt
    arm:
      port: /dev/ttyACM0

Environment variables override the file: `COLONYPICK_<SECTION>__<FIELD>` (nested fields with `__`),
e.g. `COLONYPICK_ARM__PORT=/dev/ttyUSB0`, `COLONYPICK_BUS__STATION=bench2`; lists as JSON
(`COLONYPICK_BUS__CONNECT='["tcp/10.0.0.2:7447"]'`). Command-line flags override both.

Every section also takes `queue_depth` (queries an endpoint holds at most before it answers
`busy`) and `queue_depths` (per endpoint), e.g. `COLONYPICK_VISION__QUEUE_DEPTH=4`.

The file is the `--config` flag's, or else `COLONYPICK_CONFIG`'s. A relative path written in the
file (the fields each model names in `path_fields`, and `bus.zenoh_config`) is relative to the
file's folder, so a station file works from wherever a command runs; a relative path from the
environment or the command line, and the defaults (`runs_dir: runs`), are relative to the
caller's working directory. `config/station.example.yaml` is a commented station file.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import yaml
from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from colonypick.services.common.bus import DEFAULT_QUEUE_DEPTH, BusConfig

log = logging.getLogger(__name__)

Cfg = TypeVar("Cfg", bound="ServiceConfig")


class ConfigError(Exception):
    """The config file or an override is invalid."""


CONFIG_ENV = "COLONYPICK_CONFIG"
"""The station file used when a command is given no `--config`."""


class ServiceConfig(BaseSettings):
    """Base of every service's config: the bus plus the service's own fields."""

    model_config = SettingsConfigDict(extra="forbid", env_nested_delimiter="__")
    path_fields: ClassVar[tuple[str, ...]] = ()
    """Fields holding a file or folder: relative ones in the config file resolve against it."""

    bus: BusConfig = Field(default_factory=BusConfig, description="How to join the Zenoh network.")
    log_level: str = Field(default="INFO", description="Python log level of the service.")
    queue_depth: int = Field(
        default=DEFAULT_QUEUE_DEPTH,
        ge=1,
        le=4096,
        description="Queries each endpoint of the service holds at most, running ones included; "
        "past it a query is answered `busy` at once.",
    )
    queue_depths: dict[str, int] = Field(
        default_factory=dict,
        description="Per-endpoint bounds overriding `queue_depth`, e.g. {segment: 4, info: 16} "
        "(env: COLONYPICK_<SECTION>__QUEUE_DEPTHS='{\"segment\": 4}').",
    )

    @field_validator("queue_depths")
    @classmethod
    def _depths(cls, v: dict[str, int]) -> dict[str, int]:
        for name, depth in v.items():
            if not isinstance(depth, int) or isinstance(depth, bool) or not 1 <= depth <= 4096:
                raise ValueError(f"queue_depths[{name!r}] must be an integer in 1..4096")
        return v

    def depth_of(self, endpoint: str) -> int:
        """The queue bound of `endpoint` (its entry in `queue_depths`, else `queue_depth`)."""
        return self.queue_depths.get(endpoint, self.queue_depth)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        """Environment first, then the values read from the YAML file (passed as init kwargs)."""
        return (env_settings, init_settings)


def config_file(path: str | Path | None) -> Path | None:
    """The station file to read: `path`, else `COLONYPICK_CONFIG`, else None (defaults only)."""
    if path is not None:
        return Path(path)
    env = os.environ.get(CONFIG_ENV)
    return Path(env) if env else None


def _resolve_paths(
    values: dict[str, Any], names: tuple[str, ...], base: Path
) -> dict[str, Any]:
    """`values` with each relative path among `names` made absolute against `base`."""

    def one(v: Any) -> Any:
        if not isinstance(v, str | Path) or not str(v):
            return v
        p = Path(v).expanduser()
        return str(p if p.is_absolute() else base / p)

    out = dict(values)
    for name in names:
        if name in out:
            v = out[name]
            out[name] = [one(x) for x in v] if isinstance(v, list) else one(v)
    return out


def read_yaml(path: str | Path | None) -> dict[str, Any]:
    """The parsed config file (`path`, else `COLONYPICK_CONFIG`), or {} when there is none."""
    p = config_file(path)
    if p is None:
        return {}
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except FileNotFoundError as exc:
        raise ConfigError(f"config file not found: {p}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {p} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p} must hold a mapping of sections")
    return data


def _env_bus_values() -> dict[str, Any]:
    """`COLONYPICK_BUS__<FIELD>` values, which apply to every service's bus section."""
    prefix = "COLONYPICK_BUS__"
    out: dict[str, Any] = {}
    for name, raw in os.environ.items():
        if name.startswith(prefix):
            try:
                value = json.loads(raw)
            except ValueError:
                value = raw
            if not isinstance(value, list | bool) and name.endswith(("CONNECT", "LISTEN")):
                value = [raw]
            out[name[len(prefix) :].lower()] = value if isinstance(value, list | bool) else raw
    return out


def load_config(
    model: type[Cfg],
    path: str | Path | None,
    section: str,
    overrides: dict[str, Any] | None = None,
) -> Cfg:
    """Load one service's config from the YAML file section, the environment and `overrides`.

    Args:
        model: the service's `ServiceConfig` subclass.
        path: the YAML file, or None for defaults + environment.
        section: the section of the file (and the env prefix `COLONYPICK_<SECTION>__`).
        overrides: values from the command line (bus fields under the key `bus`), applied last.
    """
    data = read_yaml(path)
    where = config_file(path)
    base = where.resolve().parent if where is not None else Path.cwd()
    # `bus` is no service's own section: a bus-only command (run, status, query) takes the
    # shared bus section alone
    values: dict[str, Any] = {} if section == "bus" else dict(data.get(section) or {})
    if not isinstance(values, dict):
        raise ConfigError(f"the [{section}] section of {where} must be a mapping")
    values = _resolve_paths(values, model.path_fields, base)
    if "bus" in data or "bus" in values:
        shared = _resolve_paths(dict(data.get("bus") or {}), ("zenoh_config",), base)
        own = _resolve_paths(dict(values.get("bus") or {}), ("zenoh_config",), base)
        values["bus"] = {**shared, **own}
    env_bus = _env_bus_values()
    if env_bus:
        values["bus"] = {**dict(values.get("bus") or {}), **env_bus}
    env_model: type[Cfg] = type(  # the model with this section's env prefix
        model.__name__,
        (model,),
        {
            "model_config": SettingsConfigDict(
                **{**model.model_config, "env_prefix": f"COLONYPICK_{section.upper()}__"}
            )
        },
    )
    try:
        merged = env_model(**values).model_dump()
        for k, v in (overrides or {}).items():
            if k == "bus" and isinstance(v, dict):
                merged["bus"] = {**merged["bus"], **{a: b for a, b in v.items() if b is not None}}
            elif v is not None:
                merged[k] = v
        # Validate the final values once more, without reading the environment again.
        return _plain(model)(**merged)
    except ValidationError as exc:
        raise ConfigError(f"invalid [{section}] configuration: {exc}") from exc


def _plain(model: type[Cfg]) -> type[Cfg]:
    """`model` reading only its init arguments (no environment, no files)."""

    def sources(
        cls: type[BaseSettings],
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        **_: object,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings,)

    return type(model.__name__, (model,), {"settings_customise_sources": classmethod(sources)})
