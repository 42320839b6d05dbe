"""Every Zenoh key expression of colonypick, built from a station name.

Keys are `colonypick/<station>/<service>/<endpoint>` (docs/architecture.md, Keys). Use
`Keys(station)`; never write a key string by hand elsewhere.
"""

from __future__ import annotations

import re

PREFIX = "colonypick"
SERVICES: tuple[str, ...] = ("camera", "vision", "ik", "arm", "orchestrator")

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
    """All keys of one station. `Keys("*")` gives wildcard keys that match every station."""

    def __init__(self, station: str = "local") -> None:
        self.station = check_station(station)
        s = self.station
        self.camera_capture = key(s, "camera", "capture")
        self.camera_preview = key(s, "camera", "preview")
        self.vision_segment = key(s, "vision", "segment")
        self.vision_info = key(s, "vision", "info")
        self.ik_solve = key(s, "ik", "solve")
        self.ik_fk = key(s, "ik", "fk")
        self.ik_info = key(s, "ik", "info")
        self.arm_move = key(s, "arm", "move")
        self.arm_syringe = key(s, "arm", "syringe")
        self.arm_home = key(s, "arm", "home")
        self.arm_stop = key(s, "arm", "stop")
        self.arm_state = key(s, "arm", "state")
        self.arm_info = key(s, "arm", "info")
        self.orchestrator_run = key(s, "orchestrator", "run")
        self.orchestrator_control = key(s, "orchestrator", "control")
        self.orchestrator_status = key(s, "orchestrator", "status")
        self.orchestrator_events = key(s, "orchestrator", "events")
        self.orchestrator_info = key(s, "orchestrator", "info")
        self.camera_info = key(s, "camera", "info")
        self.alive_all = f"{PREFIX}/{s}/alive/*"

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
