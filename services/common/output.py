"""What a `colonypick` command writes where: with `--json`, stdout holds the JSON object alone.

`colonypick.cli.main` runs a command given `--json` inside `json_only()`: `sys.stdout` is the
terminal's stderr for the command's prints, progress and the services' logs, and `print_json`
writes the one JSON object to the real stdout. Without `--json`, `print_json` prints to stdout.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TextIO

__all__ = ["json_only", "print_json"]

_json_out: TextIO | None = None


def print_json(data: Any, indent: int | None = None) -> None:
    """Write `data` (a JSON-able value, or a string already JSON) as one object on stdout."""
    text = data if isinstance(data, str) else json.dumps(data, indent=indent)
    out = _json_out if _json_out is not None else sys.stdout
    out.write(text + "\n")
    out.flush()


@contextmanager
def json_only() -> Iterator[None]:
    """Within the block, everything but `print_json` goes to stderr."""
    global _json_out
    saved_out, saved_json = sys.stdout, _json_out
    _json_out = saved_out
    sys.stdout = sys.stderr
    try:
        yield
    finally:
        sys.stdout, _json_out = saved_out, saved_json
