"""The wire format in Python, against the examples the firmware is tested with too."""

from __future__ import annotations

from pathlib import Path

import pytest

from colonypick.services.arm import protocol

EXAMPLES = Path(__file__).resolve().parents[2] / "firmware" / "protocol_examples.txt"


def examples() -> list[tuple[bytes, bytes]]:
    pairs = []
    host = None
    for line in EXAMPLES.read_text().splitlines():
        if line.startswith("> "):
            host = line[2:].encode() + b"\n"
        elif line.startswith("< "):
            assert host is not None
            pairs.append((host, line[2:].encode() + b"\n"))
    return pairs


def test_crc8_is_crc8_smbus():
    # the catalogue check value of CRC-8/SMBUS (poly 0x07, init 0) for "123456789"
    assert protocol.crc8(b"123456789") == 0xF4
    assert protocol.crc8(b"") == 0


def test_every_firmware_reply_in_the_examples_decodes():
    for _host, reply in examples():
        f = protocol.decode(reply)
        assert f.kind in "ANSB"


def test_well_formed_host_frames_in_the_examples_are_what_encode_writes():
    checked = 0
    for host, _reply in examples():
        try:
            f = protocol.decode(host)
        except protocol.ProtocolError:
            continue  # the deliberately broken ones
        assert protocol.encode(f.seq, f.kind, *f.args) == host
        checked += 1
    assert checked >= 10


def test_the_broken_examples_are_refused_by_decode_too():
    broken = [h for h, r in examples() if protocol.decode(r).seq == 0]
    assert len(broken) == 3
    for h in broken:
        with pytest.raises(protocol.ProtocolError):
            protocol.decode(h)


def test_decode_rejects_a_flipped_bit():
    good = protocol.encode(42, "M", 0, 1, 4500)
    assert protocol.decode(good).args == ("0", "1", "4500")
    with pytest.raises(protocol.ProtocolError, match="checksum"):
        protocol.decode(good.replace(b"4500", b"4501"))


@pytest.mark.parametrize(
    "line", [b"", b"hello", b"$1 P", b"$ P*00", b"$1 p*00", b"$123456 P*00", b"1 P*0E"]
)
def test_decode_rejects_what_is_not_a_frame(line):
    with pytest.raises(protocol.ProtocolError):
        protocol.decode(line)


def test_encode_refuses_what_the_firmware_could_not_parse():
    with pytest.raises(ValueError):
        protocol.encode(70000, "P")
    with pytest.raises(ValueError):
        protocol.encode(1, "move")
    with pytest.raises(ValueError):
        protocol.encode(1, "M", "1 2")
    with pytest.raises(ValueError):
        protocol.encode(1, "M", "*")


def test_status_channel_and_banner_parse():
    body = b"0 S 05 03 100 200 300 300"
    st = protocol.parse_status(protocol.decode(b"$" + body + b"*" + _crc(body)))
    assert st.moving and st.stopped and st.fault_names() == ["watchdog_reset"]
    assert st.current_cdeg == (100, 300) and st.target_cdeg == (200, 300)
    body = b"3 A C 4 1000 2000 0 9000 0 9000 7200 30000 0"
    ch = protocol.parse_channel(protocol.decode(b"$" + body + b"*" + _crc(body)))
    assert ch.pulse_us(9000) == 1500.0 and ch.hard_hi == 9000
    body = b"0 B colonypick-arm 1.0.0 08"
    assert protocol.parse_banner(protocol.decode(b"$" + body + b"*" + _crc(body))).watchdog


def _crc(body: bytes) -> bytes:
    return f"{protocol.crc8(body):02X}".encode()
