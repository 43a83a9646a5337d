"""The CRC-16 of DYNAMIXEL Protocol 2.0: CRC-16/BUYPASS (polynomial 0x8005, initial value 0, no reflection, no
final xor), shared by the bus driver (services/arm_driver/hardware) and the protocol emulator (sim/dynamixel).

    crc16(data)            # the whole of data (bytes, bytearray, memoryview)
    crc16(buf, n)          # its first n bytes (a packet in a preallocated buffer, CRC field excluded)
    crc16(more, -1, crc)   # continuing from an earlier crc (a packet built in pieces)

One C call per packet (common/_dxlcrc.c) where the extension was built, else `crc16_py`, the table loop that
is its reference (the tests hold both and the dynamixel-sdk's updateCRC to the same values).
"""

from __future__ import annotations


def _make_table() -> tuple[int, ...]:
    # Table-driven MSB-first CRC: entry i is the CRC of the byte i shifted through the polynomial 8 times.
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x8005) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    return tuple(table)


TABLE = _make_table()


def crc16_py(data: bytes | bytearray | memoryview, n: int = -1, crc: int = 0) -> int:
    """The CRC of data[:n] (all of data when n < 0), continuing from crc: the Python reference."""
    if n > len(data):
        raise ValueError(f"crc16: n={n} is beyond the data's {len(data)} bytes")
    if not 0 <= crc <= 0xFFFF:
        raise ValueError(f"crc16: crc={crc} is not a 16-bit value")
    t = TABLE
    for b in (data if n < 0 else memoryview(data)[:n]):
        crc = ((crc << 8) & 0xFFFF) ^ t[((crc >> 8) ^ b) & 0xFF]
    return crc


try:
    from common._dxlcrc import crc16
except ImportError:  # pragma: no cover - depends on the install (no C compiler)
    crc16 = crc16_py

COMPILED = crc16 is not crc16_py
