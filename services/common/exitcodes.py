"""The exit codes of every `colonypick` command, in one table.

Scripts and CI read these numbers: `query`, `status`, `run`, `demo` and the service groups return
them. They are part of the command line's contract, so a number never changes meaning silently.
"""

from __future__ import annotations

from enum import IntEnum, unique
from typing import Final

__all__ = ["USAGE", "ExitCode"]


@unique
class ExitCode(IntEnum):
    """What a `colonypick` command's exit status means."""

    OK = 0
    """The command did what it was asked: a reply came, the run ended DONE, the demo picked all."""

    ERROR = 1
    """A service answered with a typed error reply, or the run or demo ended without success."""

    NO_REPLY = 2
    """No reply: nobody serves the key, or the service did not answer within the timeout."""

    NO_CONNECT = 3
    """No Zenoh session could be opened: the router is unreachable or the bus config is invalid."""

    INTERRUPTED = 130
    """Stopped by Ctrl-C (SIGINT), the shell's 128 + 2."""


USAGE: Final = ExitCode.NO_REPLY
"""A bad command line or configuration (argparse's own code, 2).

It shares 2 with NO_REPLY until usage errors get their own code; a module constant rather than an
enum alias, so `ExitCode` lists each number once.
"""
