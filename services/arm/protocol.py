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
}
"""What each nack code of the firmware means."""

FLAG_WDT_RESET = 0x01
FLAG_UART_OVERRUN = 0x02
FLAG_STOPPED = 0x04
FLAG_BROWNOUT = 0x08

_FRAME_RE = re.compile(r"^\$([0-9]{1,5}) ([A-Z])((?: [^ *]+)*)\*([0-9A-F]{2})$")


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
        if not token or " " in token or "*" in token or "$" in token:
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
    """Decode one line (with or without its line end); raise `ProtocolError` when it is invalid."""
    text = line.strip(b"\r\n").decode("ascii", errors="replace")
    m = _FRAME_RE.match(text)
    if not m:
        raise ProtocolError(f"not a frame: {text!r}")
    body = text[1 : text.rindex("*")].encode("ascii")
    if crc8(body) != int(m.group(4), 16):
        raise ProtocolError(f"bad checksum: {text!r}")
    seq = int(m.group(1))
    if seq > 0xFFFF:
        raise ProtocolError(f"seq out of range: {text!r}")
    return Frame(seq=seq, kind=m.group(2), args=tuple(m.group(3).split()), raw=bytes(line))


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

    def fault_names(self) -> list[str]:
        """Latched faults, by name."""
        names = []
        if self.flags & FLAG_WDT_RESET:
            names.append("watchdog_reset")
        if self.flags & FLAG_UART_OVERRUN:
            names.append("uart_overrun")
        if self.flags & FLAG_BROWNOUT:
            names.append("brownout")
        return names


def parse_status(frame: Frame) -> Status:
    """The `Status` in an ``S`` frame (``flags moving c0 t0 c1 t1 ...``)."""
    if frame.kind != "S" or len(frame.args) < 2 or (len(frame.args) - 2) % 2:
        raise ProtocolError(f"not a status frame: {frame}")
    try:
        vals = [int(a) for a in frame.args[2:]]
        return Status(
            flags=int(frame.args[0], 16),
            moving_mask=int(frame.args[1], 16),
            current_cdeg=tuple(vals[0::2]),
            target_cdeg=tuple(vals[1::2]),
        )
    except ValueError as exc:
        raise ProtocolError(f"bad status frame: {frame}") from exc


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
    v = [int(a) for a in frame.args[1:]]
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
    return Banner(frame.args[0], frame.args[1], int(frame.args[2], 16))
