"""DynamixelBus through the real dynamixel-sdk against the emulator on a pty: connect-time setup, modes, SI
round trips, the one-packet-each-way cycle, fast-sync-read fallback and the fault paths (torque off every
time)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common import xm430
from common.motor_bus import BusFault, MotorBus, OperatingMode
from services.arm_driver.hardware.calibration import DxlCalibration
from services.arm_driver.hardware.dynamixel_bus import DynamixelBus
from sim.dynamixel import protocol as P

IDS = [1, 2, 3, 4, 5]


def _read(bus: DynamixelBus) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = bus.n_motors
    pos, vel, cur = np.zeros(n), np.zeros(n), np.zeros(n)
    bus.read(pos, vel, cur)
    return pos, vel, cur


def test_connect_moves_motors_to_the_baud_and_zeroes_return_delay(make_emulator, make_bus) -> None:
    emu = make_emulator(baud=57_600)  # factory default rate
    bus = make_bus(emu.port, baud=4_000_000)
    assert isinstance(bus, MotorBus)
    assert all(emu.register(i, "Baud_Rate") == 6 for i in IDS)
    assert all(emu.register(i, "Return_Delay_Time") == 0 for i in IDS)
    assert bus.use_fast_sync_read and bus.model_numbers == {i: xm430.MODEL_NUMBER for i in IDS}
    assert bus.latency_check is not None and bus.latency_check.ok  # a pty has no FTDI latency timer


def test_mode_setup_turns_torque_off_to_change_and_restores_it(emulator, make_bus) -> None:
    bus = make_bus(emulator.port)
    bus.set_mode(OperatingMode.CURRENT)
    assert [emulator.register(i, "Operating_Mode") for i in IDS] == [0] * 5
    bus.enable()
    assert all(v == 1 for v in emulator.torque_enabled().values())
    modes = [OperatingMode.CURRENT, OperatingMode.VELOCITY, OperatingMode.POSITION,
             OperatingMode.CURRENT_BASED_POSITION, OperatingMode.EXTENDED_POSITION]
    bus.set_mode(modes)  # Operating_Mode is EEPROM: this only works because the bus drops torque first
    assert [emulator.register(i, "Operating_Mode") for i in IDS] == [int(m) for m in modes]
    assert all(v == 1 for v in emulator.torque_enabled().values())
    # enabling in current-based position mode sets the ceiling to the Current_Limit and holds the pose
    assert emulator.register(4, "Goal_Current") == xm430.CURRENT_LIMIT_DEFAULT_LSB
    assert abs(emulator.register(3, "Goal_Position") - emulator.register(3, "Present_Position")) <= 2


def test_read_in_si_units_with_calibration(emulator, make_bus) -> None:
    cal = DxlCalibration(tuple(IDS), (2048, 2100, 1000, 3000, 2048), (1, -1, 1, -1, 1))
    bus = make_bus(emulator.port, calibration=cal)
    truth = np.array([0.3, -0.5, 1.0, 0.0, -2.0])  # motor-frame angles the "hand" puts the shafts at
    for i, th in zip(IDS, truth, strict=True):
        emulator.move_by_hand(i, th)
    pos, vel, cur = _read(bus)
    counts = 2048 + np.round(truth / xm430.RAD_PER_COUNT)
    expected = np.array(cal.direction) * (counts - np.array(cal.homing_offset)) * xm430.RAD_PER_COUNT
    np.testing.assert_allclose(pos, expected, atol=1e-12)
    np.testing.assert_allclose(vel, 0.0)
    assert bus.raw_positions().tolist() == counts.astype(int).tolist()


def test_write_current_round_trip_clip_and_motion(emulator, make_bus) -> None:
    cal = DxlCalibration(tuple(IDS), (2048,) * 5, (1, -1, 1, 1, 1))
    bus = make_bus(emulator.port, calibration=cal)
    bus.set_mode(OperatingMode.CURRENT)
    bus.enable()
    sent = bus.write_current(np.array([0.5, 0.5, 10.0, -0.2, np.nan])).copy()
    _read(bus)  # a round trip after the status-less sync write: the emulator has applied it
    lsb = [emulator.register(i, "Goal_Current") for i in IDS]
    assert lsb == [round(0.5 / xm430.AMP_PER_LSB), -round(0.5 / xm430.AMP_PER_LSB), 1193,
                   round(-0.2 / xm430.AMP_PER_LSB), 0]
    np.testing.assert_allclose(sent, np.array([186, 186, 1193, -74, 0]) * xm430.AMP_PER_LSB)
    time.sleep(0.15)
    pos, vel, cur = _read(bus)
    assert pos[0] > 0.05 and pos[1] > 0.05  # both move in the joint's positive direction
    assert vel[0] > 0.3 and cur[0] > 0.1


def test_position_and_velocity_modes_reach_their_goals(emulator, make_bus) -> None:
    bus = make_bus(emulator.port)
    bus.set_mode([OperatingMode.POSITION, OperatingMode.POSITION, OperatingMode.VELOCITY,
                  OperatingMode.CURRENT_BASED_POSITION, OperatingMode.CURRENT])
    bus.enable()
    goal = np.array([0.5, -0.4, 0.0, 0.8, 0.0])
    bus.write_position(goal)
    bus.write_velocity(np.array([0.0, 0.0, 1.5, 0.0, 0.0]))
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        pos, vel, _ = _read(bus)
        if np.all(np.abs(pos[[0, 1, 3]] - goal[[0, 1, 3]]) < 0.02) and abs(vel[2] - 1.5) < 0.1:
            break
        time.sleep(0.02)
    np.testing.assert_allclose(pos[[0, 1, 3]], goal[[0, 1, 3]], atol=0.02)
    assert abs(vel[2] - 1.5) < 0.1
    # beyond Max_Position_Limit (4095 counts = +pi) in position mode: clipped, not dropped by the firmware
    sent = bus.write_position(np.array([4.0, -0.4, 0.0, 0.8, 0.0]))
    assert abs(sent[0] - 2047 * xm430.RAD_PER_COUNT) < 1e-9
    _read(bus)
    assert emulator.register(1, "Goal_Position") == 4095


def test_one_fast_sync_read_and_one_sync_write_per_cycle(emulator, make_bus) -> None:
    bus = make_bus(emulator.port)
    bus.set_mode(OperatingMode.CURRENT)
    bus.enable()
    emulator.reset_stats()
    z = np.zeros(5)
    for _ in range(50):
        _read(bus)
        bus.write_current(z)
    _read(bus)  # the last sync write has no status; this round trip proves it was served
    assert emulator.stats.by_instruction == {P.FAST_SYNC_READ: 51, P.SYNC_WRITE: 50}


def test_falls_back_to_plain_sync_read(make_emulator, make_bus) -> None:
    emu = make_emulator(fast_sync_read=False)
    emu.move_by_hand(2, 0.25)
    bus = make_bus(emu.port)
    assert not bus.use_fast_sync_read
    pos, _, _ = _read(bus)
    assert abs(pos[1] - 0.25) < 2 * xm430.RAD_PER_COUNT
    emu.reset_stats()
    _read(bus)
    assert emu.stats.by_instruction == {P.SYNC_READ: 1}


def test_fast_sync_read_lost_at_runtime_falls_back(emulator, make_bus) -> None:
    bus = make_bus(emulator.port, rx_timeout_ms=20.0)
    assert bus.use_fast_sync_read
    emulator.fast_sync_read = False  # as if the firmware stopped answering 0x8A
    emulator.move_by_hand(1, -0.3)
    for _ in range(3):
        pos, _, _ = _read(bus)  # every read still succeeds, through the plain sync read
        assert abs(pos[0] + 0.3) < 2 * xm430.RAD_PER_COUNT
    assert not bus.use_fast_sync_read and bus.stats["fast_failures"] == 3


def test_silent_motor_raises_busfault_and_torque_goes_off(emulator, make_bus) -> None:
    bus = make_bus(emulator.port, rx_timeout_ms=20.0, retries=2)
    bus.set_mode(OperatingMode.CURRENT)
    bus.enable()
    assert all(v == 1 for v in emulator.torque_enabled().values())
    emulator.silence(3)
    with pytest.raises(BusFault) as info:
        for _ in range(10):
            _read(bus)
    assert info.value.motor_ids == (3,)
    assert "motors [3]" in str(info.value)
    torque = emulator.torque_enabled()
    assert [torque[i] for i in (1, 2, 4, 5)] == [0, 0, 0, 0]


def test_hardware_error_raises_busfault_naming_motor_and_bits(emulator, make_bus) -> None:
    bus = make_bus(emulator.port)
    bus.set_mode(OperatingMode.CURRENT)
    bus.enable()
    emulator.inject_hardware_error(4, (1 << 5) | (1 << 2))  # overload + overheating
    with pytest.raises(BusFault) as info:
        _read(bus)
    assert info.value.motor_ids == (4,)
    assert "motor 4" in str(info.value) and "overload" in str(info.value) and "overheating" in str(info.value)
    assert all(v == 0 for v in emulator.torque_enabled().values())


def test_hardware_error_at_connect_refuses_to_start(emulator) -> None:
    emulator.inject_hardware_error(2, 1 << 0)  # input voltage
    bus = DynamixelBus(emulator.port, IDS, rx_timeout_ms=60.0)
    with pytest.raises(BusFault, match="motor 2: input_voltage"):
        bus.connect()


def test_missing_motor_at_connect(emulator) -> None:
    bus = DynamixelBus(emulator.port, [1, 2, 9], rx_timeout_ms=10.0, scan_bauds=False)
    with pytest.raises(BusFault) as info:
        bus.connect()
    assert info.value.motor_ids == (9,)


def test_context_manager_turns_torque_off_on_exception(emulator) -> None:
    with pytest.raises(RuntimeError), DynamixelBus(emulator.port, IDS, rx_timeout_ms=60.0) as bus:
        bus.set_mode(OperatingMode.CURRENT)
        bus.enable()
        assert all(v == 1 for v in emulator.torque_enabled().values())
        raise RuntimeError("controller crashed")
    assert all(v == 0 for v in emulator.torque_enabled().values())
    bus.disable()  # safe after close, repeatedly
    bus.close()


def test_transient_faults_are_retried_within_the_bound(emulator, make_bus) -> None:
    bus = make_bus(emulator.port, rx_timeout_ms=20.0, retries=2)
    emulator.move_by_hand(5, 0.4)
    # motor 3 misses the fast read and the plain read of attempt 1; attempt 2 succeeds
    emulator.drop_next(3, 2)
    pos, _, _ = _read(bus)
    assert bus.stats["retries"] == 1 and abs(pos[4] - 0.4) < 2 * xm430.RAD_PER_COUNT
    # a CRC error in the fast read: the plain read of the same attempt succeeds, no retry needed
    emulator.corrupt_next(2, 1)
    _read(bus)
    assert bus.stats["retries"] == 1 and bus.stats["fast_failures"] == 2
    assert bus.use_fast_sync_read  # two isolated failures do not demote fast sync read
    # more failures than the bound allows: BusFault, although every motor answers a ping afterwards
    emulator.corrupt_next(1, 6)
    with pytest.raises(BusFault, match="every motor still answers"):
        _read(bus)


def test_baud_4_5_mbps(make_emulator, make_bus) -> None:
    emu = make_emulator(ids=[1, 2], baud=57_600)
    bus = make_bus(emu.port, ids=[1, 2], baud=4_500_000)  # not in the SDK's own rate list
    assert [emu.register(i, "Baud_Rate") for i in (1, 2)] == [7, 7]
    _read(bus)


def test_a_vanished_port_is_a_busfault_not_a_serial_exception(emulator, make_bus) -> None:
    # the far end of the pty goes away mid-run, as when a U2D2 is unplugged
    bus = make_bus(emulator.port, rx_timeout_ms=20.0, retries=1)
    _read(bus)
    emulator.stop()
    with pytest.raises(BusFault):
        for _ in range(5):
            _read(bus)
            bus.write_current(np.zeros(5))


def test_io_on_a_closed_bus_is_a_busfault_not_a_crash(emulator, make_bus) -> None:
    bus = make_bus(emulator.port)
    bus.close()
    for call in (lambda: _read(bus), lambda: bus.write_current(np.zeros(5)), bus.enable,
                 lambda: bus.set_mode(OperatingMode.CURRENT)):
        with pytest.raises(BusFault, match="not connected"):
            call()


def test_wire_model_counts_the_bytes_the_benchmark_computes(make_emulator, make_bus) -> None:
    from benchmarks.bench_dxl import wire_bytes

    emu = make_emulator(wire_timing=True)
    bus = make_bus(emu.port)
    bus.set_mode(OperatingMode.CURRENT)
    bus.enable()
    z = np.zeros(5)
    _read(bus)
    emu.reset_stats()
    for _ in range(20):
        bus.write_current(z)
        _read(bus)
    st = emu.stats
    # byte counts are exact (no stuffing occurs at these values); wire time is derived from them, not measured
    assert (st.bytes_in + st.bytes_out) == 20 * wire_bytes(5, fast=True)
    assert st.wire_s == pytest.approx(20 * wire_bytes(5, fast=True) * 10 / 4_000_000)


def test_late_status_of_an_earlier_request_is_not_taken_as_the_answer(emulator, make_bus) -> None:
    import dynamixel_sdk as sdk

    bus = make_bus(emulator.port)
    emulator.set_register(2, "Current_Limit", 700)
    # the SDK alone checks only the ID, so a late write status reads as a 2-byte value made of CRC bytes
    emulator.stale_next(2, 1)
    value, result, _ = sdk.PacketHandler(2.0).read2ByteTxRx(bus._port, 2, 38)
    assert result == sdk.COMM_SUCCESS and value != 700
    time.sleep(0.05)
    # the bus's own request path drops it and waits for the status that answers its request
    emulator.stale_next(2, 1)
    assert bus._read_reg(2, "Current_Limit") == 700
    assert bus.stats["stale_replies"] == 1
    # and in the 1 kHz plain sync read, a short stale status is refused, then the read retried
    emulator.fast_sync_read = False
    bus.use_fast_sync_read = False
    emulator.stale_next(3, 1)
    emulator.move_by_hand(3, 0.7)
    pos, _, _ = _read(bus)
    assert abs(pos[2] - 0.7) < 2 * xm430.RAD_PER_COUNT


def test_bench_dxl_takes_baud_rates_as_its_help_spells_them() -> None:
    import argparse

    from benchmarks.bench_dxl import baud_rates

    assert baud_rates("1M,3M,4M") == [1_000_000, 3_000_000, 4_000_000]
    assert baud_rates("57600, 57.6k,4000000") == [57_600, 57_600, 4_000_000]
    for bad in ("4X", "0", "-1M", "1.5"):
        with pytest.raises(argparse.ArgumentTypeError, match="baud rate"):
            baud_rates(bad)
