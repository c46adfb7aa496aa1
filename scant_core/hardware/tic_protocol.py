"""The Pololu Tic's USB protocol as data: vendor and product ids, request types, the command,
setting and variable codes (:class:`Command`, :class:`Setting`, operation states, flag and error
bits), step-mode codes and the current-limit tables with their encodings for each model."""

from __future__ import annotations

from enum import IntEnum, IntFlag

VENDOR_ID = 0x1FFB
PRODUCTS = {0x00B3: "T825", 0x00B5: "T834", 0x00BD: "T500", 0x00C3: "N825", 0x00C9: "T249", 0x00CB: "36v4"}

REQ_OUT = 0x40  # vendor, host to device
REQ_IN = 0xC0  # vendor, device to host
VARIABLES_SIZE = 0x55


class Command(IntEnum):
    SET_TARGET_POSITION = 0xE0
    SET_TARGET_VELOCITY = 0xE3
    HALT_AND_SET_POSITION = 0xEC
    HALT_AND_HOLD = 0x89
    GO_HOME = 0x97
    RESET_COMMAND_TIMEOUT = 0x8C
    DEENERGIZE = 0x86
    ENERGIZE = 0x85
    EXIT_SAFE_START = 0x83
    ENTER_SAFE_START = 0x8F
    RESET = 0xB0
    CLEAR_DRIVER_ERROR = 0x8A
    SET_MAX_SPEED = 0xE6
    SET_STARTING_SPEED = 0xE5
    SET_MAX_ACCEL = 0xEA
    SET_MAX_DECEL = 0xE9
    SET_STEP_MODE = 0x94
    SET_CURRENT_LIMIT = 0x91
    SET_DECAY_MODE = 0x92
    GET_VARIABLE = 0xA1
    GET_VARIABLE_AND_CLEAR_ERRORS_OCCURRED = 0xA2
    GET_SETTING = 0xA8
    SET_SETTING = 0x13
    REINITIALIZE = 0x10


class OperationState(IntEnum):
    RESET = 0
    DEENERGIZED = 2
    SOFT_ERROR = 4
    WAITING_FOR_ERR_LINE = 6
    STARTING_UP = 8
    NORMAL = 10


class MiscFlags(IntFlag):
    ENERGIZED = 1 << 0
    POSITION_UNCERTAIN = 1 << 1
    FORWARD_LIMIT_ACTIVE = 1 << 2
    REVERSE_LIMIT_ACTIVE = 1 << 3
    HOMING_ACTIVE = 1 << 4


class TicErrorBits(IntFlag):
    INTENTIONALLY_DEENERGIZED = 1 << 0
    MOTOR_DRIVER_ERROR = 1 << 1
    LOW_VIN = 1 << 2
    KILL_SWITCH = 1 << 3
    REQUIRED_INPUT_INVALID = 1 << 4
    SERIAL_ERROR = 1 << 5
    COMMAND_TIMEOUT = 1 << 6
    SAFE_START_VIOLATION = 1 << 7
    ERR_LINE_HIGH = 1 << 8


class PlanningMode(IntEnum):
    OFF = 0
    TARGET_POSITION = 1
    TARGET_VELOCITY = 2


class Setting(IntEnum):
    CONTROL_MODE = 0x01
    OPTIONS = 0x02  # bit1 auto-homing, bit2 auto-homing forward
    DISABLE_SAFE_START = 0x03
    COMMAND_TIMEOUT = 0x09  # u16 ms
    PIN_CONFIG_SCL = 0x3B
    PIN_CONFIG_SDA = 0x3C
    PIN_CONFIG_TX = 0x3D
    PIN_CONFIG_RX = 0x3E
    PIN_CONFIG_RC = 0x3F
    # The stored motion settings that Reset / Reinitialize load (Pololu's tic_protocol.h offsets);
    # Set Step Mode, Set Current Limit, Set Max Speed ... change only the running copy.
    CURRENT_LIMIT = 0x40
    STEP_MODE = 0x41
    DECAY_MODE = 0x42
    STARTING_SPEED = 0x43  # u32
    MAX_SPEED = 0x47  # u32
    MAX_DECEL = 0x4B  # u32
    MAX_ACCEL = 0x4F  # u32
    LIMIT_SWITCH_FORWARD_MAP = 0x5F
    LIMIT_SWITCH_REVERSE_MAP = 0x60
    HOMING_SPEED_TOWARDS = 0x61  # u32
    HOMING_SPEED_AWAY = 0x65  # u32


# Step-mode codes by microsteps per full step (code 6 is the T249's "2 (100 %)" half step).
STEP_MODE_CODES = {1: 0, 2: 1, 4: 2, 8: 3, 16: 4, 32: 5, 64: 7, 128: 8, 256: 9}
MICROSTEPS_BY_CODE = {v: k for k, v in STEP_MODE_CODES.items()}
MICROSTEPS_BY_CODE[6] = 2
T500_STEP_CODES = (0, 1, 2, 3)
# The codes each model accepts (Pololu's user's guide, section 5.6); others are ignored, so a
# driver reads 0x49 back.
STEP_CODES_BY_MODEL = {
    "T500": T500_STEP_CODES, "T834": (0, 1, 2, 3, 4, 5), "T825": (0, 1, 2, 3, 4, 5), "N825": (0, 1, 2, 3, 4, 5),
    "T249": (0, 1, 2, 3, 4, 5, 6), "36v4": (0, 1, 2, 3, 4, 5, 7, 8, 9),
}
# The T500's current limit is non-linear: code -> mA.
T500_CURRENT_MA = (0, 1, 174, 343, 495, 634, 762, 880, 990, 1092, 1189, 1281, 1368, 1452, 1532, 1611, 1687,
                   1762, 1835, 1909, 1982, 2056, 2131, 2207, 2285, 2366, 2451, 2540, 2634, 2734, 2843, 2962, 3093)
# The largest current limit each model takes, in mA (Pololu's tic.h maxima); the Tic clamps
# larger codes to these.
MAX_CURRENT_MA = {"T500": 3093, "T834": 3456, "T825": 3968, "N825": 3968, "T249": 4480, "36v4": 9095}
# The 36v4's codes are about 71.6 mA apart (9095 mA at code 127).
_CURRENT_UNIT_MA = {"T249": 40.0, "36v4": 9095 / 127}

MAX_SPEED = 500_000_000  # microsteps per 10,000 s
MIN_ACCEL = 100  # microsteps per 100 s^2


def _unit_ma(product: str) -> float:
    return _CURRENT_UNIT_MA.get(product, 32.0)


def max_current_code(product: str) -> int:
    if product == "T500":
        return len(T500_CURRENT_MA) - 1
    return min(int(MAX_CURRENT_MA[product] / _unit_ma(product) + 1e-9), 127)


def current_code(product: str, milliamps: float) -> int:
    """The largest current-limit code whose current does not exceed ``milliamps``."""
    if milliamps < 0:
        raise ValueError(f"current limit must be >= 0 mA (got {milliamps})")
    if product not in MAX_CURRENT_MA:
        raise ValueError(f"unknown Tic model {product!r}")
    if milliamps > MAX_CURRENT_MA[product]:
        raise ValueError(f"the Tic {product} takes at most {MAX_CURRENT_MA[product]} mA (asked for {milliamps:g})")
    if product == "T500":
        return max(i for i, ma in enumerate(T500_CURRENT_MA) if ma <= milliamps)
    return min(int(milliamps / _unit_ma(product) + 1e-9), max_current_code(product))


def current_ma(product: str, code: int) -> int:
    """The current a code gives on a model, in mA (as the Tic reports it back in 0x4A)."""
    if product == "T500":
        return T500_CURRENT_MA[min(code, len(T500_CURRENT_MA) - 1)]
    return int(round(min(code, max_current_code(product)) * _unit_ma(product)))


def step_mode_code(product: str, microsteps: int) -> int:
    """Step-mode code for 1/N stepping, refusing modes the model does not have."""
    if microsteps not in STEP_MODE_CODES:
        raise ValueError(f"1/{microsteps} stepping does not exist (allowed: {sorted(STEP_MODE_CODES)})")
    code = STEP_MODE_CODES[microsteps]
    allowed = STEP_CODES_BY_MODEL.get(product, ())
    if code not in allowed:
        top = max(MICROSTEPS_BY_CODE[c] for c in allowed) if allowed else 1
        raise ValueError(f"the Tic {product} supports full to 1/{top} stepping only (asked for 1/{microsteps})")
    return code
