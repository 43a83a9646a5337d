"""The DynamixelBus 1 kHz path without the SDK's packet code (prebuilt fast-sync-read request, status parsed
in place, sync writes filled through a numpy view) against the SDK's own path, on the same emulator: the
same values read, the same registers written, the same CRC, and the SDK still used where byte stuffing is
needed."""

from __future__ import annotations

import dynamixel_sdk as sdk
import numpy as np

from common.motor_bus import OperatingMode
from services.arm_driver.hardware.dynamixel_bus import ADDR, _SyncWritePacket, crc16
from sim.dynamixel import protocol as P

IDS = [1, 2, 3, 4, 5]


def _read(bus) -> tuple[np.ndarray, ...]:  # noqa: ANN001
    out = np.zeros(5), np.zeros(5), np.zeros(5)
    bus.read(*out)
    return out


def test_crc_matches_the_sdk() -> None:
    rng = np.random.default_rng(0)
    ph = sdk.PacketHandler(2.0)
    for n in (1, 7, 106, 300):
        data = rng.integers(0, 256, n).tolist()
        assert crc16(bytes(data), n) == ph.updateCRC(0, data, n)


def test_lean_and_sdk_reads_agree(emulator, make_bus) -> None:  # noqa: ANN001
    bus = make_bus(emulator.port)
    assert bus.lean_path and bus.use_fast_sync_read
    for i, theta in zip(IDS, (0.3, -0.7, 1.1, -1.9, 2.5), strict=True):
        emulator.move_by_hand(i, theta)
    emulator.reset_stats()
    lean = _read(bus)
    bus.lean_path = False
    sdk_path = _read(bus)
    assert all(np.array_equal(a, b) for a, b in zip(lean, sdk_path, strict=True))
    assert np.allclose(lean[0], (0.3, -0.7, 1.1, -1.9, 2.5), atol=1e-3)
    # both were one fast sync read, nothing else on the wire
    assert emulator.stats.by_instruction == {P.FAST_SYNC_READ: 2}


def test_lean_and_sdk_writes_store_the_same_registers(emulator, make_bus) -> None:  # noqa: ANN001
    bus = make_bus(emulator.port)
    bus.set_mode(OperatingMode.CURRENT)
    bus.enable()
    rng = np.random.default_rng(1)
    for lean in (True, False, True):
        bus.lean_path = lean
        current = rng.uniform(-3.0, 3.0, 5)
        sent = bus.write_current(current).copy()
        _read(bus)  # a round trip: the sync write (no status) was served before it
        lsb = [emulator.register(i, "Goal_Current") for i in IDS]
        lsb = [v - 65536 if v >= 32768 else v for v in lsb]
        assert np.allclose(np.array(lsb) * bus._cur_scale, sent)
    assert bus.stats["writes"] == 3


def test_values_that_need_byte_stuffing_go_through_the_sdk(make_emulator, make_bus) -> None:  # noqa: ANN001
    # -131073 is FF FF FD FF little endian: inside a packet it would read as a header unless stuffed
    assert _SyncWritePacket(IDS, ADDR["Goal_Position"], 4).fill(np.array([-131073, 0, 0, 0, 0])) is None
    emu = make_emulator()
    bus = make_bus(emu.port)
    bus.set_mode(OperatingMode.EXTENDED_POSITION)
    emu.reset_stats()
    bus._sync_write(ADDR["Goal_Position"], 4, np.array([-131073.0, 5.0, 6.0, 7.0, 8.0]))
    _read(bus)
    assert [emu.register(i, "Goal_Position") for i in IDS] == [-131073, 5, 6, 7, 8]
    assert emu.stats.crc_errors == 0
