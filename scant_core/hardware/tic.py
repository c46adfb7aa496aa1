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

One task per module: ``tic_protocol`` (ids, command, setting and variable
codes, step-mode and current-limit encodings), ``tic_errors`` (``TicError``
and its kinds), ``tic_status`` (the variables block: ``TicStatus``,
``encode_variables``), ``tic_usb`` (``TicTransport``, ``PyUsbTransport``,
``list_tics``, ``open_tic``; nothing is claimed, no configuration set) and this
one (``Tic``, re-exporting the others' names).
"""

from __future__ import annotations

import struct
import time
from typing import Callable

from .tic_errors import (
    LibUsbMissingError,
    TicError,
    TicFaultError,
    TicLimitError,
    TicMotionTimeoutError,
    TicNotFoundError,
    TicPermissionError,
    TicStallError,
    TicTimeoutError,
    TicUnpluggedError,
)
from .tic_protocol import (
    MAX_SPEED,
    MICROSTEPS_BY_CODE,
    MIN_ACCEL,
    PRODUCTS,
    REQ_IN,
    REQ_OUT,
    STEP_MODE_CODES,
    T500_CURRENT_MA,
    T500_STEP_CODES,
    STEP_CODES_BY_MODEL,
    MAX_CURRENT_MA,
    max_current_code,
    VARIABLES_SIZE,
    VENDOR_ID,
    Command,
    MiscFlags,
    OperationState,
    PlanningMode,
    Setting,
    TicErrorBits,
    current_code,
    current_ma,
    step_mode_code,
)
from .tic_status import TicStatus, encode_variables
from .tic_usb import UDEV_HINT, UDEV_RULE, USB_TIMEOUT_MS, PyUsbTransport, TicInfo, TicTransport, list_tics, open_tic

# The names the single-module scant_core.hardware.tic had without a leading underscore.
__all__ = [
    # tic_protocol
    "VENDOR_ID", "PRODUCTS", "REQ_OUT", "REQ_IN", "VARIABLES_SIZE", "Command", "OperationState", "MiscFlags",
    "TicErrorBits", "PlanningMode", "Setting", "STEP_MODE_CODES", "MICROSTEPS_BY_CODE", "T500_STEP_CODES",
    "T500_CURRENT_MA", "STEP_CODES_BY_MODEL", "MAX_CURRENT_MA", "max_current_code", "MAX_SPEED", "MIN_ACCEL", "current_code", "current_ma", "step_mode_code",
    # tic_errors
    "TicError", "TicPermissionError", "TicUnpluggedError", "TicTimeoutError", "TicStallError",
    "LibUsbMissingError", "TicNotFoundError", "TicFaultError", "TicLimitError", "TicMotionTimeoutError",
    # tic_usb
    "UDEV_RULE", "UDEV_HINT", "USB_TIMEOUT_MS", "TicTransport", "PyUsbTransport", "TicInfo", "list_tics",
    "open_tic",
    # tic_status
    "TicStatus", "encode_variables",
    # here
    "FAULT_BITS", "Tic",
]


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
