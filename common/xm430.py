"""DYNAMIXEL XM430-W350 facts shared by every backend: the Protocol 2.0 control table and the unit
conversions.

Data only. Source: ROBOTIS e-manual (docs/en/dxl/x/xm430-w350.md); the units are in docs/physics.md §1. SimBus
and the protocol emulator (sim/) quantize with exactly these constants, so sim data looks like hardware data.
"""

from __future__ import annotations

import math

from common.errors import BiactError

MODEL_NUMBER = 1020  # XM430-W350

# name: (address, size in bytes)
CONTROL_TABLE: dict[str, tuple[int, int]] = {
    "Model_Number": (0, 2),
    "Firmware_Version": (6, 1),
    "ID": (7, 1),
    "Baud_Rate": (8, 1),
    "Return_Delay_Time": (9, 1),
    "Drive_Mode": (10, 1),
    "Operating_Mode": (11, 1),
    "Homing_Offset": (20, 4),
    "Current_Limit": (38, 2),
    "Velocity_Limit": (44, 4),
    "Max_Position_Limit": (48, 4),
    "Min_Position_Limit": (52, 4),
    "Torque_Enable": (64, 1),
    "LED": (65, 1),
    "Status_Return_Level": (68, 1),
    "Hardware_Error_Status": (70, 1),
    "Goal_PWM": (100, 2),
    "Goal_Current": (102, 2),
    "Goal_Velocity": (104, 4),
    "Goal_Position": (116, 4),
    "Moving": (122, 1),
    "Present_PWM": (124, 2),
    "Present_Current": (126, 2),
    "Present_Velocity": (128, 4),
    "Present_Position": (132, 4),
    "Present_Input_Voltage": (144, 2),
    "Present_Temperature": (146, 1),
}

# Signed registers (two's complement on the wire).
SIGNED = frozenset(
    {
        "Homing_Offset",
        "Goal_PWM",
        "Goal_Current",
        "Goal_Velocity",
        "Goal_Position",
        "Present_PWM",
        "Present_Current",
        "Present_Velocity",
        "Present_Position",
    }
)

# Baud_Rate register value -> bits per second.
BAUD_RATES: dict[int, int] = {
    0: 9600,
    1: 57600,
    2: 115200,
    3: 1_000_000,
    4: 2_000_000,
    5: 3_000_000,
    6: 4_000_000,
    7: 4_500_000,
}

# The one read block of the 1 kHz loop: Present_Current .. Present_Position (addresses 126-135).
STATE_BLOCK_ADDRESS = 126
STATE_BLOCK_SIZE = 10

# Unit conversions at the output shaft.
COUNTS_PER_REV = 4096
RAD_PER_COUNT = 2.0 * math.pi / COUNTS_PER_REV
POSITION_CENTER = 2048  # counts at 0 rad (straight joint) before the homing offset
RPM_PER_LSB = 0.229
RAD_S_PER_LSB = RPM_PER_LSB * 2.0 * math.pi / 60.0
AMP_PER_LSB = 2.69e-3
CURRENT_LIMIT_DEFAULT_LSB = 1193  # about 3.2 A

# Motor model (no official torque constant; calibrate. 1.78 N*m/A from the stall spec at 12 V).
TORQUE_CONSTANT_NM_PER_A = 1.78
GEAR_RATIO = 353.5
STALL_TORQUE_NM = 4.1
NO_LOAD_SPEED_RAD_S = 46.0 * 2.0 * math.pi / 60.0

# Hardware_Error_Status bits.
HW_ERROR_BITS: dict[int, str] = {
    0: "input_voltage",
    2: "overheating",
    3: "motor_encoder",
    4: "electrical_shock",
    5: "overload",
}


def parse_motor_ids(spec: str, flag: str = "--ids") -> list[int]:
    """DYNAMIXEL IDs from a command line: '1-7' or '1,2,5-7' -> [1, 2, 5, 6, 7]; `flag` names the option in
    the error."""
    ids: list[int] = []
    try:
        for part in spec.split(","):
            part = part.strip()
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                ids.extend(range(lo, hi + 1))
            elif part:
                ids.append(int(part))
    except ValueError as e:
        raise BiactError(f"{flag} {spec!r}: expected IDs like 1-7 or 1,2,5") from e
    if not ids or len(set(ids)) != len(ids) or not all(0 <= i <= 252 for i in ids):
        raise BiactError(f"{flag} {spec!r}: need distinct IDs in 0..252")
    return ids
