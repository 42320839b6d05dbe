r"""The arm firmware's wire format: the only Python code that knows it (firmware/PROTOCOL.md).

A frame is one ASCII line: ``$<body>*<crc>\\n`` where ``<body>`` is ``<seq> <type>[ <arg>...]``
and ``<crc>`` is CRC-8/SMBUS (polynomial 0x07, init 0) of the body, two upper-case hex digits.
Positions are servo angles in centidegrees (0..18000 = 0..180 deg of the RC input).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

NCH = 5
"""Channels of the reference firmware (servo channels 0-4)."""

FULL_SCALE_CDEG = 18000
"""The RC scale: 0..18000 cdeg = pulse_min..pulse_max."""

NACK_CODES: dict[str, str] = {
    "frame": "not a frame (no '$', no '*XX', bad sequence number or command letter)",
    "crc": "checksum mismatch",
    "long": "line longer than the firmware's buffer",
    "cmd": "unknown command",
    "args": "missing or malformed arguments",
    "channel": "no such channel (or named twice)",
    "limit": "outside the channel's limits",
    "silent": "held after the host-silence watchdog stopped a motion: clear it with F first",
}
"""What each nack code of the firmware means."""

FLAG_WDT_RESET = 0x01
FLAG_UART_OVERRUN = 0x02
FLAG_STOPPED = 0x04
FLAG_BROWNOUT = 0x08
FLAG_HOST_SILENT = 0x10

_FRAME_RE = re.compile(rb"\$([0-9]{1,5}) ([A-Z])((?: [!-#%-)+-~]+)*)\*([0-9A-F]{2})")
"""A whole frame: its tokens are printable ASCII without space, `$` or `*` (as `encode` writes)."""

_TOKEN_RE = re.compile(r"[!-#%-)+-~]+")
"""An argument `encode` writes: printable ASCII without space, `*` or `$` (the frame's marks)."""

_INT_RE = re.compile(rb"-?[0-9]{1,10}")
_HEX_RE = re.compile(rb"[0-9A-Fa-f]{1,8}")

MAX_LINE = 512
"""The longest line `LineReader` keeps [bytes]; the firmware's longest reply is under 100."""


class ProtocolError(ValueError):
    """A line from the firmware that is not a valid frame."""


def crc8(data: bytes) -> int:
    """CRC-8/SMBUS (poly 0x07, init 0x00, no reflection, no final xor) of ``data``."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def encode(seq: int, cmd: str, *args: int | str) -> bytes:
    """Frame one host command: ``encode(7, "P")`` -> ``b"$7 P*XX"`` plus a line feed.

    seq: 0..65535; cmd: one upper-case letter; args: integers (or plain tokens) without spaces.
    """
    if not 0 <= seq <= 0xFFFF:
        raise ValueError(f"seq {seq} outside 0..65535")
    if len(cmd) != 1 or not "A" <= cmd <= "Z":
        raise ValueError(f"command {cmd!r} is not one upper-case letter")
    parts = [str(seq), cmd]
    for a in args:
        token = str(int(a)) if isinstance(a, int) else a
        if not isinstance(token, str) or not _TOKEN_RE.fullmatch(token):
            raise ValueError(f"bad argument {a!r}")
        parts.append(token)
    body = " ".join(parts).encode("ascii")
    return b"$" + body + b"*" + f"{crc8(body):02X}".encode("ascii") + b"\n"


@dataclass(frozen=True)
class Frame:
    """One decoded firmware line: seq, type letter (A, N, S, B) and the argument tokens."""

    seq: int
    kind: str
    args: tuple[str, ...]
    raw: bytes = field(repr=False, default=b"")


def decode(line: bytes) -> Frame:
    """Decode one line (with or without its line end); raise `ProtocolError` when it is invalid.

    Any bytes at all are refused with a `ProtocolError` (never another exception) unless they are
    exactly one frame: ASCII, `$`, a sequence number 0..65535, a type letter, tokens of printable
    ASCII, `*` and the CRC of the body in upper-case hex.
    """
    data = bytes(line).strip(b"\r\n")
    m = _FRAME_RE.fullmatch(data)
    if not m:
        raise ProtocolError(f"not a frame: {data[:80]!r}")
    body = data[1 : data.rindex(b"*")]
    if crc8(body) != int(m.group(4), 16):
        raise ProtocolError(f"bad checksum: {data[:80]!r}")
    seq = int(m.group(1))
    if seq > 0xFFFF:
        raise ProtocolError(f"seq out of range: {data[:80]!r}")
    args = tuple(a.decode("ascii") for a in m.group(3).split(b" ") if a)
    return Frame(seq=seq, kind=m.group(2).decode("ascii"), args=args, raw=bytes(line))


class LineReader:
    """Splits the bytes of the serial port into lines, however they arrive in chunks.

    `feed(chunk)` returns the complete lines (without their line feed; blank ones dropped) in
    order, each from its last `$` (a frame starts there: noise before it on the same line is
    dropped, as the firmware drops it). A line that grows past `max_line` bytes without a line
    feed is noise: what came before its last `$` is dropped, or all of it, and the line that
    finally ends there comes out as what is left (a fragment `decode` refuses). So memory stays
    bounded whatever the port sends, and a frame after noise is always found.
    """

    def __init__(self, max_line: int = MAX_LINE) -> None:
        """A reader keeping at most `max_line` bytes of an unfinished line."""
        if max_line < 1:
            raise ValueError("max_line must be >= 1")
        self.max_line = max_line
        self.dropped = 0
        """Bytes dropped as noise so far."""
        self._buf = bytearray()

    def feed(self, chunk: bytes) -> list[bytes]:
        """Add `chunk`; return the lines it completed."""
        self._buf += chunk
        lines: list[bytes] = []
        start = 0
        while (end := self._buf.find(b"\n", start)) >= 0:
            line = bytes(self._buf[start:end])
            mark = line.rfind(b"$")
            if mark > 0:  # a frame starts at its `$`, as the firmware restarts one there
                self.dropped += mark
                line = line[mark:]
            if line.strip():
                lines.append(line)
            start = end + 1
        del self._buf[:start]
        if len(self._buf) > self.max_line:
            mark = self._buf.rfind(b"$")
            keep = mark if mark >= 0 and len(self._buf) - mark <= self.max_line else len(self._buf)
            self.dropped += keep
            del self._buf[:keep]
        return lines

    @property
    def pending(self) -> int:
        """Bytes of the unfinished line held now."""
        return len(self._buf)


@dataclass(frozen=True)
class Status:
    """A status report: flags, which channels move, current and target positions [cdeg]."""

    flags: int
    moving_mask: int
    current_cdeg: tuple[int, ...]
    target_cdeg: tuple[int, ...]

    @property
    def moving(self) -> bool:
        """Any channel still moving."""
        return self.moving_mask != 0

    @property
    def stopped(self) -> bool:
        """Held by a stop command."""
        return bool(self.flags & FLAG_STOPPED)

    @property
    def host_silent(self) -> bool:
        """The firmware's host-silence watchdog stopped a motion (latched until ``F``)."""
        return bool(self.flags & FLAG_HOST_SILENT)

    def fault_names(self) -> list[str]:
        """Latched faults, by name."""
        names = []
        if self.flags & FLAG_WDT_RESET:
            names.append("watchdog_reset")
        if self.flags & FLAG_UART_OVERRUN:
            names.append("uart_overrun")
        if self.flags & FLAG_BROWNOUT:
            names.append("brownout")
        if self.flags & FLAG_HOST_SILENT:
            names.append("host_silent")
        return names


def _int(token: str, frame: Frame, base: int = 10) -> int:
    """One integer argument (decimal, or hex with `base` 16), or a `ProtocolError`."""
    pattern = _HEX_RE if base == 16 else _INT_RE
    if not pattern.fullmatch(token.encode("ascii", "replace")):
        raise ProtocolError(f"bad number {token!r} in {frame}")
    return int(token, base)


def parse_status(frame: Frame) -> Status:
    """The `Status` in an ``S`` frame (``flags moving c0 t0 c1 t1 ...``)."""
    if frame.kind != "S" or len(frame.args) < 2 or (len(frame.args) - 2) % 2:
        raise ProtocolError(f"not a status frame: {frame}")
    vals = [_int(a, frame) for a in frame.args[2:]]
    return Status(
        flags=_int(frame.args[0], frame, 16),
        moving_mask=_int(frame.args[1], frame, 16),
        current_cdeg=tuple(vals[0::2]),
        target_cdeg=tuple(vals[1::2]),
    )


@dataclass(frozen=True)
class ChannelConfig:
    """A channel as the firmware describes it (reply to ``C <ch>``), angles in cdeg."""

    channel: int
    pulse_min_us: int
    pulse_max_us: int
    hard_lo: int
    hard_hi: int
    lo: int
    hi: int
    vmax_cdeg_s: int
    amax_cdeg_s2: int
    home: int

    def pulse_us(self, cdeg: float) -> float:
        """The pulse width [us] this channel outputs at ``cdeg``."""
        return self.pulse_min_us + (self.pulse_max_us - self.pulse_min_us) * cdeg / FULL_SCALE_CDEG


def parse_channel(frame: Frame) -> ChannelConfig:
    """The `ChannelConfig` in an ``A C ...`` reply."""
    if frame.kind != "A" or not frame.args or frame.args[0] != "C" or len(frame.args) != 11:
        raise ProtocolError(f"not a channel reply: {frame}")
    v = [_int(a, frame) for a in frame.args[1:]]
    return ChannelConfig(*v)


@dataclass(frozen=True)
class Banner:
    """The boot banner: firmware name, version and the AVR reset cause (MCUSR)."""

    name: str
    version: str
    reset_cause: int

    @property
    def watchdog(self) -> bool:
        """The reset was the watchdog (a hung loop or a reboot command)."""
        return bool(self.reset_cause & 0x08)


def parse_banner(frame: Frame) -> Banner:
    """The `Banner` in a ``B`` frame."""
    if frame.kind != "B" or len(frame.args) != 3:
        raise ProtocolError(f"not a banner: {frame}")
    return Banner(frame.args[0], frame.args[1], _int(frame.args[2], frame, 16))
