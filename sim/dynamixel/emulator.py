"""XM430-W350 motors speaking DYNAMIXEL Protocol 2.0 on a pseudo-terminal.

The host side opens `emulator.port` (the pty slave) exactly like /dev/ttyUSB0: the real dynamixel-sdk and
pyserial work unchanged. The emulator serves ping, read, write, reg write/action, sync read, fast sync read
(0x8A), sync write, reboot, clear and factory reset, with CRC checks, byte stuffing and status error codes,
and a motor model behind each control table so positions move when current is commanded.

Baud rate: the host's setBaudRate lands in the pty's termios; the emulator reads it back (TCGETS2) and a motor
ignores packets sent at a rate other than its Baud_Rate register, as a real bus would.

Optional wire timing (`wire_timing=True`): before answering, the emulator sleeps until the request and the
reply would have crossed a real bus at that baud (10 bits per byte, plus Return_Delay_Time), so benchmarks see
honest bus time. Faults for tests: `silence(id)` (a motor stops answering), `inject_hardware_error(id, bits)`,
and `fast_sync_read=False` (firmware without 0x8A: it ignores the instruction).
"""

from __future__ import annotations

import array
import contextlib
import fcntl
import logging
import os
import select
import struct
import threading
import time
import tty
from collections.abc import Iterable
from dataclasses import dataclass, field

from common import xm430
from sim.motor_model import FirmwareGains

from . import protocol as P
from .control_table import BY_NAME, VALUE_INDEX, ControlTableMemory, WriteRefused
from .motor import LoadParams, MotorModel

log = logging.getLogger("biact.dxl_emulator")

_TCGETS2 = 0x802C542A  # Linux termios2 read; c_ispeed/c_ospeed sit at byte 36/40 (x86-64, aarch64)
_OSPEED = struct.Struct("I")
_BAUD_VALUE = {bps: value for value, bps in xm430.BAUD_RATES.items()}
_PHYSICS_DT = 1e-3
_INTER_BYTE_TIMEOUT_S = 0.02
# where the firmware loop's inputs sit in ControlTableMemory.values()
(_DRIVE_MODE, _OPERATING_MODE, _TORQUE_ENABLE, _CURRENT_LIMIT, _GOAL_CURRENT, _GOAL_PWM, _GOAL_VELOCITY,
 _GOAL_POSITION, _HOMING_OFFSET, _POSITION_P, _POSITION_I, _POSITION_D, _VELOCITY_P, _VELOCITY_I,
 _MOVING_THRESHOLD) = (VALUE_INDEX[name] for name in (
    "Drive_Mode", "Operating_Mode", "Torque_Enable", "Current_Limit", "Goal_Current", "Goal_PWM",
    "Goal_Velocity", "Goal_Position", "Homing_Offset", "Position_P_Gain", "Position_I_Gain",
    "Position_D_Gain", "Velocity_P_Gain", "Velocity_I_Gain", "Moving_Threshold"))


class EmulatedMotor:
    """One XM430: its control table, its motor model and its fault switches."""

    def __init__(self, dxl_id: int, baud_value: int, params: LoadParams, theta: float) -> None:
        self.table = ControlTableMemory(dxl_id)
        self.table.set("Baud_Rate", baud_value)
        self.model = MotorModel(params, theta)
        self.silent = False
        self.drop_packets = 0  # a flaky line: this motor misses the next N packets on the bus
        self.corrupt_replies = 0  # ... or garbles the CRC of its next N replies
        self.stale_before = 0  # ... or sends a late status of an earlier write before its next N replies
        self.pending_write: tuple[int, bytes] | None = None  # REG_WRITE waiting for ACTION
        self._gain_regs: tuple[int, ...] = ()
        self._gains = FirmwareGains()

    @property
    def dxl_id(self) -> int:
        return self.table.get("ID")

    @property
    def baud(self) -> int:
        return xm430.BAUD_RATES[self.table.get("Baud_Rate")]

    def error_byte(self, error: int = 0) -> int:
        return error | (P.ERR_ALERT if self.table.get("Hardware_Error_Status") else 0)

    def _sign(self) -> int:
        return -1 if self.table.get("Drive_Mode") & 1 else 1

    def advance(self, dt: float) -> None:
        """Run the firmware loops and the model for dt seconds, in steps of at most 1 ms."""
        v = self.table.values()  # the firmware's inputs in one read of its RAM, not a get() each
        s = -1 if v[_DRIVE_MODE] & 1 else 1
        mode = v[_OPERATING_MODE]
        torque_on = v[_TORQUE_ENABLE] == 1
        limit = v[_CURRENT_LIMIT] * xm430.AMP_PER_LSB
        goal_current = s * v[_GOAL_CURRENT] * xm430.AMP_PER_LSB
        goal_pwm = s * v[_GOAL_PWM]
        goal_velocity = s * v[_GOAL_VELOCITY] * xm430.RAD_S_PER_LSB
        goal_position = s * (v[_GOAL_POSITION] - v[_HOMING_OFFSET] - xm430.POSITION_CENTER) \
            * xm430.RAD_PER_COUNT
        regs = (v[_POSITION_P], v[_POSITION_I], v[_POSITION_D], v[_VELOCITY_P], v[_VELOCITY_I])
        if regs != self._gain_regs:  # the host rarely writes the gain registers: one object per change
            self._gain_regs, self._gains = regs, FirmwareGains(*regs)
        gains = self._gains
        n = max(1, int(dt / _PHYSICS_DT + 0.999))
        h = dt / n
        m = self.model
        for _ in range(n):
            m.step(h, m.demand(mode, torque_on, goal_current, goal_velocity, goal_position, limit, gains, h,
                               goal_pwm))
        self._store_present(s, v[_HOMING_OFFSET], v[_MOVING_THRESHOLD])

    def refresh_present(self) -> None:
        t = self.table
        self._store_present(self._sign(), t.get("Homing_Offset"), t.get("Moving_Threshold"))

    def _store_present(self, s: int, homing_offset: int, moving_threshold: int) -> None:
        m = self.model
        counts = round(xm430.POSITION_CENTER + s * m.theta / xm430.RAD_PER_COUNT) + homing_offset
        self.table.store_present(round(s * m.current / xm430.AMP_PER_LSB),
                                 round(s * m.omega / xm430.RAD_S_PER_LSB), counts,
                                 1 if abs(m.omega) > moving_threshold * xm430.RAD_S_PER_LSB else 0)

    def write(self, address: int, data: bytes) -> int:
        """A host write through the firmware's checks; returns the status error number (0 = stored)."""
        try:
            pairs = self.table.check_write(address, data)
        except WriteRefused as e:
            return e.error
        for reg, value in pairs:
            if reg.name == "Torque_Enable" and value == 1 and self.table.get("Hardware_Error_Status"):
                continue  # shutdown latched: torque stays off until a reboot
            self.table.set(reg.name, value)
        return 0


@dataclass
class EmulatorStats:
    packets: int = 0
    crc_errors: int = 0
    ignored: int = 0  # wrong baud, unsupported instruction, silent target
    internal_errors: int = 0  # emulator bugs caught per packet (logged), so one bad packet never stops it
    bytes_in: int = 0
    bytes_out: int = 0
    busy_s: float = 0.0  # time spent decoding and answering (emulator overhead, not bus time)
    wire_s: float = 0.0  # modelled bytes-on-wire time (only with wire_timing)
    by_instruction: dict[int, int] = field(default_factory=dict)


class DxlEmulator:
    """Motors `ids` on one pty. Use as a context manager, or start()/stop(). Thread-safe public methods."""

    def __init__(self, ids: Iterable[int], *, baud: int = 57_600, fast_sync_read: bool = True,
                 wire_timing: bool = False, params: LoadParams | None = None,
                 initial_positions: Iterable[float] | None = None, link: str | None = None,
                 spin_s: float = 2e-4) -> None:
        """spin_s: with wire timing, the last stretch before a reply is due is spun instead of slept (a sleep
        overshoots by more than a 4 Mbps byte). 0 sleeps all the way: replies come somewhat late, never early,
        and an emulator costs no CPU while it waits, which matters where several share a small machine's
        cores with the host under test (bench dxl's whole-rig rows)."""
        if baud not in _BAUD_VALUE:
            raise ValueError(f"baud {baud} is not an XM430 rate (allowed: {sorted(_BAUD_VALUE)})")
        ids = list(ids)
        thetas = list(initial_positions) if initial_positions is not None else [0.0] * len(ids)
        self.motors: dict[int, EmulatedMotor] = {
            i: EmulatedMotor(i, _BAUD_VALUE[baud], params or LoadParams(), th)
            for i, th in zip(ids, thetas, strict=True)}
        self.fast_sync_read = fast_sync_read
        self.wire_timing = wire_timing
        self.stats = EmulatorStats()
        self._lock = threading.RLock()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # until the host configures it: no echo, no line editing
        self.port = os.ttyname(self._slave)
        self.link = link
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._t_phys = time.perf_counter()
        self._bus_free = 0.0
        self._default_baud = baud
        self.spin_s = spin_s
        self._termios2 = array.array("B", bytes(64))  # read in place by every packet's baud check

    # ---- lifecycle ----
    def start(self) -> DxlEmulator:
        if self.link:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)
            os.symlink(self.port, self.link)
        self._thread = threading.Thread(target=self._serve, name="dxl-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.link:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)
        fds, self._master, self._slave = (self._master, self._slave), -1, -1  # once: a second stop() must not
        for fd in fds:                                                       # close a reused descriptor
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)

    def __enter__(self) -> DxlEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- test and user controls ----
    def register(self, dxl_id: int, name: str) -> int:
        with self._lock:
            self._advance(time.perf_counter())
            return self.motors[dxl_id].table.get(name)

    def set_register(self, dxl_id: int, name: str, value: int) -> None:
        """Firmware-side store, bypassing the host-write checks (set up a scenario)."""
        with self._lock:
            self.motors[dxl_id].table.set(name, value)

    def torque_enabled(self) -> dict[int, int]:
        with self._lock:
            return {i: m.table.get("Torque_Enable") for i, m in self.motors.items()}

    def silence(self, dxl_id: int, silent: bool = True) -> None:
        with self._lock:
            self.motors[dxl_id].silent = silent

    def inject_hardware_error(self, dxl_id: int, bits: int) -> None:
        """Raise Hardware_Error_Status bits; shutdown bits (the Shutdown register) drop torque, as firmware
        does."""
        with self._lock:
            t = self.motors[dxl_id].table
            t.set("Hardware_Error_Status", t.get("Hardware_Error_Status") | bits)
            if bits & t.get("Shutdown"):
                t.set("Torque_Enable", 0)

    def move_by_hand(self, dxl_id: int, theta: float) -> None:
        """Put the shaft at theta (rad, model frame), as a person moving a torque-off joint would."""
        with self._lock:
            m = self.motors[dxl_id]
            m.model.theta = theta
            m.model.omega = 0.0
            m.refresh_present()

    def drop_next(self, dxl_id: int, packets: int) -> None:
        """The motor misses the next `packets` packets on the bus (a transient line fault)."""
        with self._lock:
            self.motors[dxl_id].drop_packets = packets

    def corrupt_next(self, dxl_id: int, replies: int) -> None:
        """The motor's next `replies` status packets carry a wrong CRC."""
        with self._lock:
            self.motors[dxl_id].corrupt_replies = replies

    def stale_next(self, dxl_id: int, replies: int) -> None:
        """Before each of the motor's next `replies` status packets, send a late write status (no parameters),
        as a reply that missed its own request's timeout would arrive."""
        with self._lock:
            self.motors[dxl_id].stale_before = replies

    def set_load(self, dxl_id: int, torque: float) -> None:
        with self._lock:
            self.motors[dxl_id].model.load_torque = torque

    def position(self, dxl_id: int) -> float:
        with self._lock:
            self._advance(time.perf_counter())
            return self.motors[dxl_id].model.theta

    def reset_stats(self) -> None:
        with self._lock:
            self.stats = EmulatorStats()

    # ---- the serving loop ----
    def _tty_baud(self) -> int | None:
        buf = self._termios2
        try:
            fcntl.ioctl(self._master, _TCGETS2, buf, True)
        except OSError:
            return None
        return _OSPEED.unpack_from(buf, 40)[0]

    def _advance(self, now: float, *, whole_steps: bool = False) -> None:
        """Motor physics up to `now`. whole_steps (per packet): only once a full physics step (1 ms) is due,
        as a firmware samples on its own clock; without it (a test asking for a register) up to now. Two
        packets a cycle would otherwise each run a step of every motor's model, which alone costs more CPU
        than the host side of the bus."""
        dt = now - self._t_phys
        if dt <= 0.0 or (whole_steps and dt < _PHYSICS_DT):
            return
        self._t_phys = now
        dt = min(dt, 0.5)  # after a long stall, do not spend seconds catching up
        for m in self.motors.values():
            m.advance(dt)

    def _serve(self) -> None:
        _tight_timer_slack()
        reader = P.PacketReader()
        last_rx = 0.0
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not ready:
                with self._lock:
                    self._advance(time.perf_counter())
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:
                time.sleep(0.01)
                continue
            t_arrival = time.perf_counter()
            if reader.pending and t_arrival - last_rx > _INTER_BYTE_TIMEOUT_S:
                reader.discard()  # like the firmware: a frame that stalls is dropped, not waited for
            last_rx = t_arrival
            for pkt in reader.feed(data):
                t0 = time.perf_counter()
                with self._lock:
                    self._advance(t0, whole_steps=True)
                    baud = self._tty_baud()
                    try:
                        replies = self._handle(pkt, baud)
                        if pkt.inst in (P.WRITE, P.ACTION, P.FACTORY_RESET):
                            self._reindex()
                    except Exception:
                        log.exception("emulator failed on instruction 0x%02x for ID %d", pkt.inst, pkt.dxl_id)
                        self.stats.internal_errors += 1
                        replies = []
                    self.stats.busy_s += time.perf_counter() - t0
                    self.stats.bytes_in += pkt.wire_bytes
                with contextlib.suppress(OSError):  # the host closed the port mid-reply
                    self._send(replies, pkt, baud, t_arrival)

    def _send(self, replies: list[tuple[EmulatedMotor, bytes]], pkt: P.Packet, baud: int | None,
              t_arrival: float) -> None:
        # Stats are counted before each write: once the host has the reply, it may read them.
        st = self.stats
        if self.wire_timing and baud:
            byte_s = 10.0 / baud
            t = max(t_arrival, self._bus_free) + pkt.wire_bytes * byte_s
            st.wire_s += pkt.wire_bytes * byte_s
            if not replies:
                self._bus_free = t
            for motor, data in replies:
                t += motor.table.get("Return_Delay_Time") * 2e-6 + len(data) * byte_s
                st.wire_s += len(data) * byte_s
                st.bytes_out += len(data)
                self._bus_free = t
                _sleep_until(t, self.spin_s)
                os.write(self._master, data)
        else:
            for _, data in replies:
                st.bytes_out += len(data)
                os.write(self._master, data)

    # ---- instruction handling (called with the lock held) ----
    def _listening(self, baud: int | None) -> list[EmulatedMotor]:
        if baud is None:
            return [m for m in self.motors.values() if not m.silent and not m.drop_packets]
        value = _BAUD_VALUE.get(baud)  # a motor listens at the rate its Baud_Rate register names
        return [m for m in self.motors.values() if not m.silent and not m.drop_packets
                and m.table.get("Baud_Rate") == value]

    def _handle(self, pkt: P.Packet, baud: int | None) -> list[tuple[EmulatedMotor, bytes]]:
        st = self.stats
        st.packets += 1
        st.by_instruction[pkt.inst] = st.by_instruction.get(pkt.inst, 0) + 1
        replies = self._handle_packet(pkt, baud)
        for m in self.motors.values():
            if m.drop_packets:
                m.drop_packets -= 1
        out = []
        for m, data in replies:
            if m.corrupt_replies and pkt.inst != P.FAST_SYNC_READ:  # that one garbles itself (_sync_read)
                m.corrupt_replies -= 1
                data = data[:-1] + bytes([data[-1] ^ 0xFF])
            if m.stale_before and pkt.inst != P.FAST_SYNC_READ:
                m.stale_before -= 1
                out.append((m, P.status(m.dxl_id, m.error_byte())))
            out.append((m, data))
        return out

    def _handle_packet(self, pkt: P.Packet, baud: int | None) -> list[tuple[EmulatedMotor, bytes]]:
        st = self.stats
        listening = self._listening(baud)
        if not pkt.crc_ok:
            st.crc_errors += 1
            return [(m, P.status(m.dxl_id, m.error_byte(P.ERR_CRC))) for m in listening
                    if m.dxl_id == pkt.dxl_id]
        if pkt.inst in (P.SYNC_READ, P.FAST_SYNC_READ):
            return self._sync_read(pkt, listening)
        if pkt.inst == P.SYNC_WRITE:
            self._sync_write(pkt, listening)
            return []
        broadcast = pkt.dxl_id == P.BROADCAST_ID
        targets = [m for m in listening if broadcast or m.dxl_id == pkt.dxl_id]
        if not targets:
            st.ignored += 1
            return []
        replies = []
        for m in sorted(targets, key=lambda m: m.dxl_id):
            reply = self._handle_one(m, pkt)
            if reply is None:
                continue
            error, params = reply
            srl = m.table.get("Status_Return_Level")
            if broadcast and pkt.inst != P.PING:
                continue  # broadcast instructions get no status, except ping
            if pkt.inst != P.PING and (srl == 0 or (srl == 1 and pkt.inst != P.READ)):
                continue
            replies.append((m, P.status(m.dxl_id, m.error_byte(error), params)))
            self._after_status(m, pkt)
        return replies

    def _handle_one(self, m: EmulatedMotor, pkt: P.Packet) -> tuple[int, bytes] | None:
        inst, prm = pkt.inst, pkt.params
        if inst == P.PING:
            return 0, struct.pack("<HB", m.table.get("Model_Number"), m.table.get("Firmware_Version"))
        if inst == P.READ:
            if len(prm) != 4:
                return P.ERR_DATA_LENGTH, b""
            address, length = struct.unpack("<HH", prm)
            try:
                return 0, m.table.read(address, length)
            except WriteRefused as e:
                return e.error, b""
        if inst in (P.WRITE, P.REG_WRITE):
            if len(prm) < 3:
                return P.ERR_DATA_LENGTH, b""
            address = prm[0] | (prm[1] << 8)
            if inst == P.REG_WRITE:
                m.pending_write = (address, bytes(prm[2:]))
                m.table.set("Registered_Instruction", 1)
                return 0, b""
            return m.write(address, bytes(prm[2:])), b""
        if inst == P.ACTION:
            if m.pending_write is not None:
                m.write(*m.pending_write)
                m.pending_write = None
                m.table.set("Registered_Instruction", 0)
            return 0, b""
        if inst in (P.REBOOT, P.FACTORY_RESET, P.CLEAR):
            return 0, b""  # the effect happens after the status goes out (_after_status)
        return P.ERR_INSTRUCTION, b""

    def _reindex(self) -> None:
        """A write to ID (or a factory reset) renames a motor; later IDs win a clash, as on a real bus."""
        if any(k != m.dxl_id for k, m in self.motors.items()):
            self.motors = {m.dxl_id: m for m in self.motors.values()}

    def _after_status(self, m: EmulatedMotor, pkt: P.Packet) -> None:
        if pkt.inst == P.REBOOT:
            self._reboot(m)
        elif pkt.inst == P.FACTORY_RESET:
            option = pkt.params[0] if pkt.params else 0xFF
            m.table.factory_reset(keep_id=option in (0x01, 0x02), keep_baud=option == 0x02)
            if option == 0xFF:  # factory ID is 1
                m.table.set("ID", 1)
        elif pkt.inst == P.CLEAR:
            m.model.theta = (m.model.theta + 3.141592653589793) % 6.283185307179586 - 3.141592653589793

    def _reboot(self, m: EmulatedMotor) -> None:
        m.table.reset_ram()
        m.model.omega = 0.0
        m.model.current = 0.0
        m.pending_write = None
        m.refresh_present()

    def _sync_read(self, pkt: P.Packet, listening: list[EmulatedMotor]) -> list[tuple[EmulatedMotor, bytes]]:
        fast = pkt.inst == P.FAST_SYNC_READ
        if pkt.dxl_id != P.BROADCAST_ID or len(pkt.params) < 5 or (fast and not self.fast_sync_read):
            self.stats.ignored += 1
            return []
        address, length = struct.unpack_from("<HH", pkt.params)
        wanted = list(pkt.params[4:])
        by_id = {m.dxl_id: m for m in listening}
        if not fast:
            # each motor answers after the one listed before it; a missing motor breaks the chain there
            replies = []
            for i in wanted:
                m = by_id.get(i)
                if m is None:
                    break
                try:
                    replies.append((m, P.status(i, m.error_byte(), m.table.read(address, length))))
                except WriteRefused as e:
                    replies.append((m, P.status(i, m.error_byte(e.error))))
            return replies
        # Fast sync read: one packet with ID 0xFE; each motor appends ERR, ID, data and a CRC of everything so
        # far, so the last motor's CRC is the packet's. No byte stuffing (the SDK does not remove it here).
        seg = length + 4
        total_len = 1 + seg * len(wanted)
        out = bytearray(P.HEADER + bytes([P.BROADCAST_ID, total_len & 0xFF, total_len >> 8, P.STATUS]))
        first: EmulatedMotor | None = None
        garbled = False
        crc = P.crc16(out)  # carried along: each motor's CRC covers only what it adds to the one before
        for i in wanted:
            m = by_id.get(i)
            if m is None:
                break  # the chain stops: the host gets a truncated packet and times out
            first = first or m
            if m.corrupt_replies:
                m.corrupt_replies -= 1
                garbled = True
            try:
                data, err = m.table.read(address, length), 0
            except WriteRefused as e:
                data, err = bytes(length), e.error
            seg = bytes((m.error_byte(err), i)) + data
            crc = P.crc16(seg, crc)
            tail = bytes((crc & 0xFF, crc >> 8))
            out += seg + tail
            crc = P.crc16(tail, crc)
        if first is None:
            return []
        if garbled:
            out[-1] ^= 0xFF
        return [(first, bytes(out))]

    def _sync_write(self, pkt: P.Packet, listening: list[EmulatedMotor]) -> None:
        prm = pkt.params
        if pkt.dxl_id != P.BROADCAST_ID or len(prm) < 4:
            return
        address, length = struct.unpack_from("<HH", prm)
        by_id = {m.dxl_id: m for m in listening}
        step = 1 + length
        for k in range(4, len(prm) - length, step):
            m = by_id.get(prm[k])
            if m is not None:
                m.write(address, bytes(prm[k + 1:k + 1 + length]))


def _sleep_until(t: float, spin_s: float = 2e-4) -> None:
    """Sleep, then spin the last `spin_s`: time.sleep alone overshoots by far more than a 4 Mbps byte."""
    while True:
        rem = t - time.perf_counter()
        if rem <= 0.0:
            return
        if spin_s <= 0.0:
            time.sleep(rem)
        elif rem > spin_s + 1e-4:
            time.sleep(rem - spin_s)


def _tight_timer_slack() -> None:
    """1 µs timer slack for this thread (Linux prctl PR_SET_TIMERSLACK; the default 50 µs would make every
    modelled reply that much later). Best effort: elsewhere the default stays."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, 1000, 0, 0, 0)  # PR_SET_TIMERSLACK, ns
    except (OSError, AttributeError):
        pass


REGISTER_NAMES = tuple(BY_NAME)
