"""The exit codes of every `colonypick` command, in one table.

Scripts and CI read these numbers: `query`, `status`, `run`, `demo` and the service groups return
them (`colonypick --help` lists them too). They are part of the command line's contract, so a
number never changes meaning silently.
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

    USAGE = 64
    """A bad command line or configuration (BSD sysexits' EX_USAGE); argparse's own errors too."""

    INTERRUPTED = 130
    """Stopped by Ctrl-C (SIGINT), the shell's 128 + 2."""


USAGE: Final = ExitCode.USAGE
"""`ExitCode.USAGE` (64): a bad command line or configuration, never 2 (`NO_REPLY`)."""
