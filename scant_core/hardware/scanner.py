"""The scanner: three Tic axes in physical units (degrees, millimetres).

* Units go through the axis calibration in ``scan.yaml`` (steps per turn,
  microstepping, gearing, lead), never through constants in code.
* Targets outside the soft limits are refused before anything moves.
* Axes move one at a time (the reference hardware shares one supply, and
  peak current matters).
* X and Z home on their limit switches; Y has none, so its zero is where it
  stands when the scanner is first used (or where the user says, :meth:`Scanner.set_y`).
* Every exit path (normal close, abort, a fault, an exception) de-energizes
  all motors.
* Axis state survives program runs (``axis_state``): after every move the Tics' counters and
  uptimes are recorded, and a new process trusts an axis (homed X and Z, Y at its angle) only when
  its Tic was neither reset nor power-cycled since; otherwise the axis says how to re-reference it.
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass
from typing import Callable

from ..config import AxisCalibration, HardwareConfig, HomeDirection
from .axis_state import AxisRecord, AxisStateStore, judge
from .tic import Setting, Tic, TicError, current_code, open_tic

AXES = ("x", "y", "z")


class ScannerError(RuntimeError):
    """A scanner problem worded as one line naming the axis and what to do."""


class ScannerLimitError(ScannerError):
    pass


class NotHomedError(ScannerError):
    pass


@dataclass(frozen=True)
class Position:
    x: float
    y: float
    z: float


class Axis:
    """One axis: a Tic plus its calibration."""

    def __init__(self, name: str, tic: Tic, cal: AxisCalibration):
        self.name = name
        self.tic = tic
        self.cal = cal
        self.homed = False
        self.lost = ""  # why a once-referenced axis no longer is (a reset Tic, another program)

    @property
    def label(self) -> str:
        return f"axis {self.name.upper()} ({self.tic.name})"

    def speed_code(self, units_per_s: float) -> int:
        return int(round(units_per_s * self.cal.microsteps_per_unit * 10000))

    def accel_code(self, units_per_s2: float) -> int:
        return max(int(round(units_per_s2 * self.cal.microsteps_per_unit * 100)), 100)

    def homing_speed(self) -> float:
        """Units per second used for homing: a quarter of the top speed."""
        return self.cal.max_speed / 4.0

    def configure(self) -> bool:
        """Stored settings first, then the running ones, then read them all back.

        Reinitialize, which makes stored settings take effect, reloads every setting from EEPROM
        and discards what Set Step Mode, Set Current Limit and the speed commands changed; so the
        homing speeds are written and applied before those, never after (the other order moved
        the first scan with whatever step mode the EEPROM held: 8x the travel at 1/8 configured
        and full steps stored).
        """
        t = self.tic
        reinitialized = False
        if self.cal.has_limit_switch:
            want = struct.pack("<I", self.speed_code(self.homing_speed()))
            # Write settings only when they differ: they live in EEPROM.
            if (t.get_setting(Setting.HOMING_SPEED_TOWARDS, 4) != want
                    or t.get_setting(Setting.HOMING_SPEED_AWAY, 4) != want):
                t.set_setting(Setting.HOMING_SPEED_TOWARDS, want)
                t.set_setting(Setting.HOMING_SPEED_AWAY, want)
                t.reinitialize()
                reinitialized = True
        step_code = t.set_step_mode(self.cal.microsteps)
        t.set_current_limit(self.cal.current_ma)
        t.set_max_speed(self.speed_code(self.cal.max_speed))
        t.set_starting_speed(0)
        t.set_max_accel(self.accel_code(self.cal.acceleration))
        t.set_max_decel(0)
        expected = {"step mode code": step_code, "current limit code": current_code(t.product, self.cal.current_ma),
                    "max speed": self.speed_code(self.cal.max_speed), "starting speed": 0,
                    "max acceleration": self.accel_code(self.cal.acceleration), "max deceleration": 0}
        st = t.status()
        read = {"step mode code": st.step_mode, "current limit code": st.current_limit_code,
                "max speed": st.max_speed, "starting speed": st.starting_speed,
                "max acceleration": st.max_accel, "max deceleration": st.max_decel}
        wrong = [f"{k} {read[k]} (set {v})" for k, v in expected.items() if read[k] != v]
        if wrong:
            raise ScannerError(f"{self.label}: the Tic reads back {', '.join(wrong)}; check that hardware."
                               f"{self.name} suits this Tic model ({t.product}) and run 'scant devices'")
        return reinitialized

    def travel(self) -> float:
        if self.cal.soft_min is None or self.cal.soft_max is None:
            return 360.0
        return self.cal.soft_max - self.cal.soft_min

    def move_time_bound(self, distance: float) -> float:
        """A generous bound: twice the trapezoid's time plus a fixed margin."""
        v, a = self.cal.max_speed, self.cal.acceleration
        ramp = v / a
        t = 2 * math.sqrt(abs(distance) / a) if abs(distance) < v * ramp else abs(distance) / v + ramp
        return 2 * t + 5.0

    def position(self) -> float:
        return self.cal.from_microsteps(self.tic.status().current_position)


class Scanner:
    """The gimbal (X pitch, Y yaw) and the focus slider (Z)."""

    def __init__(self, hardware: HardwareConfig, tics: dict[str, Tic], clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, state: AxisStateStore | None = None):
        self.hardware = hardware
        self.clock, self.sleep = clock, sleep
        self.axes = {name: Axis(name, tics[name], getattr(hardware, name)) for name in AXES}
        self.state = state or AxisStateStore.in_memory()
        self.started = False
        self.y_zeroed_here = False  # Y had no record, so start() called where it stands 0

    @classmethod
    def open(cls, hardware: HardwareConfig, backend=None, clock=time.monotonic, sleep=time.sleep,
             state: AxisStateStore | None = None) -> "Scanner":
        """Find the three Tics by the serial numbers in the calibration; their recorded state comes
        from ``state`` (default: the user's state directory, one file per scanner)."""
        serials = {a: getattr(hardware, a).serial_number for a in AXES}
        missing = [a for a, s in serials.items() if not s]
        if missing:
            raise ScannerError(f"hardware.{missing[0]}.serial_number is not set; 'scant devices' lists the "
                               "serial numbers of the connected Tics")
        tics = {a: Tic(open_tic(s, backend=backend), clock=clock, sleep=sleep) for a, s in serials.items()}
        return cls(hardware, tics, clock, sleep, state or AxisStateStore.for_serials(serials))

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Configure every axis from the calibration, energize it, and take over what the last run
        recorded where the Tic can still vouch for it."""
        records = self.state.load()
        try:
            # Counters and uptimes before anything else: configuring may reinitialize, which
            # clears the counter (but moves nothing: the motor is de-energized).
            before, trust = self.assess()
            for ax in self.axes.values():
                ax.configure()
                ax.tic.start()
            for n, ax in self.axes.items():
                if trust[n].trusted:
                    ax.tic.halt_and_set_position(before[n].current_position)
                ax.homed = trust[n].trusted and trust[n].homed
                ax.lost = "" if ax.homed else (trust[n].reason if n in records else "")
        except TicError:
            self.deenergize()
            raise
        y = self.axes["y"]
        self.y_zeroed_here = False
        if not y.homed and "y" not in records:
            # Y has no switch: first used, its zero is where it stands now.
            y.tic.halt_and_set_position(y.cal.to_microsteps(y.cal.home_position))
            y.homed = self.y_zeroed_here = True
        self.started = True
        self.record()

    def assess(self) -> tuple[dict, dict]:
        """Each Tic's status now and whether its axis's record still holds (reads only: nothing is
        configured, energized or moved)."""
        records = self.state.load()
        before = {n: ax.tic.status() for n, ax in self.axes.items()}
        trust = {n: judge(records.get(n), ax.tic.transport.serial_number, before[n].current_position,
                          before[n].uptime_ms) for n, ax in self.axes.items()}
        return before, trust

    def record(self, axes: tuple[str, ...] = AXES, moving: str | None = None, target: int | None = None) -> None:
        """Write the axes' counters, homed flags and their Tics' uptimes to the state store.

        A move or a homing records only its own axis: the others' records still hold (nothing of
        theirs changed, and each is judged against the wall time it was written at)."""
        recs = self.state.load()
        for n in axes:
            ax = self.axes[n]
            try:
                st = ax.tic.status()
            except TicError:
                continue  # an unplugged Tic keeps its last record: the next run judges it against that
            recs[n] = AxisRecord(ax.tic.transport.serial_number, ax.tic.product, st.current_position,
                                 ax.homed, st.uptime_ms,
                                 time.time(), target if n == moving else None)
        self.state.save(recs)

    def set_y(self, angle: float = 0.0) -> None:
        """Declare where Y stands now (it has no switch to home on): 0 by default."""
        y = self.axes["y"]
        if not y.cal.allows(angle):
            raise ScannerLimitError(f"{y.label}: {angle:g} deg is outside the soft limits {y.cal.range_text()}")
        self._guard(y.tic.halt_and_set_position, y.cal.to_microsteps(angle))
        y.homed, y.lost = True, ""
        self.record()

    def deenergize(self) -> None:
        if self.started:
            self.record()  # the counters survive de-energizing; the next run takes them over
        for ax in self.axes.values():
            try:
                ax.tic.deenergize()
            except TicError:
                pass  # an unplugged Tic is de-energized already
        self.started = False

    def close(self) -> None:
        self.deenergize()

    def __enter__(self) -> "Scanner":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.deenergize()

    # ------------------------------------------------------------------ motion

    def _guard(self, fn, *args):
        try:
            return fn(*args)
        except TicError:
            self.deenergize()  # a fault on one axis stops them all
            raise

    def _keep_others_alive(self, moving: str) -> Callable[[], None]:
        """While one axis moves, the idle ones still need their command timeouts reset."""
        others = [ax.tic for n, ax in self.axes.items() if n != moving]
        last = [self.clock()]

        def ping():
            if self.clock() - last[0] >= 0.25:
                for t in others:
                    t.reset_command_timeout()
                last[0] = self.clock()

        return ping

    def keep_alive(self) -> None:
        """Reset every Tic's command timeout (call while waiting between moves)."""
        for ax in self.axes.values():
            ax.tic.reset_command_timeout()

    def wait(self, seconds: float) -> None:
        """Wait (for vibrations to settle) while keeping every Tic alive."""
        end = self.clock() + seconds
        while self.clock() < end:
            self._guard(self.keep_alive)
            self.sleep(min(0.25, max(end - self.clock(), 0.0)))

    def home(self, axes: tuple[str, ...] = ("z", "x")) -> None:
        """Home the axes with switches, one at a time (Z first: the camera backs away)."""
        for name in axes:
            ax = self.axes[name]
            if not ax.cal.has_limit_switch:
                raise ScannerError(f"{ax.label}: has no limit switch to home on")
            bound = ax.travel() / ax.homing_speed() * 1.5 + 10.0
            forward = ax.cal.home_direction is HomeDirection.forward
            ax.homed = False
            self.record((name,))  # a homing cut off leaves the axis unhomed
            self._guard(ax.tic.home, forward, bound, self._keep_others_alive(name))
            ax.homed, ax.lost = True, ""
            self.record((name,))

    def check_target(self, name: str, value: float) -> int:
        ax = self.axes[name]
        if not ax.cal.allows(value):
            raise ScannerLimitError(f"{ax.label}: target {value:g} {ax.cal.unit} is outside the soft limits "
                                    f"{ax.cal.range_text()}; nothing moved")
        if not ax.homed:
            if name == "y":
                raise NotHomedError(f"{ax.label}: its angle is lost ({ax.lost or 'not referenced'}); turn the "
                                    "specimen to its zero and run 'scant home --y-zero-here' (or 'scant home --y-is "
                                    "DEG' for where it stands)")
            why = f" ({ax.lost})" if ax.lost else ""
            raise NotHomedError(f"{ax.label}: not homed{why}; run 'scant home' first")
        return ax.cal.to_microsteps(value)

    def move_axis(self, name: str, value: float) -> float:
        ax = self.axes[name]
        steps = self.check_target(name, value)
        distance = abs(value - ax.position())
        self.record((name,), moving=name, target=steps)  # a move cut off leaves the counter between here and there
        st = self._guard(ax.tic.move_to, steps, ax.move_time_bound(distance), self._keep_others_alive(name))
        self.record((name,))
        return ax.cal.from_microsteps(st.current_position)

    def move(self, x: float | None = None, y: float | None = None, z: float | None = None) -> Position:
        """Move the given axes, one after another; every target is checked before the first moves."""
        targets = [(n, v) for n, v in (("x", x), ("y", y), ("z", z)) if v is not None]
        for n, v in targets:
            self.check_target(n, v)
        for n, v in targets:
            self.move_axis(n, v)
        return self.position()

    def position(self) -> Position:
        return Position(*(self.axes[n].position() for n in AXES))
