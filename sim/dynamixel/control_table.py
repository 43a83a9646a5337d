"""The XM430-W350 control table as the emulator's firmware sees it: register layout, access, defaults and
ranges, plus a byte-addressed memory that enforces them the way the firmware does (read-only registers, EEPROM
locked while torque is on, values outside their range refused).

Addresses and sizes for the registers the project uses come from common.xm430 (one source of truth); the rest
are from the ROBOTIS e-manual page for the XM430-W350.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from common import xm430

from . import protocol as P

TABLE_SIZE = 147  # Present_Temperature (146) is the last byte the emulator serves
EEPROM_END = 64  # addresses below this are EEPROM: writable only with torque off


@dataclass(frozen=True, slots=True)
class Register:
    name: str
    address: int
    size: int
    writable: bool
    default: int
    lo: int
    hi: int
    signed: bool = False
    allowed: frozenset[int] | None = None  # enumerated values (Operating_Mode, Baud_Rate)


def _reg(name: str, writable: bool, default: int, lo: int = 0, hi: int | None = None,
         allowed: set[int] | None = None, address: int | None = None, size: int | None = None) -> Register:
    if address is None or size is None:
        address, size = xm430.CONTROL_TABLE[name]
    signed = name in xm430.SIGNED
    if hi is None:
        hi = (1 << (8 * size - (1 if signed else 0))) - 1
    return Register(name, address, size, writable, default, lo, hi, signed,
                    frozenset(allowed) if allowed is not None else None)


REGISTERS: tuple[Register, ...] = (
    _reg("Model_Number", False, xm430.MODEL_NUMBER),
    _reg("Model_Information", False, 0, address=2, size=4),
    _reg("Firmware_Version", False, 48),
    _reg("ID", True, 1, 0, P.MAX_ID),
    _reg("Baud_Rate", True, 1, allowed=set(xm430.BAUD_RATES)),
    _reg("Return_Delay_Time", True, 250, 0, 254),
    _reg("Drive_Mode", True, 0, 0, 13),
    _reg("Operating_Mode", True, 3, allowed={0, 1, 3, 4, 5, 16}),
    _reg("Secondary_ID", True, 255, 0, 255, address=12, size=1),
    _reg("Protocol_Type", True, 2, allowed={1, 2}, address=13, size=1),
    _reg("Homing_Offset", True, 0, -1_044_479, 1_044_479),
    _reg("Moving_Threshold", True, 10, 0, 1023, address=24, size=4),
    _reg("Temperature_Limit", True, 80, 0, 100, address=31, size=1),
    _reg("Max_Voltage_Limit", True, 160, 60, 160, address=32, size=2),
    _reg("Min_Voltage_Limit", True, 95, 60, 160, address=34, size=2),
    _reg("PWM_Limit", True, 885, 0, 885, address=36, size=2),
    _reg("Current_Limit", True, xm430.CURRENT_LIMIT_DEFAULT_LSB, 0, xm430.CURRENT_LIMIT_DEFAULT_LSB),
    _reg("Velocity_Limit", True, 200, 0, 1023),
    _reg("Max_Position_Limit", True, 4095, 0, 4095),
    _reg("Min_Position_Limit", True, 0, 0, 4095),
    _reg("Shutdown", True, 52, 0, 255, address=63, size=1),
    _reg("Torque_Enable", True, 0, 0, 1),
    _reg("LED", True, 0, 0, 1),
    _reg("Status_Return_Level", True, 2, 0, 2),
    _reg("Registered_Instruction", False, 0, address=69, size=1),
    _reg("Hardware_Error_Status", False, 0),
    _reg("Velocity_I_Gain", True, 1920, 0, 16383, address=76, size=2),
    _reg("Velocity_P_Gain", True, 100, 0, 16383, address=78, size=2),
    _reg("Position_D_Gain", True, 0, 0, 16383, address=80, size=2),
    _reg("Position_I_Gain", True, 0, 0, 16383, address=82, size=2),
    _reg("Position_P_Gain", True, 800, 0, 16383, address=84, size=2),
    _reg("Bus_Watchdog", True, 0, 0, 127, address=98, size=1),
    _reg("Goal_PWM", True, 0, -885, 885),
    _reg("Goal_Current", True, 0, -xm430.CURRENT_LIMIT_DEFAULT_LSB, xm430.CURRENT_LIMIT_DEFAULT_LSB),
    _reg("Goal_Velocity", True, 0, -1023, 1023),
    _reg("Profile_Acceleration", True, 0, 0, 32767, address=108, size=4),
    _reg("Profile_Velocity", True, 0, 0, 32767, address=112, size=4),
    _reg("Goal_Position", True, 0, -1_048_575, 1_048_575),
    _reg("Realtime_Tick", False, 0, address=120, size=2),
    _reg("Moving", False, 0),
    _reg("Moving_Status", False, 0, address=123, size=1),
    _reg("Present_PWM", False, 0),
    _reg("Present_Current", False, 0),
    _reg("Present_Velocity", False, 0),
    _reg("Present_Position", False, 0),
    _reg("Velocity_Trajectory", False, 0, address=136, size=4),
    _reg("Position_Trajectory", False, 0, address=140, size=4),
    _reg("Present_Input_Voltage", False, 120),
    _reg("Present_Temperature", False, 30),
)

BY_NAME: dict[str, Register] = {r.name: r for r in REGISTERS}
# address -> register starting there; used to check that a write covers whole registers only
BY_ADDRESS: dict[int, Register] = {r.address: r for r in REGISTERS}

# name -> (unpack_from, pack_into, address, width mask): get/set run on every register access of the firmware
# loop (several per motor per physics step), so each is one struct call on the memory, not a slice and an int.
_FORMATS = {1: "B", 2: "H", 4: "I"}


def _code(r: Register) -> str:
    return _FORMATS[r.size].lower() if r.signed else _FORMATS[r.size]


_CODEC = {r.name: (struct.Struct("<" + _code(r)).unpack_from, struct.Struct("<" + _FORMATS[r.size]).pack_into,
                   r.address, (1 << (8 * r.size)) - 1) for r in REGISTERS}



def _whole_table() -> tuple[struct.Struct, dict[str, int]]:
    """One struct over the whole table (every register at its address, the gaps as pad bytes) and each
    register's index in what it unpacks: the firmware loop reads its inputs in one call (values())."""
    fmt, pos, index = "<", 0, {}
    for r in sorted(REGISTERS, key=lambda r: r.address):
        assert r.address >= pos, f"{r.name} overlaps the register before it"
        if r.address > pos:
            fmt += f"{r.address - pos}x"
        fmt += _code(r)
        index[r.name] = len(index)
        pos = r.address + r.size
    return struct.Struct(fmt), index


_TABLE_STRUCT, VALUE_INDEX = _whole_table()
# Present_Current, Present_Velocity and Present_Position lie back to back: one struct stores all three
_PRESENT = struct.Struct("<HII")
_PRESENT_AT, _MOVING_AT = BY_NAME["Present_Current"].address, BY_NAME["Moving"].address
assert BY_NAME["Present_Velocity"].address == _PRESENT_AT + 2
assert BY_NAME["Present_Position"].address == _PRESENT_AT + 6

# Goals whose range the firmware checks against another register (a Data Limit error when exceeded).
_LIMITED_BY = {"Goal_Current": "Current_Limit", "Goal_Velocity": "Velocity_Limit", "Goal_PWM": "PWM_Limit"}


class WriteRefused(Exception):
    """A write the firmware would refuse; `error` is the status-packet error number."""

    def __init__(self, error: int, why: str) -> None:
        self.error = error
        super().__init__(why)


class ControlTableMemory:
    """One motor's control table as bytes. Reads return raw bytes; writes are validated as a whole and applied
    only if every register in them is acceptable (the firmware's all-or-nothing behaviour)."""

    def __init__(self, dxl_id: int) -> None:
        self.mem = bytearray(TABLE_SIZE)
        self.factory_reset(keep_id=False)
        self.set("ID", dxl_id)

    def factory_reset(self, keep_id: bool = True, keep_baud: bool = False) -> None:
        dxl_id, baud = self.get("ID"), self.get("Baud_Rate")
        for r in REGISTERS:
            self.set(r.name, r.default)
        if keep_id:
            self.set("ID", dxl_id)
        if keep_baud:
            self.set("Baud_Rate", baud)

    def reset_ram(self) -> None:
        """What a reboot does: RAM back to defaults, EEPROM kept."""
        for r in REGISTERS:
            if r.address >= EEPROM_END:
                self.set(r.name, r.default)

    def get(self, name: str) -> int:
        unpack, _, address, _ = _CODEC[name]
        return unpack(self.mem, address)[0]

    def set(self, name: str, value: int) -> None:
        """Internal (firmware-side) store: no access checks; wraps to the register width."""
        _, pack, address, mask = _CODEC[name]
        pack(self.mem, address, value & mask)

    def store_present(self, current: int, velocity: int, position: int, moving: int) -> None:
        """The firmware's sampled state (Present_Current, _Velocity, _Position and Moving) in one store;
        like set(), each value wraps to its register's width."""
        _PRESENT.pack_into(self.mem, _PRESENT_AT, current & 0xFFFF, velocity & 0xFFFFFFFF,
                           position & 0xFFFFFFFF)
        self.mem[_MOVING_AT] = moving & 0xFF

    def values(self) -> tuple[int, ...]:
        """Every register's value, at its index in VALUE_INDEX (one struct call for the firmware loop)."""
        return _TABLE_STRUCT.unpack_from(self.mem)

    def read(self, address: int, length: int) -> bytes:
        if length < 1 or address < 0 or address + length > TABLE_SIZE:
            raise WriteRefused(P.ERR_ACCESS, f"read {address}+{length} outside the table")
        return bytes(self.mem[address:address + length])

    def check_write(self, address: int, data: bytes) -> list[tuple[Register, int]]:
        """Validate a write; return the (register, value) pairs it would store. Raises WriteRefused."""
        end = address + len(data)
        if not data or address < 0 or end > TABLE_SIZE:
            raise WriteRefused(P.ERR_ACCESS, f"write {address}+{len(data)} outside the table")
        out: list[tuple[Register, int]] = []
        a = address
        while a < end:
            r = BY_ADDRESS.get(a)
            if r is None:
                raise WriteRefused(P.ERR_ACCESS, f"address {a} is not the start of a register")
            if a + r.size > end:
                raise WriteRefused(P.ERR_DATA_LENGTH, f"{r.name} needs {r.size} bytes")
            if not r.writable:
                raise WriteRefused(P.ERR_ACCESS, f"{r.name} is read-only")
            if r.address < EEPROM_END and self.get("Torque_Enable") == 1:
                raise WriteRefused(P.ERR_ACCESS, f"{r.name} is EEPROM and torque is on")
            value = int.from_bytes(data[a - address:a - address + r.size], "little", signed=r.signed)
            if r.allowed is not None and value not in r.allowed:
                raise WriteRefused(P.ERR_DATA_RANGE, f"{r.name}={value} not one of {sorted(r.allowed)}")
            if not r.lo <= value <= r.hi:
                raise WriteRefused(P.ERR_DATA_RANGE, f"{r.name}={value} outside [{r.lo}, {r.hi}]")
            limit_name = _LIMITED_BY.get(r.name)
            if limit_name is not None and abs(value) > self.get(limit_name):
                raise WriteRefused(P.ERR_DATA_LIMIT, f"{r.name}={value} beyond {limit_name}")
            if r.name == "Goal_Position" and self.get("Operating_Mode") == 3 and not (
                    self.get("Min_Position_Limit") <= value <= self.get("Max_Position_Limit")):
                raise WriteRefused(P.ERR_DATA_LIMIT, f"Goal_Position={value} outside the position limits")
            out.append((r, value))
            a += r.size
        return out
