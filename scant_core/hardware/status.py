"""``scant status``: what each axis and the camera report, beside what the configuration asks for.

Reads only: nothing is configured, energized or moved, so the settings shown are the ones the Tic
is running with (after a reset or power cycle, its stored ones: exactly what a mismatch exposes).
"""

from __future__ import annotations

from .tic_protocol import MICROSTEPS_BY_CODE, current_ma


def _units(ax, code_per_units: float, scale: float) -> float:
    """A Tic speed or acceleration code in physical units per second (per second squared)."""
    return round(code_per_units / (ax.cal.microsteps_per_unit * scale), 6)


def axis_status(ax, st, trust) -> dict:
    cal = ax.cal
    homed = trust.trusted and trust.homed
    return {
        "position": round(cal.from_microsteps(st.current_position), 6),
        "unit": cal.unit,
        "homed": homed,
        "why": "" if homed else trust.reason,
        "energized": st.energized,
        "position_uncertain": st.position_uncertain,
        "tic": ax.tic.name,
        "uptime_s": round(st.uptime_ms / 1000.0, 3),
        "step_mode_read": MICROSTEPS_BY_CODE.get(st.step_mode, 1),
        "step_mode_config": cal.microsteps,
        "current_ma_read": current_ma(ax.tic.product, st.current_limit_code),
        "current_ma_config": cal.current_ma,
        "max_speed_read": _units(ax, st.max_speed, 10000),
        "max_speed_config": cal.max_speed,
        "accel_read": _units(ax, st.max_accel, 100),
        "accel_config": cal.acceleration,
    }


def camera_status(camera) -> dict:
    """What the camera says about itself and its settings (opened and closed here)."""
    camera.open()
    try:
        info = camera.info()
        out = {"backend": info.backend, "make": info.make, "model": info.model, "serial": info.serial}
        out.update(camera.settings())
        return out
    finally:
        camera.close()


def scanner_status(scanner, camera=None) -> dict:
    before, trust = scanner.assess()
    report = {"axes": {n: axis_status(ax, before[n], trust[n]) for n, ax in scanner.axes.items()}}
    if camera is not None:
        report["camera"] = camera_status(camera)
    return report
