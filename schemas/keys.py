"""Every Zenoh key expression of colonypick, built from a station name.

Keys are `colonypick/<station>/<service>/<endpoint>` (docs/architecture.md, Keys). Use
`Keys(station)`; never write a key string by hand elsewhere. The endpoints, and so the attributes of
`Keys`, come from the table in `colonypick.schemas.endpoints`.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

from colonypick.schemas.endpoints import SERVICES, TABLE

__all__ = ["PREFIX", "SERVICES", "Keys", "check_station", "key", "parse_alive"]

PREFIX = "colonypick"

_STATION_RE = re.compile(r"^[a-z0-9][a-z0-9_-]*$")


def check_station(station: str) -> str:
    """Return `station` if it is a valid station name (lowercase letters, digits, `_`, `-`)."""
    if station != "*" and not _STATION_RE.match(station):
        raise ValueError(
            f"invalid station name {station!r}: use lowercase letters, digits, '_' and '-'"
        )
    return station


def key(station: str, service: str, endpoint: str) -> str:
    """The key expression of one endpoint, e.g. `key("local", "ik", "solve")`."""
    return f"{PREFIX}/{check_station(station)}/{service}/{endpoint}"


class Keys:
    """All keys of one station. `Keys("*")` gives wildcard keys that match every station.

    Every endpoint of the table is an attribute `<service>_<endpoint>` (`keys.arm_move`,
    `keys.camera_preview`, ...); `alive_all` matches every liveliness token of the station.
    The attributes are declared here so a type checker refuses a misspelt key; their values come
    from the table, and tests/common/test_endpoints.py holds the two to the same names.
    """

    station: str
    alive_all: str

    camera_capture: str
    camera_preview: str
    camera_info: str
    vision_segment: str
    vision_info: str
    ik_solve: str
    ik_fk: str
    ik_info: str
    arm_move: str
    arm_syringe: str
    arm_home: str
    arm_stop: str
    arm_state: str
    arm_info: str
    orchestrator_run: str
    orchestrator_control: str
    orchestrator_status: str
    orchestrator_destinations: str
    orchestrator_events: str
    orchestrator_info: str

    def __init__(self, station: str = "local") -> None:
        """The keys of `station` (a station name, or `*` for every station)."""
        self.station = check_station(station)
        for e in TABLE:
            setattr(self, e.attr, key(self.station, e.service, e.name))
        self.alive_all = f"{PREFIX}/{self.station}/alive/*"

    if not TYPE_CHECKING:  # a type checker must not see it, or it would accept any name

        def __getattr__(self, name: str) -> str:
            """Only reached for a name that is not an endpoint: say which ones exist."""
            if name.startswith("__"):
                raise AttributeError(name)
            known = ", ".join(e.attr for e in TABLE)
            raise AttributeError(f"Keys has no endpoint {name!r}; the endpoints are: {known}")

    def alive(self, service: str) -> str:
        """Liveliness token key of a service: `colonypick/<station>/alive/<service>`."""
        return f"{PREFIX}/{self.station}/alive/{service}"

    def info(self, service: str) -> str:
        """The `<service>/info` key every service answers."""
        return key(self.station, service, "info")

    def endpoint(self, service: str, endpoint: str) -> str:
        """Any endpoint of this station."""
        return key(self.station, service, endpoint)


def parse_alive(key_expr: str) -> tuple[str, str] | None:
    """(station, service) of a liveliness key, or None if it is not one."""
    parts = str(key_expr).split("/")
    if len(parts) == 4 and parts[0] == PREFIX and parts[2] == "alive":
        return parts[1], parts[3]
    return None
