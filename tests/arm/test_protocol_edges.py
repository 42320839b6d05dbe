"""Both sides of every bound of the serial protocol's host side (`services/arm/protocol.py`).

The sequence number's range, the command letter's, the status frame's shape and flags, and the
line reader's noise handling, each just inside and just outside: mutation testing
(`make mutants`) found these bounds moved by one without a test failing.
"""

from __future__ import annotations

import pytest

from colonypick.services.arm import protocol
from colonypick.services.arm.protocol import LineReader, ProtocolError


@pytest.mark.parametrize("seq", [0, 1, 65534, 65535])
def test_every_seq_of_the_range_encodes_and_decodes(seq: int) -> None:
    assert protocol.decode(protocol.encode(seq, "P")).seq == seq


@pytest.mark.parametrize("seq", [-1, 65536])
def test_a_seq_just_outside_the_range_is_refused(seq: int) -> None:
    with pytest.raises(ValueError, match="seq"):
        protocol.encode(seq, "P")


def test_a_received_seq_past_the_range_is_refused() -> None:
    body = b"65536 A"
    line = b"$" + body + b"*" + f"{protocol.crc8(body):02X}".encode() + b"\n"
    with pytest.raises(ProtocolError, match="seq out of range"):
        protocol.decode(line)


@pytest.mark.parametrize("cmd", ["A", "Z"])
def test_the_first_and_last_command_letters_encode(cmd: str) -> None:
    assert protocol.decode(protocol.encode(7, cmd)).kind == cmd


@pytest.mark.parametrize("cmd", ["@", "[", "a", "PP", ""])
def test_anything_but_one_upper_case_letter_is_refused(cmd: str) -> None:
    with pytest.raises(ValueError, match="command"):
        protocol.encode(7, cmd)


def test_the_checksum_covers_the_top_bit_of_every_byte() -> None:
    # known CRC-8 (poly 0x07, init 0) values, the firmware's crc8_update
    assert protocol.crc8(b"123456789") == 0xF4
    assert protocol.crc8(b"\x80") == 0x89 and protocol.crc8(b"\xff") == 0xF3


def _status(*args: str) -> protocol.Status:
    return protocol.parse_status(protocol.Frame(seq=0, kind="S", args=args, raw=b""))


def test_a_status_reads_its_flags_mask_and_channel_pairs() -> None:
    st = _status("1f", "a", "100", "200", "-5", "7")
    assert (st.flags, st.moving_mask) == (0x1F, 0xA)
    assert st.current_cdeg == (100, -5) and st.target_cdeg == (200, 7)
    assert st.moving and st.stopped and st.host_silent
    idle = _status("0", "0")
    assert (idle.current_cdeg, idle.target_cdeg) == ((), ())
    assert not idle.moving and not idle.stopped and not idle.host_silent
    one = _status("1", "1", "5", "6")
    assert one.moving and not one.stopped and not one.host_silent  # only the bit set counts
    assert _status("4", "0").stopped and not _status("4", "0").host_silent
    assert _status("10", "0").host_silent and not _status("10", "0").stopped


@pytest.mark.parametrize("args", [(), ("0",), ("0", "0", "5"), ("0", "0", "5", "6", "7")])
def test_a_status_of_the_wrong_shape_is_refused(args: tuple[str, ...]) -> None:
    with pytest.raises(ProtocolError, match="not a status frame"):
        _status(*args)
    with pytest.raises(ProtocolError):
        protocol.parse_status(protocol.Frame(seq=0, kind="A", args=("0", "0"), raw=b""))


def test_the_line_reader_keeps_each_line_from_its_last_dollar() -> None:
    r = LineReader()
    assert r.feed(b"$1 A*00\n$2 B*00\n") == [b"$1 A*00", b"$2 B*00"]
    assert r.feed(b"\n\r\n") == []  # blank lines are dropped, not returned
    assert r.feed(b"noise$3 C*00\nx") == [b"$3 C*00"] and r.dropped == 5
    assert r.feed(b"\n#$5 E*00\n") == [b"x", b"$5 E*00"] and r.dropped == 6  # one byte of noise
    assert r.feed(b"x") == []
    assert r.pending == 1
    assert r.feed(b"y\n") == [b"xy"]  # a line without `$` is kept whole (decode refuses it)
    assert r.feed(b"$4") == [] and r.feed(b" D*00\n") == [b"$4 D*00"]  # split across chunks
    assert r.pending == 0


def test_an_overlong_line_is_cut_to_its_last_frame_or_dropped() -> None:
    r = LineReader(max_line=10)
    assert r.feed(b"0123456789") == [] and r.pending == 10  # at the bound: kept
    assert r.feed(b"A") == [] and r.pending == 0 and r.dropped == 11  # past it, no `$`: dropped
    r = LineReader(max_line=10)
    assert r.feed(b"0123456789$12") == [] and r.pending == 3  # cut to its last `$`
    assert r.feed(b"\n") == [b"$12"]
    r = LineReader(max_line=10)
    assert r.feed(b"$0123456789") == [] and r.pending == 0  # the frame itself is too long
    r = LineReader(max_line=10)
    assert r.feed(b"xx$23456789") == [] and r.pending == 9  # 9 from its `$`: within the bound
    r = LineReader(max_line=10)
    assert r.feed(b"x$123456789") == [] and r.pending == 10  # 10 from its `$`: on the bound
