"""``scant selftest``: a guided check of a scanner before its first scan.

One pass/fail line per check, a JSON report file, and a non-zero exit when any check fails:

* each Tic: model, firmware, serial, and the settings read back after configuring, beside the
  configuration's (``Scanner.start`` refuses a mismatch);
* each limit switch seen, and the homing time;
* homing repeatability and lost steps: the switch is approached slowly three times from a short
  distance and once after a long, fast excursion; the Tic's counter where the switch trips should
  agree within a few microsteps (a spread means a bouncing or loose switch, a shift after the long
  run means lost steps);
* Z backlash, measured with the camera: the focus score is swept through the in-focus plane from
  both sides, and the two peaks differ by the backlash;
* the camera's settings round trip (what it reports against what the configuration asks);
* disk space for the configured scan.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..config import HomeDirection, ScanConfig
from .scanner import Scanner, ScannerError
from .status import axis_status
from .tic import TicError


@dataclass
class Check:
    name: str
    passed: bool
    detail: str
    values: dict = field(default_factory=dict)
    skipped: bool = False


@dataclass
class SelftestOptions:
    repeats: int = 3
    repeat_tolerance_steps: int = 4  # spread of the switch's trip point over the short approaches
    lost_steps_tolerance: int = 8  # shift of the trip point after a long, fast excursion
    backlash_span_mm: float | None = None  # the fine focus sweep: +- this (default twice the scan's Z step)
    backlash_points: int = 13


@dataclass
class SelftestReport:
    checks: list[Check]
    path: Path | None = None

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def to_dict(self) -> dict:
        return {"passed": self.passed, "checks": [asdict(c) for c in self.checks]}


def _approach_switch(scanner: Scanner, name: str) -> int:
    """Drive slowly towards the home switch until it trips; the Tic's counter there."""
    ax = scanner.axes[name]
    t = ax.tic
    toward = -1 if ax.cal.home_direction is HomeDirection.reverse else 1
    st = t.status()
    beyond = st.current_position + toward * int(ax.travel() * ax.cal.microsteps_per_unit * 1.5)
    t.set_max_speed(ax.speed_code(ax.homing_speed() / 4))  # slow: the counter stops where it trips
    try:
        t.reset_command_timeout()
        t.set_target_position(beyond)
        deadline = scanner.clock() + ax.travel() / (ax.homing_speed() / 4) * 1.5 + 5
        while scanner.clock() < deadline:
            st = t.status()
            if st.reverse_limit_active if toward < 0 else st.forward_limit_active:  # the Tic stops there
                return st.current_position
            scanner.sleep(0.01)
            scanner.keep_alive()
        raise ScannerError(f"{ax.label}: the home switch did not trip within the axis's travel; check its wiring")
    finally:
        t.halt_and_hold()
        t.set_max_speed(ax.speed_code(ax.cal.max_speed))


def _homing_checks(scanner: Scanner, name: str, opts: SelftestOptions) -> list[Check]:
    ax = scanner.axes[name]
    per_unit = ax.cal.microsteps_per_unit
    away = 1 if ax.cal.home_direction is HomeDirection.reverse else -1
    t0 = scanner.clock()
    scanner.home((name,))
    seconds = scanner.clock() - t0
    checks = [Check(f"{name}: limit switch and homing", True, f"switch seen, homed in {seconds:.1f} s",
                    {"homing_s": round(seconds, 3)})]
    home = ax.cal.home_position
    short = home + away * max(2.0 * ax.homing_speed() / 4, 40 / per_unit)  # about 2 s of slow approach
    trips = []
    for _ in range(opts.repeats):
        scanner.move_axis(name, short)
        trips.append(_approach_switch(scanner, name))
        scanner.home((name,))
    spread = max(trips) - min(trips)
    checks.append(Check(f"{name}: homing repeatability", spread <= opts.repeat_tolerance_steps,
                        f"switch trips within {spread} microsteps ({spread / per_unit:.4g} {ax.cal.unit}) over "
                        f"{opts.repeats} approaches (allowed {opts.repeat_tolerance_steps})",
                        {"trip_steps": trips, "spread_steps": spread}))
    far = home + away * ax.travel() * 0.5
    scanner.move_axis(name, far)
    scanner.move_axis(name, short)
    shift = _approach_switch(scanner, name) - int(round(float(np.mean(trips))))
    scanner.home((name,))
    checks.append(Check(f"{name}: lost steps", abs(shift) <= opts.lost_steps_tolerance,
                        f"after a run to {far:g} {ax.cal.unit} and back the switch trips {shift:+d} microsteps "
                        f"({shift / per_unit:+.4g} {ax.cal.unit}) from where it did (allowed "
                        f"{opts.lost_steps_tolerance})" + ("" if abs(shift) <= opts.lost_steps_tolerance else
                                                            ": the motor misses steps; lower the speed or "
                                                            "acceleration, or raise the current"),
                        {"shift_steps": shift}))
    return checks


def focus_score(image: np.ndarray) -> float:
    """Variance of the Laplacian: high when the image is sharp."""
    import cv2

    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return float(cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F).var())


def _peak(zs: list[float], scores: list[float]) -> float:
    """Where the focus score peaks: a parabola through the best point and its neighbours."""
    i = int(np.argmax(scores))
    if 0 < i < len(zs) - 1:
        a, b, c = scores[i - 1], scores[i], scores[i + 1]
        den = a - 2 * b + c
        if den < 0:
            return zs[i] + 0.5 * (a - c) / den * (zs[i + 1] - zs[i])
    return zs[i]


def _centroid(zs: list[float], scores: list[float], floor: float) -> float:
    """The focus curve's centre of mass above the floor: a whole specimen's curve is broad and
    bumpy, so its arg-max jumps between bumps, but the whole curve shifts by the backlash."""
    w = np.clip(np.asarray(scores) - floor, 0, None)
    return float(np.sum(np.asarray(zs) * w) / np.sum(w)) if w.sum() > 0 else float(np.mean(zs))


def _sweep(scanner: Scanner, camera, zs: list[float], settle_s: float) -> list[float]:
    """Focus scores at each Z, in the order given (so the approach side is the order's)."""
    z = scanner.axes["z"].cal
    lead = zs[0] - (zs[1] - zs[0]) * 2  # take up the slack in this direction first
    scanner.move_axis("z", lead if z.allows(lead) else zs[0])
    scores = []
    for zz in zs:
        scanner.move_axis("z", float(zz))
        scanner.wait(settle_s)
        scores.append(focus_score(camera.capture().image))
    return scores


def _backlash_check(scanner: Scanner, camera, config: ScanConfig, opts: SelftestOptions) -> Check:
    plan = config.slices()
    step = abs(plan[1] - plan[0]) if len(plan) > 1 else 1.0
    settle = config.scan.settle_s
    x, y = config.views()[0]
    scanner.move(x=x, y=y)
    # Coarse over the scan's Z range to find the sharpest plane, then fine through it from each side.
    coarse = sorted(plan)
    centre = _peak(coarse, _sweep(scanner, camera, coarse, settle))
    span = opts.backlash_span_mm or 2 * step  # wide enough for both curves to fall off inside it
    lo, hi = config.hardware.z.soft_min, config.hardware.z.soft_max
    fine = [float(v) for v in np.linspace(centre - span, centre + span, opts.backlash_points)
            if (lo is None or v >= lo) and (hi is None or v <= hi)]
    scores = {"from below": _sweep(scanner, camera, fine, settle),
              "from above": _sweep(scanner, camera, fine[::-1], settle)[::-1]}
    floor = min(min(sc) for sc in scores.values())  # one floor for both: a shifted curve keeps its shape
    peaks = {side: _centroid(fine, sc, floor) for side, sc in scores.items()}
    backlash = peaks["from below"] - peaks["from above"]
    allowed = step / 4
    return Check("z: backlash (focus from both sides)", abs(backlash) <= allowed,
                 f"the focus peaks {abs(backlash):.3f} mm apart approached from below and from above (allowed "
                 f"{allowed:.3f} mm, a quarter of the scan's Z step)",
                 {"backlash_mm": round(backlash, 4), "peaks_mm": {k: round(v, 4) for k, v in peaks.items()},
                  "sweep_mm": [round(v, 4) for v in fine],
                  "scores": {k: [round(v, 3) for v in sc] for k, sc in scores.items()}})


def _camera_check(camera, config: ScanConfig) -> Check:
    """Apply the configured settings and compare what the camera reports with what was asked."""
    applied = camera.apply_settings(config.camera)
    got, c = applied.values, config.camera
    wrong = []
    if "exposure_us" in got and not c.exposure_auto and abs(got["exposure_us"] - c.exposure_us) > 0.05 * c.exposure_us:
        wrong.append(f"exposure {got['exposure_us']:g} us (asked {c.exposure_us:g})")
    if "gain_db" in got and not c.gain_auto and abs(got["gain_db"] - c.gain_db) > 0.5:
        wrong.append(f"gain {got['gain_db']:g} dB (asked {c.gain_db:g})")
    if "white_balance" in got and not c.white_balance.auto:
        r, b = got["white_balance"]
        if abs(r - c.white_balance.red) > 0.05 or abs(b - c.white_balance.blue) > 0.05:
            wrong.append(f"white balance {r:g}/{b:g} (asked {c.white_balance.red:g}/{c.white_balance.blue:g})")
    detail = "reports the configured settings" if not wrong else "reports " + ", ".join(wrong)
    if applied.ignored:
        detail += f"; cannot set {len(applied.ignored)}: " + "; ".join(applied.ignored)
    return Check("camera: settings round trip", not wrong, detail,
                 {"reported": got, "ignored": list(applied.ignored)})


def _disk_check(config: ScanConfig, out_dir: Path) -> Check:
    from ..scanning import _size, bytes_per_capture

    need = bytes_per_capture(config) * len(config.views()) * len(config.slices())
    out_dir.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(out_dir).free
    return Check("disk space", free >= need, f"the configured scan needs {_size(need)}, {_size(free)} free in {out_dir}",
                 {"need_bytes": need, "free_bytes": free})


def run_selftest(scanner: Scanner, camera, config: ScanConfig, out_dir: Path,
                 options: SelftestOptions | None = None) -> SelftestReport:
    """Run every check (motion checks stop at the first hardware fault) and write ``selftest.json``."""
    opts = options or SelftestOptions()
    out_dir = Path(out_dir)
    checks: list[Check] = []
    try:
        try:
            scanner.start()
        except (ScannerError, TicError) as exc:
            checks.append(Check("tics: configure and read back", False, str(exc)))
            raise
        before, trust = scanner.assess()
        for n, ax in scanner.axes.items():
            st = axis_status(ax, before[n], trust[n])
            same = (st["step_mode_read"] == st["step_mode_config"] and st["current_ma_read"] <= st["current_ma_config"])
            checks.append(Check(
                f"{n}: Tic", same,
                f"{ax.tic.product} #{ax.tic.transport.serial_number}, firmware "
                f"{getattr(ax.tic.transport, 'firmware_version', '?')}; reads back 1/{st['step_mode_read']} steps "
                f"(config 1/{st['step_mode_config']}), {st['current_ma_read']} mA (config {st['current_ma_config']})",
                st))
        for n, ax in scanner.axes.items():
            if ax.cal.has_limit_switch:
                checks.extend(_homing_checks(scanner, n, opts))
        if camera is not None:
            camera.open()
            try:
                checks.append(_camera_check(camera, config))
                checks.append(_backlash_check(scanner, camera, config, opts))
            finally:
                camera.close()
        else:
            checks.append(Check("z: backlash (focus from both sides)", True, "no camera: not measured", skipped=True))
    except (ScannerError, TicError) as exc:
        if not checks or checks[-1].detail != str(exc):
            checks.append(Check("hardware", False, str(exc).splitlines()[0]))
    finally:
        scanner.deenergize()
    checks.append(_disk_check(config, out_dir))
    report = SelftestReport(checks)
    path = out_dir / "selftest.json"
    doc = report.to_dict() | {"time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    tmp = path.with_name(".selftest.json.partial")
    tmp.write_text(json.dumps(doc, indent=1, default=str))
    tmp.replace(path)
    report.path = path
    return report
