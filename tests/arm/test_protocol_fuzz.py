"""Property-based fuzzing of the serial wire format (hypothesis).

The host side: `protocol.decode` of any bytes returns a frame or raises `ProtocolError`, never
another exception, and within a deadline; the `parse_*` readers of a decoded frame the same;
`LineReader` splits any byte stream into the same lines however it is chunked, and keeps its
buffer bounded; every frame `encode` writes decodes back to itself. The firmware side (in simavr):
random bytes and corrupted frames on its serial port move nothing, and it still answers a ping.

Examples are derandomized (the same ones on every run, so CI is reproducible) and bounded.
"""

from __future__ import annotations

import contextlib
import os
from datetime import timedelta

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from colonypick.services.arm import protocol
from tests.arm.conftest import needs_toolchain

DERANDOMIZE = not os.environ.get("COLONYPICK_FUZZ_EXPLORE")
"""The same examples on every run, so a failure in CI reproduces anywhere (a random seed would find
new cases now and then, and fail a build that changed nothing). `COLONYPICK_FUZZ_EXPLORE=1` draws
new examples each run to explore; a failure then prints how to reproduce it."""

PURE = settings(
    max_examples=300,
    deadline=timedelta(milliseconds=250),  # a parser that hangs or backtracks fails here
    derandomize=DERANDOMIZE,
    print_blob=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

TOKEN = st.text(
    alphabet=st.characters(min_codepoint=0x21, max_codepoint=0x7E, exclude_characters="$*"),
    min_size=1,
    max_size=12,
)
SEQ = st.integers(min_value=0, max_value=0xFFFF)
LETTER = st.sampled_from([chr(c) for c in range(ord("A"), ord("Z") + 1)])
ARGS = st.lists(st.one_of(TOKEN, st.integers(-(10**6), 10**6)), max_size=8)


@st.composite
def valid_frames(draw: st.DrawFn) -> bytes:
    """A frame as `encode` writes it."""
    return protocol.encode(draw(SEQ), draw(LETTER), *draw(ARGS))


@st.composite
def corrupted(draw: st.DrawFn) -> bytes:
    """A valid frame with bytes flipped, dropped, inserted or the line cut short."""
    frame = bytearray(draw(valid_frames()))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "drop", "insert", "cut"]))
        if not frame:
            break
        i = draw(st.integers(0, len(frame) - 1))
        if op == "flip":
            frame[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "drop":
            del frame[i]
        elif op == "insert":
            frame.insert(i, draw(st.integers(0, 255)))
        else:
            del frame[i:]
    return bytes(frame)


LINES = st.one_of(
    st.binary(max_size=300),
    corrupted(),
    st.builds(lambda a, b: a + b, st.binary(max_size=40), valid_frames()),
    st.just(b"$" + b"9" * 5000 + b" P*00"),
)


def _reads_or_refuses(line: bytes) -> protocol.Frame | None:
    try:
        return protocol.decode(line)
    except protocol.ProtocolError:
        return None


@PURE
@given(LINES)
def test_decode_of_any_bytes_is_a_frame_or_a_protocol_error(line: bytes) -> None:
    frame = _reads_or_refuses(line)
    if frame is None:
        return
    # what it accepted is exactly one frame whose checksum holds
    assert 0 <= frame.seq <= 0xFFFF and "A" <= frame.kind <= "Z"
    again = protocol.decode(protocol.encode(frame.seq, frame.kind, *frame.args))
    assert (again.seq, again.kind, again.args) == (frame.seq, frame.kind, frame.args)
    for parse in (protocol.parse_status, protocol.parse_channel, protocol.parse_banner):
        with contextlib.suppress(protocol.ProtocolError):
            parse(frame)


@PURE
@given(corrupted())
def test_a_corrupted_frame_is_refused_unless_it_is_still_a_valid_frame(line: bytes) -> None:
    frame = _reads_or_refuses(line)
    if frame is not None:  # the corruption happened to give another valid frame (CRC matches)
        assert protocol.crc8(line.strip(b"\r\n")[1:-3]) == int(line.strip(b"\r\n")[-2:], 16)


@PURE
@given(SEQ, LETTER, ARGS)
def test_every_encoded_frame_decodes_to_itself(seq: int, kind: str, args: list) -> None:
    line = protocol.encode(seq, kind, *args)
    frame = protocol.decode(line)
    assert (frame.seq, frame.kind, frame.args) == (seq, kind, tuple(str(a) for a in args))
    crlf = protocol.decode(line.rstrip(b"\n") + b"\r\n")  # a CRLF line end too
    assert (crlf.seq, crlf.kind, crlf.args) == (frame.seq, frame.kind, frame.args)


@PURE
@given(
    st.lists(st.integers(-32768, 32767), min_size=0, max_size=10).filter(lambda v: len(v) % 2 == 0),
    st.integers(0, 0xFF),
    st.integers(0, 0x1F),
)
def test_a_status_frame_round_trips(vals: list[int], flags: int, moving: int) -> None:
    line = protocol.encode(0, "S", f"{flags:02X}", f"{moving:02X}", *vals)
    status = protocol.parse_status(protocol.decode(line))
    assert status.flags == flags and status.moving_mask == moving
    assert status.current_cdeg == tuple(vals[0::2]) and status.target_cdeg == tuple(vals[1::2])


READER_ARGS = st.one_of(
    st.lists(st.one_of(TOKEN, st.integers()), max_size=12),
    st.lists(st.one_of(TOKEN, st.integers()), min_size=10, max_size=10).map(lambda a: ["C", *a]),
    st.lists(st.one_of(TOKEN, st.integers()), min_size=3, max_size=3),
)


@PURE
@given(READER_ARGS, st.sampled_from(["S", "A", "B", "N"]))
@example(["C", "4", "x", *["0"] * 8], "A")
@example(["colonypick-arm", "1.0.0", "zz"], "B")
@example(["0x1", "00", "1_000", "2"], "S")
def test_the_frame_readers_refuse_junk_arguments_with_a_protocol_error(
    args: list, kind: str
) -> None:
    frame = protocol.decode(protocol.encode(1, kind, *args))
    for parse in (protocol.parse_status, protocol.parse_channel, protocol.parse_banner):
        with contextlib.suppress(protocol.ProtocolError):
            parse(frame)


def test_encode_refuses_tokens_decode_would_split_or_refuse() -> None:
    for bad in ("a\tb", "caf\u00e9", "", "x\n", "a$b", "1*2", "a b"):
        with pytest.raises(ValueError):
            protocol.encode(1, "M", bad)


@PURE
@given(
    st.lists(st.one_of(valid_frames(), st.binary(max_size=60)), max_size=12),
    st.lists(st.integers(1, 64), min_size=1, max_size=20),
)
def test_the_line_reader_gives_the_same_lines_however_the_bytes_are_chunked(
    parts: list[bytes], cuts: list[int]
) -> None:
    stream = b"".join(p if p.endswith(b"\n") else p + b"\n" for p in parts)
    lines = (line[max(line.rfind(b"$"), 0):] for line in stream.split(b"\n")[:-1])
    whole = [line for line in lines if line.strip()]
    reader = protocol.LineReader()
    got: list[bytes] = []
    i = 0
    k = 0
    while i < len(stream):
        n = cuts[k % len(cuts)]
        got += reader.feed(stream[i : i + n])
        assert reader.pending <= reader.max_line
        i += n
        k += 1
    assert got == whole and reader.pending == 0


@PURE
@given(st.binary(min_size=1, max_size=3000), valid_frames(), st.integers(1, 700))
def test_the_line_reader_stays_bounded_and_finds_a_frame_after_noise(
    noise: bytes, frame: bytes, chunk: int
) -> None:
    reader = protocol.LineReader(max_line=128)
    stream = noise.replace(b"\n", b"") + frame
    lines: list[bytes] = []
    for i in range(0, len(stream), chunk):
        lines += reader.feed(stream[i : i + chunk])
        assert reader.pending <= 128
    assert lines  # the frame's line always ends the stream
    # the frame after noise on the same line is found whole, however the bytes arrived
    assert lines[-1] == frame.rstrip(b"\n")
    assert protocol.decode(lines[-1]).raw == lines[-1]


# the firmware's parser, through simavr ------------------------------------------------------------

FIRMWARE = settings(
    max_examples=12,
    deadline=None,
    derandomize=DERANDOMIZE,
    print_blob=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

SAFE_CORRUPTED = corrupted().filter(lambda b: _reads_or_refuses(b) is None)
"""Corrupted frames that are no longer valid frames (a corruption that still is one could be a
real command: that is the checksum's business, not a fuzzer's)."""


@needs_toolchain
@FIRMWARE
@given(
    st.lists(st.one_of(st.binary(min_size=1, max_size=200), SAFE_CORRUPTED), min_size=1, max_size=4)
)
def test_the_firmware_survives_random_bytes_and_still_answers(driver, chunks: list[bytes]) -> None:
    before = driver.status()
    for chunk in chunks:
        driver.send_raw(chunk + b"\n", wait_s=0.02)
    driver.ping()
    after = driver.status()
    assert after.target_cdeg == before.target_cdeg and not after.moving  # nothing moved
    assert driver.resets == 0  # and nothing rebooted it


NOT_PRINTABLE = st.one_of(st.integers(0x00, 0x1F), st.integers(0x7F, 0xFF)).filter(
    lambda b: b not in (0x0A, 0x0D)  # a line end ends the line; a `\r` is ignored anywhere
)


@needs_toolchain
@FIRMWARE
@given(
    st.sampled_from([("P",), ("S",), ("M", "0", "0", "9000")]),
    NOT_PRINTABLE,
    st.integers(0, 40),
)
def test_the_firmware_refuses_a_frame_with_a_control_byte_even_when_its_crc_holds(
    sim, command: tuple[str, ...], byte: int, at: int
) -> None:
    import serial

    body = " ".join(("60001", *command)).encode()
    at = at % (len(body) + 1)
    body = body[:at] + bytes([byte]) + body[at:]  # the checksum covers the byte: only it is wrong
    port = serial.serial_for_url(sim.port, baudrate=115200, timeout=0.5)
    try:
        port.reset_input_buffer()
        port.write(b"$" + body + b"*" + f"{protocol.crc8(body):02X}".encode() + b"\n")
        reply = protocol.decode(port.readline())
    finally:
        port.close()
    assert (reply.seq, reply.kind, reply.args) == (0, "N", ("frame",)), (body, reply)
