"""Pololu Tic stepper controllers, spoken to directly over USB (pyusb).

Three layers:

* :class:`TicTransport` - two operations, control-out and control-in, on
  endpoint 0. :class:`PyUsbTransport` implements them with pyusb and turns
  every USB failure into a one-line :class:`TicError` naming the device.
* :class:`Tic` - the command set, the variables block decoded into a
  :class:`TicStatus`, settings reads and writes.
* Bounded, supervised motion on :class:`Tic`: :meth:`Tic.move_to` and
  :meth:`Tic.home` keep the command timeout alive while the motor runs, stop
  at a time bound, and raise on any error bit or a limit switch in the way.

No interface is claimed and ``set_configuration()`` is never called: the
Tic's CDC serial interfaces belong to ``cdc_acm`` on Linux and claiming would
fail with EBUSY; vendor requests to the device need neither.
"""

from __future__ import annotations

import errno as _errno
import struct
import time
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Callable, Protocol

VENDOR_ID = 0x1FFB
PRODUCTS = {0x00B3: "T825", 0x00B5: "T834", 0x00BD: "T500", 0x00C3: "N825", 0x00C9: "T249", 0x00CB: "36v4"}

UDEV_RULE = 'SUBSYSTEM=="usb", ATTRS{idVendor}=="1ffb", MODE="0666"'
UDEV_HINT = (f"install the udev rule {UDEV_RULE} in /etc/udev/rules.d/99-pololu-tic.rules, then run "
             "'sudo udevadm control --reload-rules && sudo udevadm trigger' and replug the Tic")

REQ_OUT = 0x40  # vendor, host to device
REQ_IN = 0xC0  # vendor, device to host
VARIABLES_SIZE = 0x55
USB_TIMEOUT_MS = 500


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
    LIMIT_SWITCH_FORWARD_MAP = 0x5F
    LIMIT_SWITCH_REVERSE_MAP = 0x60
    HOMING_SPEED_TOWARDS = 0x61  # u32
    HOMING_SPEED_AWAY = 0x65  # u32


# Step-mode codes by microsteps per full step.
STEP_MODE_CODES = {1: 0, 2: 1, 4: 2, 8: 3, 16: 4, 32: 5, 64: 7, 128: 8, 256: 9}
MICROSTEPS_BY_CODE = {v: k for k, v in STEP_MODE_CODES.items()}
T500_STEP_CODES = (0, 1, 2, 3)
# The T500's current limit is non-linear: code -> mA.
T500_CURRENT_MA = (0, 1, 174, 343, 495, 634, 762, 880, 990, 1092, 1189, 1281, 1368, 1452, 1532, 1611, 1687,
                   1762, 1835, 1909, 1982, 2056, 2131, 2207, 2285, 2366, 2451, 2540, 2634, 2734, 2843, 2962, 3093)

MAX_SPEED = 500_000_000  # microsteps per 10,000 s
MIN_ACCEL = 100  # microsteps per 100 s^2


def current_code(product: str, milliamps: float) -> int:
    """The largest current-limit code whose current does not exceed ``milliamps``."""
    if milliamps < 0:
        raise ValueError(f"current limit must be >= 0 mA (got {milliamps})")
    if product == "T500":
        code = max(i for i, ma in enumerate(T500_CURRENT_MA) if ma <= milliamps)
        return code
    unit = 40 if product == "T249" else 32
    return min(int(milliamps // unit), 127)


def current_ma(product: str, code: int) -> int:
    if product == "T500":
        return T500_CURRENT_MA[min(code, len(T500_CURRENT_MA) - 1)]
    return code * (40 if product == "T249" else 32)


def step_mode_code(product: str, microsteps: int) -> int:
    """Step-mode code for 1/N stepping, refusing modes the model does not have."""
    if microsteps not in STEP_MODE_CODES:
        raise ValueError(f"1/{microsteps} stepping does not exist (allowed: {sorted(STEP_MODE_CODES)})")
    code = STEP_MODE_CODES[microsteps]
    if product == "T500" and code not in T500_STEP_CODES:
        raise ValueError(f"the Tic T500 supports full to 1/8 stepping only (asked for 1/{microsteps})")
    return code


# --------------------------------------------------------------------------- errors


class TicError(RuntimeError):
    """A Tic problem, worded as one line naming the device and what to do."""


class TicPermissionError(TicError):
    pass


class TicUnpluggedError(TicError):
    pass


class TicTimeoutError(TicError):
    pass


class TicStallError(TicError):
    pass


class LibUsbMissingError(TicError):
    pass


class TicNotFoundError(TicError):
    pass


class TicFaultError(TicError):
    """The Tic reports an error bit."""

    def __init__(self, message: str, bits: TicErrorBits):
        super().__init__(message)
        self.bits = bits


class TicLimitError(TicError):
    """A limit switch is active in the direction of motion."""


class TicMotionTimeoutError(TicError):
    """A move or homing run did not finish within its time bound."""


# --------------------------------------------------------------------------- transport


class TicTransport(Protocol):
    """Vendor control transfers on endpoint 0."""

    serial_number: str
    product: str

    def control_out(self, request: int, value: int = 0, index: int = 0) -> None: ...

    def control_in(self, request: int, value: int, index: int, length: int) -> bytes: ...


def _describe_usb_error(exc, who: str) -> TicError:
    import usb.core

    code = getattr(exc, "backend_error_code", None)
    err = getattr(exc, "errno", None)
    if isinstance(exc, usb.core.USBTimeoutError) or code == -7 or err == _errno.ETIMEDOUT:
        return TicTimeoutError(f"{who}: USB request timed out; check the cable and hub power, then retry")
    if code == -4 or err == _errno.ENODEV:
        return TicUnpluggedError(f"{who}: device unplugged (no such device); reconnect it and resume the scan")
    if code == -3 or err == _errno.EACCES:
        return TicPermissionError(f"{who}: permission denied; {UDEV_HINT}")
    if code == -9 or err == _errno.EPIPE:
        return TicStallError(f"{who}: the device stalled the request (unsupported command or setting); "
                             "check the Tic model and firmware")
    if code == -6 or err == _errno.EBUSY:
        return TicError(f"{who}: device busy; close other programs using it (Pololu Tic Control Center)")
    return TicError(f"{who}: USB error {exc}")


class PyUsbTransport:
    """A Tic found through pyusb. Nothing is claimed and no configuration is set."""

    def __init__(self, device, product: str, serial_number: str):
        self.device = device
        self.product = product
        self.serial_number = serial_number

    @property
    def name(self) -> str:
        return f"Tic {self.product} #{self.serial_number}"

    def control_out(self, request: int, value: int = 0, index: int = 0) -> None:
        import usb.core

        try:
            self.device.ctrl_transfer(REQ_OUT, request, value, index, None, USB_TIMEOUT_MS)
        except usb.core.USBError as exc:
            raise _describe_usb_error(exc, self.name) from None

    def control_in(self, request: int, value: int, index: int, length: int) -> bytes:
        import usb.core

        try:
            data = self.device.ctrl_transfer(REQ_IN, request, value, index, length, USB_TIMEOUT_MS)
        except usb.core.USBError as exc:
            raise _describe_usb_error(exc, self.name) from None
        return bytes(data)

    def close(self) -> None:
        import usb.util

        usb.util.dispose_resources(self.device)


def _usb_find(backend=None):
    try:
        import usb.core
    except ImportError:  # pragma: no cover - pyusb is a dependency
        raise LibUsbMissingError("pyusb is not installed: pip install pyusb") from None
    try:
        return list(usb.core.find(find_all=True, idVendor=VENDOR_ID, backend=backend) or [])
    except usb.core.NoBackendError:
        raise LibUsbMissingError(
            "libusb is not installed: install it (Debian: apt-get install libusb-1.0-0) and retry") from None


@dataclass(frozen=True)
class TicInfo:
    product: str
    serial_number: str | None
    bus: int | None
    address: int | None
    problem: str | None = None  # why the serial number could not be read


def list_tics(backend=None) -> list[TicInfo]:
    """Every Tic on the USB bus, with a note where its serial number cannot be read."""
    out = []
    for dev in _usb_find(backend):
        product = PRODUCTS.get(dev.idProduct)
        if product is None:
            continue
        try:
            serial, problem = dev.serial_number, None
        except ValueError:  # "The device has no langid": no permission to open it
            serial, problem = None, f"permission denied; {UDEV_HINT}"
        except Exception as exc:  # noqa: BLE001 - usb errors differ per backend
            serial, problem = None, str(_describe_usb_error(exc, f"Tic {product}"))
        out.append(TicInfo(product, serial, dev.bus, dev.address, problem))
    return out


def open_tic(serial_number: str | None = None, backend=None) -> PyUsbTransport:
    """The Tic with this serial number (or the only Tic when None)."""
    found = []
    for dev in _usb_find(backend):
        product = PRODUCTS.get(dev.idProduct)
        if product is None:
            continue
        try:
            serial = dev.serial_number
        except ValueError:
            raise TicPermissionError(f"Tic {product} on bus {dev.bus} address {dev.address}: permission denied; "
                                     f"{UDEV_HINT}") from None
        except Exception as exc:  # noqa: BLE001
            raise _describe_usb_error(exc, f"Tic {product} on bus {dev.bus}") from None
        if serial_number is None or serial == serial_number:
            found.append(PyUsbTransport(dev, product, serial))
    if serial_number is not None and not found:
        raise TicNotFoundError(f"Tic #{serial_number}: not connected (see 'scant devices'); check USB and power")
    if not found:
        raise TicNotFoundError("no Tic connected; check USB and power ('scant devices' lists what is seen)")
    if serial_number is None and len(found) > 1:
        serials = ", ".join(t.serial_number for t in found)
        raise TicNotFoundError(f"{len(found)} Tics connected ({serials}): give the serial number of each axis "
                               "in hardware.<axis>.serial_number")
    return found[0]


# --------------------------------------------------------------------------- status


_VARIABLES = struct.Struct("<BBHI x B i i I I I I i i i I B H I")  # 0x00 .. 0x38


@dataclass(frozen=True)
class TicStatus:
    operation_state: OperationState
    misc_flags: MiscFlags
    errors: TicErrorBits
    errors_occurred: int
    planning_mode: PlanningMode
    target_position: int
    target_velocity: int
    starting_speed: int
    max_speed: int
    max_decel: int
    max_accel: int
    current_position: int
    current_velocity: int
    acting_target_position: int
    time_since_last_step: int
    reset_cause: int
    vin_mv: int
    uptime_ms: int
    digital_readings: int
    step_mode: int
    current_limit_code: int
    decay_mode: int
    input_state: int

    @classmethod
    def decode(cls, block: bytes) -> "TicStatus":
        if len(block) < VARIABLES_SIZE:
            raise TicError(f"variables block is {len(block)} bytes, expected {VARIABLES_SIZE}")
        (state, flags, errors, occurred, planning, target_pos, target_vel, start_speed, max_speed, max_decel,
         max_accel, pos, vel, acting, since_step, reset_cause, vin, uptime) = _VARIABLES.unpack_from(block, 0)
        try:
            op = OperationState(state)
        except ValueError:
            op = OperationState.RESET
        return cls(
            op, MiscFlags(flags), TicErrorBits(errors & 0x1FF), occurred, PlanningMode(planning % 3), target_pos,
            target_vel, start_speed, max_speed, max_decel, max_accel, pos, vel, acting, since_step, reset_cause,
            vin, uptime, block[0x47], block[0x49], block[0x4A], block[0x4B], block[0x4C],
        )

    @property
    def energized(self) -> bool:
        return bool(self.misc_flags & MiscFlags.ENERGIZED)

    @property
    def position_uncertain(self) -> bool:
        return bool(self.misc_flags & MiscFlags.POSITION_UNCERTAIN)

    @property
    def forward_limit_active(self) -> bool:
        return bool(self.misc_flags & MiscFlags.FORWARD_LIMIT_ACTIVE)

    @property
    def reverse_limit_active(self) -> bool:
        return bool(self.misc_flags & MiscFlags.REVERSE_LIMIT_ACTIVE)

    @property
    def homing_active(self) -> bool:
        return bool(self.misc_flags & MiscFlags.HOMING_ACTIVE)

    @property
    def microsteps(self) -> int:
        return MICROSTEPS_BY_CODE.get(self.step_mode, 1)


def encode_variables(status: TicStatus) -> bytes:
    """The 85-byte block for a status (used by the simulator; inverse of decode)."""
    block = bytearray(VARIABLES_SIZE)
    _VARIABLES.pack_into(
        block, 0, int(status.operation_state), int(status.misc_flags), int(status.errors), status.errors_occurred,
        int(status.planning_mode), status.target_position, status.target_velocity, status.starting_speed,
        status.max_speed, status.max_decel, status.max_accel, status.current_position, status.current_velocity,
        status.acting_target_position, status.time_since_last_step, status.reset_cause, status.vin_mv,
        status.uptime_ms,
    )
    block[0x47] = status.digital_readings
    block[0x49], block[0x4A], block[0x4B], block[0x4C] = (status.step_mode, status.current_limit_code,
                                                          status.decay_mode, status.input_state)
    return bytes(block)


# --------------------------------------------------------------------------- driver

# Errors that stop motion; "intentionally de-energized" is a state, not a fault.
FAULT_BITS = ~TicErrorBits.INTENTIONALLY_DEENERGIZED & TicErrorBits(0x1FF)


def _u32(value: int) -> tuple[int, int]:
    v = value & 0xFFFFFFFF
    return v & 0xFFFF, (v >> 16) & 0xFFFF


class Tic:
    """One Tic controller: commands, status, settings and supervised motion.

    ``clock`` and ``sleep`` are injectable so that the simulator's virtual
    time drives the same code as real hardware.
    """

    def __init__(self, transport: TicTransport, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, poll_s: float = 0.02):
        self.transport = transport
        self.clock = clock
        self.sleep = sleep
        self.poll_s = poll_s

    @property
    def name(self) -> str:
        return f"Tic {self.transport.product} #{self.transport.serial_number}"

    @property
    def product(self) -> str:
        return self.transport.product

    # ---------------------------------------------------------------- raw commands

    def _quick(self, cmd: Command) -> None:
        self.transport.control_out(cmd, 0, 0)

    def _7bit(self, cmd: Command, value: int) -> None:
        if not 0 <= value <= 127:
            raise ValueError(f"{cmd.name}: value {value} outside 0..127")
        self.transport.control_out(cmd, value, 0)

    def _32bit(self, cmd: Command, value: int) -> None:
        lo, hi = _u32(value)
        self.transport.control_out(cmd, lo, hi)

    def set_target_position(self, position: int) -> None:
        self._32bit(Command.SET_TARGET_POSITION, int(position))

    def set_target_velocity(self, velocity: int) -> None:
        if abs(velocity) > MAX_SPEED:
            raise ValueError(f"target velocity {velocity} outside +-{MAX_SPEED} microsteps per 10,000 s")
        self._32bit(Command.SET_TARGET_VELOCITY, int(velocity))

    def halt_and_set_position(self, position: int) -> None:
        self._32bit(Command.HALT_AND_SET_POSITION, int(position))

    def halt_and_hold(self) -> None:
        self._quick(Command.HALT_AND_HOLD)

    def go_home(self, forward: bool) -> None:
        self._7bit(Command.GO_HOME, 1 if forward else 0)

    def reset_command_timeout(self) -> None:
        self._quick(Command.RESET_COMMAND_TIMEOUT)

    def deenergize(self) -> None:
        self._quick(Command.DEENERGIZE)

    def energize(self) -> None:
        self._quick(Command.ENERGIZE)

    def exit_safe_start(self) -> None:
        self._quick(Command.EXIT_SAFE_START)

    def enter_safe_start(self) -> None:
        self._quick(Command.ENTER_SAFE_START)

    def reset(self) -> None:
        self._quick(Command.RESET)

    def reinitialize(self) -> None:
        self._quick(Command.REINITIALIZE)

    def clear_driver_error(self) -> None:
        self._quick(Command.CLEAR_DRIVER_ERROR)

    def set_max_speed(self, speed: int) -> None:
        if not 0 <= speed <= MAX_SPEED:
            raise ValueError(f"max speed {speed} outside 0..{MAX_SPEED} microsteps per 10,000 s")
        self._32bit(Command.SET_MAX_SPEED, speed)

    def set_starting_speed(self, speed: int) -> None:
        if not 0 <= speed <= MAX_SPEED:
            raise ValueError(f"starting speed {speed} outside 0..{MAX_SPEED}")
        self._32bit(Command.SET_STARTING_SPEED, speed)

    def set_max_accel(self, accel: int) -> None:
        if accel < MIN_ACCEL:
            raise ValueError(f"max acceleration {accel} below the Tic's minimum of {MIN_ACCEL} microsteps/100 s^2")
        self._32bit(Command.SET_MAX_ACCEL, accel)

    def set_max_decel(self, decel: int) -> None:
        # 0 means "same as acceleration" on the Tic.
        if decel != 0 and decel < MIN_ACCEL:
            raise ValueError(f"max deceleration {decel} below {MIN_ACCEL} (or 0 for 'same as accel')")
        self._32bit(Command.SET_MAX_DECEL, decel)

    def set_step_mode(self, microsteps: int) -> int:
        """Set 1/N stepping; returns the code sent. T500: full to 1/8 only."""
        code = step_mode_code(self.product, microsteps)
        self._7bit(Command.SET_STEP_MODE, code)
        return code

    def set_current_limit(self, milliamps: float) -> int:
        """Set the coil current limit; returns the current (mA) the code gives."""
        code = current_code(self.product, milliamps)
        self._7bit(Command.SET_CURRENT_LIMIT, code)
        return current_ma(self.product, code)

    def set_decay_mode(self, mode: int) -> None:
        self._7bit(Command.SET_DECAY_MODE, mode)

    def status(self, clear_errors_occurred: bool = False) -> TicStatus:
        cmd = Command.GET_VARIABLE_AND_CLEAR_ERRORS_OCCURRED if clear_errors_occurred else Command.GET_VARIABLE
        return TicStatus.decode(self.transport.control_in(cmd, 0, 0, VARIABLES_SIZE))

    def get_setting(self, offset: int, length: int = 1) -> bytes:
        if not 1 <= length <= 128:
            raise ValueError("a settings read is 1..128 bytes")
        return self.transport.control_in(Command.GET_SETTING, 0, offset, length)

    def set_setting(self, offset: int, data: bytes) -> None:
        """Write settings bytes (one request per byte, as the protocol says); Reinitialize to apply."""
        for i, b in enumerate(data):
            self.transport.control_out(Command.SET_SETTING, b, offset + i)

    def command_timeout_ms(self) -> int:
        return struct.unpack("<H", self.get_setting(Setting.COMMAND_TIMEOUT, 2))[0]

    # ---------------------------------------------------------------- supervised motion

    def start(self) -> TicStatus:
        """Energize and leave safe start; the motor can move afterwards."""
        self.energize()
        self.exit_safe_start()
        st = self.status()
        self._check(st, "start")
        return st

    def _check(self, st: TicStatus, doing: str, direction: int = 0) -> None:
        faults = st.errors & FAULT_BITS
        if faults:
            names = ", ".join(b.name.lower().replace("_", " ") for b in TicErrorBits if b in faults)
            raise TicFaultError(f"{self.name}: {doing} stopped by {names}", faults)
        if not st.energized:
            raise TicFaultError(f"{self.name}: {doing}: motor is de-energized", TicErrorBits.INTENTIONALLY_DEENERGIZED)
        if direction > 0 and st.forward_limit_active:
            raise TicLimitError(f"{self.name}: {doing}: forward limit switch active at position "
                                f"{st.current_position}; move the axis off the switch")
        if direction < 0 and st.reverse_limit_active:
            raise TicLimitError(f"{self.name}: {doing}: reverse limit switch active at position "
                                f"{st.current_position}; move the axis off the switch")

    def _stop_safely(self) -> None:
        try:
            self.halt_and_hold()
        except TicError:
            pass

    def move_to(self, position: int, timeout_s: float, keep_alive: Callable[[], None] | None = None) -> TicStatus:
        """Go to ``position`` (microsteps) and wait until there, within ``timeout_s``.

        ``keep_alive`` runs at every poll (the scanner uses it to keep the
        other, idle Tics' command timeouts from expiring).
        """
        position = int(position)
        self.reset_command_timeout()  # also clears a timeout error from an idle spell
        st = self.status()
        direction = (position > st.current_position) - (position < st.current_position)
        self._check(st, f"move to {position}", direction)
        self.set_target_position(position)
        deadline = self.clock() + timeout_s
        while True:
            st = self.status()
            try:
                self._check(st, f"move to {position}", direction)
            except TicError:
                self._stop_safely()
                raise
            if st.current_position == position and st.current_velocity == 0:
                return st
            if self.clock() > deadline:
                self._stop_safely()
                raise TicMotionTimeoutError(
                    f"{self.name}: move to {position} not finished after {timeout_s:g} s (at {st.current_position}); "
                    "check speed settings and that nothing blocks the axis")
            self.sleep(self.poll_s)
            self.reset_command_timeout()  # a move is kept alive by its driver
            if keep_alive:
                keep_alive()

    def home(self, forward: bool, timeout_s: float, keep_alive: Callable[[], None] | None = None) -> TicStatus:
        """Run the Tic's homing procedure; bounded in time (without a switch it never ends)."""
        self.reset_command_timeout()
        self.go_home(forward)
        deadline = self.clock() + timeout_s
        started = False
        while True:
            self.reset_command_timeout()
            st = self.status()
            try:
                self._check(st, "homing")
            except TicError:
                self._stop_safely()
                raise
            started = started or st.homing_active
            if started and not st.homing_active and not st.position_uncertain:
                return st
            if self.clock() > deadline:
                self._stop_safely()
                side = "forward" if forward else "reverse"
                raise TicMotionTimeoutError(
                    f"{self.name}: homing {side} found no limit switch within {timeout_s:g} s; check the switch "
                    "wiring and the Tic's limit-switch pin settings")
            self.sleep(self.poll_s)
            if keep_alive:
                keep_alive()
