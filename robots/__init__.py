"""The URDFs of the arms colonypick knows (see ``README.md`` here), shipped as package data.

`urdf(name)` is the path of one of them, in a checkout or an installed package alike.
"""

from __future__ import annotations

from pathlib import Path

ROBOTS_DIR = Path(__file__).resolve().parent


def urdf(name: str) -> Path:
    """The path of a shipped URDF by its stem, e.g. ``urdf("reference_arm")``."""
    path = ROBOTS_DIR / f"{name}.urdf"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in ROBOTS_DIR.glob("*.urdf")))
        raise FileNotFoundError(f"no shipped URDF named {name!r} (known: {known})")
    return path
