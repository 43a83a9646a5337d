"""Protocol 2.0 framing in sim/dynamixel/protocol.py checked against the real dynamixel-sdk's own CRC and
stuffing."""

from __future__ import annotations

import dynamixel_sdk as sdk
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common import dxl_crc
from sim.dynamixel import protocol as P

_SDK = sdk.PacketHandler(2.0)


def test_ping_packet_matches_the_e_manual_example() -> None:
    # ROBOTIS e-manual, Protocol 2.0 "Ping" example for ID 1: FF FF FD 00 01 03 00 01 19 4E
    assert P.frame(1, P.PING) == bytes.fromhex("FFFFFD0001030001194E")


@given(st.binary(max_size=300))
def test_crc_equals_the_sdk_crc(data: bytes) -> None:
    assert P.crc16(data) == _SDK.updateCRC(0, list(data), len(data))


@given(st.binary(max_size=300), st.integers(-1, 300), st.integers(0, 0xFFFF))
def test_compiled_and_python_crc_agree_on_prefixes_and_continuations(data: bytes, n: int, start: int) -> None:
    """common.dxl_crc's C path (where built) and its Python reference: the same CRC of data[:n] from any start
    value, for bytes, bytearray and memoryview alike; a continued CRC equals the CRC of the joined data."""
    n = min(n, len(data))
    want = dxl_crc.crc16_py(data, n, start)
    for buf in (data, bytearray(data), memoryview(data)):
        assert dxl_crc.crc16(buf, n, start) == want
    cut = len(data) // 2
    assert dxl_crc.crc16(data[cut:], -1, dxl_crc.crc16(data[:cut])) == dxl_crc.crc16(data)


def test_crc_refuses_a_length_beyond_the_data_and_a_start_beyond_16_bits() -> None:
    for crc in (dxl_crc.crc16, dxl_crc.crc16_py):
        with pytest.raises(ValueError, match="beyond"):
            crc(b"abc", 4)
        with pytest.raises(ValueError, match="16-bit"):
            crc(b"abc", -1, 0x10000)


def test_the_crc_is_compiled_where_the_extension_was_built() -> None:
    """The install builds common._dxlcrc wherever a C compiler is there (pyproject ext-modules); this
    machine's has one, so a silently missing build would show here."""
    import importlib.util

    if importlib.util.find_spec("common._dxlcrc") is None:
        pytest.skip("common._dxlcrc not built on this install (no C compiler): the Python CRC runs")
    assert dxl_crc.COMPILED


@given(st.lists(st.sampled_from([0x00, 0xFD, 0xFF, 0x55]), max_size=40))
def test_stuffing_round_trips_and_matches_the_sdk(params: list[int]) -> None:
    body = bytes([P.WRITE]) + bytes(params)
    stuffed = P.stuff(body)
    assert P.unstuff(stuffed) == body
    # the SDK stuffs a whole packet in place; compare its body
    n = len(body) + 2
    pkt = [0xFF, 0xFF, 0xFD, 0x00, 1, n & 0xFF, n >> 8, *body, 0, 0]
    out = _SDK.addStuffing(pkt)
    assert bytes(out[7:-2]) == stuffed


def test_reader_resynchronises_after_garbage_and_flags_bad_crc() -> None:
    good = P.frame(3, P.READ, bytes([132, 0, 4, 0]))
    bad = bytearray(P.frame(4, P.PING))
    bad[-1] ^= 0xFF
    reader = P.PacketReader()
    # split in odd places, with noise (including a false header start) between packets
    stream = b"\x00\xff\xff" + good + b"\xff\xfd\x12" + bytes(bad) + good
    packets = []
    for k in range(0, len(stream), 5):
        packets.extend(reader.feed(stream[k:k + 5]))
    assert [(p.dxl_id, p.inst, p.crc_ok) for p in packets] == [(3, P.READ, True), (4, P.PING, False),
                                                               (3, P.READ, True)]
    assert packets[0].params == bytes([132, 0, 4, 0])
    assert reader.garbage_bytes >= 5


def test_status_packet_decodes_with_the_sdk_rx_path() -> None:
    # a status whose parameters contain FF FF FD must come back unstuffed by the SDK
    pkt = list(P.status(7, P.ERR_DATA_RANGE, bytes([0xFF, 0xFF, 0xFD, 0x01])))
    assert len(pkt) == 11 + 4 + 1  # one stuffing byte
    out = _SDK.removeStuffing(pkt)
    assert out[8] == P.ERR_DATA_RANGE and out[9:13] == [0xFF, 0xFF, 0xFD, 0x01]
