"""DynamixelBus: the MotorBus for real XM430 motors, through dynamixel-sdk (Protocol 2.0).

Per 1 kHz cycle it moves exactly two packets on the wire:
- read():           ONE fast sync read (0x8A) of addresses 126-135 (current, velocity, position) for
                    all motors; a plain sync read (0x82) where the firmware lacks 0x8A (detected at connect,
                    or after fast reads keep failing while plain ones work);
- write_current():  ONE sync write of Goal_Current (102).

SI conversion happens here and only here: angle = direction * (counts - homing_offset) * 2π/4096, velocity and
current likewise signed by direction. Buffers are allocated once.

The 1 kHz path (the fast sync read and the sync writes) does not go through the SDK's packet code, which
builds lists byte by byte, rebuilds its CRC table on every call and flushes the port before every packet:
the request is built once, the status packet is read into a preallocated buffer and parsed in place through
a numpy structured view, and a sync write's values go into its packet through a numpy view. Setup, the plain
sync read, the fault path and anything unusual (a reply that is not exactly the expected packet, values that
would need byte stuffing) use the SDK as before. `lean_path = False` runs the SDK for everything (the tests
hold the two to the same bytes and values).

Safety: a status packet with the hardware-alert bit raises BusFault naming the motors and the decoded
Hardware_Error_Status bits; a transaction that still fails after `retries` retries raises BusFault naming the
motors that no longer answer a ping. Both cut torque first. disable() is safe at any time (even from a signal
handler that interrupted a transaction), and close(), the context manager and an atexit hook all call it.
"""

from __future__ import annotations

import atexit
import logging
import math
import os
import select
import termios
import time
from collections.abc import Sequence

import dynamixel_sdk as sdk
import numpy as np

from common import xm430
from common.dxl_crc import crc16  # one C call per packet where it was built (the SDK's loops in Python)
from common.motor_bus import BusFault, OperatingMode

from .calibration import DxlCalibration
from .latency import LatencyTimerCheck, check_latency_timer
from .sdk_types import PacketHandlerLike

log = logging.getLogger("biact.dxl")

ADDR = {name: addr for name, (addr, _size) in xm430.CONTROL_TABLE.items()}
BAUD_VALUE = {bps: value for value, bps in xm430.BAUD_RATES.items()}
# Where to look for motors that do not answer at the requested rate: factory default first, then fast rates.
SCAN_BAUDS = (57_600, 1_000_000, 2_000_000, 3_000_000, 4_000_000, 4_500_000, 115_200, 9_600)
ALERT = 0x80
_SEG = xm430.STATE_BLOCK_SIZE + 4  # fast sync read: ERR, ID, data, CRC per motor
# One record per motor, laid out as the fast-sync-read status packet after its 8-byte head.
_RECORD = np.dtype([("err", "u1"), ("id", "u1"), ("cur", "<i2"), ("vel", "<i4"), ("pos", "<i4"),
                    ("crc", "<u2")])
assert _RECORD.itemsize == _SEG


_PORT_ERRORS = (OSError, ValueError, termios.error)
_HEADER = b"\xff\xff\xfd"
_INST_FAST_SYNC_READ = 0x8A
_INST_SYNC_WRITE = 0x83
_IN_FLIGHT = 1  # read_begin() sent a request whose reply is not taken yet (SDK results are 0 or negative)


def _packet(dxl_id: int, inst: int, params: bytes) -> bytearray:
    """A Protocol 2.0 instruction packet with its CRC (the caller makes sure no stuffing is needed)."""
    length = len(params) + 3
    pkt = bytearray(_HEADER + bytes([0, dxl_id, length & 0xFF, length >> 8, inst]) + params + b"\0\0")
    crc = crc16(pkt, len(pkt) - 2)
    pkt[-2], pkt[-1] = crc & 0xFF, crc >> 8
    return pkt


class _SyncWritePacket:
    """A sync write of one `size`-byte register to every motor, built in place: the values go in through a
    numpy view of the packet (no per-motor Python), then the CRC. `None` from fill() where the values would
    need byte stuffing (FF FF FD inside the payload), which only the SDK's own builder does."""

    def __init__(self, ids: Sequence[int], address: int, size: int) -> None:
        n = len(ids)
        params = bytes([address & 0xFF, address >> 8, size & 0xFF, size >> 8]) + bytes((1 + size) * n)
        self.packet = _packet(sdk.BROADCAST_ID, _INST_SYNC_WRITE, params)
        rec = np.dtype([("id", "u1"), ("v", "<i2" if size == 2 else "<i4")])
        self._rec = np.frombuffer(self.packet, dtype=rec, count=n, offset=12)
        self._rec["id"] = ids
        self._values = self._rec["v"]
        self._crc_at = len(self.packet) - 2

    def fill(self, lsb: np.ndarray) -> bytearray | None:
        self._values[:] = lsb  # rounded and clipped to the register's range by the caller
        pkt = self.packet
        if pkt.find(_HEADER, 1, self._crc_at) >= 0:
            return None
        crc = crc16(pkt, self._crc_at)
        pkt[self._crc_at] = crc & 0xFF
        pkt[self._crc_at + 1] = crc >> 8
        return pkt


class DxlPortHandler(sdk.PortHandler):
    """The SDK's PortHandler with two policies changed: 4.5 Mbps is allowed (pyserial sets it as a custom
    rate; the SDK's own list stops at 4 M), and the status timeout is wire time + `rx_timeout_ms` instead of
    the SDK's fixed 2·16+2 ms, which assumes a 16 ms FTDI latency timer and would turn one lost packet into a
    34 ms stall."""

    def __init__(self, port_name: str, rx_timeout_ms: float, wait_in_select: bool = True) -> None:
        super().__init__(port_name)
        self.rx_timeout_ms = rx_timeout_ms
        self.wait_in_select = wait_in_select

    def readPort(self, length: int) -> bytes:  # noqa: N802 (SDK name)
        # The SDK polls a non-blocking read in a tight loop while it waits for a status packet, burning a core
        # that the controller (and, on one machine, the emulator) needs. Sleep in select() until bytes arrive
        # or the packet timeout is due; the SDK's loop then sees the same data, sooner or at the same time.
        ser = self.ser
        try:
            if self.wait_in_select and not ser.in_waiting:
                remaining_s = (self.packet_timeout - self.getTimeSinceStart()) * 1e-3
                if remaining_s > 0.0:
                    select.select((ser.fileno(),), (), (), remaining_s)
            return ser.read(length)
        except _PORT_ERRORS as e:
            raise self._lost(e) from e

    def writePort(self, packet: list[int]) -> int:  # noqa: N802 (SDK name)
        try:
            return super().writePort(packet)
        except _PORT_ERRORS as e:
            raise self._lost(e) from e

    def clearPort(self) -> None:  # noqa: N802 (SDK name)
        try:
            super().clearPort()
        except _PORT_ERRORS as e:
            raise self._lost(e) from e

    def _lost(self, e: Exception) -> BusFault:
        # An unplugged adapter or a closed port surfaces from pyserial as SerialException (an OSError),
        # termios.error (flushing) or, on a closed descriptor, ValueError, from inside the SDK's packet loops.
        # As a BusFault it reaches the driver's fault path (estop, torque off) instead of killing the control
        # loop's thread.
        return BusFault(f"{self.port_name}: serial I/O failed ({type(e).__name__}: {e}); adapter unplugged?")

    def getCFlagBaud(self, baudrate: int) -> int:  # noqa: N802 (SDK name)
        return baudrate if baudrate == 4_500_000 else super().getCFlagBaud(baudrate)

    def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802 (SDK name)
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + self.rx_timeout_ms


def decode_hardware_error(bits: int) -> list[str]:
    names = [name for bit, name in xm430.HW_ERROR_BITS.items() if bits & (1 << bit)]
    return names or [f"0x{bits:02x}"]


class DynamixelBus:
    """Motors `ids` on `port`. Call connect() (or use `with`), then read()/write_current() at up to 1 kHz.

    Arrays are in the order of `ids`, SI units at the output shaft. `write_*` return a buffer owned by the bus
    (the command actually sent, after clipping and quantization); copy it if you keep it past the next call.
    """

    def __init__(self, port: str, ids: Sequence[int], *, baud: int = 4_000_000,
                 calibration: DxlCalibration | None = None, rx_timeout_ms: float = 5.0, retries: int = 2,
                 fast_sync_read: bool | None = None, scan_bauds: bool = True,
                 set_return_delay_zero: bool = True, wait_in_select: bool = True,
                 setup_timeout_ms: float = 30.0) -> None:
        if baud not in BAUD_VALUE:
            raise ValueError(f"baud {baud} is not an XM430 rate (allowed: {sorted(BAUD_VALUE)})")
        self.ids = tuple(int(i) for i in ids)
        if not self.ids or len(set(self.ids)) != len(self.ids):
            raise ValueError(f"ids must be distinct and non-empty, got {list(ids)}")
        cal = calibration or DxlCalibration.identity(self.ids)
        if cal.ids and tuple(cal.ids) != self.ids:
            raise ValueError(f"calibration is for motors {list(cal.ids)}, bus has {list(self.ids)}")
        self.port_name, self.baud, self.retries = port, baud, retries
        # setup and fault-path transactions are not time-critical: wait longer than the 1 kHz read does
        self.setup_timeout_ms = max(setup_timeout_ms, rx_timeout_ms)
        self.scan_bauds, self.set_return_delay_zero = scan_bauds, set_return_delay_zero
        self._want_fast = fast_sync_read
        self.use_fast_sync_read = False
        self.latency_check: LatencyTimerCheck | None = None
        self.model_numbers: dict[int, int] = {}
        self.modes: list[OperatingMode] = []
        self.stats = {"reads": 0, "writes": 0, "retries": 0, "fast_failures": 0, "status_errors": 0,
                      "faults": 0, "stale_replies": 0}
        self._port = DxlPortHandler(port, rx_timeout_ms, wait_in_select)
        self._ph: PacketHandlerLike = sdk.PacketHandler(2.0)
        self._connected = False
        self._torque_on = False
        self.torque_off_unconfirmed: tuple[int, ...] = ()
        self._fast_fail_streak = 0
        n = len(self.ids)
        # ---- preallocated per-cycle state ----
        self._id_list = list(self.ids)
        self._offset = np.array(cal.homing_offset, dtype=np.float64)
        direction = np.array(cal.direction, dtype=np.float64)
        self._pos_scale = direction * xm430.RAD_PER_COUNT
        self._vel_scale = direction * xm430.RAD_S_PER_LSB
        self._cur_scale = direction * xm430.AMP_PER_LSB
        self._expected_len = 8 + _SEG * n
        self._fast_buf = bytearray(self._expected_len)
        self._plain_buf = bytearray(self._expected_len)
        self._fast_rec = np.frombuffer(self._fast_buf, dtype=_RECORD, count=n, offset=8)
        self._plain_rec = np.frombuffer(self._plain_buf, dtype=_RECORD, count=n, offset=8)
        # field views made once: (err, pos, vel, cur) of each record set; the last read picks one
        self._fast_fields = tuple(self._fast_rec[f] for f in ("err", "pos", "vel", "cur"))
        self._plain_fields = tuple(self._plain_rec[f] for f in ("err", "pos", "vel", "cur"))
        self._rec = self._fast_rec  # the record set the last read filled
        self._fields = self._fast_fields
        self._limit_lsb = np.full(n, float(xm430.CURRENT_LIMIT_DEFAULT_LSB))
        self._vel_limit_lsb = np.full(n, 1023.0)
        self._pos_limits = np.tile([0.0, 4095.0], (n, 1))  # Min/Max_Position_Limit (position mode only)
        self._pos_lo = np.full(n, -1_048_575.0)
        self._pos_hi = np.full(n, 1_048_575.0)
        self._tmp = np.zeros(n)
        self._cmd_current = np.zeros(n)
        self._cmd_velocity = np.zeros(n)
        self._cmd_position = np.zeros(n)
        # The 1 kHz path's own packets (module docstring): the fast sync read request is the same every
        # cycle, the sync writes are filled in place.
        self._fast_request = bytes(_packet(
            sdk.BROADCAST_ID, _INST_FAST_SYNC_READ,
            bytes([xm430.STATE_BLOCK_ADDRESS & 0xFF, xm430.STATE_BLOCK_ADDRESS >> 8,
                   xm430.STATE_BLOCK_SIZE & 0xFF, xm430.STATE_BLOCK_SIZE >> 8, *self.ids])))
        assert self._fast_request.find(_HEADER, 1) < 0  # IDs <= 252, address 126: never needs stuffing
        self._fast_view = memoryview(self._fast_buf)
        self._fast_id_bytes = bytes(self.ids)  # where the reply carries them: buf[9::_SEG]
        self._rx_fd, self._rx_got, self._rx_deadline = -1, 0, 0.0  # the fast read in progress
        self._first_result: int | None = None  # read_begin()'s attempt, for read_end()
        self._sync_packets = {addr: _SyncWritePacket(self.ids, addr, size)
                              for addr, size in ((ADDR["Goal_Current"], 2), (ADDR["Goal_Velocity"], 4),
                                                 (ADDR["Goal_Position"], 4))}
        self.lean_path = True  # the 1 kHz read and write without the SDK's packet code (tests compare both)
        self._param2 = [0] * (3 * n)  # sync write params: ID, 2 data bytes per motor
        self._param4 = [0] * (5 * n)
        for k, i in enumerate(self.ids):
            self._param2[3 * k] = i
            self._param4[5 * k] = i

    @property
    def n_motors(self) -> int:
        return len(self.ids)

    # ------------------------------------------------------------------ connect
    def connect(self) -> DynamixelBus:
        if self._connected:
            return self
        self.latency_check = check_latency_timer(self.port_name)
        if not self.latency_check.ok:
            log.warning("%s", self.latency_check.message)
        try:
            opened = self._port.openPort() and self._port.setBaudRate(self.baud)
        except Exception as e:  # pyserial raises SerialException (an OSError) for a missing port
            raise BusFault(f"cannot open {self.port_name}: {e}") from e
        if not opened:
            raise BusFault(f"cannot open {self.port_name} at {self.baud} baud")
        self._connected = True
        atexit.register(self.close)
        try:
            self._find_motors()
            self._sync_write1(ADDR["Torque_Enable"], 0)
            self._setup_motors()
            self._detect_read_method()
        except BaseException:
            self.close()
            raise
        log.info("DynamixelBus on %s: motors %s at %d baud, %s sync read", self.port_name, list(self.ids),
                 self.baud, "fast" if self.use_fast_sync_read else "plain")
        return self

    def __enter__(self) -> DynamixelBus:
        return self.connect()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _request(self, dxl_id: int, inst: int, params: Sequence[int], n_reply: int,
                 timeout_ms: float | None = None) -> tuple[list[int], int, int]:
        """One instruction and its status, like the SDK's txRxPacket, but the status must come from `dxl_id`
        AND carry exactly `n_reply` parameters. A status that arrives after its request timed out would
        otherwise be taken as the answer to the next request (the SDK checks the ID only); here it is
        dropped and the wait goes on. Returns (reply params, COMM result, status error byte)."""
        ph, port = self._ph, self._port
        tx = [0] * (len(params) + 10)
        tx[4], tx[5], tx[6], tx[7] = dxl_id, (len(params) + 3) & 0xFF, (len(params) + 3) >> 8, inst
        tx[8:8 + len(params)] = params
        result = ph.txPacket(port, tx)
        if result != sdk.COMM_SUCCESS:
            port.is_using = False
            return [], result, 0
        port.setPacketTimeoutMillis(timeout_ms if timeout_ms is not None else self.setup_timeout_ms)
        while True:
            rx, result = ph.rxPacket(port, False)
            if result != sdk.COMM_SUCCESS:
                return [], result, 0
            if rx[4] == dxl_id and (rx[5] | (rx[6] << 8)) == 4 + n_reply:
                return rx[9:9 + n_reply], sdk.COMM_SUCCESS, rx[8]
            self.stats["stale_replies"] += 1
            port.is_using = True  # rxPacket released the port; keep it ours while we listen on

    def _ping(self, dxl_id: int) -> int | None:
        data, result, _err = self._request(dxl_id, sdk.INST_PING, (), 3)
        return data[0] | (data[1] << 8) if result == sdk.COMM_SUCCESS else None

    def _read_raw(self, dxl_id: int, address: int, size: int) -> tuple[int, int, int]:
        params = (address & 0xFF, address >> 8, size, 0)
        data, result, error = self._request(dxl_id, sdk.INST_READ, params, size)
        return int.from_bytes(bytes(data), "little") if result == sdk.COMM_SUCCESS else 0, result, error

    def _write_raw(self, dxl_id: int, address: int, size: int, value: int) -> tuple[int, int]:
        payload = list((value & ((1 << (8 * size)) - 1)).to_bytes(size, "little"))
        _, result, error = self._request(dxl_id, sdk.INST_WRITE, [address & 0xFF, address >> 8, *payload], 0)
        return result, error

    def _find_motors(self) -> None:
        for i in self.ids:
            model = self._ping(i) or self._ping(i)
            if model is not None:
                self.model_numbers[i] = model
        missing = [i for i in self.ids if i not in self.model_numbers]
        if missing and self.scan_bauds:
            self._move_to_baud(missing)
            missing = [i for i in self.ids if i not in self.model_numbers]
        if missing:
            raise BusFault(f"motors {missing} do not answer on {self.port_name} at {self.baud} baud"
                           + (" or any other XM430 rate" if self.scan_bauds else ""), tuple(missing))
        for i, model in self.model_numbers.items():
            if model != xm430.MODEL_NUMBER:
                log.warning("motor %d has model number %d, not the XM430-W350's %d: units may differ", i,
                            model, xm430.MODEL_NUMBER)

    def _move_to_baud(self, missing: list[int]) -> None:
        """Find motors at other rates and set their Baud_Rate register to ours (EEPROM: torque off first)."""
        for rate in SCAN_BAUDS:
            if rate == self.baud or not missing:
                continue
            self._port.setBaudRate(rate)
            found = [i for i in missing if self._ping(i) is not None]
            for i in found:
                log.warning("motor %d answers at %d baud; setting it to %d", i, rate, self.baud)
                self._write_raw(i, ADDR["Torque_Enable"], 1, 0)
                self._write_raw(i, ADDR["Baud_Rate"], 1, BAUD_VALUE[self.baud])
            missing = [i for i in missing if i not in found]
        self._port.setBaudRate(self.baud)
        time.sleep(0.01)
        for i in self.ids:
            if i not in self.model_numbers:
                model = self._ping(i)
                if model is not None:
                    self.model_numbers[i] = model

    def _checked(self, what: str, dxl_id: int, result: int, error: int) -> None:
        if result != sdk.COMM_SUCCESS:
            raise BusFault(f"motor {dxl_id}: {what}: {self._ph.getTxRxResult(result)}", (dxl_id,))
        if error & ALERT:
            self._hardware_fault([dxl_id])
        if error:
            raise BusFault(f"motor {dxl_id}: {what}: {self._ph.getRxPacketError(error)}", (dxl_id,))

    def _read_reg(self, dxl_id: int, name: str) -> int:
        addr, size = xm430.CONTROL_TABLE[name]
        for _ in range(self.retries + 1):
            value, result, error = self._read_raw(dxl_id, addr, size)
            if result == sdk.COMM_SUCCESS:
                break
        self._checked(f"read {name}", dxl_id, result, error)
        if name in xm430.SIGNED and value >= 1 << (8 * size - 1):
            value -= 1 << (8 * size)
        return value

    def _write_reg(self, dxl_id: int, name: str, value: int) -> None:
        addr, size = xm430.CONTROL_TABLE[name]
        for _ in range(self.retries + 1):
            result, error = self._write_raw(dxl_id, addr, size, value)
            if result == sdk.COMM_SUCCESS:
                break
        self._checked(f"write {name}={value}", dxl_id, result, error)

    def _setup_motors(self) -> None:
        errors = {i: self._read_reg(i, "Hardware_Error_Status") for i in self.ids}
        bad = {i: e for i, e in errors.items() if e}
        if bad:
            self._raise_hardware(bad)
        self.modes = []
        for k, i in enumerate(self.ids):
            if self.set_return_delay_zero and self._read_reg(i, "Return_Delay_Time") != 0:
                # 0 instead of the factory 500 µs: with 7 motors the default alone would cost 3.5 ms per read
                self._write_reg(i, "Return_Delay_Time", 0)
            self._limit_lsb[k] = self._read_reg(i, "Current_Limit")
            self._vel_limit_lsb[k] = self._read_reg(i, "Velocity_Limit")
            self._pos_limits[k] = (self._read_reg(i, "Min_Position_Limit"),
                                   self._read_reg(i, "Max_Position_Limit"))
            self.modes.append(OperatingMode(self._read_reg(i, "Operating_Mode")))
        self._update_position_window()

    def _update_position_window(self) -> None:
        # In position mode (3) the firmware refuses goals outside Min/Max_Position_Limit, dropping the whole
        # sync-write entry; clip instead so the motor goes as far as it may.
        for k, m in enumerate(self.modes):
            limited = m == OperatingMode.POSITION
            self._pos_lo[k] = self._pos_limits[k, 0] if limited else -1_048_575.0
            self._pos_hi[k] = self._pos_limits[k, 1] if limited else 1_048_575.0

    def _detect_read_method(self) -> None:
        if self._want_fast is not False:
            for _ in range(2):
                if self._read_fast() == sdk.COMM_SUCCESS:
                    self.use_fast_sync_read = True
                    return
            if self._want_fast:
                raise BusFault("fast sync read (0x8A) requested but the motors do not answer it")
            log.warning("fast sync read (0x8A) unanswered on %s: firmware too old? Using plain sync read, "
                        "which costs one status packet per motor", self.port_name)
        for _ in range(self.retries + 1):
            if self._read_plain() == sdk.COMM_SUCCESS:
                self.use_fast_sync_read = False
                return
        self._comm_fault("sync read at connect")

    # ------------------------------------------------------------------ the 1 kHz path
    def _read_fast(self) -> int:
        return self._read_fast_lean() if self.lean_path else self._read_fast_sdk()

    def _read_fast_lean(self) -> int:
        """The fast sync read without the SDK's packet code: the prebuilt request goes out in one write, the
        status packet lands in the preallocated buffer, and header, length, IDs and CRC are checked against
        what this request must get back. Anything else is RX_CORRUPT and the caller's fallback (the SDK's
        plain sync read, which resynchronizes on a header) takes over within the same attempt."""
        result = self._fast_send()
        if result != sdk.COMM_SUCCESS:
            return result
        fd = self._rx_fd
        while True:
            remaining = self._rx_deadline - time.perf_counter()
            if remaining <= 0.0:
                return self._fast_expired()
            try:
                if not select.select((fd,), (), (), remaining)[0]:
                    continue
            except _PORT_ERRORS as e:
                raise self._port._lost(e) from e
            result = self._fast_receive()
            if result is not None:
                return result

    def _fast_send(self) -> int:
        """Stale input out (an earlier timed-out reply), the prebuilt request in; the receive starts empty."""
        port = self._port
        fd = port.ser.fd
        request = self._fast_request
        try:
            termios.tcflush(fd, termios.TCIFLUSH)
            try:
                sent = os.write(fd, request)
            except BlockingIOError:
                return sdk.COMM_TX_FAIL  # the port's output buffer is full: retried by the caller
            while sent < len(request):
                sent += os.write(fd, request[sent:])
        except _PORT_ERRORS as e:
            raise port._lost(e) from e
        self._rx_fd, self._rx_got = fd, 0
        self._rx_deadline = time.perf_counter() + (port.tx_time_per_byte * (len(request) + self._expected_len)
                                                   + port.rx_timeout_ms) * 1e-3
        return sdk.COMM_SUCCESS

    def _fast_receive(self) -> int | None:
        """Take what has arrived of the status packet (one non-blocking read): None while it is incomplete,
        else the result, the packet checked."""
        need, got, buf = self._expected_len, self._rx_got, self._fast_buf
        try:
            k = os.readv(self._rx_fd, (self._fast_view[got:],))
            if k == 0:  # readable but no data: the far end is gone (as pyserial reports it)
                raise OSError("device reports readiness to read but returned no data")
        except BlockingIOError:
            return None
        except _PORT_ERRORS as e:
            raise self._port._lost(e) from e
        if got < 7 <= got + k and (buf[:3] != _HEADER or buf[4] != sdk.BROADCAST_ID
                                   or buf[5] | (buf[6] << 8) != need - 7):
            return sdk.COMM_RX_CORRUPT  # e.g. an instruction-error status from firmware without 0x8A
        got += k
        self._rx_got = got
        if got < need:
            return None
        if buf[7] != 0x55 or buf[9:need:_SEG] != self._fast_id_bytes:
            return sdk.COMM_RX_CORRUPT
        if crc16(buf, need - 2) != buf[need - 2] | (buf[need - 1] << 8):
            return sdk.COMM_RX_CORRUPT
        self._rec, self._fields = self._fast_rec, self._fast_fields
        return sdk.COMM_SUCCESS

    def _fast_expired(self) -> int:
        return sdk.COMM_RX_TIMEOUT if self._rx_got == 0 else sdk.COMM_RX_CORRUPT

    # ---- one read overlapped with other buses' (services.arm_driver.bus_io, "multiplexed")
    def read_begin(self) -> int | None:
        """Send this cycle's read request and return the port's file descriptor, for a caller that waits on
        several buses' replies in one select(); None where this bus does not read that way (plain sync read,
        the SDK path, a request the port refused): read_end() then does the whole read. Every read_begin()
        is followed by read_end() before the bus is used otherwise."""
        self._require_connected()
        self._first_result = None
        if not (self.use_fast_sync_read and self.lean_path):
            return None
        result = self._fast_send()
        if result != sdk.COMM_SUCCESS:
            self._first_result = result  # read_end() goes on from this failed attempt
            return None
        self._first_result = _IN_FLIGHT
        return self._rx_fd

    @property
    def read_deadline(self) -> float:
        """perf_counter() time by which the status packet of read_begin() is due (wire time + rx timeout)."""
        return self._rx_deadline

    def read_poll(self) -> bool:
        """Once select() says the port is readable: take what has arrived. True when this read needs no more
        waiting (the packet complete, or bad)."""
        result = self._fast_receive()
        if result is None:
            return False
        self._first_result = result
        return True

    def read_expire(self) -> None:
        """The deadline passed with the packet incomplete and nothing more to read: the attempt failed."""
        self._first_result = self._fast_expired()

    def read_end(self, pos_out: np.ndarray, vel_out: np.ndarray, cur_out: np.ndarray) -> None:
        """read() for a read begun with read_begin(): the overlapped attempt counts as read()'s first, so a
        failed one goes on with read()'s own fallback and retries, and a fault raises BusFault alike."""
        first, self._first_result = self._first_result, None
        if first == _IN_FLIGHT:  # never polled to its end: the bytes may still come; start over
            first = None
        self._require_connected()
        self._transact_read(first)
        self._convert(pos_out, vel_out, cur_out)

    def _read_fast_sdk(self) -> int:
        ph, port = self._ph, self._port
        result = ph.syncReadTx(port, xm430.STATE_BLOCK_ADDRESS, xm430.STATE_BLOCK_SIZE, self._id_list,
                               len(self._id_list), True)
        if result != sdk.COMM_SUCCESS:
            return result
        rx, result = ph.rxPacket(port, True)
        if result != sdk.COMM_SUCCESS:
            return result
        if len(rx) != self._expected_len or rx[4] != sdk.BROADCAST_ID:
            return sdk.COMM_RX_CORRUPT  # e.g. an instruction-error status from firmware without 0x8A
        buf = self._fast_buf
        buf[:] = rx  # same length: filled in place, the numpy view stays valid
        for k, i in enumerate(self._id_list):
            if buf[9 + _SEG * k] != i:
                return sdk.COMM_RX_CORRUPT
        self._rec, self._fields = self._fast_rec, self._fast_fields
        return sdk.COMM_SUCCESS

    def _read_plain(self) -> int:
        ph, port = self._ph, self._port
        result = ph.syncReadTx(port, xm430.STATE_BLOCK_ADDRESS, xm430.STATE_BLOCK_SIZE, self._id_list,
                               len(self._id_list), False)
        if result != sdk.COMM_SUCCESS:
            return result
        buf = self._plain_buf
        for k, i in enumerate(self._id_list):
            data, result, error = ph.readRx(port, i, xm430.STATE_BLOCK_SIZE)
            if result != sdk.COMM_SUCCESS:
                return result
            if len(data) != xm430.STATE_BLOCK_SIZE:
                return sdk.COMM_RX_CORRUPT  # a stale status of another request
            base = 8 + _SEG * k
            buf[base] = error
            buf[base + 1] = i
            buf[base + 2:base + 2 + xm430.STATE_BLOCK_SIZE] = bytes(data)
        self._rec, self._fields = self._plain_rec, self._plain_fields
        return sdk.COMM_SUCCESS

    def _transact_read(self, first: int | None = None) -> None:
        """One read with retries and the plain-read fallback. first: the result of a fast read already tried
        (read_begin/read_poll), taken as the first attempt's."""
        result = sdk.COMM_TX_FAIL
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats["retries"] += 1
            if self.use_fast_sync_read:
                result = first if attempt == 0 and first is not None else self._read_fast()
                if result == sdk.COMM_SUCCESS:
                    self._fast_fail_streak = 0
                    return
                # fall back within the same attempt: if plain works, the firmware may have lost 0x8A
                self.stats["fast_failures"] += 1
                result = self._read_plain()
                if result == sdk.COMM_SUCCESS:
                    self._fast_fail_streak += 1
                    if self._fast_fail_streak >= 3:
                        log.warning("fast sync read failed 3 times while plain sync read worked: "
                                    "switching to plain sync read")
                        self.use_fast_sync_read = False
                    return
            else:
                result = self._read_plain()
                if result == sdk.COMM_SUCCESS:
                    return
        self._comm_fault(f"sync read: {self._ph.getTxRxResult(result)}")

    def read(self, pos_out: np.ndarray, vel_out: np.ndarray, cur_out: np.ndarray) -> None:
        self._require_connected()
        self._transact_read()
        self._convert(pos_out, vel_out, cur_out)

    def _convert(self, pos_out: np.ndarray, vel_out: np.ndarray, cur_out: np.ndarray) -> None:
        """The status errors of the read just made (a hardware alert is a fault), then its values in SI."""
        self.stats["reads"] += 1
        err, pos, vel, cur = self._fields
        if err.any():
            alert = [self.ids[k] for k in range(len(self.ids)) if err[k] & ALERT]
            if alert:
                self._hardware_fault(alert)
            self.stats["status_errors"] += 1
        np.subtract(pos, self._offset, out=pos_out)
        np.multiply(pos_out, self._pos_scale, out=pos_out)
        np.multiply(vel, self._vel_scale, out=vel_out)
        np.multiply(cur, self._cur_scale, out=cur_out)

    def raw_positions(self) -> np.ndarray:
        """Present_Position counts from the last read (before calibration), a fresh int64 array."""
        return self._rec["pos"].astype(np.int64)

    def _sync_write(self, address: int, size: int, lsb: np.ndarray) -> None:
        self._require_connected()
        packet = self._sync_packets[address].fill(lsb) if self.lean_path else None
        if packet is not None:
            self._write_packet(packet)
            return
        if size == 2:
            p = self._param2
            for k in range(len(self._id_list)):
                v = int(lsb[k]) & 0xFFFF
                p[3 * k + 1] = v & 0xFF
                p[3 * k + 2] = v >> 8
        else:
            p = self._param4
            for k in range(len(self._id_list)):
                v = int(lsb[k]) & 0xFFFFFFFF
                p[5 * k + 1] = v & 0xFF
                p[5 * k + 2] = (v >> 8) & 0xFF
                p[5 * k + 3] = (v >> 16) & 0xFF
                p[5 * k + 4] = v >> 24
        for _ in range(self.retries + 1):
            result = self._ph.syncWriteTxOnly(self._port, address, size, p, len(p))
            if result == sdk.COMM_SUCCESS:
                self.stats["writes"] += 1
                return
            self.stats["retries"] += 1
        self._comm_fault(f"sync write to {address}: {self._ph.getTxRxResult(result)}")

    def _write_packet(self, packet: bytearray) -> None:
        """A transmit-only packet (a sync write) straight to the port; like the SDK's path, a failure to
        write is retried `retries` times, then a BusFault."""
        fd = self._port.ser.fd
        for _ in range(self.retries + 1):
            try:
                sent = os.write(fd, packet)
                while sent < len(packet):
                    sent += os.write(fd, memoryview(packet)[sent:])
            except BlockingIOError:
                self.stats["retries"] += 1
                continue
            except _PORT_ERRORS as e:
                raise self._port._lost(e) from e
            self.stats["writes"] += 1
            return
        self._comm_fault(f"sync write: the port took no data after {self.retries + 1} attempts")

    def _sync_write1(self, address: int, value: int) -> int:
        param = []
        for i in self.ids:
            param += [i, value & 0xFF]
        return self._ph.syncWriteTxOnly(self._port, address, 1, param, len(param))

    def _quantize(self, x: np.ndarray, to_lsb: np.ndarray, limit: np.ndarray | None) -> np.ndarray:
        """x (SI) -> signed LSB, rounded and clipped; non-finite entries become 0 (never move on garbage)."""
        t = self._tmp
        np.divide(x, to_lsb, out=t)
        # t·t is finite exactly when every entry is finite (or overflows, and then the exact check runs):
        # unlike np.isfinite(t).all() it makes no temporary array
        if not math.isfinite(t.dot(t)) and not np.isfinite(t).all():
            t[~np.isfinite(t)] = 0.0
        np.rint(t, out=t)
        if limit is not None:
            np.clip(t, -limit, limit, out=t)
        return t

    def write_current(self, current: np.ndarray) -> np.ndarray:
        lsb = self._quantize(current, self._cur_scale, self._limit_lsb)
        self._sync_write(ADDR["Goal_Current"], 2, lsb)
        np.multiply(lsb, self._cur_scale, out=self._cmd_current)
        return self._cmd_current

    def write_velocity(self, velocity: np.ndarray) -> np.ndarray:
        lsb = self._quantize(velocity, self._vel_scale, self._vel_limit_lsb)
        self._sync_write(ADDR["Goal_Velocity"], 4, lsb)
        np.multiply(lsb, self._vel_scale, out=self._cmd_velocity)
        return self._cmd_velocity

    def write_position(self, position: np.ndarray) -> np.ndarray:
        lsb = self._quantize(position, self._pos_scale, None)
        lsb += self._offset
        np.clip(lsb, self._pos_lo, self._pos_hi, out=lsb)
        self._sync_write(ADDR["Goal_Position"], 4, lsb)
        np.subtract(lsb, self._offset, out=self._cmd_position)
        self._cmd_position *= self._pos_scale
        return self._cmd_position

    # ------------------------------------------------------------------ modes and torque
    def set_mode(self, modes: OperatingMode | list[OperatingMode]) -> None:
        self._require_connected()
        wanted = [OperatingMode(m) for m in (modes if isinstance(modes, list) else [modes] * self.n_motors)]
        if len(wanted) != self.n_motors:
            raise ValueError(f"set_mode: {len(wanted)} modes for {self.n_motors} motors")
        was_on = self._torque_on
        self.disable()  # Operating_Mode is EEPROM: the firmware refuses it while torque is on
        for k, (i, m) in enumerate(zip(self.ids, wanted, strict=True)):
            if self.modes[k] != m:
                self._write_reg(i, "Operating_Mode", int(m))
        self.modes = wanted
        self._update_position_window()
        if was_on:
            self.enable()

    def enable(self) -> None:
        """Torque on, after setting each motor's goal to something that does not move it: zero current or
        velocity, the present position, and the Current_Limit as the current-based-position ceiling."""
        self._require_connected()
        for k, (i, m) in enumerate(zip(self.ids, self.modes, strict=True)):
            if m == OperatingMode.CURRENT:
                self._write_reg(i, "Goal_Current", 0)
            elif m == OperatingMode.VELOCITY:
                self._write_reg(i, "Goal_Velocity", 0)
            elif m == OperatingMode.PWM:
                self._write_reg(i, "Goal_PWM", 0)
            else:
                if m == OperatingMode.CURRENT_BASED_POSITION:
                    self._write_reg(i, "Goal_Current", int(self._limit_lsb[k]))
                self._write_reg(i, "Goal_Position", self._read_reg(i, "Present_Position"))
        for i in self.ids:
            self._write_reg(i, "Torque_Enable", 1)
        self._torque_on = True

    def disable(self) -> None:
        """Torque off on every motor of this bus. Never raises; safe from a signal handler or finally.

        A sync write (no status needed, so it reaches every motor that still listens) goes out twice; then
        each motor's Torque_Enable is read back, and rewritten where it is still on. Motors that cannot
        confirm are left in `torque_off_unconfirmed`."""
        self._torque_on = False
        if not self._connected:
            return
        port = self._port
        unconfirmed = []
        try:
            port.is_using = False  # a signal may have interrupted a transaction half-way
            port.clearPort()
            for _ in range(2):
                self._sync_write1(ADDR["Torque_Enable"], 0)
            for i in self.ids:
                for _ in range(2):  # one retry: a lost status should not read as a motor still on
                    value, result, _ = self._read_raw(i, ADDR["Torque_Enable"], 1)
                    if result == sdk.COMM_SUCCESS and value != 0:
                        result, _ = self._write_raw(i, ADDR["Torque_Enable"], 1, 0)
                    if result == sdk.COMM_SUCCESS:
                        break
                else:
                    unconfirmed.append(i)
        except Exception:
            log.exception("torque off on %s failed", self.port_name)
            unconfirmed = list(self.ids)
        self.torque_off_unconfirmed = tuple(unconfirmed)
        if unconfirmed:
            log.error("torque off not confirmed by motors %s on %s", unconfirmed, self.port_name)

    def reboot(self, ids: Sequence[int] | None = None) -> None:
        """Reboot motors (clears a latched hardware error; torque comes back off)."""
        for i in ids or self.ids:
            _, result, _error = self._request(i, sdk.INST_REBOOT, (), 0)
            if result != sdk.COMM_SUCCESS:
                raise BusFault(f"motor {i}: reboot: {self._ph.getTxRxResult(result)}", (i,))
        time.sleep(0.05)

    def close(self) -> None:
        if not self._connected:
            return
        self.disable()
        self._connected = False
        try:
            self._port.closePort()
        except Exception:
            log.exception("closing %s failed", self.port_name)
        atexit.unregister(self.close)

    def _require_connected(self) -> None:
        if not self._connected:
            raise BusFault(f"{self.port_name}: bus not connected (call connect() or use `with`)")

    # ------------------------------------------------------------------ faults
    def _hardware_fault(self, ids: list[int]) -> None:
        bits = {}
        for i in ids:
            value, result, _ = self._read_raw(i, ADDR["Hardware_Error_Status"], 1)
            bits[i] = value if result == sdk.COMM_SUCCESS else -1
        self._raise_hardware(bits)

    def _raise_hardware(self, bits: dict[int, int]) -> None:
        self.stats["faults"] += 1
        self.disable()
        parts = [f"motor {i}: " + (", ".join(decode_hardware_error(b)) if b >= 0 else "status unreadable")
                 for i, b in bits.items()]
        raise BusFault("hardware error: " + "; ".join(parts) + " (reboot the motor to clear)", tuple(bits))

    def _comm_fault(self, what: str) -> None:
        self.stats["faults"] += 1
        self.disable()
        silent = self.torque_off_unconfirmed or tuple(i for i in self.ids if self._ping(i) is None)
        who = f"not answering: motors {list(silent)}" if silent else "every motor still answers a ping"
        raise BusFault(f"{self.port_name}: {what} after {self.retries + 1} attempts; {who}", silent)
