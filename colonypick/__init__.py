"""colonypick: a hobby robot arm, a USB camera and a syringe pipette as a microbial colony picker.

The processes are the services of ``colonypick.services`` (camera, vision, ik, arm, orchestrator),
meeting on the message contract of ``colonypick.schemas`` over Zenoh. ``colonypick.sim`` is the
simulated world, ``colonypick.stack`` starts a station on one machine.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("colonypick")
except PackageNotFoundError:  # a bare checkout, not installed
    __version__ = "dev"

__all__ = ["__version__"]
