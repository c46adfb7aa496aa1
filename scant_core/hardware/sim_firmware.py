"""A simulated Tic's firmware, written from Pololu's documented behaviour (the user's guide and
``../shared/reference/tic-usb-protocol.md``), never from this project's driver.

:class:`TicFirmware` models what a driver can observe: operation states, energize and safe start,
the command timeout, trapezoidal motion with starting speed, acceleration and deceleration, limit
switches at physical positions on an :class:`Axis`, homing, each model's step-mode range and
current table, stored (EEPROM) settings against the running ones (Reset and Reinitialize reload
the stored ones and discard what the commands changed), the position-uncertain rules, the position
counter (kept across de-energize and errors, cleared by a reset or a power cycle), uptime and the
device reset cause, and the 85-byte variables block.

Faults a real scanner has: lost steps under load (``Axis.slip``: the counter advances, the
mechanics fall short), a bouncing limit switch (``Axis.bounce``), a power cycle
(:meth:`TicFirmware.power_cycle`).

Time is a :class:`SimClock`: the firmware advances its physics to the clock's time at every
transfer and the driver's ``sleep`` advances the clock, so a 20 s homing run takes milliseconds of
real time. :meth:`TicFirmware.snapshot` and :meth:`TicFirmware.restore` carry the whole state
between processes (the simulated rig that persists between ``scant`` commands)."""

from __future__ import annotations

import math
import random
import struct
import time
from dataclasses import asdict, dataclass, field

from .tic_protocol import (
    MAX_SPEED,
    MICROSTEPS_BY_CODE,
    PRODUCTS,
    STEP_CODES_BY_MODEL,
    Command,
    MiscFlags,
    OperationState,
    max_current_code,
    PlanningMode,
    Setting,
    TicErrorBits,
)
from .tic_status import TicStatus, encode_variables

IntEnumType = (PlanningMode, TicErrorBits)

PRODUCT_IDS = {name: pid for pid, name in PRODUCTS.items()}
PHYSICS_DT = 0.002  # s; motion integration step
# Device reset causes (variables 0x32): what made the microcontroller start.
RESET_POWER_UP = 0
RESET_SOFTWARE = 8


class SimClock:
    """Virtual time shared by the simulated Tics and the code driving them.

    ``sleep`` jumps ahead. With ``realtime`` the clock also runs with the wall clock, as a real
    Tic's does: a simulated rig that persists between commands then ages as the Tics of a real
    scanner do while a program renders, waits for a camera or is not running at all. A jump is
    added to the wall clock's time, not spent against it: were the clock to stand still until the
    wall caught up, a Tic's uptime would fall behind the wall time since a record, which is how a
    reset Tic is told apart (``axis_state.judge``), and a busy host would look like a reset.
    """

    def __init__(self, t: float = 0.0, realtime: bool = False):
        self.t = t
        self.realtime = realtime
        self._anchor = (time.monotonic(), t)

    def __call__(self) -> float:
        if self.realtime:
            m0, t0 = self._anchor
            self.t = max(self.t, t0 + time.monotonic() - m0)
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += max(seconds, 0.0)
        if self.realtime:
            m0, t0 = self._anchor
            self._anchor = (m0, t0 + max(seconds, 0.0))


def default_settings() -> bytearray:
    s = bytearray(256)
    s[Setting.CONTROL_MODE] = 0  # serial / I2C / USB
    struct.pack_into("<H", s, Setting.COMMAND_TIMEOUT, 1000)
    struct.pack_into("<I", s, Setting.HOMING_SPEED_TOWARDS, 1_000_000)  # 100 microsteps/s
    struct.pack_into("<I", s, Setting.HOMING_SPEED_AWAY, 1_000_000)
    # Stored motion settings (what a Tic fresh from another program might hold): full steps.
    s[Setting.STEP_MODE] = 0
    s[Setting.CURRENT_LIMIT] = 0
    struct.pack_into("<I", s, Setting.MAX_SPEED, 2_000_000)
    struct.pack_into("<I", s, Setting.MAX_ACCEL, 40_000)
    return s


@dataclass
class Axis:
    """The mechanics behind a Tic: where its switches are, in physical microsteps."""

    forward_switch: float | None = None  # active at or beyond this physical position
    reverse_switch: float | None = None  # active at or below this physical position
    switch_broken: bool = False  # wired but never triggers
    physical: float = 0.0  # where the carriage really is, in microsteps of ``microsteps_ref``
    # The step mode ``physical`` is counted in: a step sent at another mode moves ref/mode as far
    # (full steps stored and 1/8 meant: every counted step travels 8 microsteps of the meant mode).
    microsteps_ref: int = 1
    # Lost steps: the fraction of commanded motion the mechanics miss (a stall under load); the
    # Tic's counter still counts every step it sent.
    slip: float = 0.0
    slip_direction: int = 0  # 0: both ways; +1 / -1: only moving forward / in reverse (lifting a load)
    # A bouncing switch: within this many microsteps of its trip point it reads at random.
    bounce: float = 0.0
    bounce_seed: int = 0
    # Backlash: microsteps of play between the motor and the load; reversing, the motor turns this
    # far before the load follows. ``lash`` is where in the play the motor now sits.
    backlash: float = 0.0
    lash: float = 0.0


@dataclass
class TicFirmware:
    product: str = "T500"
    clock: SimClock = field(default_factory=SimClock)
    axis: Axis = field(default_factory=Axis)
    vin_mv: int = 12000

    def __post_init__(self):
        if self.product not in PRODUCT_IDS:
            raise ValueError(f"unknown Tic product {self.product!r}")
        self.eeprom = default_settings()
        if self.axis.forward_switch is not None:
            self.eeprom[Setting.PIN_CONFIG_RX] = 8  # limit forward on RX
            self.eeprom[Setting.LIMIT_SWITCH_FORWARD_MAP] = 1 << 3
        if self.axis.reverse_switch is not None:
            self.eeprom[Setting.PIN_CONFIG_TX] = 9  # limit reverse on TX
            self.eeprom[Setting.LIMIT_SWITCH_REVERSE_MAP] = 1 << 2
        self.boot_time = self.clock()
        self._bounce_rng = random.Random(self.axis.bounce_seed)
        self.transfers = 0
        self.motion: list[list] = []
        self._power_on()

    # ------------------------------------------------------------------ state

    def _power_on(self) -> None:
        self.settings = bytearray(self.eeprom)
        self.energized = False
        self.safe_start = True
        self.errors = TicErrorBits.INTENTIONALLY_DEENERGIZED
        self.errors_occurred = 0
        self.position_uncertain = True
        self.counter = 0.0  # the position counter, microsteps; 0 at power-up
        self.velocity = 0.0  # microsteps/s
        self.planning = PlanningMode.OFF
        self.target_position = 0
        self.target_velocity = 0
        self._load_motion_settings()
        self.homing: str | None = None  # None, "towards", "pause", "away"
        self.homing_forward = False
        self.homing_pause_until = 0.0
        self.last_step_time = self.clock()
        self.last_keepalive = self.clock()
        self.now = self.clock()
        self.reset_cause = RESET_POWER_UP

    def _load_motion_settings(self) -> None:
        """The running motion parameters from the stored settings, as at power-up, Reset and
        Reinitialize: whatever Set Step Mode, Set Max Speed ... changed before is discarded."""
        s = self.settings
        self.step_mode = s[Setting.STEP_MODE]
        self.current_code = s[Setting.CURRENT_LIMIT]
        self.decay_mode = s[Setting.DECAY_MODE]
        (self.starting_speed,) = struct.unpack_from("<I", s, Setting.STARTING_SPEED)
        (self.max_speed,) = struct.unpack_from("<I", s, Setting.MAX_SPEED)
        (self.max_decel,) = struct.unpack_from("<I", s, Setting.MAX_DECEL)
        (self.max_accel,) = struct.unpack_from("<I", s, Setting.MAX_ACCEL)

    @property
    def position(self) -> int:
        return int(round(self.counter))

    def _switch(self, beyond: float) -> bool:
        """``beyond`` >= 0: at or past the trip point. In the bounce band the contact chatters."""
        if self.axis.bounce > 0 and -self.axis.bounce < beyond < 0:
            # The closer to the trip point, the likelier the contact closes for a moment.
            return self._bounce_rng.random() < 0.02 * (1.0 + beyond / self.axis.bounce)
        return beyond >= 0

    def forward_limit(self) -> bool:
        a = self.axis
        return a.forward_switch is not None and not a.switch_broken and self._switch(a.physical - a.forward_switch)

    def reverse_limit(self) -> bool:
        a = self.axis
        return a.reverse_switch is not None and not a.switch_broken and self._switch(a.reverse_switch - a.physical)

    def _advance_by(self, steps: float) -> None:
        """The Tic sent ``steps`` microsteps at its running step mode: the counter counts them all;
        the mechanics move by the step mode's size and may slip."""
        self.counter += steps
        scale = self.axis.microsteps_ref / MICROSTEPS_BY_CODE.get(self.step_mode, 1)
        a = self.axis
        slips = a.slip and (a.slip_direction == 0 or a.slip_direction * steps > 0)
        d = steps * scale * (1.0 - a.slip if slips else 1.0)
        if a.backlash:
            half = a.backlash / 2
            lash = min(max(a.lash + d, -half), half)
            d, a.lash = d - (lash - a.lash), lash  # the play is taken up before the load moves
        a.physical += d

    def power_cycle(self) -> None:
        """Power lost and back (USB and motor supply): the microcontroller starts afresh, uptime from
        0, the position counter 0 and uncertain; the mechanics stay where they are."""
        self.boot_time = self.clock()
        self._power_on()
        self.reset_cause = RESET_POWER_UP

    def _set_error(self, bit: TicErrorBits) -> None:
        self.errors |= bit
        self.errors_occurred |= int(bit)
        if bit is not TicErrorBits.INTENTIONALLY_DEENERGIZED:
            # An error abandons the current target and the Tic no longer vouches for its position
            # (the counter itself is kept); the driver must command again.
            self.planning = PlanningMode.OFF
            self.homing = None
            self.position_uncertain = True

    def operation_state(self) -> OperationState:
        if not self.energized:
            return OperationState.DEENERGIZED
        if self.errors & ~TicErrorBits.INTENTIONALLY_DEENERGIZED:
            return OperationState.SOFT_ERROR
        return OperationState.NORMAL

    def _can_move(self) -> bool:
        return self.operation_state() is OperationState.NORMAL

    def timeout_s(self) -> float:
        return struct.unpack_from("<H", self.settings, Setting.COMMAND_TIMEOUT)[0] / 1000.0

    # ------------------------------------------------------------------ physics

    def _idle(self) -> bool:
        return self.velocity == 0 and (not self.energized or self.homing is None
                                       and (self.planning is PlanningMode.OFF or not self._can_move()))

    def advance(self) -> None:
        """Run the motion model up to the clock's time (an idle motor jumps there at once)."""
        end = self.clock()
        while self.now < end:
            t = self.timeout_s()
            expired = t > 0 and not (self.errors & TicErrorBits.COMMAND_TIMEOUT)
            if self._idle():
                due = self.last_keepalive + t
                if expired and due < end:
                    self.now = max(self.now, due)
                    self._set_error(TicErrorBits.COMMAND_TIMEOUT)
                    continue
                self.now = end
                break
            dt = min(PHYSICS_DT, end - self.now)
            self.now += dt
            if expired and self.now - self.last_keepalive > t:
                self._set_error(TicErrorBits.COMMAND_TIMEOUT)
            self._step(dt)

    def _accel(self) -> float:
        return self.max_accel / 100.0

    def _decel(self) -> float:
        return (self.max_decel or self.max_accel) / 100.0

    def _step(self, dt: float) -> None:
        if not self.energized:
            self._stop()
        elif not self._can_move() or self.planning is PlanningMode.OFF and self.homing is None:
            self._velocity_towards(0.0, dt)  # soft errors decelerate to a hold
        elif self.homing is not None:
            self._homing_step(dt)
        elif self.planning is PlanningMode.TARGET_POSITION:
            self._position_step(dt)
        else:
            self._velocity_towards(self.target_velocity / 10000.0, dt)

    def _velocity_towards(self, v_target: float, dt: float) -> None:
        """Ramp the velocity towards ``v_target`` with the acceleration limits, then move."""
        v = self.velocity
        vmax = self.max_speed / 10000.0
        v_target = max(-vmax, min(vmax, v_target))
        start = self.starting_speed / 10000.0
        if v_target != v:
            slowing = abs(v_target) < abs(v) or v_target * v < 0
            dv = (self._decel() if slowing else self._accel()) * dt
            v = v_target if abs(v_target - v) <= dv else v + math.copysign(dv, v_target - v)
            # Below the starting speed the Tic jumps straight to it (and stops from it).
            if 0 < abs(v) < start:
                v = math.copysign(start, v_target) if abs(v_target) >= start else 0.0
        self._move(v, dt)

    def _move(self, v: float, dt: float) -> None:
        if v > 0 and self.forward_limit() or v < 0 and self.reverse_limit():
            self._log_motion(0.0)
            self.velocity = 0.0  # a limit switch blocks motion towards it, abruptly, where it trips
            return
        if not v and self.velocity:
            self._stop()  # came to rest at the end of a ramp: on a whole microstep
            return
        self._log_motion(v)
        self.velocity = v
        if v:
            self._advance_by(v * dt)
            self.last_step_time = self.now

    def _stop(self) -> None:
        """An abrupt stop: a stepper rests on a whole microstep, so counter and mechanics do too."""
        self._log_motion(0.0)
        self.velocity = 0.0
        rest = round(self.counter) - self.counter
        if rest:
            self._advance_by(rest)

    def _log_motion(self, v: float) -> None:
        """Intervals of motion, for checks such as 'one axis at a time'."""
        if v and not self.velocity:
            self.motion.append([self.now, None])
        elif not v and self.velocity and self.motion and self.motion[-1][1] is None:
            self.motion[-1][1] = self.now

    def _position_step(self, dt: float) -> None:
        """Trapezoidal profile: the fastest speed from which the target can still be reached."""
        d = self.target_position - self.counter
        v = self.velocity
        slow = max(math.sqrt(2 * self._decel()) + self._decel() * dt, self.starting_speed / 10000.0)
        if v * d >= 0 and abs(d) <= abs(v) * dt + 0.5 and abs(v) <= slow:
            if not (d > 0 and self.forward_limit() or d < 0 and self.reverse_limit()):
                self._advance_by(d)  # the last fraction of a step: exactly on target
            self._log_motion(0.0)
            self.velocity = 0.0
            return
        # Never slower than the starting speed: from it the Tic can stop at once.
        v_reach = max(math.sqrt(2 * self._decel() * abs(d)), self.starting_speed / 10000.0)
        self._velocity_towards(math.copysign(min(self.max_speed / 10000.0, v_reach), d), dt)

    def _homing_step(self, dt: float) -> None:
        toward_sign = 1.0 if self.homing_forward else -1.0
        on_switch = self.forward_limit() if self.homing_forward else self.reverse_limit()
        speed_towards = struct.unpack_from("<I", self.settings, Setting.HOMING_SPEED_TOWARDS)[0] / 10000.0
        speed_away = struct.unpack_from("<I", self.settings, Setting.HOMING_SPEED_AWAY)[0] / 10000.0
        if self.homing == "towards":
            if on_switch:
                self._log_motion(0.0)
                self.velocity = 0.0
                self.homing = "pause"
                self.homing_pause_until = self.now + 0.020
            else:
                self._log_motion(toward_sign * speed_towards)
                self.velocity = toward_sign * speed_towards
                self._advance_by(self.velocity * dt)
        elif self.homing == "pause":
            if self.now >= self.homing_pause_until:
                self.homing = "away"
        elif self.homing == "away":
            if on_switch:
                self._log_motion(-toward_sign * speed_away)
                self.velocity = -toward_sign * speed_away
                self._advance_by(self.velocity * dt)
            else:
                self._log_motion(0.0)
                self.velocity = 0.0
                self.homing = None
                self.counter = 0.0  # position 0 here
                self.position_uncertain = False
                self.planning = PlanningMode.OFF
                self.target_position = 0

    # ------------------------------------------------------------------ commands

    KEEPALIVE = {Command.SET_TARGET_POSITION, Command.SET_TARGET_VELOCITY, Command.HALT_AND_SET_POSITION,
                 Command.HALT_AND_HOLD, Command.ENERGIZE, Command.EXIT_SAFE_START, Command.RESET,
                 Command.RESET_COMMAND_TIMEOUT}

    def control_out(self, request: int, value: int, index: int) -> bool:
        """Handle an OUT request; False means stall (unknown request)."""
        self.advance()
        try:
            cmd = Command(request)
        except ValueError:
            return False
        if cmd in self.KEEPALIVE:
            self.last_keepalive = self.now
            self.errors &= ~TicErrorBits.COMMAND_TIMEOUT
        v32 = (value & 0xFFFF) | ((index & 0xFFFF) << 16)
        s32 = v32 - (1 << 32) if v32 & 0x80000000 else v32
        if cmd is Command.RESET_COMMAND_TIMEOUT:
            pass  # handled above: every keep-alive command resets the timer
        elif cmd is Command.SET_TARGET_POSITION:
            self.homing = None
            self.planning, self.target_position = PlanningMode.TARGET_POSITION, s32
        elif cmd is Command.SET_TARGET_VELOCITY:
            if abs(s32) > MAX_SPEED:
                return False
            self.homing = None
            self.planning, self.target_velocity = PlanningMode.TARGET_VELOCITY, s32
        elif cmd is Command.HALT_AND_SET_POSITION:
            self.homing = None
            self._stop()
            self.counter = float(s32)
            self.planning, self.target_position = PlanningMode.OFF, s32
            self.position_uncertain = False
        elif cmd is Command.HALT_AND_HOLD:
            self.homing = None
            self._stop()
            self.planning = PlanningMode.OFF
            self.position_uncertain = True
        elif cmd is Command.GO_HOME:
            if value not in (0, 1):
                return False
            self.planning = PlanningMode.OFF
            self.homing, self.homing_forward = "towards", bool(value)
            self.position_uncertain = True
        elif cmd is Command.DEENERGIZE:
            self.energized = False
            self._stop()
            self.homing = None
            self.planning = PlanningMode.OFF
            self.position_uncertain = True
            self._set_error(TicErrorBits.INTENTIONALLY_DEENERGIZED)
        elif cmd is Command.ENERGIZE:
            self.energized = True
            self.errors &= ~TicErrorBits.INTENTIONALLY_DEENERGIZED
            if self.safe_start and not self.settings[Setting.DISABLE_SAFE_START]:
                self._set_error(TicErrorBits.SAFE_START_VIOLATION)
        elif cmd is Command.EXIT_SAFE_START:
            self.safe_start = False
            self.errors &= ~TicErrorBits.SAFE_START_VIOLATION
        elif cmd is Command.ENTER_SAFE_START:
            self.safe_start = True
            if self.energized:
                self._set_error(TicErrorBits.SAFE_START_VIOLATION)
        elif cmd in (Command.RESET, Command.REINITIALIZE):
            # Reinitialize is the USB form of Reset: settings reloaded, temporary changes gone,
            # an abrupt halt, the position cleared and safe start entered again. The
            # microcontroller keeps running: uptime goes on.
            self._stop()
            self._power_on()
        elif cmd is Command.CLEAR_DRIVER_ERROR:
            self.errors &= ~TicErrorBits.MOTOR_DRIVER_ERROR
        elif cmd is Command.SET_MAX_SPEED:
            if v32 > MAX_SPEED:
                return False
            self.max_speed = v32
        elif cmd is Command.SET_STARTING_SPEED:
            self.starting_speed = v32
        elif cmd is Command.SET_MAX_ACCEL:
            self.max_accel = max(v32, 100)
        elif cmd is Command.SET_MAX_DECEL:
            self.max_decel = v32 if v32 == 0 else max(v32, 100)
        elif cmd is Command.SET_STEP_MODE:
            if value in STEP_CODES_BY_MODEL[self.product]:  # a mode the model lacks is ignored
                self.step_mode = value
        elif cmd is Command.SET_CURRENT_LIMIT:
            self.current_code = min(value, max_current_code(self.product))  # clamped to the model's top
        elif cmd is Command.SET_DECAY_MODE:
            self.decay_mode = value
        elif cmd is Command.SET_SETTING:
            if index > 255 or value > 255:
                return False
            self.eeprom[index] = value  # takes effect on Reinitialize or Reset
        else:
            return False
        return True

    def control_in(self, request: int, value: int, index: int, length: int) -> bytes | None:
        self.advance()
        if request in (Command.GET_VARIABLE, Command.GET_VARIABLE_AND_CLEAR_ERRORS_OCCURRED):
            block = encode_variables(self.status())[index:index + length]
            if request == Command.GET_VARIABLE_AND_CLEAR_ERRORS_OCCURRED:
                self.errors_occurred = 0
            return block
        if request == Command.GET_SETTING:
            return bytes(self.settings[index:index + length])
        return None

    def status(self) -> TicStatus:
        flags = MiscFlags(0)
        if self.energized:
            flags |= MiscFlags.ENERGIZED
        if self.position_uncertain:
            flags |= MiscFlags.POSITION_UNCERTAIN
        if self.forward_limit():
            flags |= MiscFlags.FORWARD_LIMIT_ACTIVE
        if self.reverse_limit():
            flags |= MiscFlags.REVERSE_LIMIT_ACTIVE
        if self.homing is not None:
            flags |= MiscFlags.HOMING_ACTIVE
        since = int((self.now - self.last_step_time) * 1000) & 0xFFFFFFFF  # ms in this model
        return TicStatus(
            operation_state=self.operation_state(), misc_flags=flags, errors=self.errors,
            errors_occurred=self.errors_occurred, planning_mode=self.planning,
            target_position=self.target_position, target_velocity=self.target_velocity,
            starting_speed=self.starting_speed, max_speed=self.max_speed, max_decel=self.max_decel,
            max_accel=self.max_accel, current_position=self.position,
            current_velocity=int(round(self.velocity * 10000)),
            acting_target_position=self.target_position if self.planning is PlanningMode.TARGET_POSITION
            else self.position,
            time_since_last_step=since, reset_cause=self.reset_cause, vin_mv=self.vin_mv,
            uptime_ms=int((self.now - self.boot_time) * 1000) & 0xFFFFFFFF,
            digital_readings=0, step_mode=self.step_mode, current_limit_code=self.current_code,
            decay_mode=self.decay_mode, input_state=0,
        )

    # ------------------------------------------------------------------ persistence

    STATE = ("eeprom", "settings", "energized", "safe_start", "errors", "errors_occurred", "position_uncertain",
             "counter", "velocity", "planning", "target_position", "target_velocity", "step_mode", "current_code",
             "decay_mode", "starting_speed", "max_speed", "max_decel", "max_accel", "homing", "homing_forward",
             "homing_pause_until", "last_step_time", "last_keepalive", "now", "reset_cause", "boot_time", "vin_mv")

    def snapshot(self) -> dict:
        """Everything the firmware and its mechanics hold, as JSON-able values."""
        out = {"product": self.product, "axis": asdict(self)["axis"]}
        for k in self.STATE:
            v = getattr(self, k)
            out[k] = v.hex() if isinstance(v, (bytes, bytearray)) else int(v) if isinstance(v, IntEnumType) else v
        return out

    @classmethod
    def restore(cls, state: dict, clock: SimClock) -> "TicFirmware":
        fw = cls(state["product"], clock, Axis(**state["axis"]))
        for k in cls.STATE:
            v = state[k]
            if k in ("eeprom", "settings"):
                v = bytearray.fromhex(v)
            elif k == "planning":
                v = PlanningMode(v)
            elif k == "errors":
                v = TicErrorBits(v)
            setattr(fw, k, v)
        return fw
