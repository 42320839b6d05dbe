"""colonypick: a hobby robot arm, a USB camera and a syringe pipette as a microbial colony picker.

The processes are the services of ``colonypick.services`` (camera, vision, ik, arm, orchestrator),
meeting on the message contract of ``colonypick.schemas`` over Zenoh. ``colonypick.sim`` is the
simulated world, ``colonypick.stack`` starts a station on one machine, and ``Station``
(``colonypick.station``) is the Python client of a running station::

    from colonypick import Station

    with Station(connect="tcp/127.0.0.1:7447") as station:
        print(station.status())
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

try:
    __version__ = version("colonypick")
except PackageNotFoundError:  # a bare checkout, not installed
    __version__ = "dev"

if TYPE_CHECKING:
    from colonypick.station import (
        BusError,
        CallTimeout,
        NoReply,
        RemoteError,
        RunResult,
        RunTimeout,
        Station,
        StationError,
    )

# The client opens Zenoh; `import colonypick` alone (e.g. for __version__) must stay cheap.
_LAZY = {
    "Station", "StationError", "RemoteError", "NoReply", "CallTimeout", "RunResult", "RunTimeout",
    "BusError",
}  # fmt: skip


def __getattr__(name: str) -> Any:
    """Import the client on first use of one of its names."""
    if name in _LAZY:
        from colonypick import station

        return getattr(station, name)
    raise AttributeError(f"module 'colonypick' has no attribute {name!r}")


__all__ = [
    "BusError",
    "CallTimeout",
    "NoReply",
    "RemoteError",
    "RunResult",
    "RunTimeout",
    "Station",
    "StationError",
    "__version__",
]
