"""DYNAMIXEL Protocol 2.0 framing: CRC-16, byte stuffing, instruction parsing and status-packet building.

Packet layout (both directions): FF FF FD 00 | ID | LEN_L LEN_H | INST | params... | CRC_L CRC_H, where LEN
counts INST + params + CRC. Inside INST..params the sequence FF FF FD is followed by an extra FD on the wire
(stuffing), and the CRC covers the stuffed bytes. The CRC is CRC-16 with polynomial 0x8005, initial value 0,
no reflection.

Pure functions and one incremental parser; no I/O. The emulator and the tests share them.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

from common.dxl_crc import crc16 as _crc16

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_ID = 0xFC
MAX_PACKET_LENGTH = 1024  # LEN field; larger means we lost sync

# Instructions
PING = 0x01
READ = 0x02
WRITE = 0x03
REG_WRITE = 0x04
ACTION = 0x05
FACTORY_RESET = 0x06
REBOOT = 0x08
CLEAR = 0x10
STATUS = 0x55
SYNC_READ = 0x82
SYNC_WRITE = 0x83
FAST_SYNC_READ = 0x8A
BULK_READ = 0x92
BULK_WRITE = 0x93
FAST_BULK_READ = 0x9A

# Status-packet error byte: bit 7 is the hardware-alert flag, bits 0-6 the error number.
ERR_NONE = 0x00
ERR_RESULT_FAIL = 0x01
ERR_INSTRUCTION = 0x02
ERR_CRC = 0x03
ERR_DATA_RANGE = 0x04
ERR_DATA_LENGTH = 0x05
ERR_DATA_LIMIT = 0x06
ERR_ACCESS = 0x07
ERR_ALERT = 0x80

ERROR_NAMES = {ERR_RESULT_FAIL: "result_fail", ERR_INSTRUCTION: "instruction", ERR_CRC: "crc",
               ERR_DATA_RANGE: "data_range", ERR_DATA_LENGTH: "data_length", ERR_DATA_LIMIT: "data_limit",
               ERR_ACCESS: "access"}


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/BUYPASS (poly 0x8005, init 0), the checksum of DYNAMIXEL Protocol 2.0. Pass `crc` to
    continue (common.dxl_crc: one C call where it was built)."""
    return _crc16(data, -1, crc)


def stuff(body: bytes | bytearray) -> bytes:
    """Insert FD after every FF FF FD in INST+params. Looking back only inside the body is enough: the two
    bytes before it are LEN_L LEN_H, and LEN never reaches FF FF."""
    if b"\xff\xff\xfd" not in body:
        return bytes(body)
    out = bytearray()
    i = 0
    n = len(body)
    while i < n:
        out.append(body[i])
        if body[i] == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF:
            out.append(0xFD)
        i += 1
    return bytes(out)


def unstuff(body: bytes | bytearray) -> bytes:
    """Remove the FD that follows every FF FF FD in a stuffed INST+params body."""
    if b"\xff\xff\xfd\xfd" not in body:
        return bytes(body)
    out = bytearray()
    i = 0
    n = len(body)
    while i < n:
        out.append(body[i])
        if body[i] == 0xFD and i >= 2 and body[i - 1] == 0xFF and body[i - 2] == 0xFF and i + 1 < n \
                and body[i + 1] == 0xFD:
            i += 1  # skip the stuffing byte
        i += 1
    return bytes(out)


def frame(dxl_id: int, inst: int, params: bytes | bytearray = b"", *, stuffing: bool = True) -> bytes:
    """A complete packet (instruction or status) with header, length, stuffing and CRC."""
    body = bytes([inst]) + bytes(params)
    if stuffing:
        body = stuff(body)
    length = len(body) + 2
    head = HEADER + bytes([dxl_id, length & 0xFF, length >> 8])
    pkt = head + body
    crc = _crc16(pkt)
    return pkt + bytes([crc & 0xFF, crc >> 8])


def status(dxl_id: int, error: int, params: bytes | bytearray = b"") -> bytes:
    """A status packet: INST 0x55, the error byte, then the parameters."""
    return frame(dxl_id, STATUS, bytes([error]) + bytes(params))


@dataclass(slots=True)
class Packet:
    """One received instruction packet. `crc_ok` False means the bytes were framed but the checksum failed."""

    dxl_id: int
    inst: int
    params: bytes
    crc_ok: bool
    wire_bytes: int  # bytes this packet took on the wire (stuffed), for the bus-time model


class PacketReader:
    """Incremental parser: feed bytes as they arrive, iterate over complete packets. Garbage before a header
    is skipped; a frame with an impossible length is treated as noise (resynchronise one byte later)."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.garbage_bytes = 0

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def discard(self) -> None:
        self.garbage_bytes += len(self._buf)
        self._buf.clear()

    def feed(self, data: bytes) -> Iterator[Packet]:
        self._buf += data
        buf = self._buf
        while True:
            start = buf.find(HEADER)
            if start < 0:
                # keep a possible partial header at the end
                keep = 3 if len(buf) >= 3 else len(buf)
                self.garbage_bytes += len(buf) - keep
                del buf[: len(buf) - keep]
                return
            if start:
                self.garbage_bytes += start
                del buf[:start]
            if len(buf) < 7:
                return
            length = buf[5] | (buf[6] << 8)
            if length < 3 or length > MAX_PACKET_LENGTH:
                self.garbage_bytes += 1
                del buf[:1]
                continue
            total = 7 + length
            if len(buf) < total:
                return
            pkt = bytes(buf[:total])
            del buf[:total]
            crc_ok = _crc16(pkt, total - 2) == (pkt[-2] | (pkt[-1] << 8))
            body = unstuff(pkt[7:-2])
            yield Packet(pkt[4], body[0] if body else 0, body[1:], crc_ok, total)
